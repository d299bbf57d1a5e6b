//! The `split` stage kind (see the module docs of [`super`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, StringArray};
use arrow::datatypes::{DataType, Float64Type};
use nalgebra::{Matrix4, Vector4};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;

use pipeline::stage::{ParamBound, bounded, closed};
use pipeline::{Bound, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::affordance::Affordance;
use crate::core::formats::features::{Poses, read_poses, shard_files};
use crate::core::formats::grid::Grid;
use crate::core::formats::labels::BOUND_COLUMNS;
use crate::core::formats::split::{
    self as split_format, FoldScenes, HeldOutSource, Imbalance, SplitFile, SplitParams,
};
use crate::core::geom::{angle_in_range, theta_facing};
use crate::core::rng::Rng;

/// The stage.
#[derive(Debug, Clone)]
pub struct Split {
    p: SplitParams,
}

/// One label box, map frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRow {
    /// Affordance.
    pub affordance: Affordance,
    /// [x, y, z] minima.
    pub min: [f64; 3],
    /// [x, y, z] maxima.
    pub max: [f64; 3],
    /// θ range.
    pub theta: [f64; 2],
    /// Where the box is written: the label file and its 1-based row.
    pub at: LabelAt,
}

/// A label row's place: its file and 1-based row.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LabelAt {
    /// The label file.
    pub file: PathBuf,
    /// Its 1-based row.
    pub row: usize,
}

/// One label row as written, before the split's checks: what a file's row or the label
/// editor holds.
#[derive(Debug, Clone, PartialEq)]
pub struct RawLabel<'a> {
    /// The scene column.
    pub scene: Option<&'a str>,
    /// The affordance column.
    pub affordance: Option<&'a str>,
    /// The bounds, in [`BOUND_COLUMNS`] order.
    pub bounds: [Option<f64>; 8],
}

/// The split's checks of one label row (`row`, 1-based, for the message): no null value, an
/// affordance that is built in or `declared`, finite bounds, no inverted x, y or z range (θ is
/// read modulo 2π: a θ range whose end is below its start wraps past 2π, and is returned with
/// its end a turn later). The label
/// editor refuses an edit with these same messages.
///
/// # Errors
/// The first failed check's message, starting `row <row>`.
pub fn check_label_row(
    row: usize,
    raw: &RawLabel<'_>,
    declared: &[Affordance],
) -> Result<(Affordance, [f64; 8]), String> {
    let (Some(_), Some(name)) = (raw.scene, raw.affordance) else {
        return Err(format!("row {row} holds a null value"));
    };
    let mut x = [0.0; 8];
    for (o, v) in x.iter_mut().zip(&raw.bounds) {
        *o = v.ok_or_else(|| format!("row {row} holds a null value"))?;
    }
    let a = Affordance::from_name(name)
        .filter(|a| a.is_builtin() || declared.contains(a))
        .ok_or_else(|| {
            format!(
                "row {row}: unknown affordance {name:?} (known: {}): declare it \
                 in the split's `affordances` (with a skeleton for featurise)",
                known(declared)
            )
        })?;
    if let Some(k) = x.iter().position(|t| !t.is_finite()) {
        return Err(format!("row {row}: {} is {}", BOUND_COLUMNS[k], x[k]));
    }
    // θ is read modulo 2π: a range that wraps past 2π ([5.98, 0.30]) ends a turn later.
    if x[6] > x[7] {
        x[7] += std::f64::consts::TAU * ((x[6] - x[7]) / std::f64::consts::TAU).ceil();
    }
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        if x[2 * k] > x[2 * k + 1] {
            return Err(format!(
                "row {row}: {axis} range [{}, {}] is inverted",
                x[2 * k],
                x[2 * k + 1]
            ));
        }
    }
    Ok((a, x))
}

/// The map-frame box a grid spans: the bounds of its voxels in the aligned frame, mapped to
/// the map frame (the axis-aligned box around the eight corners).
pub fn room_bounds(grid: &crate::core::formats::grid::GridMeta) -> ([f64; 3], [f64; 3]) {
    let m = nalgebra::Matrix4::from_fn(|r, c| grid.aligned_from_map[r][c])
        .try_inverse()
        .unwrap_or_else(Matrix4::identity);
    let lo = grid.origin_m;
    let hi: [f64; 3] = std::array::from_fn(|k| lo[k] + grid.dims[k] as f64 * grid.voxel_size_m);
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    for c in 0..8 {
        let p: [f64; 3] = std::array::from_fn(|k| if c >> k & 1 == 0 { lo[k] } else { hi[k] });
        let q = m * Vector4::new(p[0], p[1], p[2], 1.0);
        for k in 0..3 {
            min[k] = min[k].min(q[k]);
            max[k] = max[k].max(q[k]);
        }
    }
    (min, max)
}

/// The split's check that a box (row `row`) of scene `scene` overlaps the room, whose grid
/// spans `room` ([`room_bounds`]): a box beside the room holds no pose and is a typo or a box
/// of another scene.
///
/// # Errors
/// The message, starting `row <row>`.
pub fn check_box_in_room(
    row: usize,
    scene: &str,
    min: [f64; 3],
    max: [f64; 3],
    room: &([f64; 3], [f64; 3]),
) -> Result<(), String> {
    if (0..3).all(|k| max[k] >= room.0[k] && min[k] <= room.1[k]) {
        return Ok(());
    }
    let r = |v: f64| (v * 1000.0).round() / 1000.0;
    Err(format!(
        "row {row}: the box x [{}, {}], y [{}, {}], z [{}, {}] lies outside scene {scene:?}'s \
         room (its grid spans x [{}, {}], y [{}, {}], z [{}, {}] m in the map frame): move it \
         into the room or fix its scene",
        r(min[0]),
        r(max[0]),
        r(min[1]),
        r(max[1]),
        r(min[2]),
        r(max[2]),
        r(room.0[0]),
        r(room.1[0]),
        r(room.0[1]),
        r(room.1[1]),
        r(room.0[2]),
        r(room.1[2]),
    ))
}

