//! Wiring stages into a DAG: every input names an existing `<stage>.<slot>` (or the dataset's
//! scenes or labels) of a compatible slot kind, per-scene stages have a per-scene input to fan
//! out over, and there is no cycle. Produces a deterministic topological order with levels.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use crate::config::{GraphCtx, InputRef, SceneSource, Source, StageSpec, raw::StageToml};
use crate::hint::DidYouMean;
use crate::stage::{DynStage, Mode, SlotKind};

/// A stage whose params parsed: (name, raw table, kind, stage, canonical params).
pub type Built<'a> = (
    String,
    &'a StageToml,
    &'static str,
    Arc<dyn DynStage>,
    serde_json::Value,
);

fn slot_kind_name(k: SlotKind) -> &'static str {
    match k {
        SlotKind::PerScene => "per-scene",
        SlotKind::Single => "single",
        SlotKind::SceneSet => "scene-set",
    }
}

/// Validate and order the stages. Problems go to `ctx`; the result is meaningful only when
/// none were reported.
pub fn wire(
    ctx: &mut GraphCtx<'_, '_>,
    built: Vec<Built<'_>>,
    sources: &[SceneSource],
    base_dir: &std::path::Path,
    pipeline_name: &str,
    split_parts: bool,
) -> Vec<StageSpec> {
    let by_name: BTreeMap<String, Arc<dyn DynStage>> = built
        .iter()
        .map(|(n, _, _, s, _)| (n.clone(), Arc::clone(s)))
        .collect();
    let source_dep = source_stages(ctx, &by_name, sources);
    let w = Wiring {
        by_name,
        source_dep,
        has_labels: sources.iter().any(|s| s.labels.is_some()),
        base_dir,
    };
    let mut specs: BTreeMap<String, StageSpec> = BTreeMap::new();
    for (name, st_toml, kind, stage, params) in built {
        let (inputs, deps) = w.inputs(ctx, &name, st_toml, kind, stage.as_ref());
        check_exports(ctx, &name, st_toml, kind, stage.as_ref());
        check_declared_inputs(ctx, &name, st_toml, kind, stage.as_ref());
        let export = export_targets(st_toml, base_dir, pipeline_name);
        specs.insert(
            name.clone(),
            StageSpec {
                name,
                kind,
                version: stage.version(),
                mode: stage.mode(),
                stage,
                params,
                inputs,
                deps: deps.into_iter().collect(),
                export,
                level: 0,
                parts: Vec::new(),
            },
        );
    }
    if ctx.has_errors() {
        return Vec::new();
    }
    if let Some(cycle) = find_cycle(&specs) {
        ctx.err(
            &["stages", cycle[0].as_str()],
            true,
            format!("stages form a cycle: {}", cycle.join(" -> ")),
        );
        return Vec::new();
    }
    if split_parts {
        cut_into_parts(ctx, &mut specs);
    }
    topo_order(specs)
}

/// The dataset's sources that are stage outputs (`scenes = { stage = "…" }`, labels likewise):
/// `"scenes"` | `"labels"` → the stages that make them. Each must name a dataset-wide stage's
/// output of the right kind.
fn source_stages(
    ctx: &mut GraphCtx<'_, '_>,
    by_name: &BTreeMap<String, Arc<dyn DynStage>>,
    sources: &[SceneSource],
) -> BTreeMap<&'static str, BTreeSet<String>> {
    let mut source_dep: BTreeMap<&'static str, BTreeSet<String>> = BTreeMap::new();
    for src in sources {
        for (which, s) in [
            ("scenes", Some(&src.scenes)),
            ("labels", src.labels.as_ref()),
        ] {
            let Some(Source::Stage { stage, slot }) = s else {
                continue;
            };
            let mut path: Vec<&str> = vec!["dataset", "scenes"];
            if let Some(n) = &src.name {
                path.push(n);
                if which == "labels" {
                    path.push("labels");
                }
            } else if which == "labels" {
                path = vec!["dataset", "labels"];
            }
            path.push("stage");
            let Some(st) = by_name.get(stage.as_str()) else {
                let hint = DidYouMean::new(stage, by_name.keys().map(String::as_str));
                ctx.err(&path, false, format!("no stage named {stage:?}{hint}"));
                continue;
            };
            let want = if which == "scenes" {
                SlotKind::SceneSet
            } else {
                SlotKind::Single
            };
            match st.outputs().iter().find(|s| s.name == slot) {
                None => {
                    let outs: Vec<&str> = st.outputs().iter().map(|s| s.name).collect();
                    let hint = DidYouMean::new(slot, outs.iter().copied());
                    ctx.err(
                        &path,
                        false,
                        format!(
                            "stage {stage:?} ({}) has no output {slot:?}{hint} (outputs: {})",
                            st.kind(),
                            outs.join(", ")
                        ),
                    );
                }
                Some(s) if s.kind != want || st.mode() != Mode::DatasetWide => ctx.err(
                    &path,
                    false,
                    format!(
                        "{stage}.{slot} is a {} output; dataset.{which} needs a {} output of a \
                         dataset-wide stage",
                        slot_kind_name(s.kind),
                        slot_kind_name(want)
                    ),
                ),
                Some(_) => {
                    source_dep.entry(which).or_default().insert(stage.clone());
                }
            }
        }
    }
    source_dep
}

