//! The cutting-plane trainings shared over ranks (issue 20) write the bytes one process writes:
//! the S-SVM's train stage, the different-cost SVM's under `svm_solver` (its paths in lockstep),
//! the tuned SVM's (path by path), and the Z-SVM's, random under-sampling's and focused
//! re-sampling's under `svm_solver` (candidates drawn from every rank's rows), each run by 1, 2
//! and 3 ranks — threads of this process,
//! each holding only its share of the scenes — against `affmap run`'s models; and, built with
//! the `mpi` feature, the stages' tasks run by `run-task` under `mpirun` with 1, 2 and 3
//! processes.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use common::{run_json, tree};
use pipeline::stage::{Input, Stage, StageCtx};

/// The small learning pipeline up to its split (`common::LEARNING_UPSTREAM`).
const UPSTREAM: &str = common::LEARNING_UPSTREAM;

/// The trained stages: two C values, rotated selection, the final model, one affordance.
const TRAINED: &str = r#"
[stages.ssvm]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "ssvm_f1", c_grid = [0.1, 1.0], rotations = 2, epsilon = 0.05, affordances = ["sitting_working"] }

[stages.cost]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "different_cost", c_grid = [0.01, 0.1], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, lockstep = true, affordances = ["sitting_working"] }

[stages.svm]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "linear_svm_tuned", c_grid = [0.1, 1.0], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, affordances = ["sitting_working"] }

[stages.zsvm]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "z_svm", c_grid = [0.1, 1.0], z_grid = [1.0, 2.0], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, affordances = ["sitting_working"] }

[stages.under]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "random_undersampling", c_grid = [0.1], ratio_grid = [1.0, 5.0], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, affordances = ["sitting_working"] }

[stages.focused]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "focused_resampling", c_grid = [0.1, 1.0], ratio_grid = [1.0, 5.0], rotations = 2, svm_solver = { cutting_plane_gap = 0.01 }, affordances = ["sitting_working"] }
"#;

/// The stages that share their trainings over ranks.
const STAGES: [&str; 6] = ["ssvm", "cost", "svm", "zsvm", "under", "focused"];

/// The rooms, `affmap run` of the whole pipeline into store `one`, and its report.
fn one_process(dir: &Path) -> serde_json::Value {
    common::synth_learning_rooms(dir);
    std::fs::write(dir.join("up.toml"), UPSTREAM).unwrap();
    std::fs::write(dir.join("p.toml"), format!("{UPSTREAM}{TRAINED}")).unwrap();
    run_json(dir, "p.toml", "one")
}

fn same_trees(a: &BTreeMap<String, Vec<u8>>, b: &BTreeMap<String, Vec<u8>>, what: &str) {
    assert!(!a.is_empty(), "{what}: no files");
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "{what}: the files differ"
    );
    for (k, v) in a {
        assert!(v == &b[k], "{what}: {k} differs");
    }
}

