//! Every default a stage runs with is in its cache key.
//!
//! A stage's key holds its params as parsed with serde's defaults filled in, or, where
//! `from_params` resolves a default that depends on another param, the params as checked
//! (`Stage::checked_params`). Three ways a default could still escape the key, and so change
//! the bytes of a cached artefact without a rebuild, are checked here for every kind the
//! binary knows, built at its defaults:
//!
//! - an optional param left unset (`null` in the key) whose value the stage picks from a
//!   constant while it runs: every `null` must be a param whose absence is the setting itself
//!   or is decided by the stage's inputs (which the key holds), listed below with the reason;
//! - a param the key leaves out altogether (`skip_serializing_if`): every param the stage
//!   accepts must be in its key at its defaults, or be listed below likewise;
//! - params the key does not spell out: writing the key's params back into a pipeline file
//!   must give the same stage and the same key.

use serde_json::Value;

/// Why a param may be unset (or absent) in the key of a kind built at its defaults, or
/// `None`: then it must be there. `method` is the train stage's method.
fn may_be_unset(kind: &str, method: &str, param: &str) -> Option<&'static str> {
    let resampling = matches!(method, "random_undersampling" | "focused_resampling");
    Some(match (kind, param) {
        ("ingest_mcap", "crop") => "no crop box",
        ("ingest_mcap", "outliers") => "no outlier filter",
        ("ingest_scan", "crop") => "no crop box",
        ("object_labels", "source") => "every scene, under its id",
        ("split", "test_sources") => {
            "no source held out (absent from the key when empty, so keys made before the option stand)"
        }
        ("ingest_scan", "transform") => "no transform after units and the up axis",
        ("voxelise", "point_normals") => "no per-point normals output",
        ("object_search", "robot_examples") => "the robot relation `robot` gives, not fitted",
        ("object_search", "start_m") => "the free cell nearest the room's centre (the grid's)",
        ("affordance_map", "fold") => "the fold testing the room, else the final model (split)",
        ("report", "qualitative_method") => "the S-SVM if evaluated, else the first (evaluation)",
        ("train", "affordances") => "every affordance of the split (an input)",
        ("train", "folds") => "every fold of the split (an input)",
        ("train", "part") => "the whole stage (the engine sets it on a stage cut into parts)",
        ("train", "expand") => "no hat expansion",
        ("train", "svm_solver") => "dual coordinate descent (the keys made before the option)",
        ("train", "scale_normals") => "standardised (the keys made before the option)",
        ("train", "lockstep") => {
            "the S-SVM's paths in lockstep, others' one by one (the same bits either way)"
        }
        ("train", "c_grid") if matches!(method, "gaussian" | "gradient_boosting") => {
            "the method has no C"
        }
        ("train", "ratio_grid") if !resampling => "the method does not resample",
        ("train", "z_grid") if method != "z_svm" => "the method is not the Z-SVM",
        ("train", "gbt") if method != "gradient_boosting" => "the method is not boosting",
        ("train", "formulation") if method != "ssvm_f1" => "the method is not the S-SVM",
        ("train", "iterate") => "each C's solution (the keys made before the option)",
        ("synth_scenes", "realism") => "the tidy preset (the keys made before the option)",
        _ => return None,
    })
}

/// Every kind's params at their defaults; kinds with a required param get each choice.
fn default_params(kind: &str) -> Vec<toml::Table> {
    match kind {
        "train" => stages::learn::methods::Method::ALL
            .iter()
            .map(|m| {
                let mut t = toml::Table::new();
                t.insert("method".into(), toml::Value::String(m.name().into()));
                t
            })
            .collect(),
        // `rooms` has no default: how many rooms to make is the user's to say.
        "synth_scenes" => vec![toml::toml! { rooms = 4 }],
        _ => vec![toml::Table::new()],
    }
}

fn nulls(v: &Value, path: &str, out: &mut Vec<String>) {
    match v {
        Value::Null => out.push(path.to_owned()),
        Value::Object(m) => {
            for (k, x) in m {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                nulls(x, &p, out);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                nulls(x, &format!("{path}[{i}]"), out);
            }
        }
        _ => {}
    }
}

