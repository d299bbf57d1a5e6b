//! `affmap synth --out DIR` without losing a user's work: the dataset is generated into a
//! hidden folder inside `DIR`, then moved into place file by file, and a file already there is
//! only replaced when it is byte-identical to the new one or exactly what an earlier
//! `affmap synth` wrote there (`.affmap-synth.json` records each file's BLAKE3). A file that
//! was changed since (labels edited in the label editor, a `rooms.json` touched by hand) or
//! that synth never wrote stops the command before anything is replaced, naming it; with
//! `--force` it is kept as `<file>.bak` (`.bak.1`, … when that exists) and the run says so.
//! Files an earlier synth wrote that this one does not (fewer rooms) are removed when
//! unchanged, so the folder never mixes two datasets.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What synth records of the files it wrote.
pub const RECORD: &str = ".affmap-synth.json";
/// The lock one synth holds while it moves its files into place.
const LOCK: &str = ".affmap-synth.lock";

/// One file synth will not silently replace or remove.
#[derive(Debug)]
struct Conflict {
    rel: String,
    why: &'static str,
}

fn hash(p: &Path) -> Option<String> {
    pipeline::cache::hash::hash_file(p).ok()
}

fn read_record(out: &Path) -> BTreeMap<String, String> {
    std::fs::read(out.join(RECORD))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| {
            v.get("files")?.as_object().map(|m| {
                m.iter()
                    .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_owned())))
                    .collect()
            })
        })
        .unwrap_or_default()
}

/// A free `<file>.bak`, `<file>.bak.1`, ….
fn backup_name(dest: &Path) -> PathBuf {
    let name = dest
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut bak = dest.with_file_name(format!("{name}.bak"));
    let mut i = 1;
    while std::fs::symlink_metadata(&bak).is_ok() {
        bak = dest.with_file_name(format!("{name}.bak.{i}"));
        i += 1;
    }
    bak
}

/// The outcome of [`publish`]: what was kept as a backup and what was removed.
#[derive(Debug, Default)]
pub struct Published {
    /// (file, its backup) for every changed file `--force` replaced.
    pub backups: Vec<(PathBuf, PathBuf)>,
    /// Files of an earlier synth, unchanged, that this one does not write.
    pub removed: Vec<PathBuf>,
    /// Files replaced or written.
    pub written: usize,
}

