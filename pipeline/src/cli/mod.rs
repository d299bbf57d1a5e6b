//! The `affmap` command line as a library: the binary in `stages` calls [`main`] with its
//! registry (and any extra subcommands its stage kinds bring, such as `affmap synth`).
//!
//! Exit codes: 0 success (also when everything was cached), 1 a stage failed, 2 a usage or
//! configuration error, 3 the store is locked by another run and `--no-wait` was given;
//! for `run-task` also 4 an input artefact of the task is not in the store (run the task that
//! makes it first; retrying later can succeed) and 65 a permanent failure (bad input data or
//! a bug: a scheduler should not retry it).

use std::collections::BTreeSet;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, CommandFactory as _, FromArgMatches as _, Parser, Subcommand, ValueEnum};

use crate::cache::remote::{RemoteStore, is_url};
use crate::cache::store::{LocalStore, Store, Verify};
use crate::config::{self, Override, PipelineSpec};
use crate::runner::{Engine, JobStatus, RunError, RunOptions, RunReport};
use crate::stage::Registry;

mod cluster;
mod config_cmd;
mod gc;
mod plan;
mod run;
mod run_task;
mod status;

/// Exit code: a stage failed.
pub const EXIT_FAILED: u8 = 1;
/// Exit code: usage or configuration error.
pub const EXIT_USAGE: u8 = 2;
/// Exit code: the store is locked and `--no-wait` was given.
pub const EXIT_LOCKED: u8 = 3;
/// Exit code (`run-task`): an input artefact of the task is not in the store.
pub const EXIT_MISSING_INPUT: u8 = 4;
/// Exit code (`run-task`): the task failed permanently (bad data, a bug); do not retry.
pub const EXIT_PERMANENT: u8 = 65;

/// affmap: learn from 3-D scans of rooms where a person could sit or stand to relax or work
/// (spatial affordance maps), with cached, reproducible pipelines and benchmark reports.
#[derive(Debug, Parser)]
#[command(name = "affmap", version, propagate_version = true)]
struct Cli {
    /// Only print errors (no progress bars, no log lines).
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a pipeline: reuse cached artefacts, run what is missing (try `affmap run
    /// configs/demo.toml`: the demo, with its report in reports/demo/).
    Run(RunArgs),
    /// Print the stage graph with each stage's key and cache state.
    Plan(PlanArgs),
    /// Say, per stage and scene, whether it is fresh or stale (and why, with --why).
    Status(StatusArgs),
    /// Pipeline-file commands.
    #[command(subcommand)]
    Config(ConfigCmd),
    /// Remove artefacts that no given pipeline file references.
    Gc(GcArgs),
    /// Run one task of the task plan (`plan --tasks`): for cluster job arrays.
    RunTask(RunTaskArgs),
    /// Write a cluster job definition that runs the pipeline task by task.
    Export(ExportArgs),
}

