//! `export = { <slot> = "<dir>" }`: copying a finished artefact out of the store into a
//! directory a person opens (`reports/demo/`), without ever touching a user's files.
//!
//! A destination is checked twice:
//!
//! - **When the pipeline file is loaded** ([`check_destinations`], a config error, exit 2):
//!   it must not be the pipeline's own folder or one that holds it, the artefact store (or
//!   inside it, or holding it), a folder the dataset's scenes or labels are read from or one
//!   holding it (or a folder inside one where the input glob would read the export back),
//!   inside a `.git` folder, or another export's destination; and it must lie inside the
//!   project — the git work tree that holds the pipeline file (the folder above the
//!   pipeline's where there is none) — unless the file says
//!   `{ path = "…", outside_project = true }`.
//! - **Before it is replaced** ([`check_replaceable`]): a directory that is there already is
//!   only replaced if it is empty or carries the `provenance.json` that affmap writes into
//!   every export; anything else is refused with the path and what to do.
//!
//! Publishing ([`export_all`]) runs while the run holds the store lock: the artefact is copied
//! into a hidden sibling `.<dir>.affmap-tmp-<host>-<pid>-<n>`, the provenance written, the old
//! export renamed aside, the new one renamed into place and the old one removed — so a reader
//! sees the old export or the new one, never a mix. Siblings left by killed runs are swept
//! first (those of a process that no longer runs on this host, or older than a day).

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::config::{PipelineSpec, Source};
use crate::runner::{JobStatus, RunReport};

/// The file affmap writes into every export; its presence marks a directory affmap may
/// replace.
pub const MARKER: &str = "provenance.json";

/// A resolved export destination.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportTarget {
    /// As written in the file (`{name}` not replaced).
    pub written: String,
    /// Absolute, normalised, `{name}` replaced.
    pub dest: PathBuf,
    /// `outside_project = true`.
    pub outside_project: bool,
}

/// `p` made absolute with `.` and `..` resolved, symbolic links resolved for the part of it
/// that exists.
pub fn normalise(p: &Path) -> PathBuf {
    let p = if p.as_os_str().is_empty() {
        Path::new(".")
    } else {
        p
    };
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let mut out = PathBuf::new();
    for c in abs.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other.as_os_str()),
        }
    }
    // Resolve links in the longest existing prefix.
    let mut existing = out.clone();
    let mut rest = Vec::new();
    while !existing.exists() {
        match existing.file_name() {
            Some(n) => rest.push(n.to_os_string()),
            None => break,
        }
        if !existing.pop() {
            break;
        }
    }
    let mut real = std::fs::canonicalize(&existing).unwrap_or(existing);
    for n in rest.iter().rev() {
        real.push(n);
    }
    real
}

/// The project a pipeline file belongs to: the nearest folder holding it that has a `.git`,
/// else the folder above the pipeline's (the `configs/` + `../reports/` layout of a copy
/// without git).
pub fn project_root(pipeline_dir: &Path) -> PathBuf {
    let dir = normalise(pipeline_dir);
    dir.ancestors()
        .find(|a| a.join(".git").exists())
        .or_else(|| dir.parent().filter(|p| p.parent().is_some()))
        .map_or(dir.clone(), Path::to_path_buf)
}

/// Where a source reads from: the folder (a glob's literal prefix, a listed file's folder)
/// and, for a glob, the pattern's components below it (absolute, normalised).
struct InputDir {
    dir: PathBuf,
    pattern: Option<Vec<String>>,
}

impl InputDir {
    /// Whether a file written anywhere under `dest` (inside this folder) could match the
    /// pattern, so an export there would be read back as input.
    fn could_read_from(&self, dest: &Path) -> bool {
        let Some(pat) = &self.pattern else {
            return false;
        };
        let Ok(rest) = dest.strip_prefix(&self.dir) else {
            return false;
        };
        let rest: Vec<String> = rest
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        if pat.iter().any(|p| p.contains("**")) {
            return true;
        }
        pat.len() > rest.len()
            && rest
                .iter()
                .zip(pat)
                .all(|(r, p)| glob::Pattern::new(p).map_or(true, |g| g.matches(r)))
    }
}

