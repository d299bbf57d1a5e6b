//! The demo pipeline on a real single-node Slurm cluster (Debian's slurmctld, slurmd and
//! munge, installed and started by `scripts/slurm-up.sh`, which needs root), through the
//! script `affmap export slurm` writes, into the S3-compatible store of `scripts/s3-up.sh`.
#![allow(missing_docs, clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::{affmap, jobs, run_s3, s3_url, store_outputs_except_timings, text};

const AFFMAP: &str = env!("CARGO_BIN_EXE_affmap-e2e");

fn slurm_up() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/slurm-up.sh");
    let out = Command::new("bash").arg(&script).output().unwrap();
    assert!(
        out.status.success(),
        "scripts/slurm-up.sh could not start Slurm (it needs root and apt-get): {}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
}

/// Submit the exported script; the job ids it printed (one per stage).
fn submit(dir: &Path) -> Vec<String> {
    // mpirun refuses root unless told (the MPI jobs, built with the `mpi` feature).
    let out = run_s3(
        "bash",
        dir,
        &["submit.sh"],
        &[
            ("OMPI_ALLOW_RUN_AS_ROOT", "1"),
            ("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1"),
        ],
    );
    assert!(out.status.success(), "submit.sh: {}", text(&out.stderr));
    let ids: Vec<String> = text(&out.stderr)
        .lines()
        .filter_map(|l| l.rsplit_once(": job "))
        .map(|(_, id)| id.trim().to_owned())
        .collect();
    assert!(!ids.is_empty(), "{}", text(&out.stderr));
    ids
}

/// Wait until every job (array elements included) has left the queue; their final states.
fn wait(ids: &[String], limit: Duration) -> Vec<String> {
    let t0 = Instant::now();
    loop {
        let q = Command::new("squeue")
            .args(["-h", "-o", "%i %T", "-j", &ids.join(",")])
            .output()
            .unwrap();
        let pending = text(&q.stdout);
        if pending.trim().is_empty() {
            break;
        }
        assert!(
            t0.elapsed() < limit,
            "Slurm jobs still queued after {limit:?}:\n{pending}"
        );
        std::thread::sleep(Duration::from_secs(2));
    }
    let mut states = Vec::new();
    for id in ids {
        let out = Command::new("scontrol")
            .args(["show", "job", id])
            .output()
            .unwrap();
        for line in text(&out.stdout).lines() {
            if let Some(rest) = line.trim().strip_prefix("JobState=") {
                states.push(format!(
                    "{id}: {}",
                    rest.split_whitespace().next().unwrap_or("")
                ));
            }
        }
    }
    states
}

/// The demo with every learning grid cut to its first (smallest) C, and the S-SVM to ε = 0.05:
/// every stage, task and artefact kind is still there, but the test runs the demo's learning
/// twice (on the cluster and in one process), and the full grids made it most of the suite's
/// time; the boosted trees get 10 trees instead of 100. (The smallest C is also the cheapest
/// for every solver: the SVMs' coordinate descent
/// slows with C, and the S-SVM's zero plane settles C = 0.1 at once.) Selection on the split's
/// validation rooms (`holdout`), not rotated: one fit per candidate instead of one per rotation
/// plus a refit (rotated selection is tested in learn_e2e and the learning unit tests).
fn lighter_learning(demo: &str) -> String {
    let mut out = String::new();
    for line in demo.lines() {
        let mut l = line.to_owned();
        if let Some(start) = l.find("c_grid = [") {
            let open = start + "c_grid = [".len();
            let close = open + l[open..].find(']').expect("a c_grid list ends on its line");
            let first = l[open..close]
                .split(',')
                .next()
                .unwrap_or("")
                .trim()
                .to_owned();
            l.replace_range(open..close, &first);
        }
        let mut l = l.replace("epsilon = 0.01", "epsilon = 0.05").replace(
            "\"gradient_boosting\",",
            "\"gradient_boosting\", gbt = { trees = 10 },",
        );
        // (A stage that already selects on holdout, the demo's `ssvm_paper`, keeps its line.)
        if !l.contains("selection = \"holdout\"") {
            l = l.replace(
                "params = { method = ",
                "params = { selection = \"holdout\", method = ",
            );
        }
        out.push_str(&l);
        out.push('\n');
    }
    assert!(
        out != demo
            && out.contains("c_grid = [0.1]")
            && out.contains("c_grid = [0.01]")
            && out
                .lines()
                .filter(|l| l.starts_with("params = { ") && l.contains("selection = \"holdout\""))
                .count()
                == 12
            && out.contains("gbt = { trees = 10 }"),
        "{out}"
    );
    out
}

