//! Stage kind `affordance_map` (per-scene): a trained method's models applied to every pose of a
//! room, with or without labels.
//!
//! For each affordance: the score of every pose, the best heading per cell (over θ and the z
//! levels), the detections (poses scoring above the model's threshold, then greedy non-maximum
//! suppression: the best first, dropping any within `nms_radius_m` of a kept one, at most
//! `max_detections`), and a heat-map SVG (best score per cell over the room's obstacles, the
//! detections as torso circles with facing lines). One `map.mcap` per room opens in Foxglove:
//! the scene cloud (`/affmap/cloud`, `sensor_msgs/msg/PointCloud2`, map frame) and, per
//! affordance, the detected skeletons as `foxglove.SceneUpdate` line lists and torso spheres
//! (`/affmap/<affordance>`, JSON), in the map frame.
//!
//! Which model: fold `fold`'s if set; otherwise the fold whose test scenes hold this room (so a
//! labelled room is mapped by a model that never saw it), and for a room in no fold (or without
//! the split) the train stage's final model (`<affordance>/final.json`: trained on every
//! labelled scene with the hyper-parameters the folds chose, see [`super::train`]); a train
//! stage with `final_model = false` has none, and such a room is then mapped with fold 0's model,
//! with a warning. `model.json` and the heat-map's title say which.
//!
//! Output `map/`: `<affordance>/scores.parquet`, `<affordance>/cells.parquet`,
//! `<affordance>/detections.parquet`, `<affordance>/heatmap.svg`, `<affordance>/model.json`
//! (method, `model` — `final` or `fold-<k>` —, fold, threshold, calibration), `map.mcap`.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Float64Array, Int8Array, UInt16Array, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};

use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::data::{Poses, load_examples, read_poses, shard_files, spill_for};
use super::split::{SplitFile, write_parquet};
use super::train::Model;
use crate::featurise::features::place;
use crate::featurise::skeleton::{BONES, builtin};
use crate::mcapio::{ChunkCompression, Ros2Writer};
use crate::report::svg::{Plan, plan};
use crate::ros::msgs::{Header, PointCloud2, PointField, datatype, pointcloud2_schema};
use crate::synth::room::Affordance;
use crate::voxelise::grid::Grid;

/// The poses of a map's `scores.parquet`, `cells.parquet` or `detections.parquet`, in the
/// file's order: ((x, y, z, θ) in the grid's aligned frame, score).
///
/// # Errors
/// When the file is unreadable or lacks a column.
pub fn read_map_poses(path: &std::path::Path) -> Result<Vec<([f64; 4], f64)>, StageError> {
    use arrow::array::AsArray;
    use arrow::datatypes::{Float32Type, Float64Type};
    let mut out = Vec::new();
    for b in super::data::read_batches(path)? {
        let bad =
            |c: &str| StageError::invalid_input(path, format!("column {c} missing or mistyped"));
        let f32c = |c: &str| {
            b.column_by_name(c)
                .and_then(|a| a.as_primitive_opt::<Float32Type>().cloned())
                .ok_or_else(|| bad(c))
        };
        let (x, y, z, t) = (f32c("x_m")?, f32c("y_m")?, f32c("z_m")?, f32c("theta_rad")?);
        let s = b
            .column_by_name("score")
            .and_then(|a| a.as_primitive_opt::<Float64Type>().cloned())
            .ok_or_else(|| bad("score"))?;
        for i in 0..b.num_rows() {
            out.push((
                [x.value(i), y.value(i), z.value(i), t.value(i)].map(f64::from),
                s.value(i),
            ));
        }
    }
    Ok(out)
}

/// `affordance_map` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapParams {
    /// The fold whose models to use (default: the one testing this room, else the final
    /// model).
    #[serde(default)]
    pub fold: Option<u32>,
    /// NMS radius, metres (torso positions, horizontal).
    #[serde(default = "d_radius")]
    pub nms_radius_m: f64,
    /// Detections kept per affordance.
    #[serde(default = "d_max")]
    pub max_detections: u32,
    /// Cloud points written to the MCAP file at most (evenly subsampled).
    #[serde(default = "d_points")]
    pub mcap_max_points: u32,
}

