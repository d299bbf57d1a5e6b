//! The S-SVM paper's protocol: `iterate = "validation_best"` keeps the cutting-plane iterate
//! best on validation F1 (section IV) instead of the converged optimum, under holdout and
//! rotated selection, with eq. 6's slack per scene; the model files say which (C, iteration)
//! was chosen, the recorded iterates bear it out, and the report shows the choice beside the
//! converged optimum.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use arrow::array::AsArray;
use common::{job_outputs, run_json};
use stages::core::formats::split::read_positives;
use stages::learn::data::{FeatureGroups, RawLinear, load_examples};
use stages::learn::methods::{IterateRule, Scorer, Selection, ThresholdRule};
use stages::learn::metrics::{best_f1_threshold, prf_at};
use stages::learn::model::Model;

// The grids as given (`widen_grids = 0`): on these rooms the choice sits at an edge of
// [0.1, 10], and the widened grid's choice happens to be each model's last iterate, which
// would leave the iterate rule unexercised (the widening has its own tests).
const STAGES: &str = r#"
[stages.paper]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "ssvm_f1", c_grid = [0.1, 10.0], epsilon = 0.01, selection = "holdout", iterate = "validation_best", formulation = { slack = "per_scene" }, widen_grids = 0 }

[stages.rotated]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "ssvm_f1", c_grid = [0.1, 10.0], epsilon = 0.01, rotations = 2, iterate = "validation_best", widen_grids = 0 }

[stages.evaluate]
kind = "evaluate"
inputs = { features = "features.features", split = "split.split", models = ["paper.models", "rotated.models"] }

[stages.report]
kind = "report"
inputs = { evaluation = "evaluate.evaluation", split = "split.split", grid = "voxels.grid" }
"#;

/// Every model file of a train stage's output (folds and final), by relative path.
fn models(dir: &Path) -> BTreeMap<String, (Model, std::path::PathBuf)> {
    let mut out = BTreeMap::new();
    for a in std::fs::read_dir(dir).unwrap() {
        let a = a.unwrap().path();
        if !a.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&a).unwrap() {
            let f = f.unwrap().path();
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            if name.ends_with(".json") {
                let key = format!("{}/{name}", a.file_name().unwrap().to_string_lossy());
                out.insert(key, (Model::read(&f).unwrap(), f));
            }
        }
    }
    out
}

/// The standardised weights of a model's recorded iterates (`<stem>.iterates.parquet`).
fn iterates(model_file: &Path) -> Vec<Vec<f64>> {
    let p = model_file.with_extension("iterates.parquet");
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap()
    .build()
    .unwrap();
    let mut out = Vec::new();
    for batch in b {
        let batch = batch.unwrap();
        let list = batch
            .column_by_name("w_standardised")
            .unwrap()
            .as_fixed_size_list();
        let dim = list.value_length() as usize;
        let values = list
            .values()
            .as_primitive::<arrow::datatypes::Float64Type>()
            .values();
        out.extend(values.chunks(dim).map(<[f64]>::to_vec));
    }
    out
}

