//! The content-addressed artefact store.
//!
//! [`Store`] is the interface the runner uses: look up, stage, publish, list and remove entries
//! by [`ArtefactId`], plus the run lock and the per-pipeline refs that remember what each stage
//! instance last produced (for `status --why` and `gc`). [`LocalStore`] implements it on a
//! directory; [`super::remote::RemoteStore`] on object storage (S3, GCS, Azure) with a
//! `LocalStore` as its cache — stages only ever see local paths handed to them by the runner.
//!
//! On disk:
//!
//! ```text
//! <store>/
//!   lock                                  the run lock (flock) and the holder's pid
//!   hashes.json                           memo of source-file content hashes
//!   tmp/<kind>-<key>-<pid>-<n>/           entries being built (never read)
//!   objects/<kind>/<key[..2]>/<key>/
//!     key.json                            the KeyInputs, pretty-printed
//!     manifest.json                       written last: files, sizes, hashes, rows, timings
//!     out/<slot>/...                      the stage's outputs
//!   refs/<pipeline>/<stage>.json          last key of a dataset-wide stage instance
//!   refs/<pipeline>/<stage>/<scene>.json  last key of a per-scene stage instance, per scene
//! ```
//!
//! An entry is built in `tmp/` and published with a single `rename` once its manifest is
//! written, so a killed run (even `kill -9`) never leaves a directory under `objects/` that
//! looks complete and is not. A directory there without a valid manifest, or whose files do
//! not match it, is reported, removed and rebuilt.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::os::unix::fs::OpenOptionsExt as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

use super::CacheError;
use super::key::{ArtefactKey, KeyInputs};
use crate::stage::Warning;

/// Identifies an entry: its stage kind and key.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ArtefactId {
    /// The stage kind (the store's first directory level).
    pub kind: String,
    /// The key.
    pub key: ArtefactKey,
}

/// Version of the manifest layout.
pub const MANIFEST_FORMAT: u32 = 1;

/// One output file of an entry.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Path relative to the entry's `out/`, with `/`.
    pub path: String,
    /// Size in bytes.
    pub size: u64,
    /// BLAKE3 of the contents.
    pub blake3: String,
}

/// An entry's manifest: written last, so its presence marks a complete entry.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: u32,
    /// The stage kind.
    pub kind: String,
    /// The entry's key.
    pub key: ArtefactKey,
    /// The scene, for per-scene entries.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// Every output file, sorted by path.
    pub files: Vec<FileEntry>,
    /// Row counts of tabular outputs, by path.
    #[serde(default)]
    pub rows: BTreeMap<String, u64>,
    /// Stage metrics.
    #[serde(default)]
    pub metrics: BTreeMap<String, serde_json::Value>,
    /// Warnings the stage recorded.
    #[serde(default)]
    pub warnings: Vec<Warning>,
    /// Wall time of the stage run, seconds.
    pub duration_secs: f64,
    /// What the key was computed from.
    pub key_inputs: KeyInputs,
    /// On object storage: the upload (under the entry's `uploads/`) this manifest commits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upload: Option<String>,
}

impl Manifest {
    /// The manifest of a new entry `id` with nothing recorded yet: no files (publishing
    /// lists them), rows, metrics or warnings.
    pub fn new(id: &ArtefactId, key_inputs: KeyInputs) -> Self {
        Self {
            format: MANIFEST_FORMAT,
            kind: id.kind.clone(),
            key: id.key.clone(),
            scene: key_inputs.scene.clone(),
            files: vec![],
            rows: BTreeMap::new(),
            metrics: BTreeMap::new(),
            warnings: vec![],
            duration_secs: 0.0,
            key_inputs,
            upload: None,
        }
    }
    /// Total bytes of the outputs.
    pub fn total_bytes(&self) -> u64 {
        self.files.iter().map(|f| f.size).sum()
    }
}

/// A complete entry found in (or just published to) the store.
#[derive(Debug, Clone)]
pub struct Entry {
    /// Local directory holding `out/`.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
}

impl Entry {
    /// The directory of output slot `slot`.
    pub fn slot_dir(&self, slot: &str) -> PathBuf {
        self.dir.join("out").join(slot)
    }
}