fn d_radius() -> f64 {
    0.3
}
fn d_max() -> u32 {
    50
}
fn d_points() -> u32 {
    300_000
}

/// The stage.
#[derive(Debug, Clone)]
pub struct AffordanceMap {
    p: MapParams,
}

/// One kept detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Row within the scene's shards.
    pub row: usize,
    /// Pose in the grid frame (x, y, z, θ).
    pub pose: [f64; 4],
    /// Score.
    pub score: f64,
}

/// Greedy non-maximum suppression over (pose, score), scores above `threshold`.
pub fn nms(
    poses: &[[f32; 4]],
    scores: &[f64],
    threshold: f64,
    radius: f64,
    max: usize,
) -> Vec<Detection> {
    let mut cand: Vec<usize> = (0..scores.len())
        .filter(|&i| scores[i] > threshold)
        .collect();
    cand.sort_unstable_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut kept: Vec<Detection> = Vec::new();
    let r2 = radius * radius;
    for i in cand {
        if kept.len() >= max {
            break;
        }
        let p = poses[i].map(f64::from);
        if kept
            .iter()
            .all(|k| (k.pose[0] - p[0]).powi(2) + (k.pose[1] - p[1]).powi(2) > r2)
        {
            kept.push(Detection {
                row: i,
                pose: p,
                score: scores[i],
            });
        }
    }
    kept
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

    fn from_params(p: MapParams) -> Result<Self, ParamError> {
        if !(p.nms_radius_m.is_finite() && p.nms_radius_m >= 0.0) {
            return Err(ParamError::out_of_range(
                "nms_radius_m",
                p.nms_radius_m,
                ">= 0",
            ));
        }
        if p.max_detections == 0 {
            return Err(ParamError::out_of_range(
                "max_detections",
                p.max_detections,
                ">= 1",
            ));
        }
        Ok(Self { p })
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
    /// The compiled-in skeletons it draws.
    fn embedded(&self) -> Option<serde_json::Value> {
        Some(crate::featurise::skeleton::key_data(
            &crate::synth::room::Affordance::ALL,
        ))
    }
    fn describe(&self) -> String {
        format!("affordance map, NMS {} m", self.p.nms_radius_m)
    }

    #[allow(clippy::too_many_lines)]
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let scene = ctx.scene_id()?.to_owned();
        let fdir = ctx.input("features")?.path()?.to_path_buf();
        let gdir = ctx.input("grid")?.path()?.to_path_buf();
        let cdir = ctx.input("cloud")?.path()?.to_path_buf();
        let mdir = ctx.input("models")?.path()?.to_path_buf();
        // `None`: the room is in no fold — the final model.
        let fold: Option<u32> = match (self.p.fold, ctx.input_opt("split")) {
            (Some(f), _) => Some(f),
            (None, Some(s)) => {
                let split = SplitFile::read(s.path()?)?;
                split
                    .folds
                    .iter()
                    .find(|f| f.test.contains(&scene))
                    .map(|f| f.fold)
            }
            (None, None) => None,
        };
        let grid = Grid::read(&crate::voxelise::grid_file(&gdir))?;
        let map_from_grid: Matrix4<f64> =
            grid.aligned_from_map().try_inverse().ok_or_else(|| {
                StageError::invalid_input(&gdir, "the grid's aligned_from_map is singular")
            })?;
        let to_map = |p: [f64; 3]| {
            let q = map_from_grid * Vector4::new(p[0], p[1], p[2], 1.0);
            [q[0], q[1], q[2]]
        };
        let out = ctx.output_dir("map")?;
        let features = BTreeMap::from([(scene.clone(), fdir.clone())]);
        let mcap_path = out.join("map.mcap");
        let mcap_err = |e: mcap::McapError| {
            StageError::Failed(format!("cannot write {}: {e}", mcap_path.display()))
        };
        let mut w = Ros2Writer::create(&mcap_path, ChunkCompression::Zstd).map_err(mcap_err)?;
        // The scene cloud, map frame, subsampled.
        let cloud = crate::cloud::read_parquet(&crate::ingest_mcap::cloud_file(&cdir))?;
        let step = (cloud.len() / self.p.mcap_max_points.max(1) as usize).max(1);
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
        let ch = w
            .add_topic(
                "/affmap/cloud",
                "sensor_msgs/msg/PointCloud2",
                &pointcloud2_schema(),
            )
            .map_err(mcap_err)?;
        w.write(ch, 0, &pc.encode()).map_err(mcap_err)?;
        let mut summary = match fold {
            Some(k) => RunSummary::default().with_metric("fold", k),
            None => RunSummary::default(),
        };
        // A model bundle (from another pipeline): its models must read features like these.
        let bundle = if mdir.join("bundle.json").is_file() {
            Some(super::bundle::BundleFile::read(&mdir)?)
        } else {
            None
        };
        for a in Affordance::ALL {
            let adir_in = mdir.join(a.name());
            let mp = match fold {
                Some(k) => adir_in.join(format!("fold-{k}.json")),
                None if adir_in.join("final.json").is_file() => adir_in.join("final.json"),
                None => {
                    let f0 = adir_in.join("fold-0.json");
                    if f0.is_file() {
                        ctx.warn(format!(
                            "{scene} is in no fold and {} has no final model (its train stage \
                             has final_model = false): mapped with fold 0's model, trained on \
                             part of the labelled scenes",
                            a.name()
                        ));
                    }
                    f0
                }
            };
            if !mp.is_file() {
                continue;
            }
            let model = Model::read(&mp)?;
            if let Some(b) = &bundle
                && let Some(sf) = shard_files(&fdir, a.name())?.first()
            {
                b.check_features(&mdir, a, sf, grid.meta.voxel_size_m)?;
            }
            let which = if model.final_model {
                "final model".to_owned()
            } else {
                format!("fold {}", model.fold)
            };
            if model.final_model {
                summary = summary.with_metric("final_model", 1);
            }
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
            let adir = out.join(a.name());
            std::fs::create_dir_all(&adir)
                .map_err(|e| StageError::io("create directory", &adir, e))?;
            let field = |n: &str, t: DataType| Field::new(n, t, false);
            let pose_cols = |sel: &[usize]| -> Vec<ArrayRef> {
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
                    Arc::new(Float32Array::from_iter_values(
                        sel.iter().map(|&i| poses.pose[i][0]),
                    )),
                    Arc::new(Float32Array::from_iter_values(
                        sel.iter().map(|&i| poses.pose[i][1]),
                    )),
                    Arc::new(Float32Array::from_iter_values(
                        sel.iter().map(|&i| poses.pose[i][2]),
                    )),
                    Arc::new(Float32Array::from_iter_values(
                        sel.iter().map(|&i| poses.pose[i][3]),
                    )),
                    Arc::new(Float64Array::from_iter_values(
                        sel.iter().map(|&i| scores[i]),
                    )),
                ]
            };
            let schema = Arc::new(Schema::new(vec![
                field("ix", DataType::UInt32),
                field("iy", DataType::UInt32),
                field("iz", DataType::Int8),
                field("itheta", DataType::UInt16),
                field("x_m", DataType::Float32),
                field("y_m", DataType::Float32),
                field("z_m", DataType::Float32),
                field("theta_rad", DataType::Float32),
                field("score", DataType::Float64),
            ]));
            let all: Vec<usize> = (0..scores.len()).collect();
            write_parquet(
                &adir.join("scores.parquet"),
                schema.clone(),
                pose_cols(&all),
            )?;
            // Best pose per cell.
            let mut best: BTreeMap<(u32, u32), usize> = BTreeMap::new();
            for i in 0..scores.len() {
                let k = (poses.ix[i], poses.iy[i]);
                let e = best.entry(k).or_insert(i);
                if scores[i] > scores[*e] {
                    *e = i;
                }
            }
            let cells: Vec<usize> = best.values().copied().collect();
            write_parquet(
                &adir.join("cells.parquet"),
                schema.clone(),
                pose_cols(&cells),
            )?;
            let det = nms(
                &poses.pose,
                &scores,
                model.threshold,
                self.p.nms_radius_m,
                self.p.max_detections as usize,
            );
            let det_rows: Vec<usize> = det.iter().map(|d| d.row).collect();
            write_parquet(
                &adir.join("detections.parquet"),
                schema,
                pose_cols(&det_rows),
            )?;
            // Heat map: best score per cell, scaled over the room's cells.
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
            let vals: Vec<f64> = cells
                .iter()
                .map(|&i| scores[i])
                .filter(|s| s.is_finite() && *s > -1e29)
                .collect();
            let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut heat = vec![None; nx * ny];
            for (&(ix, iy), &i) in &best {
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
            let svg = plan(&Plan {
                title: format!(
                    "{} — {scene}, {} ({which}): best score per cell",
                    a.name(),
                    model.method.name()
                ),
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
            });
            let meta = serde_json::json!({
                "method": model.method, "affordance": a, "model": model.file_stem(),
                "fold": (!model.final_model).then_some(model.fold), "threshold": model.threshold,
                "calibration": model.calibration,
                "threshold_rule": model.threshold_rule, "poses": scores.len(), "detections": det.len(),
            });
            let mp2 = adir.join("model.json");
            std::fs::write(
                &mp2,
                serde_json::to_string_pretty(&meta)
                    .map_err(|e| StageError::Failed(e.to_string()))?,
            )
            .map_err(|e| StageError::io("write", &mp2, e))?;
            let hp = adir.join("heatmap.svg");
            std::fs::write(&hp, svg).map_err(|e| StageError::io("write", &hp, e))?;
            // Foxglove: skeleton line lists and torso spheres, map frame.
            let skel = builtin(a);
            let mut points = Vec::new();
            let mut spheres = Vec::new();
            for d in &det {
                let joints = place(&skel, d.pose);
                for (b0, b1) in BONES {
                    points.push(vec3(to_map(joints[b0])));
                    points.push(vec3(to_map(joints[b1])));
                }
                spheres.push(serde_json::json!({
                    "pose": {"position": vec3(to_map([d.pose[0], d.pose[1], d.pose[2]])), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                    "size": {"x": 0.12, "y": 0.12, "z": 0.12},
                    "color": {"r": 0.84, "g": 0.37, "b": 0.0, "a": 1.0},
                }));
            }
            let zero = serde_json::json!({"sec": 0, "nsec": 0});
            let msg = serde_json::json!({
                "deletions": [],
                "entities": [{
                    "timestamp": zero, "frame_id": "map", "id": a.name(), "lifetime": zero,
                    "frame_locked": true, "metadata": [{"key": "method", "value": model.method.name()}],
                    "arrows": [], "cubes": [], "spheres": spheres, "cylinders": [],
                    "lines": [{
                        "type": 2, "pose": {"position": vec3([0.0; 3]), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                        "thickness": 0.02, "scale_invariant": false, "points": points,
                        "color": {"r": 0.0, "g": 0.45, "b": 0.7, "a": 1.0}, "colors": [], "indices": [],
                    }],
                    "triangles": [], "texts": [], "models": [],
                }],
            });
            let ch = w
                .add_json_topic(
                    &format!("/affmap/{}", a.name()),
                    "foxglove.SceneUpdate",
                    json_schema(),
                )
                .map_err(mcap_err)?;
            w.write(ch, 0, msg.to_string().as_bytes())
                .map_err(mcap_err)?;
            summary = summary
                .with_rows(
                    &format!("map/{}/scores.parquet", a.name()),
                    scores.len() as u64,
                )
                .with_metric(&format!("detections_{}", a.name()), det.len() as u64);
        }
        w.finish().map_err(mcap_err)?;
        Ok(summary)
    }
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