#[test]
fn the_s_svm_keeps_the_iterate_best_on_validation() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_learning_rooms(dir);
    let cfg = common::learning_upstream("iterate", common::LEARNING_DATASET, "") + STAGES;
    std::fs::write(dir.join("iterate.toml"), cfg).unwrap();
    let v = run_json(dir, "iterate.toml", ".affmap");

    let split_dir = &job_outputs(dir, &v, "split", "split")[""];
    let positives = read_positives(split_dir).unwrap();
    let features = job_outputs(dir, &v, "features", "features");
    let mut examples = BTreeMap::new();
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let ex = load_examples(&features, a, FeatureGroups::ALL, &positives[a], None).unwrap();
        examples.insert(a, ex);
    }

    // Holdout: every recorded iterate of the primary point's C, scored here on the
    // validation scenes; the model is the best of them, at its iteration.
    let paper = models(&job_outputs(dir, &v, "paper", "models")[""]);
    let mut before_the_end = 0;
    for (key, (m, file)) in paper.iter().filter(|(k, _)| !k.ends_with("final.json")) {
        assert_eq!(m.selection, Selection::Holdout, "{key}");
        assert_eq!(m.params.iterate, Some(IterateRule::ValidationBest));
        let ex = &examples[m.affordance.name()];
        let rows = ex.rows_of(&m.validation_scenes);
        let y: Vec<bool> = rows.iter().map(|&i| ex.y[i as usize]).collect();
        let its = iterates(file);
        assert_eq!(its.len(), m.trace.len(), "{key}");
        let f1_of = |w: &[f64], rule: ThresholdRule| {
            let s = RawLinear::from_standardised(w, &m.standardiser).scores(&ex.m, &rows);
            match rule {
                ThresholdRule::Zero => prf_at(&s, &y, 0.0).f1,
                ThresholdRule::ValidationF1 => best_f1_threshold(&s, &y).1.f1,
            }
        };
        let primary = m
            .operating_points
            .iter()
            .find(|p| p.rule == m.threshold_rule)
            .unwrap();
        let best = its
            .iter()
            .map(|w| f1_of(w, m.threshold_rule))
            .fold(f64::MIN, f64::max);
        let t = primary.hyper["iteration"] as usize;
        assert_eq!(primary.validation.f1, best, "{key}");
        assert_eq!(f1_of(&its[t], m.threshold_rule), best, "{key}");
        let Scorer::Linear { w_standardised, .. } = &primary.scorer else {
            panic!("{key}: linear")
        };
        assert_eq!(w_standardised, &its[t], "{key}");
        // Its stored validation result is what its weights and threshold give.
        let s = primary.scorer.scores(&ex.m, &rows);
        assert_eq!(
            prf_at(&s, &y, primary.threshold),
            primary.validation,
            "{key}"
        );
        // Each C keeps its solution's figures and its best iterates, and no C beats the
        // chosen one's best at either rule.
        for (i, op) in m.operating_points.iter().enumerate() {
            let c = m
                .candidates
                .iter()
                .find(|c| c.hyper["c"] == op.hyper["c"])
                .unwrap();
            assert_eq!(c.selected_f1(op.rule), op.validation.f1, "{key} {i}");
            for other in &m.candidates {
                assert!(other.selected_f1(op.rule) <= op.validation.f1, "{key}");
                assert!(other.iterates.is_some());
            }
        }
        if t + 1 < its.len() {
            before_the_end += 1;
        }
    }
    assert!(
        before_the_end > 0,
        "every model chose its last iterate: the test shows nothing"
    );

    // Rotated: the model is the mean of the rotations' iterates; the chosen (C, iteration)
    // and its pooled validation F1 are in the file, the final model chose its own iterate.
    let rotated = models(&job_outputs(dir, &v, "rotated", "models")[""]);
    for (key, (m, _)) in &rotated {
        assert_eq!(m.selection, Selection::Rotated, "{key}");
        for op in &m.operating_points {
            assert!(op.hyper.contains_key("iteration"), "{key}: {:?}", op.hyper);
            let c = m
                .candidates
                .iter()
                .find(|c| c.hyper["c"] == op.hyper["c"])
                .unwrap();
            let b = c.iterates.as_ref().unwrap();
            assert!(op.hyper["iteration"] < f64::from(b.scored));
            assert_eq!(c.selected_f1(op.rule), op.validation.f1);
        }
    }
    assert!(rotated.keys().any(|k| k.ends_with("final.json")));

    // The report: the form each S-SVM stage ran and the chosen iterates beside the
    // converged optimum.
    let report = &job_outputs(dir, &v, "report", "report")[""];
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    let section = md
        .split("## S-SVM: selected iterate and converged optimum")
        .nth(1)
        .expect("the iterate section")
        .split("\n## ")
        .next()
        .unwrap();
    for stage in ["paper", "rotated"] {
        assert!(section.contains(&format!("| {stage} | ")), "{section}");
    }
    assert!(md.contains("one slack per training scene as in the paper's eq. 6"));
    assert!(md.contains("the model is the iterate best on validation F1"));
}
