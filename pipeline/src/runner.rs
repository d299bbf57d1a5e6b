//! Schedules a pipeline's jobs, reuses cached artefacts, runs what is missing, and explains
//! what it did.
//!
//! A *job* is one stage run: one per scene for a per-scene stage, one for a dataset-wide stage.
//! The [`Engine`] walks the stages level by level (a level's stages depend only on earlier
//! levels); within a level the jobs run in parallel on a rayon pool of `-j` threads, which
//! the stages' own rayon work shares, as many at once as the run's memory budget gives
//! [`MIN_JOB_MEMORY`] each but at least [`JOBS_PER_THREAD`] per thread (each with an equal
//! share of the budget, [`StageCtx::memory_budget`], and able to claim more of what the jobs
//! running at that moment leave free, [`StageCtx::claim_memory`]). For each job it computes the key inputs, looks the key up
//! in the store, and on a miss stages, runs and publishes the artefact.
//!
//! The same walk, with execution switched off, serves `plan`, `status --why`, `config show`
//! and `gc`: keys are computed as far as the store allows (a stage whose scene list or labels
//! come from a generator that has not run yet cannot be keyed until it does).
//!
//! Failure is contained: a failing job is reported with its stage, scene and error; jobs that
//! need its output are skipped; everything else still runs and is cached.

use std::collections::{BTreeMap, BTreeSet};
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::cache::CacheError;
use crate::cache::dirty::{self, DirtyReason};
use crate::cache::hash::Hasher;
use crate::cache::key::{ArtefactKey, CACHE_FORMAT, ContentHash, KeyInput, KeyInputs};
use crate::cache::store::{ArtefactId, Entry, Lookup, Manifest, RefRecord, Store, Verify};
use crate::config::{InputRef, PipelineSpec, SceneSource, Source, StageSpec};
use crate::progress::{Bars, Progress};
use crate::stage::{Input, Mode, StageCtx};

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Threads per job (`-j`; jobs in flight at once each have a pool of this many); 0 means
    /// one per core.
    pub jobs: usize,
    /// Stage instances to re-run even when cached.
    pub force: BTreeSet<String>,
    /// Wait for another run's store lock instead of failing.
    pub wait_for_lock: bool,
    /// Hide progress bars.
    pub quiet: bool,
    /// How thoroughly cached entries are checked before reuse.
    pub verify: Verify,
    /// Run one task only (`run-task`): its jobs run, the artefacts they read are looked up
    /// (never built), the rest of their ancestry is only keyed.
    pub task: Option<TaskSelection>,
    /// Memory budget of the run in bytes (`--memory-mb`); `None`: the pipeline's
    /// `[resources] memory_mb`, else [`crate::config::default_memory_budget`]. Each job gets
    /// an equal share of it among the jobs running at once ([`StageCtx::memory_budget`]) and
    /// claims what its data take of what is free ([`StageCtx::claim_memory`]).
    pub memory_budget: Option<u64>,
    /// The ranks of an MPI launch (`run-task` under `mpirun` / `srun`): a stage that runs across
    /// ranks ([`crate::stage::Stage::ranks`]) runs on every rank with this transport, rank 0
    /// publishing; `None`: one process.
    pub comm: Option<std::sync::Arc<dyn crate::ranks::Comm>>,
}

/// One task of a task plan: a stage, and for a per-scene stage one batch of its scenes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskSelection {
    /// The stage instance.
    pub stage: String,
    /// The batch (per-scene stages): scene i of the sorted scene list is in batch
    /// i mod `batches`.
    pub batch: Option<usize>,
    /// How many batches a per-scene stage is cut into.
    pub batches: usize,
    /// Only look the task's own jobs up (used first, so that a task whose outputs exist
    /// exits without fetching its inputs).
    pub probe: bool,
}

/// Which batch scene number `index` (in sorted order) falls in.
pub fn batch_of(index: usize, batches: usize) -> usize {
    index % batches.max(1)
}

/// What a job is to a walk restricted to one task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    /// Compute its key only (an ancestor nobody reads directly).
    Keys,
    /// Look it up; it must be in the store (an input of the task, or a dataset source).
    Need,
    /// Only check that it is in the store (a task's own outputs, before running it).
    Peek,
    /// Run it (unless cached).
    Run,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            jobs: 0,
            force: BTreeSet::new(),
            wait_for_lock: true,
            quiet: false,
            verify: Verify::Sizes,
            task: None,
            memory_budget: None,
            comm: None,
        }
    }
}

/// What happened to (or would happen to) one job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    /// The artefact was in the store.
    Hit,
    /// The stage ran and its artefact was published.
    Ran,
    /// Inspect mode: the artefact is missing and the stage would run.
    Stale,
    /// The stage failed.
    Failed,
    /// Not run: an input it needs failed or was skipped.
    Skipped,
    /// Inspect mode: the key cannot be computed until an upstream generator has run.
    Pending,
    /// Task mode: an ancestor whose key was computed; the store was not consulted.
    Keyed,
    /// Task mode: an artefact the task reads is not in the store.
    Missing,
}

/// One job's record.
#[derive(Debug, Clone, Serialize)]
pub struct JobReport {
    /// The scene, for per-scene stages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// The artefact key, when computable.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<ArtefactKey>,
    /// What happened.
    pub cache: JobStatus,
    /// Seconds spent running it now (0 for hits).
    pub duration_secs: f64,
    /// Output slot → directory, for available artefacts.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub outputs: BTreeMap<String, PathBuf>,
    /// Why it ran / would run (or why it was skipped / is pending).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub reasons: Vec<String>,
    /// The error, for failed jobs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// For failed jobs: whether the failure is permanent (bad input data, a bug) rather than
    /// transient (I/O), i.e. whether a retry is pointless.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub permanent: bool,
    /// Warnings the stage recorded.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    #[serde(skip)]
    key_inputs: Option<KeyInputs>,
    #[serde(skip)]
    entry: Option<Entry>,
}

impl JobReport {
    fn new(scene: Option<String>, cache: JobStatus) -> Self {
        Self {
            scene,
            key: None,
            cache,
            duration_secs: 0.0,
            outputs: BTreeMap::new(),
            reasons: vec![],
            error: None,
            permanent: false,
            warnings: vec![],
            key_inputs: None,
            entry: None,
        }
    }
    /// The published entry, when available.
    pub fn entry(&self) -> Option<&Entry> {
        self.entry.as_ref()
    }
}

/// One stage's record.
#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    /// Instance name.
    pub name: String,
    /// Kind.
    pub kind: String,
    /// Mode.
    pub mode: Mode,
    /// Direct upstream stages.
    pub deps: Vec<String>,
    /// Its jobs, by scene (or the one dataset-wide job).
    pub jobs: Vec<JobReport>,
}

/// The record of a walk: a run, or an inspection.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// Pipeline name.
    pub pipeline: String,
    /// Pipeline file.
    pub file: PathBuf,
    /// Store location.
    pub store: String,
    /// Whether every job succeeded (hit or ran; in inspect mode: nothing failed).
    pub ok: bool,
    /// Job counts by status.
    pub counts: BTreeMap<String, usize>,
    /// Wall time, seconds.
    pub duration_secs: f64,
    /// Per stage, in order.
    pub stages: Vec<StageReport>,
    /// With `--verify`: the source files read again (bypassing the (path, size, mtime) memo)
    /// and those whose bytes had changed although their size and mtime had not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub inputs_verified: Option<crate::cache::hash::Rehashed>,
}

impl RunReport {
    /// A stage's record.
    pub fn stage(&self, name: &str) -> Option<&StageReport> {
        self.stages.iter().find(|s| s.name == name)
    }
}

/// Resolved inputs of one job, by slot.
type JobInputs = BTreeMap<&'static str, Input>;
/// A job ready to look up or run.
type ReadyJob<'s> = (&'s StageSpec, Option<String>, KeyInputs, JobInputs, Role);

/// A resolved scene: where its source is and its content hash.
#[derive(Debug, Clone)]
struct Scene {
    path: PathBuf,
    hash: String,
    /// Whether its source is labelled ([`crate::config::SceneSource::labelled`]).
    labelled: bool,
}

/// Whether `s`'s input `slot` gathers the labelled scenes only ([`crate::stage::Slot::labelled`]).
fn labelled_only(s: &StageSpec, slot: &str) -> bool {
    s.stage
        .inputs()
        .iter()
        .any(|d| d.name == slot && d.labelled)
}

/// Errors that stop a walk before or between jobs (not a job's own failure).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The store failed.
    #[error(transparent)]
    Cache(#[from] CacheError),
    /// The dataset's source files are missing or unusable.
    #[error("{0}")]
    Dataset(String),
    /// `--force` named an unknown stage.
    #[error("--force {name:?}: no such stage{hint} (stages: {stages})")]
    UnknownStage {
        /// The name given.
        name: String,
        /// A hint.
        hint: crate::hint::DidYouMean,
        /// The stages there are.
        stages: String,
    },
    /// The thread pool could not be built.
    #[error("cannot start {0} worker threads")]
    Threads(usize),
}

/// Runs or inspects one pipeline against one store.
pub struct Engine<'a> {
    spec: &'a PipelineSpec,
    store: &'a dyn Store,
    hasher: Hasher,
    /// Whether a failed ref write was reported already (a read-only store: once is enough).
    ref_warned: std::sync::atomic::AtomicBool,
    /// The run's memory budget, bytes (set by `run`).
    memory_budget: std::sync::atomic::AtomicU64,
    /// The budget as the run's jobs claim it (set by `run`).
    memory_pool: std::sync::Mutex<Option<std::sync::Arc<crate::stage::MemoryPool>>>,
    /// The ranks of the run (set by `run`, [`RunOptions::comm`]).
    comm: std::sync::Mutex<Option<std::sync::Arc<dyn crate::ranks::Comm>>>,
}

