//! The training methods — the F1-optimised S-SVM and the baselines of the S-SVM paper's Table 3,
//! a tuned plain SVM and the second paper's Gaussian likelihood model — with their
//! hyper-parameter grids, validation-based selection and threshold rules.
//!
//! | method | trains | hyper-parameters (default grid) | threshold (default) |
//! |---|---|---|---|
//! | `ssvm_f1` | structural SVM, contingency loss (F1), solved to its gap ε | C ∈ {0.01, 0.1, …, 1000} | validation F1 |
//! | `linear_svm_tuned` | SVM, one cost | C ∈ {0.01, 0.1, 1} | validation F1 |
//! | `random_undersampling` | SVM on all positives + r·n₊ random negatives | r ∈ {1, 3, 10, 30} × C | zero |
//! | `focused_resampling` | SVM on all positives + the r·n₊ negatives an initial SVM scores highest (nearest the boundary) | r × C | zero |
//! | `z_svm` | SVM, then positive support vectors' weight × z | z ∈ 1…1000 (73 log steps) × C | zero |
//! | `different_cost` | SVM with C₊ / C₋ = n₋ / n₊ | C₋ = C | zero |
//! | `gaussian` | per-joint N(μ_i, σ_i) of distances on positives × collision probability | — | validation F1 |
//!
//! Every choice (hyper-parameters, tuned thresholds) is made on validation F1 — by default
//! (`selection = "rotated"`, [`Selection`]) on scores pooled over every training scene of the
//! fold, each scored by candidates trained without it (`rotations` groups, default 3), the
//! model being the mean of the selected candidate's rotation models; or (`selection = "holdout"`) on the
//! split's validation scenes alone, as the papers do — once per threshold rule, so every model has both operating points under the same rules:
//! "zero", the paper's decision rule (score > 0, eq. 11), with the hyper-parameters that are
//! best at it, and "validation_f1", the validation-F1-best threshold with the hyper-parameters
//! best at theirs. The `threshold` param (default per method, the column above) picks the
//! primary point, the one maps and search use; evaluate and the report show both. A selected
//! value at the edge of its grid is recorded (`at_grid_edge`). The S-SVM is the solution of its
//! QP at each C (certified to ε), or with `iterate = "validation_best"` ([`IterateRule`]) the
//! cutting-plane iterate best on validation, as the paper keeps it; its `formulation` ([`Formulation`]:
//! one slack pooled or per scene as in eq. 6, bias, standardisation) is recorded in the model's
//! params. The SVM baselines solve their QP by dual coordinate descent ([`dcd`]: to the
//! projected-gradient spread `svm_epsilon`, at most `svm_max_epochs` sweeps) or, with
//! `svm_solver = { cutting_plane_gap = g }`, by cutting planes to a certified relative duality
//! gap g ([`super::hinge_cp`]; the choice for the different-cost SVM, whose class costs leave
//! the dual solver at its cap far from the optimum).

use std::collections::BTreeMap;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::boosting::{Boosted, BoostingParams};
use super::contingency::TableLoss;
use super::data::{Examples, Matrix, RawLinear, Standardiser};
use super::dcd::{self, DcdSettings};
use super::logistic;
use super::metrics::{Prf, best_f1_threshold, prf_at};
use super::ranks::Net;
use super::ssvm::{self, Iterate, SsvmSettings, Stop, dot};
use crate::core::rng::Rng;

/// A training method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The F1-optimised structural SVM.
    SsvmF1,
    /// A plain linear SVM with its threshold tuned on validation.
    LinearSvmTuned,
    /// Random undersampling of negatives.
    RandomUndersampling,
    /// Focused resampling near an initial SVM's boundary.
    FocusedResampling,
    /// Z-SVM.
    ZSvm,
    /// Different costs per class.
    DifferentCost,
    /// The Gaussian likelihood model.
    Gaussian,
    /// L2-regularised logistic regression: the plug-in route (a probability estimate with the
    /// F1-best threshold). Not in the papers.
    LogisticRegression,
    /// Gradient-boosted trees (logistic loss): the nonlinear reference. Not in the papers.
    GradientBoosting,
}

impl Method {
    /// Every method, in report order.
    pub const ALL: [Method; 9] = [
        Method::SsvmF1,
        Method::LinearSvmTuned,
        Method::RandomUndersampling,
        Method::FocusedResampling,
        Method::ZSvm,
        Method::DifferentCost,
        Method::Gaussian,
        Method::LogisticRegression,
        Method::GradientBoosting,
    ];
    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Method::SsvmF1 => "ssvm_f1",
            Method::LinearSvmTuned => "linear_svm_tuned",
            Method::RandomUndersampling => "random_undersampling",
            Method::FocusedResampling => "focused_resampling",
            Method::ZSvm => "z_svm",
            Method::DifferentCost => "different_cost",
            Method::Gaussian => "gaussian",
            Method::LogisticRegression => "logistic_regression",
            Method::GradientBoosting => "gradient_boosting",
        }
    }
    /// The default threshold rule.
    pub fn default_threshold(self) -> ThresholdRule {
        match self {
            Method::SsvmF1
            | Method::LinearSvmTuned
            | Method::Gaussian
            | Method::LogisticRegression
            | Method::GradientBoosting => ThresholdRule::ValidationF1,
            _ => ThresholdRule::Zero,
        }
    }
}

/// How the decision offset is set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThresholdRule {
    /// Positive where score > 0: the method's own rule.
    Zero,
    /// The F1-best threshold on the validation scenes.
    ValidationF1,
}

impl ThresholdRule {
    /// Both rules, in the order operating points are kept.
    pub const BOTH: [ThresholdRule; 2] = [ThresholdRule::Zero, ThresholdRule::ValidationF1];
    /// This rule's place in [`Self::BOTH`] (and in a model's operating points).
    pub fn index(self) -> usize {
        usize::from(self == ThresholdRule::ValidationF1)
    }
    /// Its name in files (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            ThresholdRule::Zero => "zero",
            ThresholdRule::ValidationF1 => "validation_f1",
        }
    }
}

/// The `train` stage's params: the method and its settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodParams {
    /// The method.
    pub method: Method,
    /// Affordances to train (default: every affordance of the split).
    #[serde(default)]
    pub affordances: Option<Vec<crate::core::affordance::Affordance>>,
    /// Set by the engine on a part of a train stage cut per affordance (`[tasks]
    /// split_parts`): train only this one of the affordances the stage would train (nothing
    /// when the split lacks it). Not written into models.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<crate::core::affordance::Affordance>,
    /// Folds to train (default: all).
    #[serde(default)]
    pub folds: Option<Vec<u32>>,
    /// Feature groups used.
    #[serde(default)]
    pub features: super::data::FeatureGroups,
    /// Seed (solver order, undersampling).
    #[serde(default = "d_seed")]
    pub seed: u64,
    /// C values tried (S-SVM: the structural C; SVMs: the per-example cost).
    #[serde(default)]
    pub c_grid: Option<Vec<f64>>,
    /// Negatives per positive tried (undersampling, focused resampling).
    #[serde(default)]
    pub ratio_grid: Option<Vec<f64>>,
    /// z values tried (Z-SVM).
    #[serde(default)]
    pub z_grid: Option<Vec<f64>>,
    /// The threshold rule (default per method).
    #[serde(default)]
    pub threshold: Option<ThresholdRule>,
    /// The S-SVM's loss.
    #[serde(default = "d_loss")]
    pub loss: TableLoss,
    /// The S-SVM's ε.
    #[serde(default = "d_eps")]
    pub epsilon: f64,
    /// The S-SVM's iteration cap.
    #[serde(default = "d_iters")]
    pub max_iterations: u32,
    /// The S-SVM drops a plane after this many iterations with α = 0.
    #[serde(default = "d_drop")]
    pub drop_after: u32,
    /// The SVM solver's ε (projected-gradient spread).
    #[serde(default = "d_dcd_eps")]
    pub svm_epsilon: f64,
    /// The SVM solver's sweep cap (dual coordinate descent) or iteration cap (cutting planes).
    #[serde(default = "d_epochs")]
    pub svm_max_epochs: u32,
    /// The linear SVM's solver: unset, dual coordinate descent to the projected-gradient
    /// spread `svm_epsilon` ([`super::dcd`]); `{ cutting_plane_gap = g }`, cutting planes in
    /// the primal to the certified relative duality gap g ([`super::hinge_cp`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub svm_solver: Option<SvmSolver>,
    /// Whether the C paths of one affordance's folds and rotations train side by side, one
    /// read of the examples per cutting-plane round serving them all ([`train_lockstep`]; the
    /// same bits either way). Applies to the S-SVM and to the tuned and the different-cost SVM
    /// under `svm_solver`. Unset: on for the S-SVM, off for the cutting-plane SVMs, whose own
    /// per-path work between passes (line search, violators' sums) is larger, so that on the
    /// development machine sharing the reads did not pay (docs/learning.md's measurements); a
    /// store whose reads are slow (spill files on a disk the page cache cannot hold) is where
    /// it may.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lockstep: Option<bool>,
    /// Linear methods: whether the normal cube's values are standardised on the training rows
    /// like the other features (unset: yes) or keep their scale (`false`: the components in
    /// [−1, 1], as the hat columns do). Each normal column is non-zero at a few per cent of the
    /// poses, so standardising multiplies it by up to hundreds and the solvers' problems
    /// become badly conditioned at the paper's 3 000 columns (docs/learning.md's measurements).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_normals: Option<bool>,
    /// The Gaussian model's smallest σ, metres.
    #[serde(default = "d_sigma")]
    pub min_sigma_m: f64,
    /// Expand the distance features into a hat basis at these knots (linear methods only;
    /// see [`super::data::HatExpansion`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expand: Option<super::data::HatExpansion>,
    /// How hyper-parameters and thresholds are selected (see [`Selection`]).
    #[serde(default = "d_selection")]
    pub selection: Selection,
    /// Rotations of `selection = "rotated"`: the fold's training scenes are dealt into this many
    /// groups, each validated once by models trained on the others.
    #[serde(default = "d_rotations")]
    pub rotations: u32,
    /// Gradient boosting's settings (default: [`BoostingParams::default`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gbt: Option<BoostingParams>,
    /// The S-SVM's formulation (default: [`Formulation::default`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formulation: Option<Formulation>,
    /// Which of the S-SVM's iterates a C contributes (see [`IterateRule`]; unset: its
    /// solution, the converged optimum).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterate: Option<IterateRule>,
    /// Also train a final model per affordance (the train stage's `<affordance>/final.json`):
    /// on every labelled scene of the split, with the hyper-parameters the folds chose and its
    /// threshold set by rotated selection over those scenes; `affordance_map` maps a scene
    /// outside every fold with it. Default true.
    #[serde(default = "d_true")]
    pub final_model: bool,
    /// At most this many times per grid edge, the stage extends a grid (`c_grid`,
    /// `ratio_grid`, `z_grid`) by one value past the edge some fold's choice sits at, and
    /// trains the folds again ([`super::widening`]); 0: the grids as given. Default 2.
    #[serde(default = "d_widen")]
    pub widen_grids: u32,
}

fn d_widen() -> u32 {
    2
}

/// The S-SVM's formulation: where the loss is measured, whether Ψ has a bias feature, and
/// whether features are standardised. The default is the project's form; the paper's eq. 6 is
/// `slack = "per_scene"` (the paper does not say whether it used a bias or scaled features).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Formulation {
    /// `pooled` (one slack, F1 of all training poses) or `per_scene` (one slack per training
    /// scene, the mean of the scenes' F1 losses: eq. 6).
    pub slack: ssvm::Slack,
    /// A bias feature 1 appended to every pose (its weight regularised like the others).
    pub bias: bool,
    /// Features standardised on the training rows (false: raw metres, 0/1 and normal
    /// components).
    pub standardise: bool,
}

impl Default for Formulation {
    fn default() -> Self {
        Self {
            slack: ssvm::Slack::Pooled,
            bias: true,
            standardise: true,
        }
    }
}

fn d_true() -> bool {
    true
}

/// Which of the S-SVM's cutting-plane iterates a candidate C contributes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IterateRule {
    /// The solution of the QP at that C, certified to ε (the converged optimum).
    Solution,
    /// The S-SVM paper's protocol (section IV): every iterate's w (the best point w_b after
    /// each working-set solve, iteration 0 the path's start at that C) is scored on
    /// validation, and the one best on validation F1 is used — per threshold rule, so both
    /// operating points choose their (C, iteration) alike. Under rotated selection iterate t of
    /// a C is each rotation's w_b after t iterations (its solution where it converged sooner),
    /// and the model the mean of the rotations' iterates t. The converged optimum's figures
    /// stay in each candidate (`validation_zero`, `validation_tuned`), the selected iterate's
    /// beside them ([`Candidate::iterates`]).
    ValidationBest,
}

impl IterateRule {
    /// Its name in files (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            IterateRule::Solution => "solution",
            IterateRule::ValidationBest => "validation_best",
        }
    }
}

/// How a fold's hyper-parameters and thresholds are selected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// On the split's validation scenes (1–2 rooms of a small dataset); the model is trained on
    /// the fold's other training scenes.
    Holdout,
    /// Validation rotated over every training scene of the fold: the scenes (the split's
    /// training and validation parts) are dealt into `rotations` groups stratified by the
    /// affordance's positives; each group is scored by the candidates trained on the others,
    /// and every choice is made on the scores pooled over all groups. The model of a linear
    /// method is the mean of the selected candidate's rotation models (one linear model), which
    /// keeps the pooled threshold; the Gaussian model is refitted on all training scenes.
    Rotated,
}

impl Selection {
    /// The selection of files written before selection was recorded (serde default).
    pub fn recorded_default() -> Self {
        Selection::Holdout
    }
}

fn d_seed() -> u64 {
    1
}
fn d_loss() -> TableLoss {
    TableLoss::F1
}
fn d_eps() -> f64 {
    1e-3
}
fn d_iters() -> u32 {
    1000
}
fn d_drop() -> u32 {
    20
}
fn d_dcd_eps() -> f64 {
    0.1
}
fn d_epochs() -> u32 {
    1000
}
fn d_sigma() -> f64 {
    0.01
}
fn d_selection() -> Selection {
    Selection::Rotated
}
fn d_rotations() -> u32 {
    3
}

impl MethodParams {
    /// Defaults for `method`.
    pub fn new(method: Method) -> Self {
        Self {
            method,
            affordances: None,
            part: None,
            folds: None,
            features: super::data::FeatureGroups::ALL,
            seed: d_seed(),
            c_grid: None,
            ratio_grid: None,
            z_grid: None,
            threshold: None,
            loss: d_loss(),
            epsilon: d_eps(),
            max_iterations: d_iters(),
            drop_after: d_drop(),
            svm_epsilon: d_dcd_eps(),
            svm_max_epochs: d_epochs(),
            svm_solver: None,
            lockstep: None,
            scale_normals: None,
            min_sigma_m: d_sigma(),
            expand: None,
            selection: d_selection(),
            rotations: d_rotations(),
            gbt: None,
            formulation: None,
            iterate: None,
            final_model: true,
            widen_grids: d_widen(),
        }
    }
}

