//! Stage kind `synth_scenes` (dataset-wide) and `affmap synth`: deterministic synthetic indoor
//! rooms, scanned by a simulated depth camera into ROS 2 MCAP recordings, with ground-truth
//! affordance boxes and an object list written separately (labels change independently of
//! scans).
//!
//! | param | type | default | meaning |
//! |---|---|---|---|
//! | `rooms` | int 1..=1000 | — | number of rooms |
//! | `seed` | int | `0` | everything follows from it |
//! | `room_kinds` | `[kind]` | all four | `office`, `living_room`, `kitchen`, `mixed`, cycled |
//! | `room_size_m` | [min, max] | `[3.0, 10.0]` | side lengths, metres (3 ≤ min ≤ max ≤ 10) |
//! | `camera` | table | Xtion-like | see [`camera::CameraParams`] |
//! | `compression` | `zstd`/`lz4`/`none` | `zstd` | MCAP chunk compression |
//! | `write_map_cloud` | bool | `false` | also write the registered map as one cloud per room |
//! | `realism` | table | `tidy` preset | furniture at any yaw, spare chairs, clutter, distractors, L-shaped rooms, few viewpoints: see [`realism`] |
//!
//! Outputs: `scans` (scene set: `room_NNN.mcap`), `maps` (scene set, empty unless
//! `write_map_cloud`), `labels` (`labels.parquet`: scene, affordance, x/y/z min/max in m,
//! theta min/max in rad, source: where the generator meant a place to be), `objects`
//! (`objects.parquet`: every object's oriented box — furniture, what stands on it, the floor,
//! walls and ceiling — the annotation `object_labels` reads to label the rooms by its rules),
//! `rooms` (`rooms.json`: the full layouts, for figures and the object-search simulation).
//!
//! Cache key: its params (rooms, seed, sizes, kinds, camera, compression, `realism` when set) —
//! it has no inputs (the
//! engine adds the cache format, the kind, its `VERSION` and, per scene, the scene id; timings,
//! warnings and `[resources]` never enter it).

pub mod camera;
pub mod out_dir;
pub mod realism;
pub mod room;
pub mod stage;

pub use stage::*;