/// Read label boxes from Parquet files with the synth stage's label columns, of the built-in
/// affordances.
///
/// # Errors
/// A missing column, a non-finite or inverted bound, or an undeclared affordance, naming the
/// file and row.
pub fn read_labels(files: &[PathBuf]) -> Result<BTreeMap<String, Vec<LabelRow>>, StageError> {
    read_labels_located(files, &Affordance::BUILTIN).map(|(rows, _)| rows)
}

/// The built-in affordances and those `declared`, for messages.
fn known(declared: &[Affordance]) -> String {
    let mut all: Vec<Affordance> = Affordance::BUILTIN.to_vec();
    all.extend(declared.iter().filter(|a| !a.is_builtin()));
    Affordance::list(&all)
}

/// Where a scene is first named in the label files: (file, 1-based row).
pub type LabelOrigins = BTreeMap<String, (PathBuf, usize)>;

/// As [`read_labels`], with where each scene is first named; rows may name the built-in
/// affordances and those `declared`.
///
/// # Errors
/// As [`read_labels`].
pub fn read_labels_located(
    files: &[PathBuf],
    declared: &[Affordance],
) -> Result<(BTreeMap<String, Vec<LabelRow>>, LabelOrigins), StageError> {
    let mut out: BTreeMap<String, Vec<LabelRow>> = BTreeMap::new();
    let mut origins = LabelOrigins::new();
    let mut any = false;
    for path in files {
        if path.extension().is_none_or(|e| e != "parquet") {
            continue;
        }
        any = true;
        let f = std::fs::File::open(path).map_err(|e| StageError::io("open", path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| {
            StageError::invalid_input(path, format!("not a Parquet label file: {e}"))
        })?;
        let schema = builder.schema().clone();
        let need = crate::core::formats::labels::REQUIRED_LABEL_COLUMNS;
        for c in need {
            if schema.index_of(c).is_err() {
                return Err(StageError::invalid_input(
                    path,
                    format!("label file lacks column {c:?} (needs {})", need.join(", ")),
                ));
            }
        }
        let reader = builder
            .build()
            .map_err(|e| StageError::invalid_input(path, e.to_string()))?;
        let mut row0 = 0usize;
        for b in reader {
            let b = b.map_err(|e| StageError::invalid_input(path, e.to_string()))?;
            // Any string or number type a writer may choose (pandas writes large strings,
            // dictionaries; float32 bounds) is cast to Utf8 / Float64.
            let cast = |c: &str, to: &DataType| -> Result<ArrayRef, StageError> {
                let a = b.column_by_name(c).ok_or_else(|| {
                    StageError::invalid_input(path, format!("label file lacks column {c:?}"))
                })?;
                arrow::compute::cast(a, to).map_err(|e| {
                    StageError::invalid_input(
                        path,
                        format!("column {c} ({}) cannot be read as {to}: {e}", a.data_type()),
                    )
                })
            };
            let strs = |c: &str| -> Result<StringArray, StageError> {
                Ok(cast(c, &DataType::Utf8)?.as_string::<i32>().clone())
            };
            // A number column: a string that is no number, or a boolean, names its row and
            // value (a cast alone would turn "abc" into a null and true into 1.0).
            let f64s = |c: &str| -> Result<Float64Array, StageError> {
                let a = b.column_by_name(c).ok_or_else(|| {
                    StageError::invalid_input(path, format!("label file lacks column {c:?}"))
                })?;
                if a.data_type() == &DataType::Boolean {
                    return Err(StageError::invalid_input(
                        path,
                        format!("column {c} holds true/false values, not numbers"),
                    ));
                }
                let out = cast(c, &DataType::Float64)?
                    .as_primitive::<Float64Type>()
                    .clone();
                if let Some(i) = (0..a.len()).find(|&i| a.is_valid(i) && out.is_null(i)) {
                    let shown = arrow::util::display::array_value_to_string(a, i)
                        .unwrap_or_else(|_| "?".into());
                    return Err(StageError::invalid_input(
                        path,
                        format!(
                            "row {}: column {c} holds {shown:?}, which is not a number",
                            row0 + i + 1
                        ),
                    ));
                }
                Ok(out)
            };
            let scene = strs("scene")?;
            let aff = strs("affordance")?;
            let v: Vec<Float64Array> = need[2..]
                .iter()
                .map(|c| f64s(c))
                .collect::<Result<_, _>>()?;
            for i in 0..b.num_rows() {
                let row = row0 + i + 1;
                let raw = RawLabel {
                    scene: scene.is_valid(i).then(|| scene.value(i)),
                    affordance: aff.is_valid(i).then(|| aff.value(i)),
                    bounds: std::array::from_fn(|k| v[k].is_valid(i).then(|| v[k].value(i))),
                };
                let (a, x) = check_label_row(row, &raw, declared)
                    .map_err(|m| StageError::invalid_input(path, m))?;
                origins
                    .entry(scene.value(i).to_owned())
                    .or_insert_with(|| (path.clone(), row));
                out.entry(scene.value(i).to_owned())
                    .or_default()
                    .push(LabelRow {
                        affordance: a,
                        min: [x[0], x[2], x[4]],
                        max: [x[1], x[3], x[5]],
                        theta: [x[6], x[7]],
                        at: LabelAt {
                            file: path.clone(),
                            row,
                        },
                    });
            }
            row0 += b.num_rows();
        }
    }
    if !any {
        return Err(StageError::invalid_input(
            files.first().cloned().unwrap_or_default(),
            "the label input holds no .parquet label file",
        ));
    }
    Ok((out, origins))
}

/// A label for a scene the dataset does not hold is a typo or a stale file: its boxes would
/// be dropped silently, so it is an error naming the file, the row and the scenes there are.
///
/// # Errors
/// For the first such scene.
pub fn check_label_scenes(origins: &LabelOrigins, scenes: &[String]) -> Result<(), StageError> {
    let Some((s, (file, row))) = origins.iter().find(|(s, _)| !scenes.contains(*s)) else {
        return Ok(());
    };
    Err(StageError::invalid_input(
        file,
        unknown_scene_message(s, *row, scenes),
    ))
}

/// The message for row `row`'s scene `s`, which `scenes` (the dataset's) lacks.
pub fn unknown_scene_message(s: &str, row: usize, scenes: &[String]) -> String {
    let hint = pipeline::hint::DidYouMean::new(s, scenes.iter().map(String::as_str));
    let known: Vec<&str> = scenes.iter().map(String::as_str).take(8).collect();
    format!(
        "row {row}: labels name scene {s:?}, which the dataset does not hold{hint} \
         (scenes: {}{}); fix the scene name or remove the row",
        known.join(", "),
        if scenes.len() > known.len() {
            ", …"
        } else {
            ""
        }
    )
}

/// Positive rows of one shard set: poses (grid frame) against boxes (map frame). A pose is
/// positive if any box holds it (the union of [`positives_by_box`]).
pub fn positives_of(
    poses: &Poses,
    map_from_aligned: &Matrix4<f64>,
    boxes: &[&LabelRow],
    pos_tol: f64,
    theta_tol: f64,
) -> Vec<u32> {
    let mut out: Vec<u32> = positives_by_box(poses, map_from_aligned, boxes, pos_tol, theta_tol)
        .into_iter()
        .flatten()
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// The rows each box holds (ascending), one list per box in order: the labelled regions that
/// detection-level scores match detections to. A pose in two boxes is in both lists.
pub fn positives_by_box(
    poses: &Poses,
    map_from_aligned: &Matrix4<f64>,
    boxes: &[&LabelRow],
    pos_tol: f64,
    theta_tol: f64,
) -> Vec<Vec<u32>> {
    let mut out = vec![Vec::new(); boxes.len()];
    if boxes.is_empty() {
        return out;
    }
    for (i, p) in poses.pose.iter().enumerate() {
        let q =
            map_from_aligned * Vector4::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]), 1.0);
        let th = f64::from(p[3]);
        let h = map_from_aligned * Vector4::new(-th.sin(), th.cos(), 0.0, 0.0);
        let theta = theta_facing(h[0], h[1]);
        for (b, rows) in boxes.iter().zip(&mut out) {
            if (0..3).all(|k| q[k] >= b.min[k] - pos_tol && q[k] <= b.max[k] + pos_tol)
                && angle_in_range(theta, b.theta[0], b.theta[1], theta_tol)
            {
                rows.push(i as u32);
            }
        }
    }
    out
}

