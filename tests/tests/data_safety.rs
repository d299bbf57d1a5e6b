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
    let run = Command::new(env!("CARGO_BIN_EXE_affmap-testkit"))
        .args(["run", "p.toml", "-q", "-j", "1"])
        .current_dir(ws.path())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The run holds the lock and is building.
    let tmp = ws.path().join(".affmap/store/tmp");
    wait_for("the run to start building", 60, || {
        !entries_in(&tmp).is_empty()
    });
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
            "stages.rooms.params.camera.headings: must be in 1..=3600 (a full turn in 0.1° \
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
