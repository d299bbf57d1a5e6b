//! Learning end to end through the CLI on `configs/ci_learn.toml`: eight synthetic rooms
//! written by `affmap synth`, the split (label join, folds, Table 1), four training methods,
//! their models checked against the data they claim to describe; a second run is all hits;
//! editing the label file reruns only the split and the models; a thread-count change gives the
//! same models; too many folds for the labelled scenes is a clear error.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow::array::AsArray;
use common::{affmap, jobs, ran, text};
use stages::core::affordance::Affordance;
use stages::core::formats::features::{Poses, read_poses, shard_files};
use stages::core::formats::split::{SplitFile, read_positives, read_regions};
use stages::learn::data::{FeatureGroups, Standardiser, load_examples};
use stages::learn::detection::match_room;
use stages::learn::detection::nms;
use stages::learn::methods::{Selection, ThresholdRule};
use stages::learn::metrics::prf_at;
use stages::learn::model::Model;
use stages::split::read_labels;

fn run_json(dir: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["run", "ci_learn.toml", "--json", "-q"];
    args.extend_from_slice(extra);
    let out = affmap(dir, &args);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// stage → slot → output directory.
fn single_outputs(dir: &Path, v: &serde_json::Value) -> BTreeMap<String, PathBuf> {
    let mut out = BTreeMap::new();
    for s in v["stages"].as_array().unwrap() {
        let jobs = s["jobs"].as_array().unwrap();
        if jobs.len() == 1 {
            for (slot, p) in jobs[0]["outputs"].as_object().unwrap() {
                out.insert(
                    format!("{}.{slot}", s["name"].as_str().unwrap()),
                    dir.join(p.as_str().unwrap()),
                );
            }
        }
    }
    out
}

fn scene_outputs(
    dir: &Path,
    v: &serde_json::Value,
    stage: &str,
    slot: &str,
) -> BTreeMap<String, PathBuf> {
    common::job_outputs(dir, v, stage, slot)
}

/// A numeric column of a Parquet file, as f64.
fn f64_column(path: &Path, col: &str) -> Vec<f64> {
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(path).unwrap(),
    )
    .unwrap()
    .build()
    .unwrap();
    let mut out = Vec::new();
    for batch in b {
        let batch = batch.unwrap();
        let c = arrow::compute::cast(
            batch.column_by_name(col).unwrap(),
            &arrow::datatypes::DataType::Float64,
        )
        .unwrap();
        out.extend(
            c.as_primitive::<arrow::datatypes::Float64Type>()
                .values()
                .iter()
                .copied(),
        );
    }
    out
}

/// The folds' models of a train stage's output, by `<affordance>/<fold>`.
fn models(dir: &Path) -> BTreeMap<String, Model> {
    read_models(dir, false)
}

/// Its final models, by `<affordance>/final`.
fn final_models(dir: &Path) -> BTreeMap<String, Model> {
    read_models(dir, true)
}

fn read_models(dir: &Path, finals: bool) -> BTreeMap<String, Model> {
    let mut out = BTreeMap::new();
    for a in std::fs::read_dir(dir).unwrap() {
        let a = a.unwrap().path();
        if !a.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&a).unwrap() {
            let f = f.unwrap().path();
            let is_final = f.file_name().is_some_and(|n| n == "final.json");
            if f.extension().is_some_and(|e| e == "json") && is_final == finals {
                let m = Model::read(&f).unwrap();
                assert_eq!(m.final_model, finals, "{}", f.display());
                // The times come back from the artefact's timings.json.
                assert!(m.train_time_s > 0.0, "{}", f.display());
                assert!(m.candidates.iter().all(|c| c.train_time_s > 0.0));
                let text = std::fs::read_to_string(&f).unwrap();
                assert!(!text.contains("time_s"), "a time in {}", f.display());
                let key = if finals {
                    format!("{}/final", m.affordance.name())
                } else {
                    format!("{}/{}", m.affordance.name(), m.fold)
                };
                out.insert(key, m);
            }
        }
    }
    out
}

