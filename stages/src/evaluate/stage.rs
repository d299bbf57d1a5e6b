//! The `evaluate` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{
    ArrayRef, BooleanArray, Float32Array, Float64Array, Int8Array, StringArray, UInt16Array,
    UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, closed};
use pipeline::{Input, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::affordance::Affordance;
use crate::core::formats::features::{Poses, read_poses, shard_files, split_spec};
use crate::core::formats::split::{SplitFile, read_positives, read_regions};
use crate::core::table::write_parquet;
use crate::learn::data::{features_and_split, load_examples, memory_wanted, spill_for};
use crate::learn::detection::{DetectionMatch, match_room, nms};
use crate::learn::evaluation::{
    DetectionResult, DetectionSummary, Evaluation, FoldResult, HeldOutEvaluation, MeanStd,
    PointResult, PointSummary, SceneCounts, Summary, pooled_f1_ci,
};
use crate::learn::methods::{Method, ThresholdRule};
use crate::learn::metrics::{PrPoint, Prf, pr_curve, prf_at, thin};
use crate::learn::model::Model;

/// `evaluate` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluateParams {
    /// Points kept per precision–recall curve.
    pub pr_points: u32,
    /// Predicted positives kept per model for maps and figures.
    pub max_detections: u32,
    /// Detection-level scores: NMS and the match tolerances (see [`crate::learn::detection`]).
    pub detection: DetectionMatch,
}

impl Default for EvaluateParams {
    fn default() -> Self {
        Self {
            pr_points: 200,
            max_detections: 5000,
            detection: Default::default(),
        }
    }
}

/// Puts `v[from..]`, whose items came from the models `of` (their indices in the models'
/// order), in the models' order, keeping the order among one model's items.
fn in_model_order<T>(v: &mut Vec<T>, from: usize, of: &[usize]) {
    let mut tail: Vec<(usize, T)> = of.iter().copied().zip(v.drain(from..)).collect();
    tail.sort_by_key(|(k, _)| *k);
    v.extend(tail.into_iter().map(|(_, t)| t));
}

/// The stage.
#[derive(Debug, Clone)]
pub struct Evaluate {
    p: EvaluateParams,
}

struct Detection {
    name: String,
    method: Method,
    affordance: Affordance,
    fold: u32,
    scene: String,
    ix: u32,
    iy: u32,
    iz: i8,
    itheta: u16,
    pose: [f32; 4],
    score: f64,
    label: bool,
}