enum Mode2 {
    Inspect,
    Execute {
        force: BTreeSet<String>,
        verify: Verify,
    },
}

/// Per-stage state during the walk.
#[derive(Default)]
struct Walk {
    stages: BTreeMap<String, BTreeMap<Option<String>, JobReport>>,
    /// Why a per-scene stage has no jobs yet (scene list unknown).
    unresolved: BTreeMap<String, String>,
    scenes: Option<BTreeMap<String, Scene>>,
    scenes_why: Option<String>,
    labels: Option<(KeyInput, Input)>,
    labels_why: Option<String>,
}

impl<'a> Engine<'a> {
    /// An engine for `spec` on `store`.
    pub fn new(spec: &'a PipelineSpec, store: &'a dyn Store) -> Self {
        Self {
            spec,
            store,
            hasher: Hasher::with_memo(store.hash_memo_path()),
            ref_warned: std::sync::atomic::AtomicBool::new(false),
            memory_budget: std::sync::atomic::AtomicU64::new(u64::MAX),
            memory_pool: std::sync::Mutex::new(None),
            comm: std::sync::Mutex::new(None),
        }
    }

    /// Compute every key the store allows and check each against the store; runs nothing.
    ///
    /// # Errors
    /// If the dataset's source files cannot be found or the store fails.
    pub fn inspect(&self) -> Result<RunReport, RunError> {
        let t0 = Instant::now();
        let bars = Bars::new(true);
        let walk = self.walk(&Mode2::Inspect, &bars, None, None)?;
        // Only into a store: `status --store DIR` on a folder that is not one writes nothing.
        let memo = self.store.hash_memo_path();
        if memo
            .parent()
            .is_some_and(|d| d.join(crate::cache::store::MARKER).is_file())
        {
            let _ = self.hasher.save();
        }
        Ok(self.report(walk, t0))
    }

    /// Run the pipeline: lock the store, reuse what is cached, run the rest.
    ///
    /// # Errors
    /// If the store is locked (and not waiting), the dataset's files are missing, or the store
    /// fails. A failing stage is not an error here: it is recorded in the report.
    pub fn run(&self, opts: &RunOptions) -> Result<RunReport, RunError> {
        self.run_then(opts, |_| ()).map(|(r, ())| r)
    }

