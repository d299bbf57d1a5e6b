//! The `affordance_map` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Float64Array, Int8Array, UInt16Array, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, UpstreamSettings, closed};
use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::affordance::Affordance;
use crate::core::formats::features::{Poses, read_poses, shard_files, shard_skeleton};
use crate::core::formats::grid::Grid;
use crate::core::formats::map::MapModel;
use crate::core::formats::split::SplitFile;
use crate::core::mcapio::{ChunkCompression, Ros2Writer};
use crate::core::ros::msgs::{Header, PointCloud2, PointField, datatype, pointcloud2_schema};
use crate::core::skeleton::BONES;
use crate::core::skeleton::place;
use crate::core::svg::{Plan, plan};
use crate::core::table::write_parquet;
use crate::learn::data::{load_examples, spill_for};
use crate::learn::detection::nms;
use crate::learn::model::Model;

/// `affordance_map` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapParams {
    /// The fold whose models to use (default: the one testing this room, else the final
    /// model).
    pub fold: Option<u32>,
    /// NMS radius, metres (torso positions, horizontal).
    pub nms_radius_m: f64,
    /// Detections kept per affordance.
    pub max_detections: u32,
    /// Cloud points written to the MCAP file at most (evenly subsampled).
    pub mcap_max_points: u32,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            fold: Default::default(),
            nms_radius_m: 0.3,
            max_detections: 50,
            mcap_max_points: 300_000,
        }
    }
}

/// The stage.
#[derive(Debug, Clone)]
pub struct AffordanceMap {
    p: MapParams,
}

fn json_schema() -> &'static str {
    r#"{"title":"foxglove.SceneUpdate","type":"object","properties":{"deletions":{"type":"array"},"entities":{"type":"array","items":{"type":"object","properties":{"timestamp":{"type":"object"},"frame_id":{"type":"string"},"id":{"type":"string"},"lifetime":{"type":"object"},"frame_locked":{"type":"boolean"},"metadata":{"type":"array"},"arrows":{"type":"array"},"cubes":{"type":"array"},"spheres":{"type":"array"},"cylinders":{"type":"array"},"lines":{"type":"array"},"triangles":{"type":"array"},"texts":{"type":"array"},"models":{"type":"array"}}}}}}"#
}

fn vec3(v: [f64; 3]) -> serde_json::Value {
    serde_json::json!({"x": v[0], "y": v[1], "z": v[2]})
}

