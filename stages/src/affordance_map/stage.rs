//! The `affordance_map` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Float64Array, Int8Array, UInt16Array, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};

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
        let grid = Grid::read(&crate::core::formats::grid::grid_file(&gdir))?;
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
        let cloud = crate::core::formats::cloud::read_parquet(
            &crate::core::formats::cloud::cloud_file(&cdir),
        )?;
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
            Some(crate::core::formats::bundle::BundleFile::read(&mdir)?)
        } else {
            None
        };
        for a in Affordance::folders_in(&mdir)? {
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
            let hp = adir.join("heatmap.svg");
            std::fs::write(&hp, svg).map_err(|e| StageError::io("write", &hp, e))?;
            // Foxglove: skeleton line lists and torso spheres, map frame.
            // The skeleton the features placed, as featurise recorded it.
            let first = shard_files(&fdir, a.name())?;
            let (skel, _) = shard_skeleton(first.first().unwrap_or(&fdir))?;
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
