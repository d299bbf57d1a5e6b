//! The nightly-reprocessing recipe of the README, run as cron would run it.
#![allow(missing_docs, clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::Command;

use common::{ran, standard, text};

/// The crontab line between the README's `<!-- crontab -->` markers, with its schedule fields
/// removed: the command cron runs.
fn crontab_command() -> String {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md"))
            .unwrap();
    let block = readme
        .split("<!-- crontab -->")
        .nth(1)
        .expect("README.md has a <!-- crontab --> block");
    let line = block
        .lines()
        .map(str::trim)
        .find(|l| l.starts_with(|c: char| c.is_ascii_digit() || c == '*'))
        .expect("a crontab line");
    let fields: Vec<&str> = line.splitn(6, ' ').collect();
    assert_eq!(fields.len(), 6, "not a crontab line: {line}");
    fields[5].to_owned()
}

fn nightly(ws: &Path, cmd: &str) -> (i32, Option<serde_json::Value>) {
    // Cron runs the command with /bin/sh and a minimal environment.
    let repo = std::fs::canonicalize(Path::new(env!("CARGO_MANIFEST_DIR")).join("..")).unwrap();
    let cmd = cmd
        .replace("/srv/affmap", &ws.display().to_string())
        .replace(
            "scripts/nightly.sh",
            &repo.join("scripts/nightly.sh").display().to_string(),
        )
        .replace("configs/demo.toml", "p.toml");
    let out = Command::new("/bin/sh")
        .args(["-c", &cmd])
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .env("HOME", ws)
        .env("AFFMAP", env!("CARGO_BIN_EXE_affmap-testkit"))
        .output()
        .unwrap();
    let latest = ws.join(".affmap/nightly/latest.json");
    let v = std::fs::read(&latest)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    assert!(
        out.status.code().is_some(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    (out.status.code().unwrap(), v)
}

#[test]
fn the_nightly_cron_recipe_reruns_only_what_a_label_edit_touches() {
    let cmd = crontab_command();
    assert!(cmd.contains("scripts/nightly.sh"), "{cmd}");
    let ws = standard();
    let (code, v) = nightly(ws.path(), &cmd);
    assert_eq!(code, 0);
    assert_eq!(ran(&v.unwrap()).len(), 8);
    // Nothing changed: every job a hit.
    let (code, v) = nightly(ws.path(), &cmd);
    assert_eq!(code, 0);
    assert!(ran(&v.unwrap()).is_empty());
    // Labels edited (as a labelling tool would, in place): only the stages that read labels
    // and what is downstream of them.
    ws.write("labels/a.csv", "scene_000,chair\nscene_001,table\n");
    let (code, v) = nightly(ws.path(), &cmd);
    assert_eq!(code, 0);
    assert_eq!(ran(&v.unwrap()), ["join", "summary"]);
    let summaries = std::fs::read_dir(ws.path().join(".affmap/nightly"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with("Z.json")
        })
        .count();
    assert!(summaries >= 1);

    // A run still going when the next starts: the newcomer exits 3 at once and says so.
    let lock = ws.path().join(".affmap/store/lock");
    let holder = std::fs::File::open(&lock).unwrap();
    holder.lock().unwrap();
    let (code, _) = nightly(ws.path(), &cmd);
    assert_eq!(code, 3);
    let skipped = std::fs::read_to_string(ws.path().join(".affmap/nightly/skipped.log")).unwrap();
    assert!(
        skipped.contains("another affmap run holds the store lock"),
        "{skipped}"
    );
    drop(holder);

    // A failing stage: a non-zero exit for cron to report, and the log names it.
    ws.write("labels/a.csv", "scene_000\n");
    let (code, _) = nightly(ws.path(), &cmd);
    assert_ne!(code, 0);
}