/// The scene-id prefixes (`"office."`) of the sources `test_sources` holds out, checked against
/// the labelled sources' prefixes (`"synthetic."`; `""` for a dataset of one unnamed source).
///
/// # Errors
/// A dataset whose sources have no names, a name that is not a labelled source, or every
/// labelled source held out: each says what to do.
pub fn held_out_prefixes(
    test_sources: &[String],
    labelled: &[String],
) -> Result<Vec<String>, String> {
    if test_sources.is_empty() {
        return Ok(Vec::new());
    }
    if labelled.iter().any(String::is_empty) {
        return Err(format!(
            "split param test_sources = {test_sources:?} names dataset sources, but the \
             dataset's scenes come from one unnamed source (`[dataset] scenes = …`): name the \
             sources (`[dataset.scenes.<name>]` with their own `labels`; see \
             docs/real-scans.md) to hold one out as a test set"
        ));
    }
    let names: Vec<&str> = labelled
        .iter()
        .map(|p| p.strip_suffix('.').unwrap_or(p))
        .collect();
    for t in test_sources {
        if !names.contains(&t.as_str()) {
            let hint = pipeline::hint::DidYouMean::new(t, names.iter().copied());
            return Err(format!(
                "split param test_sources: {t:?} is not a labelled dataset source{hint} (the \
                 labelled sources are {}); a test source needs `labels` \
                 (`[dataset.scenes.{t}] labels = …`)",
                names.join(", ")
            ));
        }
    }
    if names.iter().all(|n| test_sources.iter().any(|t| t == n)) {
        return Err(format!(
            "split param test_sources = {test_sources:?} holds out every labelled source: \
             leave at least one for the folds to train on"
        ));
    }
    Ok(test_sources.iter().map(|t| format!("{t}.")).collect())
}

/// The scenes with positives `k`-fold cross-validation with a validation part needs: one in
/// every test part and, outside each, one to train on and one to validate (with the balanced
/// assignment the largest test part holds ⌈m/k⌉, so m − ⌈m/k⌉ ≥ 2): 4 for k = 2, k above.
pub fn scenes_needed(k: usize) -> usize {
    (k.max(1)..)
        .find(|&m| m - m.div_ceil(k.max(1)) >= 2)
        .unwrap_or(k)
}