/// The key's params as TOML (TOML has no null: unset params are left out).
fn to_toml(v: &Value) -> toml::Value {
    match v {
        Value::Object(m) => toml::Value::Table(
            m.iter()
                .filter(|(_, x)| !x.is_null())
                .map(|(k, x)| (k.clone(), to_toml(x)))
                .collect(),
        ),
        Value::Array(a) => toml::Value::Array(a.iter().map(to_toml).collect()),
        Value::Bool(b) => toml::Value::Boolean(*b),
        Value::String(s) => toml::Value::String(s.clone()),
        Value::Number(n) => match n.as_i64() {
            Some(i) => toml::Value::Integer(i),
            None => toml::Value::Float(n.as_f64().unwrap_or(f64::NAN)),
        },
        Value::Null => toml::Value::Table(toml::Table::new()),
    }
}

/// The top-level params a kind accepts, from serde's refusal of an unknown one
/// ("unknown field `…`, expected one of `a`, `b`, …"; every params struct denies unknown
/// fields).
fn accepted(entry: &pipeline::stage::KindEntry, params: &toml::Table) -> Vec<String> {
    let mut t = params.clone();
    t.insert("not_a_param".into(), toml::Value::Integer(1));
    let Err(e) = entry.build(toml::Value::Table(t)) else {
        panic!("an unknown param was accepted: {params:?}")
    };
    let msg = format!("{e:?}");
    if msg.contains("there are no fields") {
        return Vec::new();
    }
    let list = msg
        .split_once("expected one of")
        .or_else(|| msg.split_once("expected"))
        .unwrap_or_else(|| panic!("no list of params in {msg}"))
        .1;
    list.split('`')
        .skip(1)
        .step_by(2)
        .map(str::to_owned)
        .collect()
}

#[test]
fn every_default_a_stage_runs_with_is_in_its_key() {
    let reg = stages::registry();
    let kinds: Vec<&str> = reg.kind_names().collect();
    assert!(kinds.len() >= 11, "{kinds:?}");
    let mut escaped = Vec::new();
    for kind in kinds {
        let entry = reg.get(kind).unwrap();
        for params in default_params(kind) {
            let method = params
                .get("method")
                .and_then(toml::Value::as_str)
                .unwrap_or("")
                .to_owned();
            let label = format!("{kind} {params:?}");
            let (_, key) = entry
                .build(toml::Value::Table(params.clone()))
                .unwrap_or_else(|e| panic!("{label}: {e:?}"));
            let mut unset = Vec::new();
            nulls(&key, "", &mut unset);
            // Params the key leaves out at their defaults.
            let names = accepted(entry, &params);
            for k in key.as_object().into_iter().flat_map(|m| m.keys()) {
                assert!(names.contains(k), "{label}: `{k}` not in {names:?}");
            }
            unset.extend(names.into_iter().filter(|n| key.get(n).is_none()));
            escaped.extend(
                unset
                    .into_iter()
                    .filter(|path| may_be_unset(kind, &method, path).is_none())
                    .map(|path| format!("{label}: `{path}`")),
            );
            // The key spells every param out: written back into a file, it is the same
            // stage with the same key.
            let (_, again) = entry
                .build(to_toml(&key))
                .unwrap_or_else(|e| panic!("{label}: its key's params do not build: {e:?}"));
            assert_eq!(again, key, "{label}");
        }
    }
    assert!(
        escaped.is_empty(),
        "unset in the cache key: {escaped:#?}. If the stage picks such a value while it runs, \
         resolve it in from_params and return it from checked_params so the key holds it; if \
         unset is itself the setting, or the stage's inputs decide it, say so in may_be_unset"
    );
}

