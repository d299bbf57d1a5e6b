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
    /// Worker threads (default: one per core).
    #[arg(short, long, default_value_t = 0)]
    jobs: usize,
    /// Memory budget in MiB, shared among the jobs running at once (default: the pipeline's
    /// `[resources] memory_mb`, else half the machine's memory).
    #[arg(long, value_name = "MIB", value_parser = clap::value_parser!(u64).range(64..))]
    memory_mb: Option<u64>,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    json: bool,
    /// If inputs are missing, poll for them this long (seconds) before giving up with exit 4
    /// (for schedulers without dependencies, such as Kubernetes Indexed Jobs).
    #[arg(long, value_name = "SECS", default_value_t = 0)]
    wait_for_inputs: u64,
    /// Check cached artefacts' content hashes, not just their sizes, before reusing them.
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
    /// Worker threads (default: one per core).
    #[arg(short, long, default_value_t = 0)]
    jobs: usize,
    /// Memory budget in MiB, shared among the jobs running at once (default: the pipeline's
    /// `[resources] memory_mb`, else half the machine's memory).
    #[arg(long, value_name = "MIB", value_parser = clap::value_parser!(u64).range(64..))]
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
    /// Check cached artefacts' content hashes, not just their sizes, before reusing them.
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
            eprintln!("error: {msg}");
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
            RunError::UnknownStage { .. } | RunError::Dataset(_) => Fail::Usage(e.to_string()),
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
        Command::Run(a) => cmd_run(registry, &a, cli.quiet),
        Command::Plan(a) => cmd_plan(registry, &a),
        Command::Status(a) => cmd_status(registry, &a),
        Command::Config(ConfigCmd::Show(c)) => cmd_config_show(registry, &c),
        Command::Gc(a) => cmd_gc(registry, &a, cli.quiet),
        Command::RunTask(a) => cmd_run_task(registry, &a, cli.quiet),
        Command::Export(a) => cmd_export(registry, &a),
    }
}

fn cmd_run(registry: &Registry, a: &RunArgs, quiet: bool) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let store = open_store(&spec)?;
    let engine = Engine::new(&spec, store.as_ref());
    if a.dry_run {
        let report = engine.inspect()?;
        if a.json {
            write_json(&report)?;
        } else {
            let mut o = out();
            write_plan_text(&mut o, &spec, &report)?;
        }
        return Ok(ExitCode::SUCCESS);
    }
    let opts = RunOptions {
        jobs: a.jobs,
        force: a.force.iter().cloned().collect::<BTreeSet<_>>(),
        wait_for_lock: !a.no_wait,
        quiet,
        verify: if a.verify {
            Verify::Hashes
        } else {
            Verify::Sizes
        },
        task: None,
        memory_budget: a.memory_mb.map(|mb| mb.saturating_mul(1 << 20)),
    };
    check_exports(&spec)?;
    let (report, exported) = engine.run_then(&opts, |r| crate::export_dir::export_all(&spec, r))?;
    if a.json {
        // The run report with the exported destinations beside it.
        let mut v = serde_json::to_value(&report).map_err(|e| Fail::Other(e.to_string()))?;
        if let Some(o) = v.as_object_mut() {
            let list = exported.as_ref().map(Vec::as_slice).unwrap_or_default();
            o.insert(
                "exported".into(),
                serde_json::to_value(list).map_err(|e| Fail::Other(e.to_string()))?,
            );
        }
        write_json(&v)?;
    }
    if let Err(e) = &exported {
        eprintln!("error: {e}");
    }
    if !quiet {
        eprintln!("{}", summary_line(&report));
        for e in exported.iter().flatten() {
            eprintln!("exported {} to {}", e.artefact, e.dest.display());
            // The first time a report lands somewhere, say how to look at it.
            let index = e.dest.join("index.html");
            if e.first && index.is_file() {
                eprintln!("open {} in a browser to read it", index.display());
            }
        }
    }
    for s in &report.stages {
        for j in &s.jobs {
            let at = match &j.scene {
                Some(sc) => format!("stage {:?}, scene {sc:?}", s.name),
                None => format!("stage {:?}", s.name),
            };
            match j.cache {
                JobStatus::Failed => {
                    eprintln!("error: {at}: {}", j.error.as_deref().unwrap_or("failed"));
                }
                JobStatus::Skipped if !quiet => {
                    eprintln!("skipped: {at}: {}", j.reasons.join("; "));
                }
                _ => {}
            }
        }
    }
    Ok(if report.ok && exported.is_ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_FAILED)
    })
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

