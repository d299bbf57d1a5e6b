//! Pipeline files: loading, `-P` overrides, validation into a [`PipelineSpec`], and error
//! messages that name the file, line and column, TOML path and offending value.
//!
//! Loading happens in two layers, as cargo does with `cargo-util-schemas`: the text is parsed
//! into the raw serde types of [`raw`] (every table denies unknown keys), then each stage's
//! `params` table is parsed into its kind's own typed params, checked by the kind's
//! `from_params`, and the stages are wired into a graph ([`crate::graph`]) that is checked for
//! missing inputs, mismatched slot kinds and cycles. All of it happens before any work.

pub mod raw;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::hint::DidYouMean;
use crate::stage::{BuildError, DynStage, Mode, Registry};

/// Stages one pipeline file may define: a file past this size is a generator gone wrong
/// (one of 120 000 stages kept `affmap` busy for minutes before saying anything).
pub const MAX_STAGES: usize = 10_000;

/// The pipeline-file schema version this engine reads.
pub const PIPELINE_VERSION: u32 = 1;

/// One problem in a pipeline file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    /// The pipeline file.
    pub file: PathBuf,
    /// 1-based line and column of the offending key or value, where known.
    pub line_col: Option<(usize, usize)>,
    /// Dotted TOML path, e.g. `stages.voxels.params.voxel_size_m` (empty for the whole file).
    pub path: String,
    /// What is wrong, with the offending value and any hint.
    pub message: String,
    /// Whether the value came from a `-P` override rather than the file.
    pub from_override: bool,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some((l, c)) = self.line_col {
            write!(f, ":{l}:{c}")?;
        }
        if !self.path.is_empty() {
            write!(f, ": {}", self.path)?;
        }
        write!(f, ": {}", self.message)?;
        if self.from_override {
            write!(f, " (set by -P)")?;
        }
        Ok(())
    }
}

/// Every problem found in a pipeline file (at least one).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

/// Where scenes or labels come from, validated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// Files matched by globs / listed, relative to the pipeline file's directory.
    Files {
        /// The patterns (a plain path is a pattern matching itself).
        patterns: Vec<String>,
        /// Whether it was a `glob` (an empty match is an error either way).
        is_glob: bool,
    },
    /// A dataset-wide stage's output slot.
    Stage {
        /// The stage instance.
        stage: String,
        /// Its output slot.
        slot: String,
    },
}

/// What an input slot is wired to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InputRef {
    /// Another stage's output slot.
    Stage {
        /// The producing stage instance.
        stage: String,
        /// Its output slot.
        slot: String,
    },
    /// `dataset.scenes`.
    Scenes,
    /// `dataset.labels`.
    Labels,
    /// A list of stage outputs (list slots only).
    Many(Vec<InputRef>),
    /// An exported artefact directory outside the store (`{ bundle = "<dir>" }`), keyed by its
    /// content.
    Bundle(PathBuf),
    /// A directory of input files outside the store (`{ dir = "<dir>" }`), keyed by its
    /// content.
    Dir(PathBuf),
}

impl fmt::Display for InputRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Stage { stage, slot } => write!(f, "{stage}.{slot}"),
            Self::Many(v) => {
                let parts: Vec<String> = v.iter().map(ToString::to_string).collect();
                write!(f, "[{}]", parts.join(", "))
            }
            Self::Scenes => f.write_str("dataset.scenes"),
            Self::Labels => f.write_str("dataset.labels"),
            Self::Bundle(p) => write!(f, "{{ bundle = {:?} }}", p.display().to_string()),
            Self::Dir(p) => write!(f, "{{ dir = {:?} }}", p.display().to_string()),
        }
    }
}

/// A validated stage instance.
#[derive(Clone)]
pub struct StageSpec {
    /// Instance name (`[stages.<name>]`).
    pub name: String,
    /// Its kind.
    pub kind: &'static str,
    /// Kind version.
    pub version: u32,
    /// Per-scene or dataset-wide.
    pub mode: Mode,
    /// The configured stage.
    pub stage: Arc<dyn DynStage>,
    /// Params re-serialised canonically, defaults filled in: what goes into the key.
    pub params: serde_json::Value,
    /// Wired inputs by slot.
    pub inputs: BTreeMap<&'static str, InputRef>,
    /// Stage instances this one depends on (directly), sorted.
    pub deps: Vec<String>,
    /// Output slot → export destination (checked: see [`crate::export_dir`]).
    pub export: BTreeMap<String, crate::export_dir::ExportTarget>,
    /// Depth in the graph: 0 for stages with no upstream stage.
    pub level: usize,
    /// A stage cut into parts (`[tasks] split_parts`): its part instances, `<name>@<part>`,
    /// in part order (this spec is then their gather). Empty otherwise.
    pub parts: Vec<String>,
}

impl fmt::Debug for StageSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StageSpec")
            .field("name", &self.name)
            .field("kind", &self.kind)
            .field("params", &self.params)
            .field("inputs", &self.inputs)
            .finish_non_exhaustive()
    }
}