impl MethodParams {
    /// Check every value.
    ///
    /// # Errors
    /// A [`pipeline::ParamError`] naming the key.
    pub fn validate(&self) -> Result<(), pipeline::ParamError> {
        use pipeline::ParamError;
        let m = self.method;
        if let (Some(a), Some(set)) = (self.part, &self.affordances)
            && !set.contains(&a)
        {
            return Err(ParamError::invalid(
                "part",
                a.name(),
                "must be one of `affordances` (the engine sets it when it cuts the stage)",
            ));
        }
        let grid = |key: &str, g: &Option<Vec<f64>>, lo: f64, applies: &[Method]| {
            if let Some(v) = g {
                if !applies.contains(&m) {
                    return Err(ParamError::invalid(
                        key,
                        v,
                        &format!(
                            "applies to {} only, not {}",
                            applies
                                .iter()
                                .map(|a| a.name())
                                .collect::<Vec<_>>()
                                .join(", "),
                            m.name()
                        ),
                    ));
                }
                if v.is_empty() || v.iter().any(|x| !(x.is_finite() && *x > lo)) {
                    return Err(ParamError::invalid(
                        key,
                        v,
                        &format!("must be a non-empty list of numbers > {lo}"),
                    ));
                }
            }
            Ok(())
        };
        use Method::*;
        grid(
            "c_grid",
            &self.c_grid,
            0.0,
            &[
                SsvmF1,
                LinearSvmTuned,
                RandomUndersampling,
                FocusedResampling,
                ZSvm,
                DifferentCost,
                LogisticRegression,
            ],
        )?;
        grid(
            "ratio_grid",
            &self.ratio_grid,
            0.0,
            &[RandomUndersampling, FocusedResampling],
        )?;
        grid("z_grid", &self.z_grid, 0.0, &[ZSvm])?;
        if let TableLoss::FBeta { beta } = self.loss {
            ParamError::check_positive("loss.beta", beta, "")?;
        }
        for (k, v) in [
            ("epsilon", self.epsilon),
            ("svm_epsilon", self.svm_epsilon),
            ("min_sigma_m", self.min_sigma_m),
        ] {
            ParamError::check_positive(k, v, "")?;
        }
        if let Some(SvmSolver { cutting_plane_gap }) = &self.svm_solver {
            ParamError::check_within(
                "svm_solver.cutting_plane_gap",
                *cutting_plane_gap,
                pipeline::Bound::Open(0.0),
                pipeline::Bound::Open(1.0),
                "",
            )?;
        }
        if self.lockstep == Some(true) && !has_paths(self) {
            return Err(ParamError::invalid(
                "lockstep",
                true,
                &format!(
                    "applies to ssvm_f1, and to linear_svm_tuned and different_cost with \
                     `svm_solver` set (their C paths), not {}{}",
                    m.name(),
                    if matches!(m, LinearSvmTuned | DifferentCost) {
                        " solved by dual coordinate descent"
                    } else {
                        ""
                    }
                ),
            ));
        }
        // Every S-SVM iteration keeps its trace row, its cutting plane and its iterate.
        ParamError::check_range(
            "max_iterations",
            self.max_iterations,
            1,
            100_000,
            " (each iteration keeps its plane and iterate in memory)",
        )?;
        ParamError::check_range("svm_max_epochs", self.svm_max_epochs, 1, 1_000_000, "")?;
        ParamError::check_range(
            "rotations",
            self.rotations,
            2,
            100,
            " (each rotation trains every candidate once)",
        )?;
        let f = self.features;
        if !(f.distance || f.collision || f.normals) {
            return Err(ParamError::invalid(
                "features",
                f,
                "must select at least one group",
            ));
        }
        if let Some(g) = &self.gbt {
            if m != GradientBoosting {
                return Err(ParamError::invalid(
                    "gbt",
                    g,
                    &format!("applies to gradient_boosting, not {}", m.name()),
                ));
            }
            g.validate()?;
        }
        if let Some(sn) = self.scale_normals {
            if m == Gaussian || m == GradientBoosting {
                return Err(ParamError::invalid(
                    "scale_normals",
                    sn,
                    &format!(
                        "applies to the linear methods, not {} (which does not standardise)",
                        m.name()
                    ),
                ));
            }
            if !self.features.normals {
                return Err(ParamError::invalid(
                    "scale_normals",
                    sn,
                    "needs the normal features (`features.normals = true`)",
                ));
            }
        }
        if let Some(fm) = &self.formulation
            && m != SsvmF1
        {
            return Err(ParamError::invalid(
                "formulation",
                fm,
                &format!("applies to ssvm_f1, not {}", m.name()),
            ));
        }
        if let Some(r) = self.iterate
            && m != SsvmF1
        {
            return Err(ParamError::invalid(
                "iterate",
                r.name(),
                &format!(
                    "applies to ssvm_f1 (its cutting-plane iterates), not {}",
                    m.name()
                ),
            ));
        }
        if let Some(e) = &self.expand {
            if m == Gaussian || m == GradientBoosting {
                return Err(ParamError::invalid(
                    "expand",
                    e,
                    &format!(
                        "applies to the linear methods, not {} (which needs no expansion)",
                        m.name()
                    ),
                ));
            }
            if !f.distance {
                return Err(ParamError::invalid(
                    "expand",
                    e,
                    "expands the distance features, which `features` leaves out",
                ));
            }
            e.validate().map_err(|msg| {
                ParamError::invalid("expand.distance_knots_m", &e.distance_knots_m, &msg)
            })?;
        }
        if m == Gaussian && !f.distance {
            return Err(ParamError::invalid(
                "features.distance",
                false,
                "the Gaussian model needs the distance features",
            ));
        }
        Ok(())
    }
    /// Fill in every default that depends on the method, so that the params say what runs
    /// and the cache key holds it ([`pipeline::Stage::checked_params`]): the grids the
    /// method searches, its threshold rule, the boosting settings and the S-SVM's
    /// formulation. Params of other methods stay unset.
    #[must_use]
    pub fn resolved(mut self) -> Self {
        use Method::*;
        let m = self.method;
        if !matches!(m, Gaussian | GradientBoosting) {
            self.c_grid = Some(self.c_grid(m));
        }
        if matches!(m, RandomUndersampling | FocusedResampling) {
            self.ratio_grid = Some(self.ratio_grid());
        }
        if m == ZSvm {
            self.z_grid = Some(self.z_grid());
        }
        self.threshold = Some(self.threshold.unwrap_or(m.default_threshold()));
        if m == GradientBoosting {
            self.gbt = Some(self.gbt.unwrap_or_default());
        }
        if m == SsvmF1 {
            self.formulation = Some(self.formulation());
        }
        self
    }
    /// Whether the S-SVM selects its iterate on validation ([`IterateRule::ValidationBest`]).
    pub fn iterate_on_validation(&self) -> bool {
        self.iterate == Some(IterateRule::ValidationBest)
    }
    /// The S-SVM's formulation in effect.
    pub fn formulation(&self) -> Formulation {
        self.formulation.unwrap_or_default()
    }
    /// The C grid in effect.
    pub fn c_grid(&self, m: Method) -> Vec<f64> {
        self.c_grid.clone().unwrap_or_else(|| match m {
            Method::SsvmF1 => vec![0.01, 0.1, 1.0, 10.0, 100.0, 1000.0],
            Method::Gaussian | Method::GradientBoosting => vec![],
            Method::LogisticRegression => vec![0.001, 0.01, 0.1, 1.0, 10.0, 100.0],
            _ => vec![0.01, 0.1, 1.0],
        })
    }
    /// The ratio grid in effect.
    pub fn ratio_grid(&self) -> Vec<f64> {
        self.ratio_grid
            .clone()
            .unwrap_or_else(|| vec![1.0, 3.0, 10.0, 30.0])
    }
    /// The z grid in effect.
    pub fn z_grid(&self) -> Vec<f64> {
        // 24 steps per decade: fine enough that the predicted-positive count at score > 0
        // moves through the operating range rather than jumping across it.
        self.z_grid.clone().unwrap_or_else(|| {
            (0..73)
                .map(|k| 10f64.powf(3.0 * f64::from(k) / 72.0))
                .collect()
        })
    }
}

/// The Gaussian likelihood model of the object-search paper (eqs. 6–7), on raw features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GaussianModel {
    /// Columns of the distance features.
    pub dist_cols: Vec<usize>,
    /// Columns of the collision features.
    pub coll_cols: Vec<usize>,
    /// Per-joint means (m).
    pub mu: Vec<f64>,
    /// Per-joint standard deviations (m).
    pub sigma: Vec<f64>,
}

/// The log of eq. 7 where P(C|X) = 0 (every joint collides).
pub const LOG_ZERO: f64 = -1e30;

impl GaussianModel {
    /// ln P(A | X, λ) = ln P(C | X) + Σ ln N(d_i; μ_i, σ_i).
    pub fn score(&self, row: &[f32]) -> f64 {
        let n = self.coll_cols.len().max(1) as f64;
        let c: f64 = self.coll_cols.iter().map(|&j| f64::from(row[j])).sum();
        let pc = 1.0 - c / n;
        if pc <= 0.0 {
            return LOG_ZERO;
        }
        let mut ll = pc.ln();
        for ((&j, mu), sd) in self.dist_cols.iter().zip(&self.mu).zip(&self.sigma) {
            let e = (f64::from(row[j]) - mu) / sd;
            ll += -0.5 * e * e - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        }
        ll
    }
}

/// A trained scoring function.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Scorer {
    /// A linear model on raw features (standardisation folded in).
    Linear {
        /// s(x) = c + v·x, x the raw features (expanded by `expand` first when present).
        raw: RawLinear,
        /// The same model in the standardised space, bias last.
        w_standardised: Vec<f64>,
        /// The feature expansion the model was trained on.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        expand: Option<super::data::HatPlan>,
    },
    /// The Gaussian likelihood model.
    Gaussian(GaussianModel),
    /// Gradient-boosted trees on raw features: the mean log-odds of the members (rotated
    /// selection: one ensemble per rotation, as a linear method keeps the mean of its rotation
    /// models).
    Boosted {
        /// The ensembles.
        members: Vec<Boosted>,
    },
}

impl Scorer {
    /// Check what a model file holds before it is used (a boosted ensemble parses).
    ///
    /// # Errors
    /// The reason, for the model file's error.
    pub fn check(&self) -> Result<(), String> {
        match self {
            Scorer::Boosted { members } => {
                if members.is_empty() {
                    return Err("a boosted scorer without members".into());
                }
                members.iter().try_for_each(Boosted::check)
            }
            _ => Ok(()),
        }
    }
    fn linear(w: &[f64], st: &Standardiser, expand: Option<&super::data::HatPlan>) -> Self {
        Scorer::Linear {
            raw: RawLinear::from_standardised(w, st),
            w_standardised: w.to_vec(),
            expand: expand.cloned(),
        }
    }
    /// The mean of linear models (raw-space weights and offsets averaged): one linear model
    /// whose score is the members' mean score; `st` gives its standardised form.
    fn mean_linear(
        members: &[RawLinear],
        st: &Standardiser,
        expand: Option<&super::data::HatPlan>,
    ) -> Self {
        let n = members.len().max(1) as f64;
        let d = st.mean.len();
        let mut v = vec![0.0; d];
        let mut c = 0.0;
        for r in members {
            for (a, b) in v.iter_mut().zip(&r.v) {
                *a += b;
            }
            c += r.c;
        }
        for a in &mut v {
            *a /= n;
        }
        c /= n;
        let raw = RawLinear { v, c };
        Scorer::Linear {
            w_standardised: raw.to_standardised(st),
            raw,
            expand: expand.cloned(),
        }
    }
    /// Scores of `rows` of a matrix of raw features (parallel, deterministic).
    pub fn scores(&self, m: &Matrix, rows: &[u32]) -> Vec<f64> {
        match self {
            Scorer::Linear {
                raw,
                expand: Some(plan),
                ..
            } => raw.scores_expanded(plan, m, rows),
            _ => self.scores_prepared(m, rows),
        }
    }
    /// Scores of `rows` of a matrix already expanded (training's matrix).
    pub fn scores_prepared(&self, m: &Matrix, rows: &[u32]) -> Vec<f64> {
        match self {
            Scorer::Linear { raw, .. } => raw.scores(m, rows),
            Scorer::Gaussian(g) => rows
                .par_iter()
                .map(|&i| m.with_row(i as usize, |r| g.score(r)))
                .collect(),
            Scorer::Boosted { members } => mean_scores(members, m, rows),
        }
    }
}

/// The members' mean log-odds, summed in member order.
fn mean_scores(members: &[Boosted], m: &Matrix, rows: &[u32]) -> Vec<f64> {
    let mut out = vec![0.0; rows.len()];
    for b in members {
        for (o, s) in out.iter_mut().zip(b.scores(m, rows)) {
            *o += s;
        }
    }
    let n = members.len().max(1) as f64;
    for o in &mut out {
        *o /= n;
    }
    out
}

/// One hyper-parameter candidate and how it did on validation, at both operating points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// The hyper-parameters.
    pub hyper: BTreeMap<String, f64>,
    /// Validation P/R/F1 at score > 0 (the paper's rule, eq. 11).
    pub validation_zero: Prf,
    /// Validation P/R/F1 at the validation-F1-best threshold.
    pub validation_tuned: Prf,
    /// That threshold.
    pub tuned_threshold: f64,
    /// Seconds to train it (kept in the artefact's `timings.json`, not in the model file).
    #[serde(skip_serializing, default)]
    pub train_time_s: f64,
    /// Solver iterations (S-SVM cutting-plane iterations; SVM sweeps, summed over its fits).
    pub solver_iterations: u32,
    /// Whether its solver reached its tolerance.
    pub converged: bool,
    /// The linear SVM baselines: the relative duality gap (P(w) − D)/P(w) where the solver
    /// stopped, the largest over its fits — w's objective is certified within this fraction of
    /// the optimum, whichever test stopped the solver.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duality_gap: Option<f64>,
    /// The S-SVM's solution: status, gap, ξ and P(0) (holdout selection; rotated selection
    /// keeps one per rotation in `rotations`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ssvm: Option<SsvmStatus>,
    /// Rotated selection: the candidate's fit in each rotation, in group order (the fields
    /// above are then pooled over the rotations, or summed / all-of for iterations and
    /// convergence).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rotations: Vec<RotationFit>,
    /// The S-SVM under `iterate = "validation_best"` ([`IterateRule::ValidationBest`]): the
    /// iterate of this C best on validation under each threshold rule (the fields above are
    /// its solution's, the converged optimum's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterates: Option<BestIterates>,
}

impl Candidate {
    /// The validation F1 its selection compares under `rule`: the best iterate's where the
    /// S-SVM selects iterates, else its own.
    pub fn selected_f1(&self, rule: ThresholdRule) -> f64 {
        match (&self.iterates, rule) {
            (Some(b), ThresholdRule::Zero) => b.zero.validation.f1,
            (Some(b), ThresholdRule::ValidationF1) => b.tuned.validation.f1,
            (None, ThresholdRule::Zero) => self.validation_zero.f1,
            (None, ThresholdRule::ValidationF1) => self.validation_tuned.f1,
        }
    }
}

/// A C's iterates scored on validation ([`IterateRule::ValidationBest`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestIterates {
    /// Iterates scored: iterations 0 to `scored` − 1 (rotated selection: the longest
    /// rotation's count; a rotation that converged sooner keeps its solution).
    pub scored: u32,
    /// The best at score > 0.
    pub zero: BestIterate,
    /// The best at its validation-F1-best threshold.
    pub tuned: BestIterate,
}

/// One threshold rule's validation-best iterate of a C.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestIterate {
    /// Its iteration (0: the path's start at this C).
    pub iteration: u32,
    /// The threshold (0 at score > 0).
    pub threshold: f64,
    /// Validation P/R/F1 there.
    pub validation: Prf,
}

/// One candidate's fit in one rotation of rotated selection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RotationFit {
    /// P/R/F1 on this rotation's validation group at score > 0.
    pub validation_zero: Prf,
    /// P/R/F1 there at this group's own F1-best threshold.
    pub validation_tuned: Prf,
    /// Solver iterations.
    pub solver_iterations: u32,
    /// Whether its solver reached its tolerance.
    pub converged: bool,
    /// The relative duality gap where the SVM solver stopped (see [`Candidate::duality_gap`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duality_gap: Option<f64>,
    /// The S-SVM's solution.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ssvm: Option<SsvmStatus>,
}

/// Rotated selection of the Gaussian model: the selected candidate refitted on all of the fold's
/// training scenes (linear methods use the mean of their rotation models instead).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Refit {
    /// Its hyper-parameters (different cost's derived `c_pos` from all training scenes).
    pub hyper: BTreeMap<String, f64>,
    /// Solver iterations.
    pub solver_iterations: u32,
    /// Whether its solver reached its tolerance.
    pub converged: bool,
    /// The relative duality gap where the SVM solver stopped (see [`Candidate::duality_gap`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duality_gap: Option<f64>,
    /// Seconds to train it (in `timings.json`, not in the model file).
    #[serde(skip_serializing, default)]
    pub train_time_s: f64,
}

/// Where an S-SVM run ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SsvmStatus {
    /// `converged` (gap ≤ ε) or `stopped_at_cap`.
    pub status: Stop,
    /// Cutting-plane iterations.
    pub iterations: u32,
    /// The certified gap (P − bound) / C at the end, loss units.
    pub gap: f64,
    /// P(w) at the solution.
    pub primal: f64,
    /// ξ = R(w) at the solution: the structural bound on the training loss (≥ 1: vacuous).
    pub slack: f64,
    /// P(0) = C·R(0), the objective of w = 0.
    pub primal_at_zero: f64,
    /// ‖w‖ without the bias (standardised space).
    pub w_norm: f64,
}

/// A method's model at one operating point: hyper-parameters selected on validation F1 under
/// one threshold rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatingPoint {
    /// The rule.
    pub rule: ThresholdRule,
    /// The selected hyper-parameters.
    pub hyper: BTreeMap<String, f64>,
    /// Predict positive where score > threshold.
    pub threshold: f64,
    /// Validation P/R/F1 there.
    pub validation: Prf,
    /// Hyper-parameters whose selected value is at an edge of a grid of several values (the
    /// grid may be too narrow there).
    pub at_grid_edge: Vec<String>,
    /// The scoring function.
    pub scorer: Scorer,
}

/// The S-SVM's per-iteration trace.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IterateTrace {
    /// The iterate's statistics.
    #[serde(flatten)]
    pub it: Iterate,
    /// Validation F1 at threshold 0.
    pub validation_f1_zero: f64,
    /// Validation F1 at its best threshold.
    pub validation_f1_tuned: f64,
    /// Predicted positives on validation at threshold 0, over the true count.
    pub validation_predicted_over_true_zero: f64,
}