/// Assign scenes to folds. `pos[s][a]` = positives of affordance a in scene s.
///
/// # Errors
/// When an affordance has positives in fewer scenes than needed.
pub fn assign_folds(
    scenes: &[String],
    pos: &BTreeMap<String, Vec<u64>>,
    names: &[&str],
    k: usize,
    validation_fraction: f64,
    seed: u64,
) -> Result<Vec<FoldScenes>, String> {
    let mut order = scenes.to_vec();
    Rng::new(seed).shuffle(&mut order);
    let has = |s: &str, a: usize| pos.get(s).is_some_and(|v| v[a] > 0);
    // Each affordance needs a positive scene in every test fold (m ≥ k) and, in every fold, two
    // outside its test part (one for training, one for validation). With the balanced
    // assignment below the largest test part holds ⌈m/k⌉, so m − ⌈m/k⌉ ≥ 2.
    let need = scenes_needed(k);
    for (a, name) in names.iter().enumerate() {
        let c = order.iter().filter(|s| has(s, a)).count();
        if c < need {
            // Which k would do: k = 2 needs 4 scenes (each fold's other part must hold one to
            // train on and one to validate), k ≥ 3 needs k.
            let fits: Vec<String> = (2..=c.max(2))
                .filter(|&j| scenes_needed(j) <= c)
                .map(|j| j.to_string())
                .collect();
            let instead = if fits.is_empty() {
                "no k does (k = 3 needs 3, k = 2 needs 4): add labelled scenes with positives"
                    .to_owned()
            } else {
                format!("k = {} would do, or add labelled scenes", fits.join(" or "))
            };
            return Err(format!(
                "affordance {name} has positives in {c} scene(s); {k}-fold cross-validation with a \
                 validation part needs them in at least {need}: {instead}, or drop the \
                 affordance from `affordances`"
            ));
        }
    }
    let mut folds: Vec<Vec<String>> = vec![Vec::new(); k];
    let mut assigned: BTreeSet<String> = BTreeSet::new();
    let mut by_rarity: Vec<usize> = (0..names.len()).collect();
    by_rarity.sort_by_key(|&a| (order.iter().filter(|s| has(s, a)).count(), a));
    for &a in &by_rarity {
        let todo: Vec<&String> = order
            .iter()
            .filter(|s| has(s, a) && !assigned.contains(*s))
            .collect();
        for s in todo {
            let target = (0..k)
                .min_by_key(|&f| {
                    (
                        folds[f].iter().filter(|t| has(t, a)).count(),
                        folds[f].len(),
                        f,
                    )
                })
                .unwrap_or(0);
            folds[target].push(s.clone());
            assigned.insert(s.clone());
        }
    }
    for s in &order {
        if !assigned.contains(s) {
            let target = (0..k).min_by_key(|&f| (folds[f].len(), f)).unwrap_or(0);
            folds[target].push(s.clone());
        }
    }
    let mut out = Vec::with_capacity(k);
    for (f, test) in folds.iter().enumerate() {
        let test = test.clone();
        let rest: Vec<String> = order
            .iter()
            .filter(|s| !test.contains(s))
            .cloned()
            .collect();
        for (a, name) in names.iter().enumerate() {
            if !test.iter().any(|s| has(s, a)) {
                return Err(format!("fold {f} has no test scene with {name} positives"));
            }
        }
        // Validation: cover every affordance (rarest first), keeping one for training.
        let mut val: Vec<String> = Vec::new();
        for &a in &by_rarity {
            if val.iter().any(|s| has(s, a)) {
                continue;
            }
            let cand: Vec<&String> = rest
                .iter()
                .filter(|s| has(s, a) && !val.contains(s))
                .collect();
            // The candidate whose removal leaves the most affordances still in training.
            let pick = cand.into_iter().find(|s| {
                (0..names.len()).all(|b| {
                    rest.iter()
                        .any(|t| t != *s && !val.contains(t) && has(t, b))
                })
            });
            match pick {
                Some(s) => val.push(s.clone()),
                None => {
                    return Err(format!(
                        "fold {f}: cannot carve a validation part with {} positives and keep \
                         some in training; add labelled scenes with them",
                        names[a]
                    ));
                }
            }
        }
        let want = (validation_fraction * rest.len() as f64).round() as usize;
        for s in &rest {
            if val.len() >= want.min(rest.len().saturating_sub(1)) {
                break;
            }
            if !val.contains(s) {
                val.push(s.clone());
            }
        }
        let mut train: Vec<String> = rest.iter().filter(|s| !val.contains(s)).cloned().collect();
        for (a, name) in names.iter().enumerate() {
            if !train.iter().any(|s| has(s, a)) {
                return Err(format!(
                    "fold {f} has no training scene with {name} positives"
                ));
            }
        }
        let mut test = test;
        train.sort();
        val.sort();
        test.sort();
        out.push(FoldScenes {
            fold: f as u32,
            train,
            validation: val,
            test,
        });
    }
    Ok(out)
}