impl Stage for Evaluate {
    const KIND: &'static str = "evaluate";
    /// 5: `evaluation.json` records each affordance's skeleton (`skeletons`).
    /// 7: the SVM baselines' candidates record their certified duality gap.
    /// 8: the final models on the split's held-out sources (`held_out`, held_out.parquet).
    /// 9: held_out.parquet's scores NaN where undefined. 10: the models' degenerate `flags`.
    /// 11: the featurise settings the shards record (`featurise`), the S-SVM's iterate rule
    /// and ε per model, for the report's departures from the papers.
    const VERSION: u32 = 11;
    const MODE: Mode = Mode::DatasetWide;
    type Params = EvaluateParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("pr_points", 2.0, 100_000.0).note(" (points of each PR curve)"),
        closed("max_detections", 0.0, 10_000_000.0).note(" (per model)"),
        closed("detection.nms_radius_m", 0.0, 100.0).note(" m"),
        closed("detection.position_tol_m", 0.0, 100.0).note(" m"),
        closed("detection.heading_tol_rad", 0.0, std::f64::consts::PI).note(" rad"),
        closed("detection.max_per_room", 1.0, 1_000_000.0)
            .note(" (detections kept per room after NMS)"),
    ];

    fn from_params(p: EvaluateParams) -> Result<Self, ParamError> {
        ParamError::check_range(
            "pr_points",
            p.pr_points,
            2,
            100_000,
            " (points of each PR curve)",
        )?;
        p.detection.check()?;
        Ok(Self { p })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("features", "feature shards (featurise)").labelled(),
            Slot::single("split", "the split (split)"),
            Slot::single("models", "a list of train stages' models").many(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single(
            "evaluation",
            "metrics, summary, PR curves, detections (Parquet) and evaluation.json",
        )];
        O
    }
    fn describe(&self) -> String {
        "evaluate on each fold's test scenes".to_owned()
    }

    fn memory_want(&self, inputs: &BTreeMap<&'static str, Input>) -> u64 {
        // What `run` claims for the largest affordance of the split (one is held at a time).
        features_and_split(inputs).map_or(0, |(features, split)| {
            memory_wanted(
                features,
                split.params.affordances.iter().map(|a| a.name()),
                0,
                None,
            )
        })
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let features = ctx.input("features")?.per_scene()?.clone();
        let split_dir = ctx.input("split")?.path()?.to_path_buf();
        let split = SplitFile::read(&split_dir)?;
        let positives = read_positives(&split_dir)?;
        let regions = read_regions(&split_dir)?;
        let no_regions = BTreeMap::new();
        let model_dirs = ctx.input("models")?.many()?;
        let Gathered {
            by_aff,
            methods,
            runs,
            finals,
        } = gather_models(&model_dirs)?;
        if !split.held_out.is_empty() {
            check_finals(&runs, &by_aff, &finals, &split)?;
        }
        let mut held_results: Vec<Vec<FoldResult>> = vec![Vec::new(); split.held_out.len()];
        let total: usize = by_aff.values().map(Vec::len).sum();
        ctx.progress().set_length(total as u64, "models");
        let mut folds = Vec::new();
        let mut detections = Vec::new();
        let mut timings = Vec::new();
        let mut n_features = 0;
        let empty = BTreeMap::new();
        for (a, models) in &by_aff {
            let spill = spill_for(ctx, &features, a.name(), 0)?;
            let ex = load_examples(
                &features,
                a.name(),
                models[0].1.params.features,
                positives.get(a.name()).unwrap_or(&empty),
                spill.to.as_ref(),
            )?;
            n_features = n_features.max(ex.names.len());
            let mut poses_cache: BTreeMap<String, Poses> = BTreeMap::new();
            let aff_regions = regions.get(a.name()).unwrap_or(&no_regions);
            let mut regions_cache: BTreeMap<String, Vec<&[u32]>> = BTreeMap::new();
            // Fold by fold (each room is a test room of one fold only), so the caches hold one
            // fold's test rooms; the detections and timings are put back in the models' order.
            let mut order: Vec<usize> = (0..models.len()).collect();
            order.sort_by_key(|&k| models[k].1.fold);
            let (detections_from, timings_from) = (detections.len(), timings.len());
            let mut detection_of = Vec::new();
            let mut cached_fold = None;
            for &which in &order {
                let (name, m) = &models[which];
                if cached_fold != Some(m.fold) {
                    poses_cache.clear();
                    regions_cache.clear();
                    cached_fold = Some(m.fold);
                }
                if m.feature_names != ex.names {
                    return Err(StageError::Failed(format!(
                        "model {} {} fold {} was trained on other features ({} columns, the shards \
                         have {}): retrain",
                        m.method.name(),
                        a.name(),
                        m.fold,
                        m.feature_names.len(),
                        ex.names.len()
                    )));
                }
                let fs = split
                    .folds
                    .iter()
                    .find(|f| f.fold == m.fold)
                    .ok_or_else(|| {
                        StageError::Failed(format!("model fold {} is not in the split", m.fold))
                    })?;
                if fs.test != m.test_scenes {
                    return Err(StageError::Failed(format!(
                        "model {} {} fold {} was trained on another split (test scenes differ)",
                        m.method.name(),
                        a.name(),
                        m.fold
                    )));
                }
                cache_test_rooms(
                    &fs.test,
                    *a,
                    &features,
                    aff_regions,
                    &mut poses_cache,
                    &mut regions_cache,
                )?;
                let sc = self.score(
                    name,
                    m,
                    &On {
                        a: *a,
                        ex: &ex,
                        test: &fs.test,
                        split: &split,
                        poses: &poses_cache,
                        regions: &regions_cache,
                    },
                    true,
                )?;
                detection_of.extend(std::iter::repeat_n(which, sc.detections.len()));
                detections.extend(sc.detections);
                timings.push(sc.timing);
                folds.push(sc.result);
                ctx.progress().inc(1);
            }
            in_model_order(&mut detections, detections_from, &detection_of);
            // One timing per model, in `order`.
            in_model_order(&mut timings, timings_from, &order);
            // The final models on each held-out source.
            for (h, results) in split.held_out.iter().zip(&mut held_results) {
                poses_cache.clear();
                regions_cache.clear();
                cache_test_rooms(
                    &h.scenes,
                    *a,
                    &features,
                    aff_regions,
                    &mut poses_cache,
                    &mut regions_cache,
                )?;
                for (name, m) in finals.get(a).map_or(&[][..], Vec::as_slice) {
                    if m.feature_names != ex.names {
                        return Err(StageError::Failed(format!(
                            "final model {name} {} was trained on other features ({} columns, \
                             the shards have {}): retrain",
                            a.name(),
                            m.feature_names.len(),
                            ex.names.len()
                        )));
                    }
                    let sc = self.score(
                        name,
                        m,
                        &On {
                            a: *a,
                            ex: &ex,
                            test: &h.scenes,
                            split: &split,
                            poses: &poses_cache,
                            regions: &regions_cache,
                        },
                        false,
                    )?;
                    let mut timing = sc.timing;
                    if let serde_json::Value::Object(t) = &mut timing {
                        t.remove("fold");
                        t.insert("held_out".into(), serde_json::json!(h.source));
                    }
                    timings.push(timing);
                    results.push(sc.result);
                }
            }
        }
        // Train stages in the order wired, then affordance, then fold.
        folds.sort_by_key(|f| {
            (
                runs.iter().position(|r| r.0 == f.name),
                f.affordance,
                f.fold,
            )
        });
        let affordances: Vec<Affordance> = by_aff.keys().copied().collect();
        let summary = summarise(&runs, &affordances, &folds);
        let held_out = split
            .held_out
            .iter()
            .zip(held_results)
            .map(|(h, mut results)| {
                results.sort_by_key(|f| (runs.iter().position(|r| r.0 == f.name), f.affordance));
                HeldOutEvaluation {
                    source: h.source.clone(),
                    scenes: h.scenes.clone(),
                    summary: summarise(&runs, &affordances, &results),
                    results,
                }
            })
            .collect();
        let (skeletons, featurise) = recorded_features(&features, &affordances)?;
        let ev = Evaluation {
            format: 2,
            methods: methods.clone(),
            runs,
            affordances,
            features: n_features,
            folds,
            summary,
            detection: Some(self.p.detection.clone()),
            skeletons,
            featurise,
            held_out,
        };
        let out = ctx.output_dir("evaluation")?;
        write_tables(&out, &ev, &detections)?;
        let json =
            serde_json::to_string_pretty(&ev).map_err(|e| StageError::Failed(e.to_string()))?;
        let p = out.join("evaluation.json");
        std::fs::write(&p, json).map_err(|e| StageError::io("write", &p, e))?;
        let p = out.join("timings.json");
        let json = serde_json::to_string_pretty(&timings)
            .map_err(|e| StageError::Failed(e.to_string()))?;
        std::fs::write(&p, json).map_err(|e| StageError::io("write", &p, e))?;
        let mut rs = RunSummary::default()
            .with_rows("evaluation/detections.parquet", detections.len() as u64);
        for s in &ev.summary {
            rs = rs.with_metric(
                &format!("f1_{}_{}", s.name, s.affordance.name()),
                (s.f1.mean * 1e4).round() / 1e4,
            );
        }
        Ok(rs)
    }
}