/// Params that set every optional table of a kind (each must build), so that their numeric
/// leaves are seen too; the kinds' defaults are added to these.
fn samples(kind: &str) -> Vec<toml::Table> {
    let t = |s: &str| -> toml::Table { s.parse().unwrap_or_else(|e| panic!("{s}: {e}")) };
    match kind {
        "ingest_mcap" => vec![t(
            "crop = { min_m = [0.0, 0.0, 0.0], max_m = [1.0, 1.0, 1.0] }\n\
             outliers = { radius_m = 0.05, min_neighbours = 2 }",
        )],
        "ingest_scan" => vec![t(
            "crop = { min_m = [0.0, 0.0, 0.0], max_m = [1.0, 1.0, 1.0] }\n\
             transform = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]",
        )],
        "voxelise" => vec![t("point_normals = { merge_m = 0.01 }")],
        "synth_scenes" => vec![t("rooms = 4\n\
             realism = { preset = \"realistic\", wall_yaw_jitter_deg = 3.0, spare_chairs = [0, 2], \
             surface_clutter = 0.5, distractors = [1, 2], notched_rooms = 0.2, viewpoints = 3 }")],
        "train" => vec![
            t("method = \"ssvm_f1\"\nfolds = [0]\nc_grid = [1.0]\n\
               expand = { distance_knots_m = [0.0, 0.5] }"),
            t("method = \"random_undersampling\"\nratio_grid = [1.0]"),
            t("method = \"z_svm\"\nz_grid = [1.0]"),
            t("method = \"linear_svm_tuned\"\nsvm_solver = { cutting_plane_gap = 0.01 }"),
            t("method = \"gradient_boosting\"\ngbt = { trees = 10 }"),
        ],
        "affordance_map" => vec![t("fold = 0")],
        "object_search" => vec![t(
            "start_m = [1.0, 1.0]\nrobot_examples = [[0.6, 0.1, 3.0], [0.7, -0.1, 3.2], \
             [0.5, 0.0, 3.1], [0.8, 0.2, 3.3]]",
        )],
        _ => Vec::new(),
    }
}

/// Every integer and float param of every kind has a bound (`Stage::BOUNDS`), every bound
/// names a param there is, and `docs/param-bounds.md` is the table made from them
/// (`AFFMAP_BLESS=1` rewrites it).
#[test]
fn every_numeric_param_has_a_documented_bound() {
    let reg = stages::registry();
    let mut unbounded = Vec::new();
    let mut unused = Vec::new();
    for kind in reg.kind_names() {
        let entry = reg.get(kind).unwrap();
        let mut seen = std::collections::BTreeSet::new();
        for params in default_params(kind).into_iter().chain(samples(kind)) {
            let label = format!("{kind} {params:?}");
            let (_, key) = entry
                .build(toml::Value::Table(params.clone()))
                .unwrap_or_else(|e| panic!("{label}: {e:?}"));
            for (path, shown, _) in pipeline::stage::numeric_leaves(&to_toml(&key)) {
                if !entry.bounds.iter().any(|b| b.path == path) {
                    unbounded.push(format!("{kind}: `{shown}` (bound path `{path}`)"));
                }
                seen.insert(path);
            }
        }
        unused.extend(
            entry
                .bounds
                .iter()
                .filter(|b| !seen.contains(b.path))
                .map(|b| format!("{kind}: `{}`", b.path)),
        );
    }
    unbounded.sort();
    unbounded.dedup();
    assert!(
        unbounded.is_empty(),
        "numeric params without a bound: {unbounded:#?}; add each to the stage's BOUNDS"
    );
    assert!(
        unused.is_empty(),
        "bounds on params the stage does not have (a typo, or a sample in `samples` missing): \
         {unused:#?}"
    );
    let doc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/param-bounds.md");
    let want = pipeline::stage::bounds_markdown(&reg);
    if std::env::var_os("AFFMAP_BLESS").is_some() {
        std::fs::write(&doc, &want).unwrap();
    }
    let have = std::fs::read_to_string(&doc).unwrap_or_default();
    assert!(
        have == want,
        "{} is not the table the code gives; run `AFFMAP_BLESS=1 cargo test -p affmap-stages \
         --test stage_keys` and commit it",
        doc.display()
    );
}

