//! The split as `split` writes it and the learning stages read it: `split.json` ([`SplitFile`]:
//! the params, the folds' scenes, Table 1's class balance, per-scene counts),
//! `imbalance.parquet` (Table 1), `assignment.parquet` (`fold, scene, role`),
//! `positives.parquet` (the positive rows per affordance and scene, [`read_positives`]) and
//! `regions.parquet` (the rows each label box holds, [`read_regions`]). Each is written here
//! too ([`write_split_json`], [`write_imbalance`], [`write_assignment`], [`write_positives`],
//! [`write_regions`]).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, AsArray, Float64Array, Int8Array, StringArray, UInt16Array, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use pipeline::StageError;

use crate::core::affordance::Affordance;
use crate::core::formats::features::Poses;
use crate::core::table::write_parquet;

/// `split` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitParams {
    /// Folds.
    pub k: u32,
    /// Share of each fold's training scenes for validation.
    pub validation_fraction: f64,
    /// Seed.
    pub seed: u64,
    /// Affordances.
    pub affordances: Vec<Affordance>,
    /// Box widening, metres.
    pub position_tol_m: f64,
    /// θ widening, radians.
    pub theta_tol_rad: f64,
    /// Dataset sources held out of the folds as test sets (scored by the final models).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub test_sources: Vec<String>,
}

impl Default for SplitParams {
    fn default() -> Self {
        Self {
            k: 3,
            validation_fraction: 0.25,
            seed: 1,
            affordances: Affordance::BUILTIN.to_vec(),
            position_tol_m: 0.05,
            theta_tol_rad: Default::default(),
            test_sources: Vec::new(),
        }
    }
}

/// One fold's scenes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldScenes {
    /// Fold index.
    pub fold: u32,
    /// Training scenes (validation excluded).
    pub train: Vec<String>,
    /// Validation scenes (from the training side).
    pub validation: Vec<String>,
    /// Test scenes.
    pub test: Vec<String>,
}

/// A dataset source held out of the folds: no model of the folds, and no final model, sees its
/// scenes; `evaluate` scores the final models (trained and selected on the folds' scenes) on them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldOutSource {
    /// The source's name (`[dataset.scenes.<name>]`).
    pub source: String,
    /// Its labelled scenes, sorted.
    pub scenes: Vec<String>,
    /// Table 1 over its scenes.
    pub imbalance: Vec<Imbalance>,
}

/// Table 1: one affordance's class balance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Imbalance {
    /// Affordance.
    pub affordance: Affordance,
    /// Scenes.
    pub scenes: u32,
    /// Scenes holding at least one positive.
    pub scenes_with_positives: u32,
    /// Positive poses.
    pub positives: u64,
    /// Negative poses.
    pub negatives: u64,
    /// negatives / positives (the "1 : ratio" of Table 1); ∞ without positives (JSON `null`,
    /// which reads back as ∞).
    #[serde(deserialize_with = "null_is_infinite")]
    pub ratio: f64,
}

/// A JSON number, or `null` (what serde_json writes for ∞) as +∞.
fn null_is_infinite<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

/// `split.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitFile {
    /// Format version.
    pub format: u32,
    /// The params used.
    pub params: SplitParams,
    /// The folds.
    pub folds: Vec<FoldScenes>,
    /// Table 1 over the folds' scenes (the held-out sources have their own).
    pub imbalance: Vec<Imbalance>,
    /// The sources held out as test sets (`test_sources`), in the order the params name them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub held_out: Vec<HeldOutSource>,
    /// scene → affordance → (poses, positives).
    pub scenes: BTreeMap<String, BTreeMap<String, [u64; 2]>>,
    /// scene → affordance → (label boxes, boxes holding at least one pose): the labelled regions
    /// of detection-level scores (`regions.parquet` lists the rows of the second kind).
    #[serde(default)]
    pub regions: BTreeMap<String, BTreeMap<String, [u64; 2]>>,
}

impl SplitFile {
    /// Every scene of the folds (training, validation and test), sorted: what the final model
    /// trains on; the held-out sources' scenes are not among them.
    #[must_use]
    pub fn fold_scenes(&self) -> Vec<String> {
        let mut all: Vec<String> = self
            .folds
            .iter()
            .flat_map(|f| f.train.iter().chain(&f.validation).chain(&f.test))
            .cloned()
            .collect();
        all.sort();
        all.dedup();
        all
    }

    /// Read `split.json` from a split output directory.
    ///
    /// # Errors
    /// When missing or malformed.
    pub fn read(dir: &Path) -> Result<Self, StageError> {
        let p = dir.join("split.json");
        let text = std::fs::read_to_string(&p).map_err(|e| StageError::io("read", &p, e))?;
        serde_json::from_str(&text).map_err(|e| StageError::invalid_input(&p, e.to_string()))
    }
}