/// What training a method produced.
#[derive(Debug, Clone)]
pub struct Trained {
    /// The operating point of the method's threshold rule.
    pub primary: OperatingPoint,
    /// Both operating points: [`ThresholdRule::Zero`] first, then [`ThresholdRule::ValidationF1`].
    pub points: Vec<OperatingPoint>,
    /// Every candidate tried.
    pub candidates: Vec<Candidate>,
    /// S-SVM: the iterations of the primary point's C.
    pub trace: Vec<IterateTrace>,
    /// S-SVM: every iteration's w of the primary point's C.
    pub iterates: Vec<Vec<f64>>,
    /// Whether every solver run converged.
    pub converged: bool,
    /// The standardisation of the scorers (fitted on the rows they were trained on).
    pub standardiser: Standardiser,
    /// The primary point's validation scores (pooled over rotations) and labels, for
    /// calibration.
    pub validation_scores: (Vec<f64>, Vec<bool>),
    /// Rotated selection of the Gaussian model: the selected candidates refitted on every
    /// training row.
    pub refits: Vec<Refit>,
    /// Over ranks: the bytes this rank sent selecting (gathering the candidates' validation
    /// scores and labels), of all it sent in the fit (timings only; 0 in one process).
    pub selection_sent_bytes: u64,
}

/// What a candidate's training produced.
enum CandModel {
    /// Weights in the standardised space, bias last.
    Linear(Vec<f64>),
    /// The Gaussian likelihood model (raw features).
    Gaussian(GaussianModel),
    /// Gradient-boosted trees (raw features).
    Boosted(Boosted),
}

/// The Gaussian model's scores of `rows`.
fn gaussian_scores(g: &GaussianModel, m: &Matrix, rows: &[u32]) -> Vec<f64> {
    rows.par_iter()
        .map(|&i| m.with_row(i as usize, |r| g.score(r)))
        .collect()
}

/// A trained candidate.
struct Cand {
    hyper: BTreeMap<String, f64>,
    model: CandModel,
    secs: f64,
    converged: bool,
    iterations: u32,
    /// The SVM solvers' relative duality gap at the end (the largest of its fits').
    gap: Option<f64>,
    ssvm: Option<(SsvmStatus, Vec<Iterate>)>,
}

impl Cand {
    /// Scores of `rows` of the (expanded) training matrix.
    fn scores(&self, m: &Matrix, rows: &[u32], st: &Standardiser) -> Vec<f64> {
        match &self.model {
            CandModel::Linear(w) => RawLinear::from_standardised(w, st).scores(m, rows),
            CandModel::Gaussian(g) => gaussian_scores(g, m, rows),
            CandModel::Boosted(b) => b.scores(m, rows),
        }
    }
    fn scorer(&self, st: &Standardiser, expand: Option<&super::data::HatPlan>) -> Scorer {
        match &self.model {
            CandModel::Linear(w) => Scorer::linear(w, st, expand),
            CandModel::Gaussian(g) => Scorer::Gaussian(g.clone()),
            CandModel::Boosted(b) => Scorer::Boosted {
                members: vec![b.clone()],
            },
        }
    }
    /// The hyper-parameters that name the candidate in its grid ([`grid_key`]).
    fn grid_key(&self) -> BTreeMap<String, f64> {
        grid_key(&self.hyper)
    }
}

/// The hyper-parameters that name a candidate in its grid: `hyper` without the values derived
/// from the data, such as different cost's `c_pos` (which differs between folds).
pub fn grid_key(hyper: &BTreeMap<String, f64>) -> BTreeMap<String, f64> {
    let mut h = hyper.clone();
    h.remove("c_pos");
    // The S-SVM's selected iterate ([`IterateRule::ValidationBest`]) is chosen within a C.
    h.remove("iteration");
    h
}

/// The linear SVM solver of `svm_solver` (see [`MethodParams::svm_solver`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SvmSolver {
    /// Cutting planes to this relative duality gap: P(w) − D ≤ gap·P(w).
    pub cutting_plane_gap: f64,
}

/// How one fit of a candidate ended: solver iterations, convergence, the SVM's certified
/// relative gap, the S-SVM's status.
type Solved = (u32, bool, Option<f64>, Option<SsvmStatus>);

/// The training context shared by the candidates.
pub struct Fold<'a> {
    /// All examples of the affordance.
    pub ex: &'a Examples,
    /// Training rows.
    pub train: &'a [u32],
    /// Validation rows (holdout selection).
    pub validation: &'a [u32],
    /// Standardisation fitted on `train`.
    pub st: &'a Standardiser,
    /// The expansion `ex` was built with, for the exported scorers.
    pub expand: Option<&'a super::data::HatPlan>,
    /// Seed.
    pub seed: u64,
    /// C paths trained ahead in lockstep ([`train_lockstep`]); a fit whose rows,
    /// standardisation (and costs) are there takes its path instead of training it.
    pub paths: Option<&'a LockstepPaths>,
    /// The ranks the examples are dealt over (one process: [`Net::solo`]); `ex` and the rows
    /// are this rank's, and every count, score list and label list a selection reads is
    /// gathered over the ranks in scene order ([`super::ranks`]).
    pub net: Net<'a>,
    /// Linear SVM fits an earlier round of this training kept ([`FitCache`]: a grid widened
    /// past its edge trains the folds again, [`super::widening`]); `None` trains every fit.
    pub reuse: Option<&'a FitCache>,
}

impl Fold<'_> {
    fn labels(&self, rows: &[u32]) -> Vec<bool> {
        rows.iter().map(|&i| self.ex.y[i as usize]).collect()
    }
    /// The labels of `rows` over every rank, in scene order.
    fn labels_all(&self, rows: &[u32]) -> Vec<bool> {
        self.net.concat_bools(self.labels(rows))
    }
    /// Scores of this rank's rows, as every rank's in scene order.
    fn pooled(&self, scores: Vec<f64>) -> Vec<f64> {
        self.net.concat(scores)
    }
    /// (positives, negatives) among `rows` over every rank.
    fn counts(&self, rows: &[u32]) -> (usize, usize) {
        self.ex.counts_over(self.net, rows)
    }
    /// The linear SVM on `rows` at class costs (c_pos, c_neg), or its fit kept in
    /// [`Fold::reuse`] by an earlier round of a widened grid.
    fn svm(&self, rows: &[u32], c_pos: f64, c_neg: f64, p: &MethodParams) -> dcd::DcdFit {
        let Some(reuse) = self.reuse else {
            return self.svm_fresh(rows, c_pos, c_neg, p);
        };
        let key = FitKey {
            rows: self.rows_id_everywhere(rows),
            costs: (c_pos.to_bits(), c_neg.to_bits()),
            seed: self.seed,
        };
        // (The key is the same on every rank, so every rank takes a kept fit or none does.)
        if let Some(fit) = reuse.get(&key, self.st) {
            reuse
                .taken
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            return fit;
        }
        let fit = self.svm_fresh(rows, c_pos, c_neg, p);
        reuse.put(key, self.st, &fit, &self.ex.m, &self.ex.y, rows);
        fit
    }
    /// Which training `rows` (this rank's) are part of, over every rank: each rank's share's
    /// count and hash, gathered, so that two trainings whose shares coincide on one rank (none
    /// of its negatives drawn for either) but not on another are told apart on every rank.
    fn rows_id_everywhere(&self, rows: &[u32]) -> (usize, u64) {
        let mine = rows_id(rows);
        if self.net.size() == 1 {
            return mine;
        }
        use std::hash::{Hash, Hasher};
        let (n, h) = mine;
        let all = self
            .net
            .f64s(&[n as f64, (h >> 32) as f64, (h & 0xffff_ffff) as f64]);
        let mut hs = std::collections::hash_map::DefaultHasher::new();
        for v in all.iter().flatten() {
            v.to_bits().hash(&mut hs);
        }
        (all.iter().map(|v| v[0] as usize).sum(), hs.finish())
    }
    fn svm_fresh(&self, rows: &[u32], c_pos: f64, c_neg: f64, p: &MethodParams) -> dcd::DcdFit {
        if p.svm_solver.is_some() {
            return self.svm_path(rows, c_pos, c_neg, &[1.0], p).remove(0).0;
        }
        let s = DcdSettings {
            c_pos,
            c_neg,
            epsilon: p.svm_epsilon,
            max_epochs: p.svm_max_epochs,
            seed: self.seed,
            shrinking: true,
            example_costs: None,
        };
        dcd::train(&self.ex.m, &self.ex.y, rows, self.st, &s)
    }
    /// Cutting-plane fits at costs `scales[i]`·(c_pos, c_neg), one warm-started path
    /// ([`super::hinge_cp::train_path_on`], over the ranks), in the order of `scales`, each
    /// with its seconds. `p.svm_solver` must be set.
    fn svm_path(
        &self,
        rows: &[u32],
        c_pos: f64,
        c_neg: f64,
        scales: &[f64],
        p: &MethodParams,
    ) -> Vec<(dcd::DcdFit, f64)> {
        let s = DcdSettings {
            c_pos,
            c_neg,
            ..DcdSettings::default()
        };
        self.paths
            .and_then(|x| x.take_cp(rows, self.st, (c_pos, c_neg), scales))
            .unwrap_or_else(|| {
                super::hinge_cp::train_path_on(
                    self.net,
                    &self.ex.m,
                    &self.ex.y,
                    rows,
                    &scene_ranges(self.ex, rows),
                    self.st,
                    &s,
                    scales,
                    cp_settings(p),
                )
            })
            .into_iter()
            .map(|f| {
                (
                    dcd::DcdFit {
                        w: f.w,
                        alpha: Vec::new(),
                        epochs: f.iterations,
                        converged: f.converged,
                        relative_gap: dcd::relative_gap(f.primal, f.dual),
                        positive: Some(f.positive_part),
                    },
                    f.seconds,
                )
            })
            .collect()
    }
    /// An error unless `train` holds positives and negatives and `validation` positives.
    fn check(&self, train: &[u32], validation: &[u32], what: &str) -> Result<(), String> {
        let (tp, tn) = self.counts(train);
        let (vp, _) = self.counts(validation);
        if tp == 0 || tn == 0 || vp == 0 {
            return Err(format!(
                "{what} has {tp} positive and {tn} negative training examples and {vp} positive \
                 validation examples; every part needs positives (and training negatives)"
            ));
        }
        Ok(())
    }
}

/// Train `method` on a fold, selecting everything on its validation rows (holdout selection).
///
/// # Errors
/// When the fold has no positives in training or validation, a solver fails, or the
/// Gaussian model lacks distance features.
pub fn fit(p: &MethodParams, f: &Fold<'_>) -> Result<Trained, String> {
    f.check(f.train, f.validation, "the fold")?;
    let rule = p.threshold.unwrap_or(p.method.default_threshold());
    // What this rank sends in all, and training the candidates.
    let sent = f.net.sent();
    let yv = f.labels_all(f.validation);
    let before = f.net.sent();
    let cands = train_candidates(p, f)?;
    let training_sent = f.net.sent() - before;
    let hypers: Vec<BTreeMap<String, f64>> = cands.iter().map(|c| c.hyper.clone()).collect();
    // Per rule: the candidate, its iterate (validation-best iterate selection) and how it did.
    let (best, mut candidates, primary_scores): (Vec<Chosen>, _, _) = if p.iterate_on_validation() {
        let its = kept_iterates(&cands)?;
        let lens: Vec<usize> = its.iter().map(|x| x.len()).collect();
        let (best, candidates, kept) = select_iterates(
            &yv,
            &hypers,
            &lens,
            rule.index(),
            iterate_batch(f.validation.len()),
            |batch| {
                let raws: Vec<RawLinear> = batch
                    .iter()
                    .map(|&(k, t)| RawLinear::from_standardised(&its[k][t].w, f.st))
                    .collect();
                let models: Vec<(&RawLinear, &[u32])> =
                    raws.iter().map(|r| (r, f.validation)).collect();
                RawLinear::scores_many(&f.ex.m, &models)
                    .into_iter()
                    .map(|s| f.pooled(s))
                    .collect()
            },
        )?;
        let best = best.map(|(k, t, threshold, prf)| Chosen {
            k,
            iteration: Some(t),
            threshold,
            validation: prf,
            scorer: Scorer::linear(&its[k][t as usize].w, f.st, f.expand),
        });
        (Vec::from(best), candidates, kept)
    } else {
        let (best, candidates, kept) = select(&yv, &hypers, rule.index(), |k| {
            f.pooled(cands[k].scores(&f.ex.m, f.validation, f.st))
        })?;
        let best = best.map(|(k, threshold, validation)| Chosen {
            k,
            iteration: None,
            threshold,
            validation,
            scorer: cands[k].scorer(f.st, f.expand),
        });
        (Vec::from(best), candidates, kept)
    };
    for (cd, c) in candidates.iter_mut().zip(&cands) {
        cd.train_time_s = c.secs;
        cd.solver_iterations = c.iterations;
        cd.converged = c.converged;
        cd.duality_gap = c.gap;
        cd.ssvm = c.ssvm.as_ref().map(|x| x.0);
    }
    let mut points = Vec::with_capacity(2);
    for (r, ch) in ThresholdRule::BOTH.into_iter().zip(&best) {
        points.push(ch.point(r, &hypers));
    }
    let primary_k = best[rule.index()].k;
    // The S-SVM's trace: every iteration of the primary point's C, scored on validation.
    let (trace, iterates) = match &cands[primary_k].ssvm {
        Some((_, its)) => (
            trace_on(its, f, f.validation, f.st),
            its.iter().map(|i| i.w.clone()).collect(),
        ),
        None => (vec![], vec![]),
    };
    Ok(Trained {
        primary: points[rule.index()].clone(),
        points,
        candidates,
        trace,
        iterates,
        converged: cands.iter().all(|c| c.converged),
        standardiser: f.st.clone(),
        validation_scores: (primary_scores, yv),
        refits: vec![],
        selection_sent_bytes: f.net.sent() - sent - training_sent,
    })
}

/// The fold's training scenes dealt into `r` groups for rotated selection, stratified by the
/// affordance's positives: scenes by positive count (most first, then by id) dealt in a snake
/// order (0, 1, …, r − 1, r − 1, …, 0, …), so each group gets one of the r scenes richest in
/// positives and the counts stay balanced. Groups keep their scenes in id order.
///
/// # Errors
/// When fewer than `r` scenes hold positives (a group would have none to validate on).
pub fn rotation_groups(scenes: &[(String, u64)], r: usize) -> Result<Vec<Vec<String>>, String> {
    let with = scenes.iter().filter(|s| s.1 > 0).count();
    if with < r {
        return Err(format!(
            "rotated selection with rotations = {r} needs positives in at least {r} of the fold's \
             {} training scenes; {with} have any: lower `rotations` (≥ 2), or use \
             `selection = \"holdout\"`",
            scenes.len()
        ));
    }
    let mut order: Vec<&(String, u64)> = scenes.iter().collect();
    order.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    let mut groups = vec![Vec::new(); r];
    for (i, s) in order.into_iter().enumerate() {
        let (lap, k) = (i / r, i % r);
        let g = if lap % 2 == 0 { k } else { r - 1 - k };
        groups[g].push(s.0.clone());
    }
    for g in &mut groups {
        g.sort();
    }
    Ok(groups)
}

