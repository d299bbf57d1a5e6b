//! `affmap plan`: the stage graph with keys and cache states, or the task plan (`--tasks`).

use super::*;

pub(super) fn cmd_plan(registry: &Registry, a: &PlanArgs) -> Result<ExitCode, Fail> {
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