/// What a lookup found.
#[derive(Debug)]
pub enum Lookup {
    /// A complete, verified entry.
    Hit(Box<Entry>),
    /// No entry.
    Miss,
    /// Something is there but it is not a complete entry; the reason says what is wrong.
    Corrupt(String),
}

/// How thoroughly to check an entry on lookup.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verify {
    /// Manifest parses, key matches, every file exists with its recorded size.
    Sizes,
    /// As `Sizes`, and every file's content hash matches.
    Hashes,
}

/// An entry under construction: the stage writes into `out_dir()`.
#[derive(Debug)]
pub struct Staging {
    /// The entry being built.
    pub id: ArtefactId,
    /// The temporary directory.
    pub dir: PathBuf,
}

impl Staging {
    /// Where outputs go (`<tmp>/out`).
    pub fn out_dir(&self) -> PathBuf {
        self.dir.join("out")
    }
    /// Where the running stage's temporary files go (`<tmp>/scratch`; removed before the
    /// entry is published).
    pub fn scratch_dir(&self) -> PathBuf {
        self.dir.join("scratch")
    }
}

/// What a stage instance last produced, remembered per pipeline.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RefRecord {
    /// The stage kind.
    pub kind: String,
    /// The key.
    pub key: ArtefactKey,
    /// The key's inputs (kept here too, so the explanation survives a gc of the entry).
    pub key_inputs: KeyInputs,
}

/// Held while a run writes to the store; released on drop.
#[derive(Debug)]
pub struct StoreLock {
    _file: Option<std::fs::File>,
}

/// The store interface the runner uses.
pub trait Store: Send + Sync {
    /// Where the store is, for messages.
    fn location(&self) -> String;
    /// Take the run lock, waiting for another holder (`wait`) or failing with
    /// [`CacheError::Locked`]. `on_wait` is called once before blocking.
    ///
    /// # Errors
    /// If the lock is held and `wait` is false, or the lock file cannot be opened.
    fn lock(&self, wait: bool, on_wait: &dyn Fn(&str)) -> Result<StoreLock, CacheError>;
    /// Take the run lock shared: many holders at once (concurrent `run-task` workers on one
    /// machine), none while an exclusive holder (`run`, `gc`) has it.
    ///
    /// # Errors
    /// As [`Store::lock`].
    fn lock_shared(&self, wait: bool, on_wait: &dyn Fn(&str)) -> Result<StoreLock, CacheError>;
    /// Look an entry up.
    ///
    /// # Errors
    /// On I/O failure (a missing entry is `Ok(Lookup::Miss)`).
    fn lookup(&self, id: &ArtefactId, verify: Verify) -> Result<Lookup, CacheError>;
    /// Whether an entry is there, without fetching it (for `plan`, `status` and a task's
    /// check of its own outputs). A hit's `dir` may then be a remote location.
    ///
    /// # Errors
    /// On I/O failure.
    fn peek(&self, id: &ArtefactId) -> Result<Lookup, CacheError> {
        self.lookup(id, Verify::Sizes)
    }
    /// Start building an entry.
    ///
    /// # Errors
    /// If the temporary directory cannot be created.
    fn begin(&self, id: &ArtefactId) -> Result<Staging, CacheError>;
    /// Finish an entry: hash its files, write `key.json` and `manifest.json`, publish it.
    /// `manifest.files` is filled in here.
    ///
    /// # Errors
    /// If files cannot be hashed or the entry cannot be moved into place.
    fn publish(&self, staging: Staging, manifest: Manifest) -> Result<Entry, CacheError>;
    /// Throw away an unfinished entry.
    fn abandon(&self, staging: Staging);
    /// Remove an entry; returns the bytes freed.
    ///
    /// # Errors
    /// On I/O failure.
    fn remove(&self, id: &ArtefactId) -> Result<u64, CacheError>;
    /// Every entry directory present (complete or not), sorted.
    ///
    /// # Errors
    /// On I/O failure.
    fn list(&self) -> Result<Vec<ArtefactId>, CacheError>;
    /// Remove leftovers of killed runs from the staging area; returns how many.
    ///
    /// # Errors
    /// On I/O failure.
    fn clean_staging(&self) -> Result<usize, CacheError>;
    /// Remove what interrupted writers left in a shared store: uploads that no manifest
    /// names and that are older than `min_age` (younger ones may belong to a worker still
    /// uploading). Returns the bytes freed. A local store has none (its staging area is
    /// cleaned by [`Store::clean_staging`]).
    ///
    /// # Errors
    /// On I/O failure.
    fn sweep_orphans(&self, min_age: std::time::Duration) -> Result<u64, CacheError> {
        let _ = min_age;
        Ok(0)
    }
    /// Read a stage instance's ref.
    fn read_ref(&self, pipeline: &str, stage: &str, scene: Option<&str>) -> Option<RefRecord>;
    /// Write a stage instance's ref.
    ///
    /// # Errors
    /// On I/O failure.
    fn write_ref(
        &self,
        pipeline: &str,
        stage: &str,
        scene: Option<&str>,
        rec: &RefRecord,
    ) -> Result<(), CacheError>;
    /// The content-hash memo file for source data.
    fn hash_memo_path(&self) -> PathBuf;
}