/// Train `method` with rotated selection (see [`Selection::Rotated`]): `groups` are the rows
/// of each validation group (ascending, disjoint), `standardise` fits the standardisation on
/// a set of training rows, `f.train` holds every training row (the groups' union) and
/// `f.st` its standardisation; `f.validation` is not read.
///
/// The model of a selected linear candidate is the mean of its rotation models (one linear
/// model, the mean of their raw-space weights), so the pooled threshold applies to the scores it
/// was chosen on, averaged. The Gaussian model (a density, not a linear score) is refitted on
/// every training row.
///
/// # Errors
/// As [`fit`], for any rotation.
pub fn fit_rotated(
    p: &MethodParams,
    f: &Fold<'_>,
    groups: &[Vec<u32>],
    standardise: &dyn Fn(&[u32]) -> Standardiser,
) -> Result<Trained, String> {
    let rule = p.threshold.unwrap_or(p.method.default_threshold());
    let m = &f.ex.m;
    // Each rotation: train every candidate on the other groups (its models are kept, to score
    // this group when the candidate is selected on: one candidate's scores in memory at a time).
    let mut ys: Vec<Vec<bool>> = Vec::new();
    let mut fits: Vec<Vec<RotationFit>> = Vec::new();
    // Per candidate and rotation: how its fit ended.
    let mut solved: Vec<Vec<Solved>> = Vec::new();
    let mut secs: Vec<f64> = Vec::new();
    let mut keys: Vec<BTreeMap<String, f64>> = Vec::new();
    // Per candidate, each rotation's raw-space linear model (linear methods) or ensemble
    // (boosting).
    let mut raws: Vec<Vec<RawLinear>> = Vec::new();
    let mut ensembles: Vec<Vec<Boosted>> = Vec::new();
    let mut gaussians: Vec<Vec<GaussianModel>> = Vec::new();
    // Rotation 1's S-SVM iterates per candidate, its standardisation and validation rows.
    let mut first: Vec<Vec<Iterate>> = Vec::new();
    let mut first_st: Option<Standardiser> = None;
    // Validation-best iterate selection: every rotation's iterates per candidate (the first
    // rotation's are then here, not in `first`) and every rotation's standardisation.
    let by_iterate = p.iterate_on_validation();
    let mut all_its: Vec<Vec<Vec<Iterate>>> = Vec::new();
    let mut sts: Vec<Standardiser> = Vec::new();
    // What this rank sends in all, and training (standardising, the candidates, refits).
    let sent = f.net.sent();
    let mut training_sent = 0;
    for (g, val) in groups.iter().enumerate() {
        let before = f.net.sent();
        let train = rotation_train(f.train, val);
        let st = standardise(&train);
        let rf = Fold {
            ex: f.ex,
            train: &train,
            validation: val,
            st: &st,
            expand: f.expand,
            seed: f.seed.wrapping_add(1_000 * (g as u64 + 1)),
            paths: f.paths,
            net: f.net,
            reuse: f.reuse,
        };
        rf.check(
            &train,
            val,
            &format!("rotation {} of {}", g + 1, groups.len()),
        )?;
        let cands = train_candidates(p, &rf)?;
        training_sent += f.net.sent() - before;
        if g == 0 {
            keys = cands.iter().map(Cand::grid_key).collect();
            fits = vec![Vec::new(); cands.len()];
            solved = vec![Vec::new(); cands.len()];
            secs = vec![0.0; cands.len()];
            raws = vec![Vec::new(); cands.len()];
            ensembles = vec![Vec::new(); cands.len()];
            gaussians = vec![Vec::new(); cands.len()];
            all_its = vec![Vec::new(); cands.len()];
        }
        if cands.len() != keys.len() {
            return Err("the candidate grid changed between rotations".into());
        }
        for (k, c) in cands.into_iter().enumerate() {
            solved[k].push((
                c.iterations,
                c.converged,
                c.gap,
                c.ssvm.as_ref().map(|x| x.0),
            ));
            secs[k] += c.secs;
            if by_iterate {
                all_its[k].push(c.ssvm.map(|x| x.1).unwrap_or_default());
            } else if g == 0 {
                first.push(c.ssvm.map(|x| x.1).unwrap_or_default());
            }
            // Each is what `Cand::scores` scores with (the same bits).
            match c.model {
                CandModel::Linear(w) => raws[k].push(RawLinear::from_standardised(&w, &st)),
                CandModel::Boosted(b) => ensembles[k].push(b),
                CandModel::Gaussian(gm) => gaussians[k].push(gm),
            }
        }
        ys.push(rf.labels_all(val));
        if by_iterate {
            sts.push(st.clone());
        }
        if g == 0 {
            first_st = Some(st);
        }
    }
    let yv: Vec<bool> = ys.concat();
    // Each group's own P/R/F1 of a candidate's scores there.
    let rotation_fit =
        |s: &[f64], y: &[bool], (iterations, converged, duality_gap, ssvm): Solved| RotationFit {
            validation_zero: prf_at(s, y, 0.0),
            validation_tuned: best_f1_threshold(s, y).1,
            solver_iterations: iterations,
            converged,
            duality_gap,
            ssvm,
        };
    if by_iterate {
        return fit_rotated_iterates(
            p,
            f,
            groups,
            RotatedIterates {
                its: all_its,
                sts,
                ys,
                yv,
                keys,
                solved,
                secs,
                sent,
                training_sent,
            },
            rotation_fit,
        );
    }
    // Candidate k's scores on every group, pooled in group order; each group's own P/R/F1
    // recorded on the way.
    let (best, mut candidates, primary_scores) = select(&yv, &keys, rule.index(), |k| {
        let mut pooled = Vec::with_capacity(yv.len());
        for (g, y) in ys.iter().enumerate() {
            let val = &groups[g];
            let s = f.pooled(if let Some(r) = raws[k].get(g) {
                r.scores(m, val)
            } else if let Some(b) = ensembles[k].get(g) {
                b.scores(m, val)
            } else {
                gaussian_scores(&gaussians[k][g], m, val)
            });
            fits[k].push(rotation_fit(&s, y, solved[k][g]));
            pooled.extend(s);
        }
        pooled
    })?;
    for (k, cd) in candidates.iter_mut().enumerate() {
        cd.train_time_s = secs[k];
        cd.solver_iterations = fits[k].iter().map(|r| r.solver_iterations).sum();
        cd.converged = fits[k].iter().all(|r| r.converged);
        cd.duality_gap = fits[k]
            .iter()
            .filter_map(|r| r.duality_gap)
            .reduce(f64::max);
        cd.rotations = std::mem::take(&mut fits[k]);
    }
    // The final scorers: the rotation models' mean, or (Gaussian) a refit on every row.
    let mut refits = Vec::new();
    let mut scorers: BTreeMap<usize, (BTreeMap<String, f64>, Scorer)> = BTreeMap::new();
    for &(k, _, _) in &best {
        if scorers.contains_key(&k) {
            continue;
        }
        let out = if raws[k].len() == groups.len() {
            (
                keys[k].clone(),
                Scorer::mean_linear(&raws[k], f.st, f.expand),
            )
        } else if ensembles[k].len() == groups.len() {
            (
                keys[k].clone(),
                Scorer::Boosted {
                    members: std::mem::take(&mut ensembles[k]),
                },
            )
        } else {
            let before = f.net.sent();
            f.check(f.train, f.train, "the refit on every training scene")?;
            let c = train_candidates(p, f)?
                .into_iter()
                .find(|c| c.grid_key() == keys[k])
                .ok_or_else(|| format!("the refit lacks the selected candidate {:?}", keys[k]))?;
            training_sent += f.net.sent() - before;
            refits.push(Refit {
                hyper: c.hyper.clone(),
                solver_iterations: c.iterations,
                converged: c.converged,
                duality_gap: c.gap,
                train_time_s: c.secs,
            });
            (c.hyper.clone(), c.scorer(f.st, f.expand))
        };
        scorers.insert(k, out);
    }
    let mut points = Vec::with_capacity(2);
    for (r, (k, threshold, validation)) in ThresholdRule::BOTH.into_iter().zip(best) {
        let (hyper, scorer) = scorers[&k].clone();
        points.push(OperatingPoint {
            rule: r,
            hyper,
            threshold,
            validation,
            at_grid_edge: grid_edges(&keys, &keys[k]),
            scorer,
        });
    }
    // The S-SVM's trace: rotation 1's iterations at the primary point's C, scored on its
    // validation group; the iterates re-expressed in the model's standardisation.
    let primary_k = best[rule.index()].0;
    let its = std::mem::take(&mut first[primary_k]);
    let (trace, iterates) = match &first_st {
        Some(st) if !its.is_empty() => (
            trace_on(&its, f, &groups[0], st),
            its.iter()
                .map(|i| RawLinear::from_standardised(&i.w, st).to_standardised(f.st))
                .collect(),
        ),
        _ => (vec![], vec![]),
    };
    Ok(Trained {
        primary: points[rule.index()].clone(),
        points,
        converged: candidates.iter().all(|c| c.converged) && refits.iter().all(|r| r.converged),
        candidates,
        trace,
        iterates,
        standardiser: f.st.clone(),
        validation_scores: (primary_scores, yv),
        refits,
        selection_sent_bytes: f.net.sent() - sent - training_sent,
    })
}

/// What rotated selection of the S-SVM's iterates reads: per candidate and rotation its
/// iterates, each rotation's standardisation and validation labels, the pooled labels, the
/// candidates' grid keys, how each fit ended and took, and what was sent so far.
struct RotatedIterates {
    its: Vec<Vec<Vec<Iterate>>>,
    sts: Vec<Standardiser>,
    ys: Vec<Vec<bool>>,
    yv: Vec<bool>,
    keys: Vec<BTreeMap<String, f64>>,
    solved: Vec<Vec<Solved>>,
    secs: Vec<f64>,
    sent: u64,
    training_sent: u64,
}

/// Rotated selection of the S-SVM's validation-best iterate ([`IterateRule::ValidationBest`]):
/// iterate t of candidate k is each rotation's iterate min(t, its last) — a rotation that
/// converged sooner stays at its solution — scored on its group and pooled in group order;
/// the model of the (C, t) chosen under each rule the mean of those rotation iterates. The
/// last t of a C is every rotation's solution, the candidate's own figures.
fn fit_rotated_iterates(
    p: &MethodParams,
    f: &Fold<'_>,
    groups: &[Vec<u32>],
    r: RotatedIterates,
    rotation_fit: impl Fn(&[f64], &[bool], Solved) -> RotationFit,
) -> Result<Trained, String> {
    let rule = p.threshold.unwrap_or(p.method.default_threshold());
    let m = &f.ex.m;
    for (k, per) in r.its.iter().enumerate() {
        if per.len() != groups.len()
            || per
                .iter()
                .any(|x| x.is_empty() || x.iter().any(|i| i.w.is_empty()))
        {
            return Err(format!(
                "the S-SVM at {:?} kept no iterates in every rotation to select on validation \
                 (`iterate = \"validation_best\"`)",
                r.keys[k]
            ));
        }
    }
    let lens: Vec<usize> = r
        .its
        .iter()
        .map(|per| per.iter().map(Vec::len).max().unwrap_or(0))
        .collect();
    // Rotation g's raw model of iterate t of candidate k.
    let raw_at = |k: usize, g: usize, t: usize| {
        let its = &r.its[k][g];
        RawLinear::from_standardised(&its[t.min(its.len() - 1)].w, &r.sts[g])
    };
    let mut fits: Vec<Vec<RotationFit>> = vec![Vec::new(); r.keys.len()];
    let (best, mut candidates, primary_scores) = select_iterates(
        &r.yv,
        &r.keys,
        &lens,
        rule.index(),
        iterate_batch(r.yv.len()),
        |batch| {
            let mut pooled: Vec<Vec<f64>> = vec![Vec::with_capacity(r.yv.len()); batch.len()];
            for (g, val) in groups.iter().enumerate() {
                let raws: Vec<RawLinear> = batch.iter().map(|&(k, t)| raw_at(k, g, t)).collect();
                let models: Vec<(&RawLinear, &[u32])> =
                    raws.iter().map(|w| (w, val.as_slice())).collect();
                for ((s, &(k, t)), out) in RawLinear::scores_many(m, &models)
                    .into_iter()
                    .zip(batch)
                    .zip(&mut pooled)
                {
                    let s = f.pooled(s);
                    if t + 1 == lens[k] {
                        fits[k].push(rotation_fit(&s, &r.ys[g], r.solved[k][g]));
                    }
                    out.extend(s);
                }
            }
            pooled
        },
    )?;
    for (k, cd) in candidates.iter_mut().enumerate() {
        cd.train_time_s = r.secs[k];
        cd.solver_iterations = fits[k].iter().map(|x| x.solver_iterations).sum();
        cd.converged = fits[k].iter().all(|x| x.converged);
        cd.duality_gap = None;
        cd.rotations = std::mem::take(&mut fits[k]);
    }
    let mut points = Vec::with_capacity(2);
    for (rl, (k, t, threshold, validation)) in ThresholdRule::BOTH.into_iter().zip(best) {
        let raws: Vec<RawLinear> = (0..groups.len())
            .map(|g| raw_at(k, g, t as usize))
            .collect();
        let ch = Chosen {
            k,
            iteration: Some(t),
            threshold,
            validation,
            scorer: Scorer::mean_linear(&raws, f.st, f.expand),
        };
        points.push(ch.point(rl, &r.keys));
    }
    // The trace: rotation 1's iterations at the primary point's C, as without iterate
    // selection.
    let primary_k = best[rule.index()].0;
    let its = &r.its[primary_k][0];
    let trace = trace_on(its, f, &groups[0], &r.sts[0]);
    let iterates = its
        .iter()
        .map(|i| RawLinear::from_standardised(&i.w, &r.sts[0]).to_standardised(f.st))
        .collect();
    Ok(Trained {
        primary: points[rule.index()].clone(),
        points,
        converged: candidates.iter().all(|c| c.converged),
        candidates,
        trace,
        iterates,
        standardiser: f.st.clone(),
        validation_scores: (primary_scores, r.yv),
        refits: vec![],
        selection_sent_bytes: f.net.sent() - r.sent - r.training_sent,
    })
}

/// Each S-SVM iterate (weights in `st`'s space) scored on the validation `rows` of `f`'s
/// examples (over every rank).
fn trace_on(its: &[Iterate], f: &Fold<'_>, rows: &[u32], st: &Standardiser) -> Vec<IterateTrace> {
    let y = &f.labels_all(rows);
    let true_pos = y.iter().filter(|v| **v).count().max(1) as f64;
    its.iter()
        .map(|it| {
            let s = f.pooled(RawLinear::from_standardised(&it.w, st).scores(&f.ex.m, rows));
            let zero = prf_at(&s, y, 0.0);
            IterateTrace {
                it: it.clone(),
                validation_f1_zero: zero.f1,
                validation_f1_tuned: best_f1_threshold(&s, y).1.f1,
                validation_predicted_over_true_zero: (zero.tp + zero.fp) as f64 / true_pos,
            }
        })
        .collect()
}

/// The best candidate under each rule of [`ThresholdRule::BOTH`]: (index, threshold, P/R/F1).
type BestPerRule = [(usize, f64, Prf); 2];

/// The best (candidate, iteration, threshold, P/R/F1) under each rule of
/// [`ThresholdRule::BOTH`] ([`select_iterates`]).
type BestIterPerRule = [(usize, u32, f64, Prf); 2];

/// One threshold rule's selected candidate: its index in the grid, the S-SVM's iterate where
/// iterates are selected ([`IterateRule::ValidationBest`]), its threshold, validation P/R/F1
/// and scorer.
struct Chosen {
    k: usize,
    iteration: Option<u32>,
    threshold: f64,
    validation: Prf,
    scorer: Scorer,
}

impl Chosen {
    /// Its operating point under `rule` among the candidates `hypers` (the selected iterate
    /// is named in the hyper-parameters, `iteration`).
    fn point(&self, rule: ThresholdRule, hypers: &[BTreeMap<String, f64>]) -> OperatingPoint {
        let mut hyper = hypers[self.k].clone();
        if let Some(t) = self.iteration {
            hyper.insert("iteration".into(), f64::from(t));
        }
        OperatingPoint {
            rule,
            hyper,
            threshold: self.threshold,
            validation: self.validation,
            at_grid_edge: grid_edges(hypers, &hypers[self.k]),
            scorer: self.scorer.clone(),
        }
    }
}

/// Each S-SVM candidate's iterates, every one with its w.
///
/// # Errors
/// When a candidate is not the S-SVM's or an iterate's w was not kept.
fn kept_iterates(cands: &[Cand]) -> Result<Vec<&[Iterate]>, String> {
    cands
        .iter()
        .map(|c| match &c.ssvm {
            Some((_, its)) if !its.is_empty() && its.iter().all(|i| !i.w.is_empty()) => {
                Ok(its.as_slice())
            }
            _ => Err(format!(
                "the S-SVM at {:?} kept no iterates to select on validation \
                 (`iterate = \"validation_best\"`)",
                c.hyper
            )),
        })
        .collect()
}

/// How many iterates are scored at a time on `rows` validation rows: their scores are held
/// together, at most about 8 M values (64 MB), and 1–64 iterates.
fn iterate_batch(rows: usize) -> usize {
    (8_000_000 / rows.max(1)).clamp(1, 64)
}

/// The best (C, iteration) under each threshold rule ([`IterateRule::ValidationBest`]) as
/// (candidate, iteration, threshold, P/R/F1): every iterate t < `lens[k]` of every candidate
/// k (`keys[k]`, in grid order) is one entry of [`select`] (ties: the first in C-then-iteration
/// order), scored `batch` at a time by `score_batch` (each (k, t) of its slice given its
/// pooled validation scores). Also the candidates, one per C with its solution's figures (its
/// last iterate's) and its best iterates, and the primary rule's best scores.
fn select_iterates(
    yv: &[bool],
    keys: &[BTreeMap<String, f64>],
    lens: &[usize],
    keep: usize,
    batch: usize,
    mut score_batch: impl FnMut(&[(usize, usize)]) -> Vec<Vec<f64>>,
) -> Result<(BestIterPerRule, Vec<Candidate>, Vec<f64>), String> {
    if lens.contains(&0) {
        return Err("an S-SVM candidate without iterates".into());
    }
    let entries: Vec<(usize, usize)> = lens
        .iter()
        .enumerate()
        .flat_map(|(k, &n)| (0..n).map(move |t| (k, t)))
        .collect();
    let hypers: Vec<BTreeMap<String, f64>> = entries
        .iter()
        .map(|&(k, t)| {
            let mut h = keys[k].clone();
            h.insert("iteration".into(), t as f64);
            h
        })
        .collect();
    let mut pending = std::collections::VecDeque::new();
    let mut next = 0;
    let (best, scored, kept) = select(yv, &hypers, keep, |_| {
        if pending.is_empty() {
            let end = (next + batch.max(1)).min(entries.len());
            pending = score_batch(&entries[next..end]).into();
            next = end;
        }
        pending.pop_front().unwrap_or_default()
    })?;
    // One candidate per C: its solution's figures and its best iterate under each rule.
    let mut candidates = Vec::with_capacity(keys.len());
    let mut start = 0;
    for (k, &n) in lens.iter().enumerate() {
        let part = &scored[start..start + n];
        let best_in = |f1: fn(&Candidate) -> f64, tuned: bool| {
            let mut b = 0;
            for (t, c) in part.iter().enumerate() {
                if f1(c) > f1(&part[b]) {
                    b = t;
                }
            }
            BestIterate {
                iteration: b as u32,
                threshold: if tuned { part[b].tuned_threshold } else { 0.0 },
                validation: if tuned {
                    part[b].validation_tuned
                } else {
                    part[b].validation_zero
                },
            }
        };
        let mut c = part[n - 1].clone();
        c.hyper = keys[k].clone();
        c.iterates = Some(BestIterates {
            scored: n as u32,
            zero: best_in(|c| c.validation_zero.f1, false),
            tuned: best_in(|c| c.validation_tuned.f1, true),
        });
        candidates.push(c);
        start += n;
    }
    let at = |(e, threshold, prf): (usize, f64, Prf)| {
        let (k, t) = entries[e];
        (k, t as u32, threshold, prf)
    };
    Ok((best.map(at), candidates, kept))
}