/// Move what was generated in `staged` into `out` (see the module docs).
///
/// # Errors
/// `Err((exit code, message))`: 2 when a changed file stops it (nothing was replaced), 1 on
/// I/O failure.
pub fn publish(staged: &Path, out: &Path, force: bool) -> Result<Published, (u8, String)> {
    let io = |what: &str, p: &Path, e: &dyn std::fmt::Display| {
        (1u8, format!("cannot {what} {}: {e}", p.display()))
    };
    // One synth at a time moves files into `out` (two at once would each take the other's
    // files, not yet recorded, for the user's).
    let lock = out.join(LOCK);
    let _held = pipeline::export_dir::lock_file(&lock).map_err(|e| io("lock", &lock, &e))?;
    let mut new_files = Vec::new();
    pipeline::cache::hash::list_files(staged, staged, &mut new_files)
        .map_err(|e| io("list", staged, &e))?;
    new_files.sort();
    let previous = read_record(out);
    let mut hashes = BTreeMap::new();
    let mut conflicts = Vec::new();
    let mut stale = Vec::new();
    for rel in &new_files {
        let h = hash(&staged.join(rel)).ok_or_else(|| io("read", &staged.join(rel), &"?"))?;
        let dest = out.join(rel);
        match std::fs::symlink_metadata(&dest) {
            Err(_) => {}
            Ok(m) if !m.is_file() => conflicts.push(Conflict {
                rel: rel.clone(),
                why: "is not a regular file",
            }),
            Ok(_) => {
                let now = hash(&dest);
                if now.as_deref() != Some(h.as_str()) && now != previous.get(rel).cloned() {
                    conflicts.push(Conflict {
                        rel: rel.clone(),
                        why: if previous.contains_key(rel) {
                            "was changed since affmap synth wrote it"
                        } else {
                            "is there and was not written by affmap synth"
                        },
                    });
                }
            }
        }
        hashes.insert(rel.clone(), h);
    }
    for (rel, h) in &previous {
        if hashes.contains_key(rel) {
            continue;
        }
        let dest = out.join(rel);
        if !dest.is_file() {
            continue;
        }
        if hash(&dest).as_deref() == Some(h.as_str()) {
            stale.push(dest);
        } else {
            conflicts.push(Conflict {
                rel: rel.clone(),
                why: "is from an earlier affmap synth (which this one does not write) and was \
                      changed since",
            });
        }
    }
    if !conflicts.is_empty() && !force {
        let list: Vec<String> = conflicts
            .iter()
            .take(5)
            .map(|c| format!("{} {}", out.join(&c.rel).display(), c.why))
            .collect();
        let more = conflicts.len().saturating_sub(5);
        return Err((
            2,
            format!(
                "refusing to overwrite {} file{} in {}: {}{}; nothing was replaced. Move {} \
                 away, choose another --out, or rerun with --force to keep {} as <file>.bak",
                conflicts.len(),
                if conflicts.len() == 1 { "" } else { "s" },
                out.display(),
                list.join("; "),
                if more > 0 {
                    format!(" (and {more} more)")
                } else {
                    String::new()
                },
                if conflicts.len() == 1 { "it" } else { "them" },
                if conflicts.len() == 1 { "it" } else { "each" },
            ),
        ));
    }
    let mut done = Published::default();
    for c in &conflicts {
        let dest = out.join(&c.rel);
        let bak = backup_name(&dest);
        std::fs::rename(&dest, &bak).map_err(|e| io("back up", &dest, &e))?;
        done.backups.push((dest, bak));
    }
    for rel in &new_files {
        let (from, to) = (staged.join(rel), out.join(rel));
        if let Some(d) = to.parent() {
            std::fs::create_dir_all(d).map_err(|e| io("create", d, &e))?;
        }
        std::fs::rename(&from, &to).map_err(|e| io("move into place", &to, &e))?;
        done.written += 1;
    }
    for p in stale {
        std::fs::remove_file(&p).map_err(|e| io("remove", &p, &e))?;
        done.removed.push(p);
    }
    let record = serde_json::json!({
        "written_by": "affmap synth",
        "affmap_version": env!("CARGO_PKG_VERSION"),
        "files": hashes,
    });
    let bytes = serde_json::to_vec_pretty(&record).map_err(|e| io("write", out, &e))?;
    pipeline::cache::store::write_atomic(&out.join(RECORD), &bytes)
        .map_err(|e| io("write", &out.join(RECORD), &e))?;
    Ok(done)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn stage(dir: &Path, files: &[(&str, &str)]) -> PathBuf {
        let s = dir.join(format!(".staged-{}", files.len()));
        for (rel, text) in files {
            let p = s.join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, text).unwrap();
        }
        s
    }

    #[test]
    fn edited_files_stop_it_unless_forced_and_then_are_kept_as_backups() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("out");
        std::fs::create_dir_all(&out).unwrap();
        let first = stage(d.path(), &[("labels.parquet", "v1"), ("scans/a.mcap", "a")]);
        publish(&first, &out, false).unwrap();
        // Unchanged: replaced freely (and identical content is no conflict either).
        let again = stage(
            d.path(),
            &[("labels.parquet", "v2"), ("scans/a.mcap", "a"), ("x", "")],
        );
        publish(&again, &out, false).unwrap();
        assert_eq!(
            std::fs::read_to_string(out.join("labels.parquet")).unwrap(),
            "v2"
        );
        // Edited by the user: refused, nothing replaced.
        std::fs::write(out.join("labels.parquet"), "mine").unwrap();
        let third = stage(d.path(), &[("labels.parquet", "v3"), ("scans/a.mcap", "b")]);
        let (code, msg) = publish(&third, &out, false).unwrap_err();
        assert_eq!(code, 2);
        assert!(
            msg.contains("labels.parquet was changed since affmap synth wrote it"),
            "{msg}"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("labels.parquet")).unwrap(),
            "mine"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("scans/a.mcap")).unwrap(),
            "a"
        );
        // Forced: the edit kept as .bak, the stale unchanged file removed.
        let p = publish(&third, &out, true).unwrap();
        assert_eq!(
            std::fs::read_to_string(out.join("labels.parquet.bak")).unwrap(),
            "mine"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("labels.parquet")).unwrap(),
            "v3"
        );
        assert_eq!(p.backups.len(), 1);
        assert_eq!(p.removed, [out.join("x")]);
        // A file synth never wrote.
        std::fs::write(out.join("rooms.json"), "user's").unwrap();
        let fourth = stage(d.path(), &[("rooms.json", "[]")]);
        let (_, msg) = publish(&fourth, &out, false).unwrap_err();
        assert!(msg.contains("was not written by affmap synth"), "{msg}");
    }
}
