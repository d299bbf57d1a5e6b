//! Evaluation results as `evaluate` writes them (`evaluation.json`: per affordance and
//! method the folds' test counts and F1 at both operating points, means ± std, pooled F1 with
//! bootstrap intervals) and the report reads them, with the paired comparisons between methods.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use pipeline::StageError;

use crate::core::affordance::Affordance;
use crate::learn::detection::DetectionMatch;
use crate::learn::methods::{Candidate, Method, Refit, Selection, ThresholdRule};
use crate::learn::metrics::{PrPoint, Prf};

/// Test counts of one scene.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SceneCounts {
    /// The scene.
    pub scene: String,
    /// True positives.
    pub tp: u64,
    /// False positives.
    pub fp: u64,
    /// False negatives.
    pub fn_: u64,
}

/// A model's test result at one operating point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointResult {
    /// The threshold rule.
    pub rule: ThresholdRule,
    /// The threshold.
    pub threshold: f64,
    /// Its selected hyper-parameters.
    pub hyper: BTreeMap<String, f64>,
    /// Hyper-parameters selected at a grid edge.
    pub at_grid_edge: Vec<String>,
    /// Test P/R/F1.
    pub test: Prf,
    /// Predicted positives.
    pub predicted_positives: u64,
    /// Per test scene.
    pub scenes: Vec<SceneCounts>,
    /// Detection-level result at this point (absent in evaluations before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection: Option<DetectionResult>,
}

/// Detection-level result of one model at one operating point on its test rooms: detections
/// after NMS matched one-to-one to the labelled regions ([`super::detection`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionResult {
    /// Matched detections (tp), unmatched ones (fp), unmatched regions (fn_), pooled.
    pub test: Prf,
    /// Per test room: tp, fp (detections without a region) and fn_ (regions without a
    /// detection). A room's regions are tp + fn_, its detections tp + fp.
    pub scenes: Vec<SceneCounts>,
    /// Label boxes of the test rooms that hold no pose of the grid: no detection can match
    /// them, so they are left out of the regions (and counted here).
    pub unreached_regions: u64,
}

/// One model's test result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldResult {
    /// The train stage the model came from.
    pub name: String,
    /// Method.
    pub method: Method,
    /// Affordance.
    pub affordance: Affordance,
    /// Fold.
    pub fold: u32,
    /// The model's primary threshold rule.
    pub rule: ThresholdRule,
    /// At the model's threshold.
    pub test: Prf,
    /// Average precision.
    pub average_precision: f64,
    /// Test poses.
    pub test_poses: u64,
    /// Test positives.
    pub test_positives: u64,
    /// Test scenes.
    pub test_scenes: Vec<String>,
    /// Predicted positives in all (the detections file keeps the top ones).
    pub predicted_positives: u64,
    /// Selected hyper-parameters.
    pub hyper: BTreeMap<String, f64>,
    /// The PR curve (thinned).
    pub pr_curve: Vec<PrPoint>,
    /// Both operating points: score > 0, then the validation-tuned threshold.
    pub points: Vec<PointResult>,
    /// Whether every solver run of the model converged.
    pub converged: bool,
    /// The model's candidates (validation results, S-SVM status per C).
    pub candidates: Vec<Candidate>,
    /// The learning-side expansion of the distance features, if the model used one.
    #[serde(default)]
    pub expand: Option<super::data::HatExpansion>,
    /// The S-SVM's formulation, when not the default (from the model's params).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formulation: Option<super::methods::Formulation>,
    /// The S-SVM's iterate rule, when it selects iterates on validation (from the model's
    /// params; unset: the solution at each C).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterate: Option<super::methods::IterateRule>,
    /// The S-SVM's ε (its certified gap in loss units; from the model's params).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epsilon: Option<f64>,
    /// The SVM baselines' solver, when not the dual coordinate descent (from the model's
    /// params).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub svm_solver: Option<super::methods::SvmSolver>,
    /// Features the model weighs (after any expansion).
    #[serde(default)]
    pub model_features: usize,
    /// How the model's hyper-parameters and thresholds were selected.
    #[serde(default = "Selection::recorded_default")]
    pub selection: Selection,
    /// Rotated selection: the validation groups (scene ids).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rotation_groups: Vec<Vec<String>>,
    /// Rotated selection: the selected candidates refitted on every training scene.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refits: Vec<Refit>,
    /// The model's degenerate flags (every weight zero, every validation pose positive).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flags: Vec<String>,
    /// How the train stage widened its grids (from the model file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid_widening: Option<super::widening::GridWidening>,
}