/// Read `positives.parquet`: affordance → scene → sorted rows.
///
/// # Errors
/// When unreadable.
pub fn read_positives(
    dir: &Path,
) -> Result<BTreeMap<String, BTreeMap<String, Vec<u32>>>, StageError> {
    let mut out: BTreeMap<String, BTreeMap<String, Vec<u32>>> = BTreeMap::new();
    for_each_scene_row(&dir.join("positives.parquet"), 1, |a, s, v| {
        out.entry(a.to_owned())
            .or_default()
            .entry(s.to_owned())
            .or_default()
            .push(v[0]);
    })?;
    for m in out.values_mut() {
        for v in m.values_mut() {
            v.sort_unstable();
        }
    }
    Ok(out)
}

/// Every row of a split table whose columns start with affordance, scene (strings) and then
/// `n` uint32 columns: `f(affordance, scene, those n values)`.
fn for_each_scene_row(
    p: &Path,
    n: usize,
    mut f: impl FnMut(&str, &str, &[u32]),
) -> Result<(), StageError> {
    let mut vals = vec![0u32; n];
    for b in crate::core::table::read_batches(p)? {
        let bad = || StageError::invalid_input(p, "unexpected column types");
        let a = b.column(0).as_string_opt::<i32>().ok_or_else(bad)?;
        let s = b.column(1).as_string_opt::<i32>().ok_or_else(bad)?;
        let cols = (0..n)
            .map(|k| {
                b.column(2 + k)
                    .as_primitive_opt::<arrow::datatypes::UInt32Type>()
                    .ok_or_else(bad)
            })
            .collect::<Result<Vec<_>, _>>()?;
        for i in 0..b.num_rows() {
            for (v, c) in vals.iter_mut().zip(&cols) {
                *v = c.value(i);
            }
            f(a.value(i), s.value(i), &vals);
        }
    }
    Ok(())
}

/// Read `regions.parquet`: affordance → scene → the rows of each labelled region (label box) in
/// label-file order; regions holding no pose are absent (`split.json`'s `regions` counts them).
///
/// # Errors
/// When missing (a split from before detection-level scores: rerun it) or unreadable.
pub fn read_regions(dir: &Path) -> Result<Regions, StageError> {
    let p = dir.join("regions.parquet");
    if !p.is_file() {
        return Err(StageError::invalid_input(
            &p,
            "the split has no regions.parquet (written since split version 2): rerun the split \
             stage (`affmap run` does when its version changed)",
        ));
    }
    let mut out: Regions = BTreeMap::new();
    for_each_scene_row(&p, 2, |a, s, v| {
        out.entry(a.to_owned())
            .or_default()
            .entry(s.to_owned())
            .or_default()
            .entry(v[0])
            .or_default()
            .push(v[1]);
    })?;
    for m in out.values_mut() {
        for regions in m.values_mut() {
            for rows in regions.values_mut() {
                rows.sort_unstable();
            }
        }
    }
    Ok(out)
}

/// affordance → scene → region index (the box's place among the scene's boxes of that
/// affordance, in label-file order) → its rows.
pub type Regions = BTreeMap<String, BTreeMap<String, BTreeMap<u32, Vec<u32>>>>;

/// `split.json` in `dir`.
///
/// # Errors
/// A write failure, naming the file.
pub fn write_split_json(dir: &Path, file: &SplitFile) -> Result<(), StageError> {
    let json = serde_json::to_string_pretty(file).map_err(|e| StageError::Failed(e.to_string()))?;
    let jp = dir.join("split.json");
    std::fs::write(&jp, json).map_err(|e| StageError::io("write", &jp, e))
}

/// `imbalance.parquet` in `dir`: Table 1, one row per affordance.
///
/// # Errors
/// A write failure, naming the file.
pub fn write_imbalance(dir: &Path, imbalance: &[Imbalance]) -> Result<(), StageError> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("affordance", DataType::Utf8, false),
        Field::new("scenes", DataType::UInt32, false),
        Field::new("scenes_with_positives", DataType::UInt32, false),
        Field::new("positives", DataType::UInt64, false),
        Field::new("negatives", DataType::UInt64, false),
        Field::new("ratio", DataType::Float64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            imbalance.iter().map(|i| i.affordance.name()),
        )),
        Arc::new(UInt32Array::from_iter_values(
            imbalance.iter().map(|i| i.scenes),
        )),
        Arc::new(UInt32Array::from_iter_values(
            imbalance.iter().map(|i| i.scenes_with_positives),
        )),
        Arc::new(UInt64Array::from_iter_values(
            imbalance.iter().map(|i| i.positives),
        )),
        Arc::new(UInt64Array::from_iter_values(
            imbalance.iter().map(|i| i.negatives),
        )),
        Arc::new(Float64Array::from_iter_values(
            imbalance.iter().map(|i| i.ratio),
        )),
    ];
    write_parquet(&dir.join("imbalance.parquet"), schema, cols)
}