impl Stage for Split {
    const KIND: &'static str = "split";
    /// 3: `assignment.parquet`'s `fold` is nullable (held-out sources' scenes have none).
    const VERSION: u32 = 3;
    const MODE: Mode = Mode::DatasetWide;
    type Params = SplitParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("k", 2.0, 100.0).note(" (folds)"),
        bounded("validation_fraction", Bound::Open(0.0), Bound::Open(1.0)),
        bounded("seed", Bound::Closed(0.0), Bound::Unbounded),
        closed("position_tol_m", 0.0, 10.0).note(" m"),
        closed("theta_tol_rad", 0.0, std::f64::consts::PI).note(" rad"),
    ];

    fn from_params(p: SplitParams) -> Result<Self, ParamError> {
        ParamError::check_range("k", p.k, 2, 100, "")?;
        ParamError::check_within(
            "validation_fraction",
            p.validation_fraction,
            Bound::Open(0.0),
            Bound::Open(1.0),
            "",
        )?;
        if p.affordances.is_empty() {
            return Err(ParamError::invalid(
                "affordances",
                &p.affordances,
                "must name at least one",
            ));
        }
        ParamError::check_non_negative("position_tol_m", p.position_tol_m, "")?;
        ParamError::check_non_negative("theta_tol_rad", p.theta_tol_rad, "")?;
        for (i, t) in p.test_sources.iter().enumerate() {
            if t.is_empty() || t.contains('.') {
                return Err(ParamError::invalid(
                    "test_sources",
                    t,
                    "must be the name of a dataset source (`[dataset.scenes.<name>]`)",
                ));
            }
            if p.test_sources[..i].contains(t) {
                return Err(ParamError::invalid("test_sources", t, "is named twice"));
            }
        }
        Ok(Self { p })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("features", "feature shards (featurise)").labelled(),
            Slot::per_scene("grid", "voxel grids (voxelise), for their map frame").labelled(),
            Slot::single("labels", "label-box Parquet files (dataset.labels)"),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single(
            "split",
            "split.json, imbalance.parquet, assignment.parquet, positives.parquet, \
             regions.parquet",
        )];
        O
    }
    fn describe(&self) -> String {
        format!("split: {}-fold by scene, labels joined to poses", self.p.k)
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let p = &self.p;
        let features = ctx.input("features")?.per_scene()?.clone();
        let grids = ctx.input("grid")?.per_scene()?.clone();
        let mut labels = BTreeMap::new();
        let mut origins = LabelOrigins::new();
        let label_files = ctx.input("labels")?.label_files()?;
        let sources: Vec<String> = label_files.iter().map(|(p, _)| p.clone()).collect();
        let held_prefixes =
            held_out_prefixes(&p.test_sources, &sources).map_err(StageError::Failed)?;
        for (prefix, files) in label_files {
            let (l, o) = read_labels_located(&files, &p.affordances)?;
            labels.extend(l.into_iter().map(|(k, v)| (format!("{prefix}{k}"), v)));
            origins.extend(o.into_iter().map(|(k, v)| (format!("{prefix}{k}"), v)));
        }
        check_label_scenes(&origins, &features.keys().cloned().collect::<Vec<_>>())?;
        let names: Vec<&str> = p.affordances.iter().map(|a| a.name()).collect();
        ctx.progress().set_length(features.len() as u64, "scenes");
        let joined: Vec<(String, Vec<Joined>)> = features
            .par_iter()
            .map(
                |(scene, dir)| -> Result<(String, Vec<Joined>), StageError> {
                    let per = join_scene(p, scene, dir, &grids, &labels)?;
                    ctx.progress().inc(1);
                    Ok((scene.clone(), per))
                },
            )
            .collect::<Result<_, _>>()?;
        for (_, per) in &joined {
            for j in per {
                for w in &j.empty {
                    ctx.warn(w.clone());
                }
            }
        }
        // The held-out sources' scenes stay out of the folds.
        let held_of = |scene: &str| held_prefixes.iter().position(|h| scene.starts_with(h));
        let (fold_part, held_part): (Vec<_>, Vec<_>) =
            joined.iter().partition(|(s, _)| held_of(s).is_none());
        let scenes: Vec<String> = fold_part.iter().map(|(s, _)| s.clone()).collect();
        let pos_counts: BTreeMap<String, Vec<u64>> = fold_part
            .iter()
            .map(|(s, per)| (s.clone(), per.iter().map(|x| x.rows.len() as u64).collect()))
            .collect();
        let folds = assign_folds(
            &scenes,
            &pos_counts,
            &names,
            p.k as usize,
            p.validation_fraction,
            p.seed,
        )
        .map_err(|e| {
            StageError::Failed(if held_prefixes.is_empty() {
                e
            } else {
                format!(
                    "{e} (the folds hold the scenes of the sources not in test_sources = {:?})",
                    p.test_sources
                )
            })
        })?;
        let imbalance = imbalance_of(&p.affordances, &fold_part);
        let mut held_out = Vec::new();
        for (h, source) in p.test_sources.iter().enumerate() {
            let part: Vec<&(String, Vec<Joined>)> = held_part
                .iter()
                .copied()
                .filter(|(s, _)| held_of(s) == Some(h))
                .collect();
            let imbalance = imbalance_of(&p.affordances, &part);
            for i in &imbalance {
                if i.positives == 0 {
                    ctx.warn(format!(
                        "held-out source {source:?}: no pose of its {} scene(s) is a {} \
                         positive, so its F1 for that affordance is undefined (label it, or \
                         widen the boxes' heading ranges)",
                        part.len(),
                        i.affordance.name()
                    ));
                }
            }
            held_out.push(HeldOutSource {
                source: source.clone(),
                scenes: part.iter().map(|(s, _)| s.clone()).collect(),
                imbalance,
            });
        }
        let out = ctx.output_dir("split")?;
        let file = SplitFile {
            format: 1,
            params: p.clone(),
            folds,
            imbalance,
            held_out,
            scenes: per_scene_counts(&p.affordances, &joined, |x| [x.poses, x.rows.len() as u64]),
            regions: per_scene_counts(&p.affordances, &joined, |x| {
                let reached = x.by_box.iter().filter(|r| !r.is_empty()).count();
                [x.by_box.len() as u64, reached as u64]
            }),
        };
        split_format::write_split_json(&out, &file)?;
        split_format::write_imbalance(&out, &file.imbalance)?;
        split_format::write_assignment(&out, &file.folds, &file.held_out)?;
        let mut positives = Vec::new();
        let mut regions = Vec::new();
        for (a, aff) in p.affordances.iter().enumerate() {
            for (scene, per) in &joined {
                positives.push(split_format::ScenePositives {
                    affordance: *aff,
                    scene,
                    rows: &per[a].rows,
                    poses: &per[a].positive_poses,
                });
                regions.push((*aff, scene.as_str(), per[a].by_box.as_slice()));
            }
        }
        let npos = split_format::write_positives(&out, &positives)?;
        split_format::write_regions(&out, &regions)?;
        let mut summary = RunSummary::default()
            .with_rows("split/positives.parquet", npos)
            .with_metric("folds", p.k);
        for i in &file.imbalance {
            summary = summary.with_metric(
                &format!("ratio_{}", i.affordance.name()),
                serde_json::json!(format!("1:{:.0}", i.ratio)),
            );
        }
        Ok(summary)
    }
}

/// One scene's poses of one affordance joined with its label boxes.
struct Joined {
    /// The scene's poses.
    poses: u64,
    /// The rows (within the scene's shards) of the poses some label box holds, ascending.
    rows: Vec<u32>,
    /// Those poses' grid indices.
    positive_poses: Poses,
    /// The rows each label box holds, in label-file order.
    by_box: Vec<Vec<u32>>,
    /// A warning for each box that holds no pose, saying why where it can.
    empty: Vec<String>,
}

/// A warning for each of `boxes` that holds no pose: a heading range (with the tolerance)
/// narrower than the pose grid's heading step holds a pose only where a grid heading falls in
/// it, which is said; otherwise the box lies between or beside the grid's poses.
fn empty_box_warnings(
    scene: &str,
    affordance: &str,
    boxes: &[&LabelRow],
    by_box: &[Vec<u32>],
    poses: &Poses,
    theta_tol: f64,
) -> Vec<String> {
    if by_box.iter().all(|rows| !rows.is_empty()) {
        return Vec::new();
    }
    // The grid's headings, one per heading index.
    let mut by_index: BTreeMap<u16, f64> = BTreeMap::new();
    for (i, q) in poses.itheta.iter().zip(&poses.pose) {
        by_index.entry(*i).or_insert(f64::from(q[3]));
    }
    let mut headings: Vec<f64> = by_index.into_values().collect();
    headings.sort_by(f64::total_cmp);
    let step = headings
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(std::f64::consts::TAU, f64::min);
    boxes
        .iter()
        .zip(by_box)
        .filter(|(_, rows)| rows.is_empty())
        .map(|(b, _)| {
            let width = b.theta[1] - b.theta[0] + 2.0 * theta_tol;
            let why = if width < step {
                format!(
                    "its heading range with theta_tol_rad is {:.1}°, narrower than the pose \
                     grid's heading step of {:.1}°, and no grid heading falls in it: widen it \
                     (or raise theta_tol_rad)",
                    width.to_degrees(),
                    step.to_degrees()
                )
            } else {
                "it lies between or beside the pose grid's poses (check its place, its \
                 heights and the featurise stride)"
                    .to_owned()
            };
            format!(
                "scene {scene}: the {affordance} box in row {} of {} holds no pose: {why}",
                b.at.row,
                b.at.file.display()
            )
        })
        .collect()
}