impl Stage for AffordanceMap {
    const KIND: &'static str = "affordance_map";
    const VERSION: u32 = 5;
    const MODE: Mode = Mode::PerScene;
    type Params = MapParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("fold", 0.0, 99.0).note(" (and a fold of the split)"),
        closed("nms_radius_m", 0.0, 100.0).note(" m"),
        closed("max_detections", 1.0, 10_000_000.0).note(" (per affordance)"),
        closed("mcap_max_points", 0.0, 1_000_000_000.0),
    ];

    fn from_params(p: MapParams) -> Result<Self, ParamError> {
        ParamError::check_non_negative("nms_radius_m", p.nms_radius_m, "")?;
        ParamError::check_at_least("max_detections", p.max_detections, 1, "")?;
        Ok(Self { p })
    }
    /// `fold` must be one the split upstream makes (0 to k − 1) and, where the train stage
    /// upstream trains only some `folds`, one of those.
    fn check_upstream(&self, upstream: &[UpstreamSettings]) -> Result<(), ParamError> {
        let Some(fold) = self.p.fold else {
            return Ok(());
        };
        let nearest = |kind: &str| upstream.iter().find(|u| u.kind == kind);
        if let Some(train) = nearest("train")
            && let Some(folds) = train.settings.get("folds").and_then(|v| v.as_array())
            && !folds.iter().any(|f| f.as_u64() == Some(u64::from(fold)))
        {
            return Err(ParamError::invalid(
                "fold",
                fold,
                &format!(
                    "is not a fold the train stage {:?} trains (its folds are {}); set one of \
                     them, or leave fold unset to map each room with the fold that tests it",
                    train.stage,
                    serde_json::Value::Array(folds.clone())
                ),
            ));
        }
        if let Some(split) = nearest("split")
            && let Some(k) = split.settings.get("k").and_then(serde_json::Value::as_u64)
            && u64::from(fold) >= k
        {
            return Err(ParamError::invalid(
                "fold",
                fold,
                &format!(
                    "is not a fold of the split {:?}, which makes folds 0 to {} (k = {k}); set \
                     one of them, or leave fold unset to map each room with the fold that \
                     tests it",
                    split.stage,
                    k - 1
                ),
            ));
        }
        Ok(())
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("features", "feature shards (featurise)"),
            Slot::per_scene("grid", "voxel grid (voxelise)"),
            Slot::per_scene("cloud", "scene cloud (ingest_mcap), for the MCAP view"),
            Slot::single("models", "one train stage's models"),
            Slot::single(
                "split",
                "the split, to map each labelled room with the model that did not see it",
            )
            .optional(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene(
            "map",
            "<affordance>/{scores,cells,detections}.parquet, heatmap.svg; map.mcap",
        )];
        O
    }
    fn describe(&self) -> String {
        format!("affordance map, NMS {} m", self.p.nms_radius_m)
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let scene = ctx.scene_id()?.to_owned();
        let fdir = ctx.input("features")?.path()?.to_path_buf();
        let gdir = ctx.input("grid")?.path()?.to_path_buf();
        let cdir = ctx.input("cloud")?.path()?.to_path_buf();
        let mdir = ctx.input("models")?.path()?.to_path_buf();
        let fold = self.fold_of(ctx, &scene)?;
        let grid = Grid::read(&crate::core::formats::grid::grid_file(&gdir))?;
        let map_from_grid: Matrix4<f64> =
            grid.aligned_from_map().try_inverse().ok_or_else(|| {
                StageError::invalid_input(&gdir, "the grid's aligned_from_map is singular")
            })?;
        let out = ctx.output_dir("map")?;
        let features = BTreeMap::from([(scene.clone(), fdir.clone())]);
        let mut mcap = MapMcap::create(&out.join("map.mcap"), map_from_grid)?;
        mcap.write_cloud(&cdir, self.p.mcap_max_points)?;
        let mut summary = match fold {
            Some(k) => RunSummary::default().with_metric("fold", k),
            None => RunSummary::default(),
        };
        // A model bundle (from another pipeline): its models must read features like these.
        let bundle = if mdir.join("bundle.json").is_file() {
            Some(crate::core::formats::bundle::BundleFile::read(&mdir)?)
        } else {
            None
        };
        for a in Affordance::folders_in(&mdir)? {
            let Some(mp) = model_file(ctx, &mdir, a, fold, &scene, self.p.fold.is_some())? else {
                continue;
            };
            let model = Model::read(&mp)?;
            if let Some(b) = &bundle
                && let Some(sf) = shard_files(&fdir, a.name())?.first()
            {
                b.check_features(&mdir, a, sf, grid.meta.voxel_size_m)?;
            }
            if model.final_model {
                summary = summary.with_metric("final_model", 1);
            }
            // 1. Score every pose of the room.
            let spill = spill_for(ctx, &features, a.name(), 0)?;
            let ex = load_examples(
                &features,
                a.name(),
                model.params.features,
                &BTreeMap::new(),
                spill.to.as_ref(),
            )?;
            if ex.names != model.feature_names {
                return Err(StageError::Failed(format!(
                    "{}: the model was trained on other features ({} columns, the shards have {})",
                    mp.display(),
                    model.feature_names.len(),
                    ex.names.len()
                )));
            }
            let mut poses = Poses::default();
            for sf in shard_files(&fdir, a.name())? {
                read_poses(&sf, &mut poses)?;
            }
            let rows: Vec<u32> = (0..ex.m.n as u32).collect();
            let scores = model.scorer.scores(&ex.m, &rows);
            // 2. The best pose per cell and the detections after NMS.
            let best = best_per_cell(&poses, &scores);
            let det = nms(
                &poses.pose,
                &scores,
                model.threshold,
                self.p.nms_radius_m,
                self.p.max_detections as usize,
            );
            // 3. The tables, the heat map and what the map says of its model.
            let adir = out.join(a.name());
            std::fs::create_dir_all(&adir)
                .map_err(|e| StageError::io("create directory", &adir, e))?;
            write_map_tables(&adir, &poses, &scores, &best, &det)?;
            let which = if model.final_model {
                "final model".to_owned()
            } else {
                format!("fold {}", model.fold)
            };
            let title = format!(
                "{} — {scene}, {} ({which}): best score per cell",
                a.name(),
                model.method.name()
            );
            let hp = adir.join("heatmap.svg");
            std::fs::write(&hp, heat_map(&grid, &scores, &best, &det, title))
                .map_err(|e| StageError::io("write", &hp, e))?;
            MapModel {
                affordance: a,
                calibration: model.calibration,
                detections: det.len(),
                fold: (!model.final_model).then_some(model.fold),
                method: model.method.name().to_owned(),
                model: model.file_stem(),
                poses: scores.len(),
                threshold: model.threshold,
                threshold_rule: model.threshold_rule.name().to_owned(),
            }
            .write(&adir)?;
            // 4. Foxglove: the detections' skeletons — the skeleton the features placed, as
            // featurise recorded it — as line lists and torso spheres, map frame.
            let shards = shard_files(&fdir, a.name())?;
            let (skel, _) = shard_skeleton(shards.first().unwrap_or(&fdir))?;
            mcap.write_detections(a, model.method.name(), &skel, &det)?;
            summary = summary
                .with_rows(
                    &format!("map/{}/scores.parquet", a.name()),
                    scores.len() as u64,
                )
                .with_metric(&format!("detections_{}", a.name()), det.len() as u64);
        }
        mcap.finish()?;
        Ok(summary)
    }
}

