//! The `affmap` command line as a library: the binary in `stages` calls [`main`] with its
//! registry (and any extra subcommands its stage kinds bring, such as `affmap synth`).
//!
//! Exit codes: 0 success (also when everything was cached), 1 a stage failed, 2 a usage or
//! configuration error, 3 the store is locked by another run and `--no-wait` was given.

use std::collections::BTreeSet;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, CommandFactory as _, FromArgMatches as _, Parser, Subcommand, ValueEnum};

use crate::cache::store::{LocalStore, Store as _, Verify};
use crate::config::{self, Override, PipelineSpec};
use crate::runner::{Engine, JobStatus, RunError, RunOptions, RunReport};
use crate::stage::Registry;

/// Exit code: a stage failed.
pub const EXIT_FAILED: u8 = 1;
/// Exit code: usage or configuration error.
pub const EXIT_USAGE: u8 = 2;
/// Exit code: the store is locked and `--no-wait` was given.
pub const EXIT_LOCKED: u8 = 3;

/// affmap: learn spatial affordance maps from 3-D scans of rooms.
#[derive(Debug, Parser)]
#[command(name = "affmap", version, about, propagate_version = true)]
struct Cli {
    /// Only print errors (no progress bars, no log lines).
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a pipeline: reuse cached artefacts, run what is missing.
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
}

#[derive(Debug, Args)]
struct Common {
    /// The pipeline file (TOML).
    file: PathBuf,
    /// Override a value, typed like the file: -P stages.voxels.params.voxel_size_m=0.05
    #[arg(short = 'P', value_name = "PATH=VALUE")]
    set: Vec<Override>,
    /// Use this artefact store directory instead of the file's [store] path.
    #[arg(long, value_name = "DIR")]
    store: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct RunArgs {
    #[command(flatten)]
    common: Common,
    /// Worker threads (default: one per core).
    #[arg(short, long, default_value_t = 0)]
    jobs: usize,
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
    /// Use this artefact store directory instead of the first file's [store] path.
    #[arg(long, value_name = "DIR")]
    store: Option<PathBuf>,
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
        spec.store_path.clone_from(s);
    }
    Ok(spec)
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
    }
}

