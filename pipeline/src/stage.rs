//! The [`Stage`] trait that every stage kind implements, its slots, the context it runs in,
//! and the [`Registry`] that maps `kind = "..."` to an implementation.
//!
//! A stage is a typed, validated parameter set plus named input and output slots. The engine
//! handles configuration, hashing, caching, parallelism and progress; the stage handles only the
//! work. Stages never read global state, environment variables or the clock, and never print:
//! everything comes through [`StageCtx`].
//!
//! Two modes exist ([`Mode`]):
//! - **per-scene** stages run once for each scene of the dataset, in parallel. Their per-scene
//!   inputs resolve to that scene's artefact; their single inputs are broadcast.
//! - **dataset-wide** stages run once. Their per-scene inputs resolve to every scene's artefact
//!   (a gather). They may publish a *scene set* ([`SlotKind::SceneSet`]): a directory with one
//!   entry per scene, which the dataset can name as its scene source, so generated scenes fan out
//!   exactly like scene files matched by a glob.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::progress::Progress;

/// Whether a stage runs once per scene or once for the whole dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Once for each scene, in parallel.
    PerScene,
    /// Once over all scenes' outputs.
    DatasetWide,
}

/// What a slot carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SlotKind {
    /// Input: this scene's artefact (per-scene stage) or every scene's (dataset-wide stage).
    /// Output of a per-scene stage: one artefact per scene.
    PerScene,
    /// One artefact for the whole dataset (a model, a label set, a report).
    Single,
    /// Output of a dataset-wide stage only: a directory with one entry (file or directory) per
    /// scene, named `<scene_id>` or `<scene_id>.<ext>`; usable as the dataset's scene source.
    SceneSet,
}

/// A named input or output of a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slot {
    /// The slot name, as written in `inputs = { <name> = "stage.slot" }`.
    pub name: &'static str,
    /// What the slot carries.
    pub kind: SlotKind,
    /// One line for `affmap plan` and the docs.
    pub doc: &'static str,
    /// Whether an input slot must be wired (outputs ignore this).
    pub required: bool,
    /// A single input slot that may be wired to a list of stages' outputs
    /// (`inputs = { models = ["a.models", "b.models"] }`); it resolves to [`Input::Many`].
    pub many: bool,
    /// What the artefact is (`"grid"`, `"features"`, …): an input reads only outputs of the
    /// same format. The slot's name unless [`Slot::format`] sets another; `""` on either
    /// side accepts any.
    pub format: &'static str,
    /// A gathered per-scene input of a dataset-wide stage that holds the labelled scenes only
    /// (see [`crate::config::SceneSource::labelled`]): the scenes of sources without labels are
    /// neither given to the stage nor part of its key, so adding a scan to map retrains nothing.
    pub labelled: bool,
}

impl Slot {
    /// A per-scene slot.
    pub const fn per_scene(name: &'static str, doc: &'static str) -> Self {
        Self {
            name,
            kind: SlotKind::PerScene,
            doc,
            required: true,
            many: false,
            format: name,
            labelled: false,
        }
    }
    /// A single (dataset-wide) slot.
    pub const fn single(name: &'static str, doc: &'static str) -> Self {
        Self {
            name,
            kind: SlotKind::Single,
            doc,
            required: true,
            many: false,
            format: name,
            labelled: false,
        }
    }
    /// This input may be left unwired.
    pub const fn optional(mut self) -> Self {
        self.required = false;
        self
    }
    /// This single input takes a list of artefacts (see [`Slot::many`]).
    pub const fn many(mut self) -> Self {
        self.many = true;
        self
    }
    /// This gathered per-scene input holds the labelled scenes only (see [`Slot::labelled`]).
    pub const fn labelled(mut self) -> Self {
        self.labelled = true;
        self
    }
    /// The artefact's format, where the slot's name is not it.
    pub const fn format(mut self, format: &'static str) -> Self {
        self.format = format;
        self
    }
    /// A scene-set output slot.
    pub const fn scene_set(name: &'static str, doc: &'static str) -> Self {
        Self {
            name,
            kind: SlotKind::SceneSet,
            doc,
            required: true,
            many: false,
            format: name,
            labelled: false,
        }
    }
}

/// One end of the interval a float param must lie in ([`ParamError::check_within`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bound {
    /// The value may equal this end: `[lo` or `hi]`.
    Closed(f64),
    /// The value must stay strictly beyond this end: `(lo` or `hi)`.
    Open(f64),
    /// No limit on this side (the value must still be finite).
    Unbounded,
}

/// How an interval reads in messages and the docs: `in [1, 1000]`, `> 0`, `finite`.
pub fn interval_text(lo: Bound, hi: Bound) -> String {
    match (lo, hi) {
        (Bound::Unbounded, Bound::Unbounded) => "finite".to_owned(),
        (Bound::Closed(l), Bound::Unbounded) => format!(">= {l}"),
        (Bound::Open(l), Bound::Unbounded) => format!("> {l}"),
        (Bound::Unbounded, Bound::Closed(h)) => format!("<= {h}"),
        (Bound::Unbounded, Bound::Open(h)) => format!("< {h}"),
        (Bound::Closed(l), Bound::Closed(h)) => format!("in [{l}, {h}]"),
        (Bound::Closed(l), Bound::Open(h)) => format!("in [{l}, {h})"),
        (Bound::Open(l), Bound::Closed(h)) => format!("in ({l}, {h}]"),
        (Bound::Open(l), Bound::Open(h)) => format!("in ({l}, {h})"),
    }
}

/// Whether `x` is finite and lies between `lo` and `hi`.
pub fn within(x: f64, lo: Bound, hi: Bound) -> bool {
    let above = match lo {
        Bound::Closed(l) => x >= l,
        Bound::Open(l) => x > l,
        Bound::Unbounded => true,
    };
    let below = match hi {
        Bound::Closed(h) => x <= h,
        Bound::Open(h) => x < h,
        Bound::Unbounded => true,
    };
    x.is_finite() && above && below
}

/// A parameter that parsed but is not acceptable. Raised only by [`Stage::from_params`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {constraint}, got {value}")]
pub struct ParamError {
    /// The param key (dotted for nested tables), relative to the stage's `params` table.
    pub field: String,
    /// The offending value, rendered for the message.
    pub value: String,
    /// What was expected, e.g. `must be > 0`.
    pub constraint: String,
}

