//! Stage kind `ingest_scan` (per-scene): a scan file in one of the formats real scans come in
//! → one scene cloud, beside `ingest_mcap` for recordings.
//!
//! | format | extensions | what is read | reader |
//! |---|---|---|---|
//! | PLY | `.ply` | ASCII, binary little/big-endian; point clouds and meshes; vertex colour, normals (from the faces when absent), every other scalar vertex property | [`ply`] |
//! | PCD | `.pcd` | `ascii`, `binary`, `binary_compressed` (LZF); packed `rgb`/`rgba`, normals, `intensity`, every other field (`COUNT` > 1 as `name_0…`); `VIEWPOINT` | [`pcd`] |
//! | LAS/LAZ | `.las`, `.laz` | LAS 1.0–1.4, point formats 0–10; colour, intensity, classification, returns, GPS time, NIR | [`las`] (las-rs, laz-rs) |
//! | NumPy | `.npy`, `.npz` | (N, k) arrays with named columns, structured arrays, `.npz` archives of named arrays (stored or deflated) | [`npy`] |
//!
//! Every per-point property beyond position, colour, normals and intensity is carried into
//! the scene cloud as an extra column under its own name, in the type it was stored in — so
//! a PLY `label`, a LAS `classification` or an NPZ `instance` array reaches the Parquet
//! exactly. Points with a coordinate that is not finite (organised clouds' no-returns) are
//! left out and counted.
//!
//! | param | type | default | meaning |
//! |---|---|---|---|
//! | `format` | `"auto"`, `"ply"`, `"pcd"`, `"las"`, `"npy"`, `"npz"` | `"auto"` | the file format; `auto` goes by the extension |
//! | `units` | `"m"`, `"dm"`, `"cm"`, `"mm"`, `"in"`, `"ft"` | `"m"` | the unit of the file's coordinates |
//! | `up_axis` | `"+z"`, `"-z"`, `"+y"`, `"-y"`, `"+x"`, `"-x"` | `"+z"` | which of the file's axes points up (turned to +z by a proper rotation) |
//! | `transform` | 4×4 row-major | none | a rigid transform applied after units and the up axis (map ← scan) |
//! | `crop` | `{ min_m, max_m }` | none | keep points inside this box (map frame) |
//! | `columns` | `[string]` | `[]` | names of a plain (N, k) array's columns (`x, y, z` by default when k = 3) |
//! | `skip_properties` | `[string]` | `[]` | properties, fields, arrays or LAS attributes to leave out |
//! | `normals_from_faces` | bool | `true` | give a PLY mesh without normals its area-weighted face normals |
//! | `apply_viewpoint` | bool | `false` | apply a PCD's `VIEWPOINT` (sensor pose) first |
//!
//! Input `scan`: the scene's file. Output `cloud`: `cloud.parquet` (the [scene
//! cloud](crate::core::formats::cloud), frame column 0). Files stream a chunk of
//! [`reader::CHUNK`] points at a time, so memory holds a chunk, not the scan — except a PLY
//! mesh whose normals come from its faces (36 bytes a vertex) and a PCD `binary_compressed`
//! block (one LZF block, decompressed whole); both are checked against the run's memory
//! budget first.
//!
//! Cache key: its params and the file's content hash (the engine adds the cache format, the
//! kind, its `VERSION` and the scene id).

pub mod las;
pub mod layout;
pub mod npy;
pub mod pcd;
pub mod ply;
pub mod reader;
pub mod stage;

pub use stage::*;
