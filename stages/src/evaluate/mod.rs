//! Stage kind `evaluate` (dataset-wide): every model of every wired `train` stage applied to its
//! fold's test scenes (never seen in training or selection).
//!
//! Per method × affordance × fold: precision, recall and F1 at the model's own operating point
//! (its threshold), the precision–recall curve and average precision from the scores, the test
//! counts, training time (from the model) and inference time (measured here); per method ×
//! affordance the mean ± sample standard deviation over folds of P, R, F1 and AP.
//!
//! Beside the paper's pose-level scores, at both operating points: **detection-level** scores
//! (see [`crate::learn::detection`]): per test room, the poses above the threshold after greedy NMS
//! (`detection.nms_radius_m`, at most `detection.max_per_room`, as `affordance_map` makes them)
//! matched one-to-one to the room's labelled regions (the split's `regions.parquet`) within
//! `detection.position_tol_m` and `detection.heading_tol_rad`; precision, recall and F1 per room,
//! per fold and pooled with a bootstrap interval over rooms.
//!
//! | param | default | meaning |
//! |---|---|---|
//! | `pr_points` | `200` | points kept per PR curve |
//! | `max_detections` | `5000` | predicted positives kept per model in `detections.parquet` |
//! | `detection.nms_radius_m` | `0.3` | NMS radius (horizontal torso distance) |
//! | `detection.max_per_room` | `50` | detections kept per room after NMS |
//! | `detection.position_tol_m` | `0.2` | a detection is at a region when one of its poses is this close (3-D) … |
//! | `detection.heading_tol_rad` | `0.8` | … with a heading this close (one heading step of the demo's 8) |
//!
//! **Held-out sources**: when the split holds dataset sources out of the folds (its
//! `test_sources`), every train stage's final model — trained and selected on the folds' scenes
//! only — is scored on each held-out source's scenes the same way (pose-level at both operating
//! points with per-room counts, the pooled F1 with a bootstrap interval over the source's rooms,
//! detection-level scores): train on `synthetic`, test on `office`. A train stage with
//! `final_model = false` is then an error that says so.
//!
//! Input `models` is a list: `models = ["ssvm.models", "svm.models", …]`.
//!
//! Output `evaluation/`: `metrics.parquet` (one row per model), `summary.parquet` (one row per
//! method × affordance), `pr_curves.parquet` (method, affordance, fold, threshold, precision,
//! recall; thinned to `pr_points` per curve), `detections.parquet` (the highest-scoring predicted
//! positives on the test scenes, at most `max_detections` per model: scene, pose indices, the
//! pose in the grid frame, score, label), `detection_metrics.parquet` (per model, rule and test
//! room: regions, detections, matched, precision, recall, F1 — NaN where undefined: precision
//! without detections, recall without regions), `held_out.parquet` (per held-out source, train
//! stage, affordance and operating point: P, R, F1 with its 95 % room-bootstrap interval, AP,
//! the counts and rooms; no rows without held-out sources) and `evaluation.json` (all of it,
//! plus the feature count; `held_out` per source). Timings live only in `timings.json`, so every other file is
//! byte-identical on rerun.
//!
//! Cache key: its params (PR-curve points, detection matching), the labelled scenes' feature
//! shards, the split and every wired train stage's models (the engine adds the cache format, the
//! kind, its `VERSION` and, per scene, the scene id; timings, warnings and `[resources]` never
//! enter it).

pub mod stage;

pub use stage::*;
