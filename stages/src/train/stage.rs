//! The `train` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, FixedSizeListArray, Float64Array, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};

use pipeline::stage::{ParamBound, bounded, closed, positive};
use pipeline::{Bound, Input, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::affordance::Affordance;
use crate::core::formats::split::{SplitFile, read_positives};
use crate::core::table::write_parquet;
use crate::learn::data::{SpillTo, Standardiser, load_examples, memory_wanted, spill_for};
use crate::learn::methods::{
    Fold, Method, MethodParams, Selection, fit, fit_rotated, lockstep_row_bytes, rotation_groups,
    rotation_train, train_lockstep, trains_in_lockstep,
};
use crate::learn::model::{MODEL_FORMAT, Model};
use crate::learn::ranks::{Comm, Net, deal};
use crate::learn::widening::{FoldChoice, Widener};

/// The stage.
#[derive(Debug, Clone)]
pub struct Train {
    p: MethodParams,
}

impl Train {
    /// The affordances (of the split; this part's alone when the stage is cut) and folds
    /// this stage trains: its `affordances` and `folds`, or all the split has.
    fn what_to_train(&self, split: &SplitFile) -> Result<(Vec<Affordance>, Vec<u32>), StageError> {
        let p = &self.p;
        let mut affordances = p
            .affordances
            .clone()
            .unwrap_or_else(|| split.params.affordances.clone());
        for a in &affordances {
            if !split.params.affordances.contains(a) {
                return Err(StageError::Failed(format!(
                    "affordance {} is not in the split (it has {}); add it to the split's \
                     `affordances`",
                    a.name(),
                    split
                        .params
                        .affordances
                        .iter()
                        .map(|a| a.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
        }
        if let Some(part) = p.part {
            affordances.retain(|a| *a == part);
        }
        let folds: Vec<u32> = p
            .folds
            .clone()
            .unwrap_or_else(|| split.folds.iter().map(|f| f.fold).collect());
        for f in &folds {
            if !split.folds.iter().any(|s| s.fold == *f) {
                return Err(StageError::Failed(format!(
                    "fold {f} is not in the split (it has {} folds)",
                    split.folds.len()
                )));
            }
        }
        Ok((affordances, folds))
    }
    /// Bytes the method holds per example row besides [`crate::learn::data::ROW_BYTES`], with `folds`
    /// folds trained: the lockstep paths ([`trains_in_lockstep`]) train side by side and their
    /// state is set aside for each path a row is in — under rotated selection a row is in the R − 1 rotations of the
    /// k − 1 folds that do not test its scene, under holdout in at most k − 1 folds.
    fn extra_row_bytes(&self, folds: usize) -> u64 {
        let p = &self.p;
        let other_folds = folds.saturating_sub(1).max(1);
        let paths_per_row = match p.selection {
            Selection::Holdout => other_folds,
            Selection::Rotated => other_folds * (p.rotations as usize).saturating_sub(1).max(1),
        } as u64;
        lockstep_row_bytes(p) * paths_per_row
    }
}

impl Stage for Train {
    const KIND: &'static str = "train";
    /// 13: the linear SVM baselines record each fit's relative duality gap (`duality_gap`).
    /// 14: the S-SVM's sums over rows per scene (rank-independent). 15: the cutting-plane
    /// SVMs' (`svm_solver`) likewise, so they share their rows over ranks too. 16: a
    /// degenerate model's `flags`. 17: grids widened past an edge choice (`widen_grids`,
    /// `grid_widening`). 18: a fold model's `params` are the stage's as written, not the
    /// widened round's; `widened_rounds_sent_bytes`.
    const VERSION: u32 = 18;
    const MODE: Mode = Mode::DatasetWide;
    type Params = MethodParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("folds[]", 0.0, 99.0).note(" (a fold of the split)"),
        bounded("seed", Bound::Closed(0.0), Bound::Unbounded),
        positive("c_grid[]", 1e12),
        positive("ratio_grid[]", 1e6).note(" (negatives per positive)"),
        positive("z_grid[]", 1e6),
        positive("loss.beta", 1000.0),
        positive("epsilon", 1.0).note(" (of the loss, which is in [0, 1])"),
        closed("max_iterations", 1.0, 100_000.0)
            .note(" (each iteration keeps its plane and iterate in memory)"),
        closed("drop_after", 0.0, 100_000.0).note(" (iterations)"),
        positive("svm_epsilon", 1000.0),
        closed("svm_max_epochs", 1.0, 1_000_000.0),
        bounded(
            "svm_solver.cutting_plane_gap",
            Bound::Open(0.0),
            Bound::Open(1.0),
        ),
        positive("min_sigma_m", 10.0).note(" m"),
        closed("expand.distance_knots_m[]", -100.0, 100.0).note(" m (strictly increasing)"),
        closed("rotations", 2.0, 100.0).note(" (each rotation trains every candidate once)"),
        closed("gbt.trees", 1.0, 10_000.0).note(" (each tree is kept in the model file)"),
        positive("gbt.learning_rate", 1.0),
        closed("gbt.max_depth", 1.0, 16.0),
        closed("gbt.l2", 0.0, 1e9),
        closed("gbt.min_leaf_weight", 0.0, 1e9),
        closed("widen_grids", 0.0, 8.0)
            .note(" (widenings per grid edge; each trains the folds again)"),
    ];

    fn from_params(p: MethodParams) -> Result<Self, ParamError> {
        p.validate()?;
        let p = p.resolved();
        p.validate()?;
        Ok(Self { p })
    }
    /// The params with the method's defaults resolved ([`MethodParams::resolved`]).
    fn checked_params(&self) -> Option<MethodParams> {
        Some(self.p.clone())
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("features", "feature shards (featurise)").labelled(),
            Slot::single("split", "the split (split)"),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single(
            "models",
            "<affordance>/fold-<k>.json and final.json models, S-SVM iterates, summary.json",
        )];
        O
    }
    fn describe(&self) -> String {
        match self.p.part {
            Some(a) => format!("train {} ({})", self.p.method.name(), a.name()),
            None => format!("train {}", self.p.method.name()),
        }
    }

    /// One part per affordance it trains (its `affordances`, or the three built-in ones: a
    /// part whose affordance the split lacks trains nothing; a pipeline with other affordances
    /// names them here to cut them into parts). An affordance's folds and rotations stay
    /// together, so the S-SVM still trains them in lockstep.
    fn parts(&self) -> Vec<(String, MethodParams)> {
        if self.p.part.is_some() {
            return Vec::new();
        }
        let set = self
            .p
            .affordances
            .clone()
            .unwrap_or_else(|| Affordance::BUILTIN.to_vec());
        if set.len() < 2 {
            return Vec::new();
        }
        set.into_iter()
            .map(|a| {
                let mut p = self.p.clone();
                p.part = Some(a);
                (a.name().to_owned(), p)
            })
            .collect()
    }

    /// The parts' affordance directories side by side, their summaries' and timings' rows
    /// concatenated in part order.
    fn gather(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let parts = ctx.input("parts")?.many()?;
        let out = ctx.output_dir("models")?;
        let mut rows = Vec::new();
        let mut timings = serde_json::Map::new();
        let mut held = serde_json::Map::new();
        let mut summary = RunSummary::default();
        for (_, dir) in &parts {
            let read = |f: &str| -> Result<serde_json::Value, StageError> {
                let p = dir.join(f);
                let text =
                    std::fs::read_to_string(&p).map_err(|e| StageError::io("read", &p, e))?;
                serde_json::from_str(&text)
                    .map_err(|e| StageError::invalid_input(&p, format!("not JSON: {e}")))
            };
            let s = read("summary.json")?;
            for r in s["models"].as_array().into_iter().flatten() {
                if let (Some(a), Some(f1)) =
                    (r["affordance"].as_str(), r["validation"]["f1"].as_f64())
                {
                    let fold = r["fold"].as_u64().and_then(|k| u32::try_from(k).ok());
                    summary =
                        summary.with_metric(&validation_metric(a, fold), (f1 * 1e4).round() / 1e4);
                }
                rows.push(r.clone());
            }
            let t = read("timings.json")?;
            for (map, key) in [(&mut timings, "models"), (&mut held, "examples")] {
                if let Some(o) = t[key].as_object() {
                    map.extend(o.iter().map(|(k, v)| (k.clone(), v.clone())));
                }
            }
            for e in std::fs::read_dir(dir).map_err(|e| StageError::io("list", dir, e))? {
                let e = e.map_err(|e| StageError::io("list", dir, e))?;
                if e.path().is_dir() {
                    pipeline::export_dir::copy_tree(&e.path(), &out.join(e.file_name()))
                        .map_err(|err| StageError::io("copy", e.path(), err))?;
                }
            }
        }
        write_summaries(&out, self.p.method, rows, timings, held)?;
        Ok(summary)
    }

    fn memory_want(&self, inputs: &BTreeMap<&'static str, Input>) -> u64 {
        // What `run` claims, for the largest of its affordances (one is held at a time), the
        // dense copies it makes included.
        let Some((features, split)) = crate::learn::data::features_and_split(inputs) else {
            return 0;
        };
        let features = &fold_features(features, &split);
        let affordances: Vec<&str> = self
            .p
            .affordances
            .as_ref()
            .unwrap_or(&split.params.affordances)
            .iter()
            .filter(|a| self.p.part.is_none_or(|part| part == **a))
            .map(|a| a.name())
            .collect();
        let folds = self.p.folds.as_ref().map_or(split.folds.len(), Vec::len);
        // Dense copies made from the examples, per row: the hat expansion's f32 matrix, the
        // booster's f64 copy of a fold's training rows (counted for every row).
        let expand = self.p.expand.as_ref();
        let booster = self.p.method == Method::GradientBoosting;
        let dense_copies = |names: &[String]| {
            let d = expand.map_or(names.len(), |e| e.plan(names).0.width()) as u64;
            u64::from(expand.is_some()) * 4 * d + u64::from(booster) * 8 * d
        };
        memory_wanted(
            features,
            affordances.iter().copied(),
            self.extra_row_bytes(folds),
            (expand.is_some() || booster).then_some((self.p.features, &dense_copies as _)),
        )
    }

    fn ranks(&self) -> bool {
        // The cutting-plane trainings (the S-SVM's; the tuned and different-cost SVMs' under
        // `svm_solver`) and their selection share their work over ranks (see `learn::ranks`);
        // the other methods run on one process.
        crate::learn::methods::trains_over_ranks(&self.p)
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let p = &self.p;
        // Over ranks (an MPI launch) each rank holds a share of the scenes.
        let comm = ctx.comm().cloned();
        let split_dir = ctx.input("split")?.path()?.to_path_buf();
        let split = SplitFile::read(&split_dir)?;
        // The held-out sources' scenes are never read here.
        let features = fold_features(ctx.input("features")?.per_scene()?, &split);
        let positives = read_positives(&split_dir)?;
        let (affordances, folds) = self.what_to_train(&split)?;
        ctx.progress()
            .set_length((affordances.len() * folds.len()) as u64, "models");
        let out = ctx.output_dir("models")?;
        let mut summary_rows = Vec::new();
        let mut timings = serde_json::Map::new();
        let mut held_by_affordance = serde_json::Map::new();
        let mut summary = RunSummary::default();
        for a in &affordances {
            let empty = BTreeMap::new();
            let positives = positives.get(a.name()).unwrap_or(&empty);
            let (held, load_s) = self.load(
                ctx,
                &features,
                *a,
                positives,
                &split,
                folds.len(),
                comm.as_deref(),
            )?;
            held_by_affordance.insert(a.name().to_owned(), held.memory(ctx.memory_budget()));
            let sent_before = held.net.sent();
            if p.method == Method::GradientBoosting {
                booster_fits(
                    ctx.memory_budget(),
                    &held.ex,
                    &split.folds,
                    &folds,
                    a.name(),
                )?;
            }
            let dir = out.join(a.name());
            std::fs::create_dir_all(&dir)
                .map_err(|e| StageError::io("create directory", &dir, e))?;
            let fold_scenes = folds
                .iter()
                .map(|&k| held.fold_of(k))
                .collect::<Result<Vec<_>, _>>()?;
            // A method that trains in lockstep (the S-SVM by default; the cutting-plane SVMs
            // with `lockstep = true`) trains every fold's (and rotation's) C path first (and
            // the final model's rotations, once the folds have chosen its C, in a second
            // lockstep).
            // Wall seconds of the lockstep trainings (timings.json: examples.<affordance>).
            let mut lockstep_s = 0.0;
            // Over ranks: the bytes this rank sent training them (timings.json: ranks).
            let mut lockstep_sent = 0;
            // Seconds of the rounds a widened grid replaced (timings.json: examples).
            let mut replaced_s = 0.0;
            // Over ranks: the bytes this rank sent training the folds of those rounds.
            let mut replaced_sent = 0;
            // The folds, round after round while a choice sits at a grid's edge
            // (`widen_grids`, [`crate::learn::widening`]): each round trains every fold with
            // its grids; the last round's models are kept.
            let mut pa = p.clone();
            let mut widener = Widener::new(&pa);
            let folds_fitted = loop {
                let paths = trains_in_lockstep(&pa).then(|| {
                    ctx.progress()
                        .set_message(format!("{} folds in lockstep", a.name()));
                    let (t, sent) = (Instant::now(), held.net.sent());
                    let paths = held.lockstep(&pa, &fold_scenes, pa.selection);
                    lockstep_s += t.elapsed().as_secs_f64();
                    lockstep_sent += held.net.sent() - sent;
                    paths
                });
                let round_start = Instant::now();
                let mut round = Vec::with_capacity(fold_scenes.len());
                for fs in &fold_scenes {
                    let what = format!("fold {}", fs.fold);
                    ctx.progress().set_message(format!("{} {what}", a.name()));
                    let seed = pa.seed.wrapping_add(u64::from(fs.fold));
                    round.push(held.fit_model(&pa, fs, false, seed, paths.as_ref(), what)?);
                }
                let choices: Vec<FoldChoice<'_>> = round
                    .iter()
                    .map(|f| FoldChoice {
                        points: &f.model.operating_points,
                        primary: f.model.threshold_rule,
                        candidates: &f.model.candidates,
                    })
                    .collect();
                match widener.advance(&pa, &choices) {
                    Some(next) => {
                        replaced_s += round_start.elapsed().as_secs_f64();
                        replaced_sent += round.iter().map(|f| f.fit_sent).sum::<u64>();
                        ctx.progress().set_message(format!(
                            "{}: a choice at a grid's edge, the folds again with a wider grid",
                            a.name()
                        ));
                        pa = next;
                    }
                    None => break round,
                }
            };
            let widening = widener.record(&pa);
            let mut emit = |ctx: &mut StageCtx<'_>, mut f: OneFit| -> Result<(), StageError> {
                f.model.grid_widening.clone_from(&widening);
                // A fold's model keeps the stage's params as written (the stage they rebuild
                // trains these models again); the grids it trained are the record's `to`.
                if !f.model.final_model {
                    f.model.params = MethodParams {
                        part: None,
                        ..p.clone()
                    };
                }
                let what = &f.what;
                write_model(&dir, &f.model, &f.iterates)?;
                for fl in &f.model.flags {
                    ctx.warn(format!(
                        "{} {} {what}: degenerate model {fl}",
                        p.method.name(),
                        a.name()
                    ));
                }
                if !f.model.converged {
                    ctx.warn(format!(
                        "{} {} {what}: a solver stopped at its iteration cap",
                        p.method.name(),
                        a.name()
                    ));
                }
                let model = &f.model;
                let is_final = model.final_model;
                let fold = (!is_final).then_some(model.fold);
                summary_rows.push(serde_json::json!({
                    "affordance": a.name(),
                    "fold": fold,
                    "final": is_final,
                    "hyper": model.hyper,
                    "threshold": model.threshold, "validation": model.validation,
                    "train_examples": model.train_examples, "converged": model.converged,
                }));
                let mut timing = model.timings(load_s);
                // Over ranks: what this rank sent for this model, and of it selecting.
                if held.net.size() > 1
                    && let serde_json::Value::Object(m) = &mut timing
                {
                    m.insert(
                        "sent_bytes".into(),
                        serde_json::json!({"fit": f.fit_sent, "selection": f.selection_sent}),
                    );
                }
                timings.insert(model.timings_key(), timing);
                summary = std::mem::take(&mut summary).with_metric(
                    &validation_metric(a.name(), fold),
                    (model.validation.f1 * 1e4).round() / 1e4,
                );
                if !is_final {
                    ctx.progress().inc(1);
                }
                Ok(())
            };
            if let Some(w) = &widening {
                ctx.warn(format!(
                    "{} {}: {} ({} rounds of the folds)",
                    p.method.name(),
                    a.name(),
                    w.summary(),
                    w.rounds
                ));
            }
            let fold_candidates: Vec<Vec<crate::learn::methods::Candidate>> = folds_fitted
                .iter()
                .map(|f| f.model.candidates.clone())
                .collect();
            for f in folds_fitted {
                emit(ctx, f)?;
            }
            // The final model: every labelled scene of the split, selected by rotation, with
            // the hyper-parameters the folds chose.
            if pa.final_model {
                let final_scenes = crate::core::formats::split::FoldScenes {
                    fold: 0,
                    train: split.fold_scenes(),
                    validation: Vec::new(),
                    test: Vec::new(),
                };
                let pf = final_params(&pa, &fold_candidates).map_err(|e| {
                    StageError::Failed(format!("{} {} final model: {e}", p.method.name(), a.name()))
                })?;
                let paths = trains_in_lockstep(&pf).then(|| {
                    ctx.progress()
                        .set_message(format!("{} final model in lockstep", a.name()));
                    let (t, sent) = (Instant::now(), held.net.sent());
                    let paths = held.lockstep(&pf, &[&final_scenes], Selection::Rotated);
                    lockstep_s += t.elapsed().as_secs_f64();
                    lockstep_sent += held.net.sent() - sent;
                    paths
                });
                ctx.progress()
                    .set_message(format!("{} final model", a.name()));
                let seed = pf.seed.wrapping_add(FINAL_SEED);
                let f = held.fit_model(
                    &pf,
                    &final_scenes,
                    true,
                    seed,
                    paths.as_ref(),
                    "final model".to_owned(),
                )?;
                emit(ctx, f)?;
            }
            if replaced_s > 0.0
                && let Some(serde_json::Value::Object(m)) = held_by_affordance.get_mut(a.name())
            {
                m.insert("widened_rounds_s".into(), serde_json::json!(replaced_s));
                m.insert("reused_fits".into(), serde_json::json!(held.reuse.taken()));
            }
            if trains_in_lockstep(p)
                && let Some(serde_json::Value::Object(m)) = held_by_affordance.get_mut(a.name())
            {
                m.insert("lockstep_s".into(), serde_json::json!(lockstep_s));
            }
            // Over ranks: this rank's share and what it sent (the timings only).
            if held.net.size() > 1
                && let Some(serde_json::Value::Object(m)) = held_by_affordance.get_mut(a.name())
            {
                m.insert(
                    "ranks".into(),
                    serde_json::json!({
                        "rank": held.net.rank(), "size": held.net.size(),
                        "rows": held.ex.m.n, "scenes": held.ex.scenes.len(),
                        "sent_bytes": held.net.sent() - sent_before,
                        "lockstep_sent_bytes": lockstep_sent,
                        "widened_rounds_sent_bytes": replaced_sent,
                    }),
                );
            }
        }
        write_summaries(&out, p.method, summary_rows, timings, held_by_affordance)?;
        Ok(summary)
    }
}

impl Train {
    /// Affordance `a`'s examples (the hat expansion applied when the params ask for it) and the
    /// seconds loading them took.
    #[allow(clippy::too_many_arguments)]
    fn load<'a>(
        &'a self,
        ctx: &StageCtx<'_>,
        features: &BTreeMap<String, std::path::PathBuf>,
        a: Affordance,
        positives: &BTreeMap<String, Vec<u32>>,
        split: &'a SplitFile,
        folds: usize,
        comm: Option<&'a dyn Comm>,
    ) -> Result<(Held<'a>, f64), StageError> {
        let p = &self.p;
        let t = Instant::now();
        let (features, offset) = share_of(features, a, comm)?;
        let features = &features;
        let mut spill = spill_for(ctx, features, a.name(), self.extra_row_bytes(folds))?;
        let mut ex = load_examples(features, a.name(), p.features, positives, spill.to.as_ref())?;
        let raw_names = ex.names.clone();
        // The expansion is learning-side: models keep the shards' names and expand on scoring.
        let plan = match p.expand.as_ref() {
            None => None,
            Some(e) => {
                let (plan, names) = e.plan(&ex.names);
                // The expanded matrix (dense f32) is claimed on top; what the raw matrix holds
                // in memory is not left for it.
                let more = (ex.m.n as u64).saturating_mul(4 * plan.width() as u64);
                let got = spill.claim.grow(more);
                let left = spill.to.clone().map(|s| SpillTo {
                    limit: s
                        .limit
                        .saturating_add(usize::try_from(got).unwrap_or(usize::MAX))
                        .saturating_sub(ex.m.bytes()),
                    ..s
                });
                ex.m = plan.expand(&ex.m, left)?;
                ex.names = names;
                Some(plan)
            }
        };
        let net = match comm {
            Some(c) => Net::new(c, offset, ex.m.n),
            None => Net::solo(ex.m.n),
        };
        let held = Held {
            p,
            split,
            affordance: a,
            ex,
            plan,
            raw_names,
            spill,
            net,
            reuse: crate::learn::methods::FitCache::default(),
        };
        Ok((held, t.elapsed().as_secs_f64()))
    }
}

/// One affordance's examples while its models train, and what every fold's training of them
/// shares.
struct Held<'a> {
    /// The stage's params.
    p: &'a MethodParams,
    /// The split.
    split: &'a SplitFile,
    /// The affordance.
    affordance: Affordance,
    /// Its examples (expanded where the params expand distances).
    ex: crate::learn::data::Examples,
    /// The hat expansion, when the params ask for one.
    plan: Option<crate::learn::data::HatPlan>,
    /// The shards' feature names: models keep them and expand on scoring.
    raw_names: Vec<String>,
    /// The examples' place on disk past the budget, and their claim on the run's memory
    /// (held while they live).
    spill: crate::learn::data::Spill,
    /// The ranks the scenes are dealt over ([`Net::solo`]: one process holds them all).
    net: Net<'a>,
    /// The folds' linear SVM fits trained so far, which a round of the folds with a widened
    /// grid takes instead of training them again (`widen_grids` > 0; the final model's are
    /// not kept).
    reuse: crate::learn::methods::FitCache,
}

impl Held<'_> {
    /// What `timings.json` records of the memory the examples held.
    fn memory(&self, budget: u64) -> serde_json::Value {
        serde_json::json!({
            "memory_bytes": self.ex.m.bytes(), "disk_bytes": self.ex.m.disk_bytes(),
            "budget_bytes": (budget != u64::MAX).then_some(budget),
            "claimed_bytes": (self.spill.claim.bytes() != u64::MAX).then_some(self.spill.claim.bytes()),
        })
    }

    /// Standardisation fitted on the rows a model is trained on ([`fit_standardiser`]).
    fn standardise(&self, rows: &[u32]) -> Standardiser {
        fit_standardiser(self.p, &self.ex, self.plan.as_ref(), rows, self.net)
    }

    /// (positives, negatives) among `rows` over every rank.
    fn counts(&self, rows: &[u32]) -> (usize, usize) {
        self.ex.counts_over(self.net, rows)
    }

    /// Fold `k` of the split.
    fn fold_of(&self, k: u32) -> Result<&crate::core::formats::split::FoldScenes, StageError> {
        self.split
            .folds
            .iter()
            .find(|f| f.fold == k)
            .ok_or_else(|| StageError::Failed(format!("fold {k} vanished")))
    }

    /// Rotated selection: the fold's scenes (train and validation, sorted), their rotation
    /// groups and those groups' rows.
    fn rotated(&self, fs: &crate::core::formats::split::FoldScenes) -> Result<Rotated, String> {
        let ex = &self.ex;
        let mut all: Vec<String> = fs.train.iter().chain(&fs.validation).cloned().collect();
        all.sort();
        let here: Vec<u64> = all
            .iter()
            .map(|s| ex.counts(&ex.rows_of(std::slice::from_ref(s))).0 as u64)
            .collect();
        let counted: Vec<(String, u64)> = all
            .iter()
            .cloned()
            .zip(self.net.sum_counts(&here))
            .collect();
        let groups = rotation_groups(&counted, self.p.rotations as usize)?;
        let group_rows = groups.iter().map(|g| ex.rows_of(g)).collect();
        Ok(Rotated {
            all,
            groups,
            group_rows,
        })
    }

    /// The lockstep C paths of these folds' trainings (holdout: the fold's; rotated: one per
    /// rotation), trained in lockstep. Trainings the fit refuses are left to it to report; the
    /// iterates' w are kept where the fit traces them (holdout, a fold's first rotation).
    fn lockstep(
        &self,
        p: &MethodParams,
        folds: &[&crate::core::formats::split::FoldScenes],
        selection: Selection,
    ) -> crate::learn::methods::LockstepPaths {
        let ex = &self.ex;
        let mut trainings = Vec::new();
        let wanted = |train: Vec<u32>, val: &[u32], keep: bool| {
            let ((tp, tn), (vp, _)) = (self.counts(&train), self.counts(val));
            (tp > 0 && tn > 0 && vp > 0).then(|| {
                let st = self.standardise(&train);
                (train, st, keep)
            })
        };
        for fs in folds {
            match selection {
                Selection::Holdout => trainings.extend(wanted(
                    ex.rows_of(&fs.train),
                    &ex.rows_of(&fs.validation),
                    true,
                )),
                Selection::Rotated => {
                    if let Ok(r) = self.rotated(fs) {
                        let train_rows = ex.rows_of(&r.all);
                        for (g, val) in r.group_rows.iter().enumerate() {
                            let train = rotation_train(&train_rows, val);
                            // Every rotation's iterates where they are selected on.
                            let keep = g == 0 || p.iterate_on_validation();
                            trainings.extend(wanted(train, val, keep));
                        }
                    }
                }
            }
        }
        train_lockstep(p, ex, trainings, self.net)
    }

    /// One model's training on fold `fs` (its training and validation scenes, or their
    /// rotations) with params `p`, taking and keeping its linear SVM fits in `reuse`.
    fn fit(
        &self,
        p: &MethodParams,
        fs: &crate::core::formats::split::FoldScenes,
        seed: u64,
        paths: Option<&crate::learn::methods::LockstepPaths>,
        reuse: Option<&crate::learn::methods::FitCache>,
    ) -> Result<Fitted, String> {
        let ex = &self.ex;
        match p.selection {
            Selection::Holdout => {
                let train_rows = ex.rows_of(&fs.train);
                let val_rows = ex.rows_of(&fs.validation);
                let st = self.standardise(&train_rows);
                let fold = Fold {
                    ex,
                    train: &train_rows,
                    validation: &val_rows,
                    st: &st,
                    expand: self.plan.as_ref(),
                    seed,
                    paths,
                    net: self.net,
                    reuse,
                };
                Ok(Fitted {
                    tr: fit(p, &fold)?,
                    train_scenes: fs.train.clone(),
                    validation_scenes: fs.validation.clone(),
                    groups: vec![],
                })
            }
            Selection::Rotated => {
                let Rotated {
                    all,
                    groups,
                    group_rows,
                } = self.rotated(fs)?;
                let train_rows = ex.rows_of(&all);
                let st = self.standardise(&train_rows);
                let fold = Fold {
                    ex,
                    train: &train_rows,
                    validation: &[],
                    st: &st,
                    expand: self.plan.as_ref(),
                    seed,
                    paths,
                    net: self.net,
                    reuse,
                };
                let tr = fit_rotated(p, &fold, &group_rows, &|rows| self.standardise(rows))?;
                Ok(Fitted {
                    tr,
                    train_scenes: all.clone(),
                    validation_scenes: all,
                    groups,
                })
            }
        }
    }

    /// One model: fold `fs` (the final model's scenes when `is_final`) trained with `p`,
    /// and its model file's contents.
    fn fit_model(
        &self,
        p: &MethodParams,
        fs: &crate::core::formats::split::FoldScenes,
        is_final: bool,
        seed: u64,
        paths: Option<&crate::learn::methods::LockstepPaths>,
        what: String,
    ) -> Result<OneFit, StageError> {
        let (t, sent) = (Instant::now(), self.net.sent());
        // The final model trains once: none of its fits would be taken again.
        let reuse = (!is_final && p.widen_grids > 0).then_some(&self.reuse);
        let fitted = self.fit(p, fs, seed, paths, reuse).map_err(|e| {
            StageError::Failed(format!(
                "{} {} {what}: {e}",
                p.method.name(),
                self.affordance.name()
            ))
        })?;
        let secs = t.elapsed().as_secs_f64();
        let selection_sent = fitted.tr.selection_sent_bytes;
        let (model, iterates) = self.model(p, fs, is_final, fitted, secs);
        Ok(OneFit {
            model,
            iterates,
            what,
            fit_sent: self.net.sent() - sent,
            selection_sent,
        })
    }

    /// The model file of a training (and the S-SVM iterates it traced).
    fn model(
        &self,
        p: &MethodParams,
        fs: &crate::core::formats::split::FoldScenes,
        is_final: bool,
        fitted: Fitted,
        train_time_s: f64,
    ) -> (Model, Vec<Vec<f64>>) {
        let Fitted {
            tr,
            train_scenes,
            validation_scenes,
            groups,
        } = fitted;
        let ex = &self.ex;
        let calibration = Some(crate::learn::metrics::platt(
            &tr.validation_scores.0,
            &tr.validation_scores.1,
        ));
        let (tp, tn) = self.counts(&ex.rows_of(&train_scenes));
        let (vp, vn) = self.counts(&ex.rows_of(&validation_scenes));
        let mut model = Model {
            format: MODEL_FORMAT,
            method: p.method,
            affordance: self.affordance,
            fold: fs.fold,
            final_model: is_final,
            // A part's model is the uncut stage's (the final model's: the stage's, its grids
            // narrowed to the choice).
            params: MethodParams {
                part: None,
                ..p.clone()
            },
            feature_names: self.raw_names.clone(),
            standardiser: tr.standardiser,
            scorer: tr.primary.scorer,
            threshold: tr.primary.threshold,
            threshold_rule: tr.primary.rule,
            calibration,
            hyper: tr.primary.hyper.clone(),
            operating_points: tr.points,
            candidates: tr.candidates,
            validation: tr.primary.validation,
            converged: tr.converged,
            train_examples: [tp as u64, tn as u64],
            validation_examples: [vp as u64, vn as u64],
            train_scenes,
            validation_scenes,
            test_scenes: fs.test.clone(),
            selection: p.selection,
            rotation_groups: groups,
            refits: tr.refits,
            trace: tr.trace,
            flags: Vec::new(),
            grid_widening: None,
            train_time_s,
        };
        model.flags =
            crate::learn::model::degenerate_flags(&model.operating_points, (vp + vn) as u64);
        (model, tr.iterates)
    }
}