fn source_dirs(base_dir: &Path, s: &Source) -> Vec<InputDir> {
    let Source::Files { patterns, is_glob } = s else {
        return vec![];
    };
    patterns
        .iter()
        .map(|pat| {
            let full = base_dir.join(pat);
            if !*is_glob {
                return InputDir {
                    dir: normalise(full.parent().unwrap_or(base_dir)),
                    pattern: None,
                };
            }
            let wild = |c: &Component<'_>| {
                c.as_os_str()
                    .to_string_lossy()
                    .contains(['*', '?', '[', '{'])
            };
            let lit: PathBuf = full
                .components()
                .take_while(|c| !wild(c))
                .map(|c| c.as_os_str())
                .collect();
            let pattern: Vec<String> = full
                .components()
                .skip_while(|c| !wild(c))
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            if pattern.is_empty() {
                // A glob without wildcards names one file.
                InputDir {
                    dir: normalise(full.parent().unwrap_or(base_dir)),
                    pattern: None,
                }
            } else {
                InputDir {
                    dir: normalise(&lit),
                    pattern: Some(pattern),
                }
            }
        })
        .collect()
}

/// How two paths are related, for messages.
fn overlap(dest: &Path, other: &Path) -> Option<&'static str> {
    if dest == other {
        Some("is")
    } else if other.starts_with(dest) {
        Some("contains")
    } else if dest.starts_with(other) {
        Some("is inside")
    } else {
        None
    }
}

/// Every problem with a pipeline's export destinations, as (stage, slot, message). `sources`
/// are the folders inputs are read from, each with the key that names it in the file
/// (`dataset.labels`, `dataset.scenes.office`, `stages.maps.inputs.models`).
pub fn check_destinations(
    spec_file: &Path,
    base_dir: &Path,
    store_path: &Path,
    sources: &[(&str, &Source)],
    exports: &[(&str, &str, &ExportTarget)],
) -> Vec<(String, String, String)> {
    let mut problems = Vec::new();
    let pipeline_dir = normalise(base_dir);
    let root = project_root(base_dir);
    let store = normalise(store_path);
    let inputs: Vec<(String, InputDir)> = sources
        .iter()
        .flat_map(|(which, s)| {
            source_dirs(base_dir, s)
                .into_iter()
                .map(move |d| ((*which).to_owned(), d))
        })
        .collect();
    let mut seen: Vec<(String, &Path)> = Vec::new();
    for (stage, slot, t) in exports {
        let d = &t.dest;
        let mut say = |m: String| {
            problems.push(((*stage).to_owned(), (*slot).to_owned(), m));
        };
        let shown = format!("export destination {:?} ({})", t.written, d.display());
        if t.written.trim().is_empty() {
            say(
                "the export destination is empty; name a folder of its own, e.g. \
                 \"../reports/{name}\""
                    .to_owned(),
            );
            continue;
        }
        if let Some(rel) = overlap(d, &pipeline_dir).filter(|r| *r != "is inside") {
            say(format!(
                "{shown} {rel} the pipeline's own folder {}, which holds {}; exporting there \
                 would replace it. Name a folder of its own, e.g. \"../reports/{{name}}\"",
                pipeline_dir.display(),
                spec_file.display()
            ));
            continue;
        }
        if let Some(rel) = overlap(d, &store) {
            say(format!(
                "{shown} {rel} the artefact store {}; name a folder outside it",
                store.display()
            ));
            continue;
        }
        // Replacing a folder inputs are read from (or one holding it) deletes them; a folder
        // inside one is harmful only where the input pattern would read the export back.
        if let Some((which, dir, rel)) = inputs.iter().find_map(|(w, i)| {
            overlap(d, &i.dir)
                .filter(|r| *r != "is inside" || i.could_read_from(d))
                .map(|r| (w, &i.dir, r))
        }) {
            say(format!(
                "{shown} {rel} {}, which {which} reads its input files from; name a folder \
                 that holds no input data",
                dir.display()
            ));
            continue;
        }
        if d.components().any(|c| c.as_os_str() == ".git") {
            say(format!("{shown} is inside a .git folder"));
            continue;
        }
        if !t.outside_project && !d.starts_with(&root) {
            say(format!(
                "{shown} is outside the project {} (the git work tree holding the pipeline \
                 file, else the folder above the pipeline's); to allow it write \
                 {slot} = {{ path = {:?}, outside_project = true }}",
                root.display(),
                t.written
            ));
            continue;
        }
        if let Some((other, _)) = seen.iter().find(|(_, p)| overlap(d, p).is_some()) {
            say(format!(
                "{shown} overlaps the destination of {other}; give every export a folder of \
                 its own"
            ));
            continue;
        }
        seen.push((format!("{stage}.{slot}"), d));
    }
    problems
}

