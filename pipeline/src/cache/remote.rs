//! The artefact store on object storage (S3 and compatible, GCS, Azure, a local directory
//! through `file://`), through the `object_store` crate, with a local cache beside it.
//!
//! Stages only ever see local paths, so a [`RemoteStore`] keeps a [`LocalStore`] as its cache:
//! a lookup that misses locally downloads the entry (every file checked against the manifest's
//! size and BLAKE3) and publishes it into the cache; publishing builds locally as before and
//! then uploads.
//!
//! In the bucket, under the URL's prefix:
//!
//! ```text
//! objects/<kind>/<key[..2]>/<key>/manifest.json          the commit point (create-if-absent)
//! objects/<kind>/<key[..2]>/<key>/uploads/<id>/key.json
//! objects/<kind>/<key[..2]>/<key>/uploads/<id>/out/...   the files the manifest names
//! refs/<pipeline>/<stage>[/<scene>].json
//! ```
//!
//! Publishing is idempotent and race-safe: each writer uploads its files under an upload id of
//! its own, then creates `manifest.json` only if absent (S3 `If-None-Match: *`, GCS
//! generation preconditions, Azure `If-None-Match`, `O_EXCL` locally). The manifest records the
//! upload id it belongs to, so two workers producing the same key both succeed and the store
//! holds exactly one complete artefact: the loser deletes its upload and adopts the winner's
//! artefact in its local cache, so everything downstream of it on that machine reads the same
//! bytes as everyone else. A worker killed mid-upload leaves an upload no manifest names;
//! `affmap gc` removes it.

use std::collections::BTreeSet;
use std::path::{Path as FsPath, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use futures::{StreamExt as _, TryStreamExt as _};
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt as _, PutMode, PutOptions, PutPayload};

use super::CacheError;
use super::key::ArtefactKey;
use super::store::{
    ArtefactId, Entry, LocalStore, Lookup, Manifest, RefRecord, Staging, Store, StoreLock, Verify,
    sanitise,
};

/// How many files of one entry are transferred at once.
const PARALLEL_TRANSFERS: usize = 8;

static UPLOAD_COUNTER: AtomicU64 = AtomicU64::new(0);

/// An artefact store on object storage with a local cache.
pub struct RemoteStore {
    url: String,
    store: Arc<dyn ObjectStore>,
    prefix: Path,
    cache: LocalStore,
    rt: tokio::runtime::Runtime,
}

impl std::fmt::Debug for RemoteStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteStore")
            .field("url", &self.url)
            .field("cache", &self.cache.root())
            .finish_non_exhaustive()
    }
}

/// Is `s` a store URL (as opposed to a directory)?
pub fn is_url(s: &str) -> bool {
    s.split_once("://").is_some_and(|(scheme, _)| {
        !scheme.is_empty()
            && scheme
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
    })
}

impl RemoteStore {
    /// Open the store at `url` (`s3://bucket/prefix`, `gs://…`, `az://…`, `file:///dir`,
    /// `memory://`), caching entries under `cache`.
    ///
    /// Credentials and endpoints come from the environment as each service's tools read them
    /// (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_ENDPOINT`, `AWS_ALLOW_HTTP`,
    /// `AWS_REGION`; `GOOGLE_SERVICE_ACCOUNT`; `AZURE_STORAGE_ACCOUNT_NAME`, …). On S3,
    /// create-if-absent uses `If-None-Match` unless `AWS_CONDITIONAL_PUT` says otherwise.
    ///
    /// # Errors
    /// If the URL does not parse, names an unsupported scheme, or the client cannot be built.
    pub fn open(url: &str, cache: impl Into<PathBuf>) -> Result<Self, CacheError> {
        Self::open_with_options(url, cache, &[])
    }

