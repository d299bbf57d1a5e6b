//! Cache behaviour of the engine end to end through the binary, with the test-kit stages.

#![allow(clippy::unwrap_used)]

mod common;

use common::{PIPELINE, Workspace, jobs, ran, standard, store_outputs, text};

#[test]
fn second_run_is_all_hits_and_param_change_reruns_downstream_only() {
    let ws = standard();
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(v["counts"]["ran"], 8);
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert!(jobs(&v).iter().all(|(_, _, c)| c == "hit"), "{v}");

    // A param of the per-scene stage: it and everything downstream, not the generator.
    let (_, v) = ws.run_json("p.toml", &["-P", "stages.stats.params.scale=2"]);
    assert_eq!(
        ran(&v),
        [
            "join",
            "stats[scene_000]",
            "stats[scene_001]",
            "stats[scene_002]",
            "stats[scene_003]",
            "summary",
            "total"
        ]
    );
    // The same value spelled differently hashes the same.
    let (_, v) = ws.run_json("p.toml", &["-P", "stages.stats.params.scale=2.000"]);
    assert!(ran(&v).is_empty(), "{v}");
}

#[test]
fn label_change_reruns_only_label_dependent_stages() {
    let ws = standard();
    ws.run_json("p.toml", &[]);
    ws.write(
        "labels/a.csv",
        "scene_000,chair\nscene_001,sofa\nscene_002,desk\n",
    );
    let out = ws.testkit(&["status", "p.toml", "--why"]);
    assert_eq!(
        text(&out.stdout),
        "gen: fresh\nstats: fresh (4/4 scenes fresh)\njoin: stale\n  stale: input \"labels\" \
         changed (files a.csv)\ntotal: fresh\nsummary: stale\n  stale: input \"table\" changed\n"
    );
    let (_, v) = ws.run_json("p.toml", &[]);
    assert_eq!(ran(&v), ["join", "summary"]);
    // A new label file is a change too.
    ws.write("labels/b.csv", "scene_003,bench\n");
    let (_, v) = ws.run_json("p.toml", &[]);
    assert_eq!(ran(&v), ["join", "summary"]);
}

#[test]
fn status_why_explains_param_changes() {
    let ws = standard();
    ws.run_json("p.toml", &[]);
    let out = ws.testkit(&[
        "status",
        "p.toml",
        "--why",
        "-P",
        "stages.gen.params.seed=8",
    ]);
    let t = text(&out.stdout);
    assert!(
        t.starts_with("gen: stale\n  stale: params.seed changed (7 → 8)\n"),
        "{t}"
    );
    // The scene list of a stale generator is unknown until it runs.
    assert!(t.contains("stats: stale (scenes not known yet)\n  pending: the scene list comes from stage \"gen\""), "{t}");
    let out = ws.testkit(&["status", "p.toml"]);
    assert_eq!(
        text(&out.stdout),
        "gen: fresh\nstats: fresh (4/4 scenes fresh)\njoin: fresh\ntotal: fresh\nsummary: fresh\n"
    );
}

#[test]
fn regenerated_identical_scenes_do_not_rerun_downstream() {
    // Changing the generator's param changes its key, but scenes that come out byte-identical
    // are content-hashed, so their per-scene jobs hit.
    let ws = standard();
    ws.run_json("p.toml", &[]);
    let (_, v) = ws.run_json("p.toml", &["-P", "stages.gen.params.count=5"]);
    assert_eq!(
        ran(&v),
        ["gen", "join", "stats[scene_004]", "summary", "total"]
    );
}