/// The smallest `[resources] memory_mb` accepted.
pub const MIN_MEMORY_MB: u64 = 64;
/// The most tasks `[tasks] scene_batches` cuts a per-scene stage into.
pub const MAX_SCENE_BATCHES: usize = 10_000;
/// The most MPI ranks `[tasks] ranks` asks for.
pub const MAX_RANKS: usize = 65_536;
/// The largest `[resources] memory_mb` (64 TiB: more than any one machine holds, so a larger value is a typo).
pub const MAX_MEMORY_MB: u64 = 64 << 20;

/// The memory budget of a run when `[resources] memory_mb` is not set: half the memory the
/// process may use — the machine's (`MemTotal` of `/proc/meminfo`) or, when less, the lowest
/// limit on its control group and the groups above it (cgroup v2 `memory.max`, v1
/// `memory.limit_in_bytes`, found from `/proc/self/cgroup`: what Slurm's `--mem` and a
/// Kubernetes memory limit set) — 8 GiB where neither can be read.
pub fn default_memory_budget() -> u64 {
    let total = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        t.lines()
            .find_map(|l| l.strip_prefix("MemTotal:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            .map(|kb| kb * 1024)
    });
    let cgroup = std::fs::read_to_string("/proc/self/cgroup")
        .ok()
        .and_then(|t| cgroup_limit(&t, |p| std::fs::read_to_string(p).ok()));
    match (total, cgroup) {
        (Some(t), Some(c)) => t.min(c) / 2,
        (Some(t), None) => t / 2,
        (None, Some(c)) => c / 2,
        (None, None) => 8 << 30,
    }
}

/// The lowest memory limit on the control group named in `proc_self_cgroup` (the text of
/// `/proc/self/cgroup`) and every group above it, reading files with `read`; `None` when none
/// is set ("max") or readable.
fn cgroup_limit(proc_self_cgroup: &str, read: impl Fn(&str) -> Option<String>) -> Option<u64> {
    let mut limits = Vec::new();
    for line in proc_self_cgroup.lines() {
        let mut f = line.splitn(3, ':');
        let (Some(_), Some(controllers), Some(path)) = (f.next(), f.next(), f.next()) else {
            continue;
        };
        let (root, file) = if controllers.is_empty() {
            ("/sys/fs/cgroup", "memory.max")
        } else if controllers.split(',').any(|c| c == "memory") {
            ("/sys/fs/cgroup/memory", "memory.limit_in_bytes")
        } else {
            continue;
        };
        let mut dir = path.trim_end_matches('/').to_owned();
        loop {
            if let Some(v) =
                read(&format!("{root}{dir}/{file}")).and_then(|t| t.trim().parse::<u64>().ok())
            {
                limits.push(v);
            }
            match dir.rfind('/') {
                Some(k) => dir.truncate(k),
                None => break,
            }
        }
    }
    limits.into_iter().min()
}

#[cfg(test)]
mod memory_tests {
    use super::cgroup_limit;

    /// The lowest limit on the path up from the process's group, v2 and v1; "max" is none.
    #[test]
    fn the_cgroup_limit_is_the_lowest_on_the_way_up() {
        let files = |p: &str| -> Option<String> {
            match p {
                "/sys/fs/cgroup/slurm/job_7/memory.max" => Some("max\n".into()),
                "/sys/fs/cgroup/slurm/memory.max" => Some("4294967296\n".into()),
                "/sys/fs/cgroup/memory/kube/pod1/memory.limit_in_bytes" => {
                    Some("1073741824".into())
                }
                _ => None,
            }
        };
        assert_eq!(cgroup_limit("0::/slurm/job_7\n", files), Some(4 << 30));
        assert_eq!(
            cgroup_limit("5:cpu,cpuacct:/kube/pod1\n4:memory:/kube/pod1\n", files),
            Some(1 << 30)
        );
        assert_eq!(cgroup_limit("0::/\n", files), None);
        assert_eq!(cgroup_limit("0::/other\n", files), None);
    }
}

/// A validated pipeline, ready to plan or run.
#[derive(Debug, Clone)]
pub struct PipelineSpec {
    /// The pipeline file as given.
    pub file: PathBuf,
    /// Its directory: relative paths in the file resolve against it.
    pub base_dir: PathBuf,
    /// The pipeline name.
    pub name: String,
    /// The store directory (with `store_url`: the local cache).
    pub store_path: PathBuf,
    /// The object-store URL, when artefacts live on object storage.
    pub store_url: Option<String>,
    /// Tasks per per-scene stage (`[tasks] scene_batches`).
    pub scene_batches: usize,
    /// MPI ranks per task of a stage that shares its work over ranks (`[tasks] ranks`, 1:
    /// none) and the nodes they spread over (`[tasks] nodes`).
    pub ranks: usize,
    /// See [`Self::ranks`].
    pub nodes: Option<usize>,
    /// `[resources] memory_mb`, in bytes (`None`: the default, see [`default_memory_budget`]).
    pub memory_budget: Option<u64>,
    /// The scene sources (one unnamed, or named ones sorted by name).
    pub sources: Vec<SceneSource>,
    /// Stages in a deterministic topological order.
    pub stages: Vec<StageSpec>,
    /// The file with overrides applied and every stage's params completed with defaults.
    pub resolved: toml::Table,
    /// Per stage, the optional params left unset (dotted names): TOML has no "none", so
    /// `resolved` cannot show them and `affmap config show` lists them beside it.
    pub unset: BTreeMap<String, Vec<String>>,
    /// The pipeline file's text as it was read (what provenance records: the file may be
    /// edited while the run goes on).
    pub text: String,
}