/// Whether `dest` may be replaced: absent, an empty directory, or a directory holding an
/// affmap `provenance.json` and nothing but the files that export wrote, unchanged (an export
/// by an affmap that did not list its files yet: nothing but what `next`, the artefact about
/// to be exported, holds, when given).
///
/// # Errors
/// A message naming the path (and the first file of the user's) and what to do.
pub fn check_replaceable(dest: &Path) -> Result<(), String> {
    check_replaceable_by(dest, None)
}

fn check_replaceable_by(dest: &Path, next: Option<&Path>) -> Result<(), String> {
    let meta = match std::fs::symlink_metadata(dest) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(format!("cannot inspect {}: {e}", dest.display())),
    };
    if !meta.is_dir() {
        return Err(format!(
            "refusing to replace {}: it is not a directory affmap exported (it is a {}); \
             move it away or choose another export destination",
            dest.display(),
            if meta.is_symlink() {
                "symbolic link"
            } else {
                "file"
            }
        ));
    }
    let marker = dest.join(MARKER);
    let prov = std::fs::read(&marker)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .filter(|v| v.get("exported").is_some() && v.get("affmap_version").is_some());
    if let Some(prov) = prov {
        return only_exported_files(dest, &prov, next);
    }
    let empty = std::fs::read_dir(dest)
        .map(|mut r| r.next().is_none())
        .unwrap_or(false);
    if empty {
        return Ok(());
    }
    Err(format!(
        "refusing to replace {}: it holds files affmap did not export (no affmap {MARKER} \
         in it); move them away or choose another export destination",
        dest.display()
    ))
}

/// An export's files as its provenance lists them: relative path → (size, BLAKE3 hex).
fn listed_files(prov: &serde_json::Value) -> Option<BTreeMap<String, (u64, String)>> {
    let files = prov.get("files")?.as_array()?;
    let mut out = BTreeMap::new();
    for f in files {
        out.insert(
            f.get("path")?.as_str()?.to_owned(),
            (
                f.get("size")?.as_u64()?,
                f.get("blake3")?.as_str()?.to_owned(),
            ),
        );
    }
    Some(out)
}

