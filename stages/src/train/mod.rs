//! Stage kind `train` (dataset-wide): one method (see [`crate::learn::methods`]) trained for every
//! affordance × fold of a split. One pipeline stage per method, so changing one method's
//! settings retrains only it, and relabelling (a new split) retrains all without featurising.
//!
//! Each fold: the affordance's examples of the fold's training scenes (test scenes never read),
//! features standardised with mean and standard deviation fitted on the rows each model is
//! trained on, the method's candidates trained and the best on validation F1 kept. Selection
//! (`selection`, see [`crate::learn::methods::Selection`]): `rotated` (default) deals the fold's
//! training and validation scenes into `rotations` groups stratified by the affordance's
//! positives, validates every candidate on each group with models trained on the others, selects
//! on the pooled scores and keeps the mean of the selected candidate's rotation models (the
//! Gaussian model is refitted on all scenes); `holdout` selects on the split's validation scenes
//! with models trained on the rest. The S-SVM (and, with `lockstep = true`, the tuned or
//! different-cost SVM under the cutting-plane solver, `svm_solver`) trains every fold's and
//! rotation's C path of an affordance first, in lockstep ([`crate::learn::methods::train_lockstep`]: one read of the
//! examples per cutting-plane round serves them all, the same bits as one by one), and each
//! fold then takes its paths.
//!
//! Over ranks (the cutting-plane trainings: the S-SVM's, and every SVM baseline's under
//! `svm_solver`, [`crate::learn::methods::trains_over_ranks`]; `affmap run-task` under
//! `mpirun` or a Slurm MPI job, `[tasks] ranks`): the scenes are dealt to the ranks in order,
//! whole, by their rows ([`crate::learn::ranks::deal`]); each rank loads only its share, the
//! standardisation, the lockstep paths and the selection exchange what they need
//! ([`crate::learn::ranks`]), and every rank writes the models one process writes — rank 0's
//! are published. Every sum over rows is per scene, folded in scene order, in one process too.
//!
//! The final model (`final_model`, default on): after the folds, each affordance's method is
//! trained once more on every labelled scene of the split, with the candidate the folds chose
//! (best validation F1 under the primary rule, averaged over the folds) and its threshold and
//! calibration set by rotated selection over all those scenes, as a fold's are — the model to
//! deploy, which `affordance_map` uses for scenes outside every fold. It has no test scenes, so
//! `evaluate` never reads it.
//!
//! Output `models/`: `<affordance>/fold-<k>.json` and `<affordance>/final.json` (a [`Model`](crate::learn::model::Model): weights, standardisation,
//! params, selected hyper-parameters, Platt calibration on the validation scores, every candidate's validation result, the S-SVM's
//! per-iteration trace), `<affordance>/fold-<k>.iterates.parquet` (S-SVM: every iterate's w),
//! `summary.json`, and `timings.json`: every wall-clock measurement (training and loading
//! times, each candidate's, the S-SVM's per-iteration phases) and, per affordance, the bytes
//! its examples held in memory and on disk and the memory the job claimed of the run's budget
//! for them ([`pipeline::StageCtx::claim_memory`]; past it the feature matrix goes to a spill
//! file, see [`crate::learn::data::spill_for`], read back as the same bits). Timings live only there, so
//! every other file is byte-identical whenever the stage is rerun on the same inputs — on
//! one machine or on a cluster; [`Model::read`](crate::learn::model::Model::read) puts them back into the model.
//!
//! Key: the method params with every method-dependent default resolved
//! ([`MethodParams::resolved`](crate::learn::methods::MethodParams::resolved): the C / ratio / z grids, the threshold rule, the boosting
//! settings, the S-SVM's formulation — a changed default is a changed key), the keys of the
//! feature shards and of the split, and `VERSION`. Cut into parts (`[tasks] split_parts`),
//! each part's key adds `part` (its affordance); the gather's holds its parts' keys.
//!
//! Cache key: its checked params with every method-dependent default resolved (C/ratio/z grids,
//! threshold rule, selection, boosting settings, S-SVM formulation; `Stage::checked_params`), the
//! labelled scenes' feature shards and the split (the engine adds the cache format, the kind, its
//! `VERSION` and, per scene, the scene id; timings, warnings and `[resources]` never enter it).

pub mod stage;

pub use stage::*;
