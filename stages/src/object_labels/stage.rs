//! The `object_labels` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, closed};
use pipeline::{Bound, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::boxes::{annotate, read_boxes};
use super::geometry::{Floor, FreeFloor, Surface, principal_axis, quantile, seat_surface, surface};
use super::rules::{ClassNames, Rule, default_rules, norm};
use crate::core::affordance::Affordance;
use crate::core::formats::cloud::{SceneCloud, cloud_file, read_parquet};
use crate::core::formats::labels::{LabelRecord, write_label_file};
use crate::core::geom::{rect_boxes, theta_facing};

/// What to do with a class id the class table does not name.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Unknown {
    /// The scene fails, naming the ids.
    #[default]
    Fail,
    /// Their points are treated as unannotated (counted in `objects.json`).
    Ignore,
}

/// `object_labels` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectLabelsParams {
    /// The named scene source whose scenes it labels (the others are passed over), written
    /// as that source names them, for `[dataset.scenes.<source>] labels = { stage = … }`;
    /// unset: every scene, under its id (a dataset with one unnamed source).
    pub source: Option<String>,
    /// The scene cloud's column of class ids.
    pub class_column: String,
    /// The scene cloud's column of instance ids.
    pub instance_column: String,
    /// How class ids are named: `"nyu40"` or `{ "5" = "chair", … }`.
    pub class_names: ClassNames,
    /// Classes that are floor.
    pub floor_classes: Vec<String>,
    /// Instance ids that mean "no object".
    pub no_instance: Vec<i64>,
    /// Objects with fewer points are left out (named in `objects.json`).
    pub min_points: u64,
    /// Half the width of every box's heading range, radians.
    pub theta_tol_rad: f64,
    /// Class ids the table does not name.
    pub unknown_classes: Unknown,
    /// The rules, one per affordance and kind of object.
    pub rules: Vec<Rule>,
}

impl Default for ObjectLabelsParams {
    fn default() -> Self {
        Self {
            source: None,
            class_column: "class".into(),
            instance_column: "instance".into(),
            class_names: ClassNames::Builtin("nyu40".into()),
            floor_classes: ["floor", "floor_mat", "rug", "carpet"]
                .map(String::from)
                .to_vec(),
            no_instance: vec![-1, 0],
            min_points: 50,
            theta_tol_rad: 0.3,
            unknown_classes: Unknown::Fail,
            rules: default_rules(),
        }
    }
}

/// The stage.
#[derive(Debug, Clone)]
pub struct ObjectLabels {
    p: ObjectLabelsParams,
    classes: BTreeMap<i64, String>,
}

