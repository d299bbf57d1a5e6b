//! Content hashes of source data, memoised by the file's identity and times (path, size,
//! mtime, and the ctime and inode a user cannot set back) so an unchanged multi-GB scan is not
//! re-read on every run.
//!
//! The memo lives in the store (`hashes.json`); it is only an accelerator: a missing or
//! unreadable memo just means files are hashed again. Paths in the memo are never part of any
//! key. `run --verify` reads every file again regardless ([`Hasher::set_rehash`]).
//!
//! Every file hashed for a key is remembered with that stat ([`Hasher::changed_since_hashed`]),
//! so a job whose source was replaced or edited while it ran is not published under the key
//! of the bytes it no longer read.

use std::collections::BTreeMap;
use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::UNIX_EPOCH;

use serde::{Deserialize, Serialize};

use super::CacheError;
use super::key::ContentHash;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
struct MemoEntry {
    size: u64,
    mtime_nanos: u128,
    /// Status-change time and inode (0 in memos written before they were recorded: such an
    /// entry never matches, so the file is hashed again once).
    #[serde(default)]
    ctime_nanos: i128,
    #[serde(default)]
    ino: u64,
    hash: ContentHash,
}

/// What `stat` says of a file, enough to tell it was rewritten, replaced or edited in place
/// (ctime moves on every write and every `touch -d`; a rename onto the path changes the inode).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stat {
    size: u64,
    mtime_nanos: u128,
    ctime_nanos: i128,
    ino: u64,
    dev: u64,
}

impl Stat {
    fn of(meta: &std::fs::Metadata) -> Self {
        use std::os::unix::fs::MetadataExt as _;
        Self {
            size: meta.len(),
            mtime_nanos: meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos()),
            ctime_nanos: i128::from(meta.ctime()) * 1_000_000_000 + i128::from(meta.ctime_nsec()),
            ino: meta.ino(),
            dev: meta.dev(),
        }
    }
}

/// A memoising content hasher. Thread-safe.
#[derive(Debug, Default)]
pub struct Hasher {
    memo: Mutex<BTreeMap<String, MemoEntry>>,
    file: Option<PathBuf>,
    /// Hash every file again, ignoring the memo (`run --verify`), and note what differed.
    rehash: std::sync::atomic::AtomicBool,
    rehashed: Mutex<(std::collections::BTreeSet<String>, Vec<String>)>,
    /// Every file hashed by this hasher (canonical path) with its stat before it was read.
    hashed: Mutex<BTreeMap<PathBuf, Stat>>,
}

/// What a re-hashing [`Hasher`] found: the files it read again, and those whose bytes differ
/// from what the memo said although their size and mtime had not changed (edited in place with
/// the mtime put back, or a clock that went backwards).
#[derive(Debug, Default, Clone, PartialEq, Eq, Serialize)]
pub struct Rehashed {
    /// Files read again.
    pub files: usize,
    /// Files the memo would have served a wrong hash for.
    pub changed: Vec<String>,
}

impl Hasher {
    /// A hasher that loads and saves its memo at `file` (created on [`Hasher::save`]).
    pub fn with_memo(file: PathBuf) -> Self {
        let memo = std::fs::read(&file)
            .ok()
            .and_then(|b| serde_json::from_slice::<BTreeMap<String, MemoEntry>>(&b).ok())
            .unwrap_or_default();
        Self {
            memo: Mutex::new(memo),
            file: Some(file),
            ..Self::default()
        }
    }