/// One scene source of the dataset and its labels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneSource {
    /// `[dataset.scenes.<name>]`'s name; `None` for the one unnamed source
    /// (`[dataset] scenes = …`), whose scene ids are the file names.
    pub name: Option<String>,
    /// Where the scenes come from.
    pub scenes: Source,
    /// Where its labels come from, if its scenes are labelled.
    pub labels: Option<Source>,
}

impl SceneSource {
    /// The id of the scene this source names `stem`: the stem itself for the unnamed source,
    /// `<name>.<stem>` for a named one.
    pub fn scene_id(&self, stem: &str) -> String {
        match &self.name {
            Some(n) => format!("{n}.{stem}"),
            None => stem.to_owned(),
        }
    }
    /// Whether this source's scenes are training and test data: those of a source with labels,
    /// and every scene of the unnamed source (a pipeline with one source and no labels trains
    /// nothing, so the distinction never matters there).
    pub fn labelled(&self) -> bool {
        self.name.is_none() || self.labels.is_some()
    }
}

impl PipelineSpec {
    /// Whether any source has labels (`dataset.labels` can be wired).
    pub fn has_labels(&self) -> bool {
        self.sources.iter().any(|s| s.labels.is_some())
    }
    /// The stages whose outputs are a source's scenes or labels.
    pub fn source_stages(&self) -> impl Iterator<Item = &str> {
        self.sources.iter().flat_map(|s| {
            [Some(&s.scenes), s.labels.as_ref()]
                .into_iter()
                .flatten()
                .filter_map(|x| match x {
                    Source::Stage { stage, .. } => Some(stage.as_str()),
                    Source::Files { .. } => None,
                })
        })
    }
    /// A stage by instance name.
    pub fn stage(&self, name: &str) -> Option<&StageSpec> {
        self.stages.iter().find(|s| s.name == name)
    }
    /// Stage names, in order.
    pub fn stage_names(&self) -> impl Iterator<Item = &str> {
        self.stages.iter().map(|s| s.name.as_str())
    }
    /// The [`crate::Stage::MODEL_SETTINGS`] of every stage upstream of `name`, nearest first.
    pub fn upstream_settings(&self, name: &str) -> Vec<crate::stage::UpstreamSettings> {
        upstream_settings(&self.stages, name)
    }
}

/// See [`PipelineSpec::upstream_settings`].
fn upstream_settings(stages: &[StageSpec], name: &str) -> Vec<crate::stage::UpstreamSettings> {
    upstream_params(stages, name, true)
}

/// Every stage upstream of `name`, nearest first, with its [`crate::Stage::MODEL_SETTINGS`]
/// (`model_only`; stages without any are left out) or with all its params.
fn upstream_params(
    stages: &[StageSpec],
    name: &str,
    model_only: bool,
) -> Vec<crate::stage::UpstreamSettings> {
    let by_name = |n: &str| stages.iter().find(|s| s.name == n);
    let mut seen = std::collections::BTreeSet::new();
    let mut queue: std::collections::VecDeque<&str> = by_name(name)
        .map(|s| s.deps.iter().map(String::as_str).collect())
        .unwrap_or_default();
    let mut out = Vec::new();
    while let Some(n) = queue.pop_front() {
        if !seen.insert(n) {
            continue;
        }
        let Some(s) = by_name(n) else { continue };
        queue.extend(s.deps.iter().map(String::as_str));
        let settings = if model_only {
            let keys = s.stage.model_settings();
            if keys.is_empty() {
                continue;
            }
            keys.iter()
                .filter_map(|k| Some(((*k).to_owned(), s.params.get(*k)?.clone())))
                .collect()
        } else {
            s.params.as_object().cloned().unwrap_or_default()
        };
        out.push(crate::stage::UpstreamSettings {
            kind: s.kind.to_owned(),
            stage: s.name.clone(),
            settings,
        });
    }
    out
}

/// A `-P path=value` override.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// Dotted path, e.g. `stages.voxels.params.voxel_size_m`.
    pub path: Vec<String>,
    /// The value, parsed as a TOML value (a bare word that is not valid TOML is a string).
    pub value: toml::Value,
}

impl fmt::Display for Override {
    /// As given on the command line: `path=value`, the value written as TOML (so it parses
    /// back to the same type).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}={}", self.path.join("."), self.value)
    }
}

impl std::str::FromStr for Override {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (path, value) = s
            .split_once('=')
            .ok_or_else(|| format!("override {s:?} is not of the form path.to.key=value"))?;
        let path: Vec<String> = path
            .trim()
            .split('.')
            .map(|p| p.trim().to_owned())
            .collect();
        if path.iter().any(String::is_empty) {
            return Err(format!("override {s:?} has an empty key in its path"));
        }
        let raw = value.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
        Ok(Self { path, value })
    }
}

/// Maps TOML paths to line/column in the original text.
struct Locator {
    text: String,
    doc: Option<toml_edit::Document<String>>,
}

