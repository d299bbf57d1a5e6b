//! `affmap status`: per stage and scene, fresh or stale (and why).

use super::*;

pub(super) fn cmd_status(registry: &Registry, a: &StatusArgs) -> Result<ExitCode, Fail> {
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
