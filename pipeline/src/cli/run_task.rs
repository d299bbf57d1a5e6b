//! `affmap run-task`: one task of the task plan, for cluster job arrays.

use std::sync::Arc;

use super::*;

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

pub(super) fn cmd_run_task(
    registry: &Registry,
    a: &RunTaskArgs,
    quiet: bool,
) -> Result<ExitCode, Fail> {
    // One of several ranks of an MPI launch (`mpirun`, `srun --ntasks`): see below.
    let launched = crate::ranks::launched_as().filter(|(_, size)| *size > 1);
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
    // Under an MPI launch a stage that shares its work over ranks runs on all of them (rank 0
    // publishes); any other task runs on rank 0 alone, the other ranks leaving at once (each
    // would otherwise build the whole task).
    let comm = match launched {
        None => None,
        Some((rank, size)) => {
            if spec.stage(&task.stage).is_some_and(|s| s.stage.ranks()) {
                Some(mpi_world(rank, size)?)
            } else if rank == 0 {
                None
            } else {
                if !quiet {
                    eprintln!(
                        "{}: {label}: rank {rank} of {size}: this task runs on rank 0 alone (its \
                         stage does not share its work over ranks)",
                        spec.name
                    );
                }
                return Ok(ExitCode::SUCCESS);
            }
        }
    };
    let lead = comm.as_ref().is_none_or(|c| c.rank() == 0);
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
        comm,
    };
    // First only look the task's own outputs up: a finished task exits at once, without
    // fetching what it would read.
    let exports_if_done = |r: &RunReport| {
        let done = r
            .stage(&task.stage)
            .is_some_and(|s| s.jobs.iter().all(|j| j.cache == JobStatus::Hit));
        if done && r.ok && lead {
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
        if a.json && lead {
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
            if failed || !missing_inputs(&spec, r).is_empty() || !lead {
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
    if a.json && lead {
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

/// The MPI world this process is rank `rank` of `size` in.
#[cfg(feature = "mpi")]
fn mpi_world(rank: usize, size: usize) -> Result<Arc<dyn crate::ranks::Comm>, Fail> {
    use crate::ranks::Comm as _;
    let w = crate::ranks::mpi_world::World::init().map_err(Fail::Other)?;
    if (w.rank(), w.size()) != (rank, size) {
        return Err(Fail::Other(format!(
            "MPI says this is rank {} of {}, the launcher's environment rank {rank} of {size}",
            w.rank(),
            w.size()
        )));
    }
    Ok(Arc::new(w))
}

/// Built without MPI: what to do.
#[cfg(not(feature = "mpi"))]
fn mpi_world(rank: usize, size: usize) -> Result<Arc<dyn crate::ranks::Comm>, Fail> {
    Err(Fail::Usage(format!(
        "this process is rank {rank} of {size} (started by an MPI launcher such as mpirun or srun \
         --ntasks={size}) and the task's stage shares its work over ranks, but this affmap was \
         built without MPI: build it with `cargo build --release --features affmap-stages/mpi` \
         (needs an MPI library and libclang, e.g. Debian's libopenmpi-dev and libclang-dev), or \
         run the task \
         as one process (`--ntasks=1`)"
    )))
}
