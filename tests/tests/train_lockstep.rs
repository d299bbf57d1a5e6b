//! The cutting-plane SVM baselines' C paths of one affordance's folds and rotations trained
//! in lockstep (`lockstep = true`, issue 16, item 4) through the train stage: the
//! different-cost and the tuned SVM under `svm_solver`, with the final model, in memory and
//! with every example matrix on disk (a 64 MiB budget, the least `--memory-mb` takes), write
//! the same bytes, and the bytes the same stages write trained path by path (the default);
//! the stage records the lockstep's seconds. (That a path trained in lockstep is the bits it
//! trains to alone is the unit tests' `paths_in_lockstep_are_the_paths_alone` and
//! `a_fit_from_lockstep_paths_is_the_fit_that_trains_them`.)
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use common::{affmap, text, tree};

/// The trained stages, after `common::LEARNING_UPSTREAM`.
const STAGES: &str = r#"
[stages.cost]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "different_cost", c_grid = [0.01, 0.1], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, lockstep = true, affordances = ["sitting_working", "standing_working"] }

[stages.tuned]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "linear_svm_tuned", c_grid = [0.1, 1.0], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, lockstep = true, affordances = ["sitting_working"] }
"#;

fn run(dir: &Path, store: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["run", "p.toml", "--json", "-q", "--store", store];
    args.extend_from_slice(extra);
    let out = affmap(dir, &args);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn cutting_plane_paths_in_lockstep_write_the_same_models_in_and_out_of_core() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_learning_rooms(dir);
    std::fs::write(
        dir.join("p.toml"),
        format!("{}{STAGES}", common::LEARNING_UPSTREAM),
    )
    .unwrap();
    let in_memory = run(dir, "one", &[]);
    let on_disk = run(dir, "two", &["--memory-mb", "64"]);
    let by_path = run(
        dir,
        "three",
        &[
            "-P",
            "stages.cost.params.lockstep=false",
            "-P",
            "stages.tuned.params.lockstep=false",
        ],
    );
    // A model file without its params (which name `lockstep`).
    let without_params = |t: &std::collections::BTreeMap<String, Vec<u8>>| {
        t.iter()
            .map(|(k, v)| {
                let mut j: serde_json::Value = serde_json::from_slice(v).unwrap();
                if let Some(m) = j.as_object_mut() {
                    m.remove("params");
                }
                (k.clone(), j)
            })
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let timings = |d: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(d.join("timings.json")).unwrap()).unwrap()
    };
    for stage in ["cost", "tuned"] {
        let a = common::job_outputs(dir, &in_memory, stage, "models")[""].clone();
        let b = common::job_outputs(dir, &on_disk, stage, "models")[""].clone();
        let (ta, tb) = (tree(&a), tree(&b));
        assert!(ta.keys().any(|k| k.ends_with("final.json")), "{stage}");
        assert_eq!(ta, tb, "{stage}: in memory and on disk differ");
        let c = common::job_outputs(dir, &by_path, stage, "models")[""].clone();
        assert_eq!(
            without_params(&ta),
            without_params(&tree(&c)),
            "{stage}: in lockstep and path by path differ"
        );
        assert!(
            timings(&c)["examples"]
                .as_object()
                .unwrap()
                .values()
                .all(|h| h.get("lockstep_s").is_none()),
            "{stage}: path by path trains nothing ahead"
        );
        for (t, spilled) in [(timings(&a), false), (timings(&b), true)] {
            let examples = t["examples"].as_object().unwrap();
            assert!(!examples.is_empty(), "{t}");
            for (aff, held) in examples {
                // The paths of the folds (and the final model's rotations) trained ahead.
                assert!(
                    held["lockstep_s"].as_f64().unwrap() > 0.0,
                    "{stage} {aff}: {t}"
                );
                assert_eq!(
                    held["disk_bytes"].as_u64().unwrap() > 0,
                    spilled,
                    "{stage} {aff}: {t}"
                );
            }
        }
        // Every model's fits ran to the certified gap, not to a cap.
        for (k, v) in &ta {
            if k.ends_with("final.json") || k.contains("fold-") {
                let m: serde_json::Value = serde_json::from_slice(v).unwrap();
                assert_eq!(m["converged"], serde_json::json!(true), "{stage} {k}");
            }
        }
    }
}