/// Mean ± std over folds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (n − 1; 0 for one value).
    pub std: f64,
}

impl MeanStd {
    /// Of the values.
    pub fn of(v: &[f64]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = if v.len() > 1 {
            v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// A method × affordance at one operating point, pooled over the test scenes of every fold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointSummary {
    /// The threshold rule.
    pub rule: ThresholdRule,
    /// F1 over folds.
    pub f1: MeanStd,
    /// Precision over folds.
    pub precision: MeanStd,
    /// Recall over folds.
    pub recall: MeanStd,
    /// F1 of the test counts pooled over every test scene.
    pub pooled_f1: f64,
    /// 95 % percentile bootstrap interval of the pooled F1, resampling test scenes.
    pub pooled_f1_ci: [f64; 2],
    /// Predicted positives over true positives on the test scenes (≫ 1 or ≪ 1: degenerate).
    pub predicted_over_true: f64,
    /// Why this operating point is degenerate, if it is: predicts (nearly) nothing or
    /// (nearly) everything.
    pub degenerate: Option<String>,
    /// Detection-level scores at this point, over folds and pooled over test rooms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection: Option<DetectionSummary>,
}

/// A method × affordance's detection-level scores at one operating point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionSummary {
    /// F1 over folds.
    pub f1: MeanStd,
    /// Precision over folds.
    pub precision: MeanStd,
    /// Recall over folds.
    pub recall: MeanStd,
    /// F1 of the counts pooled over every test room.
    pub pooled_f1: f64,
    /// Its 95 % percentile bootstrap interval, resampling rooms.
    pub pooled_f1_ci: [f64; 2],
    /// Labelled regions (that hold a pose) in the test rooms.
    pub regions: u64,
    /// Detections after NMS in the test rooms.
    pub detections: u64,
    /// Label boxes holding no pose, left out.
    pub unreached_regions: u64,
}

/// Bootstrap resamples of the per-scene interval.
pub const BOOTSTRAP_RESAMPLES: u32 = 2000;

/// F1 of the test counts of `scenes[i]` for the given indices, pooled.
fn pooled_f1_of(scenes: &[SceneCounts], idx: impl Iterator<Item = usize>) -> f64 {
    let (mut tp, mut fp, mut fn_) = (0, 0, 0);
    for i in idx {
        tp += scenes[i].tp;
        fp += scenes[i].fp;
        fn_ += scenes[i].fn_;
    }
    Prf::from_table(tp, fp, fn_).f1
}

/// [`BOOTSTRAP_RESAMPLES`] resamples (with replacement) of `n` scenes, the same for every call
/// (a fixed seed), so two models' intervals resample the same rooms.
fn bootstrap_resamples(n: usize) -> impl Iterator<Item = Vec<usize>> {
    let mut rng = crate::core::rng::Rng::new(0xb007);
    (0..BOOTSTRAP_RESAMPLES).map(move |_| (0..n).map(|_| rng.below(n as u64) as usize).collect())
}

/// The 2.5 % and 97.5 % percentiles of `v` (sorted here).
fn interval95(mut v: Vec<f64>) -> [f64; 2] {
    v.sort_unstable_by(f64::total_cmp);
    let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
    [q(0.025), q(0.975)]
}

/// The pooled F1 and its 95 % percentile bootstrap interval over scenes (deterministic: a
/// fixed seed). A resample whose rooms hold no positive has no F1 (it would count as a perfect
/// 1 when nothing is predicted) and is left out of the interval, so the interval is
/// conditional on the resample holding positives; when none does, it is the point.
pub fn pooled_f1_ci(scenes: &[SceneCounts]) -> (f64, [f64; 2]) {
    let n = scenes.len();
    let point = pooled_f1_of(scenes, 0..n);
    if n < 2 {
        return (point, [point, point]);
    }
    let v: Vec<f64> = bootstrap_resamples(n)
        .filter(|picks| picks.iter().any(|&i| scenes[i].tp + scenes[i].fn_ > 0))
        .map(|picks| pooled_f1_of(scenes, picks.into_iter()))
        .collect();
    if v.is_empty() {
        return (point, [point, point]);
    }
    (point, interval95(v))
}

/// Two models compared on the same test scenes: the difference of their pooled F1 with a
/// paired bootstrap (both resampled with the same rooms, so room difficulty cancels).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairedF1 {
    /// Pooled F1 of the first model minus the second's.
    pub delta: f64,
    /// 95 % percentile interval of the difference over room resamples.
    pub ci: [f64; 2],
    /// The share of resamples in which the first model's pooled F1 is higher.
    pub first_better: f64,
    /// Test scenes compared.
    pub scenes: usize,
}