    /// As [`RemoteStore::open`], with client options on top of the environment, named as
    /// the environment variables are (`aws_endpoint`, `azure_storage_use_emulator`,
    /// `google_service_account`, …).
    ///
    /// # Errors
    /// As [`RemoteStore::open`], and for an option the client does not know.
    pub fn open_with_options(
        url: &str,
        cache: impl Into<PathBuf>,
        options: &[(String, String)],
    ) -> Result<Self, CacheError> {
        let bad = |why: String| CacheError::Config {
            url: url.to_owned(),
            why,
        };
        let parsed = url::Url::parse(url).map_err(|e| bad(format!("not a URL: {e}")))?;
        let (scheme, path) = object_store::ObjectStoreScheme::parse(&parsed)
            .map_err(|e| bad(format!("unsupported store URL: {e}")))?;
        let prefix = path;
        let store: Arc<dyn ObjectStore> = match scheme {
            object_store::ObjectStoreScheme::AmazonS3 => {
                let b = object_store::aws::AmazonS3Builder::from_env().with_url(url);
                let mut b =
                    with_options(b, options, object_store::aws::AmazonS3Builder::with_config)
                        .map_err(bad)?;
                if std::env::var_os("AWS_CONDITIONAL_PUT").is_none()
                    && !options
                        .iter()
                        .any(|(k, _)| k.eq_ignore_ascii_case("aws_conditional_put"))
                {
                    b = b.with_conditional_put(object_store::aws::S3ConditionalPut::ETagMatch);
                }
                Arc::new(b.build().map_err(|e| bad(e.to_string()))?)
            }
            object_store::ObjectStoreScheme::GoogleCloudStorage => {
                let b = object_store::gcp::GoogleCloudStorageBuilder::from_env().with_url(url);
                let b = with_options(
                    b,
                    options,
                    object_store::gcp::GoogleCloudStorageBuilder::with_config,
                )
                .map_err(bad)?;
                Arc::new(b.build().map_err(|e| bad(e.to_string()))?)
            }
            object_store::ObjectStoreScheme::MicrosoftAzure => {
                let b = object_store::azure::MicrosoftAzureBuilder::from_env().with_url(url);
                let b = with_options(
                    b,
                    options,
                    object_store::azure::MicrosoftAzureBuilder::with_config,
                )
                .map_err(bad)?;
                Arc::new(b.build().map_err(|e| bad(e.to_string()))?)
            }
            _ if !options.is_empty() => {
                return Err(bad(
                    "client options are for s3://, gs:// and az:// stores only".into(),
                ));
            }
            object_store::ObjectStoreScheme::Local => {
                std::fs::create_dir_all(format!("/{prefix}"))
                    .map_err(|e| CacheError::io("create directory", format!("/{prefix}"), e))?;
                Arc::new(object_store::local::LocalFileSystem::new())
            }
            object_store::ObjectStoreScheme::Memory => {
                Arc::new(object_store::memory::InMemory::new())
            }
            other => {
                return Err(bad(format!(
                    "scheme {other:?} is not supported for artefact stores (use s3://, gs://, \
                     az://, file:// or a directory)"
                )));
            }
        };
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("affmap-store-io")
            .enable_all()
            .build()
            .map_err(|e| CacheError::io("start the store's I/O threads", PathBuf::new(), e))?;
        Ok(Self {
            url: url.trim_end_matches('/').to_owned(),
            store,
            prefix,
            cache: LocalStore::new(cache),
            rt,
        })
    }

    /// The local cache.
    pub fn cache(&self) -> &LocalStore {
        &self.cache
    }

    fn child(&self, rel: &str) -> Path {
        let mut p = self.prefix.clone();
        for part in rel.split('/').filter(|s| !s.is_empty()) {
            p = p.clone().join(part);
        }
        p
    }

    fn entry_prefix(&self, id: &ArtefactId) -> String {
        let k = &id.key.0;
        format!(
            "objects/{}/{}/{k}",
            sanitise(&id.kind),
            k.get(..2).unwrap_or("xx")
        )
    }

    fn err(&self, op: &'static str, path: &Path, e: object_store::Error) -> CacheError {
        CacheError::Remote {
            op,
            location: format!("{}/{}", self.url, rel_to(&self.prefix, path)),
            source: Box::new(e),
        }
    }