/// What wiring one stage's inputs needs to know of the whole pipeline.
struct Wiring<'a> {
    by_name: BTreeMap<String, Arc<dyn DynStage>>,
    /// [`source_stages`].
    source_dep: BTreeMap<&'static str, BTreeSet<String>>,
    has_labels: bool,
    base_dir: &'a std::path::Path,
}

impl Wiring<'_> {
    /// A stage's inputs as written, each checked against the slot it fills, and the stages
    /// they make it depend on.
    fn inputs(
        &self,
        ctx: &mut GraphCtx<'_, '_>,
        name: &str,
        st_toml: &StageToml,
        kind: &str,
        stage: &dyn DynStage,
    ) -> (BTreeMap<&'static str, InputRef>, BTreeSet<String>) {
        let mut inputs: BTreeMap<&'static str, InputRef> = BTreeMap::new();
        let mut deps: BTreeSet<String> = BTreeSet::new();
        let declared = stage.inputs();
        for (slot_name, wiring) in &st_toml.inputs {
            let path = ["stages", name, "inputs", slot_name.as_str()];
            let Some(slot) = declared.iter().find(|s| s.name == slot_name) else {
                let hint = DidYouMean::new(slot_name, declared.iter().map(|s| s.name));
                let list: Vec<&str> = declared.iter().map(|s| s.name).collect();
                ctx.err(
                    &path,
                    true,
                    format!(
                        "stage kind {kind:?} has no input {slot_name:?}{hint} (inputs: {})",
                        if list.is_empty() {
                            "none".to_owned()
                        } else {
                            list.join(", ")
                        }
                    ),
                );
                continue;
            };
            let is_list = matches!(wiring, crate::config::raw::InputToml::Many(_));
            if is_list && !slot.many {
                ctx.err(
                    &path,
                    false,
                    format!("input {slot_name:?} of kind {kind:?} takes one artefact, not a list"),
                );
                continue;
            }
            if is_list && wiring.targets().is_empty() {
                ctx.err(&path, false, "the list names no artefact".to_owned());
                continue;
            }
            let outside = match wiring {
                crate::config::raw::InputToml::Bundle { bundle } => Some((bundle, true)),
                crate::config::raw::InputToml::Dir { dir } => Some((dir, false)),
                _ => None,
            };
            if let Some((dir, is_bundle)) = outside {
                if let Some(r) = self.outside(ctx, &path, slot, kind, dir, is_bundle) {
                    inputs.insert(slot.name, r);
                }
                continue;
            }
            let mut refs: Vec<InputRef> = Vec::new();
            for target in wiring.targets() {
                refs.extend(self.target(ctx, &path, slot, kind, target, &mut deps));
            }
            if is_list {
                if refs.iter().any(|r| !matches!(r, InputRef::Stage { .. })) {
                    ctx.err(
                        &path,
                        false,
                        "a list input names stage outputs only (\"<stage>.<slot>\")".to_owned(),
                    );
                    continue;
                }
                inputs.insert(slot.name, InputRef::Many(refs));
            } else if let Some(r) = refs.pop() {
                inputs.insert(slot.name, r);
            }
        }
        (inputs, deps)
    }

    /// An input from outside the store: a bundle directory or a plain directory, relative to
    /// the pipeline file's directory; it must exist and fill a single slot.
    fn outside(
        &self,
        ctx: &mut GraphCtx<'_, '_>,
        path: &[&str],
        slot: &crate::stage::Slot,
        kind: &str,
        dir: &str,
        is_bundle: bool,
    ) -> Option<InputRef> {
        let what = if is_bundle {
            "bundle directory"
        } else {
            "directory"
        };
        let slot_name = slot.name;
        if slot.kind != SlotKind::Single {
            ctx.err(
                path,
                false,
                format!(
                    "input {slot_name:?} of kind {kind:?} takes a {} input; a {what} is a \
                     single artefact",
                    slot_kind_name(slot.kind)
                ),
            );
            return None;
        }
        if dir.is_empty() {
            ctx.err(path, false, format!("the {what} is empty"));
            return None;
        }
        let full = self.base_dir.join(dir);
        if !full.is_dir() {
            let how = if is_bundle {
                "export one from the training pipeline (a bundle stage with export = \
                 { bundle = \"…\" })"
            } else {
                "make it, or correct the path"
            };
            ctx.err(
                path,
                false,
                format!(
                    "the {what} {dir:?} ({}) does not exist: {how}; the path is relative to the \
                     pipeline file's directory",
                    full.display()
                ),
            );
            return None;
        }
        Some(if is_bundle {
            InputRef::Bundle(full)
        } else {
            InputRef::Dir(full)
        })
    }

    /// One `"<stage>.<slot>"` or `"dataset.…"` an input names: what it refers to (also when
    /// it is then found to be of the wrong kind or format, reported to `ctx`), adding the
    /// stages it depends on to `deps`; `None` when it names nothing.
    fn target(
        &self,
        ctx: &mut GraphCtx<'_, '_>,
        path: &[&str],
        slot: &crate::stage::Slot,
        kind: &str,
        target: &str,
        deps: &mut BTreeSet<String>,
    ) -> Option<InputRef> {
        let slot_name = slot.name;
        let Some((tstage, tslot)) = target.split_once('.') else {
            ctx.err(
                path,
                false,
                format!("expected \"<stage>.<slot>\" or \"dataset.scenes\", got {target:?}"),
            );
            return None;
        };
        // What the target provides (and, for a stage output, its format when it is not the
        // one this input reads).
        let (r, provided, wrong_format) = if tstage == "dataset" {
            match tslot {
                "scenes" => {
                    deps.extend(self.source_dep.get("scenes").into_iter().flatten().cloned());
                    (InputRef::Scenes, SlotKind::PerScene, None)
                }
                "labels" => {
                    if !self.has_labels {
                        ctx.err(
                            path,
                            false,
                            "reads \"dataset.labels\", but the dataset declares no labels; \
                             add labels = { glob = \"…\" } or labels = { stage = \"…\" } \
                             ([dataset], or the table of the named source they label)",
                        );
                        return None;
                    }
                    deps.extend(self.source_dep.get("labels").into_iter().flatten().cloned());
                    (InputRef::Labels, SlotKind::Single, None)
                }
                other => {
                    let hint = DidYouMean::new(other, ["scenes", "labels"]);
                    ctx.err(
                        path,
                        false,
                        format!(
                            "the dataset has no {other:?}{hint} (use dataset.scenes or \
                             dataset.labels)"
                        ),
                    );
                    return None;
                }
            }
        } else {
            let Some(up) = self.by_name.get(tstage) else {
                let hint = DidYouMean::new(tstage, self.by_name.keys().map(String::as_str));
                ctx.err(
                    path,
                    false,
                    format!("reads {target:?}, but no stage is named {tstage:?}{hint}"),
                );
                return None;
            };
            let Some(out) = up.outputs().iter().find(|s| s.name == tslot) else {
                let outs: Vec<&str> = up.outputs().iter().map(|s| s.name).collect();
                let hint = DidYouMean::new(tslot, outs.iter().copied());
                ctx.err(
                    path,
                    false,
                    format!(
                        "reads {target:?}, but stage {tstage:?} ({}) has no output \
                         {tslot:?}{hint} (outputs: {})",
                        up.kind(),
                        outs.join(", ")
                    ),
                );
                return None;
            };
            let wrong_format =
                (!(out.format == slot.format || out.format.is_empty() || slot.format.is_empty()))
                    .then(|| {
                        format!(
                            "input {slot_name:?} of kind {kind:?} reads a {:?} artefact ({}), but \
                     {target:?} is a {:?} artefact ({}); wire it to a stage's {:?} output",
                            slot.format, slot.doc, out.format, out.doc, slot.format
                        )
                    });
            deps.insert(tstage.to_owned());
            let r = InputRef::Stage {
                stage: tstage.into(),
                slot: tslot.into(),
            };
            if out.kind == SlotKind::SceneSet {
                ctx.err(
                    path,
                    false,
                    format!(
                        "{target:?} is a scene set: name it as [dataset] scenes = {{ stage = \
                         \"{target}\" }} and read \"dataset.scenes\" instead"
                    ),
                );
                return Some(r);
            }
            let provided = if up.mode() == Mode::PerScene {
                SlotKind::PerScene
            } else {
                out.kind
            };
            (r, provided, wrong_format)
        };
        if provided != slot.kind {
            ctx.err(
                path,
                false,
                format!(
                    "input {slot_name:?} of kind {kind:?} takes a {} input, but {target:?} is {}",
                    slot_kind_name(slot.kind),
                    slot_kind_name(provided)
                ),
            );
        } else if let Some(msg) = wrong_format {
            ctx.err(path, false, msg);
        }
        Some(r)
    }
}