#[derive(Debug, Args)]
struct Common {
    /// The pipeline file (TOML).
    file: PathBuf,
    /// Override a value, typed like the file: -P stages.voxels.params.voxel_size_m=0.05
    #[arg(short = 'P', value_name = "PATH=VALUE")]
    set: Vec<Override>,
    /// Use this artefact store instead of the file's [store]: a directory, or an object-store
    /// URL (s3://bucket/prefix, gs://…, az://…, file:///dir).
    #[arg(long, value_name = "DIR|URL")]
    store: Option<String>,
    /// With an object store: the local cache directory (default: the file's [store] path).
    #[arg(long, value_name = "DIR")]
    cache_dir: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct RunTaskArgs {
    #[command(flatten)]
    common: Common,
    /// The task: its index in `plan --tasks`, or with --stage its batch within that stage.
    /// Default: $SLURM_ARRAY_TASK_ID, $JOB_COMPLETION_INDEX or $AWS_BATCH_JOB_ARRAY_INDEX.
    #[arg(long)]
    index: Option<usize>,
    /// Count the index within this stage's tasks (a job array per stage).
    #[arg(long, value_name = "STAGE")]
    stage: Option<String>,
    /// Threads per job, 0 to 1024 (0, the default: one per core; jobs in flight at once each
    /// have their own).
    #[arg(short, long, default_value_t = 0, value_parser = parse_jobs)]
    jobs: usize,
    /// Memory budget in MiB, shared among the jobs running at once (default: the pipeline's
    /// `[resources] memory_mb`, else half the machine's memory).
    #[arg(long, value_name = "MIB", value_parser = clap::value_parser!(u64).range(64..=crate::config::MAX_MEMORY_MB))]
    memory_mb: Option<u64>,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    json: bool,
    /// If inputs are missing, poll for them this long (seconds) before giving up with exit 4
    /// (for schedulers without dependencies, such as Kubernetes Indexed Jobs).
    #[arg(long, value_name = "SECS", default_value_t = 0)]
    wait_for_inputs: u64,
    /// Check cached artefacts' content hashes, not just their sizes, before reusing them, and
    /// read every source file again instead of trusting the (path, size, mtime) hash memo;
    /// says which sources had changed unseen. See docs/store.md for what this proves.
    #[arg(long)]
    verify: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ExportTarget {
    /// A Slurm submit script: a job array per per-scene stage, afterok dependencies.
    Slurm,
    /// Kubernetes Indexed Jobs (one per stage), with a ConfigMap holding the pipeline file.
    K8s,
}

#[derive(Debug, Args)]
struct ExportArgs {
    /// What to write.
    target: ExportTarget,
    #[command(flatten)]
    common: Common,
    /// Where to write it (default: stdout).
    #[arg(short, long, value_name = "FILE")]
    output: Option<PathBuf>,
    /// The affmap binary the jobs run (default: this one; Kubernetes: `affmap` on the image's
    /// PATH).
    #[arg(long, value_name = "PATH")]
    affmap: Option<String>,
    /// Slurm: an extra sbatch option for every job (repeatable), e.g. --sbatch-arg=--partition=gpu.
    #[arg(long, value_name = "OPT", allow_hyphen_values = true)]
    sbatch_arg: Vec<String>,
    /// Slurm: directory for job logs (default: <pipeline dir>/.affmap/slurm).
    #[arg(long, value_name = "DIR")]
    log_dir: Option<PathBuf>,
    /// Kubernetes: the container image with affmap and the pipeline's data files.
    #[arg(long, default_value = "affmap:latest")]
    image: String,
    /// Kubernetes: the directory in the image the pipeline's relative paths resolve against.
    #[arg(long, default_value = "/opt/affmap")]
    workdir: String,
    /// Kubernetes: a Secret whose keys become environment variables (store credentials).
    #[arg(long, value_name = "NAME")]
    env_secret: Option<String>,
}

#[derive(Debug, Args)]
struct RunArgs {
    #[command(flatten)]
    common: Common,
    /// Threads per job, 0 to 1024 (0, the default: one per core; jobs in flight at once each
    /// have their own).
    #[arg(short, long, default_value_t = 0, value_parser = parse_jobs)]
    jobs: usize,
    /// Memory budget in MiB, shared among the jobs running at once (default: the pipeline's
    /// `[resources] memory_mb`, else half the machine's memory).
    #[arg(long, value_name = "MIB", value_parser = clap::value_parser!(u64).range(64..=crate::config::MAX_MEMORY_MB))]
    memory_mb: Option<u64>,
    /// Re-run this stage even if cached (repeatable).
    #[arg(long, value_name = "STAGE")]
    force: Vec<String>,
    /// Show what would run, run nothing.
    #[arg(long)]
    dry_run: bool,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    json: bool,
    /// Fail at once (exit 3) if another run holds the store's lock.
    #[arg(long)]
    no_wait: bool,
    /// Check cached artefacts' content hashes, not just their sizes, before reusing them, and
    /// read every source file again instead of trusting the (path, size, mtime) hash memo;
    /// says which sources had changed unseen. See docs/store.md for what this proves.
    #[arg(long)]
    verify: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum PlanFormat {
    Text,
    Json,
    Dot,
}

#[derive(Debug, Args)]
struct PlanArgs {
    #[command(flatten)]
    common: Common,
    /// Output format.
    #[arg(long, value_enum, default_value_t = PlanFormat::Text)]
    format: PlanFormat,
    /// List the independent tasks (stage × scene batch) with keys and dependencies, as
    /// `run-task` and `export` number them.
    #[arg(long)]
    tasks: bool,
}

#[derive(Debug, Args)]
struct StatusArgs {
    #[command(flatten)]
    common: Common,
    /// Explain every stale job: which param changed from what to what, which input changed.
    #[arg(long)]
    why: bool,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
enum ConfigCmd {
    /// Print the resolved config (defaults filled in) and each stage's key.
    Show(Common),
}

#[derive(Debug, Args)]
struct GcArgs {
    /// The pipeline files whose artefacts are kept.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Use this artefact store (directory or URL) instead of the first file's [store].
    #[arg(long, value_name = "DIR|URL")]
    store: Option<String>,
    /// With an object store: the local cache directory.
    #[arg(long, value_name = "DIR")]
    cache_dir: Option<PathBuf>,
    /// List what would be removed, remove nothing.
    #[arg(long)]
    dry_run: bool,
    /// Remove what is not keyed now even where gc cannot tell what a pipeline would still
    /// reuse (stages whose keys wait on a generator's output that is not in the store).
    #[arg(long)]
    force: bool,
}

/// The most threads per job `-j` takes: far above any machine's cores, low enough that a
/// slip of the keyboard (`-j 100000`) is an error rather than minutes spent starting threads.
pub const MAX_JOBS: usize = 1024;

fn parse_jobs(s: &str) -> Result<usize, String> {
    let n: usize = s
        .parse()
        .map_err(|_| format!("{s:?} is not a whole number of threads"))?;
    if n > MAX_JOBS {
        return Err(format!(
            "{n} threads per job is more than the {MAX_JOBS} affmap allows (0 means one per core)"
        ));
    }
    Ok(n)
}

/// An extra subcommand contributed by the stages crate.
pub struct Extension {
    /// Its clap definition (name, args).
    pub command: clap::Command,
    /// Runs it.
    pub handler: fn(&clap::ArgMatches) -> ExitCode,
}

/// Set up logging: `RUST_LOG` wins; otherwise errors only with `-q`, warnings while progress
/// bars are drawn, info lines when stderr is not a terminal (cron, CI).
fn init_logging(quiet: bool) {
    use std::io::IsTerminal as _;
    let default = if quiet {
        "error"
    } else if std::io::stderr().is_terminal() {
        "warn"
    } else {
        "info"
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(crate::progress::make_log_writer)
        .try_init();
}

/// Entry point of the `affmap` binary.
pub fn main(registry: Registry, extensions: Vec<Extension>) -> ExitCode {
    main_from(registry, extensions, std::env::args_os())
}

/// As [`main`], with explicit arguments.
pub fn main_from(
    registry: Registry,
    extensions: Vec<Extension>,
    args: impl IntoIterator<Item = std::ffi::OsString>,
) -> ExitCode {
    let mut cmd = Cli::command();
    for e in &extensions {
        cmd = cmd.subcommand(e.command.clone());
    }
    let matches = match cmd.try_get_matches_from(args) {
        Ok(m) => m,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_USAGE } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    init_logging(matches.get_flag("quiet"));
    crate::interrupt::install();
    if let Some((name, sub)) = matches.subcommand()
        && let Some(ext) = extensions.iter().find(|e| e.command.get_name() == name)
    {
        return (ext.handler)(sub);
    }
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(EXIT_USAGE);
        }
    };
    match dispatch(&registry, cli) {
        Ok(code) => code,
        Err(Fail::Usage(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::from(EXIT_USAGE)
        }
        Err(Fail::Locked(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::from(EXIT_LOCKED)
        }
        Err(Fail::Other(msg)) => {
            eprintln!("error: {}", crate::interrupt::explain_file_too_large(msg));
            ExitCode::from(EXIT_FAILED)
        }
        Err(Fail::BrokenPipe) => ExitCode::SUCCESS,
    }
}

enum Fail {
    Usage(String),
    Locked(String),
    Other(String),
    BrokenPipe,
}

impl From<RunError> for Fail {
    fn from(e: RunError) -> Self {
        match e {
            RunError::Cache(crate::cache::CacheError::Locked { .. }) => Fail::Locked(e.to_string()),
            RunError::UnknownStage { .. }
            | RunError::Dataset(_)
            | RunError::Cache(
                crate::cache::CacheError::NotAStore { .. } | crate::cache::CacheError::Link { .. },
            ) => Fail::Usage(e.to_string()),
            other => Fail::Other(other.to_string()),
        }
    }
}

impl From<std::io::Error> for Fail {
    fn from(e: std::io::Error) -> Self {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            Fail::BrokenPipe
        } else {
            Fail::Other(format!("cannot write output: {e}"))
        }
    }
}

fn load(registry: &Registry, c: &Common) -> Result<PipelineSpec, Fail> {
    let mut spec =
        config::load(&c.file, &c.set, registry).map_err(|e| Fail::Usage(e.to_string()))?;
    if let Some(s) = &c.store {
        if is_url(s) {
            spec.store_url = Some(s.clone());
        } else {
            spec.store_path = PathBuf::from(s);
            spec.store_url = None;
        }
    }
    if let Some(d) = &c.cache_dir {
        spec.store_path.clone_from(d);
    }
    Ok(spec)
}

/// The pipeline file `file` (with `overrides`, and `store` instead of its `[store]` when
/// given), loaded and checked as `affmap run` loads it: for tools that read a pipeline's
/// artefacts or inputs (`affmap label`).
///
/// # Errors
/// A config error, as `affmap run` reports it.
pub fn load_spec(
    registry: &Registry,
    file: &std::path::Path,
    overrides: &[Override],
    store: Option<&str>,
) -> Result<PipelineSpec, String> {
    let common = Common {
        file: file.to_path_buf(),
        set: overrides.to_vec(),
        store: store.map(str::to_owned),
        cache_dir: None,
    };
    load(registry, &common).map_err(|f| match f {
        Fail::Usage(m) | Fail::Locked(m) | Fail::Other(m) => m,
        Fail::BrokenPipe => "broken pipe".to_owned(),
    })
}

/// A labelled scene source's label files, as a label editor edits them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelFiles {
    /// The source's name (`None` for the unnamed source).
    pub source: Option<String>,
    /// What the source puts before its scenes' names to make their ids (`""` or `<name>.`).
    pub prefix: String,
    /// Its Parquet label files: those a glob matches, or those listed (a listed file that does
    /// not exist yet is included: an editor creates it).
    pub files: Vec<PathBuf>,
}

/// The Parquet label files of every labelled source of `spec`, resolved as a run resolves them
/// (relative to the pipeline file's directory).
///
/// # Errors
/// A source whose labels a stage writes (an editor cannot edit them: the message says how to
/// label by file), a bad glob, or a source with no Parquet label file.
pub fn label_files(spec: &PipelineSpec) -> Result<Vec<LabelFiles>, String> {
    let mut out = Vec::new();
    for s in &spec.sources {
        let Some(labels) = &s.labels else { continue };
        let key = match &s.name {
            Some(n) => format!("dataset.scenes.{n}.labels"),
            None => "dataset.labels".to_owned(),
        };
        let (patterns, is_glob) = match labels {
            config::Source::Files { patterns, is_glob } => (patterns, *is_glob),
            config::Source::Stage { stage, slot } => {
                return Err(format!(
                    "{}: {key} comes from stage output {stage}.{slot}, which a rerun rewrites: \
                     to edit labels, write them to a Parquet file (e.g. `affmap show {} \
                     {stage}.{slot}` shows where they are) and set {key} = {{ files = \
                     [\"labels.parquet\"] }}",
                    spec.file.display(),
                    spec.file.display()
                ));
            }
        };
        let mut files = Vec::new();
        for pat in patterns {
            let full = spec.base_dir.join(pat);
            if is_glob {
                let g = glob::glob(&full.to_string_lossy())
                    .map_err(|e| format!("{key}: invalid glob {pat:?}: {e}"))?;
                let mut m: Vec<PathBuf> = g
                    .filter_map(Result::ok)
                    .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "parquet"))
                    .collect();
                m.sort();
                files.extend(m);
            } else if full.extension().is_some_and(|e| e == "parquet") {
                files.push(full);
            }
        }
        if files.is_empty() {
            return Err(format!(
                "{}: {key} names no Parquet label file (its patterns: {}); list one, e.g. \
                 labels = {{ files = [\"labels.parquet\"] }}",
                spec.file.display(),
                patterns.join(", ")
            ));
        }
        out.push(LabelFiles {
            source: s.name.clone(),
            prefix: s.scene_id(""),
            files,
        });
    }
    if out.is_empty() {
        return Err(format!(
            "{}: no scene source has labels (set [dataset] labels = {{ files = \
             [\"labels.parquet\"] }}, or labels in a [dataset.scenes.<name>] table)",
            spec.file.display()
        ));
    }
    Ok(out)
}

/// One built artefact of a stage's output: the scene (per-scene stages) and its directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArtefactDir {
    /// The scene, for a per-scene stage.
    pub scene: Option<String>,
    /// The output's directory in the store.
    pub dir: PathBuf,
}