    /// As [`Engine::run`], then `after` with the report while the store lock is still held
    /// (exports are published there, so a concurrent run never sees them half-replaced).
    ///
    /// # Errors
    /// As [`Engine::run`].
    pub fn run_then<R>(
        &self,
        opts: &RunOptions,
        after: impl FnOnce(&RunReport) -> R,
    ) -> Result<(RunReport, R), RunError> {
        let t0 = Instant::now();
        for f in &opts.force {
            if self.spec.stage(f).is_none() {
                return Err(RunError::UnknownStage {
                    name: f.clone(),
                    hint: crate::hint::DidYouMean::new(f, self.spec.stage_names()),
                    stages: self.spec.stage_names().collect::<Vec<_>>().join(", "),
                });
            }
        }
        let on_wait = |holder: &str| {
            tracing::warn!(
                "waiting for the artefact store lock held by pid {holder}: {}",
                self.store.location()
            );
        };
        // Tasks on one machine share the lock (and leave staging alone: another task may be
        // building there); a whole run holds it alone.
        let _lock = if opts.task.is_some() {
            self.store.lock_shared(opts.wait_for_lock, &on_wait)?
        } else {
            let lock = self.store.lock(opts.wait_for_lock, &on_wait)?;
            let cleaned = self.store.clean_staging()?;
            if cleaned > 0 {
                tracing::info!("removed {cleaned} unfinished entries left by an interrupted run");
            }
            lock
        };
        if let Some(t) = &opts.task
            && self.spec.stage(&t.stage).is_none()
        {
            return Err(RunError::UnknownStage {
                name: t.stage.clone(),
                hint: crate::hint::DidYouMean::new(&t.stage, self.spec.stage_names()),
                stages: self.spec.stage_names().collect::<Vec<_>>().join(", "),
            });
        }
        let threads = if opts.jobs == 0 {
            std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
        } else {
            opts.jobs
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("affmap-worker-{i}"))
            .build()
            .map_err(|_| RunError::Threads(threads))?;
        let budget = opts
            .memory_budget
            .or(self.spec.memory_budget)
            .unwrap_or_else(crate::config::default_memory_budget);
        self.memory_budget
            .store(budget, std::sync::atomic::Ordering::Relaxed);
        *self
            .memory_pool
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) =
            Some(crate::stage::MemoryPool::new(budget));
        *self
            .comm
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = opts.comm.clone();
        let bars = Bars::new(opts.quiet);
        bars.activate();
        // Forcing a stage cut into parts forces its parts too.
        let mut force = opts.force.clone();
        for f in &opts.force {
            if let Some(s) = self.spec.stage(f) {
                force.extend(s.parts.iter().cloned());
            }
        }
        let mode = Mode2::Execute {
            force,
            verify: opts.verify,
        };
        let verify_inputs = opts.verify == Verify::Hashes;
        self.hasher.set_rehash(verify_inputs);
        let walk = self.walk(&mode, &bars, Some(&pool), opts.task.as_ref())?;
        drop(bars);
        let inputs_verified = verify_inputs.then(|| self.hasher.rehashed());
        if let Some(found) = &inputs_verified {
            if found.changed.is_empty() {
                tracing::info!(
                    "--verify: read {} source file(s) again; each matched the hash remembered for it",
                    found.files
                );
            } else {
                tracing::warn!(
                    "--verify: read {} source file(s) again; {} had changed although size and \
                     mtime had not (the jobs reading them were keyed anew): {}",
                    found.files,
                    found.changed.len(),
                    found.changed.join(", ")
                );
            }
        }
        if let Err(e) = self.hasher.save() {
            // Only an accelerator: a read-only store still runs.
            tracing::debug!("hash memo not saved: {e}");
        }
        let mut report = self.report(walk, t0);
        report.inputs_verified = inputs_verified;
        let r = after(&report);
        Ok((report, r))
    }

    fn report(&self, walk: Walk, t0: Instant) -> RunReport {
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        let mut stages = Vec::new();
        let mut walk = walk;
        for s in &self.spec.stages {
            let mut jobs: Vec<JobReport> = walk
                .stages
                .remove(&s.name)
                .unwrap_or_default()
                .into_values()
                .collect();
            if jobs.is_empty()
                && let Some(why) = walk.unresolved.get(&s.name)
            {
                let mut j = JobReport::new(None, JobStatus::Pending);
                j.reasons.push(why.clone());
                jobs.push(j);
            }
            for j in &jobs {
                let name = serde_json::to_value(&j.cache)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_owned))
                    .unwrap_or_default();
                *counts.entry(name).or_default() += 1;
            }
            stages.push(StageReport {
                name: s.name.clone(),
                kind: s.kind.to_owned(),
                mode: s.mode,
                deps: s.deps.clone(),
                jobs,
            });
        }
        let ok = !counts.contains_key("failed")
            && !counts.contains_key("skipped")
            && !counts.contains_key("missing");
        RunReport {
            pipeline: self.spec.name.clone(),
            file: self.spec.file.clone(),
            store: self.store.location(),
            ok,
            counts,
            duration_secs: t0.elapsed().as_secs_f64(),
            stages,
            inputs_verified: None,
        }
    }

    fn resolve_files(
        &self,
        which: &str,
        patterns: &[String],
        is_glob: bool,
    ) -> Result<Vec<(String, PathBuf)>, RunError> {
        let mut out = Vec::new();
        for pat in patterns {
            let full = self.spec.base_dir.join(pat);
            let full_s = full.to_string_lossy().into_owned();
            let mut matched: Vec<PathBuf> = if is_glob {
                glob::glob(&full_s)
                    .map_err(|e| {
                        RunError::Dataset(format!("dataset.{which}: invalid glob {pat:?}: {e}"))
                    })?
                    .filter_map(Result::ok)
                    .filter(|p| p.is_file())
                    .collect()
            } else if full.is_file() {
                vec![full.clone()]
            } else if full.is_dir() {
                return Err(RunError::Dataset(format!(
                    "{}: dataset.{which}: {pat:?} is a folder, not a file ({}); name its files, \
                     or take them all with {which}.glob = \"{}/*\"",
                    self.spec.file.display(),
                    full.display(),
                    pat.trim_end_matches('/')
                )));
            } else {
                return Err(RunError::Dataset(format!(
                    "{}: dataset.{which}: file {pat:?} does not exist (paths are relative to the \
                     pipeline file's directory): {}",
                    self.spec.file.display(),
                    full.display()
                )));
            };
            if matched.is_empty() {
                return Err(RunError::Dataset(format!(
                    "{}: dataset.{which}.glob: {pat:?} matches no files (patterns are relative to \
                     the pipeline file's directory: {})",
                    self.spec.file.display(),
                    shown_dir(&self.spec.base_dir)
                )));
            }
            matched.sort();
            for m in matched {
                out.push((
                    slash_path(m.strip_prefix(&self.spec.base_dir).unwrap_or(&m)),
                    m,
                ));
            }
        }
        Ok(out)
    }

    /// Scenes from a list of files or the entries of a scene-set directory, added to `scenes`
    /// under `src`'s ids.
    fn scenes_from(
        &self,
        scenes: &mut BTreeMap<String, Scene>,
        src: &SceneSource,
        items: Vec<(String, PathBuf)>,
        origin: &str,
    ) -> Result<(), RunError> {
        let before = scenes.len();
        for (_, path) in items {
            let id = src.scene_id(&scene_id(&path));
            let hash = self.hasher.hash_path(&path)?;
            if let Some(prev) = scenes.get(&id) {
                return Err(RunError::Dataset(format!(
                    "{origin}: two scenes have the id {id:?}: {} and {} (scene ids are file names \
                     without their extension{})",
                    prev.path.display(),
                    path.display(),
                    if src.name.is_some() {
                        ", after the source's name"
                    } else {
                        ""
                    }
                )));
            }
            scenes.insert(
                id,
                Scene {
                    path,
                    hash,
                    labelled: src.labelled(),
                },
            );
        }
        if scenes.len() == before {
            return Err(RunError::Dataset(match &src.name {
                None => format!("{origin}: the dataset has no scenes"),
                Some(n) => format!("{origin}: scene source {n:?} has no scenes"),
            }));
        }
        Ok(())
    }

    fn resolve_sources(&self, walk: &mut Walk) -> Result<(), RunError> {
        if walk.scenes.is_none() && walk.scenes_why.is_none() {
            let mut scenes = BTreeMap::new();
            let mut why = None;
            let mut later = false;
            for src in &self.spec.sources {
                let origin = match &src.name {
                    None => self.spec.file.display().to_string(),
                    Some(n) => format!("{} (dataset.scenes.{n})", self.spec.file.display()),
                };
                match &src.scenes {
                    Source::Files { patterns, is_glob } => {
                        let what = match &src.name {
                            None => "scenes".to_owned(),
                            Some(n) => format!("scenes.{n}"),
                        };
                        let files = self.resolve_files(&what, patterns, *is_glob)?;
                        self.scenes_from(&mut scenes, src, files, &origin)?;
                    }
                    Source::Stage { stage, slot } => {
                        if let Some(dir) = stage_output(walk, stage, slot) {
                            let rd = std::fs::read_dir(&dir)
                                .map_err(|e| CacheError::io("list directory", &dir, e))?;
                            let mut items = Vec::new();
                            for e in rd {
                                let e = e.map_err(|e| CacheError::io("list directory", &dir, e))?;
                                items.push((String::new(), e.path()));
                            }
                            items.sort();
                            self.scenes_from(&mut scenes, src, items, &format!("{stage}.{slot}"))?;
                        } else if walk.stages.contains_key(stage) {
                            why.get_or_insert(format!(
                                "the scene list comes from stage {stage:?}, which has not been \
                                 built"
                            ));
                        } else {
                            // Not walked yet: the list is decided on a later call.
                            later = true;
                        }
                    }
                }
            }
            match why {
                Some(w) => walk.scenes_why = Some(w),
                None if !later => walk.scenes = Some(scenes),
                None => {}
            }
        }
        if walk.labels.is_none() && walk.labels_why.is_none() {
            // Key entries ("<source>:<name>", or "<name>" for the unnamed source: each label
            // file's name and content, see `label_entries`) and inputs.
            let mut hashes: BTreeMap<String, ContentHash> = BTreeMap::new();
            let mut named: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
            let mut single: Option<Input> = None;
            let mut why = None;
            let mut later = false;
            for src in &self.spec.sources {
                let prefix = src
                    .name
                    .as_ref()
                    .map(|n| format!("{n}:"))
                    .unwrap_or_default();
                match &src.labels {
                    None => {}
                    Some(Source::Files { patterns, is_glob }) => {
                        let what = match &src.name {
                            None => "labels".to_owned(),
                            Some(n) => format!("scenes.{n}.labels"),
                        };
                        let files = self.resolve_files(&what, patterns, *is_glob)?;
                        for (name, h) in self.label_entries(&files)? {
                            hashes.insert(format!("{prefix}{name}"), h);
                        }
                        let paths: Vec<PathBuf> = files.into_iter().map(|(_, p)| p).collect();
                        match &src.name {
                            Some(n) => {
                                named.insert(n.clone(), paths);
                            }
                            None => single = Some(Input::Files(paths)),
                        }
                    }
                    Some(Source::Stage { stage, slot }) => {
                        if let Some(dir) = stage_output(walk, stage, slot) {
                            let files = files_in(&dir)?;
                            for (name, h) in self.label_entries(&files)? {
                                hashes.insert(format!("{prefix}{name}"), h);
                            }
                            match &src.name {
                                Some(n) => {
                                    named.insert(n.clone(), vec![dir]);
                                }
                                None => {
                                    single = Some(Input::Path(dir));
                                }
                            }
                        } else if walk.stages.contains_key(stage) {
                            why.get_or_insert(format!(
                                "the labels come from stage {stage:?}, which has not been built"
                            ));
                        } else {
                            later = true;
                        }
                    }
                }
            }
            if let Some(w) = why {
                walk.labels_why = Some(w);
            } else if !later {
                walk.labels = match single {
                    Some(i) => Some((KeyInput::Sources(hashes), i)),
                    None if !named.is_empty() => {
                        Some((KeyInput::Sources(hashes), Input::SourceLabels(named)))
                    }
                    None => None,
                };
            }
        }
        Ok(())
    }

    /// How a source's label files enter the keys of the stages that read them: each file's
    /// name (its path inside a stage's slot) and content, so the key follows what the labels
    /// are, not where they are kept — a generator's labels and a byte-identical copy of its
    /// files are one key, and editing one file names it. `files` are (path as the pipeline
    /// names it, path on disk) in the order the stages read them (sorted paths); when their
    /// names alone would not say that order (two files of one name, or names that sort
    /// otherwise than their paths), the paths as named are used instead.
    fn label_entries(
        &self,
        files: &[(String, PathBuf)],
    ) -> Result<Vec<(String, ContentHash)>, RunError> {
        let mut files = files.to_vec();
        files.sort_by(|a, b| a.1.cmp(&b.1));
        let names: Vec<String> = files
            .iter()
            .map(|(rel, _)| rel.rsplit('/').next().unwrap_or(rel).to_owned())
            .collect();
        let in_order = names.windows(2).all(|w| w[0] < w[1]);
        let mut out = Vec::with_capacity(files.len());
        for ((rel, p), name) in files.iter().zip(names) {
            let key = if in_order { name } else { rel.clone() };
            out.push((key, self.hasher.hash_path(p)?));
        }
        Ok(out)
    }

    /// The key (and, once published, the slot directory) of an upstream job.
    fn upstream_job(
        &self,
        walk: &Walk,
        up: &str,
        up_slot: &str,
        sc: Option<&str>,
    ) -> Result<(ArtefactKey, Option<PathBuf>), (JobStatus, String)> {
        let j = walk
            .stages
            .get(up)
            .and_then(|m| m.get(&sc.map(str::to_owned)));
        let Some(j) = j else {
            let why = walk
                .unresolved
                .get(up)
                .cloned()
                .unwrap_or_else(|| format!("stage {up:?} has no job for this scene"));
            return Err((JobStatus::Pending, why));
        };
        match (&j.key, j.cache.clone()) {
            (_, JobStatus::Failed | JobStatus::Skipped) => Err((
                JobStatus::Skipped,
                match sc {
                    Some(id) => format!("upstream stage {up:?} failed for scene {id:?}"),
                    None => format!("upstream stage {up:?} failed"),
                },
            )),
            (Some(k), _) => Ok((k.clone(), j.entry.as_ref().map(|e| e.slot_dir(up_slot)))),
            (None, _) => Err((
                JobStatus::Pending,
                format!("the key of stage {up:?} is not known yet"),
            )),
        }
    }

    /// Key inputs and resolved inputs for one job, or why they cannot be had yet.
    fn job_inputs(
        &self,
        walk: &Walk,
        s: &StageSpec,
        scene: Option<&str>,
        need_paths: bool,
    ) -> Result<(KeyInputs, JobInputs), (JobStatus, String)> {
        let mut key_in: BTreeMap<String, KeyInput> = BTreeMap::new();
        let mut inputs: BTreeMap<&'static str, Input> = BTreeMap::new();
        for (slot, r) in &s.inputs {
            let labelled = labelled_only(s, slot);
            let keep = |sc: &Scene| !labelled || sc.labelled;
            match r {
                InputRef::Scenes => {
                    let Some(scenes) = &walk.scenes else {
                        return Err((
                            JobStatus::Pending,
                            walk.scenes_why.clone().unwrap_or_default(),
                        ));
                    };
                    match scene {
                        Some(id) => {
                            let sc = scenes
                                .get(id)
                                .ok_or((JobStatus::Skipped, format!("scene {id:?} vanished")))?;
                            key_in.insert((*slot).into(), KeyInput::Source(sc.hash.clone()));
                            inputs.insert(slot, Input::Path(sc.path.clone()));
                        }
                        None => {
                            key_in.insert(
                                (*slot).into(),
                                KeyInput::Scenes(
                                    scenes
                                        .iter()
                                        .filter(|(_, v)| keep(v))
                                        .map(|(k, v)| (k.clone(), v.hash.clone()))
                                        .collect(),
                                ),
                            );
                            inputs.insert(
                                slot,
                                Input::PerScene(
                                    scenes
                                        .iter()
                                        .filter(|(_, v)| keep(v))
                                        .map(|(k, v)| (k.clone(), v.path.clone()))
                                        .collect(),
                                ),
                            );
                        }
                    }
                }
                InputRef::Bundle(dir) | InputRef::Dir(dir) => {
                    let bundle = matches!(r, InputRef::Bundle(_));
                    if !dir.is_dir() {
                        return Err((
                            JobStatus::Failed,
                            if bundle {
                                format!(
                                    "input {slot:?}: the bundle directory {} does not exist \
                                     (export one from the training pipeline: a bundle stage \
                                     with export = {{ bundle = \"…\" }})",
                                    dir.display()
                                )
                            } else {
                                format!(
                                    "input {slot:?}: the directory {} does not exist",
                                    dir.display()
                                )
                            },
                        ));
                    }
                    // A bundle's provenance.json is rewritten by every export with that run's
                    // timings; it does not decide what a stage reads.
                    let skip = bundle.then_some(crate::export_dir::MARKER);
                    let h = self
                        .hasher
                        .hash_tree_without(dir, skip)
                        .map_err(|e| (JobStatus::Failed, format!("input {slot:?}: {e}")))?;
                    key_in.insert((*slot).into(), KeyInput::Source(h));
                    inputs.insert(slot, Input::Path(dir.clone()));
                }
                InputRef::Labels => {
                    let Some((k, i)) = &walk.labels else {
                        return Err((
                            JobStatus::Pending,
                            walk.labels_why.clone().unwrap_or_default(),
                        ));
                    };
                    key_in.insert((*slot).into(), k.clone());
                    inputs.insert(slot, i.clone());
                }
                InputRef::Many(list) => {
                    let mut keys = Vec::new();
                    let mut paths = Vec::new();
                    for r in list {
                        let InputRef::Stage {
                            stage: up,
                            slot: up_slot,
                        } = r
                        else {
                            continue;
                        };
                        let name = format!("{up}.{up_slot}");
                        let (k, p) = self.upstream_job(walk, up, up_slot, None)?;
                        keys.push((name.clone(), k.0));
                        if let Some(p) = p {
                            paths.push((name, p));
                        }
                    }
                    let complete = paths.len() == keys.len();
                    key_in.insert((*slot).into(), KeyInput::List(keys));
                    if complete {
                        inputs.insert(slot, Input::Many(paths));
                    }
                }
                InputRef::Stage {
                    stage: up,
                    slot: up_slot,
                } => {
                    let up_per_scene = self
                        .spec
                        .stage(up)
                        .is_some_and(|u| u.mode == Mode::PerScene);
                    let get = |sc: Option<&str>| self.upstream_job(walk, up, up_slot, sc);
                    if up_per_scene {
                        match scene {
                            Some(id) => {
                                let (k, p) = get(Some(id))?;
                                key_in.insert((*slot).into(), KeyInput::Artefact(k));
                                if let Some(p) = p {
                                    inputs.insert(slot, Input::Path(p));
                                }
                            }
                            None => {
                                let Some(scenes) = &walk.scenes else {
                                    return Err((
                                        JobStatus::Pending,
                                        walk.scenes_why.clone().unwrap_or_default(),
                                    ));
                                };
                                let mut keys = BTreeMap::new();
                                let mut paths = BTreeMap::new();
                                let mut failed = Vec::new();
                                let ids: Vec<&String> = scenes
                                    .iter()
                                    .filter(|(_, v)| keep(v))
                                    .map(|(k, _)| k)
                                    .collect();
                                for id in ids.iter().copied() {
                                    match get(Some(id)) {
                                        Ok((k, p)) => {
                                            keys.insert(id.clone(), k.0);
                                            if let Some(p) = p {
                                                paths.insert(id.clone(), p);
                                            }
                                        }
                                        Err((JobStatus::Skipped, _)) => failed.push(id.clone()),
                                        Err(e) => return Err(e),
                                    }
                                }
                                if !failed.is_empty() {
                                    return Err((
                                        JobStatus::Skipped,
                                        format!(
                                            "upstream stage {up:?} failed for scenes {}",
                                            failed.join(", ")
                                        ),
                                    ));
                                }
                                key_in.insert((*slot).into(), KeyInput::Scenes(keys));
                                if paths.len() == ids.len() {
                                    inputs.insert(slot, Input::PerScene(paths));
                                }
                            }
                        }
                    } else {
                        let (k, p) = get(None)?;
                        key_in.insert((*slot).into(), KeyInput::Artefact(k));
                        if let Some(p) = p {
                            inputs.insert(slot, Input::Path(p));
                        }
                    }
                }
            }
        }
        if need_paths && inputs.len() != s.inputs.len() {
            return Err((
                JobStatus::Skipped,
                "an input artefact is not available".into(),
            ));
        }
        let ki = KeyInputs {
            cache_format: CACHE_FORMAT,
            kind: s.kind.to_owned(),
            stage_version: s.version,
            params: s.params.clone(),
            scene: scene.map(str::to_owned),
            inputs: key_in,
            embedded: s.stage.embedded().map(crate::cache::key::canonical_json),
        };
        Ok((ki, inputs))
    }

    fn reasons(
        &self,
        s: &StageSpec,
        scene: Option<&str>,
        ki: &KeyInputs,
        key: &ArtefactKey,
    ) -> Vec<String> {
        match self.store.read_ref(&self.spec.name, &s.name, scene) {
            None => vec![DirtyReason::NeverRun.to_string()],
            Some(r) if &r.key == key => vec![DirtyReason::Missing.to_string()],
            Some(r) => {
                let d = dirty::diff(&r.key_inputs, ki);
                if d.is_empty() {
                    vec!["key changed".into()]
                } else {
                    d.iter().map(ToString::to_string).collect()
                }
            }
        }
    }

    /// For a task: every stage it needs walked, and the stages it reads directly (the
    /// dataset's source stages are always read: see [`Engine::role`]).
    fn task_scope(&self, t: &TaskSelection) -> (BTreeSet<String>, BTreeSet<String>) {
        let mut closure = BTreeSet::new();
        let mut todo = vec![t.stage.clone()];
        while let Some(n) = todo.pop() {
            if closure.insert(n.clone())
                && let Some(s) = self.spec.stage(&n)
            {
                todo.extend(s.deps.iter().cloned());
            }
        }
        let direct: BTreeSet<String> = self
            .spec
            .stage(&t.stage)
            .map(|s| s.deps.iter().cloned().collect())
            .unwrap_or_default();
        (closure, direct)
    }

    /// Whether the dataset's scenes or labels are this stage's artefact.
    fn is_source(&self, s: &StageSpec) -> bool {
        self.spec.source_stages().any(|st| st == s.name)
    }

    fn role(
        &self,
        t: &TaskSelection,
        direct: &BTreeSet<String>,
        s: &StageSpec,
        scene_index: Option<usize>,
    ) -> Role {
        let target = self.spec.stage(&t.stage);
        let target_per_scene = target.is_some_and(|x| x.mode == Mode::PerScene);
        let in_batch = |i: Option<usize>| match (i, t.batch) {
            (Some(i), Some(b)) => batch_of(i, t.batches) == b,
            _ => true,
        };
        if s.name == t.stage {
            return match (t.probe, s.export.is_empty()) {
                (false, _) => Role::Run,
                // Exports are copied from the local cache: fetch.
                (true, false) => Role::Need,
                (true, true) => Role::Peek,
            };
        }
        if self.is_source(s) {
            return Role::Need;
        }
        if t.probe || !direct.contains(&s.name) {
            return Role::Keys;
        }
        if s.mode == Mode::PerScene && target_per_scene && !in_batch(scene_index) {
            return Role::Keys;
        }
        Role::Need
    }

    fn walk(
        &self,
        mode: &Mode2,
        bars: &Bars,
        pool: Option<&rayon::ThreadPool>,
        task: Option<&TaskSelection>,
    ) -> Result<Walk, RunError> {
        let mut walk = Walk::default();
        let scope = task.map(|t| self.task_scope(t));
        let max_level = self.spec.stages.iter().map(|s| s.level).max().unwrap_or(0);
        for level in 0..=max_level {
            self.resolve_sources(&mut walk)?;
            // Collect this level's jobs.
            let mut ready: Vec<ReadyJob<'a>> = Vec::new();
            for s in self.spec.stages.iter().filter(|s| s.level == level) {
                if let Some((closure, _)) = &scope
                    && !closure.contains(&s.name)
                {
                    continue;
                }
                walk.stages.entry(s.name.clone()).or_default();
                let scenes: Vec<Option<String>> = match s.mode {
                    Mode::DatasetWide => vec![None],
                    Mode::PerScene => match &walk.scenes {
                        Some(sc) => sc.keys().cloned().map(Some).collect(),
                        None => {
                            walk.unresolved.insert(
                                s.name.clone(),
                                walk.scenes_why.clone().unwrap_or_default(),
                            );
                            continue;
                        }
                    },
                };
                let index: BTreeMap<&str, usize> = walk
                    .scenes
                    .as_ref()
                    .map(|sc| {
                        sc.keys()
                            .enumerate()
                            .map(|(i, k)| (k.as_str(), i))
                            .collect()
                    })
                    .unwrap_or_default();
                for scene in scenes {
                    let role = match (task, &scope) {
                        (Some(t), Some((_, direct))) => self.role(
                            t,
                            direct,
                            s,
                            scene.as_deref().and_then(|id| index.get(id).copied()),
                        ),
                        _ => Role::Run,
                    };
                    if role == Role::Run
                        && let Some(t) = task
                        && let (Some(b), Some(id)) = (t.batch, scene.as_deref())
                        && index.get(id).is_some_and(|&i| batch_of(i, t.batches) != b)
                    {
                        continue;
                    }
                    let need_paths = matches!(mode, Mode2::Execute { .. }) && role == Role::Run;
                    match self.job_inputs(&walk, s, scene.as_deref(), need_paths) {
                        Ok((ki, inputs)) => ready.push((s, scene, ki, inputs, role)),
                        Err((status, why)) => {
                            // Pending in execute mode means an upstream job did not produce.
                            let status = if need_paths && status == JobStatus::Pending {
                                JobStatus::Skipped
                            } else {
                                status
                            };
                            let mut j = JobReport::new(scene.clone(), status);
                            j.reasons.push(why);
                            walk.stages
                                .entry(s.name.clone())
                                .or_default()
                                .insert(scene, j);
                        }
                    }
                }
            }
            let results: Vec<(String, Option<String>, JobReport)> = match mode {
                Mode2::Inspect => ready
                    .into_iter()
                    .map(|(s, scene, ki, _, _)| {
                        // Scene lists and labels are read from their artefacts; the rest is
                        // only checked for.
                        let fetch = self.is_source(s);
                        let j = self.inspect_job(s, scene.as_deref(), ki, Verify::Sizes, fetch)?;
                        Ok((s.name.clone(), scene, j))
                    })
                    .collect::<Result<_, RunError>>()?,
                Mode2::Execute { force, verify } => {
                    let mut per_stage: BTreeMap<&str, (u64, indicatif::ProgressBar)> =
                        BTreeMap::new();
                    for (s, _, _, _, role) in &ready {
                        if *role != Role::Run {
                            continue;
                        }
                        per_stage
                            .entry(s.name.as_str())
                            .or_insert_with(|| (0, indicatif::ProgressBar::hidden()))
                            .0 += 1;
                    }
                    for (name, (n, bar)) in &mut per_stage {
                        *bar = bars.stage(name, *n);
                    }
                    // 1. Look every job's own artefact up (no stage code runs: safe to do
                    //    in parallel without re-entering the walk).
                    let first =
                        |(s, scene, ki, inputs, role): ReadyJob<'a>| -> Result<Step<'a>, RunError> {
                            match role {
                                Role::Keys => {
                                    let mut j = JobReport::new(scene.clone(), JobStatus::Keyed);
                                    j.key = Some(ki.key());
                                    j.key_inputs = Some(ki);
                                    Ok(Step::Done(s.name.clone(), scene, Box::new(j)))
                                }
                                Role::Need | Role::Peek => {
                                    let fetch = role == Role::Need;
                                    let mut j =
                                        self.inspect_job(s, scene.as_deref(), ki, *verify, fetch)?;
                                    if j.cache != JobStatus::Hit {
                                        j.cache = JobStatus::Missing;
                                    }
                                    Ok(Step::Done(s.name.clone(), scene, Box::new(j)))
                                }
                                Role::Run => {
                                    let forced = force.contains(&s.name);
                                    match self.look_own(
                                        s,
                                        scene.as_deref(),
                                        &ki,
                                        forced,
                                        *verify,
                                    )? {
                                        Ok(j) => {
                                            if let Some(b) = per_stage.get(s.name.as_str()) {
                                                b.1.inc(1);
                                            }
                                            Ok(Step::Done(s.name.clone(), scene, Box::new(j)))
                                        }
                                        Err(damaged) => Ok(Step::Build(BuildJob {
                                            s,
                                            scene,
                                            ki,
                                            inputs,
                                            force: forced,
                                            damaged,
                                            memory: u64::MAX,
                                            reserved: None,
                                        })),
                                    }
                                }
                            }
                        };
                    let steps: Vec<Result<Step<'a>, RunError>> = match pool {
                        Some(p) => p.install(|| ready.into_par_iter().map(first).collect()),
                        None => ready.into_iter().map(first).collect(),
                    };
                    let steps: Vec<Step<'a>> = steps.into_iter().collect::<Result<_, _>>()?;
                    let mut out = Vec::new();
                    let mut builds = Vec::new();
                    for st in steps {
                        match st {
                            Step::Done(n, sc, j) => out.push((n, sc, *j)),
                            Step::Build(b) => builds.push(b),
                        }
                    }
                    // 2. Check the content of every artefact the jobs that will run read, and
                    //    rebuild a damaged one before anything reads it.
                    let (repaired, rebuilt) =
                        self.check_inputs(&walk, &builds, task, bars, pool)?;
                    out.extend(rebuilt);
                    // 3. Run them.
                    let build_one = |mut b: BuildJob<'_>, reserved| {
                        b.reserved = reserved;
                        let s = b.s;
                        let scene = b.scene.clone();
                        let bar = per_stage.get(s.name.as_str()).map(|(_, b)| b.clone());
                        let key = (s.name.clone(), scene.clone());
                        let j = match repaired.get(&key) {
                            Some(Err(why)) => {
                                let mut j = JobReport::new(scene.clone(), JobStatus::Failed);
                                j.key = Some(b.ki.key());
                                j.key_inputs = Some(b.ki);
                                j.permanent = false;
                                j.error = Some(why.clone());
                                tracing::error!("{}: {why}", job_label(&s.name, scene.as_deref()));
                                Ok(j)
                            }
                            done => self.build_job(b, bars).map(|mut j| {
                                if let Some(Ok(notes)) = done {
                                    j.reasons.extend(notes.iter().cloned());
                                }
                                j
                            }),
                        };
                        if let Some(b) = bar {
                            b.inc(1);
                        }
                        j.map(|j| (s.name.clone(), scene, j))
                    };
                    // Each job's memory: an equal share among the jobs that run at once.
                    let at_once = pool.map_or(1, |p| {
                        self.jobs_at_once(p.current_num_threads(), builds.len())
                    });
                    let share = self.job_memory(at_once);
                    for b in &mut builds {
                        b.memory = share;
                    }
                    // What each will claim, so that it starts when that is free.
                    let wanted: Vec<(BuildJob<'_>, u64)> = builds
                        .into_iter()
                        .map(|b| {
                            let want = match repaired.get(&(b.s.name.clone(), b.scene.clone())) {
                                Some(Err(_)) => 0,
                                _ => b.s.stage.memory_want(&b.inputs),
                            };
                            (b, want)
                        })
                        .collect();
                    let memory = self
                        .memory_pool
                        .lock()
                        .unwrap_or_else(std::sync::PoisonError::into_inner)
                        .clone();
                    let built: Result<Vec<_>, RunError> = match pool {
                        Some(p) => bounded_map(p, at_once, wanted, memory.as_ref(), build_one)
                            .into_iter()
                            .collect(),
                        None => wanted
                            .into_iter()
                            .map(|(b, _)| build_one(b, None))
                            .collect(),
                    };
                    for (_, (_, bar)) in per_stage {
                        bar.finish();
                    }
                    out.extend(built?);
                    out
                }
            };
            for (name, scene, j) in results {
                walk.stages.entry(name).or_default().insert(scene, j);
            }
        }
        Ok(walk)
    }

    /// How many of a level's `n` jobs run at once on `threads` threads: as many as the memory
    /// budget gives [`MIN_JOB_MEMORY`] each, and at least [`JOBS_PER_THREAD`] per thread.
    fn jobs_at_once(&self, threads: usize, n: usize) -> usize {
        jobs_at_once(
            self.memory_budget
                .load(std::sync::atomic::Ordering::Relaxed),
            threads,
            n,
        )
    }

    /// One job's memory budget when `at_once` jobs run together.
    fn job_memory(&self, at_once: usize) -> u64 {
        self.memory_budget
            .load(std::sync::atomic::Ordering::Relaxed)
            / at_once.max(1) as u64
    }

    fn inspect_job(
        &self,
        s: &StageSpec,
        scene: Option<&str>,
        ki: KeyInputs,
        verify: Verify,
        fetch: bool,
    ) -> Result<JobReport, RunError> {
        let key = ki.key();
        let id = ArtefactId {
            kind: s.kind.to_owned(),
            key: key.clone(),
        };
        let mut j = JobReport::new(scene.map(str::to_owned), JobStatus::Stale);
        let found = if fetch {
            self.store.lookup(&id, verify)?
        } else {
            self.store.peek(&id)?
        };
        match found {
            Lookup::Hit(e) => {
                j.cache = JobStatus::Hit;
                j.outputs = outputs_of(s, &e);
                j.entry = Some(*e);
            }
            Lookup::Miss => j.reasons = self.reasons(s, scene, &ki, &key),
            Lookup::Corrupt(why) => {
                j.reasons = vec![format!(
                    "the cached entry is damaged ({why}) and will be rebuilt"
                )]
            }
        }
        j.key = Some(key);
        j.key_inputs = Some(ki);
        Ok(j)
    }

    /// A job's own artefact: `Ok(report)` when it is cached (a hit), `Err(damaged)` when it
    /// must be built (a damaged entry is removed first, and `damaged` says what was wrong).
    fn look_own(
        &self,
        s: &StageSpec,
        scene: Option<&str>,
        ki: &KeyInputs,
        force: bool,
        verify: Verify,
    ) -> Result<Result<JobReport, Option<String>>, RunError> {
        if force {
            return Ok(Err(None));
        }
        let key = ki.key();
        let id = ArtefactId {
            kind: s.kind.to_owned(),
            key: key.clone(),
        };
        match self.store.lookup(&id, verify)? {
            Lookup::Hit(e) => {
                let mut j = JobReport::new(scene.map(str::to_owned), JobStatus::Hit);
                j.key = Some(key.clone());
                j.outputs = outputs_of(s, &e);
                j.entry = Some(*e);
                let rec = RefRecord {
                    kind: s.kind.to_owned(),
                    key: key.clone(),
                    key_inputs: ki.clone(),
                };
                self.write_ref(s, scene, &rec);
                crate::interrupt::cached();
                tracing::debug!("{}: cached ({})", job_label(&s.name, scene), key.short());
                Ok(Ok(j))
            }
            Lookup::Miss => Ok(Err(None)),
            Lookup::Corrupt(why) => {
                tracing::warn!(
                    "{}: cached entry {} is damaged ({why}); rebuilding it",
                    job_label(&s.name, scene),
                    key.short()
                );
                self.store.remove(&id)?;
                Ok(Err(Some(why)))
            }
        }
    }

    /// Remember what a stage instance produced. A store that cannot be written (read-only)
    /// only loses the memory for `status --why`, so this warns instead of failing.
    fn write_ref(&self, s: &StageSpec, scene: Option<&str>, rec: &RefRecord) {
        if let Err(e) = self.store.write_ref(&self.spec.name, &s.name, scene, rec)
            && !self
                .ref_warned
                .swap(true, std::sync::atomic::Ordering::Relaxed)
        {
            tracing::warn!(
                "{}: could not record what it produced ({e})",
                job_label(&s.name, scene)
            );
        }
    }

    /// The (stage, scene) jobs whose artefacts job `s`/`scene` reads.
    fn upstream_jobs<'s>(
        &'s self,
        walk: &Walk,
        s: &StageSpec,
        scene: Option<&str>,
    ) -> Vec<(&'s StageSpec, Option<String>)> {
        let mut out: Vec<(&StageSpec, Option<String>)> = Vec::new();
        // `labelled`: the slot gathers the labelled scenes only (it reads no other scene's).
        let mut add = |up: &str, labelled: bool| {
            let Some(u) = self.spec.stage(up) else { return };
            if u.mode == Mode::PerScene {
                match scene {
                    Some(id) => out.push((u, Some(id.to_owned()))),
                    None => {
                        for (id, sc) in walk.scenes.iter().flatten() {
                            if !labelled || sc.labelled {
                                out.push((u, Some(id.clone())));
                            }
                        }
                    }
                }
            } else {
                out.push((u, None));
            }
        };
        for (slot, r) in &s.inputs {
            let labelled = labelled_only(s, slot);
            let mut add = |up: &str| add(up, labelled);
            match r {
                InputRef::Bundle(_) | InputRef::Dir(_) => {}
                InputRef::Stage { stage, .. } => add(stage),
                InputRef::Many(list) => {
                    for r in list {
                        if let InputRef::Stage { stage, .. } = r {
                            add(stage);
                        }
                    }
                }
                InputRef::Scenes => {
                    for src in &self.spec.sources {
                        if let Source::Stage { stage, .. } = &src.scenes {
                            add(stage);
                        }
                    }
                }
                InputRef::Labels => {
                    for src in &self.spec.sources {
                        if let Some(Source::Stage { stage, .. }) = &src.labels {
                            add(stage);
                        }
                    }
                }
            }
        }
        out.sort_by(|a, b| (&a.0.name, &a.1).cmp(&(&b.0.name, &b.1)));
        out.dedup_by(|a, b| a.0.name == b.0.name && a.1 == b.1);
        out
    }

    /// Check every artefact the `builds` read against its manifest (the files present, their
    /// sizes and BLAKE3 hashes) before any of them runs. A damaged one is rebuilt in place
    /// (same key, same directory) — or, in a task, which cannot rebuild another task's
    /// output, reported. Returns, per build job, the notes to add to its reasons or the error
    /// that stops it, and the reports of the jobs rebuilt.
    fn check_inputs(
        &self,
        walk: &Walk,
        builds: &[BuildJob<'_>],
        task: Option<&TaskSelection>,
        bars: &Bars,
        pool: Option<&rayon::ThreadPool>,
    ) -> Result<(InputChecks, Vec<Settled>), RunError> {
        let mut wanted: BTreeMap<(String, Option<String>), &StageSpec> = BTreeMap::new();
        let mut per_job = Vec::new();
        for BuildJob { s, scene, .. } in builds {
            let ups = self.upstream_jobs(walk, s, scene.as_deref());
            for (u, sc) in &ups {
                wanted.insert((u.name.clone(), sc.clone()), u);
            }
            per_job.push(((s.name.clone(), scene.clone()), ups));
        }
        let t0 = Instant::now();
        let check = |((name, sc), u): (&(String, Option<String>), &&StageSpec)| {
            let Some(j) = walk.stages.get(name).and_then(|m| m.get(sc)) else {
                return Ok(None);
            };
            // Built by this run: hashed when it was published, moments ago.
            let (Some(key), Some(_), false) = (&j.key, &j.entry, j.cache == JobStatus::Ran) else {
                return Ok(None);
            };
            let id = ArtefactId {
                kind: u.kind.to_owned(),
                key: key.clone(),
            };
            Ok(match self.store.lookup(&id, Verify::Hashes)? {
                Lookup::Hit(_) => None,
                Lookup::Miss => Some("the entry vanished from the store".to_owned()),
                Lookup::Corrupt(why) => Some(why),
            })
        };
        let results: Vec<Result<Option<String>, RunError>> = match pool {
            Some(p) => p.install(|| {
                use rayon::prelude::*;
                wanted.par_iter().map(check).collect()
            }),
            None => wanted.iter().map(check).collect(),
        };
        if !wanted.is_empty() {
            tracing::debug!(
                "checked the content of {} input artefacts in {:.2} s",
                wanted.len(),
                t0.elapsed().as_secs_f64()
            );
        }
        let mut damaged: BTreeMap<(String, Option<String>), String> = BTreeMap::new();
        for (k, r) in wanted.keys().zip(results) {
            if let Some(why) = r? {
                damaged.insert(k.clone(), why);
            }
        }
        // Rebuild each damaged input once (its own inputs are checked the same way).
        let mut outcome: BTreeMap<(String, Option<String>), Result<String, String>> =
            BTreeMap::new();
        let mut rebuilt = Vec::new();
        for ((name, sc), why) in &damaged {
            let label = job_label(name, sc.as_deref());
            let res = if task.is_some() {
                Err(format!(
                    "its input {label} is damaged in the local cache ({why}) and was not read;                      run this task again to fetch it anew, or `affmap run` to rebuild it"
                ))
            } else {
                tracing::warn!(
                    "{label}: cached entry is damaged ({why}); rebuilding it before it is read"
                );
                self.rebuild(walk, name, sc.as_deref(), bars, pool, &mut rebuilt)
                    .map(|()| {
                        format!("its input {label} was damaged ({why}) and was rebuilt first")
                    })
                    .map_err(|e| {
                        format!(
                            "its input {label} was damaged ({why}) and rebuilding it failed: {e}"
                        )
                    })
            };
            outcome.insert((name.clone(), sc.clone()), res);
        }
        let mut out = BTreeMap::new();
        for (job, ups) in per_job {
            let mut notes = Vec::new();
            let mut err = None;
            for (u, sc) in ups {
                match outcome.get(&(u.name.clone(), sc)) {
                    Some(Ok(n)) => notes.push(n.clone()),
                    Some(Err(e)) => err = err.or(Some(e.clone())),
                    None => {}
                }
            }
            if let Some(e) = err {
                out.insert(job, Err(e));
            } else if !notes.is_empty() {
                out.insert(job, Ok(notes));
            }
        }
        Ok((out, rebuilt))
    }

    /// Rebuild the cached artefact of job `name`/`scene` in place, its inputs checked first;
    /// its report (and those of inputs rebuilt for it) go to `rebuilt`.
    fn rebuild(
        &self,
        walk: &Walk,
        name: &str,
        scene: Option<&str>,
        bars: &Bars,
        pool: Option<&rayon::ThreadPool>,
        rebuilt: &mut Vec<Settled>,
    ) -> Result<(), String> {
        let s = self
            .spec
            .stage(name)
            .ok_or_else(|| format!("no stage {name:?}"))?;
        let (ki, inputs) = self
            .job_inputs(walk, s, scene, true)
            .map_err(|(_, why)| why)?;
        let me = BuildJob {
            s,
            scene: scene.map(str::to_owned),
            ki,
            inputs,
            force: true,
            damaged: None,
            memory: self.job_memory(pool.map_or(1, |p| {
                self.jobs_at_once(p.current_num_threads(), usize::MAX)
            })),
            reserved: None,
        };
        let (checked, inner) = self
            .check_inputs(walk, std::slice::from_ref(&me), None, bars, pool)
            .map_err(|e| e.to_string())?;
        rebuilt.extend(inner);
        let notes = match checked.into_values().next() {
            Some(Err(e)) => return Err(e),
            Some(Ok(n)) => n,
            None => vec![],
        };
        let run = || self.build_job(me, bars);
        let mut j = match pool {
            Some(p) => p.install(run),
            None => run(),
        }
        .map_err(|e| e.to_string())?;
        let res = match j.cache {
            JobStatus::Ran => Ok(()),
            _ => Err(j.error.clone().unwrap_or_else(|| "it failed".into())),
        };
        j.reasons = vec!["its cached entry was damaged and was rebuilt before it was read".into()];
        j.reasons.extend(notes);
        rebuilt.push((s.name.clone(), scene.map(str::to_owned), j));
        res
    }

    /// Run a stage job and publish its artefact.
    fn build_job(&self, b: BuildJob<'_>, bars: &Bars) -> Result<JobReport, RunError> {
        let BuildJob {
            s,
            scene,
            ki,
            inputs,
            force,
            damaged,
            memory,
            reserved,
        } = b;
        let scene = scene.as_deref();
        let key = ki.key();
        let id = ArtefactId {
            kind: s.kind.to_owned(),
            key: key.clone(),
        };
        let label = job_label(&s.name, scene);
        let mut j = JobReport::new(scene.map(str::to_owned), JobStatus::Ran);
        j.key = Some(key.clone());
        j.reasons = match (force, damaged) {
            (_, Some(why)) => vec![format!("the cached entry was damaged ({why})")],
            (true, None) => vec!["forced with --force".into()],
            (false, None) => self.reasons(s, scene, &ki, &key),
        };
        let rec = RefRecord {
            kind: s.kind.to_owned(),
            key: key.clone(),
            key_inputs: ki.clone(),
        };
        let running = crate::interrupt::Running::start(&label);
        let staging = self.store.begin(&id)?;
        let _cleanup = crate::interrupt::Cleanup::register(&staging.dir);
        for out in s.stage.outputs() {
            let d = staging.out_dir().join(out.name);
            std::fs::create_dir_all(&d).map_err(|e| CacheError::io("create directory", &d, e))?;
        }
        let progress: Progress = bars.job(&label);
        let named = self.spec.sources.iter().any(|src| src.name.is_some());
        let mut ctx = StageCtx {
            stage_name: &s.name,
            scene,
            // Source names have no '.', so a named source's prefix ends at the first one.
            scene_prefix: scene
                .filter(|_| named)
                .and_then(|id| id.find('.'))
                .map_or(0, |i| i + 1),
            inputs,
            outputs: s.stage.outputs(),
            out_root: staging.out_dir(),
            scratch: staging.scratch_dir(),
            // An admitted job may hold its reservation, whatever the equal share.
            memory_budget: reserved.as_ref().map_or(memory, |r| memory.max(r.budget())),
            memory_pool: reserved.or_else(|| {
                self.memory_pool
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .clone()
            }),
            progress: progress.clone(),
            warnings: Vec::new(),
            comm: self
                .comm
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .clone()
                .filter(|c| c.size() > 1 && s.stage.ranks()),
            upstream_settings: self.spec.upstream_settings(&s.name),
        };
        let t0 = Instant::now();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| s.stage.run(&mut ctx)));
        // Scratch files are the stage's own (spilled data); never part of the artefact.
        let scratch = staging.scratch_dir();
        if scratch.exists() {
            let _ = std::fs::remove_dir_all(&scratch);
        }
        let secs = t0.elapsed().as_secs_f64();
        bars.finish_job(&progress);
        j.duration_secs = secs;
        j.warnings = ctx.warnings.iter().map(|w| w.message.clone()).collect();
        for w in &j.warnings {
            tracing::warn!("{label}: {w}");
        }
        // A failure: its message, whether a retry cannot help, and the log line.
        let failure = match result {
            Ok(Ok(summary)) => Ok(summary),
            Ok(Err(e)) => {
                let permanent = !matches!(e, crate::stage::StageError::Io { .. });
                let msg = crate::interrupt::explain_file_too_large(e.to_string());
                Err((format!("{label}: failed: {msg}"), msg, permanent))
            }
            // The machine failed the stage where it could not return an error.
            Err(panic) if panic.is::<crate::stage::IoAbort>() => {
                let msg = panic
                    .downcast_ref::<crate::stage::IoAbort>()
                    .map(|a| a.0.clone())
                    .unwrap_or_default();
                Err((format!("{label}: failed: {msg}"), msg, false))
            }
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                let msg = format!(
                    "stage kind {:?} panicked: {what} (this is a bug in affmap)",
                    s.kind
                );
                Err((format!("{label}: {msg}"), msg, true))
            }
        };
        let summary = match failure {
            Ok(summary) => summary,
            Err((log, msg, permanent)) => {
                self.store.abandon(staging);
                running.finish(false);
                tracing::error!("{log}");
                j.cache = JobStatus::Failed;
                j.permanent = permanent;
                j.error = Some(msg);
                return Ok(j);
            }
        };
        // Ranks other than 0 computed their share with rank 0, which publishes the artefact.
        if let Some(c) = &ctx.comm
            && c.rank() != 0
        {
            self.store.abandon(staging);
            running.finish(true);
            tracing::info!(
                "{label}: rank {} of {} done in {secs:.2} s",
                c.rank(),
                c.size()
            );
            return Ok(j);
        }
        // A source read by the stage must still be the one its key was computed from: one
        // replaced or edited while the stage ran would put the new bytes' output under the old
        // bytes' key.
        let read: Vec<&Path> = ctx.inputs.values().flat_map(Input::roots).collect();
        if let Some(f) = self.hasher.changed_since_hashed(&read) {
            self.store.abandon(staging);
            running.finish(false);
            let msg = format!(
                "{} changed while the stage ran (it was hashed for this job's key before the \
                 stage read it), so what was built is not published under that key; run again \
                 once it has stopped changing",
                f.display()
            );
            tracing::error!("{label}: failed: {msg}");
            j.cache = JobStatus::Failed;
            j.permanent = false;
            j.error = Some(msg);
            return Ok(j);
        }
        let manifest = Manifest {
            rows: summary.rows,
            metrics: summary.metrics,
            warnings: ctx.warnings,
            duration_secs: secs,
            ..Manifest::new(&id, ki)
        };
        if force {
            // --force replaces what is there (publishing alone keeps an existing entry).
            self.store.remove(&id)?;
        }
        let entry = self.store.publish(staging, manifest)?;
        running.finish(true);
        self.write_ref(s, scene, &rec);
        tracing::info!("{label}: built {} in {secs:.2} s", key.short());
        j.outputs = outputs_of(s, &entry);
        j.entry = Some(entry);
        Ok(j)
    }
}