impl ParamError {
    /// A value outside its allowed range.
    pub fn out_of_range(field: &str, value: impl std::fmt::Debug, constraint: &str) -> Self {
        let constraint = if constraint.starts_with("must") {
            constraint.to_owned()
        } else {
            format!("must be {constraint}")
        };
        Self {
            field: field.to_owned(),
            value: format!("{value:?}"),
            constraint,
        }
    }
    /// Any other invalid value, with a free-form explanation.
    pub fn invalid(field: &str, value: impl std::fmt::Debug, why: &str) -> Self {
        Self {
            field: field.to_owned(),
            value: format!("{value:?}"),
            constraint: why.to_owned(),
        }
    }
    /// `Ok` when `lo <= value <= hi`; else "must be in lo..=hi{note}, got value".
    ///
    /// # Errors
    /// The out-of-range error.
    pub fn check_range<T: PartialOrd + std::fmt::Debug + std::fmt::Display>(
        field: &str,
        value: T,
        lo: T,
        hi: T,
        note: &str,
    ) -> Result<(), Self> {
        if lo <= value && value <= hi {
            Ok(())
        } else {
            Err(Self::out_of_range(
                field,
                value,
                &format!("in {lo}..={hi}{note}"),
            ))
        }
    }
    /// `Ok` when `value` is finite and > 0; else "must be > 0{note}, got value".
    ///
    /// # Errors
    /// The out-of-range error.
    pub fn check_positive(field: &str, value: f64, note: &str) -> Result<(), Self> {
        Self::check_within(field, value, Bound::Open(0.0), Bound::Unbounded, note)
    }
    /// `Ok` when `value` is finite and >= 0; else "must be >= 0{note}, got value".
    ///
    /// # Errors
    /// The out-of-range error.
    pub fn check_non_negative(field: &str, value: f64, note: &str) -> Result<(), Self> {
        Self::check_within(field, value, Bound::Closed(0.0), Bound::Unbounded, note)
    }
    /// `Ok` when `value >= lo`; else "must be >= lo{note}, got value" (counts, sizes).
    ///
    /// # Errors
    /// The out-of-range error.
    pub fn check_at_least<T: PartialOrd + std::fmt::Debug + std::fmt::Display>(
        field: &str,
        value: T,
        lo: T,
        note: &str,
    ) -> Result<(), Self> {
        if value >= lo {
            Ok(())
        } else {
            Err(Self::out_of_range(field, value, &format!(">= {lo}{note}")))
        }
    }
    /// `Ok` when `value` is finite and lies between `lo` and `hi` (each end open or closed);
    /// else "must be in (lo, hi]{note}, got value" — or "> lo" / "<= hi" when the other end
    /// is [`Bound::Unbounded`]. NaN and infinities are always out of range.
    ///
    /// # Errors
    /// The out-of-range error.
    pub fn check_within(
        field: &str,
        value: f64,
        lo: Bound,
        hi: Bound,
        note: &str,
    ) -> Result<(), Self> {
        if within(value, lo, hi) {
            return Ok(());
        }
        let text = interval_text(lo, hi);
        Err(Self::out_of_range(field, value, &format!("{text}{note}")))
    }
    /// Params that would make the stage allocate (or write) more than it may: `what` says
    /// what would be that large, `needed` and `limit` are in bytes.
    pub fn too_large(
        field: &str,
        value: impl std::fmt::Debug,
        what: &str,
        needed: u64,
        limit: u64,
    ) -> Self {
        Self {
            field: field.to_owned(),
            value: format!("{value:?}"),
            constraint: format!(
                "{what} would need about {}, more than the {} a stage may use; lower it",
                human_bytes(needed),
                human_bytes(limit)
            ),
        }
    }
}

/// `1.5 GiB`, `300 MiB`, `12 KiB`.
pub fn human_bytes(b: u64) -> String {
    #[allow(clippy::cast_precision_loss)]
    let f = b as f64;
    if f >= (1u64 << 30) as f64 {
        format!("{:.1} GiB", f / (1u64 << 30) as f64)
    } else if f >= (1u64 << 20) as f64 {
        format!("{:.0} MiB", f / (1u64 << 20) as f64)
    } else if f >= 1024.0 {
        format!("{:.0} KiB", f / 1024.0)
    } else {
        format!("{b} B")
    }
}

/// The way out of code that cannot return a [`StageError`] — a read deep inside a learner's
/// loop over rows, on several threads — when the cause is the machine, not a bug: unwind with
/// `std::panic::resume_unwind(Box::new(IoAbort(message)))` (which prints nothing; rayon carries
/// the payload to the caller's thread). The engine reports the job as failed with the message,
/// as an I/O error (retried by the next run), not as a panic.
#[derive(Debug, Clone)]
pub struct IoAbort(pub String);

impl IoAbort {
    /// Unwind with this message.
    pub fn raise(message: String) -> ! {
        std::panic::resume_unwind(Box::new(Self(message)))
    }
}

/// Why a stage run failed. The runner adds the stage name and scene.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The input data is bad (corrupt, empty, inconsistent): a permanent error that a retry
    /// will not fix.
    #[error("{message}: {}", path.display())]
    InvalidInput {
        /// The offending file.
        path: PathBuf,
        /// What is wrong with it and, where possible, what to do.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{op} failed: {source}: {}", path.display())]
    Io {
        /// What was being done (`read`, `write`, `create directory`, …).
        op: &'static str,
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The stage asked for a slot it does not declare: a bug in the stage.
    #[error("stage asked for undeclared slot {0:?} (this is a bug in the stage kind)")]
    UndeclaredSlot(String),
    /// Any other failure, with its explanation.
    #[error("{0}")]
    Failed(String),
}

impl StageError {
    /// Wrap an I/O error with the operation and path.
    pub fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            op,
            path: path.into(),
            source,
        }
    }
    /// Bad input data in `path`.
    pub fn invalid_input(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::InvalidInput {
            path: path.into(),
            message: message.into(),
        }
    }
    /// Whether retrying cannot help (bad data rather than a transient failure).
    pub fn is_permanent(&self) -> bool {
        matches!(self, Self::InvalidInput { .. })
    }
}

/// What a finished stage reports beyond its files. Goes into the artefact's manifest.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RunSummary {
    /// Row counts of tabular outputs, by path relative to the artefact's `out/`.
    pub rows: BTreeMap<String, u64>,
    /// Free-form metrics (counts, sizes, timings of sub-steps).
    pub metrics: BTreeMap<String, serde_json::Value>,
}

impl RunSummary {
    /// Record a metric.
    pub fn with_metric(mut self, name: &str, value: impl Into<serde_json::Value>) -> Self {
        self.metrics.insert(name.to_owned(), value.into());
        self
    }
    /// Record a row count for an output file.
    pub fn with_rows(mut self, path: &str, rows: u64) -> Self {
        self.rows.insert(path.to_owned(), rows);
        self
    }
}