/// The test rooms a model is scored on (a fold's, or a held-out source's), with what
/// [`Evaluate::score`] reads of them.
struct On<'a> {
    a: Affordance,
    ex: &'a crate::learn::data::Examples,
    test: &'a [String],
    split: &'a SplitFile,
    poses: &'a BTreeMap<String, Poses>,
    regions: &'a BTreeMap<String, Vec<&'a [u32]>>,
}

/// One model scored on its test rooms.
struct Scored {
    result: FoldResult,
    /// Its highest predicted positives (none when not asked for).
    detections: Vec<Detection>,
    /// Its line of `timings.json`.
    timing: serde_json::Value,
}

impl Evaluate {
    /// `m` (from train stage `name`) on `on`'s test rooms: pose-level counts at its threshold and
    /// at both operating points, per room, the PR curve, detection-level scores and, when
    /// `keep_detections`, its highest predicted positives.
    fn score(
        &self,
        name: &str,
        m: &Model,
        on: &On<'_>,
        keep_detections: bool,
    ) -> Result<Scored, StageError> {
        let (a, ex) = (on.a, on.ex);
        let rows = ex.rows_of(on.test);
        let y: Vec<bool> = rows.iter().map(|&i| ex.y[i as usize]).collect();
        // Label boxes of the test rooms that no grid pose reaches.
        let unreached: u64 = on
            .test
            .iter()
            .filter_map(|scene| on.split.regions.get(scene)?.get(a.name()))
            .map(|c| c[0] - c[1])
            .sum();
        let t = Instant::now();
        let s = m.scorer.scores(&ex.m, &rows);
        let infer = t.elapsed().as_secs_f64();
        let test = prf_at(&s, &y, m.threshold);
        let (curve, ap) = pr_curve(&s, &y);
        // Both operating points, with per-scene counts for the bootstrap.
        let mut points = Vec::with_capacity(m.operating_points.len());
        for op in &m.operating_points {
            let sc = if op.scorer == m.scorer {
                None
            } else {
                Some(op.scorer.scores(&ex.m, &rows))
            };
            points.push(self.operating_point(
                op,
                sc.as_deref().unwrap_or(&s),
                &y,
                on,
                &rows,
                unreached,
            )?);
        }
        // Detections: the highest predicted positives.
        let mut pred: Vec<usize> = (0..rows.len()).filter(|&k| s[k] > m.threshold).collect();
        let predicted = pred.len() as u64;
        let mut detections = Vec::new();
        if keep_detections {
            pred.sort_unstable_by(|&x, &z| s[z].total_cmp(&s[x]).then(x.cmp(&z)));
            pred.truncate(self.p.max_detections as usize);
            for k in pred {
                let row = rows[k] as usize;
                let (scene, range) = ex
                    .scenes
                    .iter()
                    .find(|(_, r)| r.contains(&row))
                    .ok_or_else(|| StageError::Failed("row outside every scene".into()))?;
                let p = on.poses.get(scene).ok_or_else(|| {
                    StageError::Failed(format!("scene {scene:?} has no feature shards"))
                })?;
                let i = row - range.start;
                detections.push(Detection {
                    name: name.to_owned(),
                    method: m.method,
                    affordance: a,
                    fold: m.fold,
                    scene: scene.clone(),
                    ix: p.ix[i],
                    iy: p.iy[i],
                    iz: p.iz[i],
                    itheta: p.itheta[i],
                    pose: p.pose[i],
                    score: s[k],
                    label: ex.y[row],
                });
            }
        }
        let timing = serde_json::json!({
            "name": name, "method": m.method, "affordance": a, "fold": m.fold,
            "train_time_s": m.train_time_s, "inference_time_s": infer,
            "test_poses": rows.len(),
        });
        let result = FoldResult {
            name: name.to_owned(),
            method: m.method,
            affordance: a,
            fold: m.fold,
            rule: m.threshold_rule,
            test,
            average_precision: ap,
            test_poses: rows.len() as u64,
            test_positives: y.iter().filter(|v| **v).count() as u64,
            test_scenes: on.test.to_vec(),
            predicted_positives: predicted,
            hyper: m.hyper.clone(),
            pr_curve: thin(&curve, self.p.pr_points as usize),
            points,
            converged: m.converged,
            candidates: m.candidates.clone(),
            expand: m.params.expand.clone(),
            svm_solver: m.params.svm_solver.clone(),
            iterate: m
                .params
                .iterate
                .filter(|r| *r == crate::learn::methods::IterateRule::ValidationBest),
            epsilon: (m.method == crate::learn::methods::Method::SsvmF1)
                .then_some(m.params.epsilon),
            formulation: m
                .params
                .formulation
                .filter(|f| *f != crate::learn::methods::Formulation::default()),
            model_features: m.standardiser.mean.len(),
            selection: m.selection,
            rotation_groups: m.rotation_groups.clone(),
            refits: m.refits.clone(),
            flags: m.flags.clone(),
            grid_widening: m.grid_widening.clone(),
        };
        Ok(Scored {
            result,
            detections,
            timing,
        })
    }