fn cmd_plan(registry: &Registry, a: &PlanArgs) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let store = open_store(&spec)?;
    let report = Engine::new(&spec, store.as_ref()).inspect()?;
    if a.tasks {
        let plan = crate::tasks::plan(&spec, &report);
        return match a.format {
            PlanFormat::Json => {
                write_json(&plan)?;
                Ok(ExitCode::SUCCESS)
            }
            PlanFormat::Text => {
                let mut o = out();
                write_tasks_text(&mut o, &plan)?;
                Ok(ExitCode::SUCCESS)
            }
            PlanFormat::Dot => Err(Fail::Usage(
                "plan --tasks writes text or json, not dot".into(),
            )),
        };
    }
    let mut o = out();
    match a.format {
        PlanFormat::Text => write_plan_text(&mut o, &spec, &report)?,
        PlanFormat::Json => {
            drop(o);
            write_json(&report)?;
        }
        PlanFormat::Dot => {
            writeln!(o, "digraph {:?} {{", spec.name)?;
            writeln!(o, "  rankdir=LR;")?;
            writeln!(o, "  node [shape=box, fontname=\"monospace\"];")?;
            writeln!(o, "  \"dataset.scenes\" [shape=folder];")?;
            if spec.has_labels() {
                writeln!(o, "  \"dataset.labels\" [shape=folder];")?;
            }
            for (s, sr) in spec.stages.iter().zip(&report.stages) {
                let fresh = sr.jobs.iter().filter(|j| j.cache == JobStatus::Hit).count();
                let colour = if fresh == sr.jobs.len() {
                    "palegreen"
                } else {
                    "lightsalmon"
                };
                writeln!(
                    o,
                    "  {:?} [label=\"{}\\n{}\\n{fresh}/{} fresh\", style=filled, fillcolor={colour}];",
                    s.name,
                    s.name,
                    s.kind,
                    sr.jobs.len()
                )?;
                for (slot, r) in &s.inputs {
                    let list = match r {
                        config::InputRef::Many(v) => v.clone(),
                        other => vec![other.clone()],
                    };
                    for r in list {
                        let from = match r {
                            config::InputRef::Stage { stage, .. } => stage,
                            other => other.to_string(),
                        };
                        writeln!(o, "  {from:?} -> {:?} [label={slot:?}];", s.name)?;
                    }
                }
            }
            for src in &spec.sources {
                let what = src.name.as_ref().map(|n| format!(" [label={n:?}]"));
                let what = what.unwrap_or_default();
                if let config::Source::Stage { stage, .. } = &src.scenes {
                    writeln!(o, "  {stage:?} -> \"dataset.scenes\"{what};")?;
                }
                if let Some(config::Source::Stage { stage, .. }) = &src.labels {
                    writeln!(o, "  {stage:?} -> \"dataset.labels\"{what};")?;
                }
            }
            writeln!(o, "}}")?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn cmd_status(registry: &Registry, a: &StatusArgs) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let store = open_store(&spec)?;
    let report = Engine::new(&spec, store.as_ref()).inspect()?;
    if a.json {
        write_json(&report)?;
        return Ok(ExitCode::SUCCESS);
    }
    let mut o = out();
    for s in &report.stages {
        let fresh = s.jobs.iter().filter(|j| j.cache == JobStatus::Hit).count();
        let n = s.jobs.len();
        let word = if fresh == n { "fresh" } else { "stale" };
        let unknown = s.jobs.iter().all(|j| j.scene.is_none());
        let scenes = match s.mode {
            crate::stage::Mode::PerScene if unknown => " (scenes not known yet)".to_owned(),
            crate::stage::Mode::PerScene => format!(" ({fresh}/{n} scenes fresh)"),
            crate::stage::Mode::DatasetWide => String::new(),
        };
        writeln!(o, "{}: {word}{scenes}", s.name)?;
        if !a.why {
            continue;
        }
        // Group scenes that are stale for the same reasons.
        let mut groups: Vec<(String, Vec<String>)> = Vec::new();
        for j in s.jobs.iter().filter(|j| j.cache != JobStatus::Hit) {
            let why = format!("{}: {}", state_word(&j.cache), j.reasons.join("; "));
            let scene = j.scene.clone().unwrap_or_default();
            match groups.iter_mut().find(|(w, _)| *w == why) {
                Some((_, v)) => v.push(scene),
                None => groups.push((why, vec![scene])),
            }
        }
        for (why, scenes) in groups {
            let who = if s.mode == crate::stage::Mode::DatasetWide || unknown {
                String::new()
            } else if scenes.len() == n && n > 1 {
                format!("all {n} scenes: ")
            } else {
                format!("{}: ", scenes.join(", "))
            };
            writeln!(o, "  {who}{why}")?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn cmd_config_show(registry: &Registry, c: &Common) -> Result<ExitCode, Fail> {
    let spec = load(registry, c)?;
    let store = open_store(&spec)?;
    let report = Engine::new(&spec, store.as_ref()).inspect()?;
    let text = toml::to_string_pretty(&spec.resolved).map_err(|e| Fail::Other(e.to_string()))?;
    let mut o = out();
    writeln!(
        o,
        "# resolved pipeline {} ({})",
        spec.name,
        spec.file.display()
    )?;
    writeln!(o, "{}", text.trim_end())?;
    writeln!(o)?;
    if !spec.unset.is_empty() {
        writeln!(
            o,
            "# optional params left unset (none by default; each stage kind's docs say what they do):"
        )?;
        for (stage, names) in &spec.unset {
            writeln!(o, "#   {stage}: {}", names.join(", "))?;
        }
        writeln!(o)?;
    }
    let (budget, from) = match spec.memory_budget {
        Some(b) => (b, "[resources] memory_mb"),
        None => (
            crate::config::default_memory_budget(),
            "the default: half of what this process may use here",
        ),
    };
    writeln!(
        o,
        "# memory budget: {} MiB ({from}), shared among the jobs running at once (as many as it gives 1 GiB \
         each, at least 4 per -j thread); --memory-mb overrides it",
        budget >> 20
    )?;
    writeln!(o)?;
    writeln!(o, "# stage keys")?;
    for s in &report.stages {
        for j in &s.jobs {
            let key = j.key.as_ref().map_or_else(
                || format!("(pending: {})", j.reasons.join("; ")),
                |k| k.0.clone(),
            );
            match &j.scene {
                Some(sc) => writeln!(o, "# {}[{sc}] = {key}", s.name)?,
                None => writeln!(o, "# {} = {key}", s.name)?,
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn cmd_gc(registry: &Registry, a: &GcArgs, quiet: bool) -> Result<ExitCode, Fail> {
    let mut specs: Vec<PipelineSpec> = Vec::new();
    for f in &a.files {
        let c = Common {
            file: f.clone(),
            set: vec![],
            store: a.store.clone(),
            cache_dir: a.cache_dir.clone(),
        };
        let spec = load(registry, &c)?;
        if let Some(fs) = specs.first()
            && !same_store(fs, &spec)
        {
            return Err(Fail::Usage(format!(
                "{} uses store {}, not {}; run gc once per store (or pass --store)",
                f.display(),
                store_name(&spec),
                store_name(fs)
            )));
        }
        specs.push(spec);
    }
    let Some(spec) = specs.first() else {
        return Ok(ExitCode::SUCCESS);
    };
    let store = open_store(spec)?;
    // The lock first, then what to keep: a run that finishes while gc waits for the lock
    // may publish artefacts (a generator's scenes, what depends on them) that only then
    // become computable keys.
    let _lock = if a.dry_run {
        None
    } else {
        Some(
            store
                .lock(true, &|holder| {
                    tracing::warn!(
                        "gc: waiting for the artefact store lock held by pid {holder}: {}",
                        store.location()
                    );
                })
                .map_err(RunError::from)?,
        )
    };
    let mut keep = BTreeSet::new();
    for spec in &specs {
        let report = Engine::new(spec, store.as_ref()).inspect()?;
        keep.extend(crate::runner::referenced_keys(&report));
    }
    let mut removed = 0usize;
    let mut bytes = 0u64;
    let mut o = out();
    for id in store.list().map_err(RunError::from)? {
        if keep.contains(&id) {
            continue;
        }
        if a.dry_run {
            writeln!(o, "would remove {}/{}", id.kind, id.key)?;
        } else {
            bytes += store.remove(&id).map_err(RunError::from)?;
            writeln!(o, "removed {}/{}", id.kind, id.key)?;
        }
        removed += 1;
    }
    if !a.dry_run {
        store.clean_staging().map_err(RunError::from)?;
        // Uploads of writers killed before they committed (an hour old: younger ones may be
        // in progress on another machine).
        bytes += store
            .sweep_orphans(std::time::Duration::from_secs(3600))
            .map_err(RunError::from)?;
    }
    if !quiet {
        let verb = if a.dry_run { "would remove" } else { "removed" };
        eprintln!(
            "gc: {verb} {removed} artefacts ({bytes} bytes), kept {}",
            keep.len()
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn store_name(spec: &PipelineSpec) -> String {
    spec.store_url
        .clone()
        .unwrap_or_else(|| spec.store_path.display().to_string())
}

fn same_store(a: &PipelineSpec, b: &PipelineSpec) -> bool {
    match (&a.store_url, &b.store_url) {
        (Some(x), Some(y)) => x.trim_end_matches('/') == y.trim_end_matches('/'),
        (None, None) => same_dir(&a.store_path, &b.store_path),
        _ => false,
    }
}

/// The task index from the flag or the scheduler's environment.
fn task_index(flag: Option<usize>) -> Result<Option<(usize, &'static str)>, Fail> {
    if let Some(i) = flag {
        return Ok(Some((i, "--index")));
    }
    for var in [
        "SLURM_ARRAY_TASK_ID",
        "JOB_COMPLETION_INDEX",
        "AWS_BATCH_JOB_ARRAY_INDEX",
    ] {
        if let Ok(v) = std::env::var(var) {
            let i = v.trim().parse::<usize>().map_err(|_| {
                Fail::Usage(format!(
                    "${var} is {v:?}, not a task index (a whole number)"
                ))
            })?;
            return Ok(Some((i, var)));
        }
    }
    Ok(None)
}

fn cmd_run_task(registry: &Registry, a: &RunTaskArgs, quiet: bool) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let mut index = task_index(a.index)?;
    // A dataset-wide stage is one task: an array index inherited from the environment (a
    // submit script run inside an array job) is not meant for it.
    if let (Some(stage), Some((_, from))) = (&a.stage, index)
        && from != "--index"
        && spec
            .stage(stage)
            .is_some_and(|s| s.mode == crate::stage::Mode::DatasetWide)
    {
        index = None;
    }
    let task = match (&a.stage, index) {
        (Some(stage), i) => crate::tasks::by_stage(&spec, stage, i.map(|(i, _)| i)),
        (None, Some((i, from))) => {
            crate::tasks::by_index(&spec, i).map_err(|e| format!("{from}: {e}"))
        }
        (None, None) => Err(
            "which task? give --index N (see `affmap plan FILE --tasks`), or run under a job \
             array that sets SLURM_ARRAY_TASK_ID, JOB_COMPLETION_INDEX or \
             AWS_BATCH_JOB_ARRAY_INDEX"
                .to_owned(),
        ),
    }
    .map_err(Fail::Usage)?;
    let label = match task.batch {
        Some(b) => format!(
            "task {} ({} batch {b}/{})",
            crate::tasks::index_of(&spec, &task.stage, task.batch).unwrap_or_default(),
            task.stage,
            task.batches
        ),
        None => format!(
            "task {} ({})",
            crate::tasks::index_of(&spec, &task.stage, None).unwrap_or_default(),
            task.stage
        ),
    };
    check_exports(&spec)?;
    let store = open_store(&spec)?;
    let engine = Engine::new(&spec, store.as_ref());
    let mut opts = RunOptions {
        jobs: a.jobs,
        force: BTreeSet::new(),
        wait_for_lock: true,
        quiet,
        verify: if a.verify {
            Verify::Hashes
        } else {
            Verify::Sizes
        },
        task: Some(crate::runner::TaskSelection {
            probe: true,
            ..task.clone()
        }),
        memory_budget: a.memory_mb.map(|mb| mb.saturating_mul(1 << 20)),
    };
    // First only look the task's own outputs up: a finished task exits at once, without
    // fetching what it would read.
    let exports_if_done = |r: &RunReport| {
        let done = r
            .stage(&task.stage)
            .is_some_and(|s| s.jobs.iter().all(|j| j.cache == JobStatus::Hit));
        if done && r.ok {
            crate::export_dir::export_all(&spec, r).map(|_| ())
        } else {
            Ok(())
        }
    };
    let (probe, probe_export) = engine.run_then(&opts, exports_if_done)?;
    let own = |r: &RunReport| -> Vec<JobStatus> {
        r.stage(&task.stage)
            .map(|s| s.jobs.iter().map(|j| j.cache.clone()).collect())
            .unwrap_or_default()
    };
    let probe_jobs = own(&probe);
    let sources_ok = probe
        .stages
        .iter()
        .filter(|s| s.name != task.stage)
        .all(|s| s.jobs.iter().all(|j| j.cache != JobStatus::Missing));
    if sources_ok
        && probe_jobs.iter().all(|c| *c == JobStatus::Hit)
        && (task.batch.is_some() || !probe_jobs.is_empty())
    {
        if let Err(e) = probe_export {
            eprintln!("error: {e}");
            return Ok(ExitCode::from(EXIT_FAILED));
        }
        if a.json {
            write_json(&probe)?;
        }
        if !quiet {
            eprintln!(
                "{}: {label}: every output is in the store already",
                spec.name
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    opts.task = Some(task.clone());
    let t0 = std::time::Instant::now();
    let (report, exported) = loop {
        let (report, exported) = engine.run_then(&opts, |r| {
            let failed = r
                .stages
                .iter()
                .any(|s| s.jobs.iter().any(|j| j.cache == JobStatus::Failed));
            if failed || !missing_inputs(&spec, r).is_empty() {
                Ok(())
            } else {
                crate::export_dir::export_all(&spec, r).map(|_| ())
            }
        })?;
        let missing = missing_inputs(&spec, &report);
        if missing.is_empty() || t0.elapsed().as_secs() >= a.wait_for_inputs {
            break (report, exported);
        }
        tracing::info!(
            "{label}: {} input artefacts not in the store yet; waiting for them",
            missing.len()
        );
        std::thread::sleep(std::time::Duration::from_secs(
            10.min(
                a.wait_for_inputs
                    .saturating_sub(t0.elapsed().as_secs())
                    .max(1),
            ),
        ));
    };
    if a.json {
        write_json(&report)?;
    }
    let missing = missing_inputs(&spec, &report);
    if !missing.is_empty() {
        eprintln!(
            "error: {label}: {} input artefact(s) are not in the store {}:",
            missing.len(),
            report.store
        );
        for m in &missing {
            eprintln!("  {m}");
        }
        eprintln!("  run the tasks that produce them first (affmap plan FILE --tasks lists them)");
        return Ok(ExitCode::from(EXIT_MISSING_INPUT));
    }
    let mut permanent = true;
    let mut failed = false;
    for s in &report.stages {
        for j in &s.jobs {
            let at = match &j.scene {
                Some(sc) => format!("stage {:?}, scene {sc:?}", s.name),
                None => format!("stage {:?}", s.name),
            };
            if j.cache == JobStatus::Failed {
                failed = true;
                permanent &= j.permanent;
                let kind = if j.permanent {
                    "permanent"
                } else {
                    "transient"
                };
                eprintln!(
                    "error: {label}: {at} ({kind}): {}",
                    j.error.as_deref().unwrap_or("failed")
                );
            }
        }
    }
    if let Err(e) = &exported {
        eprintln!("error: {e}");
        failed = true;
        permanent = false;
    }
    if !quiet {
        eprintln!("{}: {label}: {}", spec.name, summary_line(&report));
    }
    Ok(if !failed && report.ok {
        ExitCode::SUCCESS
    } else if failed && permanent {
        ExitCode::from(EXIT_PERMANENT)
    } else {
        ExitCode::from(EXIT_FAILED)
    })
}

fn cmd_export(registry: &Registry, a: &ExportArgs) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let file = std::fs::canonicalize(&a.common.file)
        .map_err(|e| Fail::Usage(format!("{}: {e}", a.common.file.display())))?;
    // What every task must be given to see the same pipeline as this command.
    let mut args: Vec<String> = Vec::new();
    for o in &a.common.set {
        args.push("-P".into());
        args.push(o.to_string());
    }
    if let Some(url) = &spec.store_url {
        args.push("--store".into());
        args.push(url.clone());
    }
    let text = match a.target {
        ExportTarget::Slurm => {
            let affmap = match &a.affmap {
                Some(p) => p.clone(),
                None => std::env::current_exe()
                    .and_then(std::fs::canonicalize)
                    .map_err(|e| Fail::Other(format!("cannot find the affmap binary: {e}")))?
                    .display()
                    .to_string(),
            };
            let store_dir = std::path::absolute(&spec.store_path)
                .unwrap_or_else(|_| spec.store_path.clone())
                .display()
                .to_string();
            if spec.store_url.is_none() {
                // A directory store works when every node mounts it at the same path.
                args.extend(["--store".into(), store_dir]);
            } else if a.common.cache_dir.is_some() {
                args.extend(["--cache-dir".into(), store_dir]);
            }
            let log_dir = a
                .log_dir
                .clone()
                .unwrap_or_else(|| spec.base_dir.join(".affmap/slurm"));
            crate::export::slurm_script(
                &spec,
                &crate::export::SlurmOptions {
                    affmap,
                    file,
                    args,
                    sbatch_args: a.sbatch_arg.clone(),
                    log_dir: std::path::absolute(&log_dir).unwrap_or(log_dir),
                },
            )
        }
        ExportTarget::K8s => {
            let text = std::fs::read_to_string(&file)
                .map_err(|e| Fail::Usage(format!("{}: {e}", file.display())))?;
            let rel = file
                .strip_prefix(std::env::current_dir().unwrap_or_default())
                .map(Path::to_path_buf)
                .unwrap_or_else(|_| PathBuf::from(file.file_name().unwrap_or_default()));
            crate::export::k8s_manifest(
                &spec,
                &crate::export::K8sOptions {
                    affmap: a.affmap.clone().unwrap_or_else(|| "affmap".into()),
                    image: a.image.clone(),
                    workdir: a.workdir.clone(),
                    pipeline_rel: rel.display().to_string(),
                    pipeline_text: text,
                    args,
                    env_secret: a.env_secret.clone(),
                },
            )
        }
    };
    match &a.output {
        Some(p) => {
            crate::cache::store::write_atomic(p, text.as_bytes())
                .map_err(|e| Fail::Other(e.to_string()))?;
            #[cfg(unix)]
            if matches!(a.target, ExportTarget::Slurm) {
                use std::os::unix::fs::PermissionsExt as _;
                let _ = std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755));
            }
        }
        None => {
            let mut o = out();
            o.write_all(text.as_bytes())?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// "stage X scene Y (key K), made by task N" for every missing input of a task run.
fn missing_inputs(spec: &PipelineSpec, r: &RunReport) -> Vec<String> {
    let mut out = Vec::new();
    for s in &r.stages {
        for j in s.jobs.iter().filter(|j| j.cache == JobStatus::Missing) {
            let producer = match &j.scene {
                None => crate::tasks::index_of(spec, &s.name, None)
                    .map(|i| format!(", made by task {i}"))
                    .unwrap_or_default(),
                Some(_) => format!(
                    ", made by one of the {} tasks of stage {:?}",
                    spec.scene_batches, s.name
                ),
            };
            let key = j.key.as_ref().map_or("-", |k| k.short());
            let why = if j.reasons.is_empty() {
                String::new()
            } else {
                format!(": {}", j.reasons.join("; "))
            };
            match &j.scene {
                Some(sc) => out.push(format!(
                    "stage {:?}, scene {sc:?} (key {key}){producer}{why}",
                    s.name
                )),
                None => out.push(format!("stage {:?} (key {key}){producer}{why}", s.name)),
            }
        }
    }
    out
}

fn write_tasks_text(
    o: &mut impl std::io::Write,
    plan: &crate::tasks::TaskPlan,
) -> std::io::Result<()> {
    writeln!(
        o,
        "pipeline {} ({}), store {}: {} tasks ({} per per-scene stage)",
        plan.pipeline,
        plan.file.display(),
        plan.store,
        plan.tasks.len(),
        plan.scene_batches
    )?;
    for t in &plan.tasks {
        let what = match t.batch {
            Some(b) => format!("{} batch {b}", t.stage),
            None => t.stage.clone(),
        };
        let deps = if t.deps.is_empty() {
            String::new()
        } else {
            format!(
                " after {}",
                t.deps
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(",")
            )
        };
        let scenes = t
            .scenes
            .as_ref()
            .map(|s| format!(" [{}]", s.join(", ")))
            .unwrap_or_default();
        writeln!(
            o,
            "{:>4} {what} ({}): {}{deps}{scenes}",
            t.index, t.kind, t.state
        )?;
    }
    Ok(())
}

fn same_dir(a: &Path, b: &Path) -> bool {
    let ca = std::fs::canonicalize(a).unwrap_or_else(|_| a.to_path_buf());
    let cb = std::fs::canonicalize(b).unwrap_or_else(|_| b.to_path_buf());
    ca == cb
}