/// One unit of work. Implemented once per `kind` in the `stages` crate.
pub trait Stage: Send + Sync + 'static {
    /// `kind = "..."` in the config; also the cache sub-directory. snake_case, never renamed.
    const KIND: &'static str;
    /// Bump when the same params and inputs would now produce different bytes.
    const VERSION: u32;
    /// Per-scene or dataset-wide.
    const MODE: Mode;
    /// The `[stages.<name>.params]` table, with serde defaults filled in. Must use
    /// `#[serde(deny_unknown_fields)]`.
    type Params: DeserializeOwned + Serialize;
    /// The only place params are checked. After this, the stage cannot be invalid.
    ///
    /// # Errors
    /// A [`ParamError`] naming the field, value and constraint.
    fn from_params(params: Self::Params) -> Result<Self, ParamError>
    where
        Self: Sized;
    /// The bound of every numeric param ([`Bound`]), checked at load before
    /// [`Stage::from_params`]. A test asserts every numeric param of every kind has one.
    const BOUNDS: &'static [ParamBound] = &[];
    /// The params (top-level keys) that decide what the features read by a model trained
    /// downstream are, so that another pipeline scoring its own rooms with that model must set
    /// them the same: a model bundle records them of every stage upstream of it
    /// ([`StageCtx::upstream_settings`]), and a pipeline taking the bundle as an input is
    /// refused at load, before anything runs, where one of its own stages upstream of that
    /// input sets one otherwise. Settings of one room (a recording's topics, a crop box) or of
    /// the run (chunk sizes, memory) are not among them.
    const MODEL_SETTINGS: &'static [&'static str] = &[];
    /// The params as checked, when `from_params` resolves defaults the file leaves out (a
    /// default that depends on another param, say): they go into the cache key in place of
    /// the params as parsed, so changing such a default changes the key. `None` (the
    /// default): the params as parsed, serde defaults filled in, are the key's.
    fn checked_params(&self) -> Option<Self::Params> {
        None
    }
    /// Checks of this stage's params against those of the stages upstream of it (every stage
    /// it reads from, directly or through others, nearest first; each with all its params,
    /// defaults filled in), at load, before anything runs: a param that only makes sense
    /// with another stage's (a fold that the split upstream makes). Default: none.
    ///
    /// # Errors
    /// The param that does not fit, as a [`ParamError`] (its `field` is this stage's).
    fn check_upstream(&self, upstream: &[UpstreamSettings]) -> Result<(), ParamError> {
        let _ = upstream;
        Ok(())
    }
    /// Input slots.
    fn inputs(&self) -> &'static [Slot];
    /// Output slots.
    fn outputs(&self) -> &'static [Slot];
    /// One line describing this configured stage, for `affmap plan`.
    fn describe(&self) -> String {
        Self::KIND.to_owned()
    }
    /// Data built into the stage's code that decides its output bytes beside its params and
    /// inputs — files compiled in with `include_str!`, tables, shipped models — as JSON (a
    /// content hash per file is enough). It enters the cache key (`embedded` in the key
    /// inputs), so editing such a file and rebuilding reruns the stage without a `VERSION`
    /// bump, and `affmap plan` names what changed. `None` (the default) adds nothing to the key.
    fn embedded(&self) -> Option<serde_json::Value> {
        None
    }
    /// The bytes this job will claim ([`StageCtx::claim_memory`]) once it runs on `inputs`,
    /// as the stage can tell from them beforehand (file footers, say). The engine starts the
    /// job only when that much of the run's memory budget is free, or when nothing else holds
    /// any ([`MemoryPool::admit`]), so a learning job keeps its data in memory instead of
    /// spilling it because the jobs started before it claimed the budget; its claims draw from
    /// that reservation. Called on an engine thread outside the thread pool, before the job.
    /// An estimate only: it never changes what the job writes. 0 (the default): start at once,
    /// claims take what is free.
    fn memory_want(&self, inputs: &BTreeMap<&'static str, Input>) -> u64 {
        let _ = inputs;
        0
    }
    /// Whether this configured stage's job can run across the ranks of one launch (MPI): every
    /// rank runs it with [`StageCtx::comm`] set, each holding its share of the data, and rank
    /// 0's outputs are published — the bytes one process would write. `false` (the default):
    /// rank 0 runs the job alone.
    fn ranks(&self) -> bool {
        false
    }
    /// Read inputs from `ctx`, write every declared output into `ctx.output_dir(..)`.
    ///
    /// # Errors
    /// A [`StageError`]; the engine then publishes nothing for this run.
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError>;
    /// The independent parts this configured dataset-wide stage can be cut into, for a
    /// scheduler to spread (`[tasks] split_parts = true`): each a name and the params of the
    /// stage that computes that part alone. Empty (the default): never cut. A cut stage runs
    /// as one stage instance `<name>@<part>` per part (its own key, job and task, reading the
    /// stage's inputs) and then as their gather ([`Stage::gather`]), whose outputs are the
    /// stage's: downstream stages read them as before.
    fn parts(&self) -> Vec<(String, Self::Params)> {
        Vec::new()
    }
    /// Merge the parts' outputs into this stage's outputs — the bytes the uncut stage writes
    /// (timings aside). Input `parts` is a list ([`Input::Many`]) of every part's every output
    /// slot, `("<name>@<part>.<slot>", directory)`, in part order.
    ///
    /// # Errors
    /// A [`StageError`], as [`Stage::run`].
    fn gather(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        Err(StageError::Failed(format!(
            "stage {} (kind {}) declares parts but cannot gather them (a bug in the stage \
             kind); set `[tasks] split_parts = false`",
            ctx.stage_name(),
            Self::KIND
        )))
    }
}

/// One part of a stage cut into parts ([`Stage::parts`]), configured.
pub struct Part {
    /// Its name (`<stage>@<name>` is its stage instance).
    pub name: String,
    /// The stage that computes it.
    pub stage: Arc<dyn DynStage>,
    /// Its params re-serialised canonically: what goes into its key.
    pub params: serde_json::Value,
}

/// The object-safe face of a configured [`Stage`], as the engine sees it.
pub trait DynStage: Send + Sync {
    /// See [`Stage::KIND`].
    fn kind(&self) -> &'static str;
    /// See [`Stage::VERSION`].
    fn version(&self) -> u32;
    /// See [`Stage::MODE`].
    fn mode(&self) -> Mode;
    /// See [`Stage::inputs`].
    fn inputs(&self) -> &'static [Slot];
    /// See [`Stage::outputs`].
    fn outputs(&self) -> &'static [Slot];
    /// See [`Stage::describe`].
    fn describe(&self) -> String;
    /// See [`Stage::embedded`].
    fn embedded(&self) -> Option<serde_json::Value>;
    /// See [`Stage::memory_want`].
    fn memory_want(&self, inputs: &BTreeMap<&'static str, Input>) -> u64;
    /// See [`Stage::ranks`].
    fn ranks(&self) -> bool;
    /// See [`Stage::MODEL_SETTINGS`].
    fn model_settings(&self) -> &'static [&'static str] {
        &[]
    }
    /// See [`Stage::check_upstream`].
    fn check_upstream(&self, upstream: &[UpstreamSettings]) -> Result<(), ParamError> {
        let _ = upstream;
        Ok(())
    }
    /// See [`Stage::run`].
    ///
    /// # Errors
    /// As [`Stage::run`].
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError>;
    /// See [`Stage::parts`], each part configured.
    ///
    /// # Errors
    /// When a part's params do not build a stage (a bug in the stage kind), naming the part.
    fn parts(&self) -> Result<Vec<Part>, String>;
    /// See [`Stage::gather`].
    ///
    /// # Errors
    /// As [`Stage::gather`].
    fn gather(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError>;
}

impl<S: Stage> DynStage for S {
    fn kind(&self) -> &'static str {
        S::KIND
    }
    fn version(&self) -> u32 {
        S::VERSION
    }
    fn mode(&self) -> Mode {
        S::MODE
    }
    fn inputs(&self) -> &'static [Slot] {
        Stage::inputs(self)
    }
    fn outputs(&self) -> &'static [Slot] {
        Stage::outputs(self)
    }
    fn describe(&self) -> String {
        Stage::describe(self)
    }
    fn embedded(&self) -> Option<serde_json::Value> {
        Stage::embedded(self)
    }
    fn memory_want(&self, inputs: &BTreeMap<&'static str, Input>) -> u64 {
        Stage::memory_want(self, inputs)
    }
    fn ranks(&self) -> bool {
        Stage::ranks(self)
    }
    fn model_settings(&self) -> &'static [&'static str] {
        S::MODEL_SETTINGS
    }
    fn check_upstream(&self, upstream: &[UpstreamSettings]) -> Result<(), ParamError> {
        Stage::check_upstream(self, upstream)
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        Stage::run(self, ctx)
    }
    fn parts(&self) -> Result<Vec<Part>, String> {
        Stage::parts(self)
            .into_iter()
            .map(|(name, params)| {
                let json = serde_json::to_value(&params)
                    .map_err(|e| format!("part {name:?}: params cannot be serialised: {e}"))?;
                let stage = S::from_params(params).map_err(|e| format!("part {name:?}: {e}"))?;
                let json = key_params(&stage, json)
                    .map_err(|e| format!("part {name:?}: params cannot be serialised: {e}"))?;
                Ok(Part {
                    name,
                    stage: Arc::new(stage),
                    params: json,
                })
            })
            .collect()
    }
    fn gather(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        Stage::gather(self, ctx)
    }
}