    /// One operating point of a model on its fold's test rooms: pose-level counts per room
    /// (for the bootstrap) and detections after non-maximum suppression matched to each
    /// room's labelled regions.
    fn operating_point(
        &self,
        op: &crate::learn::methods::OperatingPoint,
        sv: &[f64],
        y: &[bool],
        r: &On<'_>,
        rows: &[u32],
        unreached: u64,
    ) -> Result<PointResult, StageError> {
        let mut scenes = Vec::with_capacity(r.test.len());
        let mut det_scenes = Vec::with_capacity(r.test.len());
        for scene in r.test {
            let std::ops::Range { start: k0, end: k1 } = r.ex.positions_of(scene, rows);
            let p = prf_at(&sv[k0..k1], &y[k0..k1], op.threshold);
            scenes.push(SceneCounts {
                scene: scene.clone(),
                tp: p.tp,
                fp: p.fp,
                fn_: p.fn_,
            });
            // Detection level: NMS over the room's poses, matched to its regions.
            let poses = r.poses.get(scene).map_or(&[][..], |p| &p.pose[..]);
            if poses.len() != k1 - k0 {
                return Err(StageError::Failed(format!(
                    "scene {scene:?} {}: {} poses in the shards but {} feature rows",
                    r.a.name(),
                    poses.len(),
                    k1 - k0
                )));
            }
            let dm = &self.p.detection;
            let det = nms(
                poses,
                &sv[k0..k1],
                op.threshold,
                dm.nms_radius_m,
                dm.max_per_room as usize,
            );
            let region_rows = r.regions.get(scene).map_or(&[][..], |r| &r[..]);
            let m = match_room(&det, poses, region_rows, dm);
            det_scenes.push(SceneCounts {
                scene: scene.clone(),
                tp: m.tp,
                fp: m.fp,
                fn_: m.fn_,
            });
        }
        let (dtp, dfp, dfn) = det_scenes.iter().fold((0, 0, 0), |acc, c| {
            (acc.0 + c.tp, acc.1 + c.fp, acc.2 + c.fn_)
        });
        let t = prf_at(sv, y, op.threshold);
        Ok(PointResult {
            rule: op.rule,
            threshold: op.threshold,
            hyper: op.hyper.clone(),
            at_grid_edge: op.at_grid_edge.clone(),
            test: t,
            predicted_positives: t.tp + t.fp,
            scenes,
            detection: Some(DetectionResult {
                test: Prf::from_table(dtp, dfp, dfn),
                scenes: det_scenes,
                unreached_regions: unreached,
            }),
        })
    }
}

/// The wired train stages' models.
struct Gathered {
    /// Every fold's model by affordance (so each affordance's data is loaded once), each with
    /// the train stage it came from (two stages may train the same method differently).
    by_aff: BTreeMap<Affordance, Vec<(String, Model)>>,
    /// The methods, in the order first met.
    methods: Vec<Method>,
    /// (train stage, method), in the order wired.
    runs: Vec<(String, Method)>,
    /// Every final model (trained on all the folds' scenes) by affordance, in the order wired:
    /// what the held-out sources are scored with.
    finals: BTreeMap<Affordance, Vec<(String, Model)>>,
}