/// A store on a local directory.
#[derive(Debug)]
pub struct LocalStore {
    root: PathBuf,
}

static STAGING_COUNTER: AtomicU64 = AtomicU64::new(0);

/// The file that makes a folder recognisably affmap's store, written when the store is
/// created. Nothing in a folder without it is ever removed or written (but a store made
/// before markers existed, which holds only what affmap writes, is adopted).
pub const MARKER: &str = "affmap-store.json";

/// What affmap itself writes at a store's root (a folder holding only these, and no marker,
/// is a store from before markers).
const STORE_NAMES: [&str; 6] = ["objects", "refs", "tmp", "lock", "hashes.json", MARKER];

/// How a store's marker reads.
const MARKER_TEXT: &str = "{\"affmap\": \"artefact store\", \"format\": 1}\n";

impl LocalStore {
    /// A store rooted at `root` (created on first write).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    /// The root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }
    fn entry_dir(&self, id: &ArtefactId) -> PathBuf {
        let k = &id.key.0;
        self.root
            .join("objects")
            .join(&id.kind)
            .join(k.get(..2).unwrap_or("xx"))
            .join(k)
    }
    fn ref_path(&self, pipeline: &str, stage: &str, scene: Option<&str>) -> PathBuf {
        let base = self.root.join("refs").join(sanitise(pipeline));
        match scene {
            None => base.join(format!("{}.json", sanitise(stage))),
            Some(s) => base
                .join(sanitise(stage))
                .join(format!("{}.json", sanitise(s))),
        }
    }
    /// Make sure the root is affmap's store before anything in it is written or removed:
    /// a missing or empty folder becomes one (the marker is written), a folder with the
    /// marker is one, a folder holding only what affmap writes (a store made before markers)
    /// is adopted; any other folder is refused with [`CacheError::NotAStore`].
    ///
    /// # Errors
    /// [`CacheError::NotAStore`], [`CacheError::Link`] (the marker is a link), or I/O.
    pub fn claim(&self) -> Result<(), CacheError> {
        let marker = self.root.join(MARKER);
        match std::fs::symlink_metadata(&marker) {
            Ok(m) if m.is_file() => return Ok(()),
            Ok(m) if m.file_type().is_symlink() => return Err(CacheError::Link { path: marker }),
            Ok(_) => {
                return Err(CacheError::NotAStore {
                    path: self.root.clone(),
                    why: format!("its {MARKER} is not a file"),
                });
            }
            // A root that is a file is refused below.
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory
                ) => {}
            Err(e) => return Err(CacheError::io("read", &marker, e)),
        }
        match std::fs::symlink_metadata(&self.root) {
            Ok(m) if !m.is_dir() => {
                return Err(CacheError::NotAStore {
                    path: self.root.clone(),
                    why: "it is a file, not a folder".into(),
                });
            }
            Ok(_) => {
                let mut foreign = Vec::new();
                let rd = std::fs::read_dir(&self.root)
                    .map_err(|e| CacheError::io("list directory", &self.root, e))?;
                for e in rd {
                    let e = e.map_err(|e| CacheError::io("list directory", &self.root, e))?;
                    let name = e.file_name().to_string_lossy().into_owned();
                    let ours = STORE_NAMES.contains(&name.as_str())
                        || (name.starts_with(".hashes.json.") && name.ends_with(".tmp"));
                    if !ours {
                        foreign.push(name);
                    }
                }
                if !foreign.is_empty() {
                    foreign.sort();
                    let n = foreign.len();
                    let mut found = foreign
                        .iter()
                        .take(3)
                        .map(|f| format!("{f:?}"))
                        .collect::<Vec<_>>()
                        .join(", ");
                    if n > 3 {
                        found.push_str(&format!(" and {} more", n - 3));
                    }
                    return Err(CacheError::NotAStore {
                        path: self.root.clone(),
                        why: format!("it has no {MARKER} and holds {found}"),
                    });
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::create_dir_all(&self.root)
                    .map_err(|e| CacheError::io("create directory", &self.root, e))?;
            }
            Err(e) => return Err(CacheError::io("read", &self.root, e)),
        }
        // Exclusive create: two runs claiming one new store at once both succeed.
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&marker)
        {
            Ok(mut f) => f
                .write_all(MARKER_TEXT.as_bytes())
                .map_err(|e| CacheError::io("write", &marker, e)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(()),
            Err(e) => Err(CacheError::io("create", &marker, e)),
        }
    }