/// Every file under `dest` (but the provenance) is one the export wrote, as it wrote it.
fn only_exported_files(
    dest: &Path,
    prov: &serde_json::Value,
    next: Option<&Path>,
) -> Result<(), String> {
    let mut present = Vec::new();
    crate::cache::hash::list_files(dest, dest, &mut present)
        .map_err(|e| format!("cannot list {}: {e}", dest.display()))?;
    let refuse = |file: &str, why: &str| {
        Err(format!(
            "refusing to replace {}: {} {why}; move it out of the export folder (or delete it) \
             and rerun — affmap replaces only what it exported",
            dest.display(),
            dest.join(file).display()
        ))
    };
    match listed_files(prov) {
        Some(listed) => {
            for f in present.iter().filter(|f| f.as_str() != MARKER) {
                let Some((size, hash)) = listed.get(f) else {
                    return refuse(f, "is not a file affmap exported there");
                };
                let p = dest.join(f);
                let same = std::fs::metadata(&p).is_ok_and(|m| m.len() == *size)
                    && crate::cache::hash::hash_file(&p).is_ok_and(|h| h == *hash);
                if !same {
                    return refuse(f, "was changed since affmap exported it");
                }
            }
            Ok(())
        }
        // An export of an earlier affmap, which did not list its files: what the next
        // export brings (or what earlier exports always held) is affmap's.
        None => {
            let Some(next) = next else { return Ok(()) };
            let mut coming = Vec::new();
            crate::cache::hash::list_files(next, next, &mut coming)
                .map_err(|e| format!("cannot list {}: {e}", next.display()))?;
            let coming: std::collections::BTreeSet<&str> =
                coming.iter().map(String::as_str).collect();
            for f in present.iter().filter(|f| f.as_str() != MARKER) {
                if !coming.contains(f.as_str()) {
                    return refuse(f, "is not a file affmap exported there");
                }
            }
            Ok(())
        }
    }
}

/// Before a run: export destinations that exist and may not be replaced, and those that
/// overlap the store the command line chose (`--store` can move it after the file was read).
pub fn preflight(spec: &PipelineSpec) -> Vec<String> {
    let store = normalise(&spec.store_path);
    let mut out = Vec::new();
    for s in &spec.stages {
        for (slot, t) in &s.export {
            if let Some(rel) = overlap(&t.dest, &store) {
                out.push(format!(
                    "stages.{}.export.{slot}: export destination {} {rel} the artefact store {}; \
                     name a folder outside it",
                    s.name,
                    t.dest.display(),
                    store.display()
                ));
            } else if let Err(e) = check_replaceable(&t.dest) {
                out.push(format!("stages.{}.export.{slot}: {e}", s.name));
            }
        }
    }
    out
}

static COUNTER: AtomicU64 = AtomicU64::new(0);

fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

fn sibling(dest: &Path, what: &str) -> PathBuf {
    let name = dest
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    dest.with_file_name(format!(
        ".{name}.affmap-{what}-{}-{}-{n}",
        host(),
        std::process::id()
    ))
}

fn pid_alive(pid: u32) -> bool {
    pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists()
}

/// Remove what killed exports of `dest` left beside it: `.<name>.affmap-{tmp,old}-…` of a
/// process that no longer runs on this host (or over a day old), and the `<name>.tmp-<pid>`
/// folders of earlier affmap versions whose process is gone, if empty or holding affmap's
/// provenance. Returns how many.
pub fn sweep_stale(dest: &Path) -> usize {
    let (Some(parent), Some(name)) = (dest.parent(), dest.file_name()) else {
        return 0;
    };
    let name = name.to_string_lossy();
    let Ok(rd) = std::fs::read_dir(parent) else {
        return 0;
    };
    let me = host();
    let mut n = 0;
    for e in rd.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let stale = if let Some(rest) = file
            .strip_prefix(&format!(".{name}.affmap-tmp-"))
            .or_else(|| file.strip_prefix(&format!(".{name}.affmap-old-")))
        {
            // <host>-<pid>-<n>; the host may itself hold '-'? No: it is sanitised to [A-Za-z0-9_].
            let mut parts = rest.rsplitn(3, '-');
            let (_n, pid, h) = (parts.next(), parts.next(), parts.next());
            let pid: Option<u32> = pid.and_then(|p| p.parse().ok());
            let old = e
                .metadata()
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|a| a.as_secs() > 86_400);
            old || (h == Some(me.as_str()) && pid.is_some_and(|p| !pid_alive(p)))
        } else if let Some(pid) = file.strip_prefix(&format!("{name}.tmp-")) {
            // An earlier version's name, which a user's folder could also have: only when
            // its process is gone and it is empty or holds affmap's provenance.
            pid.parse::<u32>().is_ok_and(|p| !pid_alive(p))
                && (check_replaceable(&e.path()).is_ok())
        } else {
            false
        };
        let previous = file.starts_with(&format!(".{name}.affmap-old-"));
        if stale
            && previous
            && e.path().is_dir()
            && std::fs::symlink_metadata(dest).is_err()
            && std::fs::rename(e.path(), dest).is_ok()
        {
            // A run killed between its two renames: the previous export goes back.
            tracing::warn!(
                "restored {} from {}, left by an interrupted export",
                dest.display(),
                e.path().display()
            );
            n += 1;
            continue;
        }
        if stale && e.path().is_dir() && std::fs::remove_dir_all(e.path()).is_ok() {
            tracing::info!(
                "removed {}, left by an interrupted export",
                e.path().display()
            );
            n += 1;
        }
    }
    n
}