    /// The remote manifest of `id`, if there is one.
    fn remote_manifest(
        &self,
        id: &ArtefactId,
    ) -> Result<Option<Result<Manifest, String>>, CacheError> {
        let path = self.child(&format!("{}/manifest.json", self.entry_prefix(id)));
        let got = self.rt.block_on(async {
            match self.store.get(&path).await {
                Ok(r) => r.bytes().await.map(Some),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        });
        let Some(bytes) = got.map_err(|e| self.err("read", &path, e))? else {
            return Ok(None);
        };
        Ok(Some(
            serde_json::from_slice::<Manifest>(&bytes)
                .map_err(|e| format!("the remote manifest.json does not parse: {e}"))
                .and_then(|m| {
                    if m.key != id.key || m.kind != id.kind {
                        Err(format!(
                            "the remote manifest.json is for {}/{}, not this entry",
                            m.kind, m.key
                        ))
                    } else if m.upload.is_none() {
                        Err("the remote manifest.json names no upload".into())
                    } else {
                        Ok(m)
                    }
                }),
        ))
    }

    /// Download a remote entry into the local cache, verifying every file.
    fn fetch(&self, id: &ArtefactId, manifest: Manifest) -> Result<Lookup, CacheError> {
        let Some(upload) = manifest.upload.clone() else {
            return Ok(Lookup::Corrupt(
                "the remote manifest names no upload".into(),
            ));
        };
        let base = format!("{}/uploads/{upload}", self.entry_prefix(id));
        let staging = self.cache.begin(id)?;
        let out = staging.out_dir();
        let result: Result<Result<(), String>, CacheError> = self.rt.block_on(async {
            let jobs = manifest.files.iter().map(|f| {
                let src = self.child(&format!("{base}/out/{}", f.path));
                let dst = out.join(&f.path);
                async move {
                    if let Some(parent) = dst.parent() {
                        tokio::fs::create_dir_all(parent)
                            .await
                            .map_err(|e| CacheError::io("create directory", parent, e))?;
                    }
                    let r = match self.store.get(&src).await {
                        Ok(r) => r,
                        Err(object_store::Error::NotFound { .. }) => {
                            return Ok(Err(format!(
                                "output {:?} listed in the remote manifest is missing",
                                f.path
                            )));
                        }
                        Err(e) => return Err(self.err("read", &src, e)),
                    };
                    let mut stream = r.into_stream();
                    let mut file = tokio::fs::File::create(&dst)
                        .await
                        .map_err(|e| CacheError::io("create", &dst, e))?;
                    let mut hasher = blake3::Hasher::new();
                    let mut size = 0u64;
                    while let Some(chunk) = stream.next().await {
                        let chunk = chunk.map_err(|e| self.err("read", &src, e))?;
                        hasher.update(&chunk);
                        size += chunk.len() as u64;
                        tokio::io::AsyncWriteExt::write_all(&mut file, &chunk)
                            .await
                            .map_err(|e| CacheError::io("write", &dst, e))?;
                    }
                    tokio::io::AsyncWriteExt::flush(&mut file)
                        .await
                        .map_err(|e| CacheError::io("write", &dst, e))?;
                    if size != f.size {
                        return Ok(Err(format!(
                            "remote output {:?} has {size} bytes, the manifest says {}",
                            f.path, f.size
                        )));
                    }
                    if hasher.finalize().to_hex().as_str() != f.blake3 {
                        return Ok(Err(format!(
                            "remote output {:?} does not match its content hash",
                            f.path
                        )));
                    }
                    Ok(Ok(()))
                }
            });
            let results: Vec<Result<Result<(), String>, CacheError>> = futures::stream::iter(jobs)
                .buffer_unordered(PARALLEL_TRANSFERS)
                .collect()
                .await;
            for r in results {
                match r {
                    Ok(Ok(())) => {}
                    other => return other,
                }
            }
            Ok(Ok(()))
        });
        match result {
            Ok(Ok(())) => {
                let entry = self.cache.publish(staging, manifest)?;
                Ok(Lookup::Hit(Box::new(entry)))
            }
            Ok(Err(why)) => {
                self.cache.abandon(staging);
                Ok(Lookup::Corrupt(why))
            }
            Err(e) => {
                self.cache.abandon(staging);
                Err(e)
            }
        }
    }

    /// Upload a locally published entry; returns `false` when another writer's manifest was
    /// there first (the entry then holds theirs).
    fn upload(&self, entry: &Entry) -> Result<bool, CacheError> {
        let id = ArtefactId {
            kind: entry.manifest.kind.clone(),
            key: entry.manifest.key.clone(),
        };
        let upload = format!(
            "{}-{}-{}-{}",
            hostname(),
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos()),
            UPLOAD_COUNTER.fetch_add(1, Ordering::Relaxed)
        );
        let base = format!("{}/uploads/{upload}", self.entry_prefix(&id));
        let mut manifest = entry.manifest.clone();
        manifest.upload = Some(upload);
        let man_json =
            serde_json::to_vec_pretty(&manifest).map_err(|source| CacheError::Serialise {
                what: "manifest.json",
                source,
            })?;
        let mut files: Vec<(PathBuf, Path)> = manifest
            .files
            .iter()
            .map(|f| {
                (
                    entry.dir.join("out").join(&f.path),
                    self.child(&format!("{base}/out/{}", f.path)),
                )
            })
            .collect();
        files.push((
            entry.dir.join("key.json"),
            self.child(&format!("{base}/key.json")),
        ));
        let manifest_path = self.child(&format!("{}/manifest.json", self.entry_prefix(&id)));
        self.rt.block_on(async {
            futures::stream::iter(files.iter().map(|(src, dst)| self.put_file(src, dst)))
                .buffer_unordered(PARALLEL_TRANSFERS)
                .try_collect::<Vec<()>>()
                .await?;
            let opts = PutOptions {
                mode: PutMode::Create,
                ..PutOptions::default()
            };
            match self
                .store
                .put_opts(&manifest_path, PutPayload::from(man_json), opts)
                .await
            {
                Ok(_) => Ok(true),
                Err(
                    object_store::Error::AlreadyExists { .. }
                    | object_store::Error::Precondition { .. },
                ) => {
                    // Lost the race: ours is not needed.
                    let ours = self.child(&base);
                    self.delete_prefix(&ours).await?;
                    Ok(false)
                }
                Err(e) => Err(self.err("create", &manifest_path, e)),
            }
        })
    }

