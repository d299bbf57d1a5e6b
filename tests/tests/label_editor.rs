//! `affmap label` end to end: the learning pipeline (`configs/ci_learn.toml`, eight synthetic
//! rooms, labels as a file) is run, the editor is started on it, and a real headless Chromium
//! (Playwright from Python, `tests/python/label_editor.py`) drives its page as a person would:
//! opens a room, moves a box and undoes it, deletes a box, draws one, sets its facing on the
//! dial, is refused three bad edits with the split stage's messages, accepts a suggestion
//! (the map's detection), saves, and then is refused a save after the file changed on disk.
//! The label file is read back row by row, the screenshots are checked for drawn content, and
//! the next `affmap run` reruns the split and what follows it, nothing before.

#![allow(clippy::unwrap_used, missing_docs)]

mod common;

use std::collections::BTreeSet;
use std::io::BufRead as _;
use std::path::Path;
use std::process::{Command, Stdio};

use common::{affmap, ran, synth_learning_rooms, text};
use stages::core::formats::labels::{LabelRecord, read_label_file};

fn run_json(dir: &Path) -> serde_json::Value {
    let out = affmap(dir, &["run", "ci_learn.toml", "--json", "-q"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Kills the editor when the test ends, however it ends.
struct Editor(std::process::Child);
impl Drop for Editor {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn a_person_edits_labels_in_the_browser_and_only_the_label_stages_rerun() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    synth_learning_rooms(dir);
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ci_learn.toml");
    std::fs::copy(&cfg, dir.join("ci_learn.toml")).unwrap();
    let first = run_json(dir);
    let label_file = dir.join("labels.parquet");
    let original = read_label_file(&label_file).unwrap();
    let original_bytes = std::fs::read(&label_file).unwrap();

    // Pipelines it cannot edit, and a scene it does not have: clear errors, exit 2.
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ci_tiny.toml");
    let e = affmap(dir, &["label", tiny.to_str().unwrap()]);
    assert_eq!(e.status.code(), Some(2));
    assert!(
        text(&e.stderr).contains("dataset.labels comes from stage output rooms.labels"),
        "{}",
        text(&e.stderr)
    );
    let e = affmap(dir, &["label", "ci_learn.toml", "--scene", "room_0"]);
    assert_eq!(e.status.code(), Some(2));
    assert!(
        text(&e.stderr).contains("--scene \"room_0\": no labelled scene of that name"),
        "{}",
        text(&e.stderr)
    );

    // The editor: its first line says where the page is.
    let mut child = Command::new(env!("CARGO_BIN_EXE_affmap-e2e"))
        .args(["label", "ci_learn.toml", "--scene", "room_000"])
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let editor = Editor(child);
    let mut line = String::new();
    std::io::BufReader::new(stdout)
        .read_line(&mut line)
        .unwrap();
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://127.0.0.1:"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_owned();

    // Requests not addressed to it (DNS rebinding), and POSTs a form of another site could
    // send, are refused.
    let addr = url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_owned();
    let raw = |req: String| {
        use std::io::{Read as _, Write as _};
        let mut c = std::net::TcpStream::connect(&addr).unwrap();
        c.write_all(req.as_bytes()).unwrap();
        let mut out = String::new();
        c.read_to_string(&mut out).unwrap();
        out
    };
    let r =
        raw("GET /api/session HTTP/1.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n".into());
    assert!(r.starts_with("HTTP/1.1 403"), "{r}");
    let r = raw(format!(
        "POST /api/save HTTP/1.1\r\nHost: {addr}\r\nContent-Type: text/plain\r\n\
         Content-Length: 2\r\nConnection: close\r\n\r\n{{}}"
    ));
    assert!(r.starts_with("HTTP/1.1 415"), "{r}");
    let r = raw(format!(
        "GET /api/session HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    ));
    assert!(
        r.starts_with("HTTP/1.1 200") && r.contains("\"labels.parquet\""),
        "{r}"
    );

    let spec = serde_json::json!({
        "scene": "room_000",
        "affordance": "sitting_working",
        "draw": [2.0, 2.0, 2.4, 2.3],
        "label_file": label_file,
    });
    let spec_path = dir.join("spec.json");
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let out = dir.join("shots");
    std::fs::create_dir_all(&out).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/label_editor.py");
    let py = Command::new("python3")
        .arg(&script)
        .arg(&url)
        .arg(&out)
        .arg(&spec_path)
        .output()
        .expect("python3 with Playwright is needed; run `bash scripts/test.sh`");
    let result: serde_json::Value = std::fs::read_to_string(out.join("result.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    assert!(
        py.status.success(),
        "the browser session failed:\n{}{}\n{result:#}",
        text(&py.stdout),
        text(&py.stderr)
    );
    drop(editor);

    // The refusals carried the split's words.
    for (k, part) in [
        ("refused_inverted", "z range [1.9, "),
        (
            "refused_affordance",
            "unknown affordance \"sitting_on_air\" (known: ",
        ),
    ] {
        let m = result[k].as_str().unwrap();
        assert!(
            m.starts_with("Refused") && m.contains("labels.parquet: row "),
            "{k}: {m}"
        );
        assert!(m.contains(part), "{k}: {m}");
    }
    // A box reaching past a wall: refused in the page, naming the wall and the room's span;
    // dragged past it: clipped.
    let m = result["refused_outside"].as_str().unwrap();
    assert!(
        m.starts_with("Refused (set x max): 30 is ")
            && m.contains("m past the room's wall at x ")
            && m.contains("the room spans x "),
        "{m}"
    );
    assert!(
        result["clipped"]["message"]
            .as_str()
            .unwrap()
            .starts_with("move (clipped to the room)")
    );
    // Typed facing ranges, either end first; zoom and pan; the box list's names.
    assert_eq!(result["typed_theta"].as_array().unwrap().len(), 2);
    assert!((result["zoom"]["pan_px"].as_f64().unwrap() - 60.0).abs() <= 1.0);
    assert!(
        result["names"]
            .as_array()
            .unwrap()
            .iter()
            .all(|n| n.as_str().unwrap().contains(" row "))
    );
    assert!(
        result["conflict"]
            .as_str()
            .unwrap()
            .contains("changed on disk")
    );
    assert!(result["tooltip"].as_str().unwrap().starts_with("score "));

    // The file as saved (the page's last save was refused, and the test's own rewrite after
    // the first save kept its rows): every original row but the deleted one, in order and
    // bit for bit, then the drawn box and the accepted suggestion.
    let rows = read_label_file(&label_file).unwrap();
    let deleted: LabelRecord = serde_json::from_value(result["deleted"].clone()).unwrap();
    let kept: Vec<LabelRecord> = {
        let mut v = original.clone();
        let i = v.iter().position(|r| *r == deleted).unwrap();
        v.remove(i);
        v
    };
    assert_eq!(rows.len(), kept.len() + 2);
    assert_eq!(rows[..kept.len()], kept[..]);
    let drawn = &rows[kept.len()];
    assert_eq!(
        (
            drawn.scene.as_str(),
            drawn.affordance.as_str(),
            drawn.source.as_str()
        ),
        ("room_000", "sitting_working", "affmap label")
    );
    // Drawn by mouse on a plan of ~70 pixels per metre: within 2 pixels of where it was asked.
    let b = drawn.bounds;
    for (got, want) in [(b[0], 2.0), (b[1], 2.4), (b[2], 2.0), (b[3], 2.3)] {
        assert!(close(got, want, 0.03), "drawn box {b:?}");
    }
    // Its z range is the skeleton's torso height ± one voxel (map frame, from the grid), its
    // facing what the dial's handles were dragged to (0.6 and 1.2 rad, within a pixel's angle).
    let grid_dir = common::job_outputs(dir, &first, "voxels", "grid");
    let grid = stages::core::formats::grid::Grid::read(&stages::core::formats::grid::grid_file(
        &grid_dir["room_000"],
    ))
    .unwrap();
    let m = grid.aligned_from_map().try_inverse().unwrap();
    let [nx, ny, _] = grid.meta.dims;
    let v = grid.meta.voxel_size_m;
    let torso =
        stages::core::skeleton::builtin(stages::core::affordance::Affordance::SITTING_WORKING)
            .unwrap()
            .torso_height_m;
    let z_of = |z: f64| {
        let p = nalgebra::Vector4::new(
            grid.meta.origin_m[0] + nx as f64 * v / 2.0,
            grid.meta.origin_m[1] + ny as f64 * v / 2.0,
            z,
            1.0,
        );
        (m * p)[2]
    };
    assert!(
        close(b[4], z_of(torso - v), 1e-9) && close(b[5], z_of(torso + v), 1e-9),
        "{b:?}"
    );
    assert!(
        close(b[6], 0.6, 0.03) && close(b[7], 1.2, 0.03),
        "facing {b:?}"
    );

    // The accepted suggestion: the map's detection ± one voxel, ± 0.3 rad, saying so.
    let acc = &rows[kept.len() + 1];
    let det = &result["accepted"]["detection"];
    let (x, y, z, th) = (
        det["x"].as_f64().unwrap(),
        det["y"].as_f64().unwrap(),
        det["z"].as_f64().unwrap(),
        det["theta"].as_f64().unwrap(),
    );
    let want = [x - v, x + v, y - v, y + v, z - v, z + v, th - 0.3, th + 0.3];
    for k in 0..8 {
        assert!(
            close(acc.bounds[k], want[k], 1e-9),
            "{:?} vs {want:?}",
            acc.bounds
        );
    }
    assert!(
        acc.source.starts_with("affmap label: accepted ssvm_f1"),
        "{}",
        acc.source
    );
    // The detection is one of the map's, in the map frame.
    let maps = common::job_outputs(dir, &first, "maps", "map");
    let poses = stages::core::formats::map::read_map_poses(
        &maps["room_000"].join("sitting_working/detections.parquet"),
    )
    .unwrap();
    let i = result["accepted"]["index"].as_u64().unwrap() as usize;
    let (p, score) = poses[i];
    let q = m * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
    assert!(close(q[0], x, 1e-9) && close(q[1], y, 1e-9) && close(q[2], z, 1e-9));
    assert_eq!(det["score"].as_f64().unwrap(), score);

    // The previous version is kept beside it.
    assert_eq!(
        std::fs::read(dir.join("labels.parquet.bak")).unwrap(),
        original_bytes
    );

    // The screenshots show a drawn room (checked by the script: the plan's cells, the boxes
    // and the suggestions each in enough pixels of their colours).
    for shot in ["room.png", "suggestion.png", "edited.png"] {
        assert!(out.join(shot).is_file(), "{shot}");
        assert!(
            result["shots"][shot]["cells"].as_u64().unwrap() > 1000,
            "{result:#}"
        );
    }

    // The next run reruns the split and everything after it, and nothing before it.
    let after = run_json(dir);
    let stages_ran: BTreeSet<String> = ran(&after)
        .into_iter()
        .map(|j| j.split('[').next().unwrap().to_owned())
        .collect();
    let want: BTreeSet<String> = [
        "split", "ssvm", "svm", "svm_c1", "zsvm", "gaussian", "gbt", "evaluate", "maps", "search",
        "report",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    assert_eq!(stages_ran, want, "{after}");
}
