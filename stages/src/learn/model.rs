//! Model files: a trained model as `train` writes it (`<affordance>/fold-<k>.json`,
//! `final.json`) and `evaluate`, `affordance_map`, `bundle` and `report` read it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use pipeline::StageError;

use crate::core::affordance::Affordance;
use crate::learn::data::Standardiser;
use std::collections::BTreeMap;

use crate::learn::methods::{
    Candidate, IterateTrace, Method, MethodParams, OperatingPoint, Refit, Scorer, Selection,
    ThresholdRule,
};
use crate::learn::metrics::Prf;

/// Model file format.
pub const MODEL_FORMAT: u32 = 2;

/// A trained model, as written to `<affordance>/fold-<k>.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Model {
    /// [`MODEL_FORMAT`].
    pub format: u32,
    /// The method.
    pub method: Method,
    /// The affordance.
    pub affordance: Affordance,
    /// The fold (0 for the final model).
    pub fold: u32,
    /// The final model ([`MethodParams::final_model`]): trained on every labelled scene of the
    /// split with the hyper-parameters the folds chose, for scenes outside every fold — what
    /// one would deploy. Written to `<affordance>/final.json`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub final_model: bool,
    /// The train stage's params as written (a fold's model; a widened grid is in
    /// `grid_widening`), or the final model's: the stage's with each grid narrowed to the
    /// folds' choice (taken from the widened grids).
    pub params: MethodParams,
    /// Feature names (columns of the scorer's raw input).
    pub feature_names: Vec<String>,
    /// The standardisation fitted on the training scenes.
    pub standardiser: Standardiser,
    /// The scoring function.
    pub scorer: Scorer,
    /// Predict positive where score > threshold.
    pub threshold: f64,
    /// How the threshold was set.
    pub threshold_rule: ThresholdRule,
    /// Platt scaling fitted on the validation scores: P(positive | s) = σ(a·s + b).
    #[serde(default)]
    pub calibration: Option<[f64; 2]>,
    /// Selected hyper-parameters.
    pub hyper: BTreeMap<String, f64>,
    /// Both operating points (score > 0, then the validation-tuned threshold), each with its
    /// own selected hyper-parameters and scorer; the fields above are the primary one's.
    pub operating_points: Vec<OperatingPoint>,
    /// Every candidate tried.
    pub candidates: Vec<Candidate>,
    /// Validation P/R/F1.
    pub validation: Prf,
    /// Whether every solver run converged.
    pub converged: bool,
    /// (positives, negatives) in training.
    pub train_examples: [u64; 2],
    /// (positives, negatives) in validation.
    pub validation_examples: [u64; 2],
    /// Scenes the model was trained on.
    pub train_scenes: Vec<String>,
    /// Scenes its selection was validated on (rotated selection: every training scene, each
    /// out of its rotation).
    pub validation_scenes: Vec<String>,
    /// Test scenes (not read here).
    pub test_scenes: Vec<String>,
    /// How hyper-parameters and thresholds were selected.
    #[serde(default = "Selection::recorded_default")]
    pub selection: Selection,
    /// Rotated selection: the validation groups, in rotation order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rotation_groups: Vec<Vec<String>>,
    /// Rotated selection of the Gaussian model: the selected candidates refitted on every
    /// training scene (a linear model is the mean of its rotation models).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refits: Vec<Refit>,
    /// S-SVM: per-iteration trace of the selected C (rotated selection: rotation 1's run,
    /// validated on its group; the iterates file has its w in this model's standardisation).
    pub trace: Vec<IterateTrace>,
    /// What makes the model degenerate, one line per operating point that is
    /// ([`degenerate_flags`]): every weight zero, or a threshold that marks every validation
    /// pose positive. Empty for a model that is neither.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flags: Vec<String>,
    /// How the stage widened its grids for this affordance's models, or why it could not
    /// move a choice off an edge ([`crate::learn::widening`]); absent when every fold chose
    /// inside the grids as given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid_widening: Option<crate::learn::widening::GridWidening>,
    /// Seconds to train (all candidates). Kept in `timings.json`, not in the model file.
    #[serde(skip_serializing, default)]
    pub train_time_s: f64,
}

/// The flags of a model whose operating points are `points`, validated on
/// `validation_poses` poses: per point, a linear scorer whose every weight is 0 (the converged
/// optimum of an S-SVM on features it cannot use: one score for every pose, so the model
/// predicts every pose or none), and a threshold that marks every validation pose positive.
pub fn degenerate_flags(
    points: &[crate::learn::methods::OperatingPoint],
    validation_poses: u64,
) -> Vec<String> {
    let mut out = Vec::new();
    for op in points {
        let rule = match op.rule {
            ThresholdRule::Zero => "at s > 0",
            ThresholdRule::ValidationF1 => "at the tuned threshold",
        };
        if let crate::learn::methods::Scorer::Linear { raw, .. } = &op.scorer
            && raw.v.iter().all(|w| *w == 0.0)
        {
            let predicts = if raw.c > op.threshold {
                "every pose"
            } else {
                "no pose"
            };
            out.push(format!(
                "{rule}: every weight is 0, so the score is {} for every pose and the model \
                 predicts {predicts} (threshold {})",
                raw.c, op.threshold
            ));
            continue;
        }
        let v = &op.validation;
        if validation_poses > 0 && v.tp + v.fp == validation_poses {
            out.push(format!(
                "{rule}: the threshold {} marks every validation pose positive",
                op.threshold
            ));
        }
    }
    out
}