impl Stage for ObjectLabels {
    const KIND: &'static str = "object_labels";
    const MODEL_SETTINGS: &'static [&'static str] = &[];
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::DatasetWide;
    type Params = ObjectLabelsParams;
    const BOUNDS: &'static [ParamBound] = &[
        pipeline::stage::bounded("no_instance[]", Bound::Unbounded, Bound::Unbounded),
        closed("min_points", 1.0, 1e9),
        closed("theta_tol_rad", 0.0, std::f64::consts::PI),
        closed("rules[].seat_band_m[]", 0.0, 3.0).note(" m"),
        closed("rules[].torso_above_seat_m[]", 0.0, 2.0).note(" m"),
        closed("rules[].from_back_m[]", 0.0, 2.0).note(" m"),
        closed("rules[].lateral_inset_m", 0.0, 2.0).note(" m"),
        closed("rules[].back_above_seat_m", 0.0, 2.0).note(" m"),
        closed("rules[].half_width_m", 0.01, 2.0).note(" m"),
        closed("rules[].toward_surface_m", -1.0, 1.0).note(" m"),
        closed("rules[].surface_band_m[]", 0.0, 3.0).note(" m"),
        closed("rules[].within_m", 0.0, 5.0).note(" m"),
        closed("rules[].from_edge_m[]", 0.0, 3.0).note(" m"),
        closed("rules[].end_inset_m", 0.0, 5.0).note(" m"),
        closed("rules[].torso_above_floor_m[]", 0.0, 3.0).note(" m"),
        closed("rules[].clear_band_m[]", 0.0, 3.0).note(" m"),
        closed("rules[].max_blocked", 0.0, 1.0),
        closed("rules[].min_floor_seen", 0.0, 1.0),
    ];

    fn from_params(p: ObjectLabelsParams) -> Result<Self, ParamError> {
        let classes = p
            .class_names
            .table()
            .map_err(|m| ParamError::invalid("class_names", &p.class_names, &m))?;
        for (i, r) in p.rules.iter().enumerate() {
            let key = format!("rules[{i}]");
            Affordance::parse(r.affordance()).map_err(|m| {
                ParamError::invalid(&format!("{key}.affordance"), r.affordance(), &m)
            })?;
            if r.classes().is_empty() {
                return Err(ParamError::invalid(
                    &format!("{key}.classes"),
                    r.classes(),
                    "names no class",
                ));
            }
            for (name, b) in r.bands() {
                if b[0].partial_cmp(&b[1]) != Some(std::cmp::Ordering::Less) {
                    return Err(ParamError::invalid(
                        &format!("{key}.{name}"),
                        b,
                        "needs low < high",
                    ));
                }
            }
        }
        for k in [&p.class_column, &p.instance_column] {
            if k.trim().is_empty() {
                return Err(ParamError::invalid("class_column", k, "must not be empty"));
            }
        }
        Ok(Self { p, classes })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene(
                "cloud",
                "scene clouds with class and instance columns (ingest_scan)",
            ),
            Slot::single(
                "objects",
                "one row per object with an oriented box (objects.parquet, as synth_scenes writes it): annotates the clouds instead of their columns",
            )
            .optional(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single(
            "labels",
            "labels.parquet: the boxes the rules give; objects.json: every object and why it got its boxes or none",
        )];
        O
    }
    fn describe(&self) -> String {
        let a: Vec<&str> = self.p.rules.iter().map(Rule::affordance).collect();
        format!("annotated objects → affordance boxes ({})", a.join(", "))
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let mut clouds = ctx.input("cloud")?.per_scene()?.clone();
        if let Some(src) = &self.p.source {
            let prefix = format!("{src}.");
            clouds = clouds
                .into_iter()
                .filter_map(|(k, v)| k.strip_prefix(&prefix).map(|n| (n.to_owned(), v)))
                .collect();
            if clouds.is_empty() {
                return Err(StageError::Failed(format!(
                    "source = {src:?}: no scene of the input comes from a scene source of that name"
                )));
            }
        }
        ctx.progress().set_length(clouds.len() as u64, "scenes");
        let mut rows = Vec::new();
        let mut objects = serde_json::Map::new();
        let mut warnings = Vec::new();
        let boxes = match ctx.input_opt("objects") {
            None => None,
            Some(i) => {
                let files: Vec<_> = i
                    .files()?
                    .into_iter()
                    .filter(|f| f.extension().is_some_and(|e| e == "parquet"))
                    .collect();
                let mut all = BTreeMap::new();
                for f in &files {
                    all.extend(read_boxes(f)?);
                }
                Some(all)
            }
        };
        for (scene, dir) in &clouds {
            let path = cloud_file(dir);
            let mut cloud = read_parquet(&path)?;
            let mut classes = self.classes.clone();
            if let Some(b) = &boxes {
                let none = Vec::new();
                let objs = b.get(scene).unwrap_or(&none);
                classes = annotate(
                    &mut cloud,
                    objs,
                    &self.p.class_column,
                    &self.p.instance_column,
                );
            }
            let out = label_scene(&self.p, &classes, scene, &cloud)
                .map_err(|m| StageError::invalid_input(&path, format!("scene {scene}: {m}")))?;
            warnings.extend(out.warnings.iter().map(|w| format!("scene {scene}: {w}")));
            rows.extend(out.rows);
            objects.insert(scene.clone(), serde_json::Value::Array(out.objects));
            ctx.progress().inc(1);
        }
        for w in warnings {
            ctx.warn(w);
        }
        let dir = ctx.output_dir("labels")?;
        write_label_file(&dir.join("labels.parquet"), &rows)?;
        let text = serde_json::to_string_pretty(&objects)
            .map_err(|e| StageError::Failed(format!("objects.json: {e}")))?;
        std::fs::write(dir.join("objects.json"), text)
            .map_err(|e| StageError::io("write", dir.join("objects.json"), e))?;
        let mut s = RunSummary::default().with_rows("labels/labels.parquet", rows.len() as u64);
        for r in &self.p.rules {
            let n = rows
                .iter()
                .filter(|x| x.affordance == r.affordance())
                .count();
            s = s.with_metric(&format!("boxes_{}", r.affordance()), serde_json::json!(n));
        }
        Ok(s)
    }
}