/// One scene's poses, per affordance of the split, joined with the scene's label boxes in
/// the map frame (the grid gives the transform).
fn join_scene(
    p: &SplitParams,
    scene: &str,
    dir: &std::path::Path,
    grids: &BTreeMap<String, PathBuf>,
    labels: &BTreeMap<String, Vec<LabelRow>>,
) -> Result<Vec<Joined>, StageError> {
    let gpath = grids
        .get(scene)
        .ok_or_else(|| StageError::Failed(format!("scene {scene:?} has features but no grid")))?;
    let grid = Grid::read(&crate::core::formats::grid::grid_file(gpath))?;
    let map_from_aligned = grid.aligned_from_map().try_inverse().ok_or_else(|| {
        StageError::invalid_input(gpath, "the grid's aligned_from_map is singular")
    })?;
    let room = room_bounds(&grid.meta);
    for b in labels.get(scene).into_iter().flatten() {
        check_box_in_room(b.at.row, scene, b.min, b.max, &room)
            .map_err(|m| StageError::invalid_input(&b.at.file, m))?;
    }
    let mut per = Vec::new();
    for a in &p.affordances {
        let mut poses = Poses::default();
        let mut n = 0u64;
        for f in shard_files(dir, a.name())? {
            n += read_poses(&f, &mut poses)? as u64;
        }
        let boxes: Vec<&LabelRow> = labels
            .get(scene)
            .map(|v| v.iter().filter(|b| b.affordance == *a).collect())
            .unwrap_or_default();
        let by_box = positives_by_box(
            &poses,
            &map_from_aligned,
            &boxes,
            p.position_tol_m,
            p.theta_tol_rad,
        );
        let empty = empty_box_warnings(scene, a.name(), &boxes, &by_box, &poses, p.theta_tol_rad);
        let mut rows: Vec<u32> = by_box.iter().flatten().copied().collect();
        rows.sort_unstable();
        rows.dedup();
        let mut pp = Poses::default();
        for &r in &rows {
            let r = r as usize;
            pp.ix.push(poses.ix[r]);
            pp.iy.push(poses.iy[r]);
            pp.iz.push(poses.iz[r]);
            pp.itheta.push(poses.itheta[r]);
        }
        per.push(Joined {
            poses: n,
            rows,
            positive_poses: pp,
            by_box,
            empty,
        });
    }
    Ok(per)
}

/// Table 1: positives and negatives per affordance over every scene.
fn imbalance_of(affordances: &[Affordance], joined: &[&(String, Vec<Joined>)]) -> Vec<Imbalance> {
    let mut imbalance = Vec::new();
    for (a, aff) in affordances.iter().enumerate() {
        let positives: u64 = joined.iter().map(|(_, per)| per[a].rows.len() as u64).sum();
        let total: u64 = joined.iter().map(|(_, per)| per[a].poses).sum();
        let with = joined
            .iter()
            .filter(|(_, per)| !per[a].rows.is_empty())
            .count() as u32;
        imbalance.push(Imbalance {
            affordance: *aff,
            scenes: joined.len() as u32,
            scenes_with_positives: with,
            positives,
            negatives: total - positives,
            ratio: if positives == 0 {
                f64::INFINITY
            } else {
                (total - positives) as f64 / positives as f64
            },
        });
    }
    imbalance
}