/// `stage` or `stage[scene]`, for messages.
/// A relative path with `/` between its parts, whatever the platform.
fn slash_path(rel: &Path) -> String {
    let parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    parts.join("/")
}

/// Every file under `dir` as (its path inside `dir`, `/`-separated; its path), sorted: a stage
/// slot's label files as the stages reading them see them.
fn files_in(dir: &Path) -> Result<Vec<(String, PathBuf)>, RunError> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<(String, PathBuf)>) -> std::io::Result<()> {
        for e in std::fs::read_dir(d)? {
            let p = e?.path();
            if p.is_dir() {
                walk(root, &p, out)?;
            } else {
                out.push((slash_path(p.strip_prefix(root).unwrap_or(&p)), p));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out).map_err(|e| {
        RunError::Dataset(format!("cannot list the labels in {}: {e}", dir.display()))
    })?;
    out.sort_by(|a, b| a.1.cmp(&b.1));
    Ok(out)
}

fn job_label(stage: &str, scene: Option<&str>) -> String {
    match scene {
        Some(sc) => format!("{stage}[{sc}]"),
        None => stage.to_owned(),
    }
}

/// A job's final report: (stage, scene, report).
type Settled = (String, Option<String>, JobReport);

/// Per build job: notes for its reasons, or the error that stops it.
type InputChecks = BTreeMap<(String, Option<String>), Result<Vec<String>, String>>;

/// A job the walk looked up: cached or otherwise settled, or to be built.
enum Step<'s> {
    Done(String, Option<String>, Box<JobReport>),
    Build(BuildJob<'s>),
}

/// A job to build.
struct BuildJob<'s> {
    s: &'s StageSpec,
    scene: Option<String>,
    ki: KeyInputs,
    inputs: JobInputs,
    /// `--force`d (or a rebuild of a damaged entry): replace what is there.
    force: bool,
    /// Why its cached entry was thrown away, if it was damaged.
    damaged: Option<String>,
    /// Its memory budget, bytes.
    memory: u64,
    /// The memory reserved for it when it was admitted ([`bounded_map`]): its claims draw
    /// from it; `None`: from the run's pool.
    reserved: Option<std::sync::Arc<crate::stage::MemoryPool>>,
}