/// A stage cut into parts, as the engine runs it after them: its input is the parts'
/// outputs (slot `parts`), its outputs are the stage's, its run is [`Stage::gather`].
pub(crate) struct Gather(pub(crate) Arc<dyn DynStage>);

impl DynStage for Gather {
    fn kind(&self) -> &'static str {
        self.0.kind()
    }
    fn version(&self) -> u32 {
        self.0.version()
    }
    fn mode(&self) -> Mode {
        Mode::DatasetWide
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::single("parts", "every part's outputs, in part order").many()];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        self.0.outputs()
    }
    fn describe(&self) -> String {
        format!("{} (gathers its parts)", self.0.describe())
    }
    fn embedded(&self) -> Option<serde_json::Value> {
        // The parts' keys hold it.
        None
    }
    fn memory_want(&self, _inputs: &BTreeMap<&'static str, Input>) -> u64 {
        // A gather copies the parts' outputs.
        0
    }
    fn ranks(&self) -> bool {
        false
    }
    fn model_settings(&self) -> &'static [&'static str] {
        self.0.model_settings()
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        self.0.gather(ctx)
    }
    fn parts(&self) -> Result<Vec<Part>, String> {
        Ok(Vec::new())
    }
    fn gather(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        self.0.gather(ctx)
    }
}

/// The range a numeric param may take, checked when the pipeline file is loaded (before
/// `from_params`, which may check more: one param against another), and listed in the table
/// of every bound in the docs (`docs/param-bounds.md`, generated from these). Every value must
/// be finite: NaN and ±∞ are never inside one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamBound {
    /// The param's dotted path inside the stage's `params` (`floor.iterations`); `[]` stands
    /// for every element of an array (`room_size_m[]`).
    pub path: &'static str,
    /// The low end.
    pub lo: Bound,
    /// The high end.
    pub hi: Bound,
    /// Why the bound is where it is, or what the unit is (` m`, ` (a full turn in 0.1°
    /// steps)`); appended to the message and shown in the table.
    pub note: &'static str,
}

impl ParamBound {
    /// The same bound with `note` appended to its message.
    #[must_use]
    pub const fn note(self, note: &'static str) -> Self {
        Self {
            path: self.path,
            lo: self.lo,
            hi: self.hi,
            note,
        }
    }
}

/// `path` in `[lo, hi]` (counts, integers, closed ranges).
pub const fn closed(path: &'static str, lo: f64, hi: f64) -> ParamBound {
    bounded(path, Bound::Closed(lo), Bound::Closed(hi))
}

/// `path` in `(0, hi]` (sizes, lengths, tolerances).
pub const fn positive(path: &'static str, hi: f64) -> ParamBound {
    bounded(path, Bound::Open(0.0), Bound::Closed(hi))
}

/// `path` between `lo` and `hi`, each end open or closed.
pub const fn bounded(path: &'static str, lo: Bound, hi: Bound) -> ParamBound {
    ParamBound {
        path,
        lo,
        hi,
        note: "",
    }
}

/// The table of every numeric param's bound, one section per stage kind, in Markdown
/// (`docs/param-bounds.md` is this; a test keeps them equal).
pub fn bounds_markdown(registry: &Registry) -> String {
    let mut out = String::from(
        "# Bounds of every numeric param\n\n\
         Generated from the stages' code (`Stage::BOUNDS`); `cargo test -p affmap-stages \
         --test stage_keys` checks that this file matches it and that every numeric param has a \
         bound (`AFFMAP_BLESS=1` rewrites it). Each bound is checked when the pipeline file is \
         loaded, before anything runs: a value outside it, NaN or ±∞ is a config error \
         (exit 2) naming the stage, the param and its range. A stage may check more when it is \
         built (one param against another, or the memory a setting needs). `[]` stands for \
         every element of a list.\n",
    );
    let mut kinds: Vec<&str> = registry.kind_names().collect();
    kinds.sort_unstable();
    for kind in kinds {
        let Some(entry) = registry.get(kind) else {
            continue;
        };
        out.push_str(&format!("\n## `{kind}`\n\n"));
        if entry.bounds.is_empty() {
            out.push_str("No numeric params.\n");
            continue;
        }
        out.push_str("| param | must be | note |\n|---|---|---|\n");
        let mut rows: Vec<&ParamBound> = entry.bounds.iter().collect();
        rows.sort_by_key(|b| b.path);
        for b in rows {
            out.push_str(&format!(
                "| `{}` | {} | {} |\n",
                b.path,
                interval_text(b.lo, b.hi),
                b.note
                    .trim()
                    .strip_prefix('(')
                    .and_then(|n| n.strip_suffix(')'))
                    .unwrap_or(b.note.trim())
            ));
        }
    }
    out
}

