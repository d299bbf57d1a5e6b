//! Stopping cleanly on SIGINT, SIGTERM and SIGHUP, and surviving SIGXFSZ.
//!
//! [`install`] starts a thread that waits for those signals. On the first one it removes every
//! directory registered with [`Cleanup`] (entries being built under the store's `tmp/`,
//! exports being copied), prints what finished and what did not, and exits with 128 + the
//! signal number (130 for SIGINT, 143 for SIGTERM). Finished jobs are published already, and
//! an entry is published by one `rename`, so nothing half-built is ever visible; the store
//! lock is a `flock` and goes with the process. The next run continues where this one
//! stopped.
//!
//! SIGXFSZ (a file-size limit, `ulimit -f`) would kill the process silently; with a handler
//! installed the write fails instead, and the error names the file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

static PATHS: Mutex<BTreeMap<u64, PathBuf>> = Mutex::new(BTreeMap::new());
static RESTORES: Mutex<BTreeMap<u64, (PathBuf, PathBuf)>> = Mutex::new(BTreeMap::new());
static NEXT: AtomicU64 = AtomicU64::new(0);
static LOG: Mutex<Option<JobLog>> = Mutex::new(None);
static STOPPING: AtomicBool = AtomicBool::new(false);

#[derive(Debug)]
struct JobLog {
    started: Instant,
    running: BTreeMap<u64, String>,
    built: usize,
    cached: usize,
    failed: usize,
}

/// A directory removed if the process is interrupted while this guard lives.
#[derive(Debug)]
pub struct Cleanup(u64);

impl Cleanup {
    /// Register `path`.
    pub fn register(path: &Path) -> Self {
        let id = NEXT.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut m) = PATHS.lock() {
            m.insert(id, path.to_path_buf());
        }
        Self(id)
    }
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        if let Ok(mut m) = PATHS.lock() {
            m.remove(&self.0);
        }
    }
}

/// A directory moved aside (`from`) that goes back to where it was (`to`) if the process is
/// interrupted while this guard lives and nothing has taken its place: the previous export
/// while its replacement is renamed in.
#[derive(Debug)]
pub struct Restore(u64);

impl Restore {
    /// Register the move back of `from` to `to`.
    pub fn register(from: &Path, to: &Path) -> Self {
        let id = NEXT.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut m) = RESTORES.lock() {
            m.insert(id, (from.to_path_buf(), to.to_path_buf()));
        }
        Self(id)
    }
}

impl Drop for Restore {
    fn drop(&mut self) {
        if let Ok(mut m) = RESTORES.lock() {
            m.remove(&self.0);
        }
    }
}

/// A job in progress, for the summary printed on interruption.
#[derive(Debug)]
pub struct Running(u64);

impl Running {
    /// Job `label` started.
    pub fn start(label: &str) -> Self {
        let id = NEXT.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut l) = LOG.lock()
            && let Some(l) = l.as_mut()
        {
            l.running.insert(id, label.to_owned());
        }
        Self(id)
    }
    /// It finished: built (`ok`) or failed.
    pub fn finish(self, ok: bool) {
        if let Ok(mut l) = LOG.lock()
            && let Some(l) = l.as_mut()
        {
            l.running.remove(&self.0);
            if ok {
                l.built += 1;
            } else {
                l.failed += 1;
            }
        }
        std::mem::forget(self);
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Ok(mut l) = LOG.lock()
            && let Some(l) = l.as_mut()
        {
            l.running.remove(&self.0);
        }
    }
}

/// A job was a cache hit.
pub fn cached() {
    if let Ok(mut l) = LOG.lock()
        && let Some(l) = l.as_mut()
    {
        l.cached += 1;
    }
}

/// Whether a stop was requested (the handler is exiting the process).
pub fn stopping() -> bool {
    STOPPING.load(Ordering::SeqCst)
}

/// Start watching for SIGINT, SIGTERM and SIGHUP, and make SIGXFSZ non-fatal. Call once, early;
/// a second call does nothing.
pub fn install() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM, SIGXFSZ};
        if let Ok(mut l) = LOG.lock() {
            *l = Some(JobLog {
                started: Instant::now(),
                running: BTreeMap::new(),
                built: 0,
                cached: 0,
                failed: 0,
            });
        }
        static XFSZ: AtomicBool = AtomicBool::new(false);
        let _ = signal_hook::flag::register(SIGXFSZ, &XFSZ);
        let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
            return;
        };
        let _ = std::thread::Builder::new()
            .name("affmap-signals".into())
            .spawn(move || {
                if let Some(sig) = signals.forever().next() {
                    stop(sig);
                }
            });
    });
}