/// [`PairedF1`] of `a` against `b`; `None` unless both hold the same test scenes (by name,
/// each once) — models of different splits are not paired.
pub fn paired_f1(a: &[SceneCounts], b: &[SceneCounts]) -> Option<PairedF1> {
    let mut b_sorted: Vec<&SceneCounts> = b.iter().collect();
    b_sorted.sort_by(|x, y| x.scene.cmp(&y.scene));
    let mut a_sorted: Vec<&SceneCounts> = a.iter().collect();
    a_sorted.sort_by(|x, y| x.scene.cmp(&y.scene));
    let same = a_sorted.len() == b_sorted.len()
        && a_sorted
            .iter()
            .zip(&b_sorted)
            .all(|(x, y)| x.scene == y.scene)
        && a_sorted.windows(2).all(|w| w[0].scene != w[1].scene);
    if !same || a_sorted.is_empty() {
        return None;
    }
    let a: Vec<SceneCounts> = a_sorted.into_iter().cloned().collect();
    let b: Vec<SceneCounts> = b_sorted.into_iter().cloned().collect();
    let n = a.len();
    let delta = pooled_f1_of(&a, 0..n) - pooled_f1_of(&b, 0..n);
    if n < 2 {
        return Some(PairedF1 {
            delta,
            ci: [delta, delta],
            first_better: f64::from(u8::from(delta > 0.0)),
            scenes: n,
        });
    }
    // As in [`pooled_f1_ci`], resamples without a positive have no F1 and are left out.
    let d: Vec<f64> = bootstrap_resamples(n)
        .filter(|p| p.iter().any(|&i| a[i].tp + a[i].fn_ > 0))
        .map(|p| pooled_f1_of(&a, p.iter().copied()) - pooled_f1_of(&b, p.into_iter()))
        .collect();
    if d.is_empty() {
        return Some(PairedF1 {
            delta,
            ci: [delta, delta],
            first_better: f64::from(u8::from(delta > 0.0)),
            scenes: n,
        });
    }
    let first_better = d.iter().filter(|x| **x > 0.0).count() as f64 / d.len() as f64;
    Some(PairedF1 {
        delta,
        ci: interval95(d),
        first_better,
        scenes: n,
    })
}

/// One method × affordance over its folds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The train stage.
    pub name: String,
    /// Method.
    pub method: Method,
    /// Affordance.
    pub affordance: Affordance,
    /// Folds.
    pub folds: u32,
    /// Precision.
    pub precision: MeanStd,
    /// Recall.
    pub recall: MeanStd,
    /// F1.
    pub f1: MeanStd,
    /// Average precision.
    pub average_precision: MeanStd,
    /// Both operating points.
    pub points: Vec<PointSummary>,
    /// Folds whose model did not converge.
    pub not_converged: u32,
}