impl Locator {
    fn new(text: &str) -> Self {
        Self {
            text: text.to_owned(),
            doc: toml_edit::Document::parse(text.to_owned()).ok(),
        }
    }
    /// The span of the key (if `key`) or the value at `path`; where the path does not exist
    /// (a missing key), the span of its deepest existing parent's key.
    fn locate(&self, path: &[&str], key: bool) -> Option<(usize, usize)> {
        let doc = self.doc.as_ref()?;
        let mut item = doc.as_item();
        let mut span = None;
        for (i, seg) in path.iter().enumerate() {
            let Some((k, v)) = item.as_table_like().and_then(|t| t.get_key_value(seg)) else {
                break;
            };
            let last = i + 1 == path.len();
            span = if key || !last {
                k.span().or(v.span())
            } else {
                v.span().or(k.span())
            };
            item = v;
        }
        span.map(|r| self.line_col(r.start))
    }
    fn line_col(&self, offset: usize) -> (usize, usize) {
        let before = &self.text[..offset.min(self.text.len())];
        let line = before.matches('\n').count() + 1;
        let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
        (line, col)
    }
}

struct Ctx<'a> {
    file: &'a Path,
    loc: Locator,
    overridden: Vec<Vec<String>>,
    errors: Vec<ConfigError>,
}

impl Ctx<'_> {
    fn err(&mut self, path: &[&str], key: bool, message: impl Into<String>) {
        let from_override = self.is_overridden(path);
        self.errors.push(ConfigError {
            file: self.file.to_path_buf(),
            line_col: if from_override {
                None
            } else {
                self.loc.locate(path, key)
            },
            path: path.join("."),
            message: message.into(),
            from_override,
        });
    }
    fn is_overridden(&self, path: &[&str]) -> bool {
        self.overridden
            .iter()
            .any(|o| o.len() <= path.len() && o.iter().zip(path).all(|(a, b)| a == b))
    }
    fn into_result<T>(self, v: T) -> Result<T, ConfigErrors> {
        if self.errors.is_empty() {
            Ok(v)
        } else {
            Err(ConfigErrors(self.errors))
        }
    }
}

/// Turn a serde error at `path` into a config error, locating it and adding a did-you-mean
/// hint for unknown keys.
fn serde_error(ctx: &mut Ctx<'_>, base: &[&str], inner_path: &str, message: &str) {
    // toml appends "\nin `table`" to its messages; the path already says where.
    let message = message.lines().next().unwrap_or_default().trim();
    let mut path: Vec<&str> = base.to_vec();
    let inner: Vec<&str> = inner_path
        .split('.')
        .filter(|s| !s.is_empty() && *s != "?" && *s != ".")
        .collect();
    path.extend(inner.iter().copied());
    if let Some(rest) = message.strip_prefix("unknown field `") {
        let name = rest.split('`').next().unwrap_or_default();
        let expected: Vec<&str> = rest
            .split_once("expected")
            .map(|(_, e)| e.split('`').skip(1).step_by(2).collect())
            .unwrap_or_default();
        let hint = DidYouMean::new(name, expected.iter().copied());
        let allowed = if expected.is_empty() {
            "no keys are allowed here".to_owned()
        } else {
            format!("allowed keys: {}", expected.join(", "))
        };
        let mut full = path.clone();
        if full.last() != Some(&name) {
            full.push(name);
        }
        ctx.err(
            &full,
            true,
            format!("unknown key {name:?}{hint} ({allowed})"),
        );
        return;
    }
    if let Some(rest) = message.strip_prefix("missing field `") {
        let name = rest.split('`').next().unwrap_or_default();
        let shown = if path.is_empty() {
            "the file".to_owned()
        } else {
            path.join(".")
        };
        let p = path.clone();
        ctx.err(
            &p,
            true,
            format!("missing required key {name:?} in {shown}"),
        );
        return;
    }
    ctx.err(&path, false, message.to_owned());
}

fn read_text(file: &Path) -> Result<String, ConfigErrors> {
    let fail = |line_col: Option<(usize, usize)>, message: String| {
        ConfigErrors(vec![ConfigError {
            file: file.to_path_buf(),
            line_col,
            path: String::new(),
            message,
            from_override: false,
        }])
    };
    let bytes = std::fs::read(file).map_err(|e| {
        let hint = match e.kind() {
            std::io::ErrorKind::NotFound => " (check the path; pipeline files live in configs/)",
            std::io::ErrorKind::IsADirectory => " (it is a folder: name the .toml file in it)",
            _ => "",
        };
        fail(None, format!("cannot read the pipeline file: {e}{hint}"))
    })?;
    String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let good = &e.as_bytes()[..at];
        let line = good.iter().filter(|&&b| b == b'\n').count() + 1;
        let col = String::from_utf8_lossy(
            &good[good.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1)..],
        )
        .chars()
        .count()
            + 1;
        fail(
            Some((line, col)),
            format!(
                "the pipeline file is not UTF-8 text: byte {at} (0x{:02x}) is not valid UTF-8; \
                 save it as UTF-8",
                e.as_bytes()[at]
            ),
        )
    })
}