    async fn put_file(&self, src: &FsPath, dst: &Path) -> Result<(), CacheError> {
        let mut file = tokio::fs::File::open(src)
            .await
            .map_err(|e| CacheError::io("open", src, e))?;
        let mut w = object_store::buffered::BufWriter::new(Arc::clone(&self.store), dst.clone());
        if let Err(e) = tokio::io::copy(&mut file, &mut w).await {
            let _ = w.abort().await;
            return Err(CacheError::Remote {
                op: "upload",
                location: format!("{}/{}", self.url, rel_to(&self.prefix, dst)),
                source: Box::new(e),
            });
        }
        tokio::io::AsyncWriteExt::shutdown(&mut w)
            .await
            .map_err(|e| CacheError::Remote {
                op: "upload",
                location: format!("{}/{}", self.url, rel_to(&self.prefix, dst)),
                source: Box::new(e),
            })
    }

    async fn delete_prefix(&self, prefix: &Path) -> Result<u64, CacheError> {
        let metas: Vec<object_store::ObjectMeta> = self
            .store
            .list(Some(prefix))
            .try_collect()
            .await
            .map_err(|e| self.err("list", prefix, e))?;
        let bytes = metas.iter().map(|m| m.size).sum();
        for m in metas {
            match self.store.delete(&m.location).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(self.err("delete", &m.location, e)),
            }
        }
        Ok(bytes)
    }

    fn ref_rel(pipeline: &str, stage: &str, scene: Option<&str>) -> String {
        match scene {
            None => format!("refs/{}/{}.json", sanitise(pipeline), sanitise(stage)),
            Some(s) => format!(
                "refs/{}/{}/{}.json",
                sanitise(pipeline),
                sanitise(stage),
                sanitise(s)
            ),
        }
    }
}

/// Apply client options (named as the environment variables are, any case) to a builder.
fn with_options<B, K>(
    mut builder: B,
    options: &[(String, String)],
    set: impl Fn(B, K, String) -> B,
) -> Result<B, String>
where
    K: std::str::FromStr<Err = object_store::Error>,
{
    for (k, v) in options {
        let key: K = k
            .to_ascii_lowercase()
            .parse()
            .map_err(|e: object_store::Error| format!("option {k:?}: {e}"))?;
        builder = set(builder, key, v.clone());
    }
    Ok(builder)
}