#[test]
fn ranks_holding_shares_of_the_scenes_write_the_one_process_models() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    let one = one_process(dir);
    let features = common::job_outputs(dir, &one, "features", "features");
    let split = common::job_outputs(dir, &one, "split", "split")[""].clone();
    for stage in STAGES {
        let models = common::job_outputs(dir, &one, stage, "models")[""].clone();
        let want = tree(&models);
        // The stage as the engine configured it: its params are in every model file.
        let model: serde_json::Value = serde_json::from_slice(
            &std::fs::read(models.join("sitting_working").join("fold-0.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(model["converged"], true, "{stage}");
        let train = stages::train::Train::from_params(
            serde_json::from_value(model["params"].clone()).unwrap(),
        )
        .unwrap();
        assert!(
            Stage::ranks(&train),
            "{stage}'s train stage runs across ranks"
        );
        let inputs = BTreeMap::from([
            ("features", Input::PerScene(features.clone())),
            ("split", Input::Path(split.clone())),
        ]);
        for ranks in [1, 2, 3] {
            let members = pipeline::ranks::Group::members(ranks);
            let outs: Vec<_> = (0..ranks)
                .map(|r| dir.join(format!("{stage}-ranks-{ranks}-{r}")))
                .collect();
            std::thread::scope(|sc| {
                let handles: Vec<_> = members
                    .into_iter()
                    .zip(&outs)
                    .map(|(member, out)| {
                        let (train, inputs) = (&train, inputs.clone());
                        sc.spawn(move || {
                            let mut ctx = StageCtx::standalone(
                                stage,
                                None,
                                inputs,
                                Stage::outputs(train),
                                out.clone(),
                            )
                            .with_comm(Arc::new(member));
                            Stage::run(train, &mut ctx).map(|_| ())
                        })
                    })
                    .collect();
                for h in handles {
                    h.join().unwrap().unwrap();
                }
            });
            // Every rank ends with the model (rank 0's is the one the engine publishes).
            let mut selection = 0;
            for (r, out) in outs.iter().enumerate() {
                let what = format!("{stage}, {ranks} ranks, rank {r}");
                same_trees(&tree(&out.join("models")), &want, &what);
                if ranks > 1 {
                    selection += sent_bytes_add_up(&out.join("models"), &what);
                }
            }
            assert!(ranks == 1 || selection > 0, "{stage}, {ranks} ranks");
        }
    }
    // The dual coordinate descent baselines stay on one process.
    for method in [
        "different_cost",
        "linear_svm_tuned",
        "z_svm",
        "random_undersampling",
        "focused_resampling",
    ] {
        let dcd = stages::train::Train::from_params(
            serde_json::from_value(serde_json::json!({ "method": method })).unwrap(),
        )
        .unwrap();
        assert!(!Stage::ranks(&dcd), "{method}");
    }
}

/// What a rank records of the bytes it sent (`timings.json`): every model's fit (of which its
/// selection, gathering the candidates' validation scores, is a part) and the lockstep
/// trainings add up to the affordance's total. Returns what it sent selecting (0 for a rank
/// that holds no validation rows).
fn sent_bytes_add_up(models: &Path, what: &str) -> u64 {
    let t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(models.join("timings.json")).unwrap()).unwrap();
    let ranks = &t["examples"]["sitting_working"]["ranks"];
    let total = ranks["sent_bytes"].as_u64().unwrap();
    // (What the rounds a widened grid replaced sent is counted apart.)
    let mut parts = ranks["lockstep_sent_bytes"].as_u64().unwrap()
        + ranks["widened_rounds_sent_bytes"].as_u64().unwrap();
    let fits = t["models"].as_object().unwrap();
    assert!(!fits.is_empty(), "{what}: no models timed");
    let mut selecting = 0;
    for (k, m) in fits {
        let (fit, selection) = (
            m["sent_bytes"]["fit"].as_u64().unwrap(),
            m["sent_bytes"]["selection"].as_u64().unwrap(),
        );
        assert!(
            0 < fit && selection < fit,
            "{what}, {k}: {selection} of {fit}"
        );
        parts += fit;
        selecting += selection;
    }
    assert_eq!(parts, total, "{what}: {ranks}");
    selecting
}

/// The stage's task under `mpirun -n 1, 2, 3` (`run-task`, the upstream artefacts built by one
/// process first) publishes the one-process models.
#[cfg(feature = "mpi")]
#[test]
fn under_mpirun_the_train_task_publishes_the_one_process_models() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    let one = one_process(dir);
    for ranks in [1, 2, 3] {
        let store = format!("mpi-{ranks}");
        run_json(dir, "up.toml", &store);
        let n = ranks.to_string();
        for stage in STAGES {
            let out = std::process::Command::new("mpirun")
                .args([
                    "--allow-run-as-root",
                    "--oversubscribe",
                    "-n",
                    &n,
                    env!("CARGO_BIN_EXE_affmap-e2e"),
                    "run-task",
                    "p.toml",
                    "--stage",
                    stage,
                    "--store",
                    &store,
                ])
                .current_dir(dir)
                .env_remove("RUST_LOG")
                .output()
                .unwrap();
            assert_eq!(
                out.status.code(),
                Some(0),
                "{stage}, {ranks} ranks: {}",
                common::text(&out.stderr)
            );
        }
        let got = run_json(dir, "p.toml", &store);
        assert!(
            common::ran(&got).is_empty(),
            "{ranks} ranks left work: {:?}",
            common::ran(&got)
        );
        for stage in STAGES {
            same_trees(
                &tree(&common::job_outputs(dir, &got, stage, "models")[""]),
                &tree(&common::job_outputs(dir, &one, stage, "models")[""]),
                &format!("{stage}, mpirun -n {ranks}"),
            );
        }
    }
}