/// Copy directory `src` to `dst` (created), recursively, entries in name order.
///
/// # Errors
/// The first I/O error.
pub fn copy_tree(src: &Path, dst: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dst)?;
    let mut entries: Vec<_> = std::fs::read_dir(src)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(std::fs::DirEntry::file_name);
    for e in entries {
        let p = e.path();
        let to = dst.join(e.file_name());
        if p.is_dir() {
            copy_tree(&p, &to)?;
        } else {
            std::fs::copy(&p, &to)?;
        }
    }
    Ok(())
}

/// One finished export.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Exported {
    /// `<stage>.<slot>`.
    pub artefact: String,
    /// Where it now is.
    pub dest: PathBuf,
    /// Whether this run created the destination (nothing was there before).
    pub first: bool,
}

/// Copy every `export`ed artefact of a finished run to its directory (see the module docs),
/// with a `provenance.json`: the pipeline file and its hash, every stage's kind, version, keys
/// and this run's cache status and timings. Call it while the run lock is held.
///
/// # Errors
/// The first export that failed, naming the artefact, the destination and the path.
pub fn export_all(spec: &PipelineSpec, report: &RunReport) -> Result<Vec<Exported>, String> {
    let mut done = Vec::new();
    for s in &spec.stages {
        for (slot, target) in &s.export {
            let Some(sr) = report.stage(&s.name) else {
                continue;
            };
            let Some(job) = sr.jobs.first() else { continue };
            if !matches!(job.cache, JobStatus::Hit | JobStatus::Ran) {
                continue;
            }
            let Some(src) = job.outputs.get(slot) else {
                continue;
            };
            let dest = &target.dest;
            let fail = |what: &str, p: &Path, e: &dyn std::fmt::Display| {
                format!(
                    "export of {}.{slot} to {}: {what} {}: {e}",
                    s.name,
                    dest.display(),
                    p.display()
                )
            };
            if let Some(parent) = dest.parent() {
                std::fs::create_dir_all(parent).map_err(|e| fail("create", parent, &e))?;
            }
            // One export into a destination at a time, whichever store or run it comes from.
            let _dest_lock =
                lock_destination(dest).map_err(|e| fail("lock", &lock_path(dest), &e))?;
            sweep_stale(dest);
            check_replaceable_by(dest, Some(src))
                .map_err(|e| format!("export of {}.{slot}: {e}", s.name))?;
            let tmp = sibling(dest, "tmp");
            let _guard = crate::interrupt::Cleanup::register(&tmp);
            let first = std::fs::symlink_metadata(dest).is_err();
            let result = (|| {
                copy_tree(src, &tmp).map_err(|e| fail("copy", src, &e))?;
                let pp = tmp.join(MARKER);
                let text = provenance(spec, report, &s.name, slot, &tmp)
                    .map_err(|e| fail("hash", &tmp, &e))?;
                std::fs::write(&pp, text).map_err(|e| fail("write", &pp, &e))?;
                if std::fs::symlink_metadata(dest).is_ok() {
                    let old = sibling(dest, "old");
                    // Interrupted before the new one is in place: the old one goes back.
                    let _restore = crate::interrupt::Restore::register(&old, dest);
                    std::fs::rename(dest, &old).map_err(|e| fail("rename", dest, &e))?;
                    if let Err(e) = std::fs::rename(&tmp, dest) {
                        let _ = std::fs::rename(&old, dest);
                        return Err(fail("rename", &tmp, &e));
                    }
                    std::fs::remove_dir_all(&old).map_err(|e| fail("remove", &old, &e))?;
                } else {
                    std::fs::rename(&tmp, dest).map_err(|e| fail("rename", &tmp, &e))?;
                }
                Ok(())
            })();
            if result.is_err() {
                let _ = std::fs::remove_dir_all(&tmp);
            }
            result?;
            done.push(Exported {
                artefact: format!("{}.{slot}", s.name),
                dest: dest.clone(),
                first,
            });
        }
    }
    Ok(done)
}