/// `path` relative to `prefix`, for messages.
fn rel_to(prefix: &Path, path: &Path) -> String {
    path.prefix_match(prefix).map_or_else(
        || path.to_string(),
        |parts| {
            parts
                .map(|p| p.as_ref().to_owned())
                .collect::<Vec<_>>()
                .join("/")
        },
    )
}

/// Seconds since the Unix epoch.
fn chrono_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| sanitise(h.trim()))
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into())
}

impl Store for RemoteStore {
    fn location(&self) -> String {
        self.url.clone()
    }

    fn lock(&self, wait: bool, on_wait: &dyn Fn(&str)) -> Result<StoreLock, CacheError> {
        self.cache.lock(wait, on_wait)
    }

    fn lock_shared(&self, wait: bool, on_wait: &dyn Fn(&str)) -> Result<StoreLock, CacheError> {
        self.cache.lock_shared(wait, on_wait)
    }

    fn lookup(&self, id: &ArtefactId, verify: Verify) -> Result<Lookup, CacheError> {
        match self.cache.lookup(id, verify)? {
            Lookup::Hit(e) => {
                // The shared store is the truth: a local copy of an entry the bucket lost
                // (a wiped prefix, another store URL) is uploaded again.
                match self.remote_manifest(id)? {
                    Some(Ok(_)) => Ok(Lookup::Hit(e)),
                    Some(Err(why)) => Ok(Lookup::Corrupt(why)),
                    None => {
                        if self.upload(&e)? {
                            Ok(Lookup::Hit(e))
                        } else {
                            self.cache.remove(id)?;
                            self.lookup(id, verify)
                        }
                    }
                }
            }
            local => {
                if matches!(local, Lookup::Corrupt(_)) {
                    self.cache.remove(id)?;
                }
                match self.remote_manifest(id)? {
                    None => Ok(Lookup::Miss),
                    Some(Err(why)) => Ok(Lookup::Corrupt(why)),
                    Some(Ok(m)) => self.fetch(id, m),
                }
            }
        }
    }

    fn peek(&self, id: &ArtefactId) -> Result<Lookup, CacheError> {
        let local = self.cache.lookup(id, Verify::Sizes)?;
        let remote = self.remote_manifest(id)?;
        if matches!(local, Lookup::Hit(_)) {
            // In the cache but not in the bucket: the lookup uploads it again.
            return match remote {
                Some(Ok(_)) => Ok(local),
                _ => self.lookup(id, Verify::Sizes),
            };
        }
        Ok(match remote {
            None => Lookup::Miss,
            Some(Err(why)) => Lookup::Corrupt(why),
            Some(Ok(manifest)) => {
                let dir = PathBuf::from(format!(
                    "{}/{}/uploads/{}",
                    self.url,
                    self.entry_prefix(id),
                    manifest.upload.as_deref().unwrap_or_default()
                ));
                Lookup::Hit(Box::new(Entry { dir, manifest }))
            }
        })
    }

    fn begin(&self, id: &ArtefactId) -> Result<Staging, CacheError> {
        self.cache.begin(id)
    }

    fn publish(&self, staging: Staging, manifest: Manifest) -> Result<Entry, CacheError> {
        let id = staging.id.clone();
        let entry = self.cache.publish(staging, manifest)?;
        if self.upload(&entry)? {
            return Ok(entry);
        }
        // Another worker published this key first: adopt theirs, so this machine reads the
        // same bytes as every other.
        self.cache.remove(&id)?;
        match self.lookup(&id, Verify::Hashes)? {
            Lookup::Hit(e) => Ok(*e),
            Lookup::Miss => Err(CacheError::Remote {
                op: "read back",
                location: format!("{}/{}/manifest.json", self.url, self.entry_prefix(&id)),
                source: "the entry another worker published vanished".into(),
            }),
            Lookup::Corrupt(why) => Err(CacheError::Remote {
                op: "read back",
                location: format!("{}/{}/manifest.json", self.url, self.entry_prefix(&id)),
                source: why.into(),
            }),
        }
    }

    fn abandon(&self, staging: Staging) {
        self.cache.abandon(staging);
    }