/// Every numeric leaf of a params table: (dotted path with `[]` for array elements, the
/// same path with indices for messages, the value).
pub fn numeric_leaves(v: &toml::Value) -> Vec<(String, String, f64)> {
    fn walk(v: &toml::Value, path: &str, shown: &str, out: &mut Vec<(String, String, f64)>) {
        let join = |base: &str, k: &str| {
            if base.is_empty() {
                k.to_owned()
            } else {
                format!("{base}.{k}")
            }
        };
        match v {
            toml::Value::Integer(i) => out.push((path.to_owned(), shown.to_owned(), *i as f64)),
            toml::Value::Float(f) => out.push((path.to_owned(), shown.to_owned(), *f)),
            toml::Value::Table(t) => {
                for (k, x) in t {
                    walk(x, &join(path, k), &join(shown, k), out);
                }
            }
            toml::Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    walk(x, &format!("{path}[]"), &format!("{shown}[{i}]"), out);
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(v, "", "", &mut out);
    out
}

/// Every numeric value of `params` inside its bound; a number without one must at least be
/// finite.
///
/// # Errors
/// The first value outside, as a [`ParamError`].
pub fn check_bounds(bounds: &[ParamBound], params: &toml::Value) -> Result<(), ParamError> {
    for (path, shown, x) in numeric_leaves(params) {
        let field = shown.split('[').next().unwrap_or(&shown).to_owned();
        let value = if shown.contains('[') {
            format!("{x} (at {shown})")
        } else {
            format!("{x}")
        };
        let (lo, hi, note) = bounds
            .iter()
            .find(|b| b.path == path)
            .map_or((Bound::Unbounded, Bound::Unbounded, ""), |b| {
                (b.lo, b.hi, b.note)
            });
        if !within(x, lo, hi) {
            return Err(ParamError {
                field,
                value,
                constraint: format!("must be {}{note}", interval_text(lo, hi)),
            });
        }
    }
    Ok(())
}

/// Why a `params` table could not become a stage.
#[derive(Debug)]
pub enum BuildError {
    /// Deserialisation failed at `path` (relative to `params`).
    Parse {
        /// Dotted path inside the params table ("" for the table itself).
        path: String,
        /// serde's message.
        message: String,
    },
    /// `from_params` rejected a value.
    Param(ParamError),
}

type BuildFn = fn(toml::Value) -> Result<(Arc<dyn DynStage>, serde_json::Value), BuildError>;

/// One registered stage kind.
#[derive(Clone, Copy)]
pub struct KindEntry {
    /// `kind = "..."`.
    pub kind: &'static str,
    /// Its mode.
    pub mode: Mode,
    /// Its version.
    pub version: u32,
    /// Its params' bounds ([`Stage::BOUNDS`]).
    pub bounds: &'static [ParamBound],
    build: BuildFn,
}

impl KindEntry {
    /// Parse and validate a params table into a configured stage, returning it with its params
    /// re-serialised (defaults filled in) for the cache key.
    ///
    /// # Errors
    /// A [`BuildError`] with the path of the bad key.
    pub fn build(
        &self,
        params: toml::Value,
    ) -> Result<(Arc<dyn DynStage>, serde_json::Value), BuildError> {
        (self.build)(params)
    }
}

fn build_stage<S: Stage>(
    params: toml::Value,
) -> Result<(Arc<dyn DynStage>, serde_json::Value), BuildError> {
    check_bounds(S::BOUNDS, &params).map_err(BuildError::Param)?;
    let typed: S::Params = serde_path_to_error::deserialize(params).map_err(|e| {
        let path = e.path().to_string();
        BuildError::Parse {
            path: if path == "." { String::new() } else { path },
            message: e.into_inner().to_string(),
        }
    })?;
    let json = serde_json::to_value(&typed).map_err(|e| BuildError::Parse {
        path: String::new(),
        message: format!("params cannot be serialised for the cache key: {e}"),
    })?;
    let stage = S::from_params(typed).map_err(BuildError::Param)?;
    let json = key_params(&stage, json).map_err(|e| BuildError::Parse {
        path: String::new(),
        message: format!("params cannot be serialised for the cache key: {e}"),
    })?;
    Ok((Arc::new(stage), json))
}

/// What of a configured stage's params goes into its key: its checked params
/// ([`Stage::checked_params`]) or, without them, `parsed`; canonical JSON.
fn key_params<S: Stage>(
    stage: &S,
    parsed: serde_json::Value,
) -> Result<serde_json::Value, serde_json::Error> {
    let json = match stage.checked_params() {
        Some(c) => serde_json::to_value(&c)?,
        None => parsed,
    };
    Ok(crate::cache::key::canonical_json(json))
}

/// The stage kinds a binary knows, by `kind`. Built once with a consuming builder:
/// `Registry::new().with::<IngestMcap>().with::<Voxelise>()`.
#[derive(Clone, Default)]
pub struct Registry {
    kinds: BTreeMap<&'static str, KindEntry>,
}

impl Registry {
    /// An empty registry.
    pub fn new() -> Self {
        Self::default()
    }
    /// Register stage kind `S`.
    ///
    /// # Panics
    /// If a kind of the same name is already registered: two kinds with one name is a
    /// programming error caught by every test run.
    #[must_use]
    #[allow(clippy::panic)]
    pub fn with<S: Stage>(mut self) -> Self {
        let entry = KindEntry {
            kind: S::KIND,
            mode: S::MODE,
            version: S::VERSION,
            bounds: S::BOUNDS,
            build: build_stage::<S>,
        };
        if self.kinds.insert(S::KIND, entry).is_some() {
            panic!("stage kind {:?} registered twice", S::KIND);
        }
        self
    }
    /// Look up a kind.
    pub fn get(&self, kind: &str) -> Option<&KindEntry> {
        self.kinds.get(kind)
    }
    /// All kind names, sorted.
    pub fn kind_names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.kinds.keys().copied()
    }
}

/// What an input slot resolves to when a stage runs.
#[derive(Debug, Clone)]
pub enum Input {
    /// One path: this scene's artefact slot directory, a scene source file or entry, or a
    /// single artefact's slot directory.
    Path(PathBuf),
    /// Source files matched by the dataset's label glob, sorted.
    Files(Vec<PathBuf>),
    /// A list input ([`Slot::many`]): `("<stage>.<slot>", slot directory)` in the order written.
    Many(Vec<(String, PathBuf)>),
    /// A gathered per-scene input of a dataset-wide stage: scene id → path, sorted by id.
    PerScene(BTreeMap<String, PathBuf>),
    /// `dataset.labels` of named scene sources: source name → its label files (or its
    /// labelling stage's slot directory). The labels name scenes as their source does (file
    /// names); the scene ids are `<source>.<file name>`.
    SourceLabels(BTreeMap<String, Vec<PathBuf>>),
}

impl Input {
    /// Every regular file this input covers, recursively, sorted by path.
    ///
    /// # Errors
    /// If a directory cannot be listed.
    pub fn files(&self) -> Result<Vec<PathBuf>, StageError> {
        let mut out = Vec::new();
        for p in self.roots() {
            collect_files(p, &mut out)?;
        }
        out.sort();
        Ok(out)
    }
    /// The paths this input names (files or folders), in its order.
    pub fn roots(&self) -> Vec<&Path> {
        match self {
            Input::Path(p) => vec![p.as_path()],
            Input::Files(v) => v.iter().map(PathBuf::as_path).collect(),
            Input::PerScene(m) => m.values().map(PathBuf::as_path).collect(),
            Input::Many(v) => v.iter().map(|(_, p)| p.as_path()).collect(),
            Input::SourceLabels(m) => m.values().flatten().map(PathBuf::as_path).collect(),
        }
    }
    /// Label files by the prefix their scene names take: `[("", files)]` for the dataset's one
    /// unnamed source, `[("<source>.", files), …]` for named sources (sorted by name).
    ///
    /// # Errors
    /// If a directory cannot be listed.
    pub fn label_files(&self) -> Result<Vec<(String, Vec<PathBuf>)>, StageError> {
        match self {
            Input::SourceLabels(m) => m
                .iter()
                .map(|(name, paths)| {
                    let mut out = Vec::new();
                    for p in paths {
                        collect_files(p, &mut out)?;
                    }
                    out.sort();
                    Ok((format!("{name}."), out))
                })
                .collect(),
            other => Ok(vec![(String::new(), other.files()?)]),
        }
    }
    /// The single path, for inputs that must be one.
    ///
    /// # Errors
    /// If this input is a list or a gather.
    pub fn path(&self) -> Result<&Path, StageError> {
        match self {
            Input::Path(p) => Ok(p),
            other => Err(StageError::Failed(format!(
                "expected a single input path, got {other:?} (this is a bug in the stage wiring)"
            ))),
        }
    }
    /// The artefacts of a list input; a single artefact wired to a list slot is a list of one.
    ///
    /// # Errors
    /// For per-scene gathers and label files.
    pub fn many(&self) -> Result<Vec<(String, PathBuf)>, StageError> {
        match self {
            Input::Many(v) => Ok(v.clone()),
            Input::Path(p) => Ok(vec![(String::new(), p.clone())]),
            other => Err(StageError::Failed(format!(
                "expected a list of artefacts, got {other:?} (this is a bug in the stage wiring)"
            ))),
        }
    }
    /// The gathered scenes, for dataset-wide stages' per-scene inputs.
    ///
    /// # Errors
    /// If this input is not a gather.
    pub fn per_scene(&self) -> Result<&BTreeMap<String, PathBuf>, StageError> {
        match self {
            Input::PerScene(m) => Ok(m),
            other => Err(StageError::Failed(format!(
                "expected a per-scene gather, got {other:?} (this is a bug in the stage wiring)"
            ))),
        }
    }
}

fn collect_files(p: &Path, out: &mut Vec<PathBuf>) -> Result<(), StageError> {
    if p.is_dir() {
        let rd = std::fs::read_dir(p).map_err(|e| StageError::io("list directory", p, e))?;
        for entry in rd {
            let entry = entry.map_err(|e| StageError::io("list directory", p, e))?;
            collect_files(&entry.path(), out)?;
        }
    } else {
        out.push(p.to_path_buf());
    }
    Ok(())
}

/// A structured warning raised by a stage (partial failure kept going).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Warning {
    /// What happened.
    pub message: String,
}