#[test]
fn the_demo_as_slurm_job_arrays_into_s3_equals_a_single_process_run() {
    slurm_up();
    let ws = common::Workspace::new();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let demo = lighter_learning(&std::fs::read_to_string(repo.join("configs/demo.toml")).unwrap());
    // The office recordings, from where the copy lives.
    let shared = std::fs::canonicalize(repo.join("../shared/external")).unwrap();
    let demo = demo.replace("../../shared/external", &shared.display().to_string());
    // The office's object boxes, from the repository.
    let boxes = std::fs::canonicalize(repo.join("data/labels/office")).unwrap();
    let demo = demo.replace("../data/labels/office", &boxes.display().to_string());
    // Built with MPI, each cutting-plane training task (the S-SVM stages', and the
    // different-cost SVM's, which the demo trains under `svm_solver`) runs as one MPI job of
    // two processes, each holding half the scenes (and must still give the single process's
    // bytes).
    #[cfg(feature = "mpi")]
    let demo = if demo.contains("\n[tasks]\n") {
        demo.replacen("\n[tasks]\n", "\n[tasks]\nranks = 2\n", 1)
    } else {
        format!("{demo}\n[tasks]\nranks = 2\n")
    };
    ws.write("configs/demo.toml", &demo);
    let url = s3_url("slurm-demo");

    let out = run_s3(
        AFFMAP,
        ws.path(),
        &[
            "export",
            "slurm",
            "configs/demo.toml",
            "--store",
            &url,
            "-o",
            "submit.sh",
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    #[cfg(feature = "mpi")]
    {
        let script = std::fs::read_to_string(ws.path().join("submit.sh")).unwrap();
        let mpi_jobs = script
            .lines()
            .filter(|l| l.contains("=$(submit_mpi "))
            .count();
        assert!(mpi_jobs >= 1, "no MPI job in the script:\n{script}");
    }
    let t0 = Instant::now();
    let ids = submit(ws.path());
    let states = wait(&ids, Duration::from_secs(60 * 60));
    let cluster_s = t0.elapsed().as_secs_f64();
    let logs = ws.path().join("configs/.affmap/slurm");
    let failed: Vec<&String> = states
        .iter()
        .filter(|s| !s.ends_with("COMPLETED"))
        .collect();
    if !failed.is_empty() {
        let mut all = String::new();
        for e in std::fs::read_dir(&logs).unwrap() {
            let p = e.unwrap().path();
            all.push_str(&format!(
                "== {}\n{}\n",
                p.display(),
                std::fs::read_to_string(&p).unwrap_or_default()
            ));
        }
        panic!("jobs did not complete: {failed:?}\n{all}");
    }
    // Per-scene stages ran as arrays of 4 elements, dataset-wide ones as single jobs.
    let plan: serde_json::Value = serde_json::from_slice(
        &run_s3(
            AFFMAP,
            ws.path(),
            &[
                "plan",
                "configs/demo.toml",
                "--tasks",
                "--format",
                "json",
                "--store",
                &url,
            ],
            &[],
        )
        .stdout,
    )
    .unwrap();
    let n_tasks = plan["tasks"].as_array().unwrap().len();
    assert_eq!(states.len(), n_tasks, "{states:?}");
    assert!(
        plan["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .all(|t| t["state"] == "done"),
        "{plan}"
    );

    // The same pipeline in one process, on a local store.
    let t0 = Instant::now();
    let single = affmap(
        ws.path(),
        &[
            "run",
            "configs/demo.toml",
            "--store",
            "single-store",
            "--json",
            "-q",
        ],
    );
    assert_eq!(single.status.code(), Some(0), "{}", text(&single.stderr));
    let single_s = t0.elapsed().as_secs_f64();
    // Everything the cluster put in S3, read back into an empty cache (verified on download):
    // all hits, and the same bytes as the single-process run.
    let v = common::run_from_store(AFFMAP, ws.path(), "configs/demo.toml", &url, "from-s3", &[]);
    assert!(jobs(&v).iter().all(|(_, _, c)| c == "hit"), "{v}");
    let a = store_outputs_except_timings(&ws.path().join("single-store"));
    let b = store_outputs_except_timings(&ws.path().join("from-s3"));
    assert!(a.len() > 100, "{}", a.len());
    let differ: Vec<&String> = a.keys().filter(|k| a.get(*k) != b.get(*k)).collect();
    assert!(
        differ.is_empty(),
        "{} of {} files differ: {differ:?}",
        differ.len(),
        a.len()
    );
    assert_eq!(a.len(), b.len());

    let timing_files = common::store_outputs(&ws.path().join("single-store")).len() - a.len();
    // Resubmitting: every task finds its outputs and exits at once.
    let t0 = Instant::now();
    let ids = submit(ws.path());
    let states = wait(&ids, Duration::from_secs(15 * 60));
    let resubmit_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "slurm e2e: {n_tasks} tasks; cluster run {cluster_s:.0} s, single process {single_s:.0} s, \
         resubmission {resubmit_s:.0} s; {} files byte-identical, {timing_files} timings files left out",
        a.len()
    );
    assert!(
        states.iter().all(|s| s.ends_with("COMPLETED")),
        "{states:?}"
    );
    let mut logs_seen = 0;
    for e in std::fs::read_dir(&logs).unwrap() {
        let log = std::fs::read_to_string(e.unwrap().path()).unwrap();
        assert!(
            log.contains("every output is in the store already"),
            "{log}"
        );
        logs_seen += 1;
    }
    assert_eq!(logs_seen, n_tasks);
}
