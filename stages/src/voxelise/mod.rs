//! Stage kind `voxelise` (per-scene): a scene cloud → the environment model both papers use.
//!
//! 1. **Floor alignment** (optional): a RANSAC plane over low, upward-facing points, refined by
//!    least squares; the cloud is rotated so that plane is level and shifted so it is at
//!    z = 0. The transform is recorded (`aligned_from_map`) so labels and outputs stay
//!    expressible in the scene's own map frame.
//! 2. **Normals**: PCA of each point's neighbourhood (the points within a cube of
//!    3 × `normal_cell_m` around it), oriented towards the sensor that saw the point (from the
//!    ingest's per-frame poses) or, for clouds without sensor poses, towards the room's
//!    interior at camera height.
//! 3. **Occupancy OC** at `voxel_size_m` with `min_points_per_voxel`, the mean oriented normal
//!    per voxel, and the **surface maps** OC_h / OC_v (second paper, eq. 2): a voxel is
//!    horizontal when its mean normal is within `surface_angle_deg` of vertical, vertical when
//!    within that angle of horizontal — or, with `surface_method = "template"`, by correlating
//!    the occupancy with flat 3×3 slab templates (the paper's table-top and partition
//!    templates).
//! 4. **Distance transforms** ([`crate::core::edt`]): DT of `dt_source` (`occupied`, or `horizontal` as the
//!    second paper does) and, always, DT of OC_h.
//!
//! | param | type | default | meaning |
//! |---|---|---|---|
//! | `voxel_size_m` | float > 0 | `0.10` | voxel edge |
//! | `min_points_per_voxel` | int ≥ 1 | `2` | fewer points: empty (sensor noise) |
//! | `floor_alignment` | bool | `true` | level the floor at z = 0 |
//! | `floor` | table | see [`FloorParams`] | RANSAC settings |
//! | `margin_m` | float ≥ 0 | `0.3` | free space added around the cloud's extent |
//! | `min_height_m` | float | `2.0` | the grid reaches at least this high |
//! | `normal_cell_m` | float > 0 | `0.04` | neighbourhood cell for normals |
//! | `normal_orientation` | `auto`/`sensor`/`inward` | `auto` | how normals are oriented |
//! | `surface_method` | `normals`/`template` | `normals` | how OC_h/OC_v are found |
//! | `surface_angle_deg` | float | `20` | tolerance of the normal test |
//! | `occupancy` | `all`/`surfaces` | `all` | OC from every voxel, or OC_h ∪ OC_v (eq. 2) |
//! | `dt_source` | `occupied`/`horizontal` | `occupied` | what `dt_m` measures distance to |
//! | `point_normals` | table or absent | absent | also write `points.arrow` ([`crate::core::formats::points`]): `{}` keeps every point, `{ merge_m = 0.01 }` merges each 1 cm cube |
//!
//! With `floor_alignment = false` the grid origin is a multiple of the voxel size, so voxel
//! indices are `floor(p / voxel_size)` offset by a constant (as the shared truth files count
//! them). With alignment on, the floor lies in the middle of voxel layer 0's neighbours: the
//! z origin is −voxel/2, so floor points at z ≈ 0 fall in one layer.
//!
//! Input `cloud` (an `ingest_mcap` artefact). Output `grid` (`grid.arrow`, see [`crate::core::formats::grid`], and
//! with `point_normals` set, `points.arrow`, see [`crate::core::formats::points`]: what featurise's
//! `normal_cube.source = "cell_points"` reads).
//!
//! Cache key: its params (voxel size, occupancy, floor alignment, normals, surfaces, point normals)
//! and the scene cloud's content hash (the engine adds the cache format, the kind, its `VERSION`
//! and, per scene, the scene id; timings, warnings and `[resources]` never enter it).

pub mod stage;

pub use stage::*;