/// A run's memory budget as its jobs claim it ([`StageCtx::claim_memory`]): every claim is
/// granted what it asks for while the claims together stay within the budget, and less —
/// down to nothing — once they would not; a claim is given back when it is dropped. The jobs
/// that actually run at once (on a 2-core machine: about two) so get what their data takes,
/// instead of an equal share among every job that could be in flight; the grants never add
/// up to more than the budget. A claim never waits (a job granted less keeps the rest of its
/// data in its scratch directory: the same bits); the engine instead *admits* a job whose
/// stage says beforehand what it will claim ([`Stage::memory_want`]) only once that fits
/// ([`MemoryPool::admit`], outside the thread pool), and the admitted job claims from that
/// reservation. Which job gets how much depends on timing, never what a job writes.
#[derive(Debug)]
pub struct MemoryPool {
    budget: u64,
    claimed: std::sync::Mutex<u64>,
    /// Signalled whenever bytes are given back (admission waits on it).
    freed: std::sync::Condvar,
    /// A reservation ([`MemoryPool::admit`]): its parent pool, which holds `budget` bytes of
    /// it for this one; claims past `budget` are taken from the parent as they come.
    parent: Option<Arc<MemoryPool>>,
}

impl MemoryPool {
    /// A pool of `budget` bytes.
    pub fn new(budget: u64) -> Arc<Self> {
        Arc::new(Self {
            budget,
            claimed: std::sync::Mutex::new(0),
            freed: std::sync::Condvar::new(),
            parent: None,
        })
    }
    fn lock(&self) -> std::sync::MutexGuard<'_, u64> {
        self.claimed
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
    /// Bytes claimed now.
    pub fn claimed(&self) -> u64 {
        *self.lock()
    }
    /// The pool's budget, bytes.
    pub fn budget(&self) -> u64 {
        self.budget
    }
    /// Reserve `want` bytes for one job if they fit, as a pool of its own that the job's
    /// claims draw from (past it, from this pool as free bytes allow); the reservation is
    /// given back when the returned pool and every claim on it are dropped. Fits: `want` is
    /// free, or nothing at all is claimed (a job that wants more than the whole budget then
    /// gets all of it — it runs alone, and keeps the rest on disk). `None`: it does not fit
    /// now; [`MemoryPool::wait_freed`] and ask again.
    pub fn admit(self: &Arc<Self>, want: u64) -> Option<Arc<MemoryPool>> {
        let mut c = self.lock();
        let grant = if want <= self.budget.saturating_sub(*c) {
            want
        } else if *c == 0 {
            self.budget
        } else {
            return None;
        };
        *c += grant;
        drop(c);
        Some(Arc::new(Self {
            budget: grant,
            claimed: std::sync::Mutex::new(0),
            freed: std::sync::Condvar::new(),
            parent: Some(Arc::clone(self)),
        }))
    }
    /// Wait until bytes are given back (or `timeout` passes; a spurious wake-up is harmless:
    /// the caller asks [`MemoryPool::admit`] again).
    pub fn wait_freed(&self, timeout: std::time::Duration) {
        let c = self.lock();
        let _ = self.freed.wait_timeout(c, timeout);
    }
    /// Grant up to `want` bytes of what is free.
    pub(crate) fn take(&self, want: u64) -> u64 {
        let mut c = self.lock();
        let own = want.min(self.budget.saturating_sub(*c));
        let more = match &self.parent {
            Some(p) if own < want => p.take(want - own),
            _ => 0,
        };
        *c += own + more;
        own + more
    }
    pub(crate) fn give_back(&self, bytes: u64) {
        let mut c = self.lock();
        let before = *c;
        *c = c.saturating_sub(bytes);
        // What was taken from the parent past this pool's own budget goes back first.
        let over = |x: u64| x.saturating_sub(self.budget);
        let to_parent = over(before) - over(*c);
        drop(c);
        if let Some(p) = &self.parent
            && to_parent > 0
        {
            p.give_back(to_parent);
        }
        self.freed.notify_all();
    }
}

impl Drop for MemoryPool {
    fn drop(&mut self) {
        if let Some(p) = &self.parent {
            p.give_back(self.budget);
        }
    }
}

/// Memory a job holds of its run's [`MemoryPool`] until dropped ([`StageCtx::claim_memory`]).
#[derive(Debug)]
pub struct MemoryClaim {
    pool: Option<Arc<MemoryPool>>,
    bytes: u64,
}

impl MemoryClaim {
    /// The bytes granted (`u64::MAX` when the run has no budget).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
    /// Ask for `more` bytes on top (for data built after the first claim); returns what was
    /// granted of them.
    pub fn grow(&mut self, more: u64) -> u64 {
        let got = match &self.pool {
            Some(p) => p.take(more),
            None if self.bytes == u64::MAX => return u64::MAX,
            None => 0,
        };
        self.bytes += got;
        got
    }
}

impl Drop for MemoryClaim {
    fn drop(&mut self) {
        if let Some(p) = &self.pool {
            p.give_back(self.bytes);
        }
    }
}

