//! Stage kind `bundle` (dataset-wide): a train stage's final models as a self-describing model
//! bundle, for another pipeline to map its rooms with (`inputs = { models = { bundle = "…" } }`
//! on its `affordance_map` stage).
//!
//! Output `bundle/`: `<affordance>/final.json` (each the train stage's final model byte for byte:
//! method, weights or trees, the standardisation, the feature names, the threshold and its rule,
//! the Platt calibration, the chosen hyper-parameters) and `bundle.json`: what the models need of
//! the features they score — per affordance the feature shards' `affmap.features` metadata
//! (torso height, joints, distance lookup, normal cube, headings, levels; the scene left out) and
//! the voxel size of the grids — the skeletons the features were computed with (their shipped
//! JSON and its BLAKE3), and what they were trained on (the labelled scenes). Exported
//! (`export = { bundle = "../models/{name}" }`) it gains `provenance.json` (the pipeline file and
//! every stage's key). A mapping pipeline keys its maps on the bundle's content, and its
//! `affordance_map` refuses a bundle whose feature spec differs from its own features'.
//!
//! Cache key: the train stage's models, the labelled scenes' feature shards and grids and the split
//! when wired; it has no params (the engine adds the cache format, the kind, its `VERSION` and, per
//! scene, the scene id; timings, warnings and `[resources]` never enter it).

pub mod stage;

pub use stage::*;
