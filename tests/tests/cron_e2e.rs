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

/// The crontab command as cron would start it (/bin/sh, a minimal environment), in `ws`;
/// `path_first` goes before /usr/bin:/bin on PATH.
fn cron_command(ws: &Path, cmd: &str, path_first: Option<&Path>) -> Command {
    cron_command_in(ws, cmd, path_first, false)
}

/// As [`cron_command`]; `container`: in a PID namespace of its own (`unshare --pid --fork`),
/// as a container starts it, so every start's shell has the same pid.
fn cron_command_in(ws: &Path, cmd: &str, path_first: Option<&Path>, container: bool) -> Command {
    let repo = std::fs::canonicalize(Path::new(env!("CARGO_MANIFEST_DIR")).join("..")).unwrap();
    let cmd = cmd
        .replace("/srv/affmap", &ws.display().to_string())
        .replace(
            "scripts/nightly.sh",
            &repo.join("scripts/nightly.sh").display().to_string(),
        )
        .replace("configs/demo.toml", "p.toml");
    let path = match path_first {
        Some(p) => format!("{}:/usr/bin:/bin", p.display()),
        None => "/usr/bin:/bin".to_owned(),
    };
    let mut c = if container {
        let mut c = Command::new("unshare");
        c.args(["--pid", "--fork", "/bin/sh"]);
        c
    } else {
        Command::new("/bin/sh")
    };
    c.args(["-c", &cmd])
        .env_clear()
        .env("PATH", path)
        .env("HOME", ws)
        .env("AFFMAP", env!("CARGO_BIN_EXE_affmap-testkit"));
    c
}

fn nightly(ws: &Path, cmd: &str) -> (i32, Option<serde_json::Value>) {
    let out = cron_command(ws, cmd, None).output().unwrap();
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
                .ends_with(".json")
        })
        .count();
    // Three runs, three summaries (plus latest.json).
    assert_eq!(summaries, 4);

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

#[test]
fn two_nightly_starts_in_the_same_second_keep_both_records() {
    same_second_starts(false);
}

/// In containers (a PID namespace each) every start's shell has the same pid: the ids must
/// not rest on it, and the skipped start must touch nothing of the running one's.
#[test]
fn two_nightly_starts_in_one_second_in_containers_keep_both_records() {
    let can = Command::new("unshare")
        .args(["--pid", "--fork", "/bin/true"])
        .status()
        .is_ok_and(|s| s.success());
    if !can {
        // Needs root (CI runs as root, where this always runs).
        assert_ne!(
            std::env::var("CI").as_deref(),
            Ok("true"),
            "unshare --pid is not available on CI"
        );
        eprintln!("skipped: unshare --pid needs root");
        return;
    }
    same_second_starts(true);
}

fn same_second_starts(container: bool) {
    let cmd = crontab_command();
    let ws = standard();
    ws.write(
        "p.toml",
        &common::PIPELINE.replace(
            "[stages.stats]\nkind = \"scene_stats\"\n",
            "[stages.stats]\nkind = \"scene_stats\"\nparams = { delay_ms = 1500 }\n",
        ),
    );
    // Both starts see the same clock second.
    let shim = ws.path().join("shim");
    ws.write(
        "shim/date",
        "#!/bin/sh\ncase \"$*\" in *%Y%m%dT*) echo 20261216T023000Z ;; *) exec /bin/date \"$@\" ;; esac\n",
    );
    Command::new("chmod")
        .args(["+x", &shim.join("date").display().to_string()])
        .status()
        .unwrap();
    let first = cron_command_in(ws.path(), &cmd, Some(&shim), container)
        .spawn()
        .unwrap();
    let tmp = ws.path().join(".affmap/store/tmp");
    let t0 = std::time::Instant::now();
    while std::fs::read_dir(&tmp).map_or(true, |mut r| r.next().is_none()) {
        assert!(t0.elapsed().as_secs() < 60, "the first run did not start");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let second = cron_command_in(ws.path(), &cmd, Some(&shim), container)
        .output()
        .unwrap();
    assert_eq!(second.status.code(), Some(3));
    let first = first.wait_with_output().unwrap();
    assert_eq!(first.status.code(), Some(0));
    let dir = ws.path().join(".affmap/nightly");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let summaries: Vec<&String> = names
        .iter()
        .filter(|n| n.starts_with("20261216T023000Z-") && n.ends_with(".json"))
        .collect();
    assert_eq!(summaries.len(), 1, "{names:?}");
    let logs = names
        .iter()
        .filter(|n| n.ends_with(".log") && n.starts_with("2026"))
        .count();
    assert_eq!(logs, 2, "{names:?}");
    assert!(!names.iter().any(|n| n.contains("partial")), "{names:?}");
    // The running one's summary is whole, and latest.json is it.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join(summaries[0])).unwrap()).unwrap();
    assert_eq!(ran(&summary).len(), 8);
    let latest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("latest.json")).unwrap()).unwrap();
    assert_eq!(latest, summary);
    // The skipped one is on record under its own id.
    let skipped = std::fs::read_to_string(dir.join("skipped.log")).unwrap();
    let first_id = summaries[0].trim_end_matches(".json");
    assert!(skipped.contains("20261216T023000Z-"), "{skipped}");
    assert!(!skipped.contains(first_id), "{skipped}");
}