/// A value outside its bound, NaN or infinite, is refused when the stage is built, naming
/// the param and the range.
#[test]
fn a_value_outside_its_bound_is_refused_with_the_range() {
    let reg = stages::registry();
    let cases = [
        (
            "voxelise",
            "floor = { iterations = 4294967295 }",
            "floor.iterations: must be in [1, 100000]",
        ),
        (
            "object_search",
            "start_m = [nan, nan]",
            "start_m: must be in [-100000, 100000] m",
        ),
        (
            "object_search",
            "temperature = inf",
            "temperature: must be in (0, 1000]",
        ),
        (
            "synth_scenes",
            "rooms = 4\ncamera = { dropout = -inf }",
            "camera.dropout: must be in [0, 0.9)",
        ),
        (
            "train",
            "method = \"ssvm_f1\"\nc_grid = [1.0, nan]",
            "c_grid: must be in (0, 1000000000000]",
        ),
    ];
    for (kind, params, want) in cases {
        let t: toml::Table = params.parse().unwrap();
        let err = match reg.get(kind).unwrap().build(toml::Value::Table(t)) {
            Err(pipeline::stage::BuildError::Param(e)) => e.to_string(),
            Err(e) => panic!("{kind} {params}: not a param error: {e:?}"),
            Ok(_) => panic!("{kind} {params}: accepted"),
        };
        assert!(err.contains(want), "{kind} {params}: {err}");
    }
}

/// A param's default as the docs show it: strings bare in backticks, tables and lists as
/// compact JSON.
fn shown(v: &Value) -> String {
    match v {
        Value::String(s) => format!("`\"{s}\"`"),
        other => format!("`{other}`"),
    }
}

/// The key's params flattened to dotted paths (tables opened; lists kept whole).
fn flat(v: &Value, path: &str, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Object(m) if !m.is_empty() => {
            for (k, x) in m {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                flat(x, &p, out);
            }
        }
        Value::Null => {}
        Value::Object(_) if path.is_empty() => {}
        other => out.push((path.to_owned(), other.clone())),
    }
}

/// The bound text of a dotted param path (lists' elements by `[]`).
fn bound_of(entry: &pipeline::stage::KindEntry, path: &str) -> String {
    entry
        .bounds
        .iter()
        .find(|b| b.path == path || b.path == format!("{path}[]"))
        .map_or(String::new(), |b| {
            format!(
                "{}{}",
                pipeline::stage::interval_text(b.lo, b.hi),
                b.note.trim_end()
            )
        })
}

fn slot_kind(s: &pipeline::Slot) -> &'static str {
    match s.kind {
        pipeline::stage::SlotKind::PerScene => "per scene",
        pipeline::stage::SlotKind::Single => "one",
        pipeline::stage::SlotKind::SceneSet => "scene set",
    }
}