    fn check(&self, dir: &Path, id: &ArtefactId, verify: Verify) -> Result<Entry, String> {
        let mpath = dir.join("manifest.json");
        let bytes = match std::fs::read(&mpath) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err("no manifest.json (an unfinished or damaged entry)".into());
            }
            Err(e) => return Err(format!("cannot read manifest.json: {e}")),
        };
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .map_err(|e| format!("manifest.json does not parse: {e}"))?;
        if manifest.key != id.key || manifest.kind != id.kind {
            return Err(format!(
                "manifest.json is for {}/{}, not this entry",
                manifest.kind, manifest.key
            ));
        }
        let out = dir.join("out");
        // Stages read whole slot directories: a file the manifest does not list (added by
        // hand, or left by something else) would be read unchecked.
        let mut present = Vec::new();
        if out.exists() {
            super::hash::list_files(&out, &out, &mut present).map_err(|e| e.to_string())?;
        }
        let listed: std::collections::BTreeSet<&str> =
            manifest.files.iter().map(|f| f.path.as_str()).collect();
        if let Some(extra) = present.iter().find(|p| !listed.contains(p.as_str())) {
            return Err(format!(
                "out/{extra} is not listed in the manifest (a file was added to the entry)"
            ));
        }
        for f in &manifest.files {
            let p = out.join(&f.path);
            let meta = std::fs::metadata(&p).map_err(|e| {
                format!("output {:?} listed in the manifest is missing: {e}", f.path)
            })?;
            if meta.len() != f.size {
                return Err(format!(
                    "output {:?} has {} bytes, the manifest says {}",
                    f.path,
                    meta.len(),
                    f.size
                ));
            }
            if verify == Verify::Hashes {
                let h = super::hash::hash_file(&p).map_err(|e| e.to_string())?;
                if h != f.blake3 {
                    return Err(format!(
                        "output {:?} does not match its content hash",
                        f.path
                    ));
                }
            }
        }
        Ok(Entry {
            dir: dir.to_path_buf(),
            manifest,
        })
    }
}

impl LocalStore {
    fn take_lock(
        &self,
        shared: bool,
        wait: bool,
        on_wait: &dyn Fn(&str),
    ) -> Result<StoreLock, CacheError> {
        let path = self.root.join("lock");
        let claimed = self.claim();
        // Never through a link: a `lock` pointing at a user's file would be truncated.
        let no_follow = || {
            let mut o = std::fs::OpenOptions::new();
            o.custom_flags(libc::O_NOFOLLOW);
            o
        };
        let opened = match claimed {
            Ok(()) => no_follow()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path),
            Err(CacheError::Io { source, .. }) if read_only(&source) => Err(source),
            Err(e) => return Err(e),
        };
        let (mut file, writable) = match opened {
            Ok(f) => (f, true),
            Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
                return Err(CacheError::Link { path });
            }
            Err(e) if read_only(&e) && self.root.is_dir() => {
                // A store this user cannot write (a read-only mount, another user's store):
                // no run can write it through this path, so a fully cached run needs no
                // exclusive hold; take the lock file's flock if it can be opened at all.
                match no_follow().read(true).open(&path) {
                    Ok(f) => (f, false),
                    Err(_) => {
                        tracing::debug!(
                            "the store {} is read-only and has no lock file; not locking",
                            self.root.display()
                        );
                        return Ok(StoreLock { _file: None });
                    }
                }
            }
            Err(e) => return Err(CacheError::io("open", &path, e)),
        };
        let tried = if shared {
            file.try_lock_shared()
        } else {
            file.try_lock()
        };
        match tried {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path)
                    .unwrap_or_default()
                    .trim()
                    .to_owned();
                if !wait {
                    return Err(CacheError::Locked { path, holder });
                }
                on_wait(&holder);
                let got = if shared {
                    file.lock_shared()
                } else {
                    file.lock()
                };
                got.map_err(|e| CacheError::io("lock", &path, e))?;
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(CacheError::io("lock", &path, e)),
        }
        if !shared && writable {
            file.set_len(0)
                .map_err(|e| CacheError::io("write", &path, e))?;
            let _ = write!(file, "{}", std::process::id());
        }
        Ok(StoreLock { _file: Some(file) })
    }
}

