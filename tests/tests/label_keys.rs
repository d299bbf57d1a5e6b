//! Labels enter the keys by their files' names and content, not by where they are kept: moving
//! a generator's labels into label files (byte for byte) makes nothing stale, and editing the
//! copy reruns what reads labels, naming the file.

mod common;

use common::{affmap, job_outputs, run_json, stage_json, text};

/// The learning tests' upstream over rooms a generating stage writes, labels and all.
fn pipeline() -> String {
    let dataset =
        "[dataset]\nscenes = { stage = \"rooms.scans\" }\nlabels = { stage = \"rooms.labels\" }\n";
    common::learning_upstream("label_keys", dataset, "")
        + r#"
[stages.rooms]
kind = "synth_scenes"
params = { rooms = 8, seed = 3, room_size_m = [4.0, 5.0], camera = { downsample = 16 } }
"#
}

#[test]
fn labels_copied_byte_for_byte_from_a_stage_into_files_make_nothing_stale() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    let pipeline = pipeline();
    std::fs::write(dir.join("p.toml"), &pipeline).unwrap();
    let v = run_json(dir, "p.toml", ".affmap");
    let split_key = stage_json(&v, "split")["jobs"][0]["key"].clone();

    // The generator's label files, copied into a folder of the user's.
    let slot = &job_outputs(dir, &v, "rooms", "labels")[""];
    std::fs::create_dir_all(dir.join("labels")).unwrap();
    let mut names = Vec::new();
    for e in std::fs::read_dir(slot).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        std::fs::copy(&p, dir.join("labels").join(&name)).unwrap();
        names.push(name);
    }
    assert_eq!(names, ["labels.parquet"]);
    let by_file = pipeline.replace(
        "labels = { stage = \"rooms.labels\" }",
        "labels = { files = [\"labels/labels.parquet\"] }",
    );
    std::fs::write(dir.join("p.toml"), &by_file).unwrap();
    let out = affmap(dir, &["status", "p.toml", "--why", "--store", ".affmap"]);
    let status = text(&out.stdout);
    assert!(status.contains("split: fresh"), "{status}");
    let v = run_json(dir, "p.toml", ".affmap");
    assert_eq!(v["counts"]["ran"].as_u64().unwrap_or(0), 0, "{v}");
    assert_eq!(stage_json(&v, "split")["jobs"][0]["key"], split_key);
    // A glob naming the same file is the same key too.
    let by_glob = pipeline.replace(
        "labels = { stage = \"rooms.labels\" }",
        "labels = { glob = \"labels/*.parquet\" }",
    );
    std::fs::write(dir.join("p.toml"), &by_glob).unwrap();
    let v = run_json(dir, "p.toml", ".affmap");
    assert_eq!(v["counts"]["ran"].as_u64().unwrap_or(0), 0, "{v}");

    // Editing the copy reruns the split, and the reason names the file.
    common::python_run(
        "held_out.py",
        &[
            "drop-first-row".as_ref(),
            dir.join("labels/labels.parquet").as_os_str(),
        ],
    );
    let out = affmap(dir, &["status", "p.toml", "--why", "--store", ".affmap"]);
    let status = text(&out.stdout);
    assert!(
        status.contains("split: stale\n  stale: input \"labels\" changed (files labels.parquet)"),
        "{status}"
    );
    let v = run_json(dir, "p.toml", ".affmap");
    assert_eq!(v["counts"]["ran"], 1, "{v}");
    assert_ne!(stage_json(&v, "split")["jobs"][0]["key"], split_key);
}