/// This rank's share of the scenes (all of them in one process) and the number of rows of the
/// scenes before it: the scenes are dealt to the ranks in order, whole, by their rows of
/// affordance `a` ([`deal`]).
fn share_of(
    features: &BTreeMap<String, std::path::PathBuf>,
    a: Affordance,
    comm: Option<&dyn Comm>,
) -> Result<(BTreeMap<String, std::path::PathBuf>, u32), StageError> {
    let Some(c) = comm.filter(|c| c.size() > 1) else {
        return Ok((features.clone(), 0));
    };
    let rows = features
        .iter()
        .map(|(s, d)| {
            let one = BTreeMap::from([(s.clone(), d.clone())]);
            Ok(crate::learn::data::footprint(&one, a.name())?.rows as usize)
        })
        .collect::<Result<Vec<usize>, StageError>>()?;
    let share = deal(&rows, c.size())[c.rank()].clone();
    let offset = u32::try_from(rows[..share.start].iter().sum::<usize>()).map_err(|_| {
        StageError::Failed("more than 2^32 example rows: too many for one training".into())
    })?;
    let mine = features
        .iter()
        .skip(share.start)
        .take(share.len())
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    Ok((mine, offset))
}

/// One trained model, before its file is written.
struct OneFit {
    model: Model,
    /// The S-SVM iterates it traced.
    iterates: Vec<Vec<f64>>,
    /// "fold k" or "final model", for messages.
    what: String,
    /// What this rank sent training it, and of that selecting.
    fit_sent: u64,
    selection_sent: u64,
}