/// Only a dataset-wide stage's outputs can be exported, and only those it has.
fn check_exports(
    ctx: &mut GraphCtx<'_, '_>,
    name: &str,
    st_toml: &StageToml,
    kind: &str,
    stage: &dyn DynStage,
) {
    for slot in st_toml.export.iter().flat_map(|e| e.keys()) {
        let outs = stage.outputs();
        if !outs.iter().any(|o| o.name == slot) || stage.mode() == Mode::PerScene {
            let hint = DidYouMean::new(slot, outs.iter().map(|o| o.name));
            ctx.err(
                &["stages", name, "export", slot.as_str()],
                true,
                format!(
                    "only a dataset-wide stage's output can be exported; {kind:?} has no such \
                     output {slot:?}{hint}"
                ),
            );
        }
    }
}

/// Every required input is wired, and a per-scene kind has a per-scene input to fan out over.
fn check_declared_inputs(
    ctx: &mut GraphCtx<'_, '_>,
    name: &str,
    st_toml: &StageToml,
    kind: &str,
    stage: &dyn DynStage,
) {
    let declared = stage.inputs();
    for slot in declared {
        if slot.required && !st_toml.inputs.contains_key(slot.name) {
            ctx.err(
                &["stages", name, "inputs"],
                true,
                format!(
                    "missing input {:?} ({}): {}",
                    slot.name,
                    slot_kind_name(slot.kind),
                    slot.doc
                ),
            );
        }
    }
    if stage.mode() == Mode::PerScene && !declared.iter().any(|s| s.kind == SlotKind::PerScene) {
        ctx.err(
            &["stages", name, "kind"],
            false,
            format!(
                "per-scene kind {kind:?} declares no per-scene input (a bug in the stage kind)"
            ),
        );
    }
}