impl AffordanceMap {
    /// The fold whose models map `scene`: the `fold` param, else the fold testing it (from the
    /// split, when wired); `None` when it is in no fold (the final model maps it).
    fn fold_of(&self, ctx: &StageCtx<'_>, scene: &str) -> Result<Option<u32>, StageError> {
        Ok(match (self.p.fold, ctx.input_opt("split")) {
            (Some(f), _) => Some(f),
            (None, Some(s)) => {
                let split = SplitFile::read(s.path()?)?;
                split
                    .folds
                    .iter()
                    .find(|f| f.test.iter().any(|t| t == scene))
                    .map(|f| f.fold)
            }
            (None, None) => None,
        })
    }
}

/// The model file of `a` that maps a scene of `fold` (`None`: in no fold — the final model,
/// or fold 0's with a warning when the train stage made none); `None` when there is none.
fn model_file(
    ctx: &mut StageCtx<'_>,
    mdir: &Path,
    a: Affordance,
    fold: Option<u32>,
    scene: &str,
    fold_param: bool,
) -> Result<Option<PathBuf>, StageError> {
    let adir_in = mdir.join(a.name());
    let mp = match fold {
        Some(k) if fold_param && !adir_in.join(format!("fold-{k}.json")).is_file() => {
            let mut have: Vec<u32> = std::fs::read_dir(&adir_in)
                .map(|rd| {
                    rd.flatten()
                        .filter_map(|e| {
                            e.file_name()
                                .to_str()?
                                .strip_prefix("fold-")?
                                .strip_suffix(".json")?
                                .parse()
                                .ok()
                        })
                        .collect()
                })
                .unwrap_or_default();
            have.sort_unstable();
            return Err(StageError::invalid_input(
                &adir_in,
                format!(
                    "param fold = {k}: the models of {} have {} (in {}); set fold to one of them, or \
                 leave it unset to map each scene with the fold that tests it",
                    a.name(),
                    if have.is_empty() {
                        "no fold models".to_owned()
                    } else {
                        format!(
                            "folds {}",
                            have.iter()
                                .map(u32::to_string)
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    },
                    adir_in.display()
                ),
            ));
        }
        Some(k) => adir_in.join(format!("fold-{k}.json")),
        None if adir_in.join("final.json").is_file() => adir_in.join("final.json"),
        None => {
            let f0 = adir_in.join("fold-0.json");
            if f0.is_file() {
                ctx.warn(format!(
                    "{scene} is in no fold and {} has no final model (its train stage has \
                     final_model = false): mapped with fold 0's model, trained on part of the \
                     labelled scenes",
                    a.name()
                ));
            }
            f0
        }
    };
    Ok(mp.is_file().then_some(mp))
}

/// The row of the best-scoring pose of each (ix, iy) cell.
fn best_per_cell(poses: &Poses, scores: &[f64]) -> BTreeMap<(u32, u32), usize> {
    let mut best: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    for i in 0..scores.len() {
        let k = (poses.ix[i], poses.iy[i]);
        let e = best.entry(k).or_insert(i);
        if scores[i] > scores[*e] {
            *e = i;
        }
    }
    best
}

/// `scores.parquet` (every pose), `cells.parquet` (the best per cell) and
/// `detections.parquet` (after NMS), one schema.
fn write_map_tables(
    adir: &Path,
    poses: &Poses,
    scores: &[f64],
    best: &BTreeMap<(u32, u32), usize>,
    det: &[crate::learn::detection::Detection],
) -> Result<(), StageError> {
    let field = |n: &str, t: DataType| Field::new(n, t, false);
    let pose_cols = |sel: &[usize]| -> Vec<ArrayRef> {
        let f32s = |k: usize| -> ArrayRef {
            Arc::new(Float32Array::from_iter_values(
                sel.iter().map(|&i| poses.pose[i][k]),
            ))
        };
        vec![
            Arc::new(UInt32Array::from_iter_values(
                sel.iter().map(|&i| poses.ix[i]),
            )),
            Arc::new(UInt32Array::from_iter_values(
                sel.iter().map(|&i| poses.iy[i]),
            )),
            Arc::new(Int8Array::from_iter_values(
                sel.iter().map(|&i| poses.iz[i]),
            )),
            Arc::new(UInt16Array::from_iter_values(
                sel.iter().map(|&i| poses.itheta[i]),
            )),
            f32s(0),
            f32s(1),
            f32s(2),
            f32s(3),
            Arc::new(Float64Array::from_iter_values(
                sel.iter().map(|&i| scores[i]),
            )),
        ]
    };
    let mut fields = crate::core::formats::features::pose_fields().to_vec();
    fields.push(field("score", DataType::Float64));
    let schema = Arc::new(Schema::new(fields));
    let all: Vec<usize> = (0..scores.len()).collect();
    write_parquet(
        &adir.join("scores.parquet"),
        schema.clone(),
        pose_cols(&all),
    )?;
    let cells: Vec<usize> = best.values().copied().collect();
    write_parquet(
        &adir.join("cells.parquet"),
        schema.clone(),
        pose_cols(&cells),
    )?;
    let det_rows: Vec<usize> = det.iter().map(|d| d.row).collect();
    write_parquet(
        &adir.join("detections.parquet"),
        schema,
        pose_cols(&det_rows),
    )
}

/// The heat-map SVG: the best score per cell scaled over the room's cells, obstacles, and
/// the detections.
fn heat_map(
    grid: &Grid,
    scores: &[f64],
    best: &BTreeMap<(u32, u32), usize>,
    det: &[crate::learn::detection::Detection],
    title: String,
) -> String {
    let [nx, ny, nz] = grid.meta.dims;
    let v = grid.meta.voxel_size_m;
    let mut occ = vec![0u8; nx * ny];
    for ix in 0..nx {
        for iy in 0..ny {
            for iz in 0..nz {
                let z = grid.meta.origin_m[2] + (iz as f64 + 0.5) * v;
                if z > 0.15 && z < 2.0 && grid.occupied[grid.index(ix, iy, iz)] {
                    occ[ix * ny + iy] = 1;
                }
            }
        }
    }
    let vals: Vec<f64> = best
        .values()
        .map(|&i| scores[i])
        .filter(|s| s.is_finite() && *s > -1e29)
        .collect();
    let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut heat = vec![None; nx * ny];
    for (&(ix, iy), &i) in best {
        let (ix, iy) = (ix as usize, iy as usize);
        if ix < nx && iy < ny && hi > lo {
            heat[ix * ny + iy] = Some(((scores[i] - lo) / (hi - lo)).clamp(0.0, 1.0));
        }
    }
    let mut xs: Vec<u32> = best.keys().map(|k| k.0).collect();
    xs.dedup();
    let stride = xs
        .windows(2)
        .map(|w| (w[1] - w[0]) as usize)
        .min()
        .unwrap_or(1)
        .max(1);
    plan(&Plan {
        title,
        cell_m: v,
        origin: [grid.meta.origin_m[0], grid.meta.origin_m[1]],
        dims: [nx, ny],
        cells: occ,
        heat,
        heat_stride: stride,
        truth: vec![],
        detections: det
            .iter()
            .map(|d| ([d.pose[0], d.pose[1], d.pose[3]], true))
            .collect(),
        path: vec![],
        marker_label: String::new(),
    })
}

/// `map.mcap`: the scene cloud and, per affordance, a Foxglove scene update with the
/// detections' skeletons, in the map frame.
struct MapMcap {
    w: Ros2Writer,
    path: PathBuf,
    map_from_grid: Matrix4<f64>,
}

impl MapMcap {
    fn create(path: &Path, map_from_grid: Matrix4<f64>) -> Result<Self, StageError> {
        let w = Ros2Writer::create(path, ChunkCompression::Zstd).map_err(|e| mcap_err(path, e))?;
        Ok(Self {
            w,
            path: path.to_path_buf(),
            map_from_grid,
        })
    }

    fn to_map(&self, p: [f64; 3]) -> [f64; 3] {
        let q = self.map_from_grid * Vector4::new(p[0], p[1], p[2], 1.0);
        [q[0], q[1], q[2]]
    }

    /// The scene cloud (map frame), evenly subsampled to at most `max_points`.
    fn write_cloud(&mut self, cdir: &Path, max_points: u32) -> Result<(), StageError> {
        let cloud = crate::core::formats::cloud::read_parquet(
            &crate::core::formats::cloud::cloud_file(cdir),
        )?;
        let step = (cloud.len() / max_points.max(1) as usize).max(1);
        let idx: Vec<usize> = (0..cloud.len()).step_by(step).collect();
        let mut data = Vec::with_capacity(idx.len() * 12);
        for &i in &idx {
            for v in [cloud.x[i], cloud.y[i], cloud.z[i]] {
                data.extend_from_slice(&(v as f32).to_le_bytes());
            }
        }
        let f = |n: &str, o: u32| PointField {
            name: n.into(),
            offset: o,
            datatype: datatype::FLOAT32,
            count: 1,
        };
        let pc = PointCloud2 {
            header: Header {
                stamp: Default::default(),
                frame_id: "map".into(),
            },
            height: 1,
            width: idx.len() as u32,
            fields: vec![f("x", 0), f("y", 4), f("z", 8)],
            is_bigendian: false,
            point_step: 12,
            row_step: 12 * idx.len() as u32,
            data: std::borrow::Cow::Owned(data),
            is_dense: true,
        };
        let ch = self
            .w
            .add_topic(
                "/affmap/cloud",
                "sensor_msgs/msg/PointCloud2",
                &pointcloud2_schema(),
            )
            .map_err(|e| mcap_err(&self.path, e))?;
        self.w
            .write(ch, 0, &pc.encode())
            .map_err(|e| mcap_err(&self.path, e))
    }

    /// `/affmap/<affordance>`: the detections' skeletons as line lists, torsos as spheres.
    fn write_detections(
        &mut self,
        a: Affordance,
        method: &str,
        skel: &crate::core::skeleton::Skeleton,
        det: &[crate::learn::detection::Detection],
    ) -> Result<(), StageError> {
        let mut points = Vec::new();
        let mut spheres = Vec::new();
        for d in det {
            let joints = place(skel, d.pose);
            for (b0, b1) in BONES {
                points.push(vec3(self.to_map(joints[b0])));
                points.push(vec3(self.to_map(joints[b1])));
            }
            spheres.push(serde_json::json!({
                "pose": {"position": vec3(self.to_map([d.pose[0], d.pose[1], d.pose[2]])), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                "size": {"x": 0.12, "y": 0.12, "z": 0.12},
                "color": {"r": 0.84, "g": 0.37, "b": 0.0, "a": 1.0},
            }));
        }
        let zero = serde_json::json!({"sec": 0, "nsec": 0});
        let msg = serde_json::json!({
            "deletions": [],
            "entities": [{
                "timestamp": zero, "frame_id": "map", "id": a.name(), "lifetime": zero,
                "frame_locked": true, "metadata": [{"key": "method", "value": method}],
                "arrows": [], "cubes": [], "spheres": spheres, "cylinders": [],
                "lines": [{
                    "type": 2, "pose": {"position": vec3([0.0; 3]), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                    "thickness": 0.02, "scale_invariant": false, "points": points,
                    "color": {"r": 0.0, "g": 0.45, "b": 0.7, "a": 1.0}, "colors": [], "indices": [],
                }],
                "triangles": [], "texts": [], "models": [],
            }],
        });
        let ch = self
            .w
            .add_json_topic(
                &format!("/affmap/{}", a.name()),
                "foxglove.SceneUpdate",
                json_schema(),
            )
            .map_err(|e| mcap_err(&self.path, e))?;
        self.w
            .write(ch, 0, msg.to_string().as_bytes())
            .map_err(|e| mcap_err(&self.path, e))
    }

    fn finish(self) -> Result<(), StageError> {
        let path = self.path;
        self.w.finish().map_err(|e| mcap_err(&path, e))
    }
}

fn mcap_err(path: &Path, e: mcap::McapError) -> StageError {
    StageError::Failed(format!("cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nms_keeps_the_best_and_suppresses_neighbours() {
        let poses = [
            [0.0, 0.0, 1.0, 0.0],
            [0.1, 0.0, 1.0, 1.0],
            [1.0, 0.0, 1.0, 0.0],
            [2.0, 0.0, 1.0, 0.0],
        ];
        let scores = [0.5, 0.9, 0.4, -1.0];
        let d = nms(&poses, &scores, 0.0, 0.3, 10);
        assert_eq!(d.iter().map(|d| d.row).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(nms(&poses, &scores, 0.0, 0.3, 1).len(), 1);
        assert_eq!(nms(&poses, &scores, 0.0, 0.0, 10).len(), 3);
    }
}
