//! Stage kind `affordance_map` (per-scene): a trained method's models applied to every pose of a
//! room, with or without labels.
//!
//! For each affordance: the score of every pose, the best heading per cell (over θ and the z
//! levels), the detections (poses scoring above the model's threshold, then greedy non-maximum
//! suppression: the best first, dropping any within `nms_radius_m` of a kept one, at most
//! `max_detections`), and a heat-map SVG (best score per cell over the room's obstacles, the
//! detections as torso circles with facing lines). One `map.mcap` per room opens in Foxglove:
//! the scene cloud (`/affmap/cloud`, `sensor_msgs/msg/PointCloud2`, map frame) and, per
//! affordance, the detected skeletons as `foxglove.SceneUpdate` line lists and torso spheres
//! (`/affmap/<affordance>`, JSON), in the map frame.
//!
//! Which model: fold `fold`'s if set; otherwise the fold whose test scenes hold this room (so a
//! labelled room is mapped by a model that never saw it), and for a room in no fold (or without
//! the split) the train stage's final model (`<affordance>/final.json`: trained on every
//! labelled scene with the hyper-parameters the folds chose, see [`super::train`]); a train
//! stage with `final_model = false` has none, and such a room is then mapped with fold 0's model,
//! with a warning. `model.json` and the heat-map's title say which.
//!
//! Output `map/`: `<affordance>/scores.parquet`, `<affordance>/cells.parquet`,
//! `<affordance>/detections.parquet`, `<affordance>/heatmap.svg`, `<affordance>/model.json`
//! (method, `model` — `final` or `fold-<k>` —, fold, threshold, calibration), `map.mcap`.
//!
//! Cache key: its params (NMS, heat-map and MCAP settings), the scene's feature shards, grid and
//! cloud, the models (a train stage's output, or a bundle directory's content without its
//! provenance.json) and the split when wired. The skeletons it draws come from the shards, so they
//! are in the key through them (the engine adds the cache format, the kind, its `VERSION` and, per
//! scene, the scene id; timings, warnings and `[resources]` never enter it).

pub mod stage;

pub use stage::*;