/// Where the output `output` of stage `stage` is, as the pipeline file `file` (with
/// `overrides`, and `store` instead of its `[store]` when given) resolves it now: one
/// directory per scene of a per-scene stage (`scene` picks one), one for a dataset-wide
/// stage. `output` may be left out when the stage has one output. For `affmap show` and
/// other tools that read artefacts.
///
/// # Errors
/// A config error, an unknown stage, output or scene, or an artefact that is not built for the
/// file as it is now (the message says what to run).
pub fn artefact_dirs(
    registry: &Registry,
    file: &std::path::Path,
    overrides: &[Override],
    store: Option<&str>,
    stage: &str,
    output: Option<&str>,
    scene: Option<&str>,
) -> Result<Vec<ArtefactDir>, String> {
    let fail = |f: Fail| match f {
        Fail::Usage(m) | Fail::Locked(m) | Fail::Other(m) => m,
        Fail::BrokenPipe => "broken pipe".to_owned(),
    };
    let common = Common {
        file: file.to_path_buf(),
        set: overrides.to_vec(),
        store: store.map(str::to_owned),
        cache_dir: None,
    };
    let spec = load(registry, &common).map_err(fail)?;
    let Some(st) = spec.stage(stage) else {
        let names: Vec<&str> = spec.stages.iter().map(|s| s.name.as_str()).collect();
        let hint = crate::hint::closest(stage, names.iter().copied())
            .map_or_else(String::new, |c| format!("did you mean {c:?}? "));
        return Err(format!(
            "{}: no stage {stage:?} ({hint}stages: {})",
            file.display(),
            names.join(", ")
        ));
    };
    let slots: Vec<&str> = st.stage.outputs().iter().map(|o| o.name).collect();
    let output = match output {
        Some(o) if slots.contains(&o) => o.to_owned(),
        Some(o) => {
            return Err(format!(
                "stage {stage:?} ({}) has no output {o:?} (outputs: {})",
                st.kind,
                slots.join(", ")
            ));
        }
        None if slots.len() == 1 => slots[0].to_owned(),
        None => {
            return Err(format!(
                "stage {stage:?} ({}) has outputs {}: name one as {stage}.<output>",
                st.kind,
                slots.join(", ")
            ));
        }
    };
    let store = open_store(&spec).map_err(fail)?;
    let report = Engine::new(&spec, store.as_ref())
        .inspect()
        .map_err(|e| fail(e.into()))?;
    let jobs = report
        .stage(stage)
        .map(|s| s.jobs.as_slice())
        .unwrap_or(&[]);
    if let Some(sc) = scene
        && !jobs.iter().any(|j| j.scene.as_deref() == Some(sc))
    {
        let known: Vec<&str> = jobs.iter().filter_map(|j| j.scene.as_deref()).collect();
        return Err(format!(
            "stage {stage:?} has no scene {sc:?} (scenes: {})",
            if known.is_empty() {
                "none: a dataset-wide stage, or scenes not known until an earlier stage has run"
                    .to_owned()
            } else {
                known.join(", ")
            }
        ));
    }
    let mut out = Vec::new();
    for j in jobs
        .iter()
        .filter(|j| scene.is_none_or(|sc| j.scene.as_deref() == Some(sc)))
    {
        let who = j
            .scene
            .as_ref()
            .map_or_else(|| stage.to_owned(), |sc| format!("{stage} [{sc}]"));
        let dir = match (j.cache == JobStatus::Hit, j.outputs.get(&output)) {
            (true, Some(d)) if d.exists() => d.clone(),
            _ => {
                return Err(format!(
                    "{who}.{output} is not built for {} as it is now ({}): run `affmap run {}` \
                     first",
                    file.display(),
                    state_word(&j.cache),
                    file.display()
                ));
            }
        };
        out.push(ArtefactDir {
            scene: j.scene.clone(),
            dir,
        });
    }
    Ok(out)
}

