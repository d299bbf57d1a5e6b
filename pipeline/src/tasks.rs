//! Task plans: a pipeline cut into independent tasks for a cluster scheduler.
//!
//! A task is one stage instance and, for a per-scene stage, one batch of its scenes (scene i
//! of the sorted scene list is in batch i mod `[tasks] scene_batches`). The list of tasks
//! depends on the pipeline file only, never on the store: a plan made before a generator
//! stage has produced the scene list indexes exactly the same tasks as one made after, so a
//! job array submitted up front and the workers that run it agree on what index N means.
//! Keys and cache states are filled in as far as the store allows. With `[tasks]
//! split_parts`, a dataset-wide stage whose kind has independent parts is already cut in the
//! spec (see [`crate::stage::Stage::parts`]): a task per part, `<stage>@<part>`, and one for
//! the gather, which depends on them.
//!
//! Dependencies: a per-scene task needs the same batch of each per-scene stage it reads and
//! the whole of each dataset-wide stage; a dataset-wide task needs every batch of the
//! per-scene stages it reads.

use std::path::PathBuf;

use serde::Serialize;

use crate::cache::key::ArtefactKey;
use crate::config::PipelineSpec;
use crate::runner::{JobStatus, RunReport, TaskSelection, batch_of};
use crate::stage::Mode;

/// A pipeline's tasks.
#[derive(Debug, Clone, Serialize)]
pub struct TaskPlan {
    /// Pipeline name.
    pub pipeline: String,
    /// Pipeline file.
    pub file: PathBuf,
    /// Store location.
    pub store: String,
    /// Batches per per-scene stage.
    pub scene_batches: usize,
    /// The tasks, in an order that respects dependencies.
    pub tasks: Vec<Task>,
}

/// One task.
#[derive(Debug, Clone, Serialize)]
pub struct Task {
    /// Its index in the plan (`run-task --index`).
    pub index: usize,
    /// The stage instance.
    pub stage: String,
    /// Its kind.
    pub kind: String,
    /// Per-scene or dataset-wide.
    pub mode: Mode,
    /// Depth in the stage graph.
    pub level: usize,
    /// The batch, for per-scene stages (`run-task --stage S --index batch`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub batch: Option<usize>,
    /// Indices of the tasks whose outputs it reads.
    pub deps: Vec<usize>,
    /// The scenes of its batch, once the scene list is known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scenes: Option<Vec<String>>,
    /// Its jobs' keys and cache states, as far as they can be computed now.
    pub jobs: Vec<TaskJob>,
    /// `done` (every job cached), `todo`, or `pending` (keys not computable yet: an upstream
    /// generator has not run).
    pub state: &'static str,
}

/// One job of a task.
#[derive(Debug, Clone, Serialize)]
pub struct TaskJob {
    /// The scene, for per-scene stages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// Its key, when computable.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<ArtefactKey>,
    /// Its cache state.
    pub cache: JobStatus,
}

/// The tasks of `spec` as (stage, batch), in plan order.
pub fn shapes(spec: &PipelineSpec) -> Vec<(String, Option<usize>)> {
    let mut out = Vec::new();
    for s in &spec.stages {
        match s.mode {
            Mode::DatasetWide => out.push((s.name.clone(), None)),
            Mode::PerScene => {
                out.extend((0..spec.scene_batches).map(|b| (s.name.clone(), Some(b))));
            }
        }
    }
    out
}

/// The task with plan index `index`.
///
/// # Errors
/// If there is no such task (the message says how many there are).
pub fn by_index(spec: &PipelineSpec, index: usize) -> Result<TaskSelection, String> {
    let all = shapes(spec);
    let n = all.len();
    let (stage, batch) = all.into_iter().nth(index).ok_or_else(|| {
        format!(
            "task index {index} is out of range: pipeline {:?} has {n} tasks (0..{})",
            spec.name,
            n.saturating_sub(1)
        )
    })?;
    Ok(TaskSelection {
        stage,
        batch,
        batches: spec.scene_batches,
        probe: false,
    })
}