/// Every fold's model and every final model in the wired train stages' folders.
fn gather_models(model_dirs: &[(String, std::path::PathBuf)]) -> Result<Gathered, StageError> {
    let mut by_aff: BTreeMap<Affordance, Vec<(String, Model)>> = BTreeMap::new();
    let mut methods = Vec::new();
    let mut runs: Vec<(String, Method)> = Vec::new();
    let mut finals: BTreeMap<Affordance, Vec<(String, Model)>> = BTreeMap::new();
    for (source, dir) in model_dirs {
        let stage_name = source.split('.').next().unwrap_or_default().to_owned();
        for a in Affordance::folders_in(dir)? {
            let adir = dir.join(a.name());
            if !adir.is_dir() {
                continue;
            }
            let mut files: Vec<_> = std::fs::read_dir(&adir)
                .map_err(|e| StageError::io("list directory", &adir, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                // The folds' models and the final model.
                .filter(|p| {
                    p.extension().is_some_and(|x| x == "json")
                        && p.file_name().is_some_and(|n| {
                            let n = n.to_string_lossy();
                            n.starts_with("fold-") || n == "final.json"
                        })
                })
                .collect();
            files.sort();
            for f in files {
                let m = Model::read(&f)?;
                let name = if stage_name.is_empty() {
                    m.method.name().to_owned()
                } else {
                    stage_name.clone()
                };
                if !methods.contains(&m.method) {
                    methods.push(m.method);
                }
                if !runs.iter().any(|r| r.0 == name) {
                    runs.push((name.clone(), m.method));
                }
                if m.final_model {
                    finals.entry(a).or_default().push((name, m));
                } else {
                    by_aff.entry(a).or_default().push((name, m));
                }
            }
        }
    }
    if by_aff.is_empty() {
        return Err(StageError::Failed(
            "the wired train stages hold no model".into(),
        ));
    }
    Ok(Gathered {
        by_aff,
        methods,
        runs,
        finals,
    })
}

/// With held-out sources, every train stage must have made a final model of every affordance it
/// has folds of: the final models are what a held-out source is scored with.
fn check_finals(
    runs: &[(String, Method)],
    by_aff: &BTreeMap<Affordance, Vec<(String, Model)>>,
    finals: &BTreeMap<Affordance, Vec<(String, Model)>>,
    split: &SplitFile,
) -> Result<(), StageError> {
    for (a, models) in by_aff {
        for (name, _) in runs {
            let has_folds = models.iter().any(|(n, _)| n == name);
            let has_final = finals
                .get(a)
                .is_some_and(|f| f.iter().any(|(n, _)| n == name));
            if has_folds && !has_final {
                let sources: Vec<&str> = split.held_out.iter().map(|h| h.source.as_str()).collect();
                return Err(StageError::Failed(format!(
                    "train stage {name} made no final model of {} (`final_model = false`), and \
                     the split holds out {} as test sets, which the final models are scored \
                     on: set `final_model = true` on {name}, or drop `test_sources` from the \
                     split",
                    a.name(),
                    sources.join(", ")
                )));
            }
        }
    }
    Ok(())
}

/// Read the poses of each of `test`'s rooms not yet in `poses_cache`, and its labelled regions'
/// pose rows, checking that every region row is one of the room's poses.
fn cache_test_rooms<'r>(
    test: &[String],
    a: Affordance,
    features: &BTreeMap<String, std::path::PathBuf>,
    aff_regions: &'r BTreeMap<String, BTreeMap<u32, Vec<u32>>>,
    poses_cache: &mut BTreeMap<String, Poses>,
    regions_cache: &mut BTreeMap<String, Vec<&'r [u32]>>,
) -> Result<(), StageError> {
    for scene in test {
        if !poses_cache.contains_key(scene) && features.contains_key(scene) {
            let mut p = Poses::default();
            for f in shard_files(&features[scene], a.name())? {
                read_poses(&f, &mut p)?;
            }
            let rows: Vec<&[u32]> = aff_regions
                .get(scene)
                .map(|m| m.values().map(Vec::as_slice).collect())
                .unwrap_or_default();
            if let Some(&bad) = rows
                .iter()
                .flat_map(|r| r.iter())
                .find(|&&r| r as usize >= p.pose.len())
            {
                return Err(StageError::Failed(format!(
                    "scene {scene:?} {}: the split's regions.parquet names row {bad}, \
                     but the scene has {} poses: the split is from other features; \
                     rerun it",
                    a.name(),
                    p.pose.len()
                )));
            }
            regions_cache.insert(scene.clone(), rows);
            poses_cache.insert(scene.clone(), p);
        }
    }
    Ok(())
}

/// Mean ± std over folds of every train stage × affordance, in the order wired.
fn summarise(
    runs: &[(String, Method)],
    affordances: &[Affordance],
    folds: &[FoldResult],
) -> Vec<Summary> {
    let mut summary = Vec::new();
    for (name, method) in runs {
        for a in affordances {
            let fr: Vec<&FoldResult> = folds
                .iter()
                .filter(|f| f.name == *name && f.affordance == *a)
                .collect();
            if fr.is_empty() {
                continue;
            }
            let g = |f: &dyn Fn(&FoldResult) -> f64| {
                MeanStd::of(&fr.iter().map(|x| f(x)).collect::<Vec<_>>())
            };
            let points = (0..fr[0].points.len())
                .map(|k| point_summary(&fr, k))
                .collect();
            summary.push(Summary {
                name: name.clone(),
                method: *method,
                affordance: *a,
                folds: fr.len() as u32,
                precision: g(&|x| x.test.precision),
                recall: g(&|x| x.test.recall),
                f1: g(&|x| x.test.f1),
                average_precision: g(&|x| x.average_precision),
                points,
                not_converged: fr.iter().filter(|f| !f.converged).count() as u32,
            });
        }
    }
    summary
}

/// The skeleton each affordance's shards record (evaluation.json keeps it for the report).
fn recorded_features(
    features: &BTreeMap<String, std::path::PathBuf>,
    affordances: &[Affordance],
) -> Result<RecordedFeatures, StageError> {
    let mut skeletons = BTreeMap::new();
    let mut settings = BTreeMap::new();
    for a in affordances {
        for d in features.values() {
            if let Some(sf) = shard_files(d, a.name())?.first() {
                let (mut spec, _, file) = split_spec(sf)?;
                skeletons.insert(*a, file);
                // The settings, without the long per-column lists.
                if let Some(m) = spec.as_object_mut() {
                    for k in ["normal_names", "joints", "normal_encoding", "affordance"] {
                        m.remove(k);
                    }
                }
                settings.insert(*a, spec);
                break;
            }
        }
    }
    Ok((skeletons, settings))
}

/// Per affordance: the skeleton file its shards record, and the featurise settings they
/// record (headings, levels, stride, lookup, normal cube).
type RecordedFeatures = (
    BTreeMap<Affordance, serde_json::Value>,
    BTreeMap<Affordance, serde_json::Value>,
);

/// Operating point `k` of a method × affordance over its folds.
fn point_summary(fr: &[&FoldResult], k: usize) -> PointSummary {
    let pts: Vec<&PointResult> = fr.iter().map(|f| &f.points[k]).collect();
    let g = |f: fn(&PointResult) -> f64| MeanStd::of(&pts.iter().map(|p| f(p)).collect::<Vec<_>>());
    let scenes: Vec<SceneCounts> = pts.iter().flat_map(|p| p.scenes.iter().cloned()).collect();
    let (pooled_f1, ci) = pooled_f1_ci(&scenes);
    let predicted: u64 = pts.iter().map(|p| p.predicted_positives).sum();
    let truth: u64 = fr.iter().map(|f| f.test_positives).sum();
    let poses: u64 = fr.iter().map(|f| f.test_poses).sum();
    let ratio = predicted as f64 / truth.max(1) as f64;
    let degenerate = if predicted == 0 {
        Some("predicts nothing".to_owned())
    } else if predicted as f64 >= 0.5 * poses as f64 {
        Some(format!(
            "predicts {:.0} % of all poses positive",
            100.0 * predicted as f64 / poses.max(1) as f64
        ))
    } else if ratio >= 20.0 {
        Some(format!("predicts {ratio:.0}× the true positives"))
    } else if ratio <= 0.05 {
        Some(format!(
            "predicts {:.1} % of the true positives",
            100.0 * ratio
        ))
    } else {
        None
    };
    let detection = if pts.iter().all(|p| p.detection.is_some()) {
        let d: Vec<&DetectionResult> = pts.iter().filter_map(|p| p.detection.as_ref()).collect();
        let g = |f: fn(&Prf) -> f64| MeanStd::of(&d.iter().map(|x| f(&x.test)).collect::<Vec<_>>());
        let scenes: Vec<SceneCounts> = d.iter().flat_map(|x| x.scenes.iter().cloned()).collect();
        let (pooled_f1, pooled_f1_ci) = pooled_f1_ci(&scenes);
        Some(DetectionSummary {
            f1: g(|t| t.f1),
            precision: g(|t| t.precision),
            recall: g(|t| t.recall),
            pooled_f1,
            pooled_f1_ci,
            regions: d.iter().map(|x| x.test.tp + x.test.fn_).sum(),
            detections: d.iter().map(|x| x.test.tp + x.test.fp).sum(),
            unreached_regions: d.iter().map(|x| x.unreached_regions).sum(),
        })
    } else {
        None
    };
    PointSummary {
        rule: pts[0].rule,
        detection,
        f1: g(|p| p.test.f1),
        precision: g(|p| p.test.precision),
        recall: g(|p| p.test.recall),
        pooled_f1,
        pooled_f1_ci: ci,
        predicted_over_true: ratio,
        degenerate,
    }
}

fn write_tables(
    out: &std::path::Path,
    ev: &Evaluation,
    det: &[Detection],
) -> Result<(), StageError> {
    let f = &ev.folds;
    let s = |v: Vec<&str>| -> ArrayRef { Arc::new(StringArray::from(v)) };
    let f64c = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
    let u64c = |v: Vec<u64>| -> ArrayRef { Arc::new(UInt64Array::from(v)) };
    let field = |n: &str, t: DataType| Field::new(n, t, false);
    // metrics.parquet
    let schema = Arc::new(Schema::new(vec![
        field("name", DataType::Utf8),
        field("method", DataType::Utf8),
        field("affordance", DataType::Utf8),
        field("fold", DataType::UInt32),
        field("precision", DataType::Float64),
        field("recall", DataType::Float64),
        field("f1", DataType::Float64),
        field("average_precision", DataType::Float64),
        field("tp", DataType::UInt64),
        field("fp", DataType::UInt64),
        field("fn", DataType::UInt64),
        field("test_poses", DataType::UInt64),
        field("test_positives", DataType::UInt64),
        field("f1_at_zero", DataType::Float64),
        field("f1_at_tuned", DataType::Float64),
    ]));
    let at = |x: &FoldResult, r: ThresholdRule| {
        x.points
            .iter()
            .find(|p| p.rule == r)
            .map_or(f64::NAN, |p| p.test.f1)
    };
    let cols = vec![
        s(f.iter().map(|x| x.name.as_str()).collect()),
        s(f.iter().map(|x| x.method.name()).collect()),
        s(f.iter().map(|x| x.affordance.name()).collect()),
        Arc::new(UInt32Array::from_iter_values(f.iter().map(|x| x.fold))) as ArrayRef,
        f64c(f.iter().map(|x| x.test.precision).collect()),
        f64c(f.iter().map(|x| x.test.recall).collect()),
        f64c(f.iter().map(|x| x.test.f1).collect()),
        f64c(f.iter().map(|x| x.average_precision).collect()),
        u64c(f.iter().map(|x| x.test.tp).collect()),
        u64c(f.iter().map(|x| x.test.fp).collect()),
        u64c(f.iter().map(|x| x.test.fn_).collect()),
        u64c(f.iter().map(|x| x.test_poses).collect()),
        u64c(f.iter().map(|x| x.test_positives).collect()),
        f64c(f.iter().map(|x| at(x, ThresholdRule::Zero)).collect()),
        f64c(
            f.iter()
                .map(|x| at(x, ThresholdRule::ValidationF1))
                .collect(),
        ),
    ];
    write_parquet(&out.join("metrics.parquet"), schema, cols)?;
    // summary.parquet
    let m = &ev.summary;
    let mut fields = vec![
        field("name", DataType::Utf8),
        field("method", DataType::Utf8),
        field("affordance", DataType::Utf8),
        field("folds", DataType::UInt32),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        s(m.iter().map(|x| x.name.as_str()).collect()),
        s(m.iter().map(|x| x.method.name()).collect()),
        s(m.iter().map(|x| x.affordance.name()).collect()),
        Arc::new(UInt32Array::from_iter_values(m.iter().map(|x| x.folds))),
    ];
    type Get = fn(&Summary) -> MeanStd;
    let stats: [(&str, Get); 4] = [
        ("precision", |x| x.precision),
        ("recall", |x| x.recall),
        ("f1", |x| x.f1),
        ("average_precision", |x| x.average_precision),
    ];
    for (name, g) in stats {
        fields.push(field(&format!("{name}_mean"), DataType::Float64));
        fields.push(field(&format!("{name}_std"), DataType::Float64));
        cols.push(f64c(m.iter().map(|x| g(x).mean).collect()));
        cols.push(f64c(m.iter().map(|x| g(x).std).collect()));
    }
    for (tag, r) in [
        ("zero", ThresholdRule::Zero),
        ("tuned", ThresholdRule::ValidationF1),
    ] {
        let pt = |x: &Summary| x.points.iter().find(|p| p.rule == r).cloned();
        for (name, get) in [
            (
                "f1_mean",
                (|p: &PointSummary| p.f1.mean) as fn(&PointSummary) -> f64,
            ),
            ("f1_std", |p| p.f1.std),
            ("pooled_f1", |p| p.pooled_f1),
            ("pooled_f1_ci_low", |p| p.pooled_f1_ci[0]),
            ("pooled_f1_ci_high", |p| p.pooled_f1_ci[1]),
            ("detection_f1_mean", |p| {
                p.detection.as_ref().map_or(f64::NAN, |d| d.f1.mean)
            }),
            ("detection_f1_std", |p| {
                p.detection.as_ref().map_or(f64::NAN, |d| d.f1.std)
            }),
            ("detection_pooled_f1", |p| {
                p.detection.as_ref().map_or(f64::NAN, |d| d.pooled_f1)
            }),
        ] {
            fields.push(field(&format!("{name}_at_{tag}"), DataType::Float64));
            cols.push(f64c(
                m.iter()
                    .map(|x| pt(x).map_or(f64::NAN, |p| get(&p)))
                    .collect(),
            ));
        }
    }
    write_parquet(
        &out.join("summary.parquet"),
        Arc::new(Schema::new(fields)),
        cols,
    )?;
    // pr_curves.parquet
    let pts: Vec<(&FoldResult, &PrPoint)> = f
        .iter()
        .flat_map(|x| x.pr_curve.iter().map(move |p| (x, p)))
        .collect();
    let schema = Arc::new(Schema::new(vec![
        field("name", DataType::Utf8),
        field("method", DataType::Utf8),
        field("affordance", DataType::Utf8),
        field("fold", DataType::UInt32),
        field("threshold", DataType::Float64),
        field("precision", DataType::Float64),
        field("recall", DataType::Float64),
    ]));
    let cols = vec![
        s(pts.iter().map(|x| x.0.name.as_str()).collect()),
        s(pts.iter().map(|x| x.0.method.name()).collect()),
        s(pts.iter().map(|x| x.0.affordance.name()).collect()),
        Arc::new(UInt32Array::from_iter_values(pts.iter().map(|x| x.0.fold))) as ArrayRef,
        f64c(pts.iter().map(|x| x.1.threshold).collect()),
        f64c(pts.iter().map(|x| x.1.precision).collect()),
        f64c(pts.iter().map(|x| x.1.recall).collect()),
    ];
    write_parquet(&out.join("pr_curves.parquet"), schema, cols)?;
    // detection_metrics.parquet: per model, operating point and test room.
    let mut rows: Vec<(&FoldResult, ThresholdRule, &SceneCounts)> = Vec::new();
    for x in f {
        for p in &x.points {
            for c in p.detection.iter().flat_map(|d| &d.scenes) {
                rows.push((x, p.rule, c));
            }
        }
    }
    // Undefined ratios are NaN: precision without detections, recall without regions, F1
    // without either.
    let ratio = |a: u64, b: u64| {
        if b == 0 {
            f64::NAN
        } else {
            a as f64 / b as f64
        }
    };
    let schema = Arc::new(Schema::new(vec![
        field("name", DataType::Utf8),
        field("method", DataType::Utf8),
        field("affordance", DataType::Utf8),
        field("fold", DataType::UInt32),
        field("rule", DataType::Utf8),
        field("scene", DataType::Utf8),
        field("regions", DataType::UInt64),
        field("detections", DataType::UInt64),
        field("matched", DataType::UInt64),
        field("precision", DataType::Float64),
        field("recall", DataType::Float64),
        field("f1", DataType::Float64),
    ]));
    let cols = vec![
        s(rows.iter().map(|x| x.0.name.as_str()).collect()),
        s(rows.iter().map(|x| x.0.method.name()).collect()),
        s(rows.iter().map(|x| x.0.affordance.name()).collect()),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|x| x.0.fold))) as ArrayRef,
        s(rows.iter().map(|x| x.1.name()).collect()),
        s(rows.iter().map(|x| x.2.scene.as_str()).collect()),
        u64c(rows.iter().map(|x| x.2.tp + x.2.fn_).collect()),
        u64c(rows.iter().map(|x| x.2.tp + x.2.fp).collect()),
        u64c(rows.iter().map(|x| x.2.tp).collect()),
        f64c(
            rows.iter()
                .map(|x| ratio(x.2.tp, x.2.tp + x.2.fp))
                .collect(),
        ),
        f64c(
            rows.iter()
                .map(|x| ratio(x.2.tp, x.2.tp + x.2.fn_))
                .collect(),
        ),
        f64c(
            rows.iter()
                .map(|x| ratio(2 * x.2.tp, 2 * x.2.tp + x.2.fp + x.2.fn_))
                .collect(),
        ),
    ];
    write_parquet(&out.join("detection_metrics.parquet"), schema, cols)?;
    // detections.parquet
    let mut fields = vec![
        field("name", DataType::Utf8),
        field("method", DataType::Utf8),
        field("affordance", DataType::Utf8),
        field("fold", DataType::UInt32),
        field("scene", DataType::Utf8),
    ];
    fields.extend(crate::core::formats::features::pose_fields());
    fields.extend([
        field("score", DataType::Float64),
        field("label", DataType::Boolean),
    ]);
    let schema = Arc::new(Schema::new(fields));
    let f32c = |k: usize| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(
            det.iter().map(|d| d.pose[k]),
        ))
    };
    let cols: Vec<ArrayRef> = vec![
        s(det.iter().map(|d| d.name.as_str()).collect()),
        s(det.iter().map(|d| d.method.name()).collect()),
        s(det.iter().map(|d| d.affordance.name()).collect()),
        Arc::new(UInt32Array::from_iter_values(det.iter().map(|d| d.fold))),
        s(det.iter().map(|d| d.scene.as_str()).collect()),
        Arc::new(UInt32Array::from_iter_values(det.iter().map(|d| d.ix))),
        Arc::new(UInt32Array::from_iter_values(det.iter().map(|d| d.iy))),
        Arc::new(Int8Array::from_iter_values(det.iter().map(|d| d.iz))),
        Arc::new(UInt16Array::from_iter_values(det.iter().map(|d| d.itheta))),
        f32c(0),
        f32c(1),
        f32c(2),
        f32c(3),
        f64c(det.iter().map(|d| d.score).collect()),
        Arc::new(BooleanArray::from(
            det.iter().map(|d| d.label).collect::<Vec<_>>(),
        )),
    ];
    write_parquet(&out.join("detections.parquet"), schema, cols)?;
    write_held_out(out, ev)
}