    /// From now on, hash every file again instead of trusting the (path, size, mtime) memo,
    /// and record where the memo was wrong ([`Hasher::rehashed`]).
    pub fn set_rehash(&self, on: bool) {
        self.rehash.store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// What re-hashing found so far.
    pub fn rehashed(&self) -> Rehashed {
        self.rehashed
            .lock()
            .map(|r| Rehashed {
                files: r.0.len(),
                changed: r.1.clone(),
            })
            .unwrap_or_default()
    }

    /// BLAKE3 of a regular file's bytes, or of a directory tree (see [`Hasher::hash_path`]).
    ///
    /// # Errors
    /// If the file cannot be read.
    pub fn hash_path(&self, path: &Path) -> Result<ContentHash, CacheError> {
        let meta = std::fs::metadata(path).map_err(|e| CacheError::io("stat", path, e))?;
        if meta.is_dir() {
            return self.hash_tree(path);
        }
        let stat = Stat::of(&meta);
        let canonical = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let memo_key = canonical.to_string_lossy().into_owned();
        if let Ok(mut h) = self.hashed.lock() {
            h.insert(path.to_path_buf(), stat);
            h.insert(canonical.clone(), stat);
        }
        // (what the memo would serve, what it says of a file with this size and mtime)
        let (remembered, same_size_mtime) = self
            .memo
            .lock()
            .ok()
            .and_then(|memo| {
                let e = memo
                    .get(&memo_key)
                    .filter(|e| e.size == stat.size && e.mtime_nanos == stat.mtime_nanos)?;
                let serve =
                    e.ctime_nanos == stat.ctime_nanos && e.ino == stat.ino && stat.mtime_nanos != 0;
                Some((serve.then(|| e.hash.clone()), Some(e.hash.clone())))
            })
            .unwrap_or((None, None));
        // Each file is read again once a run; after that the memo holds what was read.
        let rehash = self.rehash.load(std::sync::atomic::Ordering::Relaxed)
            && self.rehashed.lock().is_ok_and(|r| !r.0.contains(&memo_key));
        if let Some(h) = &remembered
            && !rehash
        {
            return Ok(h.clone());
        }
        let hash = hash_file(path)?;
        if rehash && let Ok(mut r) = self.rehashed.lock() {
            r.0.insert(memo_key.clone());
            if same_size_mtime.as_ref().is_some_and(|h| *h != hash) {
                r.1.push(path.display().to_string());
            }
        }
        if let Ok(mut memo) = self.memo.lock() {
            memo.insert(
                memo_key,
                MemoEntry {
                    size: stat.size,
                    mtime_nanos: stat.mtime_nanos,
                    ctime_nanos: stat.ctime_nanos,
                    ino: stat.ino,
                    hash: hash.clone(),
                },
            );
        }
        Ok(hash)
    }

    /// A directory tree's hash: BLAKE3 over the sorted (relative path, file hash) pairs, so it
    /// depends on names and contents but not on where the tree lies or when it was written.
    ///
    /// # Errors
    /// If a file cannot be read.
    pub fn hash_tree(&self, dir: &Path) -> Result<ContentHash, CacheError> {
        self.hash_tree_without(dir, None)
    }

    /// As [`Hasher::hash_tree`], leaving out the top-level file `skip` (an exported
    /// directory's `provenance.json`, rewritten by every export with that run's timings).
    ///
    /// # Errors
    /// As [`Hasher::hash_tree`].
    pub fn hash_tree_without(
        &self,
        dir: &Path,
        skip: Option<&str>,
    ) -> Result<ContentHash, CacheError> {
        let mut files = Vec::new();
        list_files(dir, dir, &mut files)?;
        files.retain(|f| Some(f.as_str()) != skip);
        files.sort();
        let mut h = blake3::Hasher::new();
        for rel in files {
            let hash = self.hash_path(&dir.join(&rel))?;
            h.update(rel.as_bytes());
            h.update(&[0]);
            h.update(hash.as_bytes());
            h.update(&[0]);
        }
        Ok(h.finalize().to_hex().to_string())
    }

    /// The first file this hasher hashed, at or under one of `roots`, whose stat has changed
    /// since (rewritten, replaced, removed): its bytes may no longer be those the key was
    /// computed from. Only the hashed files are looked at (the sources), never a walk of the
    /// roots, so artefact folders among them cost nothing.
    pub fn changed_since_hashed<P: AsRef<Path>>(&self, roots: &[P]) -> Option<PathBuf> {
        let hashed = self.hashed.lock().ok()?;
        hashed
            .iter()
            .filter(|(f, _)| roots.iter().any(|r| f.starts_with(r.as_ref())))
            .find_map(|(f, before)| {
                let now = std::fs::metadata(f).ok().map(|m| Stat::of(&m));
                (now.as_ref() != Some(before)).then(|| f.clone())
            })
    }

    /// Write the memo back (atomically), if this hasher has a memo file.
    ///
    /// # Errors
    /// If the memo cannot be written.
    pub fn save(&self) -> Result<(), CacheError> {
        let Some(file) = &self.file else {
            return Ok(());
        };
        let memo = self.memo.lock().map(|m| m.clone()).unwrap_or_default();
        let bytes = serde_json::to_vec(&memo).map_err(|source| CacheError::Serialise {
            what: "hash memo",
            source,
        })?;
        super::store::write_atomic(file, &bytes)
    }
}

/// BLAKE3 of one file's bytes, streamed.
///
/// # Errors
/// If the file cannot be read.
pub fn hash_file(path: &Path) -> Result<ContentHash, CacheError> {
    let mut f = std::fs::File::open(path).map_err(|e| CacheError::io("open", path, e))?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .map_err(|e| CacheError::io("read", path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// Every file under `dir`, as `/`-joined paths relative to `root`, appended to `out` (in
/// directory order: sort them for a stable list).
///
/// # Errors
/// On I/O failure.
pub fn list_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<(), CacheError> {
    let rd = std::fs::read_dir(dir).map_err(|e| CacheError::io("list directory", dir, e))?;
    for entry in rd {
        let entry = entry.map_err(|e| CacheError::io("list directory", dir, e))?;
        let path = entry.path();
        let ft = entry
            .file_type()
            .map_err(|e| CacheError::io("stat", &path, e))?;
        if ft.is_dir() {
            list_files(root, &path, out)?;
        } else {
            let rel = path.strip_prefix(root).unwrap_or(&path);
            let rel: Vec<String> = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            out.push(rel.join("/"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tree_hash_depends_on_names_and_contents_only() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        for d in [a.path(), b.path()] {
            std::fs::create_dir_all(d.join("sub")).unwrap();
            std::fs::write(d.join("x.txt"), b"1").unwrap();
            std::fs::write(d.join("sub/y.txt"), b"2").unwrap();
        }
        let h = Hasher::default();
        assert_eq!(
            h.hash_tree(a.path()).unwrap(),
            h.hash_tree(b.path()).unwrap()
        );
        std::fs::write(b.path().join("sub/y.txt"), b"3").unwrap();
        let h = Hasher::default();
        assert_ne!(
            h.hash_tree(a.path()).unwrap(),
            h.hash_tree(b.path()).unwrap()
        );
    }

    /// A folder with `scan.bin` ("hello"), hashed into a saved memo `memo.json`: (the
    /// folder, the file, the memo, the file's hash).
    fn hashed_scan() -> (tempfile::TempDir, PathBuf, PathBuf, ContentHash) {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("scan.bin");
        std::fs::write(&f, b"hello").unwrap();
        let memo = d.path().join("memo.json");
        let h = Hasher::with_memo(memo.clone());
        let first = h.hash_path(&f).unwrap();
        h.save().unwrap();
        (d, f, memo, first)
    }

    #[test]
    fn memo_round_trips_and_notices_changes() {
        let (_d, f, memo, first) = hashed_scan();
        let h = Hasher::with_memo(memo);
        assert_eq!(h.hash_path(&f).unwrap(), first);
        std::fs::write(&f, b"hello, world").unwrap();
        assert_ne!(h.hash_path(&f).unwrap(), first);
    }

    #[test]
    fn rehashing_sees_an_edit_that_kept_size_and_mtime() {
        let (_d, f, memo, first) = hashed_scan();
        let mtime = std::fs::metadata(&f).unwrap().modified().unwrap();
        std::fs::write(&f, b"jello").unwrap();
        std::fs::File::options()
            .write(true)
            .open(&f)
            .unwrap()
            .set_modified(mtime)
            .unwrap();
        // The memo is not fooled (the ctime moved) ...
        let h = Hasher::with_memo(memo.clone());
        assert_ne!(h.hash_path(&f).unwrap(), first);
        // ... and re-hashing says which file it caught.
        let h = Hasher::with_memo(memo);
        h.set_rehash(true);
        assert_ne!(h.hash_path(&f).unwrap(), first);
        assert_ne!(h.hash_path(&f).unwrap(), first);
        let found = h.rehashed();
        assert_eq!(found.files, 1);
        assert_eq!(found.changed, vec![f.display().to_string()]);
    }

    #[test]
    fn a_file_replaced_after_hashing_is_noticed() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("labels.csv");
        std::fs::write(&f, b"a").unwrap();
        let h = Hasher::default();
        h.hash_path(&f).unwrap();
        let other = d.path().join("stranger");
        std::fs::write(&other, b"never hashed").unwrap();
        assert_eq!(h.changed_since_hashed(&[f.clone(), other.clone()]), None);
        // Replaced atomically with a file of the same size.
        let next = d.path().join("next");
        std::fs::write(&next, b"b").unwrap();
        std::fs::rename(&next, &f).unwrap();
        assert_eq!(
            h.changed_since_hashed(&[other.clone(), f.clone()]),
            Some(f.clone())
        );
        std::fs::remove_file(&f).unwrap();
        assert_eq!(h.changed_since_hashed(std::slice::from_ref(&f)), Some(f));
    }
}