/// The lock file that serialises exports into `dest` on this machine, whichever store or
/// run they come from: in the system's temporary folder, named by the destination's hash, so
/// nothing is left in the user's folders.
fn lock_path(dest: &Path) -> PathBuf {
    let key = blake3::hash(normalise(dest).as_os_str().as_encoded_bytes()).to_hex();
    std::env::temp_dir().join(format!("affmap-export-{}.lock", &key[..32]))
}

fn lock_destination(dest: &Path) -> std::io::Result<std::fs::File> {
    lock_file(&lock_path(dest))
}

/// An exclusive `flock` on `path` (created if missing, never through a symbolic link),
/// held until the file returned is dropped; waits for another holder.
///
/// # Errors
/// If the file cannot be opened (a link is `ELOOP`) or locked.
pub fn lock_file(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt as _;
    let open = |write: bool| {
        std::fs::OpenOptions::new()
            .read(true)
            .write(write)
            .create(write)
            .truncate(false)
            .custom_flags(libc::O_NOFOLLOW)
            .open(path)
    };
    // Another user's lock file can be locked read-only.
    let f = open(true).or_else(|e| {
        if e.kind() == std::io::ErrorKind::PermissionDenied {
            open(false)
        } else {
            Err(e)
        }
    })?;
    f.lock()?;
    Ok(f)
}

/// The files of an export being written (`dir`, the provenance not yet in it), as
/// `provenance.json` lists them.
fn file_list(dir: &Path) -> Result<Vec<serde_json::Value>, crate::cache::CacheError> {
    let mut files = Vec::new();
    crate::cache::hash::list_files(dir, dir, &mut files)?;
    files.sort();
    files
        .iter()
        .map(|f| {
            let p = dir.join(f);
            let size = std::fs::metadata(&p)
                .map_err(|e| crate::cache::CacheError::io("read", &p, e))?
                .len();
            let h = crate::cache::hash::hash_file(&p)?;
            Ok(serde_json::json!({ "path": f, "size": size, "blake3": h }))
        })
        .collect()
}

