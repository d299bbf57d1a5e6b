//! `affmap gc`: remove the artefacts no given pipeline file references.

use super::*;

pub(super) fn cmd_gc(registry: &Registry, a: &GcArgs, quiet: bool) -> Result<ExitCode, Fail> {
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
    // A store that is not there has nothing to collect, and gc does not make one (a typo in
    // --store would leave a new folder behind).
    if spec.store_url.is_none() && std::fs::symlink_metadata(&spec.store_path).is_err() {
        eprintln!(
            "gc: there is no artefact store at {}; nothing to remove",
            spec.store_path.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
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
    let mut unknown = Vec::new();
    for spec in &specs {
        let report = Engine::new(spec, store.as_ref()).inspect()?;
        keep.extend(crate::runner::referenced_keys(&report));
        // Stages whose keys wait on a generator's output that is not in the store: what
        // they would reuse once it is rebuilt (the same bytes, the same keys) is not known.
        for s in &report.stages {
            if s.jobs.iter().any(|j| j.cache == JobStatus::Pending) {
                unknown.push(format!("{}: {}", spec.file.display(), s.name));
            }
        }
    }
    let ids: Vec<_> = store
        .list()
        .map_err(RunError::from)?
        .into_iter()
        .filter(|id| !keep.contains(id))
        .collect();
    if !unknown.is_empty() && !a.force && !ids.is_empty() {
        let msg = format!(
            "gc cannot tell which artefacts these stages would still reuse: their keys wait on \
             a generator's output that is not in the store ({}); nothing was removed. Run \
             `affmap run` on the pipeline first (it rebuilds only what is missing and reuses \
             the rest), then gc; or pass --force to remove every artefact not keyed now",
            unknown.join(", ")
        );
        if !a.dry_run {
            return Err(Fail::Usage(msg));
        }
        eprintln!("gc: warning: {msg}");
    }
    let mut removed = 0usize;
    let mut bytes = 0u64;
    let mut o = out();
    for id in ids {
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

fn same_dir(a: &Path, b: &Path) -> bool {
    let ca = std::fs::canonicalize(a).unwrap_or_else(|_| a.to_path_buf());
    let cb = std::fs::canonicalize(b).unwrap_or_else(|_| b.to_path_buf());
    ca == cb
}
