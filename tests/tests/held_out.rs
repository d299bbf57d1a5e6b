//! Scores across sources: a split that holds a named dataset source out of the folds as a test
//! set (`test_sources`), the final models scored on it by `evaluate`, and its Table 3 in the
//! report. Two sources of generated rooms stand in for "synthetic" and "real": eight rooms the
//! folds use and three from another seed held out.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{affmap, job_outputs, run_json, text};
use stages::core::formats::split::SplitFile;
use stages::learn::evaluation::Evaluation;

/// The two sources of generated rooms, "other" held out.
const SOURCES: &str = r#"[dataset.scenes.synthetic]
glob = "syn/scans/*.mcap"
labels = { files = ["syn/labels.parquet"] }

[dataset.scenes.other]
glob = "oth/scans/*.mcap"
labels = { files = ["oth/labels.parquet"] }
"#;

/// The learning tests' upstream over [`SOURCES`], then two train stages, evaluate and report.
fn pipeline() -> String {
    common::learning_upstream("held_out", SOURCES, ", test_sources = [\"other\"]") + STAGES
}

const STAGES: &str = r#"
[stages.gaussian]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "gaussian", rotations = 2 }

[stages.svm]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "linear_svm_tuned", c_grid = [0.1], svm_max_epochs = 200, selection = "holdout" }

[stages.evaluate]
kind = "evaluate"
inputs = { features = "features.features", split = "split.split", models = ["gaussian.models", "svm.models"] }

[stages.report]
kind = "report"
inputs = { evaluation = "evaluate.evaluation", split = "split.split", grid = "voxels.grid" }
"#;

/// Every final model's file under a train stage's models directory, by relative path.
fn finals(models: &Path) -> BTreeMap<String, Vec<u8>> {
    common::tree(models)
        .into_iter()
        .filter(|(k, _)| k.ends_with("final.json"))
        .collect()
}

#[test]
fn a_held_out_source_is_scored_by_the_final_models_and_never_trained_on() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_rooms(dir, "syn", 8, 3);
    common::synth_rooms(dir, "oth", 3, 11);
    std::fs::write(dir.join("held_out.toml"), pipeline()).unwrap();
    let v = run_json(dir, "held_out.toml", ".affmap");

    let split_dir = &job_outputs(dir, &v, "split", "split")[""];
    let split = SplitFile::read(split_dir).unwrap();
    // The held-out source: its three scenes, none in any fold.
    assert_eq!(split.held_out.len(), 1);
    let h = &split.held_out[0];
    assert_eq!(h.source, "other");
    assert_eq!(
        h.scenes,
        ["other.room_000", "other.room_001", "other.room_002"]
    );
    let in_folds = split.fold_scenes();
    assert_eq!(in_folds.len(), 8, "{in_folds:?}");
    assert!(in_folds.iter().all(|s| s.starts_with("synthetic.")));
    // Its Table 1 counts its own scenes; the folds' Table 1 only theirs.
    for (i, a) in h.imbalance.iter().enumerate() {
        let name = a.affordance.name();
        let own: u64 = h.scenes.iter().map(|s| split.scenes[s][name][1]).sum();
        assert_eq!(a.positives, own, "{name}");
        let folds: u64 = in_folds.iter().map(|s| split.scenes[s][name][1]).sum();
        assert_eq!(split.imbalance[i].positives, folds, "{name}");
    }
    // assignment.parquet: the held-out scenes with no fold.
    let mut args: Vec<&std::ffi::OsStr> = vec!["assignment".as_ref(), split_dir.as_os_str()];
    args.extend(h.scenes.iter().map(|s| std::ffi::OsStr::new(s.as_str())));
    common::python_run("held_out.py", &args);

    // The final models trained on the folds' scenes only: as many examples as their poses.
    let ev_dir = &job_outputs(dir, &v, "evaluate", "evaluation")[""];
    let ev = Evaluation::read(ev_dir).unwrap();
    assert_eq!(ev.held_out.len(), 1);
    let he = &ev.held_out[0];
    assert_eq!(he.source, "other");
    assert_eq!(he.scenes, h.scenes);
    // Every train stage × affordance, scored on the source's poses and positives.
    assert_eq!(he.results.len(), 2 * ev.affordances.len());
    assert_eq!(he.summary.len(), he.results.len());
    for f in &he.results {
        let name = f.affordance.name();
        let poses: u64 = h.scenes.iter().map(|s| split.scenes[s][name][0]).sum();
        let positives: u64 = h.scenes.iter().map(|s| split.scenes[s][name][1]).sum();
        assert_eq!(f.test_scenes, h.scenes);
        assert_eq!(f.test_poses, poses, "{} {name}", f.name);
        assert_eq!(f.test_positives, positives, "{} {name}", f.name);
        assert_eq!(f.test.tp + f.test.fn_, positives, "{} {name}", f.name);
        assert_eq!(f.points.len(), 2);
        for p in &f.points {
            // Per-room counts add up to the pooled ones, over the source's rooms.
            assert_eq!(p.scenes.len(), 3);
            let tp: u64 = p.scenes.iter().map(|c| c.tp).sum();
            let fn_: u64 = p.scenes.iter().map(|c| c.fn_).sum();
            assert_eq!((tp, fn_), (p.test.tp, p.test.fn_));
        }
        let models = &job_outputs(dir, &v, &f.name, "models")[""];
        let m = stages::learn::model::Model::read(&models.join(name).join("final.json")).unwrap();
        assert!(m.final_model);
        // A degenerate final model is flagged, in its file and in its result.
        assert_eq!(f.flags, m.flags);
        let zero = m.operating_points.iter().any(|op| {
            matches!(&op.scorer, stages::learn::methods::Scorer::Linear { raw, .. }
                if raw.v.iter().all(|w| *w == 0.0))
        });
        assert_eq!(
            zero,
            m.flags.iter().any(|x| x.contains("every weight is 0")),
            "{:?}",
            m.flags
        );
        let train_poses: u64 = in_folds.iter().map(|s| split.scenes[s][name][0]).sum();
        assert_eq!(
            m.train_examples[0] + m.train_examples[1],
            train_poses,
            "{} {name}",
            f.name
        );
    }
    // held_out.parquet: a row per model and operating point, its F1 the evaluation's.
    common::python_run("held_out.py", &["table".as_ref(), ev_dir.as_os_str()]);

    // The report: the held-out Table 3 with its headline line.
    let rep = &job_outputs(dir, &v, "report", "report")[""];
    let md = std::fs::read_to_string(rep.join("report.md")).unwrap();
    assert!(
        md.contains("Held-out sources: scores across sources"),
        "{md}"
    );
    assert!(
        md.contains("**Trained on synthetic, tested on other** (3 room(s); positives: "),
        "{md}"
    );
    assert!(
        md.contains("| affordance | best on other | F1 [95 % CI] | its k-fold F1 (synthetic) |"),
        "{md}"
    );
    assert!(md.contains("Table 3 on other: other.room_000, other.room_001, other.room_002"));
    assert!(
        md.contains("(held-out other)"),
        "Table 1 rows of the source: {md}"
    );
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("results.json")).unwrap()).unwrap();
    assert_eq!(results["held_out"][0]["source"], "other");

    // No leak: editing the held-out source's labels reruns the split and what follows, but the
    // final models come out byte-identical: nothing of the source entered them.
    let before: BTreeMap<String, BTreeMap<String, Vec<u8>>> = ["gaussian", "svm"]
        .iter()
        .map(|s| {
            let d = &job_outputs(dir, &v, s, "models")[""];
            (s.to_string(), finals(d))
        })
        .collect();
    let labels = dir.join("oth/labels.parquet");
    common::python_run(
        "held_out.py",
        &["drop-first-row".as_ref(), labels.as_os_str()],
    );
    let v2 = run_json(dir, "held_out.toml", ".affmap");
    assert_eq!(
        common::stage_json(&v2, "split")["jobs"][0]["cache"],
        "ran",
        "{v2}"
    );
    for s in ["gaussian", "svm"] {
        let d = &job_outputs(dir, &v2, s, "models")[""];
        assert_eq!(finals(d), before[s], "{s}'s final models changed");
    }
    let ev2 = Evaluation::read(&job_outputs(dir, &v2, "evaluate", "evaluation")[""]).unwrap();
    assert_eq!(ev2.folds, ev.folds, "the folds' results changed");
    assert_ne!(
        ev2.held_out, ev.held_out,
        "the source's scores did not follow its labels"
    );
}