/// Jobs in flight per pool thread, at least (more when the memory budget allows, see
/// [`MIN_JOB_MEMORY`]; fewer where [`MAX_THREADS_OVER`] caps them). More than one keeps the
/// cores busy when jobs have serial stretches: each job in flight has a pool of its own, and
/// the operating system runs one job's threads while another's wait.
pub const JOBS_PER_THREAD: usize = 4;

/// The threads of the jobs in flight (each with a pool of `-j` threads) stay within
/// `JOBS_PER_THREAD × threads + MAX_THREADS_OVER`: on a machine of many cores fewer jobs run
/// at once, each with all of them (a 64-thread run: 5 jobs, 320 threads), not a level's
/// worth of pools.
pub const MAX_THREADS_OVER: usize = 64;

/// How many jobs run at once with pools of `threads` threads each (see [`MAX_THREADS_OVER`]).
fn feeders_for(threads: usize) -> usize {
    let t = threads.max(1);
    ((JOBS_PER_THREAD * t + MAX_THREADS_OVER) / t).max(2)
}

/// The least memory a job gets when the budget, not [`JOBS_PER_THREAD`], decides how many run
/// at once. Jobs with serial stretches (the train stages' QPs and argmaxes) keep the cores busy
/// best when all of a level runs together; the cap only matters where memory does. On the
/// demo's train level (11 jobs, 2 threads, the default budget of about 11.5 GiB, so all 11 at
/// once) see docs/learning.md, "Out of core".
pub const MIN_JOB_MEMORY: u64 = 1 << 30;