/// `msg` with what to do when it reports a write stopped by the file-size limit (EFBIG,
/// "File too large", after SIGXFSZ): the limit in force and how to raise it. Other messages
/// are returned as they are.
pub fn explain_file_too_large(msg: String) -> String {
    if !(msg.contains("File too large") || msg.contains("os error 27")) {
        return msg;
    }
    // The soft limit, in bytes, as the kernel shows it ("Max file size  65536  unlimited  bytes").
    let soft = std::fs::read_to_string("/proc/self/limits")
        .ok()
        .and_then(|t| {
            let line = t
                .lines()
                .find(|l| l.starts_with("Max file size"))?
                .to_owned();
            line.split_whitespace().nth(3)?.parse::<u64>().ok()
        });
    let limit = match soft {
        Some(b) => format!("of {} (`ulimit -f`)", crate::stage::human_bytes(b)),
        None => "(`ulimit -f`)".to_owned(),
    };
    format!(
        "{msg}: file too large for this process's file-size limit {limit}; raise it \
         (`ulimit -f unlimited`, or the scheduler's file-size limit) and run again — what was \
         published before is kept"
    )
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        signal_hook::consts::SIGINT => "SIGINT",
        signal_hook::consts::SIGTERM => "SIGTERM",
        signal_hook::consts::SIGHUP => "SIGHUP",
        _ => "a signal",
    }
}

/// What a stop does to the files: every [`Restore`] registered is moved back (a rename onto an
/// empty place: an export moved aside before its replacement was in place), then every
/// [`Cleanup`] directory is removed. Returns how many were removed.
fn put_back_and_clean() -> usize {
    // What was moved aside goes back first, then the unfinished directories go.
    let restores: Vec<(PathBuf, PathBuf)> = RESTORES
        .lock()
        .map(|m| m.values().cloned().collect())
        .unwrap_or_default();
    for (from, to) in &restores {
        if from.exists() && std::fs::symlink_metadata(to).is_err() {
            let _ = std::fs::rename(from, to);
        }
    }
    let paths: Vec<PathBuf> = PATHS
        .lock()
        .map(|m| m.values().cloned().collect())
        .unwrap_or_default();
    let mut removed = 0;
    for p in &paths {
        if p.exists() && std::fs::remove_dir_all(p).is_ok() {
            removed += 1;
        }
    }
    removed
}

fn stop(sig: i32) -> ! {
    STOPPING.store(true, Ordering::SeqCst);
    let removed = put_back_and_clean();
    let log = LOG.lock().ok().and_then(|mut l| {
        l.as_mut().map(|l| {
            (
                l.started.elapsed().as_secs_f64(),
                l.built,
                l.cached,
                l.failed,
                l.running.values().cloned().collect::<Vec<_>>(),
            )
        })
    });
    let mut msg = format!("\naffmap: interrupted by {}", signal_name(sig));
    let active = log.filter(|l| l.1 + l.2 + l.3 + l.4.len() > 0);
    if let Some((secs, built, cached, failed, running)) = &active {
        msg.push_str(&format!(
            " after {secs:.1} s: {} jobs finished ({built} built, {cached} cached{}) and are \
             kept in the store",
            built + cached + failed,
            if *failed > 0 {
                format!(", {failed} failed")
            } else {
                String::new()
            }
        ));
        if running.is_empty() {
            msg.push_str("; none was unfinished");
        } else {
            msg.push_str(&format!(
                "; {} unfinished, their partial outputs removed: {}",
                running.len(),
                running.join(", ")
            ));
        }
    }
    if removed > 0 {
        msg.push_str(&format!(" ({removed} unfinished directories removed)"));
    }
    if active.is_some() || removed > 0 {
        msg.push_str(". The store lock is released; run again to continue.");
    }
    eprintln!("{msg}");
    std::process::exit(128 + sig);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stop_between_an_exports_two_renames_puts_the_previous_export_back() {
        let d = tempfile::tempdir().unwrap();
        let dest = d.path().join("report");
        let old = d.path().join(".report.affmap-old-h-1-0");
        let tmp = d.path().join(".report.affmap-tmp-h-1-0");
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("index.html"), "previous").unwrap();
        std::fs::create_dir_all(&tmp).unwrap();
        // The previous export is moved aside, the new one not yet in place.
        let _restore = Restore::register(&old, &dest);
        let _cleanup = Cleanup::register(&tmp);
        put_back_and_clean();
        assert_eq!(
            std::fs::read_to_string(dest.join("index.html")).unwrap(),
            "previous"
        );
        assert!(!old.exists() && !tmp.exists());
    }
}