/// scene → affordance → two counts of its join, for split.json.
fn per_scene_counts(
    affordances: &[Affordance],
    joined: &[(String, Vec<Joined>)],
    counts: impl Fn(&Joined) -> [u64; 2],
) -> BTreeMap<String, BTreeMap<String, [u64; 2]>> {
    joined
        .iter()
        .map(|(s, per)| {
            (
                s.clone(),
                affordances
                    .iter()
                    .zip(per)
                    .map(|(a, x)| (a.name().to_owned(), counts(x)))
                    .collect(),
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::RecordBatch;
    use parquet::arrow::ArrowWriter;
    use std::path::Path;
    use std::sync::Arc;

    /// A label file with one row; `x_min` and `theta_min` are given as Arrow arrays so a test
    /// can make them strings or booleans.
    fn label_file(dir: &Path, scene: &str, x_min: ArrayRef, theta_min: ArrayRef) -> PathBuf {
        let f = |v: f64| -> ArrayRef { Arc::new(Float64Array::from(vec![v])) };
        let s = |v: &str| -> ArrayRef { Arc::new(StringArray::from(vec![v])) };
        let cols: Vec<(&str, ArrayRef)> = vec![
            ("scene", s(scene)),
            ("affordance", s("sitting_working")),
            ("x_min_m", x_min),
            ("x_max_m", f(2.0)),
            ("y_min_m", f(1.0)),
            ("y_max_m", f(2.0)),
            ("z_min_m", f(0.4)),
            ("z_max_m", f(0.6)),
            ("theta_min_rad", theta_min),
            ("theta_max_rad", f(0.5)),
        ];
        let batch = RecordBatch::try_from_iter(cols).unwrap();
        let path = dir.join(format!("{scene}.parquet"));
        let mut w =
            ArrowWriter::try_new(std::fs::File::create(&path).unwrap(), batch.schema(), None)
                .unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        path
    }

    #[test]
    fn bad_label_values_name_their_row_and_value() {
        let d = tempfile::tempdir().unwrap();
        let num = |v: f64| -> ArrayRef { Arc::new(Float64Array::from(vec![v])) };
        let ok = label_file(d.path(), "room_01", num(1.0), num(-0.5));
        let (rows, origins) = read_labels_located(std::slice::from_ref(&ok), &[]).unwrap();
        assert_eq!(rows["room_01"].len(), 1);
        assert_eq!(origins["room_01"], (ok.clone(), 1));

        let abc = label_file(
            d.path(),
            "room_02",
            Arc::new(StringArray::from(vec!["abc"])),
            num(0.0),
        );
        let e = read_labels(std::slice::from_ref(&abc))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!(
                "row 1: column x_min_m holds \"abc\", which is not a number: {}",
                abc.display()
            )
        );
        let boolean = label_file(
            d.path(),
            "room_03",
            num(1.0),
            Arc::new(arrow::array::BooleanArray::from(vec![true])),
        );
        let e = read_labels(std::slice::from_ref(&boolean))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!(
                "column theta_min_rad holds true/false values, not numbers: {}",
                boolean.display()
            )
        );
        // A string that is a number is still read (pandas may write any type).
        let text = label_file(
            d.path(),
            "room_04",
            Arc::new(StringArray::from(vec!["1.25"])),
            num(0.0),
        );
        assert_eq!(read_labels(&[text]).unwrap()["room_04"][0].min[0], 1.25);
    }

    #[test]
    fn a_theta_range_is_read_modulo_two_pi() {
        let raw = |t0: f64, t1: f64| RawLabel {
            scene: Some("room_00"),
            affordance: Some("sitting_working"),
            bounds: [
                Some(0.0),
                Some(1.0),
                Some(0.0),
                Some(1.0),
                Some(0.0),
                Some(1.0),
                Some(t0),
                Some(t1),
            ],
        };
        // [5.98, 0.30] wraps past 2π: it ends a turn later, and holds headings on both sides.
        let (_, x) = check_label_row(1, &raw(5.98, 0.30), &[]).unwrap();
        assert!(
            (x[7] - (0.30 + std::f64::consts::TAU)).abs() < 1e-12,
            "{x:?}"
        );
        for inside in [6.1, 0.0, 0.2] {
            assert!(angle_in_range(inside, x[6], x[7], 0.0), "{inside}");
        }
        assert!(!angle_in_range(3.0, x[6], x[7], 0.0));
        // x, y and z ranges still may not be inverted.
        let mut bad = raw(0.0, 1.0);
        bad.bounds[4] = Some(2.0);
        let e = check_label_row(3, &bad, &[]).unwrap_err();
        assert!(e.contains("row 3: z range [2, 1] is inverted"), "{e}");
    }

    #[test]
    fn a_label_for_a_scene_the_dataset_lacks_is_an_error() {
        let d = tempfile::tempdir().unwrap();
        let num = |v: f64| -> ArrayRef { Arc::new(Float64Array::from(vec![v])) };
        let f = label_file(d.path(), "room_1", num(1.0), num(0.0));
        let (_, origins) = read_labels_located(std::slice::from_ref(&f), &[]).unwrap();
        let scenes = vec!["room_01".to_owned(), "room_02".to_owned()];
        let e = check_label_scenes(&origins, &scenes)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!(
                "row 1: labels name scene \"room_1\", which the dataset does not hold; did you \
                 mean \"room_01\"? (scenes: room_01, room_02); fix the scene name or remove the \
                 row: {}",
                f.display()
            )
        );
        let scenes = vec!["room_1".to_owned()];
        assert!(check_label_scenes(&origins, &scenes).is_ok());
    }

    #[test]
    fn held_out_sources_are_checked_against_the_labelled_ones() {
        let labelled = vec!["office.".to_owned(), "synthetic.".to_owned()];
        let t = |v: &[&str]| v.iter().map(|s| (*s).to_owned()).collect::<Vec<_>>();
        assert_eq!(
            held_out_prefixes(&[], &labelled).unwrap(),
            Vec::<String>::new()
        );
        assert_eq!(
            held_out_prefixes(&t(&["office"]), &labelled).unwrap(),
            ["office."]
        );
        let e = held_out_prefixes(&t(&["ofice"]), &labelled).unwrap_err();
        assert!(
            e.contains("\"ofice\" is not a labelled dataset source"),
            "{e}"
        );
        assert!(e.contains("did you mean \"office\""), "{e}");
        assert!(e.contains("office, synthetic"), "{e}");
        let e = held_out_prefixes(&t(&["office", "synthetic"]), &labelled).unwrap_err();
        assert!(e.contains("holds out every labelled source"), "{e}");
        let e = held_out_prefixes(&t(&["office"]), &[String::new()]).unwrap_err();
        assert!(e.contains("one unnamed source"), "{e}");
        // Params: a name with a dot, or twice.
        for bad in [vec!["office.x".to_owned()], t(&["office", "office"])] {
            let p = SplitParams {
                test_sources: bad.clone(),
                ..Default::default()
            };
            assert!(Split::from_params(p).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_ratio_without_positives_reads_back_as_infinite() {
        let i = Imbalance {
            affordance: Affordance::SITTING_WORKING,
            scenes: 1,
            scenes_with_positives: 0,
            positives: 0,
            negatives: 10,
            ratio: f64::INFINITY,
        };
        let json = serde_json::to_string(&i).unwrap();
        assert!(json.contains("\"ratio\":null"), "{json}");
        let back: Imbalance = serde_json::from_str(&json).unwrap();
        assert_eq!(back.ratio, f64::INFINITY);
    }

    fn scenes(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("s{i:02}")).collect()
    }

    #[test]
    fn folds_are_grouped_stratified_and_deterministic() {
        let s = scenes(12);
        // Affordance 0 in 6 scenes, 1 in 4, 2 in 9.
        let pos: BTreeMap<String, Vec<u64>> = s
            .iter()
            .enumerate()
            .map(|(i, n)| {
                (
                    n.clone(),
                    vec![
                        u64::from(i % 2 == 0),
                        u64::from(i % 3 == 0),
                        u64::from(i % 4 != 3),
                    ],
                )
            })
            .collect();
        let names = ["a", "b", "c"];
        let f = assign_folds(&s, &pos, &names, 3, 0.25, 7).unwrap();
        assert_eq!(f, assign_folds(&s, &pos, &names, 3, 0.25, 7).unwrap());
        let mut tested = BTreeSet::new();
        for fold in &f {
            for t in &fold.test {
                assert!(tested.insert(t.clone()), "{t} tested twice");
                assert!(!fold.train.contains(t) && !fold.validation.contains(t));
            }
            for v in &fold.validation {
                assert!(!fold.train.contains(v));
            }
            assert_eq!(
                fold.train.len() + fold.validation.len() + fold.test.len(),
                12
            );
            #[allow(clippy::needless_range_loop)]
            for a in 0..names.len() {
                for part in [&fold.train, &fold.validation, &fold.test] {
                    assert!(
                        part.iter().any(|x| pos[x][a] > 0),
                        "fold {} lacks {a}",
                        fold.fold
                    );
                }
            }
        }
        assert_eq!(tested.len(), 12);
        // Too few positive scenes is a clear error.
        let e = assign_folds(&s, &pos, &names, 5, 0.25, 7).unwrap_err();
        assert!(
            e.contains("affordance b has positives in 4 scene(s); 5-fold"),
            "{e}"
        );
        // It says which k would do: with 4 scenes, k = 2, 3 or 4.
        assert!(e.contains("k = 2 or 3 or 4 would do"), "{e}");
        assert_eq!(
            (2..=6).map(scenes_needed).collect::<Vec<_>>(),
            vec![4, 3, 4, 5, 6]
        );
        // k = 2 needs four positive scenes: three leave a fold with one outside its test part.
        let three: BTreeMap<String, Vec<u64>> = s
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), vec![u64::from(i < 3)]))
            .collect();
        let e = assign_folds(&s, &three, &["a"], 2, 0.25, 7).unwrap_err();
        assert!(
            e.contains("needs them in at least 4: k = 3 would do"),
            "{e}"
        );
        let two: BTreeMap<String, Vec<u64>> = s
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), vec![u64::from(i < 2)]))
            .collect();
        let e = assign_folds(&s, &two, &["a"], 2, 0.25, 7).unwrap_err();
        assert!(
            e.contains("no k does (k = 3 needs 3, k = 2 needs 4)"),
            "{e}"
        );
        assert!(assign_folds(&s, &three, &["a"], 3, 0.25, 7).is_ok());
    }

    #[test]
    fn a_box_that_holds_no_pose_is_named_and_a_narrow_heading_range_said() {
        let poses = Poses {
            ix: vec![0; 8],
            iy: vec![0; 8],
            iz: vec![0; 8],
            itheta: (0..8).collect(),
            pose: (0..8)
                .map(|i| [0.0, 0.0, 1.0, i as f32 * std::f32::consts::FRAC_PI_4])
                .collect(),
        };
        let boxes = [
            LabelRow {
                affordance: Affordance::SITTING_WORKING,
                min: [-1.0; 3],
                max: [1.0; 3],
                theta: [0.3, 0.4],
                at: LabelAt {
                    file: PathBuf::from("labels.parquet"),
                    row: 7,
                },
            },
            LabelRow {
                affordance: Affordance::SITTING_WORKING,
                min: [5.0; 3],
                max: [6.0; 3],
                theta: [0.0, 1.0],
                at: LabelAt {
                    file: PathBuf::from("labels.parquet"),
                    row: 8,
                },
            },
        ];
        let refs: Vec<&LabelRow> = boxes.iter().collect();
        let w = empty_box_warnings(
            "s",
            "sitting_working",
            &refs,
            &[vec![], vec![]],
            &poses,
            0.0,
        );
        assert_eq!(w.len(), 2);
        assert!(
            w[0].contains("row 7")
                && w[0].contains("narrower than the pose grid's heading step of 45.0°"),
            "{}",
            w[0]
        );
        assert!(
            w[1].contains("row 8") && w[1].contains("between or beside"),
            "{}",
            w[1]
        );
        // A box that holds a pose is not named.
        assert!(empty_box_warnings("s", "a", &refs, &[vec![1], vec![2]], &poses, 0.0).is_empty());
    }

    #[test]
    fn label_join_respects_frames_tolerance_and_headings() {
        // Grid frame = map frame shifted by +1 m in x and rotated by 90° about z.
        let mut aligned_from_map = Matrix4::<f64>::identity();
        aligned_from_map[(0, 0)] = 0.0;
        aligned_from_map[(0, 1)] = -1.0;
        aligned_from_map[(1, 0)] = 1.0;
        aligned_from_map[(1, 1)] = 0.0;
        aligned_from_map[(0, 3)] = 1.0;
        let map_from_aligned = aligned_from_map.try_inverse().unwrap();
        let b = LabelRow {
            affordance: Affordance::SITTING_WORKING,
            min: [2.0, 3.0, 0.5],
            max: [2.4, 3.2, 0.7],
            theta: [-0.3, 0.3],
            at: LabelAt::default(),
        };
        let to_aligned = |x: f64, y: f64, z: f64, th_map: f64| {
            let q = aligned_from_map * Vector4::new(x, y, z, 1.0);
            [
                q[0] as f32,
                q[1] as f32,
                q[2] as f32,
                (th_map + std::f64::consts::FRAC_PI_2) as f32,
            ]
        };
        let poses = Poses {
            pose: vec![
                to_aligned(2.2, 3.1, 0.6, 0.1),                          // inside
                to_aligned(2.2, 3.1, 0.6, 2.0),                          // wrong heading
                to_aligned(2.43, 3.1, 0.6, 0.0), // inside the 5 cm tolerance
                to_aligned(2.5, 3.1, 0.6, 0.0),  // outside
                to_aligned(2.2, 3.1, 0.6, -0.2 + std::f64::consts::TAU), // θ modulo 2π
            ],
            ..Poses::default()
        };
        let rows = positives_of(&poses, &map_from_aligned, &[&b], 0.05, 0.0);
        assert_eq!(rows, vec![0, 2, 4]);
        assert_eq!(
            positives_of(&poses, &map_from_aligned, &[&b], 0.0, 0.0),
            vec![0, 4]
        );
        // Per box: a second box overlapping the first's right edge holds rows 2 and 3; row 2 is
        // in both boxes' regions and once in the union; an empty box gives an empty region.
        let c = LabelRow {
            min: [2.42, 3.0, 0.5],
            max: [2.6, 3.2, 0.7],
            ..b.clone()
        };
        let none = LabelRow {
            min: [9.0, 9.0, 0.5],
            max: [9.1, 9.1, 0.7],
            ..b.clone()
        };
        let by_box = positives_by_box(&poses, &map_from_aligned, &[&b, &c, &none], 0.05, 0.0);
        assert_eq!(by_box, vec![vec![0, 2, 4], vec![2, 3], vec![]]);
        assert_eq!(
            positives_of(&poses, &map_from_aligned, &[&b, &c, &none], 0.05, 0.0),
            vec![0, 2, 3, 4]
        );
    }
}
