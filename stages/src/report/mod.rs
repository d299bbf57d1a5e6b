//! Stage kind `report` (dataset-wide): the benchmark report a person reads.
//!
//! Output `report/`: `index.html` (self-contained: styles and SVG figures inline, no network),
//! `report.md` (diff-friendly; figures as `figures/*.svg` beside it), `results.json`, the
//! figures, and `timings.md` (training and inference times — the one part that changes between
//! identical runs; every other byte depends only on the inputs).
//!
//! Contents: the dataset (scenes, poses, features), the class-imbalance table (the S-SVM
//! paper's Table 1, with the paper's own figures), the comparison table (its Table 3:
//! precision, recall and F1 per method and affordance, mean ± std over folds, the best of each
//! column in bold, the paper's figures beside ours), average precision, precision–recall curves
//! (per affordance, precision interpolated at 50 recall levels and averaged over folds), and for
//! each affordance a top-down plan of a test room like the paper's Fig. 4: obstacles, labelled
//! torso positions, and the chosen method's detections as circles (torso) with lines (facing
//! direction), coloured by correctness; and, with the `cloud` input wired, a 3-D view of the
//! top detections' skeletons on the room's point cloud.
//!
//! Both pages come from one data model ([`document::Document`]) rendered by the templates in
//! `stages/templates/` (minijinja; the HTML one autoescapes).
//!
//! Use the pipeline's `export` to copy the report to `reports/<pipeline name>/`.
//!
//! Cache key: its params, the evaluation, the split, the grids, and the clouds, searches and maps
//! when wired (the engine adds the cache format, the kind, its `VERSION` and, per scene, the scene
//! id; timings, warnings and `[resources]` never enter it).

pub mod departures;
pub mod diff;
pub mod document;
pub mod stage;

pub use stage::*;