fn provenance(
    spec: &PipelineSpec,
    report: &RunReport,
    stage: &str,
    slot: &str,
    dir: &Path,
) -> Result<String, crate::cache::CacheError> {
    let pipeline_text = spec.text.as_bytes();
    let files = file_list(dir)?;
    let v = serde_json::json!({
        "pipeline": spec.name,
        "file": spec.file,
        "file_blake3": blake3::hash(pipeline_text).to_hex().to_string(),
        "pipeline_toml": String::from_utf8_lossy(pipeline_text),
        "affmap_version": env!("CARGO_PKG_VERSION"),
        "exported": format!("{stage}.{slot}"),
        "run": { "duration_secs": report.duration_secs, "counts": report.counts },
        "stages": spec.stages.iter().zip(&report.stages).map(|(st, r)| serde_json::json!({
            "name": st.name, "kind": st.kind, "version": st.version,
            "jobs": r.jobs.iter().map(|j| serde_json::json!({
                "scene": j.scene, "key": j.key, "cache": j.cache,
                "duration_secs": j.duration_secs,
            })).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "files": files,
    });
    Ok(serde_json::to_string_pretty(&v).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalise_resolves_dots_without_the_path_existing() {
        let d = tempfile::tempdir().unwrap();
        let real = std::fs::canonicalize(d.path()).unwrap();
        assert_eq!(normalise(&d.path().join("a/../b/./c")), real.join("b/c"));
        assert_eq!(normalise(&d.path().join("x/..")), real);
    }

    #[test]
    fn an_export_inside_an_input_folder_is_refused_only_where_the_glob_reads_it() {
        let d = tempfile::tempdir().unwrap();
        let base = normalise(d.path());
        let dirs = |pat: &str| {
            source_dirs(
                &base,
                &Source::Files {
                    patterns: vec![pat.into()],
                    is_glob: true,
                },
            )
            .remove(0)
        };
        let flat = dirs("scans/*.mcap");
        assert_eq!(flat.dir, base.join("scans"));
        assert!(!flat.could_read_from(&base.join("scans/out")));
        let nested = dirs("data/*/scan.mcap");
        assert!(nested.could_read_from(&base.join("data/new")));
        assert!(!nested.could_read_from(&base.join("data/new/deeper")));
        assert!(dirs("data/**/*.mcap").could_read_from(&base.join("data/a/b")));
        let files = source_dirs(
            &base,
            &Source::Files {
                patterns: vec!["labels.parquet".into()],
                is_glob: false,
            },
        )
        .remove(0);
        assert_eq!(files.dir, base);
        assert!(!files.could_read_from(&base.join("reports/x")));
    }

    #[test]
    fn only_affmap_exports_and_empty_folders_are_replaceable() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("r");
        assert!(check_replaceable(&p).is_ok());
        std::fs::create_dir(&p).unwrap();
        assert!(check_replaceable(&p).is_ok());
        std::fs::write(p.join("notes.txt"), "mine").unwrap();
        let e = check_replaceable(&p).unwrap_err();
        assert!(e.contains("holds files affmap did not export"), "{e}");
        std::fs::write(p.join(MARKER), "{\"hand\": 1}").unwrap();
        assert!(check_replaceable(&p).is_err());
        std::fs::write(p.join(MARKER), r#"{"exported":"a.b","affmap_version":"0"}"#).unwrap();
        assert!(check_replaceable(&p).is_ok());
        let f = d.path().join("file");
        std::fs::write(&f, "x").unwrap();
        assert!(check_replaceable(&f).unwrap_err().contains("it is a file"));
    }

    #[test]
    fn stale_siblings_of_dead_processes_are_swept() {
        let d = tempfile::tempdir().unwrap();
        let dest = d.path().join("rep");
        // A pid far above any pid_max.
        let dead = d
            .path()
            .join(format!(".rep.affmap-tmp-{}-4000000000-0", host()));
        let live = sibling(&dest, "tmp");
        let legacy = d.path().join("rep.tmp-4000000001");
        let other = d.path().join("rep.tmp-notapid");
        // A user's folder that happens to have the old name: kept.
        let users = d.path().join("rep.tmp-4000000002");
        for p in [&dead, &live, &legacy, &other, &users] {
            std::fs::create_dir_all(p).unwrap();
        }
        std::fs::write(users.join("notes.txt"), "mine").unwrap();
        assert_eq!(sweep_stale(&dest), 2);
        assert!(!dead.exists() && !legacy.exists());
        assert!(live.exists() && other.exists() && users.join("notes.txt").exists());
    }

    #[test]
    fn a_previous_export_left_aside_by_a_killed_run_is_put_back() {
        let d = tempfile::tempdir().unwrap();
        let dest = d.path().join("rep");
        // Killed (kill -9) between moving the previous export aside and the new one in.
        let old = d
            .path()
            .join(format!(".rep.affmap-old-{}-4000000000-0", host()));
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("total.json"), "previous").unwrap();
        sweep_stale(&dest);
        assert_eq!(
            std::fs::read_to_string(dest.join("total.json")).unwrap(),
            "previous"
        );
        assert!(!old.exists());
    }
}
