//! Content hashes of source data, memoised by (path, size, mtime) so an unchanged multi-GB
//! scan is not re-read on every run.
//!
//! The memo lives in the store (`hashes.json`); it is only an accelerator: a missing or
//! unreadable memo just means files are hashed again. Paths in the memo are never part of any
//! key.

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
    hash: ContentHash,
}

/// A memoising content hasher. Thread-safe.
#[derive(Debug, Default)]
pub struct Hasher {
    memo: Mutex<BTreeMap<String, MemoEntry>>,
    file: Option<PathBuf>,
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
        }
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
        let mtime_nanos = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos());
        let memo_key = std::fs::canonicalize(path)
            .unwrap_or_else(|_| path.to_path_buf())
            .to_string_lossy()
            .into_owned();
        if let Ok(memo) = self.memo.lock()
            && let Some(e) = memo.get(&memo_key)
            && e.size == meta.len()
            && e.mtime_nanos == mtime_nanos
            && mtime_nanos != 0
        {
            return Ok(e.hash.clone());
        }
        let hash = hash_file(path)?;
        if let Ok(mut memo) = self.memo.lock() {
            memo.insert(
                memo_key,
                MemoEntry {
                    size: meta.len(),
                    mtime_nanos,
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

/// Relative paths (with `/`) of every regular file under `dir`.
pub(crate) fn list_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<(), CacheError> {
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

    #[test]
    fn memo_round_trips_and_notices_changes() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("scan.bin");
        std::fs::write(&f, b"hello").unwrap();
        let memo = d.path().join("memo.json");
        let h = Hasher::with_memo(memo.clone());
        let first = h.hash_path(&f).unwrap();
        h.save().unwrap();
        let h = Hasher::with_memo(memo);
        assert_eq!(h.hash_path(&f).unwrap(), first);
        std::fs::write(&f, b"hello, world").unwrap();
        assert_ne!(h.hash_path(&f).unwrap(), first);
    }
}