#[test]
fn test_sources_that_cannot_be_held_out_say_why() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_rooms(dir, "syn", 8, 3);
    common::synth_rooms(dir, "oth", 1, 11);
    let cases: [(&str, &str, &[&str]); 3] = [
        (
            "test_sources = [\"othr\"]",
            "",
            &["\"othr\" is not a labelled dataset source", "other"],
        ),
        (
            "test_sources = [\"synthetic\", \"other\"]",
            "",
            &["holds out every labelled source"],
        ),
        (
            "test_sources = [\"other\"]",
            "final_model = false, ",
            &["made no final model", "final_model = true"],
        ),
    ];
    for (split_param, train_param, says) in cases {
        let cfg = pipeline()
            .replace("test_sources = [\"other\"]", split_param)
            .replace(
                "params = { method = \"gaussian\", ",
                &format!("params = {{ {train_param}method = \"gaussian\", "),
            );
        std::fs::write(dir.join("bad.toml"), cfg).unwrap();
        let out = affmap(dir, &["run", "bad.toml", "-q"]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{split_param}: {err}");
        for s in says {
            assert!(err.contains(s), "{split_param}: {s:?} not in {err}");
        }
    }
    // One unnamed source: there is nothing to name.
    let cfg = pipeline()
        .replace(
            "[dataset.scenes.synthetic]\nglob = \"syn/scans/*.mcap\"\nlabels = { files = [\"syn/labels.parquet\"] }\n\n[dataset.scenes.other]\nglob = \"oth/scans/*.mcap\"\nlabels = { files = [\"oth/labels.parquet\"] }",
            "[dataset]\nscenes = { glob = \"syn/scans/*.mcap\" }\nlabels = { files = [\"syn/labels.parquet\"] }",
        );
    assert!(cfg.contains("[dataset]\n"));
    std::fs::write(dir.join("bad.toml"), cfg).unwrap();
    let out = affmap(dir, &["run", "bad.toml", "-q"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("one unnamed source"), "{err}");
    assert!(err.contains("[dataset.scenes.<name>]"), "{err}");
}