/// Validation results of every candidate from its scores on the validation rows, and the best
/// candidate under each threshold rule (ties: first in grid order): (index, threshold, P/R/F1)
/// for [`ThresholdRule::BOTH`], with the scores of the best under rule `keep` (what
/// calibration reads). The scores of candidate k (`hypers[k]`) come from `scores_of(k)`,
/// called once each in grid order, and are dropped once read: a grid of many candidates (the Z-SVM's 146) holds
/// one candidate's scores at a time, not all of them. The candidates' training fields are left
/// for the caller.
fn select(
    yv: &[bool],
    hypers: &[BTreeMap<String, f64>],
    keep: usize,
    mut scores_of: impl FnMut(usize) -> Vec<f64>,
) -> Result<(BestPerRule, Vec<Candidate>, Vec<f64>), String> {
    let mut candidates = Vec::with_capacity(hypers.len());
    let mut best: [Option<(usize, f64, Prf)>; 2] = [None, None];
    let mut kept = Vec::new();
    for (k, hyper) in hypers.iter().enumerate() {
        let s = scores_of(k);
        let zero = prf_at(&s, yv, 0.0);
        let (thr, tuned) = best_f1_threshold(&s, yv);
        let mut keep_this = false;
        for (r, (slot, (t, prf))) in best.iter_mut().zip([(0.0, zero), (thr, tuned)]).enumerate() {
            if slot.is_none_or(|b| prf.f1 > b.2.f1) {
                *slot = Some((k, t, prf));
                keep_this |= r == keep;
            }
        }
        if keep_this {
            kept = s;
        }
        candidates.push(Candidate {
            hyper: hyper.clone(),
            validation_zero: zero,
            validation_tuned: tuned,
            tuned_threshold: thr,
            train_time_s: 0.0,
            solver_iterations: 0,
            converged: true,
            duality_gap: None,
            ssvm: None,
            rotations: vec![],
            iterates: None,
        });
    }
    match best {
        [Some(a), Some(b)] => Ok(([a, b], candidates, kept)),
        _ => Err("empty hyper-parameter grid".into()),
    }
}

/// Every candidate of the method's grids, trained on `f.train` (validation is not read).
fn train_candidates(p: &MethodParams, f: &Fold<'_>) -> Result<Vec<Cand>, String> {
    let method = p.method;
    let (tp, tn) = f.counts(f.train);
    let m = &f.ex.m;
    let hy = |pairs: &[(&str, f64)]| -> BTreeMap<String, f64> {
        pairs.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect()
    };
    let cand = |hyper, fit: dcd::DcdFit, secs: f64| Cand {
        hyper,
        model: CandModel::Linear(fit.w),
        secs,
        converged: fit.converged,
        iterations: fit.epochs,
        gap: Some(fit.relative_gap),
        ssvm: None,
    };
    Ok(match method {
        Method::Gaussian => vec![fit_gaussian(p, f)?],
        Method::GradientBoosting => {
            let g = p.gbt.unwrap_or_default();
            let t = Instant::now();
            let model = Boosted::fit(m, &f.ex.y, f.train, &g, f.seed)?;
            vec![Cand {
                hyper: g.hyper(),
                model: CandModel::Boosted(model),
                secs: t.elapsed().as_secs_f64(),
                converged: true,
                iterations: g.trees,
                gap: None,
                ssvm: None,
            }]
        }
        Method::SsvmF1 => fit_ssvm(p, f),
        Method::LinearSvmTuned | Method::DifferentCost if p.svm_solver.is_some() => {
            // Cutting planes: one warm-started path over the C grid (every cost scales with
            // C, so the planes carry over), each C to the certified gap.
            let ratio = tn as f64 / tp as f64;
            let cs = p.c_grid(method);
            let pos = cp_positive_cost(method, (tp, tn));
            f.svm_path(f.train, pos, 1.0, &cs, p)
                .into_iter()
                .zip(&cs)
                .map(|((fit, secs), &c)| {
                    let mut h = hy(&[("c", c)]);
                    if method == Method::DifferentCost {
                        h.insert("c_pos".into(), c * ratio);
                    }
                    cand(h, fit, secs)
                })
                .collect()
        }
        Method::LinearSvmTuned | Method::DifferentCost => {
            let ratio = tn as f64 / tp as f64;
            p.c_grid(method)
                .par_iter()
                .map(|&c| {
                    let t = Instant::now();
                    let cp = if method == Method::DifferentCost {
                        c * ratio
                    } else {
                        c
                    };
                    let fit = f.svm(f.train, cp, c, p);
                    let mut h = hy(&[("c", c)]);
                    if method == Method::DifferentCost {
                        h.insert("c_pos".into(), cp);
                    }
                    cand(h, fit, t.elapsed().as_secs_f64())
                })
                .collect()
        }
        Method::RandomUndersampling => {
            // The negatives in one shuffled order over every rank: positions in the list of
            // all ranks' negatives (rank order), each rank keeping those of its own.
            let (pos, neg) = super::data::split_by_label(&f.ex.y, f.train);
            let negs = Negatives::new(f.net, neg);
            let mut order: Vec<u32> = (0..negs.total as u32).collect();
            Rng::new(f.seed ^ 0x5eed).shuffle(&mut order);
            let jobs: Vec<(f64, f64)> = p
                .ratio_grid()
                .iter()
                .flat_map(|&r| p.c_grid(method).into_iter().map(move |c| (r, c)))
                .collect();
            each_candidate(f.net, &jobs, |&(r, c)| {
                let t = Instant::now();
                let k = ((r * tp as f64).round() as usize).clamp(1, negs.total);
                let rows = negs.with(&pos, &order[..k]);
                let fit = f.svm(&rows, c, c, p);
                cand(
                    hy(&[("ratio", r), ("c", c)]),
                    fit,
                    t.elapsed().as_secs_f64(),
                )
            })
        }
        Method::FocusedResampling => {
            let (pos, neg) = super::data::split_by_label(&f.ex.y, f.train);
            let negs = Negatives::new(f.net, neg);
            each_candidate(f.net, &p.c_grid(method), |&c| {
                let t = Instant::now();
                let first = f.svm(f.train, c, c, p);
                let raw = RawLinear::from_standardised(&first.w, f.st);
                // Every rank's negatives' scores, in the list's order.
                let s = f.pooled(raw.scores(m, &negs.mine));
                let mut order: Vec<u32> = (0..negs.total as u32).collect();
                order.sort_unstable_by(|&a, &b| {
                    s[b as usize].total_cmp(&s[a as usize]).then(a.cmp(&b))
                });
                let t_first = t.elapsed().as_secs_f64();
                p.ratio_grid()
                    .into_iter()
                    .map(|r| {
                        let t = Instant::now();
                        let k = ((r * tp as f64).round() as usize).clamp(1, negs.total);
                        let rows = negs.with(&pos, &order[..k]);
                        let fit = f.svm(&rows, c, c, p);
                        let mut lc = cand(
                            hy(&[("ratio", r), ("c", c)]),
                            fit,
                            t.elapsed().as_secs_f64(),
                        );
                        lc.secs += t_first;
                        lc.converged &= first.converged;
                        lc.iterations += first.epochs;
                        lc.gap = lc.gap.map(|g| g.max(first.relative_gap));
                        lc
                    })
                    .collect::<Vec<_>>()
            })
            .into_iter()
            .flatten()
            .collect()
        }
        Method::LogisticRegression => {
            // Increasing C, each fit warm-started from the previous solution (each pass over
            // the rows is parallel); candidates stay in grid order.
            let cs = p.c_grid(method);
            let mut order: Vec<usize> = (0..cs.len()).collect();
            order.sort_by(|&a, &b| cs[a].total_cmp(&cs[b]).then(a.cmp(&b)));
            let mut out: Vec<Option<Cand>> = (0..cs.len()).map(|_| None).collect();
            let mut prev: Option<Vec<f64>> = None;
            for k in order {
                let t = Instant::now();
                let settings = logistic::LogisticSettings {
                    c: cs[k],
                    epsilon: LOGISTIC_EPSILON,
                    max_iterations: LOGISTIC_MAX_NEWTON,
                };
                let fit =
                    logistic::train_from(m, &f.ex.y, f.train, f.st, &settings, prev.as_deref());
                prev = Some(fit.w.clone());
                out[k] = Some(Cand {
                    hyper: hy(&[("c", cs[k])]),
                    model: CandModel::Linear(fit.w),
                    secs: t.elapsed().as_secs_f64(),
                    converged: fit.converged,
                    gap: None,
                    iterations: fit.iterations,
                    ssvm: None,
                });
            }
            out.into_iter().flatten().collect()
        }
        Method::ZSvm => each_candidate(f.net, &p.c_grid(method), |&c| {
            let t = Instant::now();
            let fit = f.svm(f.train, c, c, p);
            let wp = fit.positive_part(m, &f.ex.y, f.train, f.st);
            let secs = t.elapsed().as_secs_f64();
            p.z_grid()
                .into_iter()
                .map(|z| Cand {
                    hyper: hy(&[("c", c), ("z", z)]),
                    model: CandModel::Linear(
                        fit.w
                            .iter()
                            .zip(&wp)
                            .map(|(w, wp)| (w - wp) + z * wp)
                            .collect(),
                    ),
                    secs,
                    converged: fit.converged,
                    iterations: fit.epochs,
                    gap: Some(fit.relative_gap),
                    ssvm: None,
                })
                .collect::<Vec<_>>()
        })
        .into_iter()
        .flatten()
        .collect(),
    })
}

/// `f` of every item, in order: in parallel in one process, in turn over several ranks (each
/// item's training is a sequence of collectives, which every rank must call in one order).
fn each_candidate<T: Sync, R: Send>(
    net: Net<'_>,
    items: &[T],
    f: impl Fn(&T) -> R + Sync + Send,
) -> Vec<R> {
    if net.size() > 1 {
        items.iter().map(f).collect()
    } else {
        items.par_iter().map(f).collect()
    }
}

/// A fold's training negatives as one list over every rank: every rank's in rank order (so
/// in global row order), this rank's at `start ..`.
struct Negatives {
    /// This rank's (local rows, ascending).
    mine: Vec<u32>,
    /// Where they start in the list.
    start: usize,
    /// Every rank's together.
    total: usize,
}

impl Negatives {
    fn new(net: Net<'_>, mine: Vec<u32>) -> Self {
        let counts = net.f64s(&[mine.len() as f64]);
        let before: f64 = counts[..net.rank()].iter().map(|c| c[0]).sum();
        let total: f64 = counts.iter().map(|c| c[0]).sum();
        Self {
            mine,
            start: before as usize,
            total: total as usize,
        }
    }
    /// `pos` and this rank's negatives among positions `at` of the list, ascending.
    fn with(&self, pos: &[u32], at: &[u32]) -> Vec<u32> {
        let mut rows = pos.to_vec();
        rows.extend(at.iter().filter_map(|&q| {
            (q as usize)
                .checked_sub(self.start)
                .and_then(|i| self.mine.get(i).copied())
        }));
        rows.sort_unstable();
        rows
    }
}

/// Logistic regression stops when ‖∇f‖ ≤ this × ‖∇f(0)‖ (liblinear's primal solvers stop at
/// 10⁻²-scaled tolerances; F1 needs only the ranking, which has settled well before this).
const LOGISTIC_EPSILON: f64 = 1e-4;
/// Logistic regression's Newton-step cap.
const LOGISTIC_MAX_NEWTON: u32 = 100;

/// Hyper-parameters of `chosen` at an edge of their grid (grids of one value have no edge).
fn grid_edges(all: &[BTreeMap<String, f64>], chosen: &BTreeMap<String, f64>) -> Vec<String> {
    let mut out = Vec::new();
    for (k, v) in chosen {
        // Derived values (different cost's C₊ = C·n₋/n₊) and the S-SVM's selected iterate
        // have no grid of their own.
        if k == "c_pos" || k == "iteration" {
            continue;
        }
        let vals: Vec<f64> = all.iter().filter_map(|h| h.get(k).copied()).collect();
        let (lo, hi) = vals
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                (a.min(*x), b.max(*x))
            });
        if lo < hi && (*v == lo || *v == hi) {
            out.push(format!(
                "{k} = {v} ({})",
                if *v == lo { "lowest" } else { "highest" }
            ));
        }
    }
    out
}

/// The S-SVM at every C of the grid, each to its solution (one warm-started path).
fn fit_ssvm(p: &MethodParams, f: &Fold<'_>) -> Vec<Cand> {
    let (settings, cs) = ssvm_settings(p);
    let fits = match f.paths.and_then(|x| x.take(f.train, f.st)) {
        Some(fits) => fits,
        None => {
            let scenes = scene_ranges(f.ex, f.train);
            ssvm::train_path_on(
                f.net, &f.ex.m, &f.ex.y, f.train, &scenes, f.st, &settings, &cs,
            )
        }
    };
    cs.iter()
        .zip(fits)
        .map(|(&c, fit)| {
            let sol = fit.solution();
            let d = sol.w.len() - 1;
            let status = SsvmStatus {
                status: fit.stop,
                iterations: sol.iteration,
                gap: sol.gap,
                primal: sol.primal,
                slack: sol.slack,
                primal_at_zero: fit.primal_at_zero,
                w_norm: dot(&sol.w[..d], &sol.w[..d]).sqrt(),
            };
            let secs = fit
                .iterates
                .iter()
                .map(|i| i.time_score_s + i.time_argmax_s + i.time_plane_s + i.time_qp_s)
                .sum();
            Cand {
                hyper: BTreeMap::from([("c".to_owned(), c)]),
                model: CandModel::Linear(sol.w.clone()),
                secs,
                gap: None,
                converged: fit.stop == Stop::Converged,
                iterations: sol.iteration,
                ssvm: Some((status, fit.iterates)),
            }
        })
        .collect()
}

/// The S-SVM's solver settings and C grid from the method's params.
fn ssvm_settings(p: &MethodParams) -> (SsvmSettings, Vec<f64>) {
    let cs = p.c_grid(Method::SsvmF1);
    let fm = p.formulation();
    let settings = SsvmSettings {
        c: cs[0],
        loss: p.loss,
        epsilon: p.epsilon,
        max_iterations: p.max_iterations,
        drop_after: p.drop_after,
        slack: fm.slack,
        bias: fm.bias,
    };
    (settings, cs)
}

/// C paths trained ahead in lockstep ([`train_lockstep`]: the S-SVM's, or the cutting-plane
/// SVM's), each kept with the training rows and standardisation it was trained on until the
/// fit of those takes it.
#[derive(Default)]
pub struct LockstepPaths {
    paths: std::sync::Mutex<Vec<TrainedPath>>,
}

/// One path of [`LockstepPaths`]: its rows (count and hash), standardisation and fits.
struct TrainedPath {
    rows: (usize, u64),
    st: Standardiser,
    fits: PathFits,
}

/// A path's fits: the S-SVM's, or the cutting-plane SVM's at base class costs (c_pos, c_neg)
/// for the multipliers given.
enum PathFits {
    Ssvm(Vec<ssvm::SsvmFit>),
    Cp {
        costs: (f64, f64),
        scales: Vec<f64>,
        fits: Vec<super::hinge_cp::CpFit>,
    },
}

/// Rows' count and hash: which training rows a path is for.
fn rows_id(rows: &[u32]) -> (usize, u64) {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    rows.hash(&mut h);
    (rows.len(), h.finish())
}