/// Where each exported slot goes: `{name}` is the pipeline's name, relative paths are the
/// pipeline file's directory's.
fn export_targets(
    st_toml: &StageToml,
    base_dir: &std::path::Path,
    pipeline_name: &str,
) -> BTreeMap<String, crate::export_dir::ExportTarget> {
    st_toml
        .export
        .iter()
        .flatten()
        .map(|(slot, e)| {
            (
                slot.clone(),
                crate::export_dir::ExportTarget {
                    written: e.path().to_owned(),
                    dest: crate::export_dir::normalise(
                        &base_dir.join(e.path().replace("{name}", pipeline_name)),
                    ),
                    outside_project: e.outside_project(),
                },
            )
        })
        .collect()
}

/// `[tasks] split_parts`: every dataset-wide stage whose kind cuts it into parts
/// ([`crate::stage::Stage::parts`]) becomes one stage instance `<name>@<part>` per part —
/// the same kind, inputs and dependencies, the part's params — and, under its own name, the
/// gather of their outputs: its exports and every reader of its outputs stay as written.
fn cut_into_parts(ctx: &mut GraphCtx<'_, '_>, specs: &mut BTreeMap<String, StageSpec>) {
    let names: Vec<String> = specs.keys().cloned().collect();
    for name in names {
        let Some(s) = specs.get(&name) else { continue };
        if s.mode != Mode::DatasetWide {
            continue;
        }
        let parts = match s.stage.parts() {
            Ok(p) => p,
            Err(e) => {
                ctx.err(&["stages", name.as_str(), "params"], false, e);
                continue;
            }
        };
        if parts.is_empty() {
            continue;
        }
        let mut refs = Vec::new();
        let mut part_names = Vec::new();
        let mut part_specs = Vec::new();
        for part in parts {
            let pn = format!("{name}@{}", part.name);
            refs.extend(s.stage.outputs().iter().map(|o| InputRef::Stage {
                stage: pn.clone(),
                slot: o.name.to_owned(),
            }));
            part_specs.push(StageSpec {
                name: pn.clone(),
                kind: s.kind,
                version: s.version,
                mode: Mode::DatasetWide,
                stage: part.stage,
                params: part.params,
                inputs: s.inputs.clone(),
                deps: s.deps.clone(),
                export: BTreeMap::new(),
                level: 0,
                parts: Vec::new(),
            });
            part_names.push(pn);
        }
        for p in part_specs {
            specs.insert(p.name.clone(), p);
        }
        if let Some(s) = specs.get_mut(&name) {
            s.stage = Arc::new(crate::stage::Gather(Arc::clone(&s.stage)));
            s.inputs = BTreeMap::from([("parts", InputRef::Many(refs))]);
            let mut deps = part_names.clone();
            deps.sort();
            s.deps = deps;
            s.parts = part_names;
        }
    }
}