/// Everything a running stage may touch.
pub struct StageCtx<'a> {
    pub(crate) stage_name: &'a str,
    pub(crate) scene: Option<&'a str>,
    /// The length of the scene id's `<source>.` prefix (0 for the unnamed source).
    pub(crate) scene_prefix: usize,
    pub(crate) inputs: BTreeMap<&'static str, Input>,
    pub(crate) outputs: &'static [Slot],
    pub(crate) out_root: PathBuf,
    pub(crate) scratch: PathBuf,
    pub(crate) memory_budget: u64,
    pub(crate) memory_pool: Option<Arc<MemoryPool>>,
    pub(crate) progress: Progress,
    pub(crate) warnings: Vec<Warning>,
    /// The ranks this job runs on, when it runs on several ([`Stage::ranks`]).
    pub(crate) comm: Option<Arc<dyn crate::ranks::Comm>>,
    /// The [`Stage::MODEL_SETTINGS`] of every stage upstream of this one.
    pub(crate) upstream_settings: Vec<UpstreamSettings>,
}

/// One upstream stage's [`Stage::MODEL_SETTINGS`], as [`StageCtx::upstream_settings`] lists
/// them.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UpstreamSettings {
    /// Its kind.
    pub kind: String,
    /// Its instance name (for messages).
    pub stage: String,
    /// Those params, defaults filled in, as in its key.
    pub settings: serde_json::Map<String, serde_json::Value>,
}

impl<'a> StageCtx<'a> {
    /// A context for running a stage outside the engine (tests, benchmarks, other tools):
    /// outputs go under `out_root/<slot>/`, temporary files under `<out_root>.scratch/` (left
    /// to the caller); no memory budget.
    pub fn standalone(
        stage_name: &'a str,
        scene: Option<&'a str>,
        inputs: BTreeMap<&'static str, Input>,
        outputs: &'static [Slot],
        out_root: PathBuf,
    ) -> Self {
        Self {
            stage_name,
            scene,
            scene_prefix: 0,
            inputs,
            outputs,
            scratch: out_root.with_extension("scratch"),
            out_root,
            memory_budget: u64::MAX,
            memory_pool: None,
            progress: Progress::hidden(),
            warnings: Vec::new(),
            comm: None,
            upstream_settings: Vec::new(),
        }
    }
    /// The same context with these upstream settings (tests of stages that record them).
    #[must_use]
    pub fn with_upstream_settings(mut self, settings: Vec<UpstreamSettings>) -> Self {
        self.upstream_settings = settings;
        self
    }
    /// The [`Stage::MODEL_SETTINGS`] of every stage upstream of this job's, nearest first.
    pub fn upstream_settings(&self) -> &[UpstreamSettings] {
        &self.upstream_settings
    }
    /// The same context as one of the ranks `comm` holds (tests of stages that run across
    /// ranks, [`Stage::ranks`]).
    #[must_use]
    pub fn with_comm(mut self, comm: Arc<dyn crate::ranks::Comm>) -> Self {
        self.comm = Some(comm);
        self
    }
    /// The ranks this job runs on: `None` for one process (or a stage that does not run
    /// across ranks), else this rank's transport ([`Stage::ranks`]).
    pub fn comm(&self) -> Option<&Arc<dyn crate::ranks::Comm>> {
        self.comm.as_ref()
    }
    /// The same context with a memory budget of `bytes` (tests of out-of-core paths; a
    /// standalone context has none).
    #[must_use]
    pub fn with_memory_budget(mut self, bytes: u64) -> Self {
        self.memory_budget = bytes;
        self
    }
    /// The bytes this run may hold in memory: its share of the run's budget (`[resources]
    /// memory_mb`, `--memory-mb`) among the jobs running at once, or what was reserved for it
    /// when it was admitted ([`Stage::memory_want`]) where that is more. A stage that needs
    /// more keeps the rest in [`Self::scratch_dir`].
    pub fn memory_budget(&self) -> u64 {
        self.memory_budget
    }
    /// The whole run's memory budget (`[resources] memory_mb`, `--memory-mb`), or this job's
    /// where that is more: the most a job's data may ever take, when it runs alone. A stage
    /// whose data cannot be kept on disk checks its size against this before allocating.
    pub fn run_memory_budget(&self) -> u64 {
        let mut pool = self.memory_pool.as_deref();
        let mut most = self.memory_budget;
        while let Some(p) = pool {
            most = most.max(p.budget);
            pool = p.parent.as_deref();
        }
        most
    }
    /// Claim up to `want` bytes of the run's memory for data this job is about to hold (see
    /// [`MemoryPool`]): all of it while the run's claims stay within its budget, less once
    /// they would not. Without a pool (a standalone context) the grant is at most
    /// [`Self::memory_budget`]; without a budget it is unlimited (`u64::MAX`).
    pub fn claim_memory(&self, want: u64) -> MemoryClaim {
        match &self.memory_pool {
            _ if self.memory_budget == u64::MAX => MemoryClaim {
                pool: None,
                bytes: u64::MAX,
            },
            Some(p) => MemoryClaim {
                pool: Some(Arc::clone(p)),
                bytes: p.take(want),
            },
            None => MemoryClaim {
                pool: None,
                bytes: want.min(self.memory_budget),
            },
        }
    }
    /// A directory for this run's temporary files (created on first call), removed when the
    /// run ends, never part of the artefact.
    ///
    /// # Errors
    /// If it cannot be created.
    pub fn scratch_dir(&self) -> Result<PathBuf, StageError> {
        std::fs::create_dir_all(&self.scratch)
            .map_err(|e| StageError::io("create directory", &self.scratch, e))?;
        Ok(self.scratch.clone())
    }
    /// The stage's instance name in the pipeline (for messages only; never write it into
    /// outputs, since it is not part of the cache key).
    pub fn stage_name(&self) -> &str {
        self.stage_name
    }
    /// The scene this run is for (per-scene stages), or `None` (dataset-wide).
    pub fn scene(&self) -> Option<&str> {
        self.scene
    }
    /// The scene id, for per-scene stages.
    ///
    /// # Errors
    /// When called from a dataset-wide stage.
    pub fn scene_id(&self) -> Result<&str, StageError> {
        self.scene.ok_or_else(|| {
            StageError::Failed("scene_id() called in a dataset-wide stage (this is a bug)".into())
        })
    }
    /// The scene's name within its source: its file name without extension (the scene id
    /// without the `<source>.` of a named source), as the source's own files (labels, a
    /// generator's `rooms.json`) name it.
    ///
    /// # Errors
    /// When called from a dataset-wide stage.
    pub fn scene_name(&self) -> Result<&str, StageError> {
        Ok(&self.scene_id()?[self.scene_prefix..])
    }
    /// The named source the scene comes from (`None` for the dataset's unnamed source).
    ///
    /// # Errors
    /// When called from a dataset-wide stage.
    pub fn scene_source(&self) -> Result<Option<&str>, StageError> {
        let id = self.scene_id()?;
        Ok((self.scene_prefix > 0).then(|| &id[..self.scene_prefix - 1]))
    }
    /// The same context with the scene's id prefixed by its named source (engine and tests).
    #[must_use]
    pub fn with_scene_source_prefix(mut self, len: usize) -> Self {
        self.scene_prefix = len;
        self
    }
    /// The resolved input for `slot`.
    ///
    /// # Errors
    /// If the stage does not declare `slot` or it is not wired.
    pub fn input(&self, slot: &str) -> Result<&Input, StageError> {
        self.inputs
            .get(slot)
            .ok_or_else(|| StageError::UndeclaredSlot(slot.to_owned()))
    }
    /// The input for `slot` if it is wired (for optional slots).
    pub fn input_opt(&self, slot: &str) -> Option<&Input> {
        self.inputs.get(slot)
    }
    /// The directory to write output `slot` into, created on first call.
    ///
    /// # Errors
    /// If the slot is not declared or the directory cannot be created.
    pub fn output_dir(&self, slot: &str) -> Result<PathBuf, StageError> {
        if !self.outputs.iter().any(|s| s.name == slot) {
            return Err(StageError::UndeclaredSlot(slot.to_owned()));
        }
        let dir = self.out_root.join(slot);
        std::fs::create_dir_all(&dir).map_err(|e| StageError::io("create directory", &dir, e))?;
        Ok(dir)
    }
    /// The progress handle for this run.
    pub fn progress(&self) -> &Progress {
        &self.progress
    }
    /// Record a warning: the stage kept going past a partial failure.
    pub fn warn(&mut self, message: impl Into<String>) {
        self.warnings.push(Warning {
            message: message.into(),
        });
    }
    /// The warnings recorded so far.
    pub fn warnings(&self) -> &[Warning] {
        &self.warnings
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The range helpers accept the interval's points, refuse the rest (NaN and infinities
    /// always), and say the interval the way it is written.
    #[test]
    fn param_range_checks_accept_the_interval_and_name_it() {
        use Bound::{Closed, Open, Unbounded};
        let msg = |r: Result<(), ParamError>| r.unwrap_err().to_string();
        assert!(ParamError::check_within("f", 0.0, Closed(0.0), Open(1.0), "").is_ok());
        assert_eq!(
            msg(ParamError::check_within(
                "f",
                1.0,
                Closed(0.0),
                Open(1.0),
                " m"
            )),
            "f: must be in [0, 1) m, got 1.0"
        );
        assert_eq!(
            msg(ParamError::check_within(
                "f",
                0.0,
                Open(0.0),
                Closed(0.5),
                ""
            )),
            "f: must be in (0, 0.5], got 0.0"
        );
        assert!(ParamError::check_within("f", 0.5, Open(0.0), Closed(0.5), "").is_ok());
        assert_eq!(
            msg(ParamError::check_within(
                "f",
                11.0,
                Unbounded,
                Closed(10.0),
                " m"
            )),
            "f: must be <= 10 m, got 11.0"
        );
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(ParamError::check_within("f", bad, Unbounded, Unbounded, "").is_err());
            assert!(ParamError::check_non_negative("f", bad, "").is_err());
        }
        assert!(ParamError::check_positive("f", 1e-300, "").is_ok());
        assert_eq!(
            msg(ParamError::check_positive("beta", 0.0, "")),
            "beta: must be > 0, got 0.0"
        );
        assert_eq!(
            msg(ParamError::check_non_negative("tol", -0.1, " (metres)")),
            "tol: must be >= 0 (metres), got -0.1"
        );
        assert!(ParamError::check_at_least("n", 16u32, 16, "").is_ok());
        assert_eq!(
            msg(ParamError::check_at_least("n", 15u32, 16, " MiB")),
            "n: must be >= 16 MiB, got 15"
        );
        assert_eq!(
            msg(ParamError::check_range("k", 1u32, 2, 100, "")),
            "k: must be in 2..=100, got 1"
        );
    }