fn apply_override(table: &mut toml::Table, o: &Override) -> Result<(), String> {
    let (last, parents) = o.path.split_last().ok_or("empty override path")?;
    let mut t = table;
    for (i, seg) in parents.iter().enumerate() {
        let entry = t
            .entry(seg.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry.as_table_mut().ok_or_else(|| {
            format!(
                "{} is not a table, so it has no key {:?}",
                o.path[..=i].join("."),
                o.path[i + 1]
            )
        })?;
    }
    t.insert(last.clone(), o.value.clone());
    Ok(())
}

/// Load, override and validate a pipeline file.
///
/// # Errors
/// Every problem found, each naming the file, TOML path and value.
pub fn load(
    file: &Path,
    overrides: &[Override],
    registry: &Registry,
) -> Result<PipelineSpec, ConfigErrors> {
    let text = read_text(file)?;
    load_str(file, &text, overrides, registry)
}

/// As [`load`], from text already read.
///
/// # Errors
/// As [`load`].
pub fn load_str(
    file: &Path,
    text: &str,
    overrides: &[Override],
    registry: &Registry,
) -> Result<PipelineSpec, ConfigErrors> {
    let mut ctx = Ctx {
        file,
        loc: Locator::new(text),
        overridden: overrides.iter().map(|o| o.path.clone()).collect(),
        errors: vec![],
    };
    let mut table: toml::Table = match toml::from_str(text) {
        Ok(t) => t,
        Err(e) => {
            let line_col = e.span().map(|s| ctx.loc.line_col(s.start));
            let msg = e.message().trim().to_owned();
            return Err(ConfigErrors(vec![ConfigError {
                file: file.to_path_buf(),
                line_col,
                path: String::new(),
                message: format!("invalid TOML: {msg}"),
                from_override: false,
            }]));
        }
    };
    for o in overrides {
        // `-P stages.<name>.…` sets a key of a stage the file has; a misspelt name would
        // otherwise create a stage with no kind, and the error would point at the file.
        if let [first, name, ..] = o.path.as_slice()
            && first == "stages"
        {
            let stages = table.get("stages").and_then(toml::Value::as_table);
            if !stages.is_some_and(|t| t.contains_key(name)) {
                let names: Vec<&str> = stages
                    .map(|t| t.keys().map(String::as_str).collect())
                    .unwrap_or_default();
                let hint = DidYouMean::new(name, names.iter().copied());
                ctx.errors.push(ConfigError {
                    file: file.to_path_buf(),
                    line_col: None,
                    path: o.path.join("."),
                    message: format!(
                        "-P {o}: the file has no stage {name:?}{hint} (stages: {}); -P sets keys \
                         of the stages the file defines",
                        names.join(", ")
                    ),
                    from_override: false,
                });
                continue;
            }
        }
        if let Err(msg) = apply_override(&mut table, o) {
            let p: Vec<&str> = o.path.iter().map(String::as_str).collect();
            ctx.err(&p, false, msg);
        }
    }
    if !ctx.errors.is_empty() {
        return Err(ConfigErrors(ctx.errors));
    }
    let raw: raw::PipelineToml =
        match serde_path_to_error::deserialize(toml::Value::Table(table.clone())) {
            Ok(r) => r,
            Err(e) => {
                let path = e.path().to_string();
                let message = e.into_inner().to_string();
                serde_error(&mut ctx, &[], &path, message.trim());
                return Err(ConfigErrors(ctx.errors));
            }
        };
    if raw.stages.len() > MAX_STAGES {
        ctx.err(
            &["stages"],
            true,
            format!(
                "the file defines {} stages; a pipeline may have at most {MAX_STAGES} (split it \
                 into several pipeline files sharing one store)",
                raw.stages.len()
            ),
        );
        return Err(ConfigErrors(ctx.errors));
    }
    if raw.version != PIPELINE_VERSION {
        ctx.err(
            &["version"],
            false,
            format!(
                "unsupported pipeline file version {}; this affmap reads version {PIPELINE_VERSION}",
                raw.version
            ),
        );
    }
    let base_dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let name = raw.name.clone().unwrap_or_else(|| {
        file.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    });
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        ctx.err(
            &["name"],
            false,
            format!(
                "pipeline name {name:?} must be non-empty and use only letters, digits, - and _"
            ),
        );
    }
    let store_path = base_dir.join(raw.store.path.as_deref().unwrap_or(".affmap/store"));
    let store_url = raw.store.url.clone();
    if let Some(u) = &store_url
        && !crate::cache::remote::is_url(u)
    {
        ctx.err(
            &["store", "url"],
            false,
            format!(
                "store.url {u:?} is not a URL: use s3://bucket/prefix, gs://, az:// or \
                 file:///dir (a directory goes in store.path)"
            ),
        );
    }
    let memory_budget = raw.resources.memory_mb.map(|mb| mb.saturating_mul(1 << 20));
    if raw.resources.memory_mb.is_some_and(|mb| mb < MIN_MEMORY_MB) {
        ctx.err(
            &["resources", "memory_mb"],
            false,
            format!(
                "must be at least {MIN_MEMORY_MB} (MiB: what a run needs for its own buffers), \
                 got {}",
                raw.resources.memory_mb.unwrap_or(0)
            ),
        );
    }
    if raw.resources.memory_mb.is_some_and(|mb| mb > MAX_MEMORY_MB) {
        ctx.err(
            &["resources", "memory_mb"],
            false,
            format!(
                "must be at most {MAX_MEMORY_MB} (MiB, 64 TiB: the budget bounds what the \
                 stages allocate, so it must be memory the machine has), got {}",
                raw.resources.memory_mb.unwrap_or(0)
            ),
        );
    }
    let scene_batches = raw.tasks.scene_batches.unwrap_or(4) as usize;
    if scene_batches == 0 || scene_batches > MAX_SCENE_BATCHES {
        ctx.err(
            &["tasks", "scene_batches"],
            false,
            format!(
                "tasks.scene_batches must be between 1 and {MAX_SCENE_BATCHES} (tasks per \
                 per-scene stage; a scene is never cut, so more tasks than scenes only idle), \
                 got {scene_batches}"
            ),
        );
    }

    let ranks = raw.tasks.ranks.unwrap_or(1) as usize;
    let nodes = raw.tasks.nodes.map(|n| n as usize);
    if ranks == 0 || ranks > MAX_RANKS {
        ctx.err(
            &["tasks", "ranks"],
            false,
            format!(
                "tasks.ranks must be between 1 and {MAX_RANKS} (1: one process per task), got \
                 {ranks}"
            ),
        );
    }
    if let Some(n) = nodes
        && (n == 0 || n > ranks.max(1))
    {
        ctx.err(
            &["tasks", "nodes"],
            false,
            format!(
                "tasks.nodes must be between 1 and tasks.ranks ({ranks}), got {n}: each node \
                 runs at least one rank"
            ),
        );
    }

    let sources = scene_sources(&mut ctx, &raw.dataset);

    // Build every stage's typed params.
    let mut built: Vec<crate::graph::Built<'_>> = Vec::new();
    let mut resolved = table;
    let mut unset: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for (sname, st) in &raw.stages {
        if sname == "dataset" {
            ctx.err(
                &["stages", sname],
                true,
                "the stage name \"dataset\" is reserved".to_owned(),
            );
            continue;
        }
        if !sname
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            ctx.err(
                &["stages", sname],
                true,
                format!("stage name {sname:?} must use only letters, digits, - and _"),
            );
            continue;
        }
        let Some(entry) = registry.get(&st.kind) else {
            let hint = DidYouMean::new(&st.kind, registry.kind_names());
            let known: Vec<&str> = registry.kind_names().collect();
            ctx.err(
                &["stages", sname, "kind"],
                false,
                format!(
                    "unknown stage kind {:?}{hint} (known kinds: {})",
                    st.kind,
                    known.join(", ")
                ),
            );
            continue;
        };
        let params = st
            .params
            .clone()
            .unwrap_or_else(|| toml::Value::Table(toml::Table::new()));
        match entry.build(params) {
            Ok((stage, json)) => {
                let mut shown = json.clone();
                let mut none = Vec::new();
                strip_nulls(&mut shown, "", &mut none);
                if !none.is_empty() {
                    unset.insert(sname.clone(), none);
                }
                if let Some(t) = resolved
                    .get_mut("stages")
                    .and_then(|s| s.get_mut(sname.as_str()))
                    .and_then(toml::Value::as_table_mut)
                    && let Ok(v) = toml::Value::try_from(&shown)
                {
                    t.insert("params".into(), v);
                }
                built.push((sname.clone(), st, entry.kind, stage, json));
            }
            Err(BuildError::Parse { path, message }) => {
                serde_error(
                    &mut ctx,
                    &["stages", sname, "params"],
                    &path,
                    message.trim(),
                );
            }
            Err(BuildError::Param(p)) => {
                let mut path = vec!["stages", sname.as_str(), "params"];
                path.extend(p.field.split('.'));
                ctx.err(&path, false, format!("{}, got {}", p.constraint, p.value));
            }
        }
    }
    if !ctx.errors.is_empty() {
        return Err(ConfigErrors(ctx.errors));
    }
    let stages = crate::graph::wire(
        &mut GraphCtx { inner: &mut ctx },
        built,
        &sources,
        &base_dir,
        &name,
        raw.tasks.split_parts.unwrap_or(false),
    );
    check_exports(&mut ctx, &stages, &base_dir, &store_path, &sources);
    check_bundles(&mut ctx, &stages);
    for s in &stages {
        if let Err(e) = s
            .stage
            .check_upstream(&upstream_params(&stages, &s.name, false))
        {
            let mut path = vec!["stages", s.name.as_str(), "params"];
            path.extend(e.field.split('.'));
            ctx.err(&path, false, format!("{}, got {}", e.constraint, e.value));
        }
    }
    let spec = PipelineSpec {
        file: file.to_path_buf(),
        base_dir,
        name,
        store_path,
        store_url,
        scene_batches,
        ranks,
        nodes,
        memory_budget,
        sources,
        stages,
        resolved,
        unset,
        text: text.to_owned(),
    };
    ctx.into_result(spec)
}