/// A cycle as a list of names whose first and last entries are equal, if any.
fn find_cycle(specs: &BTreeMap<String, StageSpec>) -> Option<Vec<String>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        Active,
        Done,
    }
    fn visit(
        n: &str,
        specs: &BTreeMap<String, StageSpec>,
        marks: &mut BTreeMap<String, Mark>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        marks.insert(n.to_owned(), Mark::Active);
        stack.push(n.to_owned());
        for d in specs.get(n).map(|s| s.deps.as_slice()).unwrap_or_default() {
            match marks.get(d.as_str()).copied().unwrap_or(Mark::New) {
                Mark::Active => {
                    let start = stack.iter().position(|s| s == d).unwrap_or(0);
                    // Report in data-flow order: producer first.
                    let mut cyc: Vec<String> = stack[start..].to_vec();
                    cyc.reverse();
                    cyc.insert(0, d.clone());
                    cyc.pop();
                    cyc.push(d.clone());
                    return Some(cyc);
                }
                Mark::New => {
                    if let Some(c) = visit(d, specs, marks, stack) {
                        return Some(c);
                    }
                }
                Mark::Done => {}
            }
        }
        stack.pop();
        marks.insert(n.to_owned(), Mark::Done);
        None
    }
    let mut marks: BTreeMap<String, Mark> = BTreeMap::new();
    for n in specs.keys() {
        if marks.get(n.as_str()).copied().unwrap_or(Mark::New) == Mark::New {
            let mut stack = Vec::new();
            if let Some(c) = visit(n, specs, &mut marks, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}

/// Kahn's algorithm, ties broken by name; level = longest path from a root.
fn topo_order(mut specs: BTreeMap<String, StageSpec>) -> Vec<StageSpec> {
    let mut order: Vec<StageSpec> = Vec::with_capacity(specs.len());
    let mut placed: BTreeMap<String, usize> = BTreeMap::new();
    while !specs.is_empty() {
        let ready: Vec<String> = specs
            .iter()
            .filter(|(_, s)| s.deps.iter().all(|d| placed.contains_key(d)))
            .map(|(n, _)| n.clone())
            .collect();
        if ready.is_empty() {
            break; // unreachable: cycles were rejected
        }
        for n in ready {
            if let Some(mut s) = specs.remove(&n) {
                s.level = s
                    .deps
                    .iter()
                    .filter_map(|d| placed.get(d))
                    .map(|l| l + 1)
                    .max()
                    .unwrap_or(0);
                placed.insert(n, s.level);
                order.push(s);
            }
        }
    }
    order.sort_by(|a, b| a.level.cmp(&b.level).then_with(|| a.name.cmp(&b.name)));
    order
}
