//! Never lose a user's data: export destinations, gc against a running run, concurrent runs,
//! damaged and tampered entries, interruption, read-only stores, file-size limits.
#![allow(missing_docs, clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{PIPELINE, Workspace, jobs, ran, snapshot, stage_json, standard, text};

/// The standard pipeline with `total.total` exported to `dest` (a TOML value).
fn with_export(dest: &str) -> String {
    PIPELINE.replace(
        "[stages.total]\nkind = \"aggregate\"\n",
        &format!("[stages.total]\nkind = \"aggregate\"\nexport = {{ total = {dest} }}\n"),
    )
}

fn slow_pipeline(delay_ms: u64) -> String {
    PIPELINE.replace(
        "[stages.stats]\nkind = \"scene_stats\"\n",
        &format!("[stages.stats]\nkind = \"scene_stats\"\nparams = {{ delay_ms = {delay_ms} }}\n"),
    )
}

fn entries_in(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|r| {
            r.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// `run p.toml -q -j 1` started in `ws`, returned once it holds the lock and is building
/// (an entry under the store's `tmp/`).
fn start_building(ws: &Workspace) -> std::process::Child {
    let run = Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-q", "-j", "1"])
        .current_dir(ws.path())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let tmp = ws.path().join(".affmap/store/tmp");
    wait_for("the run to start building", 60, || {
        !entries_in(&tmp).is_empty()
    });
    run
}

fn wait_for(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(
            t0.elapsed().as_secs() < secs,
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn export_typos_exit_2_and_leave_every_file_in_place() {
    let outside = tempfile::tempdir().unwrap();
    let cases: Vec<(String, &str)> = vec![
        ("\".\"".into(), "the pipeline's own folder"),
        ("\"..\"".into(), "the pipeline's own folder"),
        ("\"\"".into(), "the export destination is empty"),
        (
            "\"labels\"".into(),
            "dataset.labels reads its input files from",
        ),
        ("\"labels/..\"".into(), "the pipeline's own folder"),
        ("\".affmap\"".into(), "the artefact store"),
        ("\".affmap/store/objects\"".into(), "the artefact store"),
        (
            format!("{:?}", outside.path().join("r").display().to_string()),
            "is outside the project",
        ),
    ];
    for (dest, says) in cases {
        let ws = standard();
        // A git work tree: the project the export must stay in.
        ws.write(".git/HEAD", "ref: refs/heads/main\n");
        ws.write("p.toml", &with_export(&dest));
        ws.write("notes.txt", "the user's own notes\n");
        let before = snapshot(ws.path());
        let out = ws.testkit(&["run", "p.toml", "-q"]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{dest}: {err}");
        assert!(err.contains(says), "{dest}: {err}");
        assert!(err.contains("stages.total.export.total"), "{dest}: {err}");
        assert_eq!(snapshot(ws.path()), before, "{dest} changed files");
        assert!(snapshot(outside.path()).is_empty());
    }
    // The same destinations are refused by every command that reads the file.
    let ws = standard();
    ws.write("p.toml", &with_export("\".\""));
    for cmd in [&["plan", "p.toml"][..], &["config", "show", "p.toml"]] {
        assert_eq!(ws.testkit(cmd).status.code(), Some(2));
    }
}

#[test]
fn export_replaces_only_what_affmap_wrote_and_may_go_outside_when_asked() {
    let ws = standard();
    ws.write("p.toml", &with_export("\"out/{name}\""));
    // A folder of the user's where the export would go: refused before anything runs.
    ws.write("out/p/mine.txt", "keep me\n");
    let out = ws.testkit(&["run", "p.toml", "-q"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("holds files affmap did not export (no affmap provenance.json in it)"),
        "{err}"
    );
    assert!(!ws.path().join(".affmap/store/objects").exists());
    assert_eq!(
        std::fs::read_to_string(ws.path().join("out/p/mine.txt")).unwrap(),
        "keep me\n"
    );
    // Its own export it replaces, atomically, leaving nothing beside it.
    std::fs::remove_dir_all(ws.path().join("out/p")).unwrap();
    for _ in 0..2 {
        let out = ws.testkit(&["run", "p.toml"]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{err}");
        assert!(err.contains("exported total.total to "), "{err}");
        let mut names = entries_in(&ws.path().join("out"));
        names.sort();
        assert_eq!(names, ["p"]);
        let prov: serde_json::Value = serde_json::from_slice(
            &std::fs::read(ws.path().join("out/p/provenance.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(prov["exported"], "total.total");
        assert!(ws.path().join("out/p/total.json").is_file());
    }
    // A folder outside the project (a git work tree), allowed in so many words.
    ws.write(".git/HEAD", "ref: refs/heads/main\n");
    let elsewhere = tempfile::tempdir().unwrap();
    let dest = elsewhere.path().join("reports");
    ws.write(
        "p.toml",
        &with_export(&format!(
            "{{ path = {:?}, outside_project = true }}",
            dest.display().to_string()
        )),
    );
    let out = ws.testkit(&["run", "p.toml", "-q"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(dest.join("provenance.json").is_file());
}

#[test]
fn stale_export_leftovers_are_swept_and_concurrent_cached_runs_all_succeed() {
    let ws = standard();
    ws.write("p.toml", &with_export("\"out/rep\""));
    assert_eq!(ws.testkit(&["run", "p.toml", "-q"]).status.code(), Some(0));
    // What an affmap killed mid-export left (this version's and the earlier naming).
    ws.write("out/.rep.affmap-tmp-nohost-4000000000-0/total.json", "half");
    std::fs::create_dir_all(ws.path().join("out/rep.tmp-4000000001")).unwrap();
    let n = 8;
    let children: Vec<_> = (0..n)
        .map(|_| {
            Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
                .args(["run", "p.toml", "-q"])
                .current_dir(ws.path())
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    let names = entries_in(&ws.path().join("out"));
    // The legacy leftover is swept; the foreign-host one is only swept once a day old.
    assert!(
        names
            .iter()
            .all(|n| n == "rep" || n == ".rep.affmap-tmp-nohost-4000000000-0"),
        "{names:?}"
    );
    assert!(ws.path().join("out/rep/provenance.json").is_file());
}

#[test]
fn gc_waiting_behind_a_generator_run_removes_nothing_it_published() {
    let ws = standard();
    ws.write("p.toml", &slow_pipeline(300));
    // The run holds the lock and is building.
    let run = start_building(&ws);
    let gc = ws.testkit(&["gc", "p.toml"]);
    let run = run.wait_with_output().unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", text(&run.stderr));
    assert_eq!(gc.status.code(), Some(0), "{}", text(&gc.stderr));
    assert!(
        !text(&gc.stdout).contains("removed"),
        "gc removed artefacts: {}",
        text(&gc.stdout)
    );
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert!(ran(&v).is_empty(), "rebuilt after gc: {:?}", ran(&v));
}

/// The directory of `stage`'s entry for `scene` (from a `--json` summary of a run in `ws`).
fn entry_dir(
    ws: &Workspace,
    v: &serde_json::Value,
    stage: &str,
    scene: Option<&str>,
) -> std::path::PathBuf {
    let j = stage_json(v, stage)["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["scene"].as_str() == scene)
        .unwrap();
    let out = j["outputs"].as_object().unwrap().values().next().unwrap();
    ws.path()
        .join(out.as_str().unwrap())
        .parent()
        .unwrap()
        .to_path_buf()
}

#[test]
fn a_flipped_byte_upstream_is_rebuilt_before_anything_reads_it() {
    let ws = standard();
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    let stats = entry_dir(&ws, &v, "stats", Some("scene_000")).join("stats/stats.json");
    let mut bytes = std::fs::read(&stats).unwrap();
    let i = bytes.iter().position(u8::is_ascii_digit).unwrap();
    bytes[i] = if bytes[i] == b'9' { b'8' } else { bytes[i] + 1 };
    std::fs::write(&stats, &bytes).unwrap();
    // A label edit makes `join` read the stats again (without --verify).
    ws.write("labels/a.csv", "scene_000,chair\nscene_001,table\n");
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(ran(&v), ["join", "stats[scene_000]", "summary"]);
    let reasons = stage_json(&v, "join")["jobs"][0]["reasons"].to_string();
    assert!(
        reasons.contains("its input stats[scene_000] was damaged")
            && reasons.contains("does not match its content hash")
            && reasons.contains("was rebuilt first"),
        "{reasons}"
    );
    // Every artefact equals that of the same two runs without the damage.
    let clean = standard();
    assert_eq!(clean.run_json("p.toml", &[]).0, 0);
    clean.write("labels/a.csv", "scene_000,chair\nscene_001,table\n");
    assert_eq!(clean.run_json("p.toml", &[]).0, 0);
    let (a, b) = (
        common::store_outputs(&ws.path().join(".affmap/store")),
        common::store_outputs(&clean.path().join(".affmap/store")),
    );
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(a == b, "artefact bytes differ from a clean run's");
}

#[test]
fn a_file_added_to_an_entry_makes_it_damaged() {
    let ws = standard();
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    let dir = entry_dir(&ws, &v, "stats", Some("scene_001"));
    std::fs::write(dir.join("stats/extra.json"), "{}").unwrap();
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(ran(&v), ["stats[scene_001]"]);
    let why = stage_json(&v, "stats")["jobs"].to_string();
    assert!(
        why.contains("out/stats/extra.json is not listed in the manifest"),
        "{why}"
    );
    assert!(!dir.join("stats/extra.json").exists());
}

#[test]
fn stray_files_in_the_staging_area_block_nothing() {
    let ws = standard();
    ws.write(".affmap/store/tmp/stray.txt", "x");
    let out = ws.testkit(&["run", "p.toml", "-q"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    std::fs::remove_dir_all(ws.path().join(".affmap/store/tmp")).unwrap();
    ws.write(".affmap/store/tmp", "not a directory");
    for cmd in [&["gc", "p.toml"][..], &["run", "p.toml", "-q"]] {
        let out = ws.testkit(cmd);
        assert_eq!(out.status.code(), Some(0), "{cmd:?}: {}", text(&out.stderr));
    }
}

fn interrupt(signal: &str, code: i32) {
    let ws = standard();
    ws.write("p.toml", &slow_pipeline(20_000));
    let child = Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-j", "2"])
        .current_dir(ws.path())
        .env_remove("RUST_LOG")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let tmp = ws.path().join(".affmap/store/tmp");
    wait_for("the run to start building", 60, || {
        entries_in(&tmp)
            .iter()
            .any(|n| n.starts_with("scene_stats"))
    });
    let t0 = Instant::now();
    let kill = Command::new("kill")
        .args([&format!("-{signal}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert!(t0.elapsed().as_secs() < 10, "did not stop promptly");
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{err}");
    assert!(
        err.contains(&format!("interrupted by SIG{signal}")),
        "{err}"
    );
    assert!(
        err.contains("unfinished, their partial outputs removed: stats[scene_00"),
        "{err}"
    );
    assert!(err.contains("The store lock is released"), "{err}");
    assert!(entries_in(&tmp).is_empty(), "{:?}", entries_in(&tmp));
    // The generator's artefact is kept; the lock is free at once.
    ws.write("p.toml", common::PIPELINE);
    let (code, v) = ws.run_json("p.toml", &["--no-wait"]);
    assert_eq!(code, 0);
    assert!(
        jobs(&v).iter().any(|(s, _, c)| s == "gen" && c == "hit"),
        "{v}"
    );
}

#[test]
fn sigint_stops_cleanly_with_130() {
    interrupt("INT", 130);
}

#[test]
fn sigterm_stops_cleanly_with_143() {
    interrupt("TERM", 143);
}

#[test]
fn a_file_size_limit_is_an_error_naming_the_file() {
    let ws = standard();
    // Scenes of 200 000 values (over 1 MiB each) under a 64 KiB file-size limit.
    ws.write(
        "p.toml",
        &PIPELINE.replace(
            "params = { count = 4, seed = 7 }",
            "params = { count = 4, seed = 7, values_per_scene = 200000 }",
        ),
    );
    let out = Command::new("/bin/sh")
        .args([
            "-c",
            &format!(
                "ulimit -f 64; exec {} run p.toml -q",
                env!("CARGO_BIN_EXE_affmap-testkit")
            ),
        ])
        .current_dir(ws.path())
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("File too large"), "{err}");
    assert!(
        err.contains("file too large for this process's file-size limit of 32 KiB (`ulimit -f`)"),
        "{err}"
    );
    assert!(err.contains(".affmap/store/tmp/"), "{err}");
}

#[test]
fn a_cached_run_works_on_a_read_only_store() {
    let ws = standard();
    assert_eq!(ws.testkit(&["run", "p.toml", "-q"]).status.code(), Some(0));
    let is_root = Command::new("id")
        .arg("-u")
        .output()
        .map(|o| text(&o.stdout).trim() == "0")
        .unwrap_or(false);
    let bin = env!("CARGO_BIN_EXE_affmap-testkit");
    let out = if is_root {
        // Root may write anywhere: run as nobody on a store nobody may write.
        let _ = Command::new("chmod")
            .args(["-R", "a+rX,go-w", &ws.path().display().to_string()])
            .status();
        Command::new("setpriv")
            .args([
                "--reuid=65534",
                "--regid=65534",
                "--clear-groups",
                bin,
                "run",
                "p.toml",
                "--json",
                "-q",
            ])
            .current_dir(ws.path())
            .output()
            .unwrap()
    } else {
        let _ = Command::new("chmod")
            .args([
                "-R",
                "a-w",
                &ws.path().join(".affmap").display().to_string(),
            ])
            .status();
        let out = ws.testkit(&["run", "p.toml", "--json", "-q"]);
        let _ = Command::new("chmod")
            .args([
                "-R",
                "u+w",
                &ws.path().join(".affmap").display().to_string(),
            ])
            .status();
        out
    };
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(jobs(&v).iter().all(|(_, _, c)| c == "hit"), "{v}");
}

#[test]
fn a_misspelt_stage_in_a_p_override_is_named_as_such() {
    let ws = standard();
    let out = ws.testkit(&["plan", "p.toml", "-P", "stages.statz.params.scale=2"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(
            "-P stages.statz.params.scale=2: the file has no stage \"statz\"; did you mean \"stats\"?"
        ),
        "{err}"
    );
}

#[test]
fn an_input_wired_to_the_wrong_kind_of_artefact_is_a_config_error() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        &PIPELINE.replace(
            "inputs = { table = \"join.table\" }",
            "inputs = { table = \"total.total\" }",
        ),
    );
    ws.write("labels/a.csv", "scene_000,chair\n");
    let out = ws.testkit(&["plan", "p.toml"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(
            "input \"table\" of kind \"summarise\" reads a \"table\" artefact (the joined table(s)), \
             but \"total.total\" is a \"total\" artefact (total.json)"
        ),
        "{err}"
    );
}

/// A pipeline of the real stage kinds: the generator, then featurise and search settings
/// given by `-P` in the tests.
const SYNTH: &str = r#"version = 1
[dataset]
scenes = { stage = "rooms.scans" }
[stages.rooms]
kind = "synth_scenes"
params = { rooms = 1 }
[stages.clouds]
kind = "ingest_mcap"
inputs = { scan = "dataset.scenes" }
[stages.voxels]
kind = "voxelise"
inputs = { cloud = "clouds.cloud" }
[stages.features]
kind = "featurise"
inputs = { grid = "voxels.grid" }
"#;

#[test]
fn oversized_params_exit_2_before_allocating() {
    let ws = Workspace::new();
    ws.write("p.toml", SYNTH);
    let cases = [
        (
            "stages.rooms.params.camera={ width_px = 100000, height_px = 100000 }",
            "stages.rooms.params.camera.width_px: one frame of 25000 × 25000 rays \
             (width_px × height_px / downsample²) would need about 27.9 GiB, more than the 1.0 \
             GiB a stage may use; lower it, got (100000, 100000, 4)",
        ),
        (
            "stages.rooms.params.camera={ headings = 100000000 }",
            "stages.rooms.params.camera.headings: must be in [1, 3600] (a full turn in 0.1° \
             steps), got 100000000",
        ),
        (
            "stages.rooms.params.camera={ headings = 3600, pitches_deg = [-30, -10, 0, 10, 30] }",
            "stages.rooms.params.camera.headings: a room's recording of",
        ),
        (
            "stages.features.params.theta_steps=3600",
            "stages.features.params.theta_steps: the last heading, (theta_steps - 1) × \
             theta_step_rad = 359.900 rad, goes round the circle 57.3 times and repeats poses",
        ),
    ];
    for (set, says) in cases {
        let out = common::affmap(ws.path(), &["run", "p.toml", "-q", "-P", set]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(says), "{set}: {err}");
        assert!(
            !ws.path().join(".affmap").exists(),
            "{set} created the store"
        );
    }
}

#[test]
fn a_generated_file_of_too_many_stages_is_refused_at_once() {
    let ws = standard();
    let mut text_ = PIPELINE.to_owned();
    for i in 0..10_001 {
        text_.push_str(&format!(
            "[stages.s{i}]\nkind = \"scene_stats\"\ninputs = {{ scene = \"dataset.scenes\" }}\n"
        ));
    }
    ws.write("p.toml", &text_);
    let t0 = Instant::now();
    let out = ws.testkit(&["plan", "p.toml"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("the file defines 10006 stages; a pipeline may have at most 10000"),
        "{err}"
    );
    eprintln!("refused in {:.2} s", t0.elapsed().as_secs_f64());
}

#[test]
fn a_long_job_logs_its_progress_when_stderr_is_no_terminal() {
    let ws = standard();
    ws.write("p.toml", &slow_pipeline(2_500));
    let out = Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-j", "1"])
        .current_dir(ws.path())
        .env_remove("RUST_LOG")
        .env("AFFMAP_PROGRESS_SECS", "1")
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    // Each scene's job sleeps 2.5 s after reading its 1000 values: logged while it waits.
    assert!(
        err.contains("stats[scene_000]: 0/1000 values (0%, 0/s)"),
        "{err}"
    );
    // -q silences it.
    let ws = standard();
    ws.write("p.toml", &slow_pipeline(1_500));
    let out = Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-j", "1", "-q"])
        .current_dir(ws.path())
        .env_remove("RUST_LOG")
        .env("AFFMAP_PROGRESS_SECS", "1")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    assert!(
        !text(&out.stderr).contains("values ("),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn an_export_may_not_replace_a_bundle_or_a_directory_a_stage_reads() {
    let ws = standard();
    // An exported bundle (affmap's provenance.json in it, so an export could replace it), and a
    // `{ dir = … }` input folder (skeleton files, say), which has none.
    ws.write("models/m/provenance.json", "{}\n");
    ws.write("models/m/table.csv", "scene,scaled_mean,label\n");
    ws.write("inputs/d/table.csv", "scene,scaled_mean,label\n");
    for (form, dests) in [
        ("bundle = \"models/m\"", ["\"models/m\"", "\"models\""]),
        ("dir = \"inputs/d\"", ["\"inputs/d\"", "\"inputs\""]),
    ] {
        for dest in dests {
            ws.write(
                "p.toml",
                &format!(
                    "{}[stages.mapped]\nkind = \"summarise\"\ninputs = {{ table = {{ {form} }} }}\n",
                    with_export(dest)
                ),
            );
            let before = snapshot(ws.path());
            let out = ws.testkit(&["run", "p.toml", "-q"]);
            let err = text(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{form} → {dest}: {err}");
            assert!(
                err.contains("stages.total.export.total")
                    && err.contains("which stages.mapped.inputs.table reads its input files from"),
                "{form} → {dest}: {err}"
            );
            assert_eq!(snapshot(ws.path()), before, "{dest} changed files");
        }
    }
}

// ---- Issue 46: store paths, cluster exports, the generator, cache poisoning, bounds. ----

/// Every file under `dir`, with its bytes.
fn files_of(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    common::tree(dir)
}

#[test]
fn a_folder_of_the_users_is_never_used_as_a_store() {
    let ws = standard();
    ws.write("mine/tmp/draft.txt", "my draft\n");
    ws.write("mine/thesis.tex", "\\documentclass{article}\n");
    let before = files_of(&ws.path().join("mine"));
    for args in [
        vec!["run", "p.toml", "-q", "--store", "mine"],
        vec!["gc", "p.toml", "--store", "mine"],
    ] {
        let out = ws.testkit(&args);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("is not an affmap artefact store (it has no affmap-store.json and holds"),
            "{args:?}: {err}"
        );
        assert_eq!(files_of(&ws.path().join("mine")), before, "{args:?}");
    }
    // Commands that only read find nothing cached there, and write nothing.
    for args in [
        vec!["status", "p.toml", "--store", "mine"],
        vec!["plan", "p.toml", "--store", "mine"],
    ] {
        let out = ws.testkit(&args);
        assert_eq!(
            out.status.code(),
            Some(0),
            "{args:?}: {}",
            text(&out.stderr)
        );
        assert_eq!(files_of(&ws.path().join("mine")), before, "{args:?}");
    }
    // `[store] path = ".."` from a project folder: the folder above holds the user's files.
    ws.write(
        "proj/p.toml",
        &PIPELINE.replace("version = 1\n", "version = 1\n[store]\npath = \"..\"\n"),
    );
    ws.write("proj/labels/a.csv", "scene_000,chair\n");
    let out = common::Workspace::cmd(
        &ws,
        env!("CARGO_BIN_EXE_affmap-testkit"),
        &["run", "proj/p.toml", "-q"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert_eq!(files_of(&ws.path().join("mine")), before);
    // A new folder, or an empty one, becomes a store, marked as one.
    std::fs::create_dir(ws.path().join("empty")).unwrap();
    for dir in ["empty", "new/store"] {
        let out = ws.testkit(&["run", "p.toml", "-q", "--store", dir]);
        assert_eq!(out.status.code(), Some(0), "{dir}: {}", text(&out.stderr));
        assert!(
            ws.path().join(dir).join("affmap-store.json").is_file(),
            "{dir}"
        );
    }
    // A store from before markers (only what affmap writes in it) is adopted.
    std::fs::remove_file(ws.path().join("empty/affmap-store.json")).unwrap();
    let (code, v) = ws.run_json("p.toml", &["--store", "empty"]);
    assert_eq!(code, 0);
    assert!(ran(&v).is_empty(), "{:?}", ran(&v));
}

#[test]
fn a_store_lock_that_is_a_link_is_refused_and_its_target_kept() {
    let ws = standard();
    assert_eq!(ws.testkit(&["run", "p.toml", "-q"]).status.code(), Some(0));
    let lock = ws.path().join(".affmap/store/lock");
    std::fs::remove_file(&lock).unwrap();
    ws.write("precious.txt", "do not truncate\n");
    std::os::unix::fs::symlink(ws.path().join("precious.txt"), &lock).unwrap();
    for args in [vec!["run", "p.toml", "-q"], vec!["gc", "p.toml"]] {
        let out = ws.testkit(&args);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("is a symbolic link"), "{args:?}: {err}");
        assert_eq!(
            std::fs::read_to_string(ws.path().join("precious.txt")).unwrap(),
            "do not truncate\n"
        );
    }
}

#[test]
fn export_o_writes_only_its_own_files() {
    let ws = standard();
    ws.write("notes.txt", "my notes\n");
    std::fs::create_dir(ws.path().join("jobs")).unwrap();
    let pipeline = std::fs::read(ws.path().join("p.toml")).unwrap();
    for target in ["slurm", "k8s"] {
        for (o, says) in [
            ("p.toml", "it is the pipeline file this command reads"),
            (
                "labels/a.csv",
                "the dataset's labels pattern \"labels/*.csv\" matches it",
            ),
            ("notes.txt", "is not a file affmap exported"),
            ("jobs", "it is a folder; -o names the file to write"),
            ("jobs/", "it is a folder; -o names the file to write"),
            (".affmap/store/x.sh", "it is inside the artefact store"),
            ("nowhere/x.sh", "its folder nowhere does not exist"),
            (
                "labels/jobs.csv",
                "the dataset's labels pattern \"labels/*.csv\" matches it",
            ),
        ] {
            let out = ws.testkit(&["export", target, "p.toml", "-o", o]);
            let err = text(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{target} -o {o}: {err}");
            assert!(err.contains(says), "{target} -o {o}: {err}");
        }
        assert_eq!(std::fs::read(ws.path().join("p.toml")).unwrap(), pipeline);
        assert_eq!(
            std::fs::read_to_string(ws.path().join("notes.txt")).unwrap(),
            "my notes\n"
        );
        assert_eq!(
            std::fs::read_to_string(ws.path().join("labels/a.csv")).unwrap(),
            "scene_000,chair\nscene_001,sofa\n"
        );
        // A new file, and then its own file again.
        let o = format!("jobs/learn.{target}");
        for _ in 0..2 {
            let out = ws.testkit(&["export", target, "p.toml", "-o", &o]);
            assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
        }
        // A link is not written through.
        std::os::unix::fs::symlink(ws.path().join("notes.txt"), ws.path().join("jobs/link"))
            .unwrap();
        let out = ws.testkit(&["export", target, "p.toml", "-o", "jobs/link"]);
        assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
        std::fs::remove_file(ws.path().join("jobs/link")).unwrap();
    }
}

#[test]
fn a_note_of_the_users_in_an_export_folder_stops_the_export_and_is_kept() {
    let ws = standard();
    ws.write("p.toml", &with_export("\"out\""));
    assert_eq!(ws.testkit(&["run", "p.toml", "-q"]).status.code(), Some(0));
    ws.write("out/my-notes.md", "what I saw in this run\n");
    // A change upstream makes the export new.
    ws.write(
        "p.toml",
        &with_export("\"out\"").replace("count = 4, seed = 7", "count = 4, seed = 8"),
    );
    let out = ws.testkit(&["run", "p.toml", "-q"]);
    let err = text(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("my-notes.md"), "{err}");
    assert_eq!(
        std::fs::read_to_string(ws.path().join("out/my-notes.md")).unwrap(),
        "what I saw in this run\n"
    );
    // A file of the export's changed by hand stops it too.
    std::fs::remove_file(ws.path().join("out/my-notes.md")).unwrap();
    let total = ws.path().join("out/total.json");
    let mut edited = std::fs::read(&total).unwrap();
    edited.extend_from_slice(b"\n");
    std::fs::write(&total, &edited).unwrap();
    let out = ws.testkit(&["run", "p.toml", "-q"]);
    let err = text(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("total.json"), "{err}");
    assert_eq!(std::fs::read(&total).unwrap(), edited);
}

#[test]
fn concurrent_runs_with_their_own_stores_export_to_one_folder_without_a_race() {
    let ws = standard();
    ws.write("p.toml", &with_export("\"out\""));
    let kids: Vec<_> = (0..6)
        .map(|i| {
            Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
                .args(["run", "p.toml", "-q", "--store", &format!("store-{i}")])
                .current_dir(ws.path())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for k in kids {
        let out = k.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    let mut names = entries_in(&ws.path().join("out"));
    names.sort();
    assert!(names.contains(&"provenance.json".to_owned()), "{names:?}");
    assert!(
        entries_in(ws.path())
            .iter()
            .all(|n| !n.starts_with(".out.") && !n.contains("affmap-export")),
        "{:?}",
        entries_in(ws.path())
    );
}

#[test]
fn the_provenance_records_the_pipeline_text_that_ran() {
    let ws = standard();
    let original = with_export("\"out\"").replace(
        "[stages.stats]\nkind = \"scene_stats\"\n",
        "[stages.stats]\nkind = \"scene_stats\"\nparams = { delay_ms = 300 }\n",
    );
    ws.write("p.toml", &original);
    // The run holds the lock and is building.
    let run = start_building(&ws);
    ws.write("p.toml", &format!("{original}\n# edited while it ran\n"));
    let out = run.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let prov: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.path().join("out/provenance.json")).unwrap())
            .unwrap();
    assert_eq!(prov["pipeline_toml"], original.as_str());
}

#[test]
fn gc_removes_nothing_it_cannot_key_without_force() {
    let ws = standard();
    assert_eq!(ws.testkit(&["run", "p.toml", "-q"]).status.code(), Some(0));
    let objects = ws.path().join(".affmap/store/objects");
    // The generator's entry goes (a disk cleanup, a partial copy of the store).
    std::fs::remove_dir_all(objects.join("gen_scenes")).unwrap();
    let before = files_of(&objects);
    let out = ws.testkit(&["gc", "p.toml"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("gc cannot tell which artefacts"), "{err}");
    assert!(err.contains("nothing was removed"), "{err}");
    assert_eq!(files_of(&objects), before);
    // The run rebuilds only the generator and reuses every other entry.
    let (code, v) = ws.run_json("p.toml", &[]);
    assert_eq!(code, 0);
    assert_eq!(ran(&v), ["gen"], "{:?}", jobs(&v));
    // With --force it removes what it cannot key.
    std::fs::remove_dir_all(objects.join("gen_scenes")).unwrap();
    let out = ws.testkit(&["gc", "p.toml", "--force"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(files_of(&objects).len() < before.len());
}

#[test]
fn a_source_replaced_while_a_run_reads_it_is_never_published_under_the_old_key() {
    let ws = standard();
    ws.write("p.toml", &slow_pipeline(400));
    let old = "scene_000,chair\nscene_001,sofa\n";
    let new = "scene_000,sofa\nscene_001,chair\nscene_002,bed\n";
    // The run holds the lock and is building.
    let run = start_building(&ws);
    // Replaced atomically, as an editor saves.
    ws.write("labels/.a.csv.new", new);
    std::fs::rename(
        ws.path().join("labels/.a.csv.new"),
        ws.path().join("labels/a.csv"),
    )
    .unwrap();
    let _ = run.wait_with_output().unwrap();
    // Back to the old labels: whatever is served must be what the old labels give.
    ws.write("labels/a.csv", old);
    let out = ws.testkit(&["run", "p.toml", "-q", "--verify"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let fresh = standard();
    fresh.write("p.toml", &slow_pipeline(400));
    assert_eq!(
        fresh.testkit(&["run", "p.toml", "-q"]).status.code(),
        Some(0)
    );
    let served = common::store_outputs_except_timings(&ws.path().join(".affmap/store"));
    let want = common::store_outputs_except_timings(&fresh.path().join(".affmap/store"));
    for (k, v) in &want {
        if k.contains("label_join") || k.contains("summarise") {
            assert_eq!(served.get(k), Some(v), "{k}");
        }
    }
}

#[test]
fn verify_rereads_a_source_edited_in_place_with_its_size_and_mtime_kept() {
    let ws = standard();
    assert_eq!(ws.testkit(&["run", "p.toml", "-q"]).status.code(), Some(0));
    let labels = ws.path().join("labels/a.csv");
    let mtime = std::fs::metadata(&labels).unwrap().modified().unwrap();
    // Same length, same mtime.
    std::fs::write(&labels, "scene_000,sofa_\nscene_001,sofa\n").unwrap();
    std::fs::File::options()
        .write(true)
        .open(&labels)
        .unwrap()
        .set_modified(mtime)
        .unwrap();
    let out = ws.testkit(&["run", "p.toml", "--verify"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("--verify: read "), "{err}");
    let (code, v) = ws.run_json("p.toml", &["--verify"]);
    assert_eq!(code, 0);
    assert!(ran(&v).is_empty(), "{:?}", ran(&v));
    // The label stages were rebuilt from the edit: the join holds "sofa_".
    let outputs = common::store_outputs(&ws.path().join(".affmap/store"));
    assert!(
        outputs
            .iter()
            .any(|(k, b)| k.contains("label_join") && text(b).contains("sofa_")),
        "the edit was not read"
    );
}

#[test]
fn bad_values_and_paths_get_messages_that_say_what_is_wrong() {
    let ws = standard();
    // A folder where a label file is named, and a glob that matches nothing.
    std::fs::create_dir_all(ws.path().join("labels/more")).unwrap();
    let cases: Vec<(String, Vec<&str>, i32, String)> = vec![
        (
            PIPELINE.replace(
                "labels = { glob = \"labels/*.csv\" }",
                "labels = { files = [\"labels/more\"] }",
            ),
            vec![],
            2,
            "\"labels/more\" is a folder, not a file".into(),
        ),
        (
            PIPELINE.replace("labels/*.csv", "nothere/*.csv"),
            vec![],
            2,
            format!(
                "matches no files (patterns are relative to the pipeline file's directory: {})",
                std::fs::canonicalize(ws.path()).unwrap().display()
            ),
        ),
        (
            PIPELINE.to_owned(),
            vec!["-j", "100000"],
            2,
            "100000 threads per job is more than the 1024 affmap allows".into(),
        ),
    ];
    for (file, extra, code, says) in cases {
        ws.write("q.toml", &file);
        let mut args = vec!["run", "q.toml", "-q"];
        args.extend(extra);
        let t0 = Instant::now();
        let out = ws.testkit(&args);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{says}: {err}");
        assert!(err.contains(&says), "{says}: {err}");
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "{says}: took {:?}",
            t0.elapsed()
        );
    }
    // A pipeline file that is not UTF-8: the line, column and byte.
    std::fs::write(ws.path().join("q.toml"), b"version = 1\n# caf\xe9 notes\n").unwrap();
    let out = ws.testkit(&["run", "q.toml", "-q"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("q.toml:2:6"), "{err}");
    assert!(err.contains("byte 17 (0xe9) is not valid UTF-8"), "{err}");
}

#[test]
fn params_outside_their_bounds_are_refused_at_load_naming_the_range() {
    let ws = Workspace::new();
    ws.write("p.toml", SYNTH);
    for (set, says) in [
        (
            "stages.voxels.params.floor={ iterations = 4294967295 }",
            "stages.voxels.params.floor.iterations: must be in [1, 100000]",
        ),
        (
            "stages.voxels.params.voxel_size_m=nan",
            "stages.voxels.params.voxel_size_m: must be in [0.005, 1] m, got NaN",
        ),
        (
            "stages.features.params.theta_step_rad=inf",
            "stages.features.params.theta_step_rad: must be in (0, 6.283185307179586] rad, got inf",
        ),
        (
            "stages.rooms.params.room_size_m=[3, -inf]",
            "stages.rooms.params.room_size_m: must be in [3, 10] m, got -inf (at room_size_m[1])",
        ),
        (
            "stages.clouds.params.outliers={ radius_m = 0.05, min_neighbours = 99999999 }",
            "stages.clouds.params.outliers.min_neighbours: must be in [0, 10000]",
        ),
    ] {
        let t0 = Instant::now();
        let out = common::affmap(ws.path(), &["run", "p.toml", "-q", "-P", set]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(says), "{set}: {err}");
        assert!(t0.elapsed() < Duration::from_secs(20), "{set}");
        assert!(
            !ws.path().join(".affmap").exists(),
            "{set} created the store"
        );
    }
}

#[test]
fn a_grid_larger_than_the_memory_budget_is_refused_before_it_is_allocated() {
    let ws = Workspace::new();
    ws.write("p.toml", SYNTH);
    let t0 = Instant::now();
    let out = common::affmap(
        ws.path(),
        &[
            "run",
            "p.toml",
            "-q",
            "--memory-mb",
            "512",
            "-P",
            "stages.voxels.params.voxel_size_m=0.02",
            "-P",
            "stages.rooms.params.room_size_m=[8, 8]",
            "-P",
            "stages.rooms.params.camera={ downsample = 16 }",
        ],
    );
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("at voxel_size_m = 0.02), about "), "{err}");
    assert!(
        err.contains("more than this job's memory budget of"),
        "{err}"
    );
    assert!(err.contains("crop"), "{err}");
    assert!(err.contains("512 MiB"), "{err}");
    assert!(
        t0.elapsed() < Duration::from_secs(120),
        "took {:?}",
        t0.elapsed()
    );
}

#[test]
fn synth_never_overwrites_an_edited_file_without_keeping_it() {
    let ws = Workspace::new();
    // One small room into `data`, with `extra` flags.
    let args = |extra: &[&'static str]| {
        let mut a = vec![
            "synth",
            "-q",
            "--rooms",
            "1",
            "--min-size",
            "3",
            "--max-size",
            "3",
            "--downsample",
            "16",
            "--out",
            "data",
        ];
        a.extend_from_slice(extra);
        a
    };
    let synth = |extra: &[&'static str]| common::affmap(ws.path(), &args(extra));
    let out = synth(&[]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    // The same again replaces its own files.
    let out = synth(&["--seed", "5"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    // Labels edited (the label editor's save), and a note of the user's.
    let labels = ws.path().join("data/labels.parquet");
    let mut edited = std::fs::read(&labels).unwrap();
    edited.extend_from_slice(b"edited");
    std::fs::write(&labels, &edited).unwrap();
    ws.write("data/rooms.json", "{\"mine\": true}\n");
    let out = synth(&[]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("labels.parquet"), "{err}");
    assert!(err.contains("--force"), "{err}");
    assert_eq!(std::fs::read(&labels).unwrap(), edited);
    assert_eq!(
        std::fs::read_to_string(ws.path().join("data/rooms.json")).unwrap(),
        "{\"mine\": true}\n"
    );
    // --force keeps each as a backup and says so.
    let out = synth(&["--force"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("labels.parquet.bak"), "{err}");
    assert_eq!(
        std::fs::read(ws.path().join("data/labels.parquet.bak")).unwrap(),
        edited
    );
    assert_eq!(
        std::fs::read_to_string(ws.path().join("data/rooms.json.bak")).unwrap(),
        "{\"mine\": true}\n"
    );
    assert_ne!(std::fs::read(&labels).unwrap(), edited);
    // Three at once into one folder: one after the other, each replacing the last one's.
    let kids: Vec<_> = ["11", "12", "13"]
        .into_iter()
        .map(|seed| {
            Command::new(env!("CARGO_BIN_EXE_affmap-e2e"))
                .args(args(&["--seed", seed]))
                .current_dir(ws.path())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for k in kids {
        let out = k.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    let out = synth(&[]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
}

#[test]
fn cluster_and_store_settings_out_of_range_are_refused_before_anything_is_written() {
    let ws = standard();
    ws.write("f.txt", "a file of mine\n");
    for (args, says) in [
        (
            vec![
                "export",
                "slurm",
                "p.toml",
                "-P",
                "tasks.scene_batches=4000000000",
            ],
            "tasks.scene_batches must be between 1 and 10000",
        ),
        (
            vec!["export", "k8s", "p.toml", "-P", "tasks.ranks=4000000000"],
            "tasks.ranks must be between 1 and 65536",
        ),
        (
            vec![
                "run",
                "p.toml",
                "-q",
                "-P",
                "resources.memory_mb=9223372036854775807",
            ],
            "resources.memory_mb: must be at most 67108864",
        ),
        (
            vec!["run", "p.toml", "-q", "--memory-mb", "18446744073709551615"],
            "--memory-mb",
        ),
        (
            vec!["run", "p.toml", "-q", "--store", "f.txt"],
            "f.txt is not an affmap artefact store (it is a file, not a folder)",
        ),
    ] {
        let t0 = Instant::now();
        let out = ws.testkit(&args);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(t0.elapsed() < Duration::from_secs(20), "{args:?}");
    }
    assert_eq!(
        std::fs::read_to_string(ws.path().join("f.txt")).unwrap(),
        "a file of mine\n"
    );
    assert!(!ws.path().join(".affmap/store/objects").exists());
    // gc with a misspelt --store makes no folder.
    let out = ws.testkit(&["gc", "p.toml", "--store", "stroe"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("there is no artefact store at stroe"), "{err}");
    assert!(!ws.path().join("stroe").exists());
}

#[test]
fn a_map_fold_the_split_does_not_make_is_a_config_error() {
    let ws = Workspace::new();
    ws.write("scans/room_000.mcap", "");
    ws.write("labels.parquet", "");
    let pipeline = format!(
        "{}\n[stages.svm]\nkind = \"train\"\ninputs = {{ features = \"features.features\", \
         split = \"split.split\" }}\nparams = {{ method = \"linear_svm_tuned\"{{TRAIN}} }}\n\n\
         [stages.maps]\nkind = \"affordance_map\"\ninputs = {{ features = \"features.features\", \
         grid = \"voxels.grid\", cloud = \"clouds.cloud\", models = \"svm.models\", split = \
         \"split.split\" }}\nparams = {{ fold = {{FOLD}} }}\n",
        common::LEARNING_UPSTREAM
    );
    for (train, fold, says) in [
        (
            "",
            "99",
            "stages.maps.params.fold: is not a fold of the split \"split\", which makes folds 0 to 1 (k = 2)",
        ),
        (
            ", folds = [0]",
            "1",
            "stages.maps.params.fold: is not a fold the train stage \"svm\" trains (its folds are [0])",
        ),
    ] {
        ws.write(
            "p.toml",
            &pipeline.replace("{TRAIN}", train).replace("{FOLD}", fold),
        );
        let out = common::affmap(ws.path(), &["run", "p.toml", "-q"]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(says), "{err}");
        assert!(!ws.path().join(".affmap").exists());
    }
    // A fold there is passes the check (and the run goes on to read the scans).
    ws.write(
        "p.toml",
        &pipeline.replace("{TRAIN}", "").replace("{FOLD}", "1"),
    );
    let out = common::affmap(ws.path(), &["plan", "p.toml"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
}
