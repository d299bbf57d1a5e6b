//! The artefact cache: keys ([`key`]), the content-addressed store ([`store`]), content hashes
//! of source files ([`hash`]) and explanations of why a stage re-runs ([`dirty`]).
//!
//! # How a key is made
//! A stage run's [`key::ArtefactKey`] is the BLAKE3 hash of its [`key::KeyInputs`] serialised as
//! JSON with sorted keys: the cache-format version, the stage kind and its `VERSION`, the typed
//! params re-serialised canonically (defaults filled in), the scene id for per-scene runs, and
//! for every input slot either the upstream artefact's key, the per-scene keys it gathers, or —
//! for source data (scene files, label files, and the scene/label sets a generator stage
//! publishes) — a content hash. Nothing else goes in: not the instance name, absolute paths,
//! mtimes, thread counts or log settings. Keys therefore chain: a change anywhere re-keys
//! exactly what lies downstream of it, and content-hashed sources stop propagation when a
//! regenerated file comes out byte-identical.

pub mod dirty;
pub mod hash;
pub mod key;
pub mod remote;
pub mod store;

/// Why the store could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// A filesystem operation on the store failed.
    #[error("artefact store: {op} failed: {source}: {}", path.display())]
    Io {
        /// What was being done.
        op: &'static str,
        /// Where.
        path: std::path::PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Another process holds the store's run lock and `--no-wait` was given.
    #[error(
        "the artefact store is locked by another affmap run (pid {holder}); wait for it to \
         finish or rerun without --no-wait: {}", path.display()
    )]
    Locked {
        /// The lock file.
        path: std::path::PathBuf,
        /// Who holds it, as written in the lock file.
        holder: String,
    },
    /// The store path names a folder that is not affmap's store (no marker) and is not empty:
    /// nothing in it is touched.
    #[error(
        "{} is not an affmap artefact store ({why}); affmap removes files inside its store, \
         so it will not use a folder of yours as one: set [store] path (or --store) to a new \
         or empty folder",
        path.display()
    )]
    NotAStore {
        /// The store's root.
        path: std::path::PathBuf,
        /// Why not, for the message (what is in it).
        why: String,
    },
    /// A file of the store's is a symbolic link (affmap never follows links for its own
    /// files: one could point at a user's file, which would be written).
    #[error(
        "artefact store: {} is a symbolic link; affmap does not write through links in its \
         store (it could be pointing at a file of yours): remove the link and rerun",
        path.display()
    )]
    Link {
        /// The link.
        path: std::path::PathBuf,
    },
    /// The store URL is unusable.
    #[error("artefact store {url:?}: {why}")]
    Config {
        /// The URL given.
        url: String,
        /// What is wrong with it.
        why: String,
    },
    /// An object-store request failed (after the client's retries).
    #[error("artefact store: {op} {location} failed: {source}")]
    Remote {
        /// What was being done.
        op: &'static str,
        /// The object's URL.
        location: String,
        /// Why.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Writing JSON failed (a bug).
    #[error("artefact store: cannot serialise {what}: {source} (this is a bug in affmap-pipeline)")]
    Serialise {
        /// What was being serialised.
        what: &'static str,
        /// Why.
        #[source]
        source: serde_json::Error,
    },
}

impl CacheError {
    pub(crate) fn io(
        op: &'static str,
        path: impl Into<std::path::PathBuf>,
        e: std::io::Error,
    ) -> Self {
        Self::Io {
            op,
            path: path.into(),
            source: e,
        }
    }
}