/// What labelling one scene gave.
#[derive(Debug, Clone, Default)]
pub struct SceneLabels {
    /// The boxes.
    pub rows: Vec<LabelRecord>,
    /// Per object: id, class, points, and what each rule made of it.
    pub objects: Vec<serde_json::Value>,
    /// What a person should know (mixed instances, a floor guessed).
    pub warnings: Vec<String>,
}

/// An annotated object.
struct Obj {
    id: i64,
    class: String,
    pts: Vec<[f64; 3]>,
}

fn integral(v: f64, what: &str) -> Result<i64, String> {
    if v.fract() != 0.0 || !v.is_finite() {
        return Err(format!("{what} {v} is not an integer id"));
    }
    Ok(v as i64)
}

/// Label one scene's cloud by the rules.
///
/// # Errors
/// A missing class or instance column (naming the columns there are), a class id the table
/// does not name (with `unknown_classes = "fail"`), a non-integer id.
pub fn label_scene(
    p: &ObjectLabelsParams,
    classes: &BTreeMap<i64, String>,
    scene: &str,
    cloud: &SceneCloud,
) -> Result<SceneLabels, String> {
    let col = |name: &str| {
        cloud.extra.iter().find(|e| e.name == *name).ok_or_else(|| {
            let have: Vec<&str> = cloud.extra.iter().map(|e| e.name.as_str()).collect();
            format!(
                "the cloud has no {name:?} column (its per-point columns: {}); name the \
                 annotation columns with class_column and instance_column",
                if have.is_empty() {
                    "none".to_owned()
                } else {
                    have.join(", ")
                }
            )
        })
    };
    let cls = &col(&p.class_column)?.values;
    let ins = &col(&p.instance_column)?.values;
    let mut out = SceneLabels::default();
    let mut unknown: BTreeMap<i64, usize> = BTreeMap::new();
    let floor_set: Vec<String> = p.floor_classes.iter().map(|c| norm(c)).collect();
    let mut floor_pts = Vec::new();
    let mut is_floor = vec![false; cloud.len()];
    let mut by_inst: BTreeMap<i64, (Vec<usize>, BTreeMap<String, usize>)> = BTreeMap::new();
    for (i, floor_flag) in is_floor.iter_mut().enumerate() {
        let c = integral(cls.f64_at(i), "class")?;
        let name = match classes.get(&c) {
            Some(n) => n,
            None => {
                *unknown.entry(c).or_default() += 1;
                continue;
            }
        };
        let pt = [cloud.x[i], cloud.y[i], cloud.z[i]];
        if floor_set.contains(name) {
            floor_pts.push(pt);
            *floor_flag = true;
            continue;
        }
        let id = integral(ins.f64_at(i), "instance")?;
        if p.no_instance.contains(&id) {
            continue;
        }
        let e = by_inst.entry(id).or_default();
        e.0.push(i);
        *e.1.entry(name.clone()).or_default() += 1;
    }
    if !unknown.is_empty() {
        let list: Vec<String> = unknown
            .iter()
            .map(|(c, n)| format!("{c} ({n} points)"))
            .collect();
        if p.unknown_classes == Unknown::Fail {
            return Err(format!(
                "class ids the class table does not name: {}; add them to class_names, or set \
                 unknown_classes = \"ignore\"",
                list.join(", ")
            ));
        }
        out.warnings.push(format!(
            "class ids left out as unannotated: {}",
            list.join(", ")
        ));
    }
    if floor_pts.is_empty() {
        // No floor class: the lowest 5 cm of the scan.
        let mut z = cloud.z.clone();
        z.sort_by(f64::total_cmp);
        let low = z.get(z.len() / 50).copied().unwrap_or(0.0);
        for (i, floor_flag) in is_floor.iter_mut().enumerate() {
            if cloud.z[i] < low + 0.05 {
                floor_pts.push([cloud.x[i], cloud.y[i], cloud.z[i]]);
                *floor_flag = true;
            }
        }
        out.warnings.push(format!(
            "no point is of a floor class ({}): the floor is taken as the lowest 5 cm of the scan",
            p.floor_classes.join(", ")
        ));
    }
    let floor = Floor::new(&floor_pts);
    let all: Vec<[f64; 3]> = (0..cloud.len())
        .map(|i| [cloud.x[i], cloud.y[i], cloud.z[i]])
        .collect();
    let mut objs = Vec::new();
    for (id, (idx, counts)) in by_inst {
        let (class, n) = counts
            .iter()
            .max_by_key(|(_, n)| **n)
            .map(|(c, n)| (c.clone(), *n))
            .unwrap_or_default();
        if n * 10 < idx.len() * 9 {
            out.warnings.push(format!(
                "instance {id} mixes classes {counts:?}; it is taken as {class}"
            ));
        }
        if (idx.len() as u64) < p.min_points {
            out.objects.push(serde_json::json!({
                "instance": id, "class": class, "points": idx.len(),
                "left_out": format!("fewer than min_points = {}", p.min_points),
            }));
            continue;
        }
        objs.push(Obj {
            id,
            class,
            pts: idx.iter().map(|&i| all[i]).collect(),
        });
    }
    let tol = p.theta_tol_rad;
    let mut notes: BTreeMap<i64, Vec<serde_json::Value>> = BTreeMap::new();
    let floor_under = |o: &Obj| {
        let n = o.pts.len() as f64;
        let cx = o.pts.iter().map(|q| q[0]).sum::<f64>() / n;
        let cy = o.pts.iter().map(|q| q[1]).sum::<f64>() / n;
        floor.at(cx, cy)
    };
    let push = |rows: &mut Vec<LabelRecord>,
                aff: &str,
                o: &Obj,
                boxes: Vec<([f64; 2], [f64; 2])>,
                z: [f64; 2],
                th: f64,
                full_turn: bool| {
        let theta = if full_turn {
            [0.0, std::f64::consts::TAU]
        } else {
            [th - tol, th + tol]
        };
        for (x, y) in boxes {
            rows.push(LabelRecord {
                scene: scene.to_owned(),
                affordance: aff.to_owned(),
                bounds: [x[0], x[1], y[0], y[1], z[0], z[1], theta[0], theta[1]],
                source: format!("object_labels:{aff}:{}#{}", o.class, o.id),
            });
        }
    };
    for rule in &p.rules {
        let wanted: Vec<String> = rule.classes().iter().map(|c| norm(c)).collect();
        // What a rule reads of the whole scene, found once for all its objects: the work
        // tops (and their surfaces) a seat may face; the free floor a standing strip needs.
        let tops: Vec<(Surface, &Obj)> = match rule {
            Rule::SeatAtSurface {
                surface_classes,
                surface_band_m,
                ..
            } => {
                let classes: Vec<String> = surface_classes.iter().map(|c| norm(c)).collect();
                objs.iter()
                    .filter(|t| classes.contains(&t.class))
                    .filter_map(|t| Some((surface(&t.pts, floor_under(t), *surface_band_m)?, t)))
                    .collect()
            }
            _ => Vec::new(),
        };
        let mut free: Option<FreeFloor> = None;
        for o in objs.iter().filter(|o| wanted.contains(&o.class)) {
            let f = floor_under(o);
            let before = out.rows.len();
            let said = match rule {
                Rule::Seat {
                    affordance,
                    seat_band_m,
                    torso_above_seat_m,
                    from_back_m,
                    lateral_inset_m,
                    back_above_seat_m,
                    ..
                } => match seat_surface(&o.pts, f, *seat_band_m, *back_above_seat_m) {
                    None => format!(
                        "no seat surface between {:.2} and {:.2} m above the floor",
                        seat_band_m[0], seat_band_m[1]
                    ),
                    Some(s) => {
                        let z = [
                            f + s.height + torso_above_seat_m[0],
                            f + s.height + torso_above_seat_m[1],
                        ];
                        match back_of(&s, &o.pts, *back_above_seat_m) {
                            Some((front, lateral)) => {
                                // The seat in the back's frame: depth along `front`, width
                                // along `lateral`, from the seat layer's points.
                                let layer = seat_layer(&o.pts, &s);
                                let along = |p: &[f64; 2], a: [f64; 2]| {
                                    (p[0] - s.centre[0]) * a[0] + (p[1] - s.centre[1]) * a[1]
                                };
                                let mut d: Vec<f64> =
                                    layer.iter().map(|p| along(p, front)).collect();
                                let mut w: Vec<f64> =
                                    layer.iter().map(|p| along(p, lateral)).collect();
                                d.sort_by(f64::total_cmp);
                                w.sort_by(f64::total_cmp);
                                let q = quantile;
                                let back_edge = q(&d, 0.02);
                                let (w0, w1) = (q(&w, 0.02), q(&w, 0.98));
                                let mid = back_edge + (from_back_m[0] + from_back_m[1]) / 2.0;
                                let wm = (w0 + w1) / 2.0;
                                let c = [
                                    s.centre[0] + front[0] * mid + lateral[0] * wm,
                                    s.centre[1] + front[1] * mid + lateral[1] * wm,
                                ];
                                let half_l = ((w1 - w0) / 2.0 - lateral_inset_m).max(0.05);
                                let half_d = (from_back_m[1] - from_back_m[0]) / 2.0;
                                let th = theta_facing(front[0], front[1]);
                                push(
                                    &mut out.rows,
                                    affordance,
                                    o,
                                    rect_boxes(c, lateral, [half_l, half_d]),
                                    z,
                                    th,
                                    false,
                                );
                                format!(
                                    "seat at {:.2} m, backrest found: facing away from it",
                                    s.height
                                )
                            }
                            None => {
                                let half =
                                    [(s.half[0] - 0.15).max(0.05), (s.half[1] - 0.15).max(0.05)];
                                push(
                                    &mut out.rows,
                                    affordance,
                                    o,
                                    rect_boxes(s.centre, s.u, half),
                                    z,
                                    0.0,
                                    true,
                                );
                                format!("seat at {:.2} m with no backrest: any heading", s.height)
                            }
                        }
                    }
                },
                Rule::SeatAtSurface {
                    affordance,
                    seat_band_m,
                    torso_above_seat_m,
                    half_width_m,
                    toward_surface_m,
                    surface_classes,
                    surface_band_m,
                    within_m,
                    ..
                } => {
                    match seat_surface(&o.pts, f, *seat_band_m, 0.15) {
                        None => format!(
                            "no seat surface between {:.2} and {:.2} m above the floor",
                            seat_band_m[0], seat_band_m[1]
                        ),
                        Some(s) => {
                            let best = tops
                                .iter()
                                .filter(|(_, t)| t.id != o.id)
                                .map(|(ts, t)| {
                                    let (q, d) = ts.nearest(s.centre);
                                    (d, q, ts, *t)
                                })
                                .min_by(|a, b| a.0.total_cmp(&b.0));
                            match best {
                                Some((d, q, ts, t)) if d <= *within_m => {
                                    let mut dir = [q[0] - s.centre[0], q[1] - s.centre[1]];
                                    if d < 1e-6 {
                                        // The seat is pushed in under the top: face across
                                        // the edge it is nearest, into the top.
                                        let l = ts.local(s.centre);
                                        let a = usize::from(
                                            ts.half[1] - l[1].abs() < ts.half[0] - l[0].abs(),
                                        );
                                        let n = axis(ts, (a, l[a].signum()));
                                        dir = [-n[0], -n[1]];
                                    }
                                    let len = dir[0].hypot(dir[1]).max(1e-9);
                                    let dir = [dir[0] / len, dir[1] / len];
                                    let c = [
                                        s.centre[0] + dir[0] * toward_surface_m,
                                        s.centre[1] + dir[1] * toward_surface_m,
                                    ];
                                    let z = [
                                        f + s.height + torso_above_seat_m[0],
                                        f + s.height + torso_above_seat_m[1],
                                    ];
                                    let h = *half_width_m;
                                    push(
                                        &mut out.rows,
                                        affordance,
                                        o,
                                        vec![([c[0] - h, c[0] + h], [c[1] - h, c[1] + h])],
                                        z,
                                        theta_facing(dir[0], dir[1]),
                                        false,
                                    );
                                    format!(
                                        "seat at {:.2} m, {}#{} {:.2} m away: facing it",
                                        s.height, t.class, t.id, d
                                    )
                                }
                                Some((d, _, _, t)) => format!(
                                    "the nearest work surface, {}#{}, is {d:.2} m away (within_m = {within_m})",
                                    t.class, t.id
                                ),
                                None => format!(
                                    "no work surface ({}) with a top between {:.2} and {:.2} m",
                                    surface_classes.join(", "),
                                    surface_band_m[0],
                                    surface_band_m[1]
                                ),
                            }
                        }
                    }
                }
                Rule::StandAtSurface {
                    affordance,
                    surface_band_m,
                    from_edge_m,
                    end_inset_m,
                    torso_above_floor_m,
                    clear_band_m,
                    max_blocked,
                    min_floor_seen,
                    ..
                } => match surface(&o.pts, f, *surface_band_m) {
                    None => format!(
                        "no top between {:.2} and {:.2} m above the floor",
                        surface_band_m[0], surface_band_m[1]
                    ),
                    Some(s) => {
                        let free = free.get_or_insert_with(|| {
                            FreeFloor::new(&all, &is_floor, &floor, *clear_band_m)
                        });
                        let z = [f + torso_above_floor_m[0], f + torso_above_floor_m[1]];
                        let mut sides = Vec::new();
                        for (a, sign) in [(1usize, 1.0), (1, -1.0), (0, 1.0), (0, -1.0)] {
                            let n = axis(&s, (a, sign));
                            let along = axis(&s, (1 - a, 1.0));
                            let half_len = s.half[1 - a] - end_inset_m;
                            if half_len < 0.15 {
                                continue;
                            }
                            let mid = s.half[a] + (from_edge_m[0] + from_edge_m[1]) / 2.0;
                            let c = [s.centre[0] + n[0] * mid, s.centre[1] + n[1] * mid];
                            let half = [half_len, (from_edge_m[1] - from_edge_m[0]) / 2.0];
                            let (blocked, seen) = free.shares(c, along, half);
                            if blocked > *max_blocked || seen < *min_floor_seen {
                                sides.push(format!(
                                    "side {}: {:.0} % blocked, {:.0} % floor seen",
                                    sides.len(),
                                    blocked * 100.0,
                                    seen * 100.0
                                ));
                                continue;
                            }
                            push(
                                &mut out.rows,
                                affordance,
                                o,
                                rect_boxes(c, along, half),
                                z,
                                theta_facing(-n[0], -n[1]),
                                false,
                            );
                            sides.push(format!("side {}: free", sides.len()));
                        }
                        format!("top at {:.2} m; {}", s.height, sides.join("; "))
                    }
                },
            };
            notes.entry(o.id).or_default().push(serde_json::json!({
                "affordance": rule.affordance(), "boxes": out.rows.len() - before, "why": said,
            }));
        }
    }
    for o in &objs {
        out.objects.push(serde_json::json!({
            "instance": o.id, "class": o.class, "points": o.pts.len(),
            "floor_m": floor_under(o), "rules": notes.remove(&o.id).unwrap_or_default(),
        }));
    }
    Ok(out)
}