/// `evaluation.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Format version.
    pub format: u32,
    /// Methods in the order wired.
    pub methods: Vec<Method>,
    /// Train stages in the order wired, with their methods.
    pub runs: Vec<(String, Method)>,
    /// Affordances.
    pub affordances: Vec<Affordance>,
    /// Features per pose.
    pub features: usize,
    /// Per model.
    pub folds: Vec<FoldResult>,
    /// Per method × affordance.
    pub summary: Vec<Summary>,
    /// The NMS and match tolerances of the detection-level scores.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection: Option<DetectionMatch>,
    /// The skeleton file (JSON) each affordance's features placed, as featurise recorded it in
    /// the shards: what the report draws.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub skeletons: BTreeMap<Affordance, serde_json::Value>,
    /// The featurise settings each affordance's shards record (their `affmap.features`
    /// metadata less the scene, the skeleton and the per-column lists: torso height, headings,
    /// levels, stride, distance lookup, normal cube): what the report's departures read.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub featurise: BTreeMap<Affordance, serde_json::Value>,
    /// The final models on each source the split held out (`split`'s `test_sources`), in the
    /// order the split names them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub held_out: Vec<HeldOutEvaluation>,
}

/// Every final model (trained and selected on the folds' scenes only) on the scenes of one
/// dataset source the split held out: scores across sources (train on `synthetic`, test on
/// `office`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldOutEvaluation {
    /// The source's name.
    pub source: String,
    /// Its scenes.
    pub scenes: Vec<String>,
    /// Per train stage × affordance: the final model's result (`fold` is the final model's,
    /// `test_scenes` the source's scenes).
    pub results: Vec<FoldResult>,
    /// Per train stage × affordance, as over folds (one "fold": the standard deviations are
    /// NaN; the pooled F1's interval resamples the source's rooms).
    pub summary: Vec<Summary>,
}

impl Evaluation {
    /// Read `evaluation.json` from an evaluate output directory.
    ///
    /// # Errors
    /// When missing or malformed.
    pub fn read(dir: &std::path::Path) -> Result<Self, StageError> {
        let p = dir.join("evaluation.json");
        let text = std::fs::read_to_string(&p).map_err(|e| StageError::io("read", &p, e))?;
        serde_json::from_str(&text).map_err(|e| StageError::invalid_input(&p, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counts(scene: &str, tp: u64, fp: u64, fn_: u64) -> SceneCounts {
        SceneCounts {
            scene: scene.to_owned(),
            tp,
            fp,
            fn_,
        }
    }

    /// Resamples drawing only rooms without positives have no F1: counted as 1 (nothing
    /// predicted, nothing to find) they would stretch the interval to 1.
    #[test]
    fn the_bootstrap_leaves_out_resamples_without_positives() {
        let scenes = [
            counts("a", 1, 0, 1),
            counts("b", 0, 0, 0),
            counts("c", 0, 0, 0),
        ];
        let (f1, ci) = pooled_f1_ci(&scenes);
        assert!((f1 - 2.0 / 3.0).abs() < 1e-12);
        assert!(
            (ci[0] - 2.0 / 3.0).abs() < 1e-12 && (ci[1] - 2.0 / 3.0).abs() < 1e-12,
            "{ci:?}"
        );
        // A false positive in a room without positives does count where it is drawn.
        let scenes = [
            counts("a", 1, 0, 1),
            counts("b", 0, 2, 0),
            counts("c", 0, 0, 0),
        ];
        let (_, ci) = pooled_f1_ci(&scenes);
        assert!(ci[1] <= 2.0 / 3.0 + 1e-12 && ci[0] < 2.0 / 3.0, "{ci:?}");
        // No positive anywhere: the interval is the point.
        let none = [counts("a", 0, 1, 0), counts("b", 0, 0, 0)];
        assert_eq!(pooled_f1_ci(&none), (0.0, [0.0, 0.0]));
        let p = paired_f1(&scenes, &scenes).unwrap();
        assert_eq!((p.delta, p.ci), (0.0, [0.0, 0.0]));
    }
}
