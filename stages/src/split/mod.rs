//! Stage kind `split` (dataset-wide): the first stage that reads labels. Joins the label boxes
//! to the feature shards' poses, tabulates the class imbalance (the S-SVM paper's Table 1) and
//! assigns scenes to grouped, stratified k folds with a validation part carved from each fold's
//! training scenes.
//!
//! A pose of affordance A's skeleton is positive when its torso position (the shard's grid
//! frame mapped back to the map frame with the grid's `aligned_from_map`) lies in one of A's
//! boxes of that scene, each side widened by `position_tol_m`, and its heading lies in the box's
//! θ range (modulo 2π) widened by `theta_tol_rad`; all other poses are negative.
//!
//! Folds: scenes (never split across folds) are shuffled with `seed`; then, affordance by
//! affordance from the one with the fewest positive scenes, its positive scenes go to the folds
//! holding fewest of its scenes (then fewest scenes), and the remaining scenes fill the
//! smallest folds (an affordance with m positive scenes needs m ≥ k and m − ⌈m/k⌉ ≥ 2).
//! Each fold's validation scenes are taken from its training scenes so they
//! cover every affordance, then topped up to `validation_fraction`; the training scenes must
//! keep positives of every affordance. Too few positive scenes for `k` is an error that says so.
//!
//! | param | default | meaning |
//! |---|---|---|
//! | `k` | `3` | folds (≥ 2) |
//! | `validation_fraction` | `0.25` | share of each fold's training scenes used for validation |
//! | `seed` | `1` | shuffling seed |
//! | `affordances` | the three built-in | which affordances (label rows of others must be declared here) |
//! | `position_tol_m` | `0.05` | box widening (half a 10 cm voxel) |
//! | `theta_tol_rad` | `0.0` | θ range widening (the boxes' ranges already hold ±0.3 rad) |
//! | `test_sources` | `[]` | dataset sources held out of the folds as test sets |
//!
//! **Held-out sources** (`test_sources = ["office"]`): the scenes of each named dataset source
//! (`[dataset.scenes.<name>]`, which must have labels) stay out of the folds; the folds, their
//! validation parts and the final model use the other sources' scenes only, and `evaluate`
//! scores every final model on each held-out source (scores across sources: train on
//! `synthetic`, test on `office`, beside k-fold by room). `split.json`'s `held_out` lists each
//! source's scenes and its own Table 1; `imbalance` is then over the folds' scenes. A name that
//! is not a labelled source, a dataset whose one source has no name, or every source held out is
//! an error saying what to do; a held-out source with no positive of an affordance is a warning.
//!
//! Output `split/`: `split.json` (folds, per-scene counts, the imbalance table), `imbalance.parquet`
//! (affordance, scenes, scenes_with_positives, positives, negatives, ratio), `assignment.parquet`
//! (fold, scene, role = train/validation/test; a held-out source's scenes with no fold and role
//! `held_out`), `positives.parquet` (affordance, scene, row —
//! the row index within the scene's shards — and the pose indices ix, iy, iz, itheta) and
//! `regions.parquet` (affordance, scene, region, row: the rows each label box holds, `region`
//! numbering the scene's boxes of that affordance in label-file order; the labelled regions
//! that `evaluate`'s detection-level scores match detections to; `split.json`'s `regions` counts
//! the boxes and those holding a pose).
//!
//! Cache key: its params (k, validation fraction, seed, affordances, label tolerances, held-out
//! sources), the
//! labelled scenes' feature shards and grids, and the label files' content (so a label edit reruns
//! it and what follows, and nothing before it) (the engine adds the cache format, the kind, its
//! `VERSION` and, per scene, the scene id; timings, warnings and `[resources]` never enter it).

pub mod stage;

pub use stage::*;
