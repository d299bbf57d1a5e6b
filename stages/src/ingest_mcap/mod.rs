//! Stage kind `ingest_mcap` (per-scene): a ROS 2 MCAP recording → one registered point cloud.
//!
//! Reads every `sensor_msgs/msg/PointCloud2` message (of the configured topics, default all),
//! decodes it whatever its field layout (fields by name, datatypes 1–8, float32 or float64
//! xyz, padding, organised clouds, either byte order), drops NaN and (0,0,0) no-returns
//! whatever `is_dense` claims, carries `rgb`/`rgba`, `intensity` and normals through,
//! registers each cloud into `target_frame` through `/tf` and `/tf_static` at the cloud's
//! header stamp, then crops, optionally removes outliers, and writes the scene cloud
//! ([`crate::core::formats::cloud`]).
//!
//! | param | type | default | meaning |
//! |---|---|---|---|
//! | `topics` | `[string]` | `[]` (all) | PointCloud2 topics to read |
//! | `target_frame` | string | `"map"` | frame the scene cloud is expressed in |
//! | `on_missing_tf` | `"fail"`, `"skip"`, `"identity"` | `"fail"` | a cloud that cannot be registered (its frame has no TF path to the target, or its stamp lies outside the TF samples by more than the tolerance): the scene fails naming it; the cloud is left out (counted and named in the cloud's metadata, `skipped_frames`, and the run summary); or, for a frame with no TF path only, the cloud is taken as already in the target frame (a connected frame whose stamp is out of range still fails: it is not in the target frame) |
//! | `assume_target_frame` | bool | `false` | the older spelling of `on_missing_tf = "identity"` |
//! | `tf_tolerance_secs` | float ≥ 0 | `0.05` | how far a stamp may lie outside the TF samples (clamped to the nearest) |
//! | `crop` | `{ min_m, max_m }` | none | keep points inside this box (target frame) |
//! | `outliers` | `{ radius_m, min_neighbours }` | none | drop points with fewer neighbours within the radius |
//! | `max_bad_messages` | int | `0` | undecodable clouds tolerated (each a warning) before the scene fails |
//!
//! Input `scan`: the scene's `.mcap`. Output `cloud`: `cloud.parquet`. Errors name the file,
//! the topic, the message's index among that topic's messages and its index in the file.
//!
//! The recording is read twice — TF, the clouds' headers and layouts first, then the points a
//! few clouds at a time, registered and written as they come — so memory holds the TF tree and
//! a batch of clouds, not the recording (outlier removal, which needs every point's
//! neighbours, holds the registered cloud). A recording cut off before its footer (or inside
//! its last record) is read as far as it is whole, with a warning and `cut_off` in the
//! metadata.
//!
//! Cache key: its params (target frame, TF policy and tolerance, crop, outliers, colours) and the
//! recording's content hash (the engine adds the cache format, the kind, its `VERSION` and, per
//! scene, the scene id; timings, warnings and `[resources]` never enter it).

pub mod stage;

pub use stage::*;