/// The task of stage `stage` with stage-relative index `index` (its batch; must be 0 or
/// absent for a dataset-wide stage).
///
/// # Errors
/// If the stage does not exist or the index is out of range.
pub fn by_stage(
    spec: &PipelineSpec,
    stage: &str,
    index: Option<usize>,
) -> Result<TaskSelection, String> {
    let Some(s) = spec.stage(stage) else {
        let hint = crate::hint::DidYouMean::new(stage, spec.stage_names());
        return Err(format!(
            "--stage {stage:?}: no such stage{hint} (stages: {})",
            spec.stage_names().collect::<Vec<_>>().join(", ")
        ));
    };
    let batch = match (s.mode, index) {
        (Mode::DatasetWide, None | Some(0)) => None,
        (Mode::DatasetWide, Some(i)) => {
            return Err(format!(
                "stage {stage:?} is dataset-wide: it is one task, index 0, not {i}"
            ));
        }
        (Mode::PerScene, None) => {
            return Err(format!(
                "stage {stage:?} is per-scene ({} tasks): give the batch with --index or \
                 through SLURM_ARRAY_TASK_ID / JOB_COMPLETION_INDEX / AWS_BATCH_JOB_ARRAY_INDEX",
                spec.scene_batches
            ));
        }
        (Mode::PerScene, Some(i)) if i >= spec.scene_batches => {
            return Err(format!(
                "stage {stage:?} has {} tasks (batches 0..{}), not {i}",
                spec.scene_batches,
                spec.scene_batches - 1
            ));
        }
        (Mode::PerScene, Some(i)) => Some(i),
    };
    Ok(TaskSelection {
        stage: stage.to_owned(),
        batch,
        batches: spec.scene_batches,
        probe: false,
    })
}

/// The plan index of a task.
pub fn index_of(spec: &PipelineSpec, stage: &str, batch: Option<usize>) -> Option<usize> {
    shapes(spec)
        .iter()
        .position(|(s, b)| s == stage && *b == batch)
}

/// The task plan of `spec`, with keys and states from an inspection `report` of it.
pub fn plan(spec: &PipelineSpec, report: &RunReport) -> TaskPlan {
    let shapes = shapes(spec);
    let mut tasks = Vec::with_capacity(shapes.len());
    for (index, (stage, batch)) in shapes.iter().enumerate() {
        let Some(s) = spec.stage(stage) else { continue };
        let mut deps = Vec::new();
        for d in &s.deps {
            let Some(u) = spec.stage(d) else { continue };
            for (i, (us, ub)) in shapes.iter().enumerate() {
                if us != d {
                    continue;
                }
                let aligned = match (u.mode, batch) {
                    (Mode::PerScene, Some(b)) => *ub == Some(*b),
                    _ => true,
                };
                if aligned {
                    deps.push(i);
                }
            }
        }
        deps.sort_unstable();
        deps.dedup();
        let sr = report.stage(stage);
        let known: Vec<&crate::runner::JobReport> = sr
            .map(|r| {
                r.jobs
                    .iter()
                    .filter(|j| j.cache != JobStatus::Pending || j.scene.is_some())
                    .collect()
            })
            .unwrap_or_default();
        let scenes_known = s.mode == Mode::DatasetWide
            || sr.is_some_and(|r| !r.jobs.iter().any(|j| j.scene.is_none()));
        let (scenes, jobs): (Option<Vec<String>>, Vec<TaskJob>) = match (s.mode, batch) {
            (Mode::PerScene, Some(b)) if scenes_known => {
                let picked: Vec<&&crate::runner::JobReport> = known
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| batch_of(*i, spec.scene_batches) == *b)
                    .map(|(_, j)| j)
                    .collect();
                (
                    Some(picked.iter().filter_map(|j| j.scene.clone()).collect()),
                    picked.iter().map(|j| task_job(j)).collect(),
                )
            }
            (Mode::PerScene, _) => (None, vec![]),
            (Mode::DatasetWide, _) => (None, known.iter().map(|j| task_job(j)).collect()),
        };
        let state = if !scenes_known
            || jobs
                .iter()
                .any(|j| j.key.is_none() || j.cache == JobStatus::Pending)
            || (s.mode == Mode::DatasetWide && jobs.is_empty())
        {
            "pending"
        } else if jobs.iter().all(|j| j.cache == JobStatus::Hit) {
            "done"
        } else {
            "todo"
        };
        tasks.push(Task {
            index,
            stage: stage.clone(),
            kind: s.kind.to_owned(),
            mode: s.mode,
            level: s.level,
            batch: *batch,
            deps,
            scenes,
            jobs,
            state,
        });
    }
    TaskPlan {
        pipeline: spec.name.clone(),
        file: spec.file.clone(),
        store: report.store.clone(),
        scene_batches: spec.scene_batches,
        tasks,
    }
}

fn task_job(j: &crate::runner::JobReport) -> TaskJob {
    TaskJob {
        scene: j.scene.clone(),
        key: j.key.clone(),
        cache: j.cache.clone(),
    }
}