fn cmd_run(registry: &Registry, a: &RunArgs, quiet: bool) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let store = LocalStore::new(&spec.store_path);
    let engine = Engine::new(&spec, &store);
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
    };
    let report = engine.run(&opts)?;
    let exported = export_artefacts(&spec, &report);
    if a.json {
        write_json(&report)?;
    }
    if let Err(e) = &exported {
        eprintln!("error: {e}");
    }
    if !quiet {
        eprintln!("{}", summary_line(&report));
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

/// Copy every `export`ed artefact of a finished run to its directory, replacing what was
/// there (built beside it, then renamed), with a `provenance.json`: the pipeline file and its
/// hash, every stage's kind, version, keys and this run's cache status and timings.
fn export_artefacts(spec: &PipelineSpec, report: &RunReport) -> Result<(), String> {
    let base = spec
        .file
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    for s in &spec.stages {
        for (slot, target) in &s.export {
            let Some(sr) = report.stage(&s.name) else {
                continue;
            };
            let Some(job) = sr.jobs.first() else { continue };
            if !matches!(job.cache, JobStatus::Hit | JobStatus::Ran) {
                continue;
            }
            let Some(src) = job.outputs.get(slot) else {
                continue;
            };
            let dest = base.join(target.replace("{name}", &spec.name));
            let tmp = dest.with_extension(format!("tmp-{}", std::process::id()));
            let fail = |what: &str, p: &Path, e: std::io::Error| {
                format!(
                    "export of {}.{slot} to {}: {what} {}: {e}",
                    s.name,
                    dest.display(),
                    p.display()
                )
            };
            if tmp.exists() {
                std::fs::remove_dir_all(&tmp).map_err(|e| fail("remove", &tmp, e))?;
            }
            copy_tree(src, &tmp).map_err(|e| fail("copy", src, e))?;
            let pipeline_text = std::fs::read(&spec.file).unwrap_or_default();
            let provenance = serde_json::json!({
                "pipeline": spec.name,
                "file": spec.file,
                "file_blake3": blake3::hash(&pipeline_text).to_hex().to_string(),
                "pipeline_toml": String::from_utf8_lossy(&pipeline_text),
                "affmap_version": env!("CARGO_PKG_VERSION"),
                "exported": format!("{}.{slot}", s.name),
                "run": { "duration_secs": report.duration_secs, "counts": report.counts },
                "stages": spec.stages.iter().zip(&report.stages).map(|(st, r)| serde_json::json!({
                    "name": st.name, "kind": st.kind, "version": st.version,
                    "jobs": r.jobs.iter().map(|j| serde_json::json!({
                        "scene": j.scene, "key": j.key, "cache": j.cache,
                        "duration_secs": j.duration_secs,
                    })).collect::<Vec<_>>(),
                })).collect::<Vec<_>>(),
            });
            let pp = tmp.join("provenance.json");
            let text = serde_json::to_string_pretty(&provenance).map_err(|e| e.to_string())?;
            std::fs::write(&pp, text).map_err(|e| fail("write", &pp, e))?;
            if dest.exists() {
                std::fs::remove_dir_all(&dest).map_err(|e| fail("remove", &dest, e))?;
            }
            if let Some(parent) = dest.parent() {
                std::fs::create_dir_all(parent).map_err(|e| fail("create", parent, e))?;
            }
            std::fs::rename(&tmp, &dest).map_err(|e| fail("rename", &tmp, e))?;
        }
    }
    Ok(())
}

fn copy_tree(src: &Path, dst: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dst)?;
    let mut entries: Vec<_> = std::fs::read_dir(src)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(std::fs::DirEntry::file_name);
    for e in entries {
        let p = e.path();
        let to = dst.join(e.file_name());
        if p.is_dir() {
            copy_tree(&p, &to)?;
        } else {
            std::fs::copy(&p, &to)?;
        }
    }
    Ok(())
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
    let store = LocalStore::new(&spec.store_path);
    let report = Engine::new(&spec, &store).inspect()?;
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
            if spec.labels.is_some() {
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
            if let config::Source::Stage { stage, .. } = &spec.scenes {
                writeln!(o, "  {stage:?} -> \"dataset.scenes\";")?;
            }
            if let Some(config::Source::Stage { stage, .. }) = &spec.labels {
                writeln!(o, "  {stage:?} -> \"dataset.labels\";")?;
            }
            writeln!(o, "}}")?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn cmd_status(registry: &Registry, a: &StatusArgs) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let store = LocalStore::new(&spec.store_path);
    let report = Engine::new(&spec, &store).inspect()?;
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
    let store = LocalStore::new(&spec.store_path);
    let report = Engine::new(&spec, &store).inspect()?;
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
    let mut keep = BTreeSet::new();
    let mut store_path: Option<PathBuf> = a.store.clone();
    for f in &a.files {
        let c = Common {
            file: f.clone(),
            set: vec![],
            store: a.store.clone(),
        };
        let spec = load(registry, &c)?;
        let sp = store_path.get_or_insert_with(|| spec.store_path.clone());
        if !same_dir(sp, &spec.store_path) {
            return Err(Fail::Usage(format!(
                "{} uses store {}, not {}; run gc once per store (or pass --store)",
                f.display(),
                spec.store_path.display(),
                sp.display()
            )));
        }
        let store = LocalStore::new(sp.clone());
        let report = Engine::new(&spec, &store).inspect()?;
        keep.extend(crate::runner::referenced_keys(&report));
    }
    let Some(store_path) = store_path else {
        return Ok(ExitCode::SUCCESS);
    };
    let store = LocalStore::new(store_path);
    let _lock = if a.dry_run {
        None
    } else {
        Some(store.lock(true, &|_| {}).map_err(RunError::from)?)
    };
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

fn same_dir(a: &Path, b: &Path) -> bool {
    let ca = std::fs::canonicalize(a).unwrap_or_else(|_| a.to_path_buf());
    let cb = std::fs::canonicalize(b).unwrap_or_else(|_| b.to_path_buf());
    ca == cb
}