/// How many of `n` jobs run at once on `threads` threads with a memory budget of `budget`
/// bytes (see [`Engine`]'s `jobs_at_once`).
fn jobs_at_once(budget: u64, threads: usize, n: usize) -> usize {
    let by_memory = usize::try_from(budget / MIN_JOB_MEMORY).unwrap_or(usize::MAX);
    (threads * JOBS_PER_THREAD).max(by_memory).min(n).max(1)
}

/// `f` over `items` with at most `workers` of them in flight, results in item order. One job
/// at a time runs inside `pool`; several at once each run in a pool of the worker's own (as
/// many threads as `pool`), so no two share threads: in one shared pool a thread waiting
/// inside one job's parallel section picks up whatever else is queued there — the other
/// jobs' bodies (`install` queues them) and their tasks — and sits in it until it finishes,
/// a whole job nested inside another (the likely cause of a fold of 87 s of fits taking
/// 1 360 s at the paper's settings). The operating system shares the cores among the workers'
/// threads.
///
/// With `memory`, item `i` starts only once `wants[i]` bytes of it are free (or none are
/// claimed: [`crate::stage::MemoryPool::admit`]) and runs with that reservation; a worker
/// takes the first item in order that fits and waits, outside the pool, while none does —
/// never inside it, where a thread waiting could sit on top of work stolen from a job that
/// holds memory, which would then never finish and give it back.
fn bounded_map<T: Send, R: Send>(
    pool: &rayon::ThreadPool,
    workers: usize,
    items: Vec<(T, u64)>,
    memory: Option<&std::sync::Arc<crate::stage::MemoryPool>>,
    f: impl Fn(T, Option<std::sync::Arc<crate::stage::MemoryPool>>) -> R + Sync,
) -> Vec<R> {
    let n = items.len();
    let threads = pool.current_num_threads();
    let workers = workers.min(n).min(feeders_for(threads));
    if workers <= 1 {
        // One at a time: each fits (nothing else holds memory), unless a caller outside this
        // map holds some; never wait for it.
        return items
            .into_iter()
            .map(|(t, want)| {
                let reserved = memory.and_then(|m| m.admit(want));
                pool.install(|| f(t, reserved))
            })
            .collect();
    }
    let queue = std::sync::Mutex::new(
        items
            .into_iter()
            .enumerate()
            .collect::<std::collections::VecDeque<_>>(),
    );
    let done: std::sync::Mutex<Vec<Option<R>>> =
        std::sync::Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|sc| {
        for w in 0..workers {
            let (queue, done, f) = (&queue, &done, &f);
            sc.spawn(move || {
                // This worker's pool (the shared one if a pool cannot be built).
                let own = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(move |i| format!("affmap-worker-{w}-{i}"))
                    .build()
                    .ok();
                let pool = own.as_ref().unwrap_or(pool);
                loop {
                    let mut q = queue.lock().unwrap_or_else(|e| e.into_inner());
                    if q.is_empty() {
                        break;
                    }
                    let picked = match memory {
                        None => Some((0, None)),
                        Some(m) => q
                            .iter()
                            .enumerate()
                            .find_map(|(at, (_, (_, want)))| m.admit(*want).map(|r| (at, Some(r)))),
                    };
                    let Some((at, reserved)) = picked else {
                        drop(q);
                        if let Some(m) = memory {
                            m.wait_freed(std::time::Duration::from_millis(200));
                        }
                        continue;
                    };
                    let (i, (t, _)) = q.remove(at).expect("the item picked is queued");
                    drop(q);
                    let r = pool.install(|| f(t, reserved));
                    done.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(r);
                }
            });
        }
    });
    done.into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.expect("every item ran"))
        .collect()
}

