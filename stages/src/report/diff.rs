//! `affmap diff REPORT_A REPORT_B`: what changed between two exported reports — the F1 of
//! every train stage and affordance at each operating point, as a Markdown table, and the
//! pipeline settings that differ (from each report's `provenance.json`) — for ablations and for
//! "did last night's relabelling change the results".

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One report's numbers: (stage, affordance) → (F1 primary, F1 @ s > 0, F1 @ tuned,
/// detection-level F1 @ tuned), and its pipeline file's settings flattened to `a.b.c = value`.
struct Side {
    f1: BTreeMap<(String, String), [Option<f64>; 4]>,
    settings: BTreeMap<String, String>,
}

fn read_side(dir: &Path) -> Result<Side, String> {
    let rp = dir.join("results.json");
    let text = std::fs::read_to_string(&rp)
        .map_err(|e| format!("{}: {e} (expected an exported report folder)", rp.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", rp.display()))?;
    let rows = v["summary"]
        .as_array()
        .ok_or_else(|| format!("{}: no `summary` list", rp.display()))?;
    let mut f1 = BTreeMap::new();
    for r in rows {
        let name = r["name"]
            .as_str()
            .or_else(|| r["method"].as_str())
            .unwrap_or("?")
            .to_owned();
        let aff = r["affordance"].as_str().unwrap_or("?").to_owned();
        let point = |rule: &str| {
            r["points"]
                .as_array()
                .and_then(|ps| ps.iter().find(|p| p["rule"] == rule))
        };
        let at = |rule: &str| point(rule).and_then(|p| p["f1"]["mean"].as_f64());
        let det = point("validation_f1").and_then(|p| p["detection"]["f1"]["mean"].as_f64());
        f1.insert(
            (name, aff),
            [
                r["f1"]["mean"].as_f64(),
                at("zero"),
                at("validation_f1"),
                det,
            ],
        );
    }
    let mut settings = BTreeMap::new();
    let pp = dir.join("provenance.json");
    if let Ok(text) = std::fs::read_to_string(&pp) {
        let p: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", pp.display()))?;
        if let Some(t) = p["pipeline_toml"].as_str() {
            let doc: toml::Value = toml::from_str(t)
                .map_err(|e| format!("{}: its pipeline file does not parse: {e}", pp.display()))?;
            flatten("", &doc, &mut settings);
        }
    }
    Ok(Side { f1, settings })
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&p, x, out);
            }
        }
        other => {
            out.insert(prefix.to_owned(), other.to_string());
        }
    }
}

/// The comparison as Markdown.
///
/// # Errors
/// When either folder is not an exported report.
pub fn diff_reports(a: &Path, b: &Path) -> Result<String, String> {
    let (sa, sb) = (read_side(a)?, read_side(b)?);
    let mut md = String::new();
    let _ = writeln!(md, "# {} → {}\n", a.display(), b.display());
    let _ = writeln!(
        md,
        "| stage | affordance | F1 A | F1 B | Δ F1 | Δ F1 @ s > 0 | Δ F1 @ tuned | Δ detection F1 @ tuned |\n|---|---|---:|---:|---:|---:|---:|---:|"
    );
    let keys: std::collections::BTreeSet<_> = sa.f1.keys().chain(sb.f1.keys()).cloned().collect();
    let f = |v: Option<f64>| v.map_or("—".to_owned(), |x| format!("{x:.3}"));
    let d = |x: Option<f64>, y: Option<f64>| match (x, y) {
        (Some(x), Some(y)) => format!("{:+.3}", y - x),
        _ => "—".to_owned(),
    };
    for k in &keys {
        let (x, y) = (sa.f1.get(k), sb.f1.get(k));
        let g = |s: Option<&[Option<f64>; 4]>, i: usize| s.and_then(|v| v[i]);
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            k.0,
            k.1,
            f(g(x, 0)),
            f(g(y, 0)),
            d(g(x, 0), g(y, 0)),
            d(g(x, 1), g(y, 1)),
            d(g(x, 2), g(y, 2)),
            d(g(x, 3), g(y, 3)),
        );
    }
    let names: std::collections::BTreeSet<&String> =
        sa.settings.keys().chain(sb.settings.keys()).collect();
    let changed: Vec<_> = names
        .into_iter()
        .filter(|n| sa.settings.get(*n) != sb.settings.get(*n))
        .collect();
    let _ = writeln!(md, "\n## Settings that differ\n");
    if changed.is_empty() {
        let _ = writeln!(
            md,
            "None in the pipeline files (the inputs — scans, labels — may differ)."
        );
    } else {
        let _ = writeln!(md, "| setting | A | B |\n|---|---|---|");
        for n in changed {
            let s = |m: &BTreeMap<String, String>| m.get(n).cloned().unwrap_or_else(|| "—".into());
            let _ = writeln!(
                md,
                "| `{n}` | `{}` | `{}` |",
                s(&sa.settings).replace('|', "\\|"),
                s(&sb.settings).replace('|', "\\|")
            );
        }
    }
    Ok(md)
}