#[test]
fn force_reruns_one_stage() {
    let ws = standard();
    let (_, v0) = ws.run_json("p.toml", &[]);
    let manifest = |v: &serde_json::Value| {
        let st = v["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == "total")
            .unwrap();
        let out = ws
            .path()
            .join(st["jobs"][0]["outputs"]["total"].as_str().unwrap());
        std::fs::read_to_string(
            out.parent()
                .unwrap()
                .parent()
                .unwrap()
                .join("manifest.json"),
        )
        .unwrap()
    };
    let before = manifest(&v0);
    let (code, v) = ws.run_json("p.toml", &["--force", "total"]);
    assert_eq!(code, 0);
    assert_eq!(ran(&v), ["total"]);
    // The rebuilt entry replaced the old one (its manifest records the new run's duration).
    assert_ne!(manifest(&v), before, "--force kept the old entry");
    let out = ws.testkit(&["run", "p.toml", "--force", "totl"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("--force \"totl\": no such stage; did you mean \"total\"?"));
}

#[test]
fn scene_files_from_a_glob_rerun_per_scene() {
    let ws = Workspace::new();
    for i in 0..3 {
        ws.write(&format!("scenes/s{i}.txt"), &format!("{i}\n{}\n", i * 2));
    }
    ws.write(
        "g.toml",
        r#"version = 1
[dataset]
scenes = { glob = "scenes/*.txt" }
[stages.stats]
kind = "scene_stats"
inputs = { scene = "dataset.scenes" }
[stages.total]
kind = "aggregate"
inputs = { stats = "stats.stats" }
"#,
    );
    let (_, v) = ws.run_json("g.toml", &[]);
    assert_eq!(ran(&v), ["stats[s0]", "stats[s1]", "stats[s2]", "total"]);
    ws.write("scenes/s1.txt", "5\n");
    let (_, v) = ws.run_json("g.toml", &[]);
    assert_eq!(ran(&v), ["stats[s1]", "total"]);
    let out = ws.testkit(&["run", "g.toml", "-P", "dataset.scenes.glob=nothing/*.txt"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("dataset.scenes.glob: \"nothing/*.txt\" matches no files"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn failing_scene_is_reported_and_the_rest_is_cached() {
    let ws = standard();
    let (code, v) = ws.run_json("p.toml", &["-P", "stages.gen.params.corrupt=[2]"]);
    assert_eq!(code, 1);
    let j = jobs(&v);
    let stat = |s: &str, sc: &str| {
        j.iter()
            .find(|(a, b, _)| a == s && b == sc)
            .unwrap()
            .2
            .clone()
    };
    assert_eq!(stat("stats", "scene_002"), "failed");
    assert_eq!(stat("stats", "scene_001"), "ran");
    assert_eq!(stat("total", ""), "skipped");
    let failed = &v["stages"][1]["jobs"][2];
    assert!(
        failed["error"]
            .as_str()
            .unwrap()
            .starts_with("line 1001: \"not-a-number\" is not a number: "),
        "{failed}"
    );
    let out = ws.testkit(&["run", "p.toml", "-P", "stages.gen.params.corrupt=[2]"]);
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert!(
        err.contains("error: stage \"stats\", scene \"scene_002\": line 1001"),
        "{err}"
    );
    // The good scenes were cached: a rerun only retries the failed one.
    let (_, v) = ws.run_json("p.toml", &["-P", "stages.gen.params.corrupt=[2]"]);
    assert!(ran(&v).is_empty(), "{v}");
    assert_eq!(v["counts"]["failed"], 1);
}

#[test]
fn same_artefacts_with_one_or_two_threads() {
    let a = standard();
    let b = standard();
    a.run_json("p.toml", &["-j", "1"]);
    b.run_json("p.toml", &["-j", "2"]);
    let oa = store_outputs(&a.path().join(".affmap/store"));
    assert!(oa.len() >= 8);
    assert_eq!(oa, store_outputs(&b.path().join(".affmap/store")));
}

#[test]
fn damaged_entry_is_detected_and_rebuilt() {
    let ws = standard();
    let (_, v) = ws.run_json("p.toml", &[]);
    let total_dir = v["stages"][3]["jobs"][0]["outputs"]["total"]
        .as_str()
        .unwrap()
        .to_owned();
    let f = ws.path().join(total_dir).join("total.json");
    std::fs::write(&f, "{").unwrap();
    let out = ws.testkit(&["run", "p.toml", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(ran(&v), ["total"]);
    assert!(
        text(&out.stderr)
            .contains("is damaged (output \"total/total.json\" has 1 bytes, the manifest says"),
        "{}",
        text(&out.stderr)
    );
    // Same-size corruption needs --verify.
    let good = std::fs::read(&f).unwrap();
    let mut bad = good.clone();
    bad[0] = b' ';
    std::fs::write(&f, &bad).unwrap();
    let (_, v) = ws.run_json("p.toml", &[]);
    assert!(ran(&v).is_empty());
    let (_, v) = ws.run_json("p.toml", &["--verify"]);
    assert_eq!(ran(&v), ["total"]);
    assert_eq!(std::fs::read(&f).unwrap(), good);
}

#[test]
fn cache_key_snapshot() {
    // A fixed config's keys through the CLI: an accidental key-format change shows here.
    let ws = standard();
    let out = ws.testkit(&["config", "show", "p.toml"]);
    let t = text(&out.stdout);
    assert!(
        t.contains("[stages.stats.params]\nscale = 1.0\ndelay_ms = 0\n")
            || t.contains("delay_ms = 0\nscale = 1.0"),
        "{t}"
    );
    assert!(
        t.contains("# gen = 1fecf74433700d9375aa7482b2156d6b010a0dc31ac0f26b260afa4434c08070\n"),
        "{t}"
    );
    ws.run_json("p.toml", &[]);
    let t = text(&ws.testkit(&["config", "show", "p.toml"]).stdout);
    assert!(t.contains("# stats[scene_000] = 0d9ae4e5fee1"), "{t}");
    // The memory budget is shown, and is in no key.
    assert!(
        t.contains("# memory budget: ") && t.contains("(the default: half"),
        "{t}"
    );
    let m = text(
        &ws.testkit(&["config", "show", "p.toml", "-P", "resources.memory_mb=100"])
            .stdout,
    );
    assert!(
        m.contains("# memory budget: 100 MiB ([resources] memory_mb)")
            && m.contains("# stats[scene_000] = 0d9ae4e5fee1"),
        "{m}"
    );
}

#[test]
fn plan_formats_and_closed_pipe() {
    let ws = standard();
    ws.run_json("p.toml", &[]);
    let t = text(&ws.testkit(&["plan", "p.toml", "--format", "dot"]).stdout);
    assert!(
        t.starts_with("digraph \"p\" {") && t.contains("\"stats\" -> \"total\" [label=\"stats\"];"),
        "{t}"
    );
    let v: serde_json::Value =
        serde_json::from_slice(&ws.testkit(&["plan", "p.toml", "--format", "json"]).stdout)
            .unwrap();
    assert_eq!(v["stages"].as_array().unwrap().len(), 5);
    // Piped into `head -1`: the pipe closes early and the command must not panic. Three
    // per-scene stages over 1000 scenes print well over a pipe buffer (64 KiB).
    let mut big = PIPELINE.replace("count = 4", "count = 1000, values_per_scene = 1");
    for extra in ["b", "c"] {
        big.push_str(&format!(
            "[stages.stats_{extra}]\nkind = \"scene_stats\"\ninputs = {{ scene = \"dataset.scenes\" }}\n"
        ));
    }
    ws.write("p.toml", &big);
    ws.run_json("p.toml", &[]);
    use std::io::Read as _;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["plan", "p.toml"])
        .current_dir(ws.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = [0u8; 4];
    child.stdout.take().unwrap().read_exact(&mut first).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        !text(&out.stderr).contains("panicked"),
        "{}",
        text(&out.stderr)
    );
    assert!(
        out.status.code().is_some_and(|c| c == 0),
        "{:?}",
        out.status
    );
}

#[test]
fn gc_removes_unreferenced_artefacts() {
    let ws = standard();
    ws.run_json("p.toml", &[]);
    ws.run_json("p.toml", &["-P", "stages.stats.params.scale=3"]);
    let before = store_outputs(&ws.path().join(".affmap/store")).len();
    let out = ws.testkit(&["gc", "p.toml", "--dry-run"]);
    let listed = text(&out.stdout)
        .lines()
        .filter(|l| l.starts_with("would remove"))
        .count();
    assert_eq!(listed, 7, "{}", text(&out.stdout));
    assert_eq!(
        store_outputs(&ws.path().join(".affmap/store")).len(),
        before
    );
    let out = ws.testkit(&["gc", "p.toml"]);
    assert_eq!(out.status.code(), Some(0));
    let (_, v) = ws.run_json("p.toml", &[]);
    assert!(ran(&v).is_empty(), "{v}");
    let (_, v) = ws.run_json("p.toml", &["-P", "stages.stats.params.scale=3"]);
    assert_eq!(ran(&v).len(), 7);
}

#[test]
fn dry_run_runs_nothing() {
    let ws = standard();
    let out = ws.testkit(&["run", "p.toml", "--dry-run"]);
    assert_eq!(out.status.code(), Some(0));
    assert!(text(&out.stdout).contains("gen [gen_scenes, dataset-wide]"));
    assert!(!ws.path().join(".affmap/store/objects").exists());
}

#[test]
fn kill_mid_stage_then_resume_matches_a_clean_run() {
    let slow = PIPELINE.replace(
        "inputs = { scene = \"dataset.scenes\" }",
        "inputs = { scene = \"dataset.scenes\" }\nparams = { delay_ms = 400 }",
    );
    let ws = standard();
    ws.write("p.toml", &slow);
    let clean = standard();
    clean.write("p.toml", &slow);
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-q", "-j", "2"])
        .current_dir(ws.path())
        .spawn()
        .unwrap();
    // Wait until a stats job is being staged, then kill -9.
    let tmp = ws.path().join(".affmap/store/tmp");
    let t0 = std::time::Instant::now();
    loop {
        let staged = std::fs::read_dir(&tmp)
            .map(|rd| {
                rd.filter_map(Result::ok)
                    .any(|e| e.file_name().to_string_lossy().starts_with("scene_stats"))
            })
            .unwrap_or(false);
        if staged || t0.elapsed().as_secs() > 20 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    // No entry that looks complete and is not.
    let out = ws.testkit(&["status", "p.toml"]);
    assert!(
        text(&out.stdout).contains("stats: stale"),
        "{}",
        text(&out.stdout)
    );
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert!(
        !ran(&v).contains(&"gen".to_owned()),
        "generator was finished before the kill: {v}"
    );
    assert!(
        std::fs::read_dir(&tmp).map(|rd| rd.count()).unwrap_or(0) == 0,
        "staging leftovers"
    );
    clean.run_json("p.toml", &[]);
    assert_eq!(
        store_outputs(&ws.path().join(".affmap/store")),
        store_outputs(&clean.path().join(".affmap/store"))
    );
}

#[test]
fn second_concurrent_run_waits_or_fails_with_no_wait() {
    let slow = PIPELINE.replace(
        "inputs = { scene = \"dataset.scenes\" }",
        "inputs = { scene = \"dataset.scenes\" }\nparams = { delay_ms = 700 }",
    );
    let ws = standard();
    ws.write("p.toml", &slow);
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-q", "-j", "1"])
        .current_dir(ws.path())
        .spawn()
        .unwrap();
    let tmp = ws.path().join(".affmap/store/tmp");
    let t0 = std::time::Instant::now();
    while !tmp.exists() && t0.elapsed().as_secs() < 20 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let out = ws.testkit(&["run", "p.toml", "--no-wait"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("the artefact store is locked by another affmap run"));
    // Without --no-wait it waits, then finds everything cached.
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert!(ran(&v).is_empty(), "{v}");
    assert!(child.wait().unwrap().success());
}

#[test]
fn list_inputs_gather_several_stages_in_order() {
    let ws = standard();
    let text_with_list = common::PIPELINE.replace(
        "[stages.summary]\nkind = \"summarise\"\ninputs = { table = \"join.table\" }\n",
        "[stages.join2]\nkind = \"label_join\"\ninputs = { stats = \"stats.stats\", labels = \"dataset.labels\" }\n\n\
         [stages.summary]\nkind = \"summarise\"\ninputs = { table = [\"join2.table\", \"join.table\"] }\n",
    );
    ws.write("p.toml", &text_with_list);
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0, "{v}");
    let st = v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "summary")
        .unwrap();
    let out = ws
        .path()
        .join(st["jobs"][0]["outputs"]["summary"].as_str().unwrap());
    assert_eq!(
        std::fs::read_to_string(out.join("summary.txt")).unwrap(),
        "join2.table: labelled scenes: 2\njoin.table: labelled scenes: 2\n"
    );
    // Unchanged: a hit. Reordered: the list's order is part of the key.
    let (_, v) = ws.run_json("p.toml", &[]);
    assert!(ran(&v).is_empty());
    ws.write(
        "p.toml",
        &text_with_list.replace(
            "[\"join2.table\", \"join.table\"]",
            "[\"join.table\", \"join2.table\"]",
        ),
    );
    let (_, v) = ws.run_json("p.toml", &[]);
    assert_eq!(ran(&v), ["summary"]);
}

/// `p.toml`: `count` generated scenes and a `scene_stats` stage with `params` (TOML inline
/// table body) over them.
fn stats_of_generated(count: usize, params: &str) -> Workspace {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        &format!(
            "version = 1\n[dataset]\nscenes = {{ stage = \"gen.scenes\" }}\n[stages.gen]\n\
             kind = \"gen_scenes\"\nparams = {{ count = {count} }}\n[stages.stats]\n\
             kind = \"scene_stats\"\ninputs = {{ scene = \"dataset.scenes\" }}\n\
             params = {{ {params} }}\n"
        ),
    );
    ws
}

/// A stage failing the job from deep inside a parallel loop because of the machine (a spill
/// file that cannot be read back) is a failed job with that message — not a panic reported as
/// a bug — and the other scenes still run and are cached.
#[test]
fn an_io_abort_inside_a_stage_is_a_clean_job_failure() {
    let ws = stats_of_generated(3, "io_abort_scene = \"scene_001\"");
    let out = ws.testkit(&["run", "p.toml", "--json", "-q"]);
    assert_ne!(out.status.code(), Some(0));
    let err = text(&out.stderr);
    assert!(!err.contains("panicked") && !err.contains("bug"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let jobs = common::stage_json(&v, "stats")["jobs"]
        .as_array()
        .unwrap()
        .clone();
    let failed: Vec<_> = jobs.iter().filter(|j| j["cache"] == "failed").collect();
    assert_eq!(failed.len(), 1, "{jobs:?}");
    assert_eq!(failed[0]["scene"], "scene_001");
    assert_eq!(
        failed[0]["error"], "reading scratch.bin failed: disk gone",
        "{jobs:?}"
    );
    assert_eq!(jobs.len(), 3);
}

/// A level's jobs run at most as many at once as the memory budget gives 1 GiB each, and at
/// least 4 per `-j` thread, also when each job's own work is parallel (a pool thread waiting
/// inside one job's parallel loop must not start any other job, which would put a whole
/// level's memory in flight): 24 scenes whose stats jobs each sleep in 8 parallel tasks.
#[test]
fn jobs_in_flight_follow_the_memory_budget_at_least_four_per_thread() {
    let ws = stats_of_generated(24, "nested_sleep_ms = 20");
    // (threads, budget MiB, the most jobs allowed at once): a small budget allows four per
    // thread; a large one a GiB each.
    for (j, mb, cap) in [
        ("1", "64", 4),
        ("2", "64", 8),
        ("3", "64", 12),
        ("1", "10240", 10),
    ] {
        let out = ws.testkit(&[
            "run",
            "p.toml",
            "-j",
            j,
            "--memory-mb",
            mb,
            "--json",
            "-q",
            "--force",
            "stats",
        ]);
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let most = common::stage_json(&v, "stats")["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|job| {
                let out = std::path::PathBuf::from(job["outputs"]["stats"].as_str().unwrap());
                let entry = ws.path().join(out).join("../..");
                let m: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(entry.join("manifest.json")).unwrap())
                        .unwrap();
                m["metrics"]["most_jobs_in_flight"].as_u64().unwrap()
            })
            .max()
            .unwrap();
        let j: u64 = j.parse().unwrap();
        assert!(
            most >= j && most <= cap,
            "-j {j} --memory-mb {mb}: {most} jobs were in flight at once (at most {cap})"
        );
    }
}

/// The output directory of `stage`'s job for `scene` ("" for a dataset-wide stage) in a run's
/// JSON report.
fn output_of(
    ws: &Workspace,
    v: &serde_json::Value,
    stage: &str,
    scene: &str,
    slot: &str,
) -> std::path::PathBuf {
    let st = v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == stage)
        .unwrap();
    let job = st["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["scene"].as_str().unwrap_or("") == scene)
        .unwrap_or_else(|| panic!("no job {stage}[{scene}]: {st}"));
    ws.path().join(job["outputs"][slot].as_str().unwrap())
}

const NAMED: &str = r#"version = 1
[dataset.scenes.gen]
stage = "gen.scenes"
labels = { glob = "labels/*.csv" }

[dataset.scenes.recorded]
glob = "recorded/*.txt"

[stages.gen]
kind = "gen_scenes"
params = { count = 3, seed = 7 }

[stages.stats]
kind = "scene_stats"
inputs = { scene = "dataset.scenes" }

[stages.total]
kind = "aggregate"
inputs = { stats = "stats.stats" }

[stages.join]
kind = "label_join"
inputs = { stats = "stats.stats", labels = "dataset.labels" }
"#;

#[test]
fn named_sources_prefix_their_scene_ids_and_unlabelled_ones_stay_out_of_labelled_inputs() {
    let ws = Workspace::new();
    ws.write("n.toml", NAMED);
    // The labels name the generator's scenes as it does; one recorded scene, no labels.
    ws.write("labels/a.csv", "scene_000,chair\nscene_002,desk\n");
    ws.write("recorded/office.txt", "1\n2\n3\n");
    let (code, v) = ws.run_json("n.toml", &[]);
    assert_eq!(code, 0, "{v}");
    assert_eq!(
        ran(&v),
        [
            "gen",
            "join",
            "stats[gen.scene_000]",
            "stats[gen.scene_001]",
            "stats[gen.scene_002]",
            "stats[recorded.office]",
            "total"
        ]
    );
    // Per-scene stages see the source and the scene's name in it.
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            output_of(&ws, &v, "stats", "recorded.office", "stats").join("stats.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(stats["scene"], "recorded.office");
    assert_eq!(stats["source"], serde_json::json!(["recorded", "office"]));
    // The labelled gather holds the generator's scenes only, their labels joined by name.
    let table =
        std::fs::read_to_string(output_of(&ws, &v, "join", "", "table").join("table.csv")).unwrap();
    let rows: Vec<(&str, &str)> = table
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0], f[2])
        })
        .collect();
    assert_eq!(
        rows,
        [
            ("gen.scene_000", "chair"),
            ("gen.scene_001", ""),
            ("gen.scene_002", "desk")
        ]
    );
    // The plain gather holds every scene.
    let total =
        std::fs::read_to_string(output_of(&ws, &v, "total", "", "total").join("total.json"))
            .unwrap();
    assert!(total.contains("\"scenes\":4"), "{total}");

    // Another recording: its own jobs and the plain gather rerun; nothing labelled does.
    ws.write("recorded/lab.txt", "4\n");
    let (_, v) = ws.run_json("n.toml", &[]);
    assert_eq!(ran(&v), ["stats[recorded.lab]", "total"]);
    // A label edit reruns the join only.
    ws.write("labels/a.csv", "scene_000,sofa\n");
    let (_, v) = ws.run_json("n.toml", &[]);
    assert_eq!(ran(&v), ["join"]);
    // What a labelled gather reads is checked before it runs, and nothing else: a recorded
    // scene's damaged stats (same size, so only a content check finds it) are not its input.
    let rec = output_of(&ws, &v, "stats", "recorded.office", "stats").join("stats.json");
    let good = std::fs::read(&rec).unwrap();
    let mut bad = good.clone();
    bad[0] = b' ';
    std::fs::write(&rec, &bad).unwrap();
    let (_, v) = ws.run_json("n.toml", &["--force", "join"]);
    assert_eq!(ran(&v), ["join"]);
    assert_eq!(std::fs::read(&rec).unwrap(), bad);
    std::fs::write(&rec, &good).unwrap();
    // A dot plan names the sources.
    let out = ws.testkit(&["plan", "n.toml", "--format", "dot"]);
    assert!(
        text(&out.stdout).contains("\"gen\" -> \"dataset.scenes\" [label=\"gen\"];"),
        "{}",
        text(&out.stdout)
    );
}

#[test]
fn a_named_source_that_matches_nothing_or_repeats_an_id_is_a_clear_error() {
    let ws = Workspace::new();
    ws.write("n.toml", NAMED);
    ws.write("labels/a.csv", "scene_000,chair\n");
    let out = ws.testkit(&["run", "n.toml", "-q"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr)
            .contains("dataset.scenes.recorded.glob: \"recorded/*.txt\" matches no files"),
        "{}",
        text(&out.stderr)
    );
    ws.write("recorded/a.txt", "1\n");
    ws.write("recorded/a.csv", "1\n");
    ws.write(
        "n.toml",
        &NAMED.replace("glob = \"recorded/*.txt\"", "glob = \"recorded/a.*\""),
    );
    let out = ws.testkit(&["run", "n.toml", "-q"]);
    assert_ne!(out.status.code(), Some(0));
    let err = text(&out.stderr);
    assert!(
        err.contains("two scenes have the id \"recorded.a\"")
            && err.contains(
                "(scene ids are file names without their extension, after the source's name)"
            ),
        "{err}"
    );
}