/// A training's result and the scenes it was trained and validated on.
struct Fitted {
    /// What the method's fit returned.
    tr: crate::learn::methods::Trained,
    /// Training scenes.
    train_scenes: Vec<String>,
    /// Validation scenes (rotated selection: the training scenes, each validated in turn).
    validation_scenes: Vec<String>,
    /// The rotation groups (rotated selection).
    groups: Vec<Vec<String>>,
}

/// A model's file (`<stem>.json`) and, where the fit traced them, its S-SVM iterates
/// (`<stem>.iterates.parquet`).
fn write_model(dir: &Path, model: &Model, iterates: &[Vec<f64>]) -> Result<(), StageError> {
    let stem = model.file_stem();
    let mp = dir.join(format!("{stem}.json"));
    let json =
        serde_json::to_string_pretty(model).map_err(|e| StageError::Failed(e.to_string()))?;
    std::fs::write(&mp, json).map_err(|e| StageError::io("write", &mp, e))?;
    if !iterates.is_empty() {
        write_iterates(&dir.join(format!("{stem}.iterates.parquet")), iterates)?;
    }
    Ok(())
}

/// `summary.json` and `timings.json` of a models directory.
fn write_summaries(
    out: &Path,
    method: Method,
    rows: Vec<serde_json::Value>,
    timings: serde_json::Map<String, serde_json::Value>,
    held: serde_json::Map<String, serde_json::Value>,
) -> Result<(), StageError> {
    for (file, v) in [
        (
            "summary.json",
            serde_json::json!({ "method": method.name(), "models": rows }),
        ),
        (
            "timings.json",
            serde_json::json!({ "method": method.name(), "models": timings, "examples": held }),
        ),
    ] {
        let p = out.join(file);
        let text =
            serde_json::to_string_pretty(&v).map_err(|e| StageError::Failed(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| StageError::io("write", &p, e))?;
    }
    Ok(())
}

/// The feature shards of the split's folds' scenes: training never reads a held-out source's.
fn fold_features(
    features: &BTreeMap<String, std::path::PathBuf>,
    split: &SplitFile,
) -> BTreeMap<String, std::path::PathBuf> {
    let keep = split.fold_scenes();
    features
        .iter()
        .filter(|(s, _)| keep.binary_search(s).is_ok())
        .map(|(s, d)| (s.clone(), d.clone()))
        .collect()
}

/// Added to the seed for the final model's solvers (the folds add their index).
const FINAL_SEED: u64 = 1 << 20;

/// The run summary's metric for a model's validation F1.
fn validation_metric(affordance: &str, fold: Option<u32>) -> String {
    match fold {
        Some(k) => format!("validation_f1_{affordance}_fold{k}"),
        None => format!("validation_f1_{affordance}_final"),
    }
}

/// The final model's params: the stage's, selected by rotation over every labelled scene,
/// with the candidate grid narrowed to the one candidate the folds chose — the one whose
/// validation F1 under the primary threshold rule, averaged over the folds, is best (what each
/// fold's selection maximises, pooled over the folds; ties go to the first in grid order).
/// Its threshold and calibration are then set on its own rotations' validation scores, as a
/// fold's are.
///
/// # Errors
/// When no fold was trained or the folds' grids differ.
fn final_params(
    p: &MethodParams,
    folds: &[Vec<crate::learn::methods::Candidate>],
) -> Result<MethodParams, String> {
    let first = folds
        .first()
        .ok_or("no fold was trained to choose its hyper-parameters")?;
    let key = |c: &crate::learn::methods::Candidate| crate::learn::methods::grid_key(&c.hyper);
    let rule = p.threshold.unwrap_or(p.method.default_threshold());
    // The S-SVM selecting iterates compares each C's best iterate.
    let f1 = |c: &crate::learn::methods::Candidate| c.selected_f1(rule);
    let mut best: Option<(f64, usize)> = None;
    for (i, c) in first.iter().enumerate() {
        let mut sum = 0.0;
        for cands in folds {
            let other = cands
                .get(i)
                .filter(|o| key(o) == key(c))
                .ok_or("the folds' candidate grids differ")?;
            sum += f1(other);
        }
        let mean = sum / folds.len() as f64;
        if best.is_none_or(|(b, _)| mean > b) {
            best = Some((mean, i));
        }
    }
    let (_, i) = best.ok_or("the folds tried no candidate")?;
    let chosen = key(&first[i]);
    let mut pf = p.clone();
    pf.selection = Selection::Rotated;
    for (name, grid) in [
        ("c", &mut pf.c_grid),
        ("ratio", &mut pf.ratio_grid),
        ("z", &mut pf.z_grid),
    ] {
        if let Some(v) = chosen.get(name) {
            *grid = Some(vec![*v]);
        }
    }
    Ok(pf)
}

/// A fold's pieces under rotated selection.
struct Rotated {
    /// Its training and validation scenes, sorted.
    all: Vec<String>,
    /// The rotation groups of those scenes.
    groups: Vec<Vec<String>>,
    /// Each group's rows.
    group_rows: Vec<Vec<u32>>,
}

/// The gradient-boosting crate takes its training rows as one dense column-major f64 matrix:
/// refuse, before any training, a fold whose copy would not fit the job's memory budget.
fn booster_fits(
    budget: u64,
    ex: &crate::learn::data::Examples,
    split: &[crate::core::formats::split::FoldScenes],
    folds: &[u32],
    affordance: &str,
) -> Result<(), StageError> {
    for fs in split.iter().filter(|f| folds.contains(&f.fold)) {
        let scenes: Vec<String> = fs.train.iter().chain(&fs.validation).cloned().collect();
        let n = ex.rows_of(&scenes).len() as u64;
        let need = n.saturating_mul(ex.m.d as u64).saturating_mul(8);
        if need > budget {
            return Err(StageError::Failed(format!(
                "gradient_boosting {affordance} fold {}: the booster needs a dense copy of its {n} \
                 training rows × {} features ({}), more than this job's memory budget ({}); \
                 train it on fewer features (`features = {{ normals = false }}`) or give the run \
                 more memory (`[resources] memory_mb`, `--memory-mb`)",
                fs.fold,
                ex.m.d,
                pipeline::stage::human_bytes(need),
                pipeline::stage::human_bytes(budget)
            )));
        }
    }
    Ok(())
}

fn write_iterates(path: &Path, its: &[Vec<f64>]) -> Result<(), StageError> {
    let dim = its.first().map_or(0, Vec::len);
    let values: Vec<f64> = its.iter().flatten().copied().collect();
    let item = Arc::new(Field::new("item", DataType::Float64, false));
    let list = FixedSizeListArray::try_new(
        item.clone(),
        dim as i32,
        Arc::new(Float64Array::from(values)),
        None,
    )
    .map_err(|e| StageError::Failed(e.to_string()))?;
    let schema = Arc::new(Schema::new(vec![
        Field::new("iteration", DataType::UInt32, false),
        Field::new(
            "w_standardised",
            DataType::FixedSizeList(item, dim as i32),
            false,
        ),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from_iter_values(0..its.len() as u32)),
        Arc::new(list),
    ];
    write_parquet(path, schema, cols)
}

/// Standardisation fitted on the rows a model is trained on. Hat columns are already in
/// [0, 1] and mostly 0: standardising them would blow up the rare ones (a knot few training
/// poses reach) into features of huge scale that a few positives can be fitted with. They
/// keep their scale, and so do the normal cube's columns (components in [−1, 1], each non-zero
/// at a few per cent of the poses) under `scale_normals = false`.
fn fit_standardiser(
    p: &MethodParams,
    ex: &crate::learn::data::Examples,
    plan: Option<&crate::learn::data::HatPlan>,
    rows: &[u32],
    net: Net<'_>,
) -> Standardiser {
    if !p.formulation().standardise {
        return Standardiser::identity(ex.m.d);
    }
    let scenes = crate::learn::methods::scene_ranges(ex, rows);
    let mut st = Standardiser::fit_on(net, &ex.m, rows, &scenes);
    if let Some(plan) = plan {
        for j in plan.raw_d..plan.width() {
            st.mean[j] = 0.0;
            st.inv_std[j] = 1.0;
        }
    }
    if p.scale_normals == Some(false) {
        for (j, name) in ex.names.iter().enumerate() {
            if name.starts_with("normal_") && j < st.mean.len() {
                st.mean[j] = 0.0;
                st.inv_std[j] = 1.0;
            }
        }
    }
    st
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::formats::split::FoldScenes;
    use crate::learn::data::{Examples, Matrix};
    use crate::learn::methods::{Candidate, ThresholdRule};

    fn cand(hyper: &[(&str, f64)], zero_f1: f64, tuned_f1: f64) -> Candidate {
        let prf = |f1| crate::learn::metrics::Prf {
            f1,
            ..Default::default()
        };
        Candidate {
            hyper: hyper.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect(),
            validation_zero: prf(zero_f1),
            validation_tuned: prf(tuned_f1),
            tuned_threshold: 0.0,
            train_time_s: 0.0,
            solver_iterations: 0,
            converged: true,
            duality_gap: None,
            ssvm: None,
            rotations: vec![],
            iterates: None,
        }
    }

    /// The final model's choice: the candidate with the best validation F1 under the primary
    /// rule averaged over the folds (not any one fold's pick), ties to the first; its grids
    /// narrowed to it, a derived value (different cost's c_pos) left out; rotated selection.
    #[test]
    fn the_final_model_takes_the_best_mean_candidate_of_the_folds() {
        let mut p = MethodParams::new(Method::RandomUndersampling);
        p.selection = Selection::Holdout;
        p.threshold = Some(ThresholdRule::ValidationF1);
        let grid = |f: [(f64, f64); 3]| {
            vec![
                cand(&[("c", 0.1), ("ratio", 1.0)], f[0].0, f[0].1),
                cand(&[("c", 0.1), ("ratio", 3.0)], f[1].0, f[1].1),
                cand(&[("c", 1.0), ("ratio", 1.0)], f[2].0, f[2].1),
            ]
        };
        // Fold 0 picks the third, fold 1 the first; the second is best on average (tuned).
        let folds = vec![
            grid([(0.9, 0.5), (0.0, 0.6), (0.0, 0.7)]),
            grid([(0.0, 0.9), (0.0, 0.85), (0.0, 0.1)]),
        ];
        let pf = final_params(&p, &folds).unwrap();
        assert_eq!(
            (pf.c_grid.clone(), pf.ratio_grid.clone()),
            (Some(vec![0.1]), Some(vec![3.0]))
        );
        assert_eq!(pf.selection, Selection::Rotated);
        // Under the zero rule: the first (0.45 against 0).
        p.threshold = Some(ThresholdRule::Zero);
        let pf = final_params(&p, &folds).unwrap();
        assert_eq!(pf.ratio_grid, Some(vec![1.0]));
        // A tie goes to the first in grid order.
        p.threshold = Some(ThresholdRule::ValidationF1);
        let tie = vec![grid([(0.0, 0.5), (0.0, 0.5), (0.0, 0.2)])];
        assert_eq!(final_params(&p, &tie).unwrap().ratio_grid, Some(vec![1.0]));
        // Different cost (a tie again, exact in binary): the folds' c_pos differ (their class
        // ratios); only c is a grid value.
        let mut p = MethodParams::new(Method::DifferentCost);
        p.threshold = Some(ThresholdRule::ValidationF1);
        let folds = vec![
            vec![
                cand(&[("c", 0.01), ("c_pos", 5.0)], 0.0, 0.5),
                cand(&[("c", 0.1), ("c_pos", 50.0)], 0.0, 0.75),
            ],
            vec![
                cand(&[("c", 0.01), ("c_pos", 6.0)], 0.0, 0.5),
                cand(&[("c", 0.1), ("c_pos", 60.0)], 0.0, 0.25),
            ],
        ];
        assert_eq!(final_params(&p, &folds).unwrap().c_grid, Some(vec![0.01]));
        // Folds whose grids differ, or none: errors.
        let odd = vec![folds[0].clone(), vec![cand(&[("c", 1.0)], 0.0, 0.1)]];
        assert!(final_params(&p, &odd).unwrap_err().contains("grids differ"));
        assert!(final_params(&p, &[]).unwrap_err().contains("no fold"));
        // The S-SVM selecting iterates compares each C's best iterate, not its solution: C =
        // 0.1's solution is the better one, C = 10's best iterate better still.
        let mut p = MethodParams::new(Method::SsvmF1);
        p.threshold = Some(ThresholdRule::ValidationF1);
        p.iterate = Some(crate::learn::methods::IterateRule::ValidationBest);
        let best = |f1| crate::learn::methods::BestIterate {
            iteration: 3,
            threshold: 0.0,
            validation: crate::learn::metrics::Prf {
                f1,
                ..Default::default()
            },
        };
        let with = |c: f64, solution: f64, iterate: f64| {
            let mut k = cand(&[("c", c)], 0.0, solution);
            k.iterates = Some(crate::learn::methods::BestIterates {
                scored: 9,
                zero: best(0.0),
                tuned: best(iterate),
            });
            k
        };
        let folds = vec![vec![with(0.1, 0.5, 0.5), with(10.0, 0.2, 0.6)]];
        assert_eq!(final_params(&p, &folds).unwrap().c_grid, Some(vec![10.0]));
        let solutions = vec![vec![
            cand(&[("c", 0.1)], 0.0, 0.5),
            cand(&[("c", 10.0)], 0.0, 0.2),
        ]];
        assert_eq!(
            final_params(&p, &solutions).unwrap().c_grid,
            Some(vec![0.1])
        );
    }

    /// The key holds every default a method runs with: the params as the engine hashes them
    /// for `{ method = m }` are those with each default written out, and they name the
    /// grids, rule and settings `MethodParams` falls back on — so a changed default changes
    /// the key.
    #[test]
    fn the_key_holds_every_method_dependent_default() {
        let reg = crate::registry();
        let entry = reg.get("train").unwrap();
        let key = |t: &str| entry.build(toml::from_str(t).unwrap()).unwrap().1;
        for m in Method::ALL {
            let bare = key(&format!("method = \"{}\"", m.name()));
            let defaults = MethodParams::new(m);
            let get = |k: &str| bare.get(k).cloned().unwrap_or(serde_json::Value::Null);
            let uses_c = !matches!(m, Method::Gaussian | Method::GradientBoosting);
            assert_eq!(
                get("c_grid"),
                if uses_c {
                    serde_json::json!(defaults.c_grid(m))
                } else {
                    serde_json::Value::Null
                },
                "{m:?}"
            );
            let resampling = matches!(m, Method::RandomUndersampling | Method::FocusedResampling);
            assert_eq!(get("ratio_grid").is_null(), !resampling, "{m:?}");
            assert_eq!(get("z_grid").is_null(), m != Method::ZSvm, "{m:?}");
            assert_eq!(
                get("threshold"),
                serde_json::json!(m.default_threshold()),
                "{m:?}"
            );
            assert_eq!(get("gbt").is_null(), m != Method::GradientBoosting, "{m:?}");
            assert_eq!(get("formulation").is_null(), m != Method::SsvmF1, "{m:?}");
            // Writing the defaults out in the file is the same stage, the same key.
            let written = toml::to_string(&defaults.clone().resolved()).unwrap();
            assert_eq!(key(&written), bare, "{m:?}: {written}");
            // Another value is another key.
            if uses_c {
                let other = key(&format!("method = \"{}\"\nc_grid = [0.5]", m.name()));
                assert_ne!(other, bare, "{m:?}");
            }
        }
    }

    /// `scale_normals = false` keeps the normal cube's columns at their scale (mean 0 and
    /// factor 1) and standardises the others as before; unset, every column is standardised;
    /// the S-SVM's `standardise = false` scales nothing.
    #[test]
    fn scale_normals_false_keeps_the_normal_columns_raw() {
        let names: Vec<String> = ["dist_head", "coll_head", "normal_0", "normal_7"]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        let rows: Vec<Vec<f32>> = (0..40)
            .map(|i| {
                let t = i as f32;
                vec![
                    0.1 * t,
                    (i % 2) as f32,
                    if i % 10 == 0 { 0.5 } else { 0.0 },
                    -0.25,
                ]
            })
            .collect();
        let ex = Examples {
            names,
            m: Matrix::from_rows(&rows),
            y: vec![false; 40],
            scenes: BTreeMap::from([("a".to_owned(), 0..40)]),
        };
        let all: Vec<u32> = (0..40).collect();
        let full = Standardiser::fit(&ex.m, &all);
        let mut p = MethodParams::new(Method::DifferentCost);
        assert_eq!(fit_standardiser(&p, &ex, None, &all, Net::solo(40)), full);
        p.scale_normals = Some(false);
        assert!(p.validate().is_ok());
        let st = fit_standardiser(&p, &ex, None, &all, Net::solo(40));
        assert_eq!(st.mean[..2], full.mean[..2]);
        assert_eq!(st.inv_std[..2], full.inv_std[..2]);
        assert_eq!(
            (st.mean[2..].to_vec(), st.inv_std[2..].to_vec()),
            (vec![0.0; 2], vec![1.0; 2])
        );
        assert!(
            full.inv_std[2] > 3.0,
            "the rare column is blown up when standardised"
        );
        let mut q = MethodParams::new(Method::SsvmF1);
        q.scale_normals = Some(true);
        q.formulation = Some(crate::learn::methods::Formulation {
            standardise: false,
            ..Default::default()
        });
        assert_eq!(
            fit_standardiser(&q, &ex, None, &all, Net::solo(40)),
            Standardiser::identity(4)
        );
        // Refused where it cannot apply, naming the param.
        for (m, normals) in [
            (Method::Gaussian, true),
            (Method::GradientBoosting, true),
            (Method::ZSvm, false),
        ] {
            let mut r = MethodParams::new(m);
            r.scale_normals = Some(false);
            r.features.normals = normals;
            let e = r.validate().unwrap_err().to_string();
            assert!(e.contains("scale_normals"), "{e}");
        }
    }

    /// A booster whose dense copy would not fit the job's budget is refused before training,
    /// with the sizes and what to change; one that fits passes.
    #[test]
    fn a_booster_beyond_the_memory_budget_is_refused_with_the_sizes() {
        let ex = Examples {
            names: (0..10).map(|j| format!("f{j}")).collect(),
            m: Matrix::dense(300, 10, vec![0.0; 3000]),
            y: vec![false; 300],
            scenes: [("a", 0..100), ("b", 100..200), ("c", 200..300)]
                .into_iter()
                .map(|(s, r)| (s.to_owned(), r))
                .collect(),
        };
        let folds = [FoldScenes {
            fold: 0,
            train: vec!["a".into()],
            validation: vec!["b".into()],
            test: vec!["c".into()],
        }];
        assert!(booster_fits(16_000, &ex, &folds, &[0], "sitting_working").is_ok());
        let e = booster_fits(15_999, &ex, &folds, &[0], "sitting_working")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sitting_working fold 0")
                && e.contains("200 training rows × 10 features")
                && e.contains("memory_mb"),
            "{e}"
        );
        // Folds not trained are not checked.
        assert!(booster_fits(0, &ex, &folds, &[], "sitting_working").is_ok());
    }
}