/// Whether an I/O error means "this may not be written here".
fn read_only(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem
    )
}

/// Make a name safe as one path component.
pub(crate) fn sanitise(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Write `bytes` to `path` atomically: a sibling temporary file, fsync, rename.
///
/// # Errors
/// On I/O failure.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CacheError> {
    let parent = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| CacheError::io("create directory", parent, e))?;
    let n = STAGING_COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = parent.join(format!(".{name}.{}.{n}.tmp", std::process::id()));
    let mut f = std::fs::File::create(&tmp).map_err(|e| CacheError::io("create", &tmp, e))?;
    f.write_all(bytes)
        .map_err(|e| CacheError::io("write", &tmp, e))?;
    f.sync_all().map_err(|e| CacheError::io("sync", &tmp, e))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| CacheError::io("rename", path, e))
}

fn dir_size(p: &Path) -> u64 {
    let mut files = Vec::new();
    if super::hash::list_files(p, p, &mut files).is_err() {
        return 0;
    }
    files
        .iter()
        .filter_map(|f| std::fs::metadata(p.join(f)).ok())
        .map(|m| m.len())
        .sum()
}

fn sync_tree(dir: &Path) -> Result<(), CacheError> {
    let mut files = Vec::new();
    super::hash::list_files(dir, dir, &mut files)?;
    for f in files {
        let p = dir.join(f);
        let file = std::fs::File::open(&p).map_err(|e| CacheError::io("open", &p, e))?;
        file.sync_all().map_err(|e| CacheError::io("sync", &p, e))?;
    }
    Ok(())
}

impl Store for LocalStore {
    fn location(&self) -> String {
        self.root.display().to_string()
    }

    fn lock(&self, wait: bool, on_wait: &dyn Fn(&str)) -> Result<StoreLock, CacheError> {
        self.take_lock(false, wait, on_wait)
    }

    fn lock_shared(&self, wait: bool, on_wait: &dyn Fn(&str)) -> Result<StoreLock, CacheError> {
        self.take_lock(true, wait, on_wait)
    }

    fn lookup(&self, id: &ArtefactId, verify: Verify) -> Result<Lookup, CacheError> {
        let dir = self.entry_dir(id);
        if !dir.exists() {
            return Ok(Lookup::Miss);
        }
        Ok(match self.check(&dir, id, verify) {
            Ok(e) => Lookup::Hit(Box::new(e)),
            Err(why) => Lookup::Corrupt(why),
        })
    }