/// `v`, or NaN where its denominator `n` is 0 (precision without detections; recall and F1
/// without positives: a source may hold none of an affordance).
fn defined(n: u64, v: f64) -> f64 {
    if n == 0 { f64::NAN } else { v }
}

/// `held_out.parquet`: per held-out source, final model and operating point, the pose-level
/// counts and scores pooled over the source's rooms with the rooms' bootstrap interval (NaN
/// where undefined; empty when the split holds no source out).
fn write_held_out(out: &std::path::Path, ev: &Evaluation) -> Result<(), StageError> {
    struct Row<'a> {
        source: &'a str,
        f: &'a FoldResult,
        p: &'a PointResult,
        primary: bool,
        ci: [f64; 2],
    }
    let mut rows = Vec::new();
    for h in &ev.held_out {
        for f in &h.results {
            // The interval the source's summary holds for this model and point.
            let summary = h
                .summary
                .iter()
                .find(|x| x.name == f.name && x.affordance == f.affordance);
            for p in &f.points {
                let ci = summary
                    .and_then(|x| x.points.iter().find(|q| q.rule == p.rule))
                    .map_or([f64::NAN; 2], |q| q.pooled_f1_ci);
                rows.push(Row {
                    source: &h.source,
                    f,
                    p,
                    primary: p.rule == f.rule,
                    ci,
                });
            }
        }
    }
    let field = |n: &str, t: DataType| Field::new(n, t, false);
    let schema = Arc::new(Schema::new(vec![
        field("source", DataType::Utf8),
        field("name", DataType::Utf8),
        field("method", DataType::Utf8),
        field("affordance", DataType::Utf8),
        field("rule", DataType::Utf8),
        field("primary", DataType::Boolean),
        field("threshold", DataType::Float64),
        field("precision", DataType::Float64),
        field("recall", DataType::Float64),
        field("f1", DataType::Float64),
        field("f1_ci_low", DataType::Float64),
        field("f1_ci_high", DataType::Float64),
        field("average_precision", DataType::Float64),
        field("tp", DataType::UInt64),
        field("fp", DataType::UInt64),
        field("fn", DataType::UInt64),
        field("scenes", DataType::UInt32),
    ]));
    let st = |g: &dyn Fn(&Row<'_>) -> String| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(g)))
    };
    let fl = |g: &dyn Fn(&Row<'_>) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(rows.iter().map(g)))
    };
    let un = |g: &dyn Fn(&Row<'_>) -> u64| -> ArrayRef {
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(g)))
    };
    let cols: Vec<ArrayRef> = vec![
        st(&|r| r.source.to_owned()),
        st(&|r| r.f.name.clone()),
        st(&|r| r.f.method.name().to_owned()),
        st(&|r| r.f.affordance.name().to_owned()),
        st(&|r| r.p.rule.name().to_owned()),
        Arc::new(BooleanArray::from(
            rows.iter().map(|r| r.primary).collect::<Vec<_>>(),
        )),
        fl(&|r| r.p.threshold),
        fl(&|r| defined(r.p.test.tp + r.p.test.fp, r.p.test.precision)),
        fl(&|r| defined(r.p.test.tp + r.p.test.fn_, r.p.test.recall)),
        fl(&|r| defined(r.p.test.tp + r.p.test.fn_, r.p.test.f1)),
        fl(&|r| defined(r.p.test.tp + r.p.test.fn_, r.ci[0])),
        fl(&|r| defined(r.p.test.tp + r.p.test.fn_, r.ci[1])),
        fl(&|r| r.f.average_precision),
        un(&|r| r.p.test.tp),
        un(&|r| r.p.test.fp),
        un(&|r| r.p.test.fn_),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| r.p.scenes.len() as u32),
        )),
    ];
    write_parquet(&out.join("held_out.parquet"), schema, cols)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::evaluation::paired_f1;

    /// Items made model by model in fold order go back to the models' order, each model's
    /// own items in the order they were made; what came before `from` is left alone.
    #[test]
    fn items_made_fold_by_fold_go_back_to_the_models_order() {
        let mut v = vec!["kept"];
        // Models 0..4 with folds [1, 0, 1, 0] were run in the order 1, 3, 0, 2.
        let made = [
            (1, "b1"),
            (1, "b2"),
            (3, "d1"),
            (0, "a1"),
            (0, "a2"),
            (0, "a3"),
            (2, "c1"),
        ];
        let of: Vec<usize> = made.iter().map(|m| m.0).collect();
        v.extend(made.iter().map(|m| m.1));
        in_model_order(&mut v, 1, &of);
        assert_eq!(v, ["kept", "a1", "a2", "a3", "b1", "b2", "c1", "d1"]);
    }

    fn counts(v: &[(u64, u64, u64)]) -> Vec<SceneCounts> {
        v.iter()
            .enumerate()
            .map(|(i, &(tp, fp, fn_))| SceneCounts {
                scene: format!("room_{i:02}"),
                tp,
                fp,
                fn_,
            })
            .collect()
    }

    #[test]
    fn the_paired_bootstrap_cancels_room_difficulty() {
        // Rooms from easy to hard; `a` is a little better than `b` in every room.
        let a = counts(&[
            (40, 10, 10),
            (30, 30, 30),
            (5, 40, 40),
            (20, 15, 20),
            (2, 30, 30),
        ]);
        let b = counts(&[
            (38, 12, 12),
            (28, 32, 32),
            (4, 41, 41),
            (18, 17, 22),
            (1, 31, 31),
        ]);
        let p = paired_f1(&a, &b).expect("same rooms");
        let (fa, ia) = pooled_f1_ci(&a);
        let (fb, ib) = pooled_f1_ci(&b);
        assert!((p.delta - (fa - fb)).abs() < 1e-12);
        assert_eq!(p.scenes, 5);
        // Unpaired, the two intervals overlap; paired, the difference is clearly positive.
        assert!(ia[0] < ib[1] && ib[0] < ia[1], "{ia:?} {ib:?}");
        assert!(p.ci[0] > 0.0, "{p:?}");
        assert!((p.first_better - 1.0).abs() < 1e-12);
        // Scene order does not matter; a model against itself differs by exactly 0.
        let mut rev = b.clone();
        rev.reverse();
        assert_eq!(paired_f1(&a, &rev), Some(p));
        let same = paired_f1(&a, &a).unwrap();
        assert_eq!(
            (same.delta, same.ci, same.first_better),
            (0.0, [0.0, 0.0], 0.0)
        );
    }

    #[test]
    fn models_of_different_rooms_are_not_paired() {
        let a = counts(&[(1, 1, 1), (2, 2, 2)]);
        let mut b = a.clone();
        b[1].scene = "elsewhere".into();
        assert_eq!(paired_f1(&a, &b), None);
        assert_eq!(paired_f1(&a, &a[..1]), None);
        let twice = [a[0].clone(), a[0].clone()];
        assert_eq!(paired_f1(&twice, &twice), None);
        assert_eq!(paired_f1(&[], &[]), None);
    }
}
