//! A train stage cut into one task per affordance (`[tasks] split_parts = true`): the parts
//! and their gather in `affmap plan --tasks`, run one by one through `run-task`, give the
//! same bytes as a single `affmap run` of the same file and as the uncut stage; the Slurm
//! script submits each part and the gather after them.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::{affmap, run_json, text, tree};

/// The small learning pipeline (`common::LEARNING_UPSTREAM`, named "parts") with `[tasks]
/// split_parts = SPLIT` and its trained stages and evaluate.
fn pipeline(split: &str) -> String {
    format!(
        "{}\n[tasks]\nsplit_parts = {split}\n{TRAINED}",
        common::LEARNING_UPSTREAM.replacen("name = \"learning\"", "name = \"parts\"", 1)
    )
}

/// The trained stages and evaluate.
const TRAINED: &str = r#"
[stages.ssvm]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "ssvm_f1", c_grid = [0.1], rotations = 2, epsilon = 0.05 }

[stages.gaussian]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "gaussian", selection = "holdout", affordances = ["sitting_working", "sitting_relaxing"] }

[stages.evaluate]
kind = "evaluate"
inputs = { features = "features.features", split = "split.split", models = ["ssvm.models", "gaussian.models"] }
"#;

/// "stage.slot" → output directory, for dataset-wide stages.
fn outputs(dir: &Path, v: &serde_json::Value) -> BTreeMap<String, PathBuf> {
    let mut out = BTreeMap::new();
    for s in v["stages"].as_array().unwrap() {
        let jobs = s["jobs"].as_array().unwrap();
        if jobs.len() == 1 && jobs[0]["scene"].is_null() {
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

#[test]
fn train_parts_run_as_tasks_give_the_bytes_of_one_run_and_of_the_uncut_stage() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_learning_rooms(dir);
    std::fs::write(dir.join("cut.toml"), pipeline("true")).unwrap();
    std::fs::write(dir.join("whole.toml"), pipeline("false")).unwrap();

    // The plan: a task per part, named stage@affordance, and a gather task after them.
    let out = affmap(
        dir,
        &[
            "plan", "cut.toml", "--tasks", "--format", "json", "--store", "tasks",
        ],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let tasks = plan["tasks"].as_array().unwrap();
    let names: Vec<&str> = tasks.iter().map(|t| t["stage"].as_str().unwrap()).collect();
    let index = |n: &str| names.iter().position(|x| *x == n).unwrap();
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let part = &tasks[index(&format!("ssvm@{a}"))];
        assert_eq!(part["kind"], "train");
        // A part reads what the stage reads: every features batch and the split.
        let mut want: Vec<usize> = tasks
            .iter()
            .enumerate()
            .filter(|(_, t)| t["stage"] == "features" || t["stage"] == "split")
            .map(|(i, _)| i)
            .collect();
        want.sort_unstable();
        assert_eq!(part["deps"], serde_json::json!(want), "{part}");
    }
    // The Gaussian stage names two affordances: two parts, in its order.
    assert!(names.contains(&"gaussian@sitting_working"));
    assert!(names.contains(&"gaussian@sitting_relaxing"));
    assert!(!names.contains(&"gaussian@standing_working"));
    let gather = &tasks[index("ssvm")];
    let want: Vec<usize> = [
        "ssvm@sitting_relaxing",
        "ssvm@sitting_working",
        "ssvm@standing_working",
    ]
    .iter()
    .map(|n| index(n))
    .collect();
    assert_eq!(gather["deps"], serde_json::json!(want), "{gather}");
    assert!(index("ssvm") > want.into_iter().max().unwrap());
    assert!(index("evaluate") > index("ssvm") && index("evaluate") > index("gaussian"));

    // Started as one of several ranks by an MPI launcher: a task whose stage does not share
    // its work over ranks runs on rank 0 alone (rank 1 leaves at once, building nothing).
    let as_rank = |task: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_affmap-e2e"))
            .args(["run-task", "cut.toml", "--store", "tasks"])
            .args(task)
            .current_dir(dir)
            .env("OMPI_COMM_WORLD_RANK", "1")
            .env("OMPI_COMM_WORLD_SIZE", "3")
            .output()
            .unwrap()
    };
    let out = as_rank(&["--index", "0"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("rank 1 of 3: this task runs on rank 0 alone"),
        "{}",
        text(&out.stderr)
    );
    // The S-SVM's task shares its work over ranks: without MPI built in, the launch is refused
    // with what to do.
    #[cfg(not(feature = "mpi"))]
    {
        let out = as_rank(&["--stage", "ssvm@sitting_relaxing"]);
        assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
        assert!(
            text(&out.stderr).contains("built without MPI: build it with `cargo build --release --features affmap-stages/mpi`"),
            "{}",
            text(&out.stderr)
        );
    }
    // One by one through run-task, in plan order.
    for (i, name) in names.iter().enumerate() {
        let out = affmap(
            dir,
            &[
                "run-task",
                "cut.toml",
                "--index",
                &i.to_string(),
                "--store",
                "tasks",
                "-q",
            ],
        );
        assert_eq!(
            out.status.code(),
            Some(0),
            "task {i} ({name}): {}",
            text(&out.stderr)
        );
    }
    let tasks_run = run_json(dir, "cut.toml", "tasks");
    assert!(
        common::ran(&tasks_run).is_empty() && tasks_run["counts"]["hit"].as_u64() > Some(0),
        "the tasks left work: {}",
        tasks_run["counts"]
    );
    let one = run_json(dir, "cut.toml", "one");
    let whole = run_json(dir, "whole.toml", "whole");
    // The uncut file has no part stages.
    assert!(
        whole["stages"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| !s["name"].as_str().unwrap().contains('@'))
    );
    let (t, o, w) = (
        outputs(dir, &tasks_run),
        outputs(dir, &one),
        outputs(dir, &whole),
    );
    for slot in ["ssvm.models", "gaussian.models", "evaluate.evaluation"] {
        let (a, b, c) = (tree(&t[slot]), tree(&o[slot]), tree(&w[slot]));
        assert!(!a.is_empty(), "{slot} is empty");
        assert_eq!(
            a.keys().collect::<Vec<_>>(),
            c.keys().collect::<Vec<_>>(),
            "{slot}: files differ"
        );
        for (k, v) in &a {
            assert!(v == &b[k], "{slot}/{k}: tasks and one run differ");
            assert!(v == &c[k], "{slot}/{k}: cut and uncut stages differ");
        }
    }
    // Three parts' models, each affordance's folds and final model.
    let models = tree(&t["ssvm.models"]);
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        for f in ["fold-0", "fold-1", "final"] {
            assert!(models.contains_key(&format!("{a}/{f}.json")), "{a} {f}");
        }
    }
    // The gather's timings hold every part's models.
    let timings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(t["ssvm.models"].join("timings.json")).unwrap())
            .unwrap();
    assert_eq!(timings["models"].as_object().unwrap().len(), 9, "{timings}");

    // --force on the stage reruns its parts and the gather, nothing upstream.
    let out = affmap(
        dir,
        &[
            "run", "cut.toml", "--json", "-q", "--store", "one", "--force", "ssvm",
        ],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        common::ran(&v),
        [
            "ssvm",
            "ssvm@sitting_relaxing",
            "ssvm@sitting_working",
            "ssvm@standing_working"
        ]
    );

    // The Slurm script submits each part after its inputs and the gather after the parts.
    let out = affmap(
        dir,
        &[
            "export",
            "slurm",
            "cut.toml",
            "--store",
            "tasks",
            "-o",
            "submit.sh",
        ],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let script = std::fs::read_to_string(dir.join("submit.sh")).unwrap();
    let line = |name: &str| {
        script
            .lines()
            .find(|l| l.contains(&format!("=$(submit parts.{name} ")))
            .unwrap_or_else(|| panic!("no submit line for {name}:\n{script}"))
            .to_owned()
    };
    assert!(line("ssvm@sitting_working").contains("${jid_split}"));
    let g = line("ssvm");
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        assert!(g.contains(&format!("${{jid_ssvm_at_{a}}}")), "{g}");
    }

    // With `[tasks] ranks`, each S-SVM part is one MPI job of that many processes; the
    // Gaussian model's parts and the gathers stay one process each.
    std::fs::write(dir.join("mpi.toml"), pipeline("true\nranks = 3\nnodes = 1")).unwrap();
    let out = affmap(
        dir,
        &[
            "export", "slurm", "mpi.toml", "--store", "tasks", "-o", "mpi.sh",
        ],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let script = std::fs::read_to_string(dir.join("mpi.sh")).unwrap();
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let want = format!("=$(submit_mpi parts.ssvm@{a} ssvm@{a} ");
        let line = script.lines().find(|l| l.contains(&want));
        assert!(
            line.is_some_and(|l| l.contains("${jid_split}") && l.ends_with("\" 3 1)")),
            "no {want}… 3 1):\n{script}"
        );
    }
    assert!(
        script.contains("=$(submit parts.gaussian@sitting_working ")
            && script.contains("=$(submit parts.ssvm ")
            && script.contains("--ntasks=\"$4\"")
            && script.contains("exec $MPIRUN $(task_cmd"),
        "{script}"
    );
    let check = std::process::Command::new("bash")
        .args(["-n", "mpi.sh"])
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(check.status.success(), "{}", text(&check.stderr));
    // Ranks need at least one rank per node.
    std::fs::write(dir.join("bad.toml"), pipeline("true\nranks = 2\nnodes = 3")).unwrap();
    let out = affmap(dir, &["plan", "bad.toml", "--store", "tasks"]);
    assert_ne!(out.status.code(), Some(0));
    assert!(
        text(&out.stderr).contains("tasks.nodes must be between 1 and tasks.ranks (2), got 3"),
        "{}",
        text(&out.stderr)
    );
}