    fn remove(&self, id: &ArtefactId) -> Result<u64, CacheError> {
        let local = self.cache.remove(id)?;
        let prefix = self.child(&self.entry_prefix(id));
        let manifest = self.child(&format!("{}/manifest.json", self.entry_prefix(id)));
        let remote = self.rt.block_on(async {
            // The manifest first: the entry stops existing before its files go.
            match self.store.delete(&manifest).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(self.err("delete", &manifest, e)),
            }
            self.delete_prefix(&prefix).await
        })?;
        Ok(local.max(remote))
    }

    fn list(&self) -> Result<Vec<ArtefactId>, CacheError> {
        let objects = self.child("objects");
        let metas: Vec<object_store::ObjectMeta> = self
            .rt
            .block_on(self.store.list(Some(&objects)).try_collect())
            .map_err(|e| self.err("list", &objects, e))?;
        let mut ids: BTreeSet<ArtefactId> = self.cache.list()?.into_iter().collect();
        for m in metas {
            let rel = rel_to(&objects, &m.location);
            let parts: Vec<&str> = rel.split('/').collect();
            if parts.len() >= 3 {
                ids.insert(ArtefactId {
                    kind: parts[0].to_owned(),
                    key: ArtefactKey(parts[2].to_owned()),
                });
            }
        }
        Ok(ids.into_iter().collect())
    }

    fn clean_staging(&self) -> Result<usize, CacheError> {
        self.cache.clean_staging()
    }

    fn sweep_orphans(&self, min_age: std::time::Duration) -> Result<u64, CacheError> {
        let objects = self.child("objects");
        let metas: Vec<object_store::ObjectMeta> = self
            .rt
            .block_on(self.store.list(Some(&objects)).try_collect())
            .map_err(|e| self.err("list", &objects, e))?;
        // Per entry: the upload its manifest commits, and every upload's objects.
        let mut committed: BTreeSet<String> = BTreeSet::new();
        let mut entries: BTreeSet<(String, String)> = BTreeSet::new();
        for m in &metas {
            let rel = rel_to(&objects, &m.location);
            let parts: Vec<&str> = rel.split('/').collect();
            if parts.len() == 4 && parts[3] == "manifest.json" {
                entries.insert((parts[0].to_owned(), parts[2].to_owned()));
            }
        }
        for (kind, key) in &entries {
            let id = ArtefactId {
                kind: kind.clone(),
                key: ArtefactKey(key.clone()),
            };
            if let Some(Ok(m)) = self.remote_manifest(&id)?
                && let Some(u) = m.upload
            {
                committed.insert(format!("{kind}/{key}/{u}"));
            }
        }
        let now = chrono_now();
        let mut freed = 0;
        for m in metas {
            let rel = rel_to(&objects, &m.location);
            let parts: Vec<&str> = rel.split('/').collect();
            if parts.len() < 5 || parts[3] != "uploads" {
                continue;
            }
            let upload = format!("{}/{}/{}", parts[0], parts[2], parts[4]);
            let age = now.saturating_sub(m.last_modified.timestamp().max(0) as u64);
            if committed.contains(&upload) || age < min_age.as_secs() {
                continue;
            }
            match self.rt.block_on(self.store.delete(&m.location)) {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => freed += m.size,
                Err(e) => return Err(self.err("delete", &m.location, e)),
            }
        }
        Ok(freed)
    }

    fn read_ref(&self, pipeline: &str, stage: &str, scene: Option<&str>) -> Option<RefRecord> {
        let path = self.child(&Self::ref_rel(pipeline, stage, scene));
        let remote = self.rt.block_on(async {
            let r = self.store.get(&path).await.ok()?;
            r.bytes().await.ok()
        });
        match remote {
            Some(b) => serde_json::from_slice(&b).ok(),
            None => self.cache.read_ref(pipeline, stage, scene),
        }
    }

    fn write_ref(
        &self,
        pipeline: &str,
        stage: &str,
        scene: Option<&str>,
        rec: &RefRecord,
    ) -> Result<(), CacheError> {
        self.cache.write_ref(pipeline, stage, scene, rec)?;
        let bytes = serde_json::to_vec_pretty(rec).map_err(|source| CacheError::Serialise {
            what: "ref",
            source,
        })?;
        let path = self.child(&Self::ref_rel(pipeline, stage, scene));
        self.rt
            .block_on(self.store.put(&path, PutPayload::from(bytes)))
            .map(|_| ())
            .map_err(|e| self.err("write", &path, e))
    }

    fn hash_memo_path(&self) -> PathBuf {
        self.cache.hash_memo_path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::key::KeyInputs;

    fn manifest(id: &ArtefactId) -> Manifest {
        Manifest::new(id, KeyInputs::bare(&id.kind))
    }

    fn publish(store: &RemoteStore, id: &ArtefactId, body: &[u8]) -> Entry {
        let st = store.begin(id).unwrap();
        std::fs::create_dir_all(st.out_dir().join("s/deep")).unwrap();
        std::fs::write(st.out_dir().join("s/deep/a.bin"), body).unwrap();
        store.publish(st, manifest(id)).unwrap()
    }

    #[test]
    fn urls_are_told_from_directories() {
        assert!(is_url("s3://bucket/prefix"));
        assert!(is_url("file:///tmp/x"));
        assert!(!is_url("/tmp/x"));
        assert!(!is_url(".affmap/store"));
        assert!(!is_url("://x"));
        let err = RemoteStore::open("ftp://host/x", "/tmp/unused").unwrap_err();
        assert!(err.to_string().contains("ftp://host/x"), "{err}");
    }

    #[test]
    fn file_url_store_round_trip_race_and_orphans() {
        let bucket = tempfile::tempdir().unwrap();
        let url = format!("file://{}/store", bucket.path().display());
        let caches: Vec<tempfile::TempDir> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
        let id = ArtefactId {
            kind: "k".into(),
            key: ArtefactKey("ef".repeat(32)),
        };
        let a = RemoteStore::open(&url, caches[0].path()).unwrap();
        let b = RemoteStore::open(&url, caches[1].path()).unwrap();
        assert!(matches!(
            a.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Miss
        ));
        let ea = publish(&a, &id, b"first");
        // A second writer of the same key loses and adopts the first one's bytes.
        let eb = publish(&b, &id, b"other");
        assert_eq!(
            std::fs::read(eb.slot_dir("s").join("deep/a.bin")).unwrap(),
            b"first"
        );
        assert_eq!(ea.manifest.files, eb.manifest.files);
        // A fresh cache reads it back, verified.
        let c = RemoteStore::open(&url, caches[2].path()).unwrap();
        let Lookup::Hit(e) = c.lookup(&id, Verify::Sizes).unwrap() else {
            panic!("miss")
        };
        assert_eq!(
            std::fs::read(e.slot_dir("s").join("deep/a.bin")).unwrap(),
            b"first"
        );
        assert_eq!(c.list().unwrap(), vec![id.clone()]);
        // Refs live in the shared store.
        let rec = RefRecord {
            kind: "k".into(),
            key: id.key.clone(),
            key_inputs: manifest(&id).key_inputs,
        };
        a.write_ref("p", "st", Some("scene 1"), &rec).unwrap();
        assert_eq!(c.read_ref("p", "st", Some("scene 1")).unwrap().key, id.key);

        // An upload nobody committed (a writer killed before its manifest): swept, and the
        // committed one kept.
        let orphan = bucket.path().join(format!(
            "store/objects/k/ef/{}/uploads/dead-1/out/s/x.bin",
            id.key.0
        ));
        std::fs::create_dir_all(orphan.parent().unwrap()).unwrap();
        std::fs::write(&orphan, b"half").unwrap();
        assert_eq!(
            c.sweep_orphans(std::time::Duration::from_secs(3600))
                .unwrap(),
            0
        );
        assert_eq!(c.sweep_orphans(std::time::Duration::ZERO).unwrap(), 4);
        assert!(!orphan.exists());
        let fresh = tempfile::tempdir().unwrap();
        let d = RemoteStore::open(&url, fresh.path()).unwrap();
        assert!(matches!(
            d.lookup(&id, Verify::Hashes).unwrap(),
            Lookup::Hit(_)
        ));

        // The local copy of an entry the bucket lost is uploaded again on lookup.
        assert!(d.remove(&id).unwrap() > 0);
        assert!(matches!(
            c.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Hit(_)
        ));
        let again = tempfile::tempdir().unwrap();
        let e = RemoteStore::open(&url, again.path()).unwrap();
        assert!(matches!(
            e.lookup(&id, Verify::Sizes).unwrap(),
            Lookup::Hit(_)
        ));
    }
}