/// The store a pipeline names: its object-store URL (with the store path as local cache) or
/// its directory.
fn open_store(spec: &PipelineSpec) -> Result<Box<dyn Store>, Fail> {
    match &spec.store_url {
        Some(url) => Ok(Box::new(
            RemoteStore::open(url, &spec.store_path).map_err(|e| Fail::Usage(e.to_string()))?,
        )),
        None => Ok(Box::new(LocalStore::new(&spec.store_path))),
    }
}

fn out() -> std::io::StdoutLock<'static> {
    std::io::stdout().lock()
}

fn dispatch(registry: &Registry, cli: Cli) -> Result<ExitCode, Fail> {
    match cli.command {
        Command::Run(a) => run::cmd_run(registry, &a, cli.quiet),
        Command::Plan(a) => plan::cmd_plan(registry, &a),
        Command::Status(a) => status::cmd_status(registry, &a),
        Command::Config(ConfigCmd::Show(c)) => config_cmd::cmd_config_show(registry, &c),
        Command::Gc(a) => gc::cmd_gc(registry, &a, cli.quiet),
        Command::RunTask(a) => run_task::cmd_run_task(registry, &a, cli.quiet),
        Command::Export(a) => cluster::cmd_export(registry, &a),
    }
}

/// Before a run: every export destination (with the store the command line chose) is one
/// affmap may write to, so a long run does not end by refusing to publish.
fn check_exports(spec: &PipelineSpec) -> Result<(), Fail> {
    let problems = crate::export_dir::preflight(spec);
    if problems.is_empty() {
        Ok(())
    } else {
        Err(Fail::Usage(format!(
            "{}: {}",
            spec.file.display(),
            problems.join(&format!("\n{}: ", spec.file.display()))
        )))
    }
}