/// The `affmap diff` subcommand.
pub fn extension() -> pipeline::cli::Extension {
    let command = clap::Command::new("diff")
        .about("Compare two exported reports: F1 per train stage and affordance at both operating points, and the pipeline settings that differ (Markdown)")
        .arg(clap::Arg::new("a").required(true).value_parser(clap::value_parser!(std::path::PathBuf)).help("the first report folder (e.g. reports/demo)"))
        .arg(clap::Arg::new("b").required(true).value_parser(clap::value_parser!(std::path::PathBuf)).help("the second report folder"));
    pipeline::cli::Extension {
        command,
        handler: run,
    }
}

#[allow(clippy::print_stdout)]
fn run(m: &clap::ArgMatches) -> std::process::ExitCode {
    let (Some(a), Some(b)) = (
        m.get_one::<std::path::PathBuf>("a"),
        m.get_one::<std::path::PathBuf>("b"),
    ) else {
        return std::process::ExitCode::from(pipeline::cli::EXIT_USAGE);
    };
    match diff_reports(a, b) {
        Ok(md) => {
            print!("{md}");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: affmap diff: {e}");
            std::process::ExitCode::from(pipeline::cli::EXIT_USAGE)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, f1: f64, zero: f64, c: &str) {
        std::fs::create_dir_all(dir).unwrap();
        let summary = serde_json::json!({"summary": [{
            "name": "ssvm", "method": "ssvm_f1", "affordance": "sitting_working",
            "f1": {"mean": f1, "std": 0.0},
            "points": [{"rule": "zero", "f1": {"mean": zero, "std": 0.0}},
                       {"rule": "validation_f1", "f1": {"mean": f1, "std": 0.0},
                        "detection": {"f1": {"mean": f1 + 0.3, "std": 0.0}}}],
        }]});
        std::fs::write(dir.join("results.json"), summary.to_string()).unwrap();
        let toml = format!(
            "name = \"demo\"\n[stages.ssvm]\nkind = \"train\"\nparams = {{ c_grid = {c} }}\n"
        );
        let prov = serde_json::json!({"pipeline_toml": toml});
        std::fs::write(dir.join("provenance.json"), prov.to_string()).unwrap();
    }

    #[test]
    fn diff_names_metric_changes_and_settings() {
        let t = tempfile::tempdir().unwrap();
        let (a, b) = (t.path().join("a"), t.path().join("b"));
        write(&a, 0.25, 0.1, "[0.1]");
        write(&b, 0.40, 0.1, "[0.1, 1.0]");
        let md = diff_reports(&a, &b).unwrap();
        assert!(
            md.contains(
                "| ssvm | sitting_working | 0.250 | 0.400 | +0.150 | +0.000 | +0.150 | +0.150 |"
            ),
            "{md}"
        );
        assert!(
            md.contains("| `stages.ssvm.params.c_grid` | `[0.1]` | `[0.1, 1.0]` |"),
            "{md}"
        );
        assert!(!md.contains("`name`"));
        let err = diff_reports(&a, &t.path().join("missing")).unwrap_err();
        assert!(
            err.contains("results.json") && err.contains("exported report"),
            "{err}"
        );
    }
}