/// A footprint axis: (0, ±1) is ±u, (1, ±1) the minor axis.
fn axis(s: &Surface, (a, sign): (usize, f64)) -> [f64; 2] {
    let v = if a == 0 { s.u } else { s.v() };
    [v[0] * sign, v[1] * sign]
}

/// The seat layer's points (xy) of an object, as [`surface`] found it.
fn seat_layer(pts: &[[f64; 3]], s: &Surface) -> Vec<[f64; 2]> {
    let (lo, hi) = (s.floor + s.height - 0.03, s.floor + s.height + 0.03);
    let inside = |p: &[f64; 3]| {
        let l = s.local([p[0], p[1]]);
        l[0].abs() <= s.half[0] + 0.02 && l[1].abs() <= s.half[1] + 0.02
    };
    pts.iter()
        .filter(|p| p[2] >= lo && p[2] <= hi && inside(p))
        .map(|p| [p[0], p[1]])
        .collect()
}

/// Where a seat faces, from its backrest — the object's points between `above` and 1 m above
/// the seat: the backrest's long axis (its points' principal axis) is the seat's width, and it
/// faces along the normal to it that points from the backrest to the seat. `(front,
/// lateral)` unit vectors; `None` when the backrest has fewer than 20 points or a tenth of the
/// seat layer's, or does not stand beside the seat.
fn back_of(s: &Surface, pts: &[[f64; 3]], above: f64) -> Option<([f64; 2], [f64; 2])> {
    let lo = s.floor + s.height + above;
    let hi = s.floor + s.height + 1.0;
    let back: Vec<[f64; 2]> = pts
        .iter()
        .filter(|p| p[2] > lo && p[2] < hi)
        .map(|p| [p[0], p[1]])
        .collect();
    if back.len() < 20.max(s.points / 10) {
        return None;
    }
    let (m, lateral) = principal_axis(back.iter().copied());
    let mut front = [-lateral[1], lateral[0]];
    let to_seat = [s.centre[0] - m[0], s.centre[1] - m[1]];
    let ahead = to_seat[0] * front[0] + to_seat[1] * front[1];
    if ahead < 0.0 {
        front = [-front[0], -front[1]];
    }
    // The back must stand beside the seat, not over its middle.
    if ahead.abs() < 0.1 {
        return None;
    }
    Some((front, lateral))
}