fn summary_line(r: &RunReport) -> String {
    let c = |k: &str| r.counts.get(k).copied().unwrap_or(0);
    let total: usize = r.counts.values().sum();
    format!(
        "{}: {total} jobs: {} ran, {} cached, {} failed, {} skipped in {:.2} s",
        r.pipeline,
        c("ran"),
        c("hit"),
        c("failed"),
        c("skipped"),
        r.duration_secs
    )
}

fn write_json<T: serde::Serialize>(v: &T) -> Result<(), Fail> {
    let s = serde_json::to_string_pretty(v).map_err(|e| Fail::Other(e.to_string()))?;
    let mut o = out();
    writeln!(o, "{s}")?;
    Ok(())
}

fn state_word(st: &JobStatus) -> &'static str {
    match st {
        JobStatus::Hit => "fresh",
        JobStatus::Ran => "built",
        JobStatus::Stale => "stale",
        JobStatus::Failed => "failed",
        JobStatus::Skipped => "skipped",
        JobStatus::Pending => "pending",
        JobStatus::Keyed => "keyed",
        JobStatus::Missing => "missing",
    }
}

fn write_plan_text(
    o: &mut impl std::io::Write,
    spec: &PipelineSpec,
    r: &RunReport,
) -> std::io::Result<()> {
    writeln!(
        o,
        "pipeline {} ({}), store {}",
        spec.name,
        spec.file.display(),
        r.store
    )?;
    for (s, sr) in spec.stages.iter().zip(&r.stages) {
        let mode = match s.mode {
            crate::stage::Mode::PerScene => "per-scene",
            crate::stage::Mode::DatasetWide => "dataset-wide",
        };
        writeln!(o, "{} [{}, {mode}] {}", s.name, s.kind, s.stage.describe())?;
        for (slot, r) in &s.inputs {
            writeln!(o, "    <- {slot} = {r}")?;
        }
        for j in &sr.jobs {
            let key = j.key.as_ref().map_or("-", |k| k.short());
            let scene = j
                .scene
                .as_deref()
                .map(|s| format!("{s}: "))
                .unwrap_or_default();
            let why = if j.reasons.is_empty() {
                String::new()
            } else {
                format!(" ({})", j.reasons.join("; "))
            };
            writeln!(o, "    {scene}{key} {}{why}", state_word(&j.cache))?;
        }
    }
    Ok(())
}
