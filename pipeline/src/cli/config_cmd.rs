//! `affmap config show`: the resolved pipeline and each stage's key.

use super::*;

pub(super) fn cmd_config_show(registry: &Registry, c: &Common) -> Result<ExitCode, Fail> {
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