#[test]
fn learning_pipeline_end_to_end() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_learning_rooms(dir);
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ci_learn.toml");
    std::fs::copy(&cfg, dir.join("ci_learn.toml")).unwrap();

    let v = run_json(dir, &[]);
    // 8 scenes × (ingest, voxelise, featurise, affordance map, object search) + split
    // + 6 train stages + evaluate + report.
    assert_eq!(v["counts"]["ran"], 49, "{v}");
    // --json names what the run exported, and that this run created it.
    let ex = &v["exported"][0];
    assert_eq!(ex["artefact"], "report.report", "{v}");
    assert!(ex["dest"].as_str().unwrap().ends_with("reports/ci_learn"));
    assert_eq!(ex["first"], true);
    let outs = single_outputs(dir, &v);
    let split_dir = &outs["split.split"];
    let split = SplitFile::read(split_dir).unwrap();
    let positives = read_positives(split_dir).unwrap();

    // Folds: a partition of the scenes by test fold; every part holds positives of every
    // affordance; Table 1 agrees with the per-scene counts and the positives file.
    assert_eq!(split.folds.len(), 2);
    let mut tested: Vec<String> = split.folds.iter().flat_map(|f| f.test.clone()).collect();
    tested.sort();
    assert_eq!(tested, split.scenes.keys().cloned().collect::<Vec<_>>());
    for f in &split.folds {
        for part in [&f.train, &f.validation, &f.test] {
            for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
                assert!(
                    part.iter().any(|s| split.scenes[s][a][1] > 0),
                    "fold {} part {part:?} lacks {a}",
                    f.fold
                );
            }
        }
    }
    for row in &split.imbalance {
        let a = row.affordance.name();
        let from_scenes: u64 = split.scenes.values().map(|m| m[a][1]).sum();
        let from_file: u64 = positives[a].values().map(|v| v.len() as u64).sum();
        assert_eq!(
            (row.positives, from_file),
            (from_scenes, from_scenes),
            "{a}"
        );
        assert!(row.ratio > 100.0, "{a}: 1:{} is not imbalanced", row.ratio);
    }

    // Models: one per method × affordance × fold, and each one's stored validation result is
    // what its weights and threshold give on the validation scenes' data.
    let features = scene_outputs(dir, &v, "features", "features");
    let mut examples = BTreeMap::new();
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let ex = load_examples(&features, a, FeatureGroups::ALL, &positives[a], None).unwrap();
        // What the learning stages claim memory for is what the matrix holds.
        let fp = stages::learn::data::footprint(&features, a).unwrap();
        let (mut values, mut dense) = (0u64, 0u64);
        for i in 0..ex.m.n {
            ex.m.with_parts(i, |h, ix, _| {
                values += ix.len() as u64;
                dense = h.len() as u64;
            });
        }
        // Parquet's value count holds one slot per empty list too: at most one per row over.
        assert_eq!((fp.rows, fp.dense_columns), (ex.m.n as u64, dense), "{a}");
        assert!(
            (values..=values + fp.rows).contains(&fp.values),
            "{a}: {} for {values} values",
            fp.values
        );
        let bytes = ex.m.bytes() as u64;
        assert!(
            (bytes - 8..=bytes - 8 + 3 * fp.rows).contains(&fp.matrix_bytes()),
            "{a}: {} for {bytes} B",
            fp.matrix_bytes()
        );
        examples.insert(a, ex);
    }
    let mut all = BTreeMap::new();
    for stage in ["ssvm", "svm", "zsvm", "gaussian", "gbt"] {
        let ms = models(&outs[&format!("{stage}.models")]);
        assert_eq!(ms.len(), 6, "{stage}");
        for (k, m) in &ms {
            let ex = &examples[m.affordance.name()];
            assert_eq!(m.feature_names, ex.names);
            assert_eq!(m.standardiser.mean.len(), ex.names.len());
            let fold = &split.folds[m.fold as usize];
            let trained_on = if stage == "zsvm" {
                // Holdout selection: the stored validation result is what the weights and
                // threshold give on the validation scenes.
                assert_eq!(m.selection, Selection::Holdout);
                assert_eq!(m.validation_scenes, fold.validation);
                let rows = ex.rows_of(&fold.validation);
                let y: Vec<bool> = rows.iter().map(|&i| ex.y[i as usize]).collect();
                let s = m.scorer.scores(&ex.m, &rows);
                let prf = prf_at(&s, &y, m.threshold);
                assert_eq!(prf, m.validation, "{stage} {k}");
                fold.train.clone()
            } else {
                // Rotated selection over every training scene of the fold, in 2 groups; the
                // model is refitted on all of them; the selected point's validation result is
                // its candidate's pooled one, whose zero-rule counts are the rotations' sums.
                assert_eq!(m.selection, Selection::Rotated, "{stage}");
                let mut all: Vec<String> =
                    fold.train.iter().chain(&fold.validation).cloned().collect();
                all.sort();
                assert_eq!(m.validation_scenes, all);
                assert_eq!(m.train_scenes, all);
                assert_eq!(m.rotation_groups.len(), 2);
                let mut dealt: Vec<String> = m.rotation_groups.concat();
                dealt.sort();
                assert_eq!(dealt, all);
                let c = m
                    .candidates
                    .iter()
                    .find(|c| c.hyper == m.hyper)
                    .expect("the selected candidate");
                assert_eq!(m.validation, c.validation_tuned, "{stage} {k}");
                assert_eq!(m.threshold, c.tuned_threshold);
                assert_eq!(
                    c.rotations
                        .iter()
                        .map(|r| r.validation_zero.tp)
                        .sum::<u64>(),
                    c.validation_zero.tp
                );
                // The Gaussian model is refitted on every training scene; a linear model is
                // the mean of its rotation models.
                let mut chosen: Vec<&BTreeMap<String, f64>> =
                    m.operating_points.iter().map(|p| &p.hyper).collect();
                chosen.dedup();
                let refits = if stage == "gaussian" { chosen.len() } else { 0 };
                assert_eq!(m.refits.len(), refits);
                for r in &m.refits {
                    assert!(m.operating_points.iter().any(|p| p.hyper == r.hyper));
                }
                // Fitted on the training rows, its sums per scene (as over ranks).
                let rows = ex.rows_of(&all);
                let scenes = stages::learn::methods::scene_ranges(ex, &rows);
                assert_eq!(
                    m.standardiser,
                    Standardiser::fit_on(
                        stages::learn::ranks::Net::solo(ex.m.n),
                        &ex.m,
                        &rows,
                        &scenes
                    )
                );
                all
            };
            // Platt calibration: finite, increasing in the score (a > 0) for a useful model.
            let [a, b] = m.calibration.unwrap();
            assert!(
                a.is_finite() && b.is_finite(),
                "{stage} {k}: calibration {a} {b}"
            );
            assert_eq!(
                m.train_examples[0] as usize,
                ex.counts(&ex.rows_of(&trained_on)).0
            );
        }
        all.insert(stage, ms);
    }
    // Grids that hold the optimum: every fold's choice is inside its grid, or the stage widened
    // that edge and says where it stopped; a widened grid keeps the pipeline file's values.
    let given: BTreeMap<&str, (&str, Vec<f64>)> = BTreeMap::from([
        ("ssvm", ("c", vec![0.01, 0.1])),
        ("zsvm", ("z", vec![1.0, 10.0, 100.0])),
    ]);
    let mut widened = Vec::new();
    for (stage, (name, grid)) in &given {
        for (k, m) in &all[stage] {
            // The model's params are the stage's as written; what it trained is the record's.
            let written = if *name == "c" {
                m.params.c_grid.clone().unwrap()
            } else {
                m.params.z_grid.clone().unwrap()
            };
            assert_eq!(&written, grid, "{stage} {k}");
            let trained = trained_grid(m, name);
            assert!(
                grid.iter().all(|v| trained.contains(v)),
                "{stage} {k}: {trained:?}"
            );
            match &m.grid_widening {
                None => assert_eq!(&trained, grid, "{stage} {k}"),
                Some(w) => {
                    assert_eq!(w.from[*name], *grid, "{stage} {k}");
                    assert_eq!(w.to[*name], trained, "{stage} {k}");
                    assert_eq!(
                        trained.len() > grid.len(),
                        w.rounds > 1,
                        "{stage} {k}: {w:?}"
                    );
                    widened.push(w.summary());
                }
            }
            let candidates: std::collections::BTreeSet<u64> = m
                .candidates
                .iter()
                .map(|c| c.hyper[*name].to_bits())
                .collect();
            assert_eq!(candidates.len(), trained.len(), "{stage} {k}");
            // (The primary point's choice: the other point is reported, flagged at an edge.)
            for p in m
                .operating_points
                .iter()
                .filter(|p| p.rule == m.threshold_rule)
            {
                for e in &p.at_grid_edge {
                    let (param, side) = (e.split(' ').next().unwrap(), e.contains("lowest"));
                    let side = if side { "lowest" } else { "highest" };
                    let w = m.grid_widening.as_ref();
                    assert!(
                        w.is_some_and(|w| w
                            .stopped
                            .iter()
                            .any(|s| s.starts_with(&format!("{param} {side}:")))),
                        "{stage} {k}: {e} and no widening stopped there: {w:?}"
                    );
                }
            }
        }
    }
    // The S-SVM solved every C to its gap (ξ ≤ P(0)/C, the primal below P(0)), keeps its trace
    // and every iterate, and its model is the solution, not an early iterate.
    for m in all["ssvm"].values() {
        assert_eq!(m.candidates.len(), trained_grid(m, "c").len());
        // The formulation of the pipeline file, recorded in the model.
        assert_eq!(
            m.params.formulation().slack,
            stages::learn::ssvm::Slack::PerScene
        );
        // (Rotated selection: one solution per candidate and rotation; no refit, the model is
        // the rotations' mean.)
        let solutions: Vec<_> = m
            .candidates
            .iter()
            .flat_map(|c| c.rotations.iter().map(|r| r.ssvm.expect("S-SVM status")))
            .collect();
        assert!(m.refits.is_empty());
        assert_eq!(solutions.len(), 2 * m.candidates.len());
        for st in solutions {
            assert_eq!(st.status, stages::learn::ssvm::Stop::Converged, "{st:?}");
            assert!(st.gap <= m.params.epsilon && st.primal <= st.primal_at_zero + 1e-9);
        }
        // (One entry where the zero plane certifies w = 0 at once, at every C.)
        assert!(!m.trace.is_empty());
        let last = &m.trace.last().unwrap().it;
        assert!(last.gap <= m.params.epsilon);
        // Both operating points, each with its own selection.
        assert_eq!(m.operating_points.len(), 2);
        assert_eq!(m.operating_points[0].threshold, 0.0);
        assert!(
            m.trace
                .windows(2)
                .all(|w| w[1].it.iteration == w[0].it.iteration + 1)
        );
        let p = outs["ssvm.models"].join(format!(
            "{}/fold-{}.iterates.parquet",
            m.affordance.name(),
            m.fold
        ));
        let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&p).unwrap(),
        )
        .unwrap();
        assert_eq!(
            b.metadata().file_metadata().num_rows() as usize,
            m.trace.len()
        );
    }
    // The final models: one per stage and affordance, trained on every scene of the split with
    // the candidate whose validation F1 under the primary rule, averaged over the two folds, is
    // best (ties: the first in grid order), selected by rotation over all the scenes.
    let scenes_all: Vec<String> = split.scenes.keys().cloned().collect();
    for stage in ["ssvm", "svm", "svm_c1", "zsvm", "gaussian", "gbt"] {
        let dir_models = &outs[&format!("{stage}.models")];
        let (folds, finals) = (models(dir_models), final_models(dir_models));
        assert_eq!(finals.len(), 3, "{stage}");
        for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
            let m = &finals[&format!("{a}/final")];
            let ex = &examples[a];
            assert_eq!(m.selection, Selection::Rotated, "{stage} {a}");
            assert_eq!(m.train_scenes, scenes_all);
            assert_eq!(m.validation_scenes, scenes_all);
            assert!(m.test_scenes.is_empty());
            let mut dealt: Vec<String> = m.rotation_groups.concat();
            dealt.sort();
            assert_eq!(dealt, scenes_all);
            let rows = ex.rows_of(&scenes_all);
            let scenes = stages::learn::methods::scene_ranges(ex, &rows);
            let solo = stages::learn::ranks::Net::solo(ex.m.n);
            assert_eq!(
                m.standardiser,
                Standardiser::fit_on(solo, &ex.m, &rows, &scenes)
            );
            assert_eq!(m.train_examples[0] as usize, ex.counts(&rows).0);
            let fs: Vec<&Model> = (0..2).map(|k| &folds[&format!("{a}/{k}")]).collect();
            let rule = m.threshold_rule;
            assert!(fs.iter().all(|f| f.threshold_rule == rule));
            let f1 = |c: &stages::learn::methods::Candidate| match rule {
                ThresholdRule::Zero => c.validation_zero.f1,
                ThresholdRule::ValidationF1 => c.validation_tuned.f1,
            };
            let mean = |i: usize| fs.iter().map(|f| f1(&f.candidates[i])).sum::<f64>() / 2.0;
            let n = fs[0].candidates.len();
            let best = (0..n).fold(0, |b, i| if mean(i) > mean(b) { i } else { b });
            let grid_key = |h: &BTreeMap<String, f64>| {
                let mut h = h.clone();
                h.remove("c_pos");
                h
            };
            assert_eq!(
                grid_key(&m.hyper),
                grid_key(&fs[0].candidates[best].hyper),
                "{stage} {a}"
            );
            assert_eq!(
                m.candidates.len(),
                1,
                "{stage} {a}: the grid narrowed to the choice"
            );
            let [ca, cb] = m.calibration.unwrap();
            assert!(ca.is_finite() && cb.is_finite());
        }
    }

    // What each train stage tells the engine beforehand that a job will claim (admission) is
    // what its job claimed for its largest affordance (the default budget grants claims in
    // full), with the booster's dense f64 copy of the examples on top for gradient boosting.
    let spec =
        pipeline::config::load(&dir.join("ci_learn.toml"), &[], &stages::registry()).unwrap();
    let inputs = BTreeMap::from([
        ("features", pipeline::Input::PerScene(features.clone())),
        ("split", pipeline::Input::Path(split_dir.clone())),
    ]);
    for stage in ["ssvm", "svm", "svm_c1", "zsvm", "gaussian", "gbt"] {
        let t: serde_json::Value = serde_json::from_slice(
            &std::fs::read(outs[&format!("{stage}.models")].join("timings.json")).unwrap(),
        )
        .unwrap();
        let want = ["sitting_relaxing", "sitting_working", "standing_working"]
            .iter()
            .map(|a| {
                let claimed = t["examples"][a]["claimed_bytes"].as_u64().unwrap();
                let ex = &examples[a];
                let copy = if stage == "gbt" {
                    ex.m.n as u64 * 8 * ex.names.len() as u64
                } else {
                    0
                };
                claimed + copy
            })
            .max()
            .unwrap();
        let got = spec.stage(stage).unwrap().stage.memory_want(&inputs);
        assert_eq!(got, want, "{stage}");
    }

    // A round with a widened grid took the fits the earlier rounds kept (the Z-SVM trains one
    // fit per C, whatever z: every C of the first round was not trained again).
    let zsvm_t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(outs["zsvm.models"].join("timings.json")).unwrap())
            .unwrap();
    for m in all["zsvm"].values() {
        let a = m.affordance.name();
        let reused = zsvm_t["examples"][a]["reused_fits"].as_u64();
        match &m.grid_widening {
            Some(w) if w.rounds > 1 => {
                let first = w.from.get("c").or(m.params.c_grid.as_ref()).unwrap().len();
                assert!(
                    reused.unwrap() >= first as u64,
                    "zsvm {a}: {reused:?} fits reused, {w:?}"
                );
            }
            _ => assert_eq!(reused, None, "zsvm {a}"),
        }
    }

    // Z-SVM picked z from its grid (as widened); the tuned SVM tuned its threshold.
    for m in all["zsvm"].values() {
        let grid = &trained_grid(m, "z");
        assert!(grid.contains(&m.hyper["z"]));
        assert_eq!(m.candidates.len(), grid.len());
    }

    // Interop: the split's tables load in pandas, polars and DuckDB.
    let expect = serde_json::json!({
        split_dir.join("imbalance.parquet").to_str().unwrap(): {"rows": 3, "columns":
            ["affordance", "scenes", "scenes_with_positives", "positives", "negatives", "ratio"]},
        split_dir.join("positives.parquet").to_str().unwrap(): {
            "rows": split.imbalance.iter().map(|r| r.positives).sum::<u64>(),
            "columns": ["affordance", "scene", "row", "ix", "iy", "iz", "itheta"]},
        split_dir.join("assignment.parquet").to_str().unwrap(): {"rows": 16,
            "columns": ["fold", "scene", "role"]},
    });
    let ef = dir.join("expect.json");
    std::fs::write(&ef, expect.to_string()).unwrap();
    common::python_check("check_parquet.py", &ef);

    // Evaluation: one result per model, each the model's own threshold on its test scenes.
    let ev = stages::learn::evaluation::Evaluation::read(&outs["evaluate.evaluation"]).unwrap();
    assert_eq!(ev.folds.len(), 6 * 3 * 2);
    // Two train stages of one method are two rows, named by their stages (not pooled).
    let names: Vec<&str> = ev.runs.iter().map(|r| r.0.as_str()).collect();
    assert_eq!(names, ["ssvm", "svm", "svm_c1", "zsvm", "gaussian", "gbt"]);
    // Only the S-SVM's non-default formulation is carried into the evaluation.
    for f in &ev.folds {
        assert_eq!(f.formulation.is_some(), f.name == "ssvm", "{}", f.name);
    }
    assert_eq!(ev.summary.len(), 6 * 3);
    assert!(ev.summary.iter().all(|s| s.folds == 2));
    for s in &ev.summary {
        assert_eq!(s.points.len(), 2);
        for p in &s.points {
            assert!(
                p.pooled_f1_ci[0] <= p.pooled_f1 + 1e-12
                    && p.pooled_f1 <= p.pooled_f1_ci[1] + 1e-12
            );
        }
    }
    for fr in &ev.folds {
        let stage = fr.name.as_str();
        if stage == "svm_c1" {
            continue;
        }
        let m = &all[stage][&format!("{}/{}", fr.affordance.name(), fr.fold)];
        let ex = &examples[fr.affordance.name()];
        let rows = ex.rows_of(&m.test_scenes);
        let y: Vec<bool> = rows.iter().map(|&i| ex.y[i as usize]).collect();
        assert_eq!(
            prf_at(&m.scorer.scores(&ex.m, &rows), &y, m.threshold),
            fr.test
        );
        assert_eq!(fr.test_poses as usize, rows.len());
        assert!((0.0..=1.0).contains(&fr.average_precision));
    }
    for s in &ev.summary {
        let f1: Vec<f64> = ev
            .folds
            .iter()
            .filter(|f| f.name == s.name && f.affordance == s.affordance)
            .map(|f| f.test.f1)
            .collect();
        assert!((s.f1.mean - f1.iter().sum::<f64>() / f1.len() as f64).abs() < 1e-12);
    }

    // Detection-level scores. The regions: one per label box of the room holding a pose, whose
    // rows together are exactly the room's positives; the split counts every box.
    let regions = read_regions(split_dir).unwrap();
    let labels = read_labels(&[dir.join("labels.parquet")]).unwrap();
    for (scene, per) in &split.regions {
        for (a, [boxes, reached]) in per {
            let want = labels
                .get(scene)
                .map_or(0, |v| v.iter().filter(|b| b.affordance.name() == a).count());
            assert_eq!(*boxes as usize, want, "{scene} {a}");
            let rs = regions.get(a).and_then(|m| m.get(scene));
            assert_eq!(rs.map_or(0, BTreeMap::len) as u64, *reached, "{scene} {a}");
            let mut union: Vec<u32> = rs
                .into_iter()
                .flat_map(|m| m.values().flatten())
                .copied()
                .collect();
            union.sort_unstable();
            union.dedup();
            let pos = positives
                .get(a)
                .and_then(|m| m.get(scene))
                .cloned()
                .unwrap_or_default();
            assert_eq!(union, pos, "{scene} {a}");
        }
    }
    assert!(
        split
            .regions
            .values()
            .flat_map(|m| m.values())
            .map(|c| c[1])
            .sum::<u64>()
            >= 8
    );
    // Every model's detection counts at both points are its scores' NMS detections matched to
    // those regions, room by room, with the evaluation's tolerances.
    let dm = ev.detection.clone().expect("detection tolerances recorded");
    assert_eq!(dm, stages::learn::detection::DetectionMatch::default());
    for fr in ev
        .folds
        .iter()
        .filter(|f| f.name == "ssvm" || f.name == "gaussian")
    {
        let m = &all[fr.name.as_str()][&format!("{}/{}", fr.affordance.name(), fr.fold)];
        let ex = &examples[fr.affordance.name()];
        for (op, pr) in m.operating_points.iter().zip(&fr.points) {
            let d = pr.detection.as_ref().expect("detection-level result");
            assert_eq!(d.scenes.len(), m.test_scenes.len());
            for (scene, got) in m.test_scenes.iter().zip(&d.scenes) {
                assert_eq!(&got.scene, scene);
                let rows = ex.rows_of(std::slice::from_ref(scene));
                let s = op.scorer.scores(&ex.m, &rows);
                let mut poses = Poses::default();
                for f in shard_files(&features[scene], fr.affordance.name()).unwrap() {
                    read_poses(&f, &mut poses).unwrap();
                }
                let det = nms(
                    &poses.pose,
                    &s,
                    op.threshold,
                    dm.nms_radius_m,
                    dm.max_per_room as usize,
                );
                let rs: Vec<&[u32]> = regions
                    .get(fr.affordance.name())
                    .and_then(|m| m.get(scene))
                    .map(|m| m.values().map(Vec::as_slice).collect())
                    .unwrap_or_default();
                let mm = match_room(&det, &poses.pose, &rs, &dm);
                assert_eq!(
                    (got.tp, got.fp, got.fn_),
                    (mm.tp, mm.fp, mm.fn_),
                    "{} {scene}",
                    fr.name
                );
                assert_eq!(got.tp + got.fn_, rs.len() as u64);
            }
            let (tp, fp, fn_) = d
                .scenes
                .iter()
                .fold((0, 0, 0), |a, c| (a.0 + c.tp, a.1 + c.fp, a.2 + c.fn_));
            assert_eq!((d.test.tp, d.test.fp, d.test.fn_), (tp, fp, fn_));
        }
    }
    for s in &ev.summary {
        for p in &s.points {
            let d = p.detection.as_ref().expect("detection summary");
            assert!(
                d.pooled_f1_ci[0] <= d.pooled_f1 + 1e-12
                    && d.pooled_f1 <= d.pooled_f1_ci[1] + 1e-12
            );
            assert!(d.regions > 0 && d.detections <= 50 * 8);
        }
    }
    let expect = serde_json::json!({
        split_dir.join("regions.parquet").to_str().unwrap(): {
            "rows": regions.values().flat_map(|m| m.values().flat_map(|r| r.values())).map(Vec::len).sum::<usize>(),
            "columns": ["affordance", "scene", "region", "row"]},
        outs["evaluate.evaluation"].join("detection_metrics.parquet").to_str().unwrap(): {
            "rows": ev.folds.iter().flat_map(|f| f.points.iter().map(|p| p.detection.as_ref().unwrap().scenes.len())).sum::<usize>(),
            "columns": ["name", "method", "affordance", "fold", "rule", "scene", "regions",
                        "detections", "matched", "precision", "recall", "f1"]},
    });
    let ef = dir.join("expect_detection.json");
    std::fs::write(&ef, expect.to_string()).unwrap();
    common::python_check("check_parquet.py", &ef);

    // The report: exported with its provenance, self-contained, byte-identical when rebuilt.
    let rep = dir.join("reports/ci_learn");
    for f in [
        "index.html",
        "report.md",
        "results.json",
        "timings.md",
        "provenance.json",
        "figures/pr_sitting_working.svg",
        "figures/plan_sitting_working.svg",
    ] {
        assert!(
            rep.join(f).is_file(),
            "{f} missing from the exported report"
        );
    }
    let html = std::fs::read_to_string(rep.join("index.html")).unwrap();
    assert!(
        html.contains("Table 3")
            && html.contains("<svg")
            && !html.contains("<script")
            && !html.contains("<link")
    );
    assert!(
        !html
            .replace("http://www.w3.org/2000/svg", "")
            .contains("http"),
        "the report fetches something"
    );
    let md = std::fs::read_to_string(rep.join("report.md")).unwrap();
    for w in &widened {
        assert!(md.contains(w.as_str()), "{w} missing from report.md");
    }
    assert!(md.contains("| sitting_working | ssvm (ssvm_f1) |") && md.contains("**"));
    // Both operating points, the S-SVM's solutions and the protocol are in the report.
    for part in [
        "F1 @ s > 0",
        "F1 @ tuned",
        "pooled F1 [95 % CI]",
        "## S-SVM solutions",
        "| ssvm | sitting_working | 0 | rotation 1/2 | 0.01 | converged |",
        "**Selection** of C, ratios, z and thresholds",
        "rotated validation for ssvm (2 rotations), svm (2 rotations), gaussian (2 rotations)",
        "## Protocol and deviations from the papers",
        "## Detection-level scores",
        "pose-level pooled F1 @ tuned",
        "Per test room, for each affordance the stage with the highest pooled detection F1",
        "synthetic rooms",
        "| svm_c1 | linear_svm_tuned |",
        "| gbt | gradient_boosting | gradient-boosted trees",
        "structural SVM with one slack per training scene as in the paper's eq. 6",
    ] {
        assert!(md.contains(part), "{part} missing from report.md");
    }
    assert!(html.contains("S-SVM solutions") && html.contains("Protocol and deviations"));
    // Every linear SVM fit records its certified relative duality gap (the S-SVM, with its own
    // gap, and the other methods none); the protocol table states the largest over the fits.
    for (name, _) in &ev.runs {
        let fits: Vec<Option<f64>> = ev
            .folds
            .iter()
            .filter(|f| &f.name == name)
            .flat_map(|f| &f.candidates)
            .flat_map(|c| {
                if c.rotations.is_empty() {
                    vec![c.duality_gap]
                } else {
                    c.rotations.iter().map(|r| r.duality_gap).collect()
                }
            })
            .collect();
        assert!(!fits.is_empty(), "{name}");
        let line = md
            .lines()
            .find(|l| l.starts_with(&format!("| {name} |")) && l.contains("models"))
            .unwrap_or_else(|| panic!("no protocol row for {name}"));
        if ["svm", "svm_c1", "zsvm"].contains(&name.as_str()) {
            let gaps: Vec<f64> = fits.iter().map(|g| g.expect("an SVM fit's gap")).collect();
            assert!(
                gaps.iter().all(|g| (0.0..1.0).contains(g)),
                "{name}: {gaps:?}"
            );
            let worst = gaps.iter().copied().fold(0.0, f64::max);
            let cell = format!("largest {:.2} %", 100.0 * worst);
            assert!(
                line.contains("certified within") && line.contains(&cell),
                "{cell}: {line}"
            );
        } else {
            assert!(fits.iter().all(Option::is_none), "{name}: {fits:?}");
            assert!(!line.contains("certified within"), "{line}");
        }
    }
    // One document, two renderings: the same sections in the same order, every figure of
    // report.md inline in index.html, every table in both.
    let md_sections: Vec<&str> = md.lines().filter_map(|l| l.strip_prefix("## ")).collect();
    let html_sections: Vec<String> = html
        .split("<h2>")
        .skip(1)
        .map(|s| s.split("</h2>").next().unwrap().replace("&amp;", "&"))
        .collect();
    assert!(md_sections.len() >= 10, "{md_sections:?}");
    assert_eq!(md_sections, html_sections);
    assert_eq!(
        md.matches("](figures/").count(),
        html.matches("<figure>").count()
    );
    assert_eq!(
        md.lines().filter(|l| l.starts_with("|---")).count(),
        html.matches("<table>").count()
    );
    // The per-room detection table: each affordance's column is its best stage by pooled
    // detection F1 at the tuned point.
    let mut head = String::from("| room |");
    for a in &ev.affordances {
        let mut best: Option<(&str, f64)> = None;
        for (name, _) in &ev.runs {
            let s = ev
                .summary
                .iter()
                .find(|s| &s.name == name && s.affordance == *a)
                .unwrap();
            let f = s.points[ThresholdRule::ValidationF1.index()]
                .detection
                .as_ref()
                .unwrap()
                .pooled_f1;
            if best.is_none_or(|b| f > b.1) {
                best = Some((name, f));
            }
        }
        head.push_str(&format!(" {} ({}) |", a.name(), best.unwrap().0));
    }
    assert!(md.contains(&head), "{head} missing from report.md");
    // The paired comparison: one row per other stage, its cells the paired bootstrap of the
    // pooled tuned-point F1 over the same test rooms.
    assert!(
        md.contains("## Paired comparison with the S-SVM") && html.contains("Paired comparison")
    );
    let tuned_scenes = |name: &str| -> Vec<stages::learn::evaluation::SceneCounts> {
        ev.folds
            .iter()
            .filter(|f| f.name == name && f.affordance == Affordance::SITTING_WORKING)
            .flat_map(|f| f.points[ThresholdRule::ValidationF1.index()].scenes.clone())
            .collect()
    };
    for other in ["svm", "svm_c1", "zsvm", "gaussian", "gbt"] {
        let p = stages::learn::evaluation::paired_f1(&tuned_scenes("ssvm"), &tuned_scenes(other))
            .expect("the same test rooms");
        let line = md
            .lines()
            .find(|l| l.starts_with(&format!("| ssvm | {other} |")))
            .unwrap_or_else(|| panic!("no paired row against {other}"));
        let cell = format!("{:+.2} [{:+.2}, {:+.2}]", p.delta, p.ci[0], p.ci[1]);
        assert!(line.contains(&cell), "{line} lacks {cell}");
    }
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["pipeline"], "ci_learn");
    assert!(
        prov["stages"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["jobs"][0]["key"].is_string())
    );
    let before: Vec<Vec<u8>> = ["index.html", "report.md", "results.json"]
        .iter()
        .map(|f| std::fs::read(rep.join(f)).unwrap())
        .collect();
    let vr = run_json(dir, &["--force", "report"]);
    assert_eq!(ran(&vr), vec!["report"]);
    for (k, f) in ["index.html", "report.md", "results.json"]
        .iter()
        .enumerate()
    {
        assert_eq!(
            std::fs::read(rep.join(f)).unwrap(),
            before[k],
            "{f} changed on rebuild"
        );
    }
    // Looked at the way a person looks at it: rendered by headless Chromium.
    let shot = dir.join("report.png");
    let url = format!("file://{}", rep.join("index.html").display());
    let chrome = std::process::Command::new("chromium")
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1200,8000"])
        .arg(format!("--screenshot={}", shot.display()))
        .arg(&url)
        .output()
        .expect("chromium is needed to render the report; run `bash scripts/test.sh`, which installs it");
    assert!(
        chrome.status.success() && shot.is_file(),
        "{}",
        text(&chrome.stderr)
    );
    common::python_check("check_screenshot.py", &shot);

    // Affordance maps: every pose scored by the fold that did not train on the room, the best
    // pose per cell, detections after NMS, and an MCAP file Foxglove opens.
    let maps = scene_outputs(dir, &v, "maps", "map");
    for (scene, mdir) in &maps {
        let fold = split
            .folds
            .iter()
            .find(|f| f.test.contains(scene))
            .unwrap()
            .fold;
        for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
            let ex = &examples[a];
            let m = &all["ssvm"][&format!("{a}/{fold}")];
            let rows = ex.rows_of(std::slice::from_ref(scene));
            let want = m.scorer.scores(&ex.m, &rows);
            let read = |f: &str, col: &str| f64_column(&mdir.join(a).join(f), col);
            assert_eq!(read("scores.parquet", "score"), want, "{scene} {a}");
            let det = read("detections.parquet", "score");
            let (dx, dy) = (
                read("detections.parquet", "x_m"),
                read("detections.parquet", "y_m"),
            );
            assert!(det.iter().all(|s| *s > m.threshold));
            assert!(
                det.windows(2).all(|w| w[0] >= w[1]),
                "detections not by score"
            );
            for i in 0..det.len() {
                for j in 0..i {
                    assert!(
                        (dx[i] - dx[j]).hypot(dy[i] - dy[j]) > 0.3 - 1e-6,
                        "NMS let two through"
                    );
                }
            }
            let cells = read("cells.parquet", "score");
            let best = want.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(
                cells.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                best
            );
            assert!(mdir.join(a).join("heatmap.svg").is_file());
        }
        let mut topics = BTreeMap::new();
        stages::core::mcapio::for_each_message::<std::io::Error, _>(&mdir.join("map.mcap"), |m| {
            let c = m.channel;
            if c.message_encoding == "json" {
                let v: serde_json::Value =
                    serde_json::from_slice(m.data).map_err(std::io::Error::other)?;
                let lines = v["entities"][0]["lines"][0]["points"]
                    .as_array()
                    .unwrap()
                    .len();
                let spheres = v["entities"][0]["spheres"].as_array().unwrap().len();
                assert_eq!(lines, 28 * spheres, "14 bones per skeleton");
            }
            topics.insert(
                c.topic.clone(),
                (c.schema_name.clone(), c.message_encoding.clone()),
            );
            Ok(())
        })
        .unwrap();
        assert_eq!(
            topics["/affmap/cloud"],
            ("sensor_msgs/msg/PointCloud2".to_owned(), "cdr".to_owned())
        );
        assert_eq!(
            topics["/affmap/sitting_working"],
            ("foxglove.SceneUpdate".to_owned(), "json".to_owned())
        );
    }

    // Object search: Table I against the rooms' monitors, NMS-spread viewpoints, tour lengths.
    let rooms: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("rooms.json")).unwrap()).unwrap();
    let mut found = [0u64; 2];
    for (scene, sdir) in scene_outputs(dir, &v, "search", "search") {
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(sdir.join("search.json")).unwrap())
                .unwrap();
        let room = rooms.iter().find(|r| r["id"] == scene.as_str()).unwrap();
        let monitors = room["objects"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|o| o["class"] == "monitor")
            .count() as u64;
        for (k, plan) in ["affordance_search", "baseline_sweep"].iter().enumerate() {
            let p = &s[plan];
            let t = &p["table"];
            assert_eq!(
                t["monitors_in_room"].as_u64(),
                Some(monitors),
                "{scene} {plan}"
            );
            let snaps = t["snaps"].as_u64().unwrap();
            assert!(snaps <= 6 && snaps == p["viewpoints"].as_array().unwrap().len() as u64);
            assert!(t["snaps_with_monitor"].as_u64().unwrap() <= snaps);
            assert!(t["monitors_found"].as_u64().unwrap() <= t["monitors_seen"].as_u64().unwrap());
            let legs: f64 = p["legs_m"]
                .as_array()
                .unwrap()
                .iter()
                .map(|l| l.as_f64().unwrap())
                .sum();
            assert!((legs - t["path_m"].as_f64().unwrap()).abs() < 1e-9);
            found[k] += t["monitors_found"].as_u64().unwrap();
        }
        let vps = s["affordance_search"]["viewpoints"].as_array().unwrap();
        for i in 0..vps.len() {
            for j in 0..i {
                let (a, b) = (&vps[i]["xy"], &vps[j]["xy"]);
                let d = (a[0].as_f64().unwrap() - b[0].as_f64().unwrap())
                    .hypot(a[1].as_f64().unwrap() - b[1].as_f64().unwrap());
                assert!(d > 0.8, "{scene}: viewpoints {d} m apart");
            }
        }
        for f in [
            "likelihood.svg",
            "plan.svg",
            "baseline.svg",
            "viewpoints.parquet",
        ] {
            assert!(sdir.join(f).is_file());
        }
    }
    assert!(
        found[0] > 0,
        "the affordance-driven search found no monitor in any room"
    );
    assert!(
        std::fs::read_to_string(rep.join("report.md"))
            .unwrap()
            .contains("Table I")
    );

    // Nothing changed: all hits.
    let v2 = run_json(dir, &[]);
    assert_eq!(v2["exported"][0]["first"], false, "{v2}");
    assert!(jobs(&v2).iter().all(|(_, _, c)| c == "hit"), "{v2}");

    // The same models with one thread: byte for byte (times live in timings.json only).
    let trained = |store: &Path| {
        common::store_outputs_except_timings(store)
            .into_iter()
            .filter(|(k, _)| k.starts_with("train/"))
            .collect::<BTreeMap<_, _>>()
    };
    let before = trained(&dir.join(".affmap/store"));
    assert!(before.len() > 20, "{}", before.len());
    let v3 = run_json(dir, &["-j", "1", "--force", "ssvm", "--force", "zsvm"]);
    assert_eq!(before, trained(&dir.join(".affmap/store")));
    // The same models, so the same evaluation: it is a cache hit.
    assert_eq!(ran(&v3), vec!["ssvm", "zsvm"]);
    for stage in ["ssvm", "zsvm"] {
        let again = models(&single_outputs(dir, &v3)[&format!("{stage}.models")]);
        for (k, m) in &all[stage] {
            let b = &again[k];
            assert_eq!(
                (&m.scorer, m.threshold, &m.hyper),
                (&b.scorer, b.threshold, &b.hyper),
                "{stage} {k}"
            );
        }
    }

    // Out of core: a 256 MiB budget, shared by up to 8 jobs at once, leaves no room for any
    // feature matrix (each stage sets 256 MiB aside for itself; the booster's copy still
    // fits), so every training, the evaluation and the maps read their examples back from
    // spill files; every artefact is the same bytes (times apart), and no spill file is left.
    let learned = |store: &Path| {
        common::store_outputs_except_timings(store)
            .into_iter()
            .filter(|(k, _)| {
                ["train/", "evaluate/", "affordance_map/"]
                    .iter()
                    .any(|p| k.starts_with(p))
            })
            .collect::<BTreeMap<_, _>>()
    };
    let store = dir.join(".affmap/store");
    let in_memory = learned(&store);
    let mut args = vec!["--memory-mb", "256"];
    for s in [
        "ssvm", "svm", "svm_c1", "zsvm", "gaussian", "gbt", "evaluate", "maps",
    ] {
        args.extend(["--force", s]);
    }
    let v5 = run_json(dir, &args);
    assert_eq!(in_memory, learned(&store));
    let t: serde_json::Value = serde_json::from_slice(
        &std::fs::read(single_outputs(dir, &v5)["ssvm.models"].join("timings.json")).unwrap(),
    )
    .unwrap();
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let held = &t["examples"][a];
        assert!(held["disk_bytes"].as_u64().unwrap() > 0, "{t}");
        // Its share of the budget among the jobs that ran at once.
        let share = held["budget_bytes"].as_u64().unwrap();
        assert!(share > 0 && share <= 256 << 20, "{t}");
    }
    fn spilled(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.file_name().is_some_and(|n| n == "scratch")
                || p.extension().is_some_and(|e| e == "rows")
            {
                out.push(p.clone());
            }
            if p.is_dir() {
                spilled(&p, out);
            }
        }
    }
    let mut left = vec![];
    spilled(&store, &mut left);
    assert!(left.is_empty(), "{left:?}");

    // Relabel: drop room_003's sitting_working boxes. Only the split and the models rerun.
    let py = std::process::Command::new("python3")
        .arg("-c")
        .arg(
            "import pandas as pd; d = pd.read_parquet('labels.parquet'); \
             d = d[~((d.scene == 'room_003') & (d.affordance == 'sitting_working'))]; \
             d.to_parquet('labels.parquet', index=False)",
        )
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(py.status.success(), "{}", text(&py.stderr));
    let v4 = run_json(dir, &[]);
    assert_eq!(
        ran(&v4),
        [
            vec!["evaluate".to_owned(), "gaussian".into(), "gbt".into()],
            (0..8).map(|k| format!("maps[room_{k:03}]")).collect(),
            vec!["report".to_owned()],
            (0..8).map(|k| format!("search[room_{k:03}]")).collect(),
            vec![
                "split".to_owned(),
                "ssvm".into(),
                "svm".into(),
                "svm_c1".into(),
                "zsvm".into()
            ],
        ]
        .concat(),
        "{v4}"
    );
    let split2 = SplitFile::read(&single_outputs(dir, &v4)["split.split"]).unwrap();
    assert_eq!(split2.scenes["room_003"]["sitting_working"][1], 0);
    assert_eq!(split2.scenes["room_002"], split.scenes["room_002"]);

    // Too many folds for the labelled scenes (four per affordance now): a clear error, exit 1, nothing half-written.
    let out = affmap(
        dir,
        &[
            "run",
            "ci_learn.toml",
            "-q",
            "-P",
            "stages.split.params.k=5",
        ],
    );
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert!(
        err.contains("has positives in 4 scene(s); 5-fold cross-validation with a validation part needs them in at least 5: k = 2 or 3 or 4 would do"),
        "{err}"
    );

    // More rotations than training scenes with positives: a clear error naming the key.
    let out = affmap(
        dir,
        &[
            "run",
            "ci_learn.toml",
            "-q",
            "-P",
            "stages.ssvm.params.rotations=5",
        ],
    );
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert!(
        err.contains(
            "rotated selection with rotations = 5 needs positives in at least 5 of the fold's"
        ) && err.contains("ssvm_f1 sitting_relaxing fold 0")
            && err.contains("lower `rotations`"),
        "{err}"
    );

    // A room outside every fold (here: a map stage without the split) is mapped with the
    // final model, and its map says so.
    let mut cfg = std::fs::read_to_string(dir.join("ci_learn.toml")).unwrap();
    cfg.push_str(
        "\n[stages.deployed]\nkind = \"affordance_map\"\ninputs = { features = \
         \"features.features\", grid = \"voxels.grid\", cloud = \"clouds.cloud\", models = \
         \"ssvm.models\" }\n",
    );
    std::fs::write(dir.join("ci_learn.toml"), cfg).unwrap();
    let vd = run_json(dir, &[]);
    assert_eq!(
        ran(&vd),
        (0..8)
            .map(|k| format!("deployed[room_{k:03}]"))
            .collect::<Vec<_>>(),
        "{vd}"
    );
    let finals = final_models(&single_outputs(dir, &vd)["ssvm.models"]);
    for (scene, mdir) in scene_outputs(dir, &vd, "deployed", "map") {
        for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
            let meta: serde_json::Value =
                serde_json::from_slice(&std::fs::read(mdir.join(a).join("model.json")).unwrap())
                    .unwrap();
            assert_eq!(meta["model"], "final", "{scene} {a}: {meta}");
            assert!(meta["fold"].is_null());
            let m = &finals[&format!("{a}/final")];
            assert_eq!(meta["threshold"].as_f64(), Some(m.threshold));
            let ex = &examples[a];
            let want = m
                .scorer
                .scores(&ex.m, &ex.rows_of(std::slice::from_ref(&scene)));
            let got = f64_column(&mdir.join(a).join("scores.parquet"), "score");
            assert_eq!(got, want, "{scene} {a}");
            let svg = std::fs::read_to_string(mdir.join(a).join("heatmap.svg")).unwrap();
            assert!(svg.contains("(final model)"), "{scene} {a}");
        }
    }

    // A run that exports a report somewhere new says how to open it; the next one does not.
    std::fs::remove_dir_all(dir.join("reports/ci_learn")).unwrap();
    for first in [true, false] {
        let out = affmap(dir, &["run", "ci_learn.toml"]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{err}");
        assert!(err.contains("exported report.report to "), "{err}");
        let says = err.contains("reports/ci_learn/index.html in a browser to read it");
        assert_eq!(says, first, "{err}");
    }
}

/// The grid `name` model `m` was trained with: its stage's as written, or as widened.
fn trained_grid(m: &stages::learn::model::Model, name: &str) -> Vec<f64> {
    if let Some(to) = m.grid_widening.as_ref().and_then(|w| w.to.get(name)) {
        return to.clone();
    }
    match name {
        "c" => m.params.c_grid.clone().unwrap(),
        "z" => m.params.z_grid.clone().unwrap(),
        _ => m.params.ratio_grid.clone().unwrap(),
    }
}