/// Every stage kind's slots, params with their defaults (as its cache key holds them), bounds,
/// and the params that may be unset — `docs/pipelines.md`, generated (`AFFMAP_BLESS=1`
/// rewrites it) and checked current here, so CI fails when the code and the page disagree.
#[test]
fn docs_pipelines_md_is_the_reference_the_code_gives() {
    let reg = stages::registry();
    let mut out = String::from(
        "# Stage kinds: slots, params, defaults and keys\n\n\
         Generated from the code by `cargo test -p affmap-stages --test stage_keys` (which fails \
         when this page is not what the code gives; `AFFMAP_BLESS=1` rewrites it). Per stage \
         kind: whether it runs once per scene or once for the dataset, its `VERSION` (in every \
         key: bumped when its output bytes change), its input and output slots, and every param \
         with its default exactly as the cache key holds it (defaults filled in, including \
         those a stage resolves from other params), with its bound. Every param shown enters \
         the key; optional params that are unset by default are listed with what unset means \
         (they enter the key once set). What each param does is in the kind's module docs \
         (`cargo doc --open`, `stages::<kind>`); the bounds alone are in \
         [param-bounds.md](param-bounds.md).\n",
    );
    let mut kinds: Vec<&str> = reg.kind_names().collect();
    kinds.sort_unstable();
    for kind in kinds {
        let entry = reg.get(kind).unwrap();
        let defaults = default_params(kind);
        let (stage, _) = entry
            .build(toml::Value::Table(defaults[0].clone()))
            .unwrap_or_else(|e| panic!("{kind}: {e:?}"));
        out.push_str(&format!(
            "\n## `{kind}`\n\n{}, version {}.\n",
            match entry.mode {
                pipeline::Mode::PerScene => "Per scene",
                pipeline::Mode::DatasetWide => "Dataset-wide",
            },
            entry.version
        ));
        for (title, slots) in [("Inputs", stage.inputs()), ("Outputs", stage.outputs())] {
            if slots.is_empty() {
                out.push_str(&format!("\n{title}: none.\n"));
                continue;
            }
            out.push_str(&format!("\n{title}:\n\n| slot | | what |\n|---|---|---|\n"));
            for s in slots {
                let mut how = slot_kind(s).to_owned();
                if title == "Inputs" {
                    if !s.required {
                        how.push_str(", optional");
                    }
                    if s.many {
                        how.push_str(", a list");
                    }
                }
                out.push_str(&format!("| `{}` | {how} | {} |\n", s.name, s.doc));
            }
        }
        for params in &defaults {
            let (_, key) = entry
                .build(toml::Value::Table(params.clone()))
                .unwrap_or_else(|e| panic!("{kind}: {e:?}"));
            let method = params
                .get("method")
                .and_then(toml::Value::as_str)
                .unwrap_or_default();
            let mut rows = Vec::new();
            flat(&key, "", &mut rows);
            if method.is_empty() {
                out.push_str("\nParams at their defaults:\n\n");
            } else {
                out.push_str(&format!("\n`method = \"{method}\"`, at its defaults:\n\n"));
            }
            if rows.is_empty() {
                out.push_str("No params.\n");
            } else {
                out.push_str("| param | default | bound |\n|---|---|---|\n");
                for (p, v) in &rows {
                    out.push_str(&format!(
                        "| `{p}` | {} | {} |\n",
                        shown(v),
                        bound_of(entry, p)
                    ));
                }
            }
            // The optional params unset at these defaults.
            let set: std::collections::BTreeSet<&str> = rows
                .iter()
                .map(|(p, _)| p.split('.').next().unwrap_or(p))
                .collect();
            let mut unset: Vec<(String, &str)> = Vec::new();
            // Every key a sample sets that these defaults leave out.
            for sample in samples(kind) {
                for k in sample.keys() {
                    if !set.contains(k.as_str())
                        && let Some(why) = may_be_unset(kind, method, k)
                        && !unset.iter().any(|(u, _)| u == k)
                    {
                        unset.push((k.clone(), why));
                    }
                }
            }
            for k in ALSO_OPTIONAL.iter().filter(|(kd, _)| *kd == kind) {
                if !set.contains(k.1)
                    && let Some(why) = may_be_unset(kind, method, k.1)
                    && !unset.iter().any(|(u, _)| u == k.1)
                {
                    unset.push((k.1.to_owned(), why));
                }
            }
            // A param of another method (`gbt` on the S-SVM) is not this one's to set.
            unset.retain(|(_, why)| !why.starts_with("the method"));
            unset.sort();
            if !unset.is_empty() {
                out.push_str("\nUnset unless given:\n\n");
                for (k, why) in unset {
                    out.push_str(&format!("- `{k}`: unset means {why}.\n"));
                }
            }
        }
    }
    let doc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/pipelines.md");
    if std::env::var_os("AFFMAP_BLESS").is_some() {
        std::fs::write(&doc, &out).unwrap();
    }
    let have = std::fs::read_to_string(&doc).unwrap_or_default();
    assert!(
        have == out,
        "{} is not the reference the code gives; run `AFFMAP_BLESS=1 cargo test -p \
         affmap-stages --test stage_keys` and commit it",
        doc.display()
    );
}

/// Optional params no sample in [`samples`] sets, for the page's "unset" lists.
const ALSO_OPTIONAL: &[(&str, &str)] = &[
    ("ingest_mcap", "crop"),
    ("ingest_mcap", "outliers"),
    ("ingest_scan", "crop"),
    ("ingest_scan", "transform"),
    ("object_labels", "source"),
    ("split", "test_sources"),
    ("voxelise", "point_normals"),
    ("object_search", "robot_examples"),
    ("object_search", "start_m"),
    ("affordance_map", "fold"),
    ("report", "qualitative_method"),
    ("train", "affordances"),
    ("train", "folds"),
    ("train", "part"),
    ("train", "expand"),
    ("train", "svm_solver"),
    ("train", "scale_normals"),
    ("train", "lockstep"),
    ("train", "c_grid"),
    ("train", "ratio_grid"),
    ("train", "z_grid"),
    ("train", "gbt"),
    ("train", "formulation"),
    ("train", "iterate"),
    ("synth_scenes", "realism"),
];