/// Remove the `null`s (unset optional params) from `v`'s objects, recording their dotted
/// names under `prefix` in `out`.
fn strip_nulls(v: &mut serde_json::Value, prefix: &str, out: &mut Vec<String>) {
    if let serde_json::Value::Object(m) = v {
        m.retain(|k, x| {
            if x.is_null() {
                out.push(format!("{prefix}{k}"));
                false
            } else {
                true
            }
        });
        for (k, x) in m.iter_mut() {
            strip_nulls(x, &format!("{prefix}{k}."), out);
        }
    }
}

/// A model bundle taken as an input records the [`crate::Stage::MODEL_SETTINGS`] of the stages
/// upstream of the models it holds (`settings` in its `bundle.json`); this pipeline's stages of
/// those kinds upstream of the input must set them the same, or its models would score
/// features unlike those they were trained on. Checked here so that nothing is featurised
/// first. An unreadable `bundle.json` is left to the stage that reads it.
fn check_bundles(ctx: &mut Ctx<'_>, stages: &[StageSpec]) {
    for s in stages {
        for (slot, r) in &s.inputs {
            let InputRef::Bundle(dir) = r else { continue };
            let file = dir.join("bundle.json");
            let Some(bundle) = std::fs::read(&file)
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            else {
                continue;
            };
            let Some(recorded) = bundle.get("settings").and_then(|v| {
                serde_json::from_value::<Vec<crate::stage::UpstreamSettings>>(v.clone()).ok()
            }) else {
                ctx.err(
                    &["stages", &s.name, "inputs", slot],
                    false,
                    format!(
                        "{} records no settings of the stages its models' features came from \
                         (an affmap before this one exported it), so they cannot be checked \
                         against this pipeline's before featurising: export the bundle again",
                        file.display()
                    ),
                );
                continue;
            };
            for mine in upstream_settings(stages, &s.name) {
                let theirs: Vec<&crate::stage::UpstreamSettings> =
                    recorded.iter().filter(|r| r.kind == mine.kind).collect();
                if theirs.is_empty() || theirs.iter().any(|t| same_settings(t, &mine)) {
                    continue;
                }
                let t = theirs[0];
                let Some((key, want)) = t
                    .settings
                    .iter()
                    .find(|(k, v)| mine.settings.get(*k) != Some(*v))
                else {
                    continue;
                };
                let got = mine
                    .settings
                    .get(key)
                    .map_or_else(|| "unset".to_owned(), ToString::to_string);
                ctx.err(
                    &["stages", &mine.stage, "params", key],
                    false,
                    format!(
                        "is {got}, but the model bundle {} (stages.{}.inputs.{slot}) was trained \
                         on features whose {} stage ({:?}) had {key} = {want}: its models would \
                         score other features than they learnt. Set {key} = {want} here, or map \
                         with a bundle trained with this setting",
                        dir.display(),
                        s.name,
                        t.kind,
                        t.stage
                    ),
                );
            }
        }
    }
}