impl LockstepPaths {
    /// The first path trained on `rows` with `st` whose fits `pick` accepts, removed from the
    /// store.
    fn take_where(
        &self,
        rows: &[u32],
        st: &Standardiser,
        pick: impl Fn(&PathFits) -> bool,
    ) -> Option<PathFits> {
        let id = rows_id(rows);
        let mut paths = self.paths.lock().unwrap_or_else(|e| e.into_inner());
        let k = paths
            .iter()
            .position(|p| p.rows == id && p.st == *st && pick(&p.fits))?;
        Some(paths.swap_remove(k).fits)
    }
    /// The S-SVM path trained on `rows` with `st`, removed from the store.
    fn take(&self, rows: &[u32], st: &Standardiser) -> Option<Vec<ssvm::SsvmFit>> {
        match self.take_where(rows, st, |f| matches!(f, PathFits::Ssvm(_)))? {
            PathFits::Ssvm(fits) => Some(fits),
            PathFits::Cp { .. } => None,
        }
    }
    /// The cutting-plane path trained on `rows` with `st` at class costs `costs` for the
    /// multipliers `scales`, removed from the store.
    fn take_cp(
        &self,
        rows: &[u32],
        st: &Standardiser,
        costs: (f64, f64),
        scales: &[f64],
    ) -> Option<Vec<super::hinge_cp::CpFit>> {
        let bits = |(a, b): (f64, f64)| (a.to_bits(), b.to_bits());
        let wanted = |f: &PathFits| {
            matches!(f, PathFits::Cp { costs: c, scales: sc, .. }
                if bits(*c) == bits(costs) && sc.as_slice() == scales)
        };
        match self.take_where(rows, st, wanted)? {
            PathFits::Cp { fits, .. } => Some(fits),
            PathFits::Ssvm(_) => None,
        }
    }
    /// Paths held.
    pub fn len(&self) -> usize {
        self.paths.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
    /// Whether no path is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The linear SVM fits of one training (an affordance's folds, their rotations and the final
/// model), kept so that a round of the folds with a widened grid ([`super::widening`]) trains
/// only the values the grids did not hold: a fit is kept by its training rows, its
/// standardisation, its class costs and its seed, everything else deciding it being the
/// stage's, so a kept fit is the one training it again would give, bit for bit. Only fits
/// trained one by one (`Fold::svm`: the baselines that resample or re-weight the rows, the
/// Z-SVM, the DCD solver's C grid) are kept; a warm-started path (the S-SVM's, the cutting-plane
/// SVM's over its C grid, the logistic regression's) is trained again whole. A fit keeps w and
/// the positives' part of w (the Z-SVM's), not its dual variables: two vectors of the
/// features' length.
#[derive(Default)]
pub struct FitCache {
    fits: std::sync::Mutex<Vec<(FitKey, Standardiser, dcd::DcdFit)>>,
    /// Fits taken instead of trained.
    taken: std::sync::atomic::AtomicUsize,
}

/// What decides a [`FitCache`] fit besides its standardisation.
#[derive(Clone, Copy, PartialEq, Eq)]
struct FitKey {
    rows: (usize, u64),
    costs: (u64, u64),
    seed: u64,
}

impl FitCache {
    fn get(&self, key: &FitKey, st: &Standardiser) -> Option<dcd::DcdFit> {
        let fits = self.fits.lock().unwrap_or_else(|e| e.into_inner());
        fits.iter()
            .find(|(k, s, _)| k == key && s == st)
            .map(|(_, _, f)| f.clone())
    }
    /// Fits taken instead of trained so far.
    pub fn taken(&self) -> usize {
        self.taken.load(std::sync::atomic::Ordering::Relaxed)
    }
    /// Keeps `fit` (trained on `rows` of `m`, labels `y`) without its dual variables: its
    /// positives' part of w is worked out now, as [`dcd::DcdFit::positive_part`] would.
    fn put(
        &self,
        key: FitKey,
        st: &Standardiser,
        fit: &dcd::DcdFit,
        m: &super::data::Matrix,
        y: &[bool],
        rows: &[u32],
    ) {
        let kept = dcd::DcdFit {
            w: fit.w.clone(),
            alpha: Vec::new(),
            epochs: fit.epochs,
            converged: fit.converged,
            relative_gap: fit.relative_gap,
            positive: Some(fit.positive_part(m, y, rows, st)),
        };
        let mut fits = self.fits.lock().unwrap_or_else(|e| e.into_inner());
        fits.push((key, st.clone(), kept));
    }
    /// Fits kept.
    pub fn len(&self) -> usize {
        self.fits.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
    /// Whether no fit is kept.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Training state of one S-SVM path per training row held while other paths run in lockstep
/// with it (labels, the rows split by label, the best point's scores and the shared pass's
/// scores; the sort buffers of the argmax and line search are one path's at a time, in
/// [`super::data::ROW_BYTES`]). The train stage sets this aside for every path a row is in.
pub const SSVM_PATH_ROW_BYTES: u64 = 32;

/// Bytes of training state one cutting-plane SVM path holds per training row while other
/// paths run in lockstep with it (each row's cost and label, the best point's scores, the
/// shared pass's and the next plane's scores).
pub const CP_PATH_ROW_BYTES: u64 = 40;

/// Whether `p` trains C paths on each fold's (or rotation's) training rows: the S-SVM, and
/// the tuned or different-cost SVM under the cutting-plane solver (a warm-started path over
/// the C grid). The other baselines train on rows each candidate draws, or by dual
/// coordinate descent, which has no shared pass.
fn has_paths(p: &MethodParams) -> bool {
    p.method == Method::SsvmF1
        || (matches!(p.method, Method::LinearSvmTuned | Method::DifferentCost)
            && p.svm_solver.is_some())
}

/// Whether `p`'s trainings can share their rows over ranks ([`super::ranks`], an MPI launch):
/// those by cutting planes — the S-SVM, and every SVM baseline under `svm_solver` (the tuned
/// and different-cost SVMs, the Z-SVM, random under-sampling and focused re-sampling) — whose
/// every step is a pass over the rows and sums of per-scene partial sums, and whose drawn rows
/// (under-sampling's shuffle, focused re-sampling's highest-scored negatives) are drawn from
/// every rank's counts and scores alike. Dual coordinate descent updates one row at a time
/// and stays on one process.
pub fn trains_over_ranks(p: &MethodParams) -> bool {
    p.method == Method::SsvmF1
        || (matches!(
            p.method,
            Method::LinearSvmTuned
                | Method::DifferentCost
                | Method::ZSvm
                | Method::RandomUndersampling
                | Method::FocusedResampling
        ) && p.svm_solver.is_some())
}

/// Whether the train stage trains `p`'s C paths of one affordance's folds and rotations ahead,
/// in lockstep ([`train_lockstep`]): where it has paths and `lockstep` says so (unset: the
/// S-SVM only, see [`MethodParams::lockstep`]).
pub fn trains_in_lockstep(p: &MethodParams) -> bool {
    has_paths(p) && p.lockstep.unwrap_or(p.method == Method::SsvmF1)
}

/// Bytes of training state per example row and lockstep path (see [`trains_in_lockstep`]): 0
/// for a method that trains no paths ahead.
pub fn lockstep_row_bytes(p: &MethodParams) -> u64 {
    match p.method {
        _ if !trains_in_lockstep(p) => 0,
        Method::SsvmF1 => SSVM_PATH_ROW_BYTES,
        _ => CP_PATH_ROW_BYTES,
    }
}

/// Train the C path of every `(rows, standardisation, keep iterates)` training (the folds and
/// rotations of one affordance) in lockstep: one read of the examples per cutting-plane round
/// serves every path ([`ssvm::train_paths_lockstep_on`] for the S-SVM, whose iterates' w are
/// kept where the fit traces them — holdout folds and each fold's first rotation;
/// [`super::hinge_cp::train_paths_lockstep_on`] for the cutting-plane SVMs). The
/// fits are the bits each path trains to alone, taken by [`fit`] / [`fit_rotated`] through
/// [`Fold::paths`]. A method that does not train in lockstep ([`trains_in_lockstep`]) gets an
/// empty store.
pub fn train_lockstep(
    p: &MethodParams,
    ex: &Examples,
    trainings: Vec<(Vec<u32>, Standardiser, bool)>,
    net: Net<'_>,
) -> LockstepPaths {
    if !trains_in_lockstep(p) {
        return LockstepPaths::default();
    }
    // One path per distinct training (two folds with the same rows train the same path; the
    // second fit to ask trains its own), keeping iterates if any of them asks.
    let mut trainings = trainings;
    let mut k = 0;
    while k < trainings.len() {
        if let Some(j) =
            (0..k).find(|&j| trainings[j].0 == trainings[k].0 && trainings[j].1 == trainings[k].1)
        {
            trainings[j].2 |= trainings[k].2;
            trainings.remove(k);
        } else {
            k += 1;
        }
    }
    let fits: Vec<PathFits> = if p.method == Method::SsvmF1 {
        let (settings, cs) = ssvm_settings(p);
        let problems: Vec<ssvm::PathProblem<'_>> = trainings
            .iter()
            .map(|(rows, st, keep)| ssvm::PathProblem {
                rows,
                scenes: scene_ranges(ex, rows),
                st,
                keep_iterates: *keep,
            })
            .collect();
        ssvm::train_paths_lockstep_on(net, &ex.m, &ex.y, &problems, &settings, &cs)
            .into_iter()
            .map(PathFits::Ssvm)
            .collect()
    } else {
        // As [`Fold::svm_path`] sets each training's costs: the different-cost SVM weighs the
        // positives by the training's negatives per positive.
        let problems: Vec<super::hinge_cp::CpProblem<'_>> = trainings
            .iter()
            .map(|(rows, st, _)| super::hinge_cp::CpProblem {
                rows,
                scenes: scene_ranges(ex, rows),
                st,
                s: DcdSettings {
                    c_pos: cp_positive_cost(p.method, ex.counts_over(net, rows)),
                    c_neg: 1.0,
                    ..DcdSettings::default()
                },
            })
            .collect();
        let cs = p.c_grid(p.method);
        super::hinge_cp::train_paths_lockstep_on(net, &ex.m, &ex.y, &problems, &cs, cp_settings(p))
            .into_iter()
            .zip(&problems)
            .map(|(fits, pr)| PathFits::Cp {
                costs: (pr.s.c_pos, pr.s.c_neg),
                scales: cs.clone(),
                fits,
            })
            .collect()
    };
    let paths = trainings
        .into_iter()
        .zip(fits)
        .map(|((rows, st, _), fits)| TrainedPath {
            rows: rows_id(&rows),
            st,
            fits,
        })
        .collect();
    LockstepPaths {
        paths: std::sync::Mutex::new(paths),
    }
}

/// The cutting-plane SVM's positive-class cost (the negatives' is 1) for a training of
/// `(positives, negatives)`: the different-cost SVM's ratio, 1 for the tuned SVM.
fn cp_positive_cost(method: Method, (tp, tn): (usize, usize)) -> f64 {
    if method == Method::DifferentCost {
        tn as f64 / tp as f64
    } else {
        1.0
    }
}

/// The cutting-plane solver's stopping rule from the method's params.
fn cp_settings(p: &MethodParams) -> super::hinge_cp::CpSettings {
    super::hinge_cp::CpSettings {
        gap: p.svm_solver.as_ref().map_or(0.0, |s| s.cutting_plane_gap),
        max_iterations: p.svm_max_epochs,
        drop_after: p.drop_after,
    }
}

/// The training rows of one rotation: the fold's training rows (ascending) without those of
/// the rotation's validation group (ascending).
pub fn rotation_train(train: &[u32], validation: &[u32]) -> Vec<u32> {
    train
        .iter()
        .copied()
        .filter(|i| validation.binary_search(i).is_err())
        .collect()
}

/// The position ranges in `rows` (ascending) of each scene's rows, in row order.
pub fn scene_ranges(ex: &Examples, rows: &[u32]) -> Vec<std::ops::Range<usize>> {
    let mut out: Vec<std::ops::Range<usize>> = ex
        .scenes
        .keys()
        .map(|s| ex.positions_of(s, rows))
        .filter(|r| !r.is_empty())
        .collect();
    out.sort_by_key(|r| r.start);
    out
}

/// The Gaussian model of the training positives.
fn fit_gaussian(p: &MethodParams, f: &Fold<'_>) -> Result<Cand, String> {
    let names = &f.ex.names;
    let dist_cols: Vec<usize> = (0..names.len())
        .filter(|&j| names[j].starts_with("dist_"))
        .collect();
    let coll_cols: Vec<usize> = (0..names.len())
        .filter(|&j| names[j].starts_with("coll_"))
        .collect();
    if dist_cols.is_empty() {
        return Err("the Gaussian model needs the distance features (dist_*)".into());
    }
    let t = Instant::now();
    let pos: Vec<u32> = f
        .train
        .iter()
        .copied()
        .filter(|&i| f.ex.y[i as usize])
        .collect();
    let n = pos.len() as f64;
    let mut mu = vec![0.0; dist_cols.len()];
    for &i in &pos {
        f.ex.m.with_row(i as usize, |r| {
            for (k, &j) in dist_cols.iter().enumerate() {
                mu[k] += f64::from(r[j]);
            }
        });
    }
    for v in &mut mu {
        *v /= n;
    }
    let mut var = vec![0.0; dist_cols.len()];
    for &i in &pos {
        f.ex.m.with_row(i as usize, |r| {
            for (k, &j) in dist_cols.iter().enumerate() {
                var[k] += (f64::from(r[j]) - mu[k]).powi(2);
            }
        });
    }
    let sigma = var
        .iter()
        .map(|v| (v / n).sqrt().max(p.min_sigma_m))
        .collect();
    Ok(Cand {
        hyper: BTreeMap::from([("min_sigma_m".to_owned(), p.min_sigma_m)]),
        model: CandModel::Gaussian(GaussianModel {
            dist_cols,
            coll_cols,
            mu,
            sigma,
        }),
        gap: None,
        secs: t.elapsed().as_secs_f64(),
        converged: true,
        iterations: 1,
        ssvm: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `scenes` scenes of `per` rows, three features, positives rare (≈ 1:20) and learnable;
    /// scene 1 holds none.
    fn examples(scenes: usize, per: usize, seed: u64) -> Examples {
        let mut rng = Rng::new(seed);
        let mut rows = Vec::new();
        let mut y = Vec::new();
        let mut map = BTreeMap::new();
        for s in 0..scenes {
            let start = rows.len();
            for _ in 0..per {
                let a = rng.normal() as f32;
                let b = rng.normal() as f32;
                let c = rng.normal() as f32;
                let pos = s != 1 && f64::from(a) - 0.5 * f64::from(b) + 0.4 * rng.normal() > 1.9;
                rows.push(vec![a, b, c]);
                y.push(pos);
            }
            map.insert(format!("s{s}"), start..rows.len());
        }
        Examples {
            names: vec!["dist_a".into(), "dist_b".into(), "coll_c".into()],
            m: Matrix::from_rows(&rows),
            y,
            scenes: map,
        }
    }

    #[test]
    fn rotation_groups_deal_the_positive_scenes_in_a_snake() {
        let s: Vec<(String, u64)> = [("a", 5), ("b", 0), ("c", 9), ("d", 1), ("e", 3), ("f", 0)]
            .iter()
            .map(|(n, k)| ((*n).to_owned(), *k))
            .collect();
        // c9 a5 e3 | d1 b0 f0 → groups 0 1 2 | 2 1 0.
        let g = rotation_groups(&s, 3).unwrap();
        assert_eq!(g, [vec!["c", "f"], vec!["a", "b"], vec!["d", "e"]]);
        let g = rotation_groups(&s, 4).unwrap();
        assert!(
            g.iter()
                .all(|g| g.iter().any(|n| s.iter().any(|x| x.0 == *n && x.1 > 0)))
        );
        let e = rotation_groups(&s, 5).unwrap_err();
        assert!(
            e.contains("rotations = 5") && e.contains("4 have any") && e.contains("holdout"),
            "{e}"
        );
    }

    /// Six scenes of examples, their three rotation groups' rows, every row and the
    /// standardisation fitted on them.
    fn rotated_fixture() -> (Examples, Vec<Vec<u32>>, Vec<u32>, Standardiser) {
        let ex = examples(6, 400, 5);
        let scenes: Vec<(String, u64)> = ex
            .scenes
            .iter()
            .map(|(s, r)| (s.clone(), r.clone().filter(|&i| ex.y[i]).count() as u64))
            .collect();
        let groups = rotation_groups(&scenes, 3).unwrap();
        let group_rows: Vec<Vec<u32>> = groups.iter().map(|g| ex.rows_of(g)).collect();
        let all: Vec<u32> = (0..ex.m.n as u32).collect();
        let st = Standardiser::fit(&ex.m, &all);
        (ex, group_rows, all, st)
    }

    /// One process's fold over all of [`rotated_fixture`]'s rows, nothing trained ahead or
    /// kept.
    fn rotated_fold<'a>(ex: &'a Examples, all: &'a [u32], st: &'a Standardiser) -> Fold<'a> {
        Fold {
            ex,
            train: all,
            validation: &[],
            st,
            expand: None,
            seed: 9,
            paths: None,
            net: Net::solo(ex.m.n),
            reuse: None,
        }
    }

    /// Rotated selection's pieces, checked against doing each step by hand: pooled zero-rule
    /// counts are the sums over rotations, every choice is the best on the pooled scores, a
    /// linear model is the mean of the selected candidate's rotation models (the Gaussian model
    /// its refit on every row), and calibration sees every row.
    fn check_rotated(p: &MethodParams) -> Trained {
        let (ex, group_rows, all, st) = rotated_fixture();
        let standardise = |r: &[u32]| Standardiser::fit(&ex.m, r);
        let f = rotated_fold(&ex, &all, &st);
        let tr = fit_rotated(p, &f, &group_rows, &standardise).unwrap();
        assert_eq!(tr.validation_scores.0.len(), all.len());
        assert_eq!(tr.standardiser, st);
        for c in &tr.candidates {
            assert_eq!(c.rotations.len(), 3);
            let sum = |g: fn(&Prf) -> u64| {
                c.rotations
                    .iter()
                    .map(|r| g(&r.validation_zero))
                    .sum::<u64>()
            };
            assert_eq!(
                (sum(|p| p.tp), sum(|p| p.fp), sum(|p| p.fn_)),
                (
                    c.validation_zero.tp,
                    c.validation_zero.fp,
                    c.validation_zero.fn_
                )
            );
            assert_eq!(
                c.solver_iterations,
                c.rotations.iter().map(|r| r.solver_iterations).sum::<u32>()
            );
        }
        for (i, op) in tr.points.iter().enumerate() {
            let f1 = |c: &Candidate| [c.validation_zero.f1, c.validation_tuned.f1][i];
            let best = tr.candidates.iter().map(f1).fold(f64::MIN, f64::max);
            assert_eq!(op.validation.f1, best);
            let k = tr.candidates.iter().position(|c| f1(c) == best).unwrap();
            let mut key = op.hyper.clone();
            key.remove("c_pos");
            assert_eq!(key, tr.candidates[k].hyper);
            if i == 1 {
                assert_eq!(op.threshold, tr.candidates[k].tuned_threshold);
            } else {
                assert_eq!(op.threshold, 0.0);
            }
            // The model: the mean of the candidate's rotation models, each trained by hand on
            // the other groups with the holdout code path; the Gaussian model refitted on all.
            if p.method == Method::Gaussian {
                let direct = train_candidates(p, &f).unwrap();
                assert_eq!(direct[0].scorer(&st, None), op.scorer);
                assert!(tr.refits.iter().any(|r| r.hyper == op.hyper));
                continue;
            }
            let (mut members, mut ensembles) = (Vec::new(), Vec::new());
            for (g, val) in group_rows.iter().enumerate() {
                let train: Vec<u32> = all.iter().copied().filter(|i| !val.contains(i)).collect();
                let sg = Standardiser::fit(&ex.m, &train);
                let rf = Fold {
                    ex: &ex,
                    train: &train,
                    validation: val,
                    st: &sg,
                    expand: None,
                    seed: 9 + 1_000 * (g as u64 + 1),
                    paths: None,
                    net: Net::solo(ex.m.n),
                    reuse: None,
                };
                let c = train_candidates(p, &rf).unwrap();
                let c = c.into_iter().find(|c| c.grid_key() == key).unwrap();
                match &c.model {
                    CandModel::Linear(w) => members.push(RawLinear::from_standardised(w, &sg)),
                    CandModel::Boosted(b) => ensembles.push(b.clone()),
                    CandModel::Gaussian(_) => panic!("the Gaussian model is refitted"),
                }
            }
            // Boosting: the rotation ensembles themselves, averaged when scoring.
            if p.method == Method::GradientBoosting {
                assert_eq!(op.scorer, Scorer::Boosted { members: ensembles });
                assert!(tr.refits.is_empty());
                continue;
            }
            let Scorer::Linear {
                raw,
                w_standardised,
                ..
            } = &op.scorer
            else {
                panic!("linear")
            };
            for j in 0..raw.v.len() {
                let mean = (members[0].v[j] + members[1].v[j] + members[2].v[j]) / 3.0;
                assert!((raw.v[j] - mean).abs() <= 1e-12 * (1.0 + mean.abs()), "{j}");
            }
            // Its standardised form scores as the raw one.
            let back = RawLinear::from_standardised(w_standardised, &st);
            let (x, y) = (back.scores(&ex.m, &all), raw.scores(&ex.m, &all));
            assert!(
                x.iter()
                    .zip(&y)
                    .all(|(a, b)| (a - b).abs() < 1e-9 * (1.0 + b.abs()))
            );
            assert!(tr.refits.is_empty());
        }
        tr
    }

    #[test]
    fn rotated_selection_of_the_svms_and_the_gaussian_model() {
        let mut p = MethodParams::new(Method::LinearSvmTuned);
        p.c_grid = Some(vec![0.01, 1.0]);
        check_rotated(&p);
        let mut p = MethodParams::new(Method::ZSvm);
        p.c_grid = Some(vec![0.01, 0.1]);
        p.z_grid = Some(vec![1.0, 3.0, 10.0]);
        let tr = check_rotated(&p);
        assert_eq!(tr.candidates.len(), 6);
        let mut p = MethodParams::new(Method::DifferentCost);
        p.c_grid = Some(vec![0.01, 0.1]);
        check_rotated(&p);
        let tr = check_rotated(&MethodParams::new(Method::Gaussian));
        assert_eq!(tr.refits.len(), 1);
        let mut p = MethodParams::new(Method::GradientBoosting);
        p.gbt = Some(BoostingParams {
            trees: 20,
            ..BoostingParams::default()
        });
        let tr = check_rotated(&p);
        // The rotation ensembles learn the planted rule: validation F1 well above chance.
        assert!(
            tr.primary.validation.f1 > 0.5,
            "{:?}",
            tr.primary.validation
        );
    }

    #[test]
    fn gradient_boosting_params_are_checked() {
        let mut p = MethodParams::new(Method::GradientBoosting);
        p.gbt = Some(BoostingParams {
            learning_rate: 0.0,
            ..BoostingParams::default()
        });
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("gbt.learning_rate"), "{e}");
        p.gbt = Some(BoostingParams {
            trees: 0,
            ..BoostingParams::default()
        });
        assert!(p.validate().unwrap_err().to_string().contains("gbt.trees"));
        p.gbt = None;
        p.expand = Some(super::super::data::HatExpansion {
            distance_knots_m: vec![0.0, 0.1],
        });
        let e = p.validate().unwrap_err().to_string();
        assert!(
            e.contains("expand") && e.contains("gradient_boosting"),
            "{e}"
        );
        let mut p = MethodParams::new(Method::LogisticRegression);
        p.gbt = Some(BoostingParams::default());
        let e = p.validate().unwrap_err().to_string();
        assert!(
            e.contains("gbt") && e.contains("logistic_regression"),
            "{e}"
        );
    }

    /// A fold training on `train` with no validation rows, seed 1.
    fn training_fold<'a>(ex: &'a Examples, train: &'a [u32], st: &'a Standardiser) -> Fold<'a> {
        Fold {
            ex,
            train,
            validation: &[],
            st,
            expand: None,
            seed: 1,
            paths: None,
            net: Net::solo(ex.m.n),
            reuse: None,
        }
    }

    /// `svm_solver = { cutting_plane_gap }` reaches the different-cost SVM's trainings: each
    /// converges to the certified gap, at an objective no worse than the dual solver's beyond
    /// that gap; a gap outside (0, 1) is refused naming the param.
    #[test]
    fn the_cutting_plane_svm_solver_is_used_and_checked() {
        let ex = examples(4, 300, 7);
        let train = ex.rows_of(&["s0".into(), "s1".into(), "s2".into()]);
        let st = Standardiser::fit(&ex.m, &train);
        let f = training_fold(&ex, &train, &st);
        let mut p = MethodParams::new(Method::DifferentCost);
        let (np, nn) = ex.counts(&train);
        let (cp, c) = (0.1 * nn as f64 / np as f64, 0.1);
        let dual = f.svm(&train, cp, c, &p);
        p.svm_solver = Some(SvmSolver {
            cutting_plane_gap: 1e-4,
        });
        assert!(p.validate().is_ok());
        let planes = f.svm(&train, cp, c, &p);
        assert!(planes.converged && planes.alpha.is_empty());
        let s = DcdSettings {
            c_pos: cp,
            c_neg: c,
            ..DcdSettings::default()
        };
        let obj = |w: &[f64]| dcd::primal_objective(&ex.m, &ex.y, &train, &st, &s, w);
        assert!(
            obj(&planes.w) <= obj(&dual.w) * (1.0 + 1e-4),
            "{} vs {}",
            obj(&planes.w),
            obj(&dual.w)
        );
        // Z-SVM's positive part comes from the planes.
        let wp = planes.positive_part(&ex.m, &ex.y, &train, &st);
        assert_eq!(Some(&wp), planes.positive.as_ref());
        // The C grid as one warm-started path: each C certified, at C₊ = C·n₋/n₊, no worse
        // than the dual solver's fit at that C beyond the gap.
        p.c_grid = Some(vec![0.1, 0.01]);
        let cands = train_candidates(&p, &f).expect("trains");
        assert_eq!(cands.len(), 2);
        for (cd, c) in cands.iter().zip([0.1, 0.01]) {
            assert_eq!(cd.hyper["c"], c);
            assert_eq!(cd.hyper["c_pos"], c * nn as f64 / np as f64);
            assert!(
                cd.converged && cd.gap.is_some_and(|g| g <= 1e-4),
                "{:?}",
                cd.gap
            );
            let s = DcdSettings {
                c_pos: c * nn as f64 / np as f64,
                c_neg: c,
                ..DcdSettings::default()
            };
            let CandModel::Linear(w) = &cd.model else {
                panic!("a linear model")
            };
            let dual = f.svm(
                &train,
                s.c_pos,
                c,
                &MethodParams::new(Method::DifferentCost),
            );
            let obj = |w: &[f64]| dcd::primal_objective(&ex.m, &ex.y, &train, &st, &s, w);
            assert!(obj(w) <= obj(&dual.w) * (1.0 + 1e-4), "C = {c}");
        }
        p.c_grid = None;
        for bad in [0.0, 1.0] {
            p.svm_solver = Some(SvmSolver {
                cutting_plane_gap: bad,
            });
            let e = p.validate().unwrap_err().to_string();
            assert!(e.contains("svm_solver.cutting_plane_gap"), "{e}");
        }
        // `lockstep` where there are C paths to train side by side, and only there.
        p.svm_solver = Some(SvmSolver {
            cutting_plane_gap: 0.01,
        });
        p.lockstep = Some(true);
        p.validate().unwrap();
        assert!(trains_in_lockstep(&p));
        p.svm_solver = None;
        let e = p.validate().unwrap_err().to_string();
        assert!(
            e.contains("lockstep") && e.contains("dual coordinate descent"),
            "{e}"
        );
        let mut z = MethodParams::new(Method::ZSvm);
        z.lockstep = Some(true);
        let e = z.validate().unwrap_err().to_string();
        assert!(e.contains("lockstep") && e.contains("z_svm"), "{e}");
        let mut ssvm = MethodParams::new(Method::SsvmF1);
        assert!(trains_in_lockstep(&ssvm));
        assert_eq!(lockstep_row_bytes(&ssvm), SSVM_PATH_ROW_BYTES);
        ssvm.lockstep = Some(false);
        ssvm.validate().unwrap();
        assert!(!trains_in_lockstep(&ssvm));
        // Paths trained one by one set nothing aside for paths side by side.
        assert_eq!(lockstep_row_bytes(&ssvm), 0);
        assert_eq!(lockstep_row_bytes(&p), 0);
        p.svm_solver = Some(SvmSolver {
            cutting_plane_gap: 0.01,
        });
        assert_eq!(lockstep_row_bytes(&p), CP_PATH_ROW_BYTES);
    }

    /// Every SVM fit records its relative duality gap: (P(w) − D)/P(w), P worked out here from
    /// the dense standardised rows, D = Σα − ½‖w‖² for the dual solver and the planes' bound
    /// (at most the gap asked for) for cutting planes; the candidates carry it, the largest of
    /// a candidate's fits (focused re-sampling's two).
    #[test]
    fn every_svm_fit_records_its_certified_duality_gap() {
        let ex = examples(4, 300, 7);
        let train = ex.rows_of(&["s0".into(), "s1".into(), "s2".into()]);
        let st = Standardiser::fit(&ex.m, &train);
        let f = training_fold(&ex, &train, &st);
        let (np, nn) = ex.counts(&train);
        let (cp, c) = (0.1 * nn as f64 / np as f64, 0.1);
        let dense_primal = |w: &[f64]| {
            let mut z = vec![0.0; w.len()];
            let mut loss = 0.0;
            for &i in &train {
                ex.m.with_row(i as usize, |r| st.z_into(r, &mut z));
                let yi = ex.y[i as usize];
                let (sgn, ci) = if yi { (1.0, cp) } else { (-1.0, c) };
                loss += ci * (1.0 - sgn * dot(w, &z)).max(0.0);
            }
            0.5 * dot(w, w) + loss
        };
        let mut p = MethodParams::new(Method::DifferentCost);
        for max_epochs in [3, 1000] {
            p.svm_max_epochs = max_epochs;
            let fit = f.svm(&train, cp, c, &p);
            let pd = dense_primal(&fit.w);
            let want = (pd - dcd::dual_objective(&fit.alpha, &fit.w)) / pd;
            assert!(
                (fit.relative_gap - want).abs() <= 1e-9,
                "{} vs {want}",
                fit.relative_gap
            );
            if max_epochs == 3 {
                assert!(fit.relative_gap > 1e-3, "{}", fit.relative_gap);
            }
        }
        p.svm_max_epochs = 1000;
        p.svm_solver = Some(SvmSolver {
            cutting_plane_gap: 1e-3,
        });
        let planes = f.svm(&train, cp, c, &p);
        assert!(planes.converged && planes.relative_gap <= 1e-3 && planes.relative_gap >= 0.0);
        // The planes' bound is a bound: the dual solver run tight cannot beat it.
        let tight = f.svm(
            &train,
            cp,
            c,
            &MethodParams {
                svm_epsilon: 1e-8,
                svm_max_epochs: 1_000_000,
                ..MethodParams::new(Method::DifferentCost)
            },
        );
        let p_star = dense_primal(&tight.w);
        let bound = dense_primal(&planes.w) * (1.0 - planes.relative_gap);
        assert!(bound <= p_star * (1.0 + 1e-9), "{bound} > {p_star}");
        // The candidates carry them: the dual solver's, and focused re-sampling's largest of
        // its two fits.
        let mut fr = MethodParams::new(Method::FocusedResampling);
        fr.c_grid = Some(vec![0.1]);
        fr.ratio_grid = Some(vec![2.0]);
        let cands = train_candidates(&fr, &f).expect("trains");
        let first = f.svm(&train, 0.1, 0.1, &fr);
        for cd in &cands {
            let g = cd.gap.expect("an SVM candidate has a gap");
            assert!(g >= first.relative_gap && g.is_finite(), "{g}");
        }
    }

    #[test]
    fn the_ssvm_formulation_reaches_the_solver_and_is_checked() {
        let ex = examples(5, 300, 3);
        // Scenes s0, s1 (no positives) and s3: positions 0..300, 300..600, 600..900.
        let train = ex.rows_of(&["s0".into(), "s1".into(), "s3".into()]);
        assert_eq!(scene_ranges(&ex, &train), vec![0..300, 300..600, 600..900]);
        let st = Standardiser::fit(&ex.m, &train);
        let f = training_fold(&ex, &train, &st);
        let mut p = MethodParams::new(Method::SsvmF1);
        p.c_grid = Some(vec![10.0]);
        p.epsilon = 1e-3;
        let w_of = |p: &MethodParams| match &fit_ssvm(p, &f)[0].model {
            CandModel::Linear(w) => w.clone(),
            _ => unreachable!(),
        };
        let pooled = w_of(&p);
        p.formulation = Some(Formulation {
            slack: ssvm::Slack::PerScene,
            bias: false,
            standardise: true,
        });
        let per_scene = w_of(&p);
        let s = SsvmSettings {
            c: 10.0,
            epsilon: 1e-3,
            max_iterations: p.max_iterations,
            drop_after: p.drop_after,
            slack: ssvm::Slack::PerScene,
            bias: false,
            loss: p.loss,
        };
        let direct = ssvm::train_path_scenes(
            &ex.m,
            &ex.y,
            &train,
            &[0..300, 300..600, 600..900],
            &st,
            &s,
            &[10.0],
        );
        assert_eq!(per_scene, direct[0].solution().w);
        assert_eq!(per_scene[3], 0.0, "no bias");
        assert_ne!(per_scene, pooled);
        assert!(p.validate().is_ok());
        // Only the S-SVM has a formulation; unknown keys and values are refused.
        let mut q = MethodParams::new(Method::LogisticRegression);
        q.formulation = Some(Formulation::default());
        let e = q.validate().unwrap_err().to_string();
        assert!(
            e.contains("formulation") && e.contains("logistic_regression"),
            "{e}"
        );
        for bad in [
            r#"{"method":"ssvm_f1","formulation":{"slack":"per_image"}}"#,
            r#"{"method":"ssvm_f1","formulation":{"scale":false}}"#,
        ] {
            let e = serde_json::from_str::<MethodParams>(bad)
                .unwrap_err()
                .to_string();
            assert!(e.contains("per_image") || e.contains("scale"), "{e}");
        }
        // `new` leaves the formulation unset (the train stage resolves it for its key).
        let json = serde_json::to_string(&MethodParams::new(Method::SsvmF1)).unwrap();
        assert!(!json.contains("formulation"), "{json}");
    }

    #[test]
    fn rotated_selection_of_the_ssvm_keeps_every_solution() {
        let mut p = MethodParams::new(Method::SsvmF1);
        p.c_grid = Some(vec![0.1, 10.0]);
        p.epsilon = 0.01;
        let tr = check_rotated(&p);
        for c in &tr.candidates {
            assert!(c.ssvm.is_none());
            assert!(c.rotations.iter().all(|r| r.ssvm.is_some()));
        }
        // The trace is rotation 1's at the primary C, scored on its validation group.
        assert!(!tr.trace.is_empty());
        assert!(
            tr.trace
                .iter()
                .all(|t| (0.0..=1.0).contains(&t.validation_f1_zero))
        );
        assert!(
            tr.trace
                .windows(2)
                .all(|w| w[1].it.iteration == w[0].it.iteration + 1)
        );
        assert_eq!(tr.iterates.len(), tr.trace.len());
    }

    /// A round with a widened grid that takes the fits an earlier round kept gives the model
    /// a fresh training with that grid gives, and trains only the new values: for each method
    /// whose fits are kept one by one.
    #[test]
    fn a_widened_round_reusing_kept_fits_is_the_fresh_training() {
        let (ex, group_rows, all, st) = rotated_fixture();
        let standardise = |r: &[u32]| Standardiser::fit(&ex.m, r);
        let json = |t: &Trained| {
            let c: Vec<_> = t
                .candidates
                .iter()
                .map(|c| (&c.hyper, c.validation_zero, c.validation_tuned))
                .collect();
            serde_json::to_string(&(&t.primary, &t.points, c)).unwrap()
        };
        for method in [
            Method::RandomUndersampling,
            Method::FocusedResampling,
            Method::ZSvm,
            Method::LinearSvmTuned,
            Method::DifferentCost,
        ] {
            let narrow = {
                let mut p = MethodParams::new(method);
                p.c_grid = Some(vec![0.01, 0.1]);
                p.ratio_grid = Some(vec![1.0, 3.0]);
                p.z_grid = Some(vec![1.0, 2.0]);
                p
            };
            // One value past an edge of every grid the method has.
            let wide = {
                let mut p = narrow.clone();
                p.c_grid = Some(vec![0.01, 0.1, 1.0]);
                p.ratio_grid = Some(vec![1.0, 3.0, 9.0]);
                p.z_grid = Some(vec![1.0, 2.0, 4.0]);
                p
            };
            let cache = FitCache::default();
            let fold = |reuse| Fold {
                reuse,
                ..rotated_fold(&ex, &all, &st)
            };
            fit_rotated(&narrow, &fold(Some(&cache)), &group_rows, &standardise).unwrap();
            let kept = cache.len();
            assert!(kept > 0, "{}", method.name());
            assert_eq!(cache.taken(), 0);
            let reused =
                fit_rotated(&wide, &fold(Some(&cache)), &group_rows, &standardise).unwrap();
            let fresh = fit_rotated(&wide, &fold(None), &group_rows, &standardise).unwrap();
            assert_eq!(json(&reused), json(&fresh), "{}", method.name());
            // Every fit of the first round was taken once, and only new ones were trained.
            assert_eq!(cache.taken(), kept, "{}", method.name());
            assert!(cache.len() > kept, "{}", method.name());
        }
    }

    /// Rotated selection with the C paths trained ahead in lockstep (the S-SVM's; the tuned
    /// and the different-cost SVM's under the cutting-plane solver) gives the model it gives
    /// when each rotation trains its own path, and takes every path it was given.
    #[test]
    fn a_fit_from_lockstep_paths_is_the_fit_that_trains_them() {
        let (ex, group_rows, all, st) = rotated_fixture();
        let standardise = |r: &[u32]| Standardiser::fit(&ex.m, r);
        let mut ssvm = MethodParams::new(Method::SsvmF1);
        ssvm.c_grid = Some(vec![0.1, 10.0]);
        ssvm.epsilon = 1e-2;
        let cutting_planes = |method| {
            let mut p = MethodParams::new(method);
            p.c_grid = Some(vec![0.1, 0.01, 1.0]);
            p.svm_solver = Some(SvmSolver {
                cutting_plane_gap: 1e-3,
            });
            // Off unless asked for.
            assert!(!trains_in_lockstep(&p));
            p.lockstep = Some(true);
            p
        };
        let methods = [
            ssvm,
            cutting_planes(Method::DifferentCost),
            cutting_planes(Method::LinearSvmTuned),
        ];
        let mut dcd = MethodParams::new(Method::DifferentCost);
        dcd.c_grid = Some(vec![0.1]);
        for p in methods.iter().chain([&dcd]) {
            let fold = |paths| Fold {
                paths,
                ..rotated_fold(&ex, &all, &st)
            };
            let alone = fit_rotated(p, &fold(None), &group_rows, &standardise).unwrap();
            let json = |t: &Trained| {
                serde_json::to_string(&(&t.primary, &t.points, &t.trace, &t.iterates)).unwrap()
            };
            let trainings = group_rows
                .iter()
                .map(|val| {
                    let train = rotation_train(&all, val);
                    let st = standardise(&train);
                    (train, st, true)
                })
                .collect();
            let paths = train_lockstep(p, &ex, trainings, Net::solo(ex.m.n));
            let name = p.method.name();
            // The dual solver trains nothing ahead.
            let ahead = if trains_in_lockstep(p) { 3 } else { 0 };
            assert_eq!(paths.len(), ahead, "{name}");
            let f = Fold {
                paths: Some(&paths),
                ..fold(None)
            };
            let shared = fit_rotated(p, &f, &group_rows, &standardise).unwrap();
            assert!(paths.is_empty(), "{name}: every path is taken");
            assert_eq!(json(&shared), json(&alone), "{name}");
        }
        // A cutting-plane path is taken only at the costs and multipliers it was trained for.
        let p = &methods[1];
        let train = rotation_train(&all, &group_rows[0]);
        let st0 = standardise(&train);
        let paths = train_lockstep(
            p,
            &ex,
            vec![(train.clone(), st0.clone(), true)],
            Net::solo(ex.m.n),
        );
        let c_pos = cp_positive_cost(p.method, ex.counts(&train));
        let cs = p.c_grid(p.method);
        assert!(
            paths
                .take_cp(&train, &st0, (c_pos * 2.0, 1.0), &cs)
                .is_none()
        );
        assert!(
            paths
                .take_cp(&train, &st0, (c_pos, 1.0), &cs[..1])
                .is_none()
        );
        assert!(paths.take(&train, &st0).is_none(), "not an S-SVM path");
        assert_eq!(
            paths
                .take_cp(&train, &st0, (c_pos, 1.0), &cs)
                .map(|f| f.len()),
            Some(3)
        );
    }

    /// `iterate = "validation_best"`, holdout: each operating point is the (C, iteration)
    /// best on validation among every recorded iterate, each scored here by hand; every C's
    /// candidate keeps its solution's figures (the converged optimum's) and its best iterates.
    #[test]
    fn holdout_selection_takes_the_validation_best_iterate() {
        let ex = examples(6, 400, 5);
        let train = ex.rows_of(&["s0".into(), "s1".into(), "s2".into(), "s3".into()]);
        let validation = ex.rows_of(&["s4".into(), "s5".into()]);
        let st = Standardiser::fit(&ex.m, &train);
        let f = Fold {
            ex: &ex,
            train: &train,
            validation: &validation,
            st: &st,
            expand: None,
            seed: 3,
            paths: None,
            net: Net::solo(ex.m.n),
            reuse: None,
        };
        let mut p = MethodParams::new(Method::SsvmF1);
        p.c_grid = Some(vec![0.1, 10.0]);
        p.epsilon = 0.01;
        let converged = fit(&p, &f).unwrap();
        p.iterate = Some(IterateRule::ValidationBest);
        let tr = fit(&p, &f).unwrap();
        // The same solutions, so the same per-C figures.
        assert_eq!(tr.candidates.len(), converged.candidates.len());
        for (a, b) in tr.candidates.iter().zip(&converged.candidates) {
            assert_eq!(a.hyper, b.hyper);
            assert_eq!(a.validation_zero, b.validation_zero);
            assert_eq!(a.validation_tuned, b.validation_tuned);
            assert!(b.iterates.is_none() && a.iterates.is_some());
        }
        // Every iterate by hand, from the solver's own path.
        let y: Vec<bool> = validation.iter().map(|&i| ex.y[i as usize]).collect();
        let (settings, cs) = ssvm_settings(&p);
        let scenes = scene_ranges(&ex, &train);
        let fits = ssvm::train_path_on(f.net, &ex.m, &ex.y, &train, &scenes, &st, &settings, &cs);
        let mut all: Vec<(usize, usize, Prf, f64, Prf)> = Vec::new();
        for (k, fit) in fits.iter().enumerate() {
            for (t, it) in fit.iterates.iter().enumerate() {
                let sc = RawLinear::from_standardised(&it.w, &st).scores(&ex.m, &validation);
                let (thr, tuned) = best_f1_threshold(&sc, &y);
                all.push((k, t, prf_at(&sc, &y, 0.0), thr, tuned));
            }
            let b = tr.candidates[k].iterates.as_ref().unwrap();
            assert_eq!(b.scored as usize, fit.iterates.len());
        }
        assert!(all.len() > 2 * cs.len(), "too few iterates to choose from");
        for (i, op) in tr.points.iter().enumerate() {
            let f1 = |e: &(usize, usize, Prf, f64, Prf)| if i == 0 { e.2.f1 } else { e.4.f1 };
            let best = all.iter().map(f1).fold(f64::MIN, f64::max);
            let e = all.iter().find(|e| f1(e) == best).unwrap();
            assert_eq!(op.validation.f1, best);
            assert_eq!(op.hyper["c"], cs[e.0]);
            assert_eq!(op.hyper["iteration"], e.1 as f64);
            assert_eq!(op.threshold, if i == 0 { 0.0 } else { e.3 });
            let w = &fits[e.0].iterates[e.1].w;
            assert_eq!(op.scorer, Scorer::linear(w, &st, None));
            // At least as good on validation as the converged optimum at this rule.
            assert!(op.validation.f1 >= converged.points[i].validation.f1);
            // Each C's best iterate is the best among its own.
            for (k, c) in tr.candidates.iter().enumerate() {
                let b = c.iterates.as_ref().unwrap();
                let mine = all
                    .iter()
                    .filter(|e| e.0 == k)
                    .map(f1)
                    .fold(f64::MIN, f64::max);
                assert_eq!([&b.zero, &b.tuned][i].validation.f1, mine);
                assert_eq!(c.selected_f1(ThresholdRule::BOTH[i]), mine);
            }
            assert!(op.at_grid_edge.iter().all(|x| !x.contains("iteration")));
        }
        // Only the S-SVM has iterates.
        let mut bad = MethodParams::new(Method::LinearSvmTuned);
        bad.iterate = Some(IterateRule::ValidationBest);
        let e = bad.validate().unwrap_err();
        assert!(format!("{e}").contains("iterate"), "{e}");
    }

    /// `iterate = "validation_best"`, rotated: iterate t is each rotation's min(t, last), the
    /// pooled F1 of the chosen (C, t) is the best over every t, and the model is the mean of
    /// the rotations' iterates t.
    #[test]
    fn rotated_selection_takes_the_validation_best_iterate() {
        let (ex, group_rows, all, st) = rotated_fixture();
        let standardise = |r: &[u32]| Standardiser::fit(&ex.m, r);
        let f = rotated_fold(&ex, &all, &st);
        let mut p = MethodParams::new(Method::SsvmF1);
        p.c_grid = Some(vec![0.1, 10.0]);
        p.epsilon = 0.01;
        let converged = fit_rotated(&p, &f, &group_rows, &standardise).unwrap();
        p.iterate = Some(IterateRule::ValidationBest);
        let tr = fit_rotated(&p, &f, &group_rows, &standardise).unwrap();
        for (a, b) in tr.candidates.iter().zip(&converged.candidates) {
            assert_eq!(a.validation_zero, b.validation_zero);
            assert_eq!(a.validation_tuned, b.validation_tuned);
            assert_eq!(a.rotations, b.rotations);
        }
        // Each rotation's path by hand.
        let (settings, cs) = ssvm_settings(&p);
        let mut paths = Vec::new();
        for val in &group_rows {
            let train = rotation_train(&all, val);
            let sg = Standardiser::fit(&ex.m, &train);
            let scenes = scene_ranges(&ex, &train);
            let fits =
                ssvm::train_path_on(f.net, &ex.m, &ex.y, &train, &scenes, &sg, &settings, &cs);
            paths.push((fits, sg));
        }
        let y: Vec<bool> = group_rows
            .iter()
            .flatten()
            .map(|&i| ex.y[i as usize])
            .collect();
        for (i, op) in tr.points.iter().enumerate() {
            let mut best = (f64::MIN, 0, 0);
            for k in 0..cs.len() {
                let n = paths
                    .iter()
                    .map(|(f, _)| f[k].iterates.len())
                    .max()
                    .unwrap();
                assert_eq!(
                    tr.candidates[k].iterates.as_ref().unwrap().scored as usize,
                    n
                );
                for t in 0..n {
                    let mut sc = Vec::new();
                    for ((fits, sg), val) in paths.iter().zip(&group_rows) {
                        let its = &fits[k].iterates;
                        let w = &its[t.min(its.len() - 1)].w;
                        sc.extend(RawLinear::from_standardised(w, sg).scores(&ex.m, val));
                    }
                    let v = if i == 0 {
                        prf_at(&sc, &y, 0.0).f1
                    } else {
                        best_f1_threshold(&sc, &y).1.f1
                    };
                    if v > best.0 {
                        best = (v, k, t);
                    }
                }
            }
            assert_eq!(op.validation.f1, best.0);
            assert_eq!(op.hyper["c"], cs[best.1]);
            assert_eq!(op.hyper["iteration"], best.2 as f64);
            let members: Vec<RawLinear> = paths
                .iter()
                .map(|(fits, sg)| {
                    let its = &fits[best.1].iterates;
                    RawLinear::from_standardised(&its[best.2.min(its.len() - 1)].w, sg)
                })
                .collect();
            assert_eq!(op.scorer, Scorer::mean_linear(&members, &st, None));
        }
    }

    #[test]
    fn a_rotation_without_training_positives_is_an_error() {
        let ex = examples(2, 300, 1);
        let all: Vec<u32> = (0..ex.m.n as u32).collect();
        let st = Standardiser::fit(&ex.m, &all);
        let standardise = |r: &[u32]| Standardiser::fit(&ex.m, r);
        let f = Fold {
            ex: &ex,
            train: &all,
            validation: &[],
            st: &st,
            expand: None,
            seed: 1,
            paths: None,
            net: Net::solo(ex.m.n),
            reuse: None,
        };
        // Group 1 is scene s1, which has no positives; validating on it fails.
        let groups = vec![ex.rows_of(&["s0".into()]), ex.rows_of(&["s1".into()])];
        let e = fit_rotated(
            &MethodParams::new(Method::Gaussian),
            &f,
            &groups,
            &standardise,
        )
        .unwrap_err();
        assert!(
            e.contains("rotation 1 of 2") || e.contains("rotation 2 of 2"),
            "{e}"
        );
    }

    #[test]
    fn selection_reads_each_candidates_scores_once_and_keeps_the_best_ones() {
        let yv = [true, false, true, false];
        let scores = [
            vec![-1.0, 1.0, -1.0, 1.0],
            // Perfect at zero and tuned.
            vec![1.0, -1.0, 2.0, -1.0],
            // A false positive at zero; no threshold separates it from a positive.
            vec![1.0, 1.0, 1.0, -1.0],
        ];
        let hypers: Vec<BTreeMap<String, f64>> = (0..3)
            .map(|k| BTreeMap::from([("c".to_owned(), f64::from(k))]))
            .collect();
        for keep in [0, 1] {
            let mut asked = Vec::new();
            let (best, cands, kept) = select(&yv, &hypers, keep, |k| {
                asked.push(k);
                scores[k].clone()
            })
            .unwrap();
            assert_eq!(
                asked,
                vec![0, 1, 2],
                "each candidate scored once, in grid order"
            );
            assert_eq!((best[0].0, best[1].0), (1, 1));
            assert_eq!(kept, scores[1]);
            assert_eq!(cands.len(), 3);
            assert!((cands[2].validation_zero.f1 - 0.8).abs() < 1e-12);
        }
    }
}
