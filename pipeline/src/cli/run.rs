//! `affmap run`: build what is missing, reuse the rest, export.

use super::*;

pub(super) fn cmd_run(registry: &Registry, a: &RunArgs, quiet: bool) -> Result<ExitCode, Fail> {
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
        comm: None,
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