/// `assignment.parquet` in `dir`: `fold, scene, role` (train, validation, test), sorted; a
/// held-out source's scenes follow with no fold and role `held_out`.
///
/// # Errors
/// A write failure, naming the file.
pub fn write_assignment(
    dir: &Path,
    folds: &[FoldScenes],
    held_out: &[HeldOutSource],
) -> Result<(), StageError> {
    let mut rows: Vec<(Option<u32>, &str, &str)> = Vec::new();
    for f in folds {
        for (role, list) in [
            ("train", &f.train),
            ("validation", &f.validation),
            ("test", &f.test),
        ] {
            for s in list {
                rows.push((Some(f.fold), s, role));
            }
        }
    }
    rows.sort();
    for h in held_out {
        rows.extend(h.scenes.iter().map(|s| (None, s.as_str(), "held_out")));
    }
    let schema = Arc::new(Schema::new(vec![
        Field::new("fold", DataType::UInt32, true),
        Field::new("scene", DataType::Utf8, false),
        Field::new("role", DataType::Utf8, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(rows.iter().map(|r| r.0).collect::<UInt32Array>()),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.1))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.2))),
    ];
    write_parquet(&dir.join("assignment.parquet"), schema, cols)
}

/// One scene's positives of one affordance, for [`write_positives`].
pub struct ScenePositives<'a> {
    /// The affordance.
    pub affordance: Affordance,
    /// The scene id.
    pub scene: &'a str,
    /// The positive rows within the scene's shards, ascending.
    pub rows: &'a [u32],
    /// Their grid indices, one per row.
    pub poses: &'a Poses,
}

/// `positives.parquet` in `dir`: `affordance, scene, row, ix, iy, iz, itheta`, in the order
/// given. Returns the rows written.
///
/// # Errors
/// A write failure, naming the file.
pub fn write_positives(dir: &Path, positives: &[ScenePositives<'_>]) -> Result<u64, StageError> {
    let (mut a_col, mut s_col, mut r_col) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ix, mut iy, mut iz, mut it) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for sp in positives {
        for (k, &row) in sp.rows.iter().enumerate() {
            a_col.push(sp.affordance.name());
            s_col.push(sp.scene);
            r_col.push(row);
            ix.push(sp.poses.ix[k]);
            iy.push(sp.poses.iy[k]);
            iz.push(sp.poses.iz[k]);
            it.push(sp.poses.itheta[k]);
        }
    }
    let n = r_col.len() as u64;
    let schema = Arc::new(Schema::new(vec![
        Field::new("affordance", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("row", DataType::UInt32, false),
        Field::new("ix", DataType::UInt32, false),
        Field::new("iy", DataType::UInt32, false),
        Field::new("iz", DataType::Int8, false),
        Field::new("itheta", DataType::UInt16, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(a_col)),
        Arc::new(StringArray::from(s_col)),
        Arc::new(UInt32Array::from(r_col)),
        Arc::new(UInt32Array::from(ix)),
        Arc::new(UInt32Array::from(iy)),
        Arc::new(Int8Array::from(iz)),
        Arc::new(UInt16Array::from(it)),
    ];
    write_parquet(&dir.join("positives.parquet"), schema, cols)?;
    Ok(n)
}

/// `regions.parquet` in `dir`: `affordance, scene, region, row` — the rows each label box
/// holds, `region` numbering a scene's boxes of an affordance in label-file order; from
/// (affordance, scene, each box's rows) in the order given.
///
/// # Errors
/// A write failure, naming the file.
pub fn write_regions(
    dir: &Path,
    regions: &[(Affordance, &str, &[Vec<u32>])],
) -> Result<(), StageError> {
    let (mut a_col, mut s_col, mut g_col, mut r_col) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (aff, scene, boxes) in regions {
        for (g, rows) in boxes.iter().enumerate() {
            for &row in rows {
                a_col.push(aff.name());
                s_col.push(*scene);
                g_col.push(g as u32);
                r_col.push(row);
            }
        }
    }
    let schema = Arc::new(Schema::new(vec![
        Field::new("affordance", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("region", DataType::UInt32, false),
        Field::new("row", DataType::UInt32, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(a_col)),
        Arc::new(StringArray::from(s_col)),
        Arc::new(UInt32Array::from(g_col)),
        Arc::new(UInt32Array::from(r_col)),
    ];
    write_parquet(&dir.join("regions.parquet"), schema, cols)
}