    /// Claims get what they ask while the pool has it, less (down to nothing) once it has not,
    /// never more than the budget in all; dropping one gives its bytes back; growing asks again.
    #[test]
    fn claims_stay_within_the_budget_and_are_given_back() {
        let pool = MemoryPool::new(10);
        let ctx = |pool: &Arc<MemoryPool>| StageCtx {
            memory_budget: 5,
            memory_pool: Some(Arc::clone(pool)),
            ..StageCtx::standalone(
                "s",
                None,
                BTreeMap::new(),
                &[],
                PathBuf::from("/nonexistent"),
            )
        };
        let c = ctx(&pool);
        let a = c.claim_memory(6);
        assert_eq!(a.bytes(), 6, "more than the equal share when free");
        let mut b = c.claim_memory(6);
        assert_eq!(b.bytes(), 4);
        let z = c.claim_memory(3);
        assert_eq!(z.bytes(), 0);
        assert_eq!(pool.claimed(), 10);
        drop(a);
        assert_eq!(pool.claimed(), 4);
        assert_eq!(b.grow(5), 5);
        assert_eq!(b.bytes(), 9);
        assert_eq!(b.grow(5), 1);
        drop((b, z));
        assert_eq!(pool.claimed(), 0);
        // A standalone context: at most its budget; without one, unlimited.
        let s = StageCtx::standalone("s", None, BTreeMap::new(), &[], PathBuf::from("/x"));
        assert_eq!(s.claim_memory(7).bytes(), u64::MAX);
        let s = s.with_memory_budget(5);
        assert_eq!(s.claim_memory(7).bytes(), 5);
        assert_eq!(s.claim_memory(3).bytes(), 3);
    }

    /// Admission reserves a job's want when it is free (the whole budget when nothing is
    /// claimed), the job's claims draw from the reservation first and from what the run has
    /// free past it, and every byte goes back to where it came from.
    #[test]
    fn admitted_jobs_claim_from_their_reservation() {
        let pool = MemoryPool::new(10);
        let a = pool.admit(6).expect("free");
        assert_eq!((a.budget(), pool.claimed()), (6, 6));
        assert!(pool.admit(5).is_none(), "5 of 4 free does not fit");
        let b = pool.admit(3).expect("3 of 4 fits");
        let ctx = |r: &Arc<MemoryPool>| StageCtx {
            memory_budget: 5,
            memory_pool: Some(Arc::clone(r)),
            ..StageCtx::standalone("s", None, BTreeMap::new(), &[], PathBuf::from("/x"))
        };
        let ca = ctx(&a);
        let mut first = ca.claim_memory(4);
        assert_eq!((first.bytes(), a.claimed(), pool.claimed()), (4, 4, 9));
        // Past the reservation: its 2 left and the run's 1 free.
        assert_eq!(first.grow(5), 3);
        assert_eq!((a.claimed(), pool.claimed()), (7, 10));
        let none = ca.claim_memory(2);
        assert_eq!(none.bytes(), 0);
        drop(none);
        drop(first);
        assert_eq!(
            (a.claimed(), pool.claimed()),
            (0, 9),
            "the extra byte went back"
        );
        let again = ca.claim_memory(6);
        assert_eq!(
            again.bytes(),
            6,
            "the reservation is kept for the job's next claim"
        );
        drop((again, ca));
        drop(a);
        assert_eq!(pool.claimed(), 3);
        drop(b);
        assert_eq!(pool.claimed(), 0);
        // Nothing claimed: a want past the budget gets all of it; then nothing fits.
        let big = pool.admit(25).expect("alone");
        assert_eq!(big.budget(), 10);
        assert!(
            pool.admit(0).is_some(),
            "a job that claims nothing always starts"
        );
        assert!(pool.admit(1).is_none());
        drop(big);
        assert_eq!(pool.claimed(), 0);
    }
}