fn outputs_of(s: &StageSpec, e: &Entry) -> BTreeMap<String, PathBuf> {
    s.stage
        .outputs()
        .iter()
        .map(|o| (o.name.to_owned(), e.slot_dir(o.name)))
        .collect()
}

fn stage_output(walk: &Walk, stage: &str, slot: &str) -> Option<PathBuf> {
    walk.stages
        .get(stage)?
        .get(&None)?
        .entry
        .as_ref()
        .map(|e| e.slot_dir(slot))
}

/// A scene's id: its file name without the last extension (a directory: its name).
pub fn scene_id(path: &Path) -> String {
    if path.is_dir() {
        return path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
    }
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Keys currently referenced by a pipeline (for `gc`): every computable key.
pub fn referenced_keys(report: &RunReport) -> BTreeSet<ArtefactId> {
    report
        .stages
        .iter()
        .flat_map(|s| {
            s.jobs.iter().filter_map(move |j| {
                j.key.clone().map(|k| ArtefactId {
                    kind: s.kind.clone(),
                    key: k,
                })
            })
        })
        .collect()
}

/// A folder as a message shows it: absolute, so that the pipeline file's own folder (an empty
/// relative path) is not printed as nothing.
pub(crate) fn shown_dir(dir: &Path) -> String {
    let d = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    std::path::absolute(d)
        .unwrap_or_else(|_| d.to_path_buf())
        .display()
        .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_at_once_is_what_the_budget_allows_but_at_least_four_per_thread() {
        let gib = 1u64 << 30;
        // Small budgets: four per thread, never more than the level has.
        assert_eq!(jobs_at_once(64 << 20, 2, 100), 8);
        assert_eq!(jobs_at_once(64 << 20, 2, 3), 3);
        assert_eq!(jobs_at_once(0, 1, 0), 1);
        // Large budgets: a GiB each (the demo's train level: 11 jobs, about 11.5 GiB).
        assert_eq!(jobs_at_once(11 * gib + gib / 2, 2, 11), 11);
        assert_eq!(jobs_at_once(11 * gib + gib / 2, 2, 48), 11);
        assert_eq!(jobs_at_once(8 * gib, 2, 11), 8);
        assert_eq!(jobs_at_once(20 * gib, 3, 24), 20);
        assert_eq!(
            jobs_at_once(u64::MAX, 2, usize::MAX),
            (u64::MAX >> 30) as usize
        );
    }

    /// The jobs in flight and their pools' threads stay within the cap: two threads, as many
    /// as the budget gives; sixty-four, five jobs.
    #[test]
    fn the_threads_of_the_jobs_in_flight_are_bounded() {
        assert_eq!(feeders_for(2), 36);
        assert_eq!(feeders_for(1), 68);
        assert_eq!(feeders_for(64), 5);
        assert_eq!(feeders_for(256), 4);
        for t in [1, 2, 3, 8, 16, 64, 256, 1024] {
            assert!(
                feeders_for(t) * t <= JOBS_PER_THREAD * t + MAX_THREADS_OVER,
                "{t}"
            );
            assert!(feeders_for(t) >= 2, "{t}");
        }
    }

    #[test]
    fn bounded_map_keeps_item_order_and_the_bound() {
        use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let (now, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let items = (0..40).map(|i| (i, 0)).collect();
        let out = bounded_map(&pool, 3, items, None, |i: usize, _| {
            let n = now.fetch_add(1, SeqCst) + 1;
            most.fetch_max(n, SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(2));
            now.fetch_sub(1, SeqCst);
            i * 10
        });
        assert_eq!(out, (0..40).map(|i| i * 10).collect::<Vec<_>>());
        assert!(most.load(SeqCst) <= 3, "{} in flight", most.load(SeqCst));
    }

    /// Jobs in flight at once never run inside one another, nor run one another's parallel
    /// work: a job waiting for its own parallel tasks does not pick up another job (queued, or
    /// one of its tasks) on its thread, where it would sit until that one finished.
    #[test]
    fn jobs_in_flight_never_run_inside_one_another() {
        use std::cell::Cell;
        use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
        thread_local! {
            static IN_JOB: Cell<Option<usize>> = const { Cell::new(None) };
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let (nested, foreign) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let items = (0..12).map(|i| (i, 0)).collect();
        bounded_map(&pool, 4, items, None, |i: usize, _| {
            let outer = IN_JOB.with(|c| c.replace(Some(i)));
            if outer.is_some() {
                nested.fetch_add(1, SeqCst);
            }
            // Parallel work of its own, long enough for the others to queue behind it.
            (0..8u64).into_par_iter().for_each(|_| {
                let on = IN_JOB.with(Cell::get);
                if on.is_some_and(|j| j != i) {
                    foreign.fetch_add(1, SeqCst);
                }
                std::thread::sleep(std::time::Duration::from_millis(3));
            });
            IN_JOB.with(|c| c.set(outer));
        });
        assert_eq!(nested.load(SeqCst), 0, "a job ran inside another");
        assert_eq!(
            foreign.load(SeqCst),
            0,
            "a job's task ran on another job's thread"
        );
    }

    /// Jobs start when what they want of the memory is free: never more wanted in flight
    /// than the budget (but one alone that wants more than all of it), each gets its want
    /// when it claims it, small jobs pass a waiting big one, and jobs whose own parallel work
    /// fills the pool while others wait all finish (the wait is outside the pool).
    #[test]
    fn jobs_start_when_their_memory_is_free() {
        use crate::stage::MemoryPool;
        use std::sync::atomic::{AtomicU64, Ordering::SeqCst};
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let memory = MemoryPool::new(10);
        // Wants: big ones that fit two at a time, one past the budget, small ones in between.
        let wants: Vec<u64> = (0..30)
            .map(|i| match i % 5 {
                0 | 1 => 4,
                2 => 0,
                3 if i == 13 => 25,
                _ => 1,
            })
            .collect();
        let (now, most, alone) = (AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0));
        let items = wants.iter().enumerate().map(|(i, w)| (i, *w)).collect();
        let out = bounded_map(&pool, 6, items, Some(&memory), |i: usize, r| {
            let want = wants[i];
            let r = r.expect("a reservation");
            // Its claim gets all it wanted (the whole budget for the one past it).
            let grant = r.take(want);
            assert_eq!(grant, want.min(10), "job {i}");
            let n = now.fetch_add(want, SeqCst) + want;
            most.fetch_max(n, SeqCst);
            if want > 10 {
                alone.store(n, SeqCst);
            }
            // Parallel work of its own, so that pool threads are busy with it.
            let sum: u64 = (0..20_000u64).into_par_iter().map(|x| x % 7).sum();
            std::thread::sleep(std::time::Duration::from_millis(3));
            now.fetch_sub(want, SeqCst);
            r.give_back(grant);
            (i, sum)
        });
        assert_eq!(out.len(), 30);
        assert!(
            out.iter().enumerate().all(|(k, (i, _))| k == *i),
            "item order"
        );
        assert!(most.load(SeqCst) <= 25, "{}", most.load(SeqCst));
        assert_eq!(alone.load(SeqCst), 25, "the job past the budget ran alone");
        assert_eq!(memory.claimed(), 0, "every reservation was given back");
        // Without the big one, never more than the budget in flight.
        let wants: Vec<u64> = (0..24).map(|i| [4, 4, 0, 1][i % 4]).collect();
        most.store(0, SeqCst);
        let items = wants.iter().enumerate().map(|(i, w)| (i, *w)).collect();
        bounded_map(&pool, 6, items, Some(&memory), |i: usize, r| {
            let _r = r;
            let n = now.fetch_add(wants[i], SeqCst) + wants[i];
            most.fetch_max(n, SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(2));
            now.fetch_sub(wants[i], SeqCst);
        });
        assert!(
            most.load(SeqCst) <= 10,
            "{} wanted in flight",
            most.load(SeqCst)
        );
        assert_eq!(memory.claimed(), 0);
    }
}