    fn begin(&self, id: &ArtefactId) -> Result<Staging, CacheError> {
        let n = STAGING_COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = self.root.join("tmp").join(format!(
            "{}-{}-{}-{n}",
            sanitise(&id.kind),
            id.key.short(),
            std::process::id()
        ));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| CacheError::io("remove", &dir, e))?;
        }
        let out = dir.join("out");
        std::fs::create_dir_all(&out).map_err(|e| CacheError::io("create directory", &out, e))?;
        Ok(Staging {
            id: id.clone(),
            dir,
        })
    }

    fn publish(&self, staging: Staging, mut manifest: Manifest) -> Result<Entry, CacheError> {
        let out = staging.out_dir();
        let mut files = Vec::new();
        super::hash::list_files(&out, &out, &mut files)?;
        files.sort();
        manifest.files = files
            .into_iter()
            .map(|rel| {
                let p = out.join(&rel);
                let size = std::fs::metadata(&p)
                    .map_err(|e| CacheError::io("stat", &p, e))?
                    .len();
                Ok(FileEntry {
                    blake3: super::hash::hash_file(&p)?,
                    path: rel,
                    size,
                })
            })
            .collect::<Result<_, CacheError>>()?;
        sync_tree(&out)?;
        let key_json = serde_json::to_vec_pretty(&manifest.key_inputs).map_err(|source| {
            CacheError::Serialise {
                what: "key.json",
                source,
            }
        })?;
        write_atomic(&staging.dir.join("key.json"), &key_json)?;
        let man_json =
            serde_json::to_vec_pretty(&manifest).map_err(|source| CacheError::Serialise {
                what: "manifest.json",
                source,
            })?;
        write_atomic(&staging.dir.join("manifest.json"), &man_json)?;

        let target = self.entry_dir(&staging.id);
        let parent = target.parent().unwrap_or(&self.root);
        std::fs::create_dir_all(parent)
            .map_err(|e| CacheError::io("create directory", parent, e))?;
        if let Err(e) = std::fs::rename(&staging.dir, &target) {
            // Someone published the same key first (or a damaged entry is in the way).
            if let Ok(existing) = self.check(&target, &staging.id, Verify::Sizes) {
                let _ = std::fs::remove_dir_all(&staging.dir);
                return Ok(existing);
            }
            if target.exists() {
                std::fs::remove_dir_all(&target)
                    .map_err(|e| CacheError::io("remove", &target, e))?;
                std::fs::rename(&staging.dir, &target)
                    .map_err(|e| CacheError::io("rename", &target, e))?;
            } else {
                return Err(CacheError::io("rename", &target, e));
            }
        }
        // Make the rename durable.
        if let Ok(d) = std::fs::File::open(parent) {
            let _ = d.sync_all();
        }
        Ok(Entry {
            dir: target,
            manifest,
        })
    }

    fn abandon(&self, staging: Staging) {
        let _ = std::fs::remove_dir_all(&staging.dir);
    }

    fn remove(&self, id: &ArtefactId) -> Result<u64, CacheError> {
        let dir = self.entry_dir(id);
        if !dir.exists() {
            return Ok(0);
        }
        self.claim()?;
        let size = dir_size(&dir);
        // Rename away first, so a half-deleted entry is never visible under objects/.
        let n = STAGING_COUNTER.fetch_add(1, Ordering::Relaxed);
        let trash = self
            .root
            .join("tmp")
            .join(format!("trash-{}-{n}", std::process::id()));
        std::fs::create_dir_all(self.root.join("tmp"))
            .map_err(|e| CacheError::io("create directory", self.root.join("tmp"), e))?;
        std::fs::rename(&dir, &trash).map_err(|e| CacheError::io("rename", &dir, e))?;
        std::fs::remove_dir_all(&trash).map_err(|e| CacheError::io("remove", &trash, e))?;
        Ok(size)
    }

    fn list(&self) -> Result<Vec<ArtefactId>, CacheError> {
        let objects = self.root.join("objects");
        let mut out = Vec::new();
        let Ok(kinds) = std::fs::read_dir(&objects) else {
            return Ok(out);
        };
        for kind in kinds {
            let kind = kind.map_err(|e| CacheError::io("list directory", &objects, e))?;
            let kind_name = kind.file_name().to_string_lossy().into_owned();
            for prefix in std::fs::read_dir(kind.path())
                .map_err(|e| CacheError::io("list directory", kind.path(), e))?
            {
                let prefix =
                    prefix.map_err(|e| CacheError::io("list directory", kind.path(), e))?;
                for entry in std::fs::read_dir(prefix.path())
                    .map_err(|e| CacheError::io("list directory", prefix.path(), e))?
                {
                    let entry =
                        entry.map_err(|e| CacheError::io("list directory", prefix.path(), e))?;
                    out.push(ArtefactId {
                        kind: kind_name.clone(),
                        key: ArtefactKey(entry.file_name().to_string_lossy().into_owned()),
                    });
                }
            }
        }
        out.sort();
        Ok(out)
    }

    fn clean_staging(&self) -> Result<usize, CacheError> {
        let tmp = self.root.join("tmp");
        if std::fs::symlink_metadata(&tmp).is_err() {
            return Ok(0);
        }
        self.claim()?;
        if std::fs::symlink_metadata(&tmp).is_ok_and(|m| !m.is_dir()) {
            std::fs::remove_file(&tmp).map_err(|e| CacheError::io("remove", &tmp, e))?;
            return Ok(1);
        }
        let Ok(rd) = std::fs::read_dir(&tmp) else {
            return Ok(0);
        };
        let mut n = 0;
        for e in rd {
            let e = e.map_err(|e| CacheError::io("list directory", &tmp, e))?;
            let is_dir = e.file_type().is_ok_and(|t| t.is_dir());
            let removed = if is_dir {
                std::fs::remove_dir_all(e.path())
            } else {
                // A stray file (affmap puts only directories here): removing it as a
                // directory would fail and block every run.
                std::fs::remove_file(e.path())
            };
            removed.map_err(|err| CacheError::io("remove", e.path(), err))?;
            n += 1;
        }
        Ok(n)
    }

    fn read_ref(&self, pipeline: &str, stage: &str, scene: Option<&str>) -> Option<RefRecord> {
        let bytes = std::fs::read(self.ref_path(pipeline, stage, scene)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    fn write_ref(
        &self,
        pipeline: &str,
        stage: &str,
        scene: Option<&str>,
        rec: &RefRecord,
    ) -> Result<(), CacheError> {
        let bytes = serde_json::to_vec_pretty(rec).map_err(|source| CacheError::Serialise {
            what: "ref",
            source,
        })?;
        write_atomic(&self.ref_path(pipeline, stage, scene), &bytes)
    }

    fn hash_memo_path(&self) -> PathBuf {
        self.root.join("hashes.json")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(id: &ArtefactId) -> Manifest {
        Manifest::new(id, KeyInputs::bare(&id.kind))
    }

    #[test]
    fn publish_lookup_corrupt_remove() {
        let d = tempfile::tempdir().unwrap();
        let store = LocalStore::new(d.path());
        let id = ArtefactId {
            kind: "k".into(),
            key: ArtefactKey("ab".repeat(32)),
        };
        assert!(matches!(
            store.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Miss
        ));
        let st = store.begin(&id).unwrap();
        std::fs::create_dir_all(st.out_dir().join("slot")).unwrap();
        std::fs::write(st.out_dir().join("slot/a.txt"), b"hello").unwrap();
        let e = store.publish(st, manifest(&id)).unwrap();
        assert_eq!(e.manifest.files.len(), 1);
        assert_eq!(e.manifest.files[0].path, "slot/a.txt");
        assert!(matches!(
            store.lookup(&id, Verify::Hashes).unwrap(),
            Lookup::Hit(_)
        ));
        assert_eq!(store.list().unwrap(), vec![id.clone()]);

        // Same size, different bytes: only a hash check notices.
        std::fs::write(e.slot_dir("slot").join("a.txt"), b"HELLO").unwrap();
        assert!(matches!(
            store.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Hit(_)
        ));
        assert!(matches!(
            store.lookup(&id, Verify::Hashes).unwrap(),
            Lookup::Corrupt(_)
        ));
        // Truncated: a size check notices.
        std::fs::write(e.slot_dir("slot").join("a.txt"), b"he").unwrap();
        let Lookup::Corrupt(why) = store.lookup(&id, Verify::Sizes).unwrap() else {
            panic!()
        };
        assert!(why.contains("has 2 bytes, the manifest says 5"), "{why}");
        // No manifest: not an entry.
        std::fs::remove_file(e.dir.join("manifest.json")).unwrap();
        assert!(matches!(
            store.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Corrupt(_)
        ));
        assert!(store.remove(&id).unwrap() > 0);
        assert!(matches!(
            store.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Miss
        ));
    }

    #[test]
    fn lock_is_exclusive() {
        let d = tempfile::tempdir().unwrap();
        let store = LocalStore::new(d.path());
        let held = store.lock(false, &|_| {}).unwrap();
        let err = store.lock(false, &|_| {}).unwrap_err();
        assert!(
            err.to_string().contains("locked by another affmap run"),
            "{err}"
        );
        drop(held);
        store.lock(false, &|_| {}).unwrap();
    }
}