impl Model {
    /// Read a model file.
    ///
    /// # Errors
    /// When unreadable or of another format.
    pub fn read(path: &Path) -> Result<Self, StageError> {
        let text = std::fs::read_to_string(path).map_err(|e| StageError::io("read", path, e))?;
        let m: Model = serde_json::from_str(&text)
            .map_err(|e| StageError::invalid_input(path, format!("not a model file: {e}")))?;
        if m.format != MODEL_FORMAT {
            return Err(StageError::invalid_input(
                path,
                format!(
                    "model format {} (this affmap reads {MODEL_FORMAT}); retrain",
                    m.format
                ),
            ));
        }
        let mut m = m;
        // Every scorer parses; a point's copy of the model's own scorer shares its parse.
        m.scorer
            .check()
            .map_err(|e| StageError::invalid_input(path, e))?;
        for op in &mut m.operating_points {
            if op.scorer == m.scorer {
                op.scorer = m.scorer.clone();
            } else {
                op.scorer
                    .check()
                    .map_err(|e| StageError::invalid_input(path, e))?;
            }
        }
        m.restore_timings(path)?;
        Ok(m)
    }

    /// Its file's name without the extension: `fold-<k>`, or `final`.
    pub fn file_stem(&self) -> String {
        if self.final_model {
            "final".to_owned()
        } else {
            format!("fold-{}", self.fold)
        }
    }

    /// Its entry's key in the train stage's `timings.json`: `<affordance>/<file stem>`.
    pub fn timings_key(&self) -> String {
        format!("{}/{}", self.affordance.name(), self.file_stem())
    }

    /// The model's wall-clock measurements, as kept in `timings.json`.
    pub fn timings(&self, load_time_s: f64) -> serde_json::Value {
        serde_json::json!({
            "train_time_s": self.train_time_s,
            "load_time_s": load_time_s,
            "candidates_train_time_s": self.candidates.iter().map(|c| c.train_time_s).collect::<Vec<_>>(),
            "refits_train_time_s": self.refits.iter().map(|r| r.train_time_s).collect::<Vec<_>>(),
            "trace": self.trace.iter().map(|t| serde_json::json!({
                "time_score_s": t.it.time_score_s, "time_argmax_s": t.it.time_argmax_s,
                "time_plane_s": t.it.time_plane_s, "time_qp_s": t.it.time_qp_s,
            })).collect::<Vec<_>>(),
        })
    }

    /// Fill the times in from the `timings.json` beside the affordance directories of the
    /// model file at `path` (absent: they stay 0).
    fn restore_timings(&mut self, path: &Path) -> Result<(), StageError> {
        let Some(tp) = path
            .parent()
            .and_then(Path::parent)
            .map(|d| d.join("timings.json"))
        else {
            return Ok(());
        };
        let Ok(text) = std::fs::read_to_string(&tp) else {
            return Ok(());
        };
        let all: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| StageError::invalid_input(&tp, format!("not a timings file: {e}")))?;
        let t = &all["models"][self.timings_key()];
        let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
        self.train_time_s = f(&t["train_time_s"]);
        if let Some(c) = t["candidates_train_time_s"].as_array() {
            for (cand, v) in self.candidates.iter_mut().zip(c) {
                cand.train_time_s = f(v);
            }
        }
        if let Some(c) = t["refits_train_time_s"].as_array() {
            for (r, v) in self.refits.iter_mut().zip(c) {
                r.train_time_s = f(v);
            }
        }
        if let Some(tr) = t["trace"].as_array() {
            for (it, v) in self.trace.iter_mut().zip(tr) {
                it.it.time_score_s = f(&v["time_score_s"]);
                it.it.time_argmax_s = f(&v["time_argmax_s"]);
                it.it.time_plane_s = f(&v["time_plane_s"]);
                it.it.time_qp_s = f(&v["time_qp_s"]);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod degenerate_tests {
    use super::*;
    use crate::learn::data::RawLinear;
    use crate::learn::methods::{OperatingPoint, Scorer};

    fn point(rule: ThresholdRule, v: Vec<f64>, c: f64, threshold: f64, val: Prf) -> OperatingPoint {
        OperatingPoint {
            rule,
            hyper: BTreeMap::new(),
            threshold,
            validation: val,
            at_grid_edge: Vec::new(),
            scorer: Scorer::Linear {
                raw: RawLinear { v, c },
                w_standardised: Vec::new(),
                expand: None,
            },
        }
    }

    #[test]
    fn zero_weights_and_all_positive_thresholds_are_flagged() {
        let some = Prf::from_table(3, 5, 2);
        // The S-SVM's w = 0 optimum with a tuned threshold below its constant score.
        let flags = degenerate_flags(
            &[
                point(ThresholdRule::Zero, vec![0.0; 4], 0.0, 0.0, some),
                point(ThresholdRule::ValidationF1, vec![0.0; 4], 0.0, -1.0, some),
            ],
            100,
        );
        assert_eq!(flags.len(), 2, "{flags:?}");
        assert!(
            flags[0].starts_with("at s > 0: every weight is 0")
                && flags[0].contains("predicts no pose")
        );
        assert!(
            flags[1].contains("predicts every pose (threshold -1)"),
            "{flags:?}"
        );
        // Weights, but a threshold that marks all 100 validation poses positive.
        let all = Prf::from_table(10, 90, 0);
        let flags = degenerate_flags(
            &[point(
                ThresholdRule::ValidationF1,
                vec![0.5, 0.0],
                1.0,
                -9.0,
                all,
            )],
            100,
        );
        assert_eq!(
            flags,
            ["at the tuned threshold: the threshold -9 marks every validation pose positive"]
        );
        // A working model: no flag.
        assert!(
            degenerate_flags(
                &[point(ThresholdRule::Zero, vec![0.5, 0.0], 1.0, 0.0, some)],
                100
            )
            .is_empty()
        );
    }
}