/// Whether `mine` sets every setting `theirs` records as it does.
fn same_settings(
    theirs: &crate::stage::UpstreamSettings,
    mine: &crate::stage::UpstreamSettings,
) -> bool {
    theirs
        .settings
        .iter()
        .all(|(k, v)| mine.settings.get(k) == Some(v))
}

/// Export destinations that could touch a user's files are config errors (see
/// [`crate::export_dir`]).
fn check_exports(
    ctx: &mut Ctx<'_>,
    stages: &[StageSpec],
    base_dir: &Path,
    store_path: &Path,
    sources: &[SceneSource],
) {
    // Bundle inputs are folders of input files too: an export must not replace them.
    let bundles: Vec<(String, Source)> = stages
        .iter()
        .flat_map(|s| {
            s.inputs.iter().filter_map(move |(slot, r)| match r {
                InputRef::Bundle(dir) => Some((
                    format!("stages.{}.inputs.{slot}", s.name),
                    Source::Files {
                        patterns: vec![dir.join("bundle.json").to_string_lossy().into_owned()],
                        is_glob: false,
                    },
                )),
                InputRef::Dir(dir) => Some((
                    format!("stages.{}.inputs.{slot}", s.name),
                    Source::Files {
                        patterns: vec![dir.join("*").to_string_lossy().into_owned()],
                        is_glob: true,
                    },
                )),
                _ => None,
            })
        })
        .collect();
    // Each input folder by the key that names it.
    let named: Vec<(String, &Source)> = sources
        .iter()
        .flat_map(|s| {
            let base = match &s.name {
                Some(n) => format!("dataset.scenes.{n}"),
                None => "dataset.scenes".to_owned(),
            };
            let labels = match &s.name {
                Some(n) => format!("dataset.scenes.{n}.labels"),
                None => "dataset.labels".to_owned(),
            };
            [(base, Some(&s.scenes)), (labels, s.labels.as_ref())]
                .into_iter()
                .filter_map(|(w, x)| x.map(|x| (w, x)))
        })
        .chain(bundles.iter().map(|(w, s)| (w.clone(), s)))
        .collect();
    let sources: Vec<(&str, &Source)> = named.iter().map(|(w, s)| (w.as_str(), *s)).collect();
    let exports: Vec<(&str, &str, &crate::export_dir::ExportTarget)> = stages
        .iter()
        .flat_map(|s| {
            s.export
                .iter()
                .map(move |(slot, t)| (s.name.as_str(), slot.as_str(), t))
        })
        .collect();
    let file = ctx.file.to_path_buf();
    for (stage, slot, msg) in
        crate::export_dir::check_destinations(&file, base_dir, store_path, &sources, &exports)
    {
        ctx.err(&["stages", &stage, "export", &slot], false, msg);
    }
}

/// The dataset's scene sources, validated: one unnamed source, or named ones (sorted by name)
/// with their labels. Problems go to `ctx` (the result is then meaningless).
fn scene_sources(ctx: &mut Ctx<'_>, d: &raw::DatasetToml) -> Vec<SceneSource> {
    let scenes = match raw::ScenesToml::from_value(&d.scenes) {
        Ok(s) => s,
        Err((path, message)) => {
            serde_error(ctx, &["dataset", "scenes"], &path, &message);
            return Vec::new();
        }
    };
    match &scenes {
        raw::ScenesToml::One(s) => {
            let scenes = source(ctx, &["dataset", "scenes"], s);
            let labels = d
                .labels
                .as_ref()
                .and_then(|l| source(ctx, &["dataset", "labels"], l));
            scenes
                .map(|scenes| {
                    vec![SceneSource {
                        name: None,
                        scenes,
                        labels,
                    }]
                })
                .unwrap_or_default()
        }
        raw::ScenesToml::Named(named) => {
            if d.labels.is_some() {
                ctx.err(
                    &["dataset", "labels"],
                    true,
                    "with named scene sources, labels belong to the source they label: move \
                     them into its table ([dataset.scenes.<name>] labels = { … }); a source \
                     without labels is mapped but not trained on",
                );
            }
            if named.is_empty() {
                ctx.err(
                    &["dataset", "scenes"],
                    true,
                    "the dataset has no scene source: give one ({ glob = \"…\" }) or named ones \
                     ([dataset.scenes.<name>])",
                );
            }
            let mut out = Vec::new();
            for (name, n) in named {
                let path = ["dataset", "scenes", name.as_str()];
                if name.is_empty()
                    || !name
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
                {
                    ctx.err(
                        &path,
                        true,
                        format!(
                            "scene source name {name:?} must be non-empty and use only letters, \
                             digits, - and _ (it starts the ids of its scenes: \
                             \"{name}.<file name>\")"
                        ),
                    );
                    continue;
                }
                let scenes = source(ctx, &path, &n.source());
                let lpath = ["dataset", "scenes", name.as_str(), "labels"];
                let labels = n.labels.as_ref().and_then(|l| source(ctx, &lpath, l));
                if let Some(scenes) = scenes {
                    out.push(SceneSource {
                        name: Some(name.clone()),
                        scenes,
                        labels,
                    });
                }
            }
            out
        }
    }
}

fn source(ctx: &mut Ctx<'_>, path: &[&str], s: &raw::SourceToml) -> Option<Source> {
    let with = |k: &'static str| -> Vec<&str> {
        let mut p = path.to_vec();
        p.push(k);
        p
    };
    let set = [s.glob.is_some(), s.files.is_some(), s.stage.is_some()];
    if set.iter().filter(|b| **b).count() != 1 {
        ctx.err(
            path,
            true,
            "give exactly one of glob = \"…\", files = [\"…\"] or stage = \"<stage>.<slot>\"",
        );
        return None;
    }
    if let Some(g) = &s.glob {
        if let Err(e) = glob::Pattern::new(g) {
            ctx.err(&with("glob"), false, format!("invalid glob {g:?}: {e}"));
            return None;
        }
        return Some(Source::Files {
            patterns: vec![g.clone()],
            is_glob: true,
        });
    }
    if let Some(f) = &s.files {
        if f.is_empty() {
            ctx.err(&with("files"), false, "the file list is empty");
            return None;
        }
        return Some(Source::Files {
            patterns: f.clone(),
            is_glob: false,
        });
    }
    let st = s.stage.as_deref().unwrap_or_default();
    match st.split_once('.') {
        Some((stage, slot)) if !stage.is_empty() && !slot.is_empty() => Some(Source::Stage {
            stage: stage.to_owned(),
            slot: slot.to_owned(),
        }),
        _ => {
            ctx.err(
                &with("stage"),
                false,
                format!("expected \"<stage>.<slot>\", got {st:?}"),
            );
            None
        }
    }
}

/// The error sink the graph builder reports into.
pub struct GraphCtx<'a, 'b> {
    inner: &'a mut Ctx<'b>,
}

impl GraphCtx<'_, '_> {
    /// Report a problem at `path` (the key itself when `key`).
    pub fn err(&mut self, path: &[&str], key: bool, message: impl Into<String>) {
        self.inner.err(path, key, message);
    }
    /// Whether any problem was reported.
    pub fn has_errors(&self) -> bool {
        !self.inner.errors.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::Override;

    #[test]
    fn overrides_print_back_as_they_parse() {
        for given in [
            "stages.voxels.params.voxel_size_m=0.05",
            "stages.rooms.params.rooms=3",
            "stages.x.params.name=plain word",
            "stages.x.params.flag=true",
            "stages.x.params.grid=[0.1, 1.0]",
        ] {
            let o: Override = given.parse().unwrap();
            let again: Override = o.to_string().parse().unwrap();
            assert_eq!(o, again, "{given} → {o}");
        }
        let o: Override = "a.b=plain word".parse().unwrap();
        assert_eq!(o.to_string(), "a.b=\"plain word\"");
    }
}
