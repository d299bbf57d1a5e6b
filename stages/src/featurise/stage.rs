//! Stage kind `featurise` (per-scene): every pose (x, y, z, θ) of the room's grid → the
//! distance, collision and normal features of each skeleton, in Parquet shards.
//!
//! The pose grid: x, y at the centres of the grid's voxels inside the room's extent (every
//! `xy_stride`-th), z at the skeleton's torso height plus `z_levels` voxel steps, θ in
//! `theta_steps` steps of `theta_step_rad`. Poses are produced and written in chunks of
//! `chunk_poses` (one Parquet row group each), so memory stays bounded whatever the room size;
//! a writer thread encodes each chunk while the threads compute the next.
//!
//! | param | type | default | meaning |
//! |---|---|---|---|
//! | `affordances` | `[name]` | the three built-in | which affordances' skeletons |
//! | `theta_steps` | int ≥ 1 | `63` | headings |
//! | `theta_step_rad` | float > 0 | `0.1` | heading step |
//! | `z_levels` | `[int]` | `[-1, 0, 1]` | voxel steps around the torso height |
//! | `xy_stride` | int ≥ 1 | `1` | every n-th voxel in x and y |
//! | `lookup` | `nearest`/`trilinear` | `nearest` | DT sampling |
//! | `normal_cube` | table or absent | 1 m cube, 0.1 m cells, x/y/z | normal features (`{}` for the paper's size) |
//! | `normal_cube.source` | `voxel_centre`/`cell_points` | `voxel_centre` | a cell's normal: the voxel at its centre, or the mean of the points inside it (the paper's; needs voxelise's `point_normals`) |
//! | `normals` | bool | `true` | include the normal features |
//! | `chunk_poses` | int | `65536` | poses per chunk / row group |
//! | `prune_torso_in_obstacle` | bool | `false` | skip poses whose torso is in an occupied voxel |
//! | `memory_budget_mb` | int | `512` | chunks shrink so the chunk being computed and the one being written stay within this |
//!
//! Inputs: `grid` (voxelise), and optionally `skeletons` = `{ dir = "<dir>" }`: a directory of
//! skeleton files (`*.json`, the format of `data/skeletons/`), each naming its affordance. An
//! affordance in `affordances` takes its file from there when there is one, else the built-in
//! skeleton; one with neither is an error. The directory's content is in the key (editing a
//! file reruns featurise and what reads its shards), and so are the compiled-in skeletons it
//! places (`embedded`).
//!
//! Shard columns: `scene` (string), `ix`, `iy` (uint32), `iz` (int8, the z level), `itheta`
//! (uint16), `x_m`, `y_m`, `z_m`, `theta_rad` (float32, the grid's floor-aligned frame),
//! `dist_<joint>` (float32, metres), `coll_<joint>` (uint8, 0/1), and the normal features,
//! sparse (most cells of the cube are empty): `normal_value` (list of int8: each normal
//! component × 127, rounded, so ±0.004 precision; zeros left out) and `normal_index` (list of
//! uint16, the same length: each value's position in the cube's value order, ascending). The
//! cube's value names and count are in the `affmap.features` metadata (`normal_names`,
//! `normal_values_per_pose`), with the skeleton placed (`skeleton`: its file's BLAKE3 and JSON,
//! what the map, evaluate, report and bundle stages draw and check); `affmap.bytes_per_pose` gives the dense layout's bytes per pose,
//! the encoded bytes and the normal values stored per pose. No labels: they are joined later,
//! so relabelling never re-featurises.
//!
//! The voxel-centre normals are read through per-heading tables of the cells' voxel offsets
//! ([`CubeTables`]); each parallel task computes a block of 256 poses into columns.
//!
//! Cache key: its params (affordances, headings, levels, stride, lookup, normal cube, chunking),
//! the grid's content (and the cell points' with `normal_cube.source = "cell_points"`), the
//! `skeletons` directory's content when wired, and the BLAKE3 of each compiled-in skeleton it
//! places (`embedded`) (the engine adds the cache format, the kind, its `VERSION` and the scene id;
//! timings, warnings and `[resources]` never enter it).

use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, Float32Array, Int8Array, ListArray, RecordBatch, StringArray, UInt8Array,
    UInt16Array, UInt32Array,
};
use arrow::buffer::{OffsetBuffer, ScalarBuffer};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, closed, positive};
use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::features::{
    CellNormals, CubeTables, Lookup, MAX_CUBE_VALUES, NormalCube, NormalSource, SparseNormals,
    joint_features,
};
use crate::core::affordance::Affordance;
use crate::core::formats::grid::Grid;
use crate::core::formats::points::{CellPoints, points_file};
use crate::core::pose::pose_cells;
use crate::core::skeleton::{JOINTS, Placed, Skeleton, read_dir};

/// `featurise` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeaturiseParams {
    /// Skeletons to place.
    pub affordances: Vec<Affordance>,
    /// Headings.
    pub theta_steps: u32,
    /// Heading step, radians.
    pub theta_step_rad: f64,
    /// Voxel steps around the torso height.
    pub z_levels: Vec<i8>,
    /// Every n-th voxel in x and y.
    pub xy_stride: u32,
    /// DT sampling.
    pub lookup: Lookup,
    /// Include the normal features.
    pub normals: bool,
    /// The normal cube.
    pub normal_cube: NormalCube,
    /// Poses per chunk.
    pub chunk_poses: u32,
    /// Skip poses whose torso is inside an occupied voxel.
    pub prune_torso_in_obstacle: bool,
    /// Memory for the chunks in flight (the one computed, the one written), MiB: chunks
    /// shrink below `chunk_poses` to stay within it.
    pub memory_budget_mb: u32,
}

impl Default for FeaturiseParams {
    fn default() -> Self {
        Self {
            affordances: Affordance::BUILTIN.to_vec(),
            theta_steps: 63,
            theta_step_rad: 0.1,
            z_levels: vec![-1, 0, 1],
            xy_stride: 1,
            lookup: Lookup::Nearest,
            normals: true,
            normal_cube: Default::default(),
            chunk_poses: 65536,
            prune_torso_in_obstacle: Default::default(),
            memory_budget_mb: 512,
        }
    }
}

/// The stage.
#[derive(Debug, Clone)]
pub struct Featurise {
    params: FeaturiseParams,
}

impl Stage for Featurise {
    const KIND: &'static str = "featurise";
    // Not the affordances (a map may score fewer), xy_stride or pruning (which poses, not
    // their features), or the chunking and memory.
    const MODEL_SETTINGS: &'static [&'static str] = &[
        "theta_steps",
        "theta_step_rad",
        "z_levels",
        "lookup",
        "normals",
        "normal_cube",
    ];
    /// 3: shards record the skeleton they place (`skeleton` in `affmap.features`).
    /// 4: and the headings' count, the xy stride and whether poses with the torso in an
    /// obstacle were pruned (`theta_steps`, `xy_stride`, `prune_torso_in_obstacle`), for the
    /// report's table of departures from the papers.
    const VERSION: u32 = 4;
    const MODE: Mode = Mode::PerScene;
    type Params = FeaturiseParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("theta_steps", 1.0, 3600.0),
        positive("theta_step_rad", std::f64::consts::TAU).note(" rad"),
        closed("z_levels[]", -100.0, 100.0).note(" (voxel steps from the torso height)"),
        closed("xy_stride", 1.0, 10_000.0).note(" (voxels)"),
        closed("chunk_poses", 1.0, 100_000_000.0),
        closed("memory_budget_mb", 16.0, 16_777_216.0).note(" MiB"),
        positive("normal_cube.size_m", 3.0).note(" m"),
        positive("normal_cube.cell_m", 3.0).note(" m (at most size_m)"),
        closed("normal_cube.components[]", 0.0, 2.0).note(" (0 = x, 1 = y, 2 = z)"),
    ];

    fn from_params(p: FeaturiseParams) -> Result<Self, ParamError> {
        if p.affordances.is_empty() {
            return Err(ParamError::invalid(
                "affordances",
                &p.affordances,
                "must name at least one affordance",
            ));
        }
        ParamError::check_range("theta_steps", p.theta_steps, 1, 3600, "")?;
        ParamError::check_positive("theta_step_rad", p.theta_step_rad, "")?;
        // Headings past a full turn are the same poses again (and multiply the work): the
        // last heading, (theta_steps - 1) × theta_step_rad, must stay below 2π.
        let last = f64::from(p.theta_steps - 1) * p.theta_step_rad;
        if last >= std::f64::consts::TAU - 1e-9 {
            return Err(ParamError::invalid(
                "theta_steps",
                (p.theta_steps, p.theta_step_rad),
                &format!(
                    "the last heading, (theta_steps - 1) × theta_step_rad = {last:.3} rad, goes \
                     round the circle {:.1} times and repeats poses; it must stay below 2π \
                     (the paper: 63 × 0.1 rad)",
                    last / std::f64::consts::TAU
                ),
            ));
        }
        if p.z_levels.is_empty() {
            return Err(ParamError::invalid(
                "z_levels",
                &p.z_levels,
                "must list at least one level",
            ));
        }
        ParamError::check_at_least("memory_budget_mb", p.memory_budget_mb, 16, "")?;
        ParamError::check_at_least("xy_stride", p.xy_stride, 1, "")?;
        ParamError::check_at_least("chunk_poses", p.chunk_poses, 1, "")?;
        let c = &p.normal_cube;
        if !(c.size_m > 0.0 && c.cell_m > 0.0 && c.cell_m <= c.size_m && c.size_m <= 3.0)
            || c.components.iter().any(|k| *k > 2)
        {
            return Err(ParamError::invalid(
                "normal_cube",
                c,
                "needs 0 < cell_m <= size_m <= 3 and components from 0, 1, 2",
            ));
        }
        if p.normals && c.len() > MAX_CUBE_VALUES {
            return Err(ParamError::invalid(
                "normal_cube",
                c,
                &format!(
                    "gives {} values per pose ({}³ cells × {} components); the shards address \
                     at most {MAX_CUBE_VALUES}: use larger cells or fewer components",
                    c.len(),
                    c.cells(),
                    c.components.len()
                ),
            ));
        }
        Ok(Self { params: p })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("grid", "the voxel grid (voxelise)"),
            Slot::single(
                "skeletons",
                "a directory of skeleton files (`{ dir = \"…\" }`): one per affordance that is \
                 not built in, or to replace a built-in one",
            )
            .optional(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene(
            "features",
            "<affordance>/part-NNNNN.parquet shards",
        )];
        O
    }
    /// The compiled-in skeletons it places.
    fn embedded(&self) -> Option<serde_json::Value> {
        Some(crate::core::skeleton::key_data(&self.params.affordances))
    }
    fn describe(&self) -> String {
        format!(
            "{} skeletons × {} headings × {} levels",
            self.params.affordances.len(),
            self.params.theta_steps,
            self.params.z_levels.len()
        )
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let gdir = ctx.input("grid")?.path()?.to_path_buf();
        let gpath = crate::core::formats::grid::grid_file(&gdir);
        let grid = Grid::read(&gpath)?;
        let points = self.cell_points(&gdir, &grid)?;
        let scene = ctx.scene_id()?.to_owned();
        let out = ctx.output_dir("features")?;
        let progress = ctx.progress().clone();
        let mut summary = RunSummary::default();
        let poses_per_skeleton = pose_cells(&grid, self.params.xy_stride)
            .map_err(|e| StageError::invalid_input(&gpath, e))?
            .len() as u64
            * self.params.z_levels.len() as u64
            * u64::from(self.params.theta_steps);
        progress.set_length(
            poses_per_skeleton * self.params.affordances.len() as u64,
            "poses",
        );
        let skeletons = self.skeletons(ctx)?;
        for (a, s) in self.params.affordances.iter().zip(&skeletons) {
            let dir = out.join(a.name());
            std::fs::create_dir_all(&dir)
                .map_err(|e| StageError::io("create directory", &dir, e))?;
            let r = featurise_skeleton_with(
                &grid,
                points.as_ref(),
                s,
                &scene,
                &self.params,
                &dir,
                &|n| progress.inc(n),
            )?;
            summary = summary
                .with_metric(&format!("{}_poses", a.name()), r.poses)
                .with_metric(&format!("{}_pruned", a.name()), r.pruned)
                .with_metric(&format!("{}_bytes", a.name()), r.bytes)
                .with_metric(
                    &format!("{}_bytes_per_pose", a.name()),
                    r.bytes as f64 / r.poses.max(1) as f64,
                );
            for (f, n) in r.shards {
                summary = summary.with_rows(&format!("features/{}/{f}", a.name()), n);
            }
        }
        Ok(summary)
    }
}

impl Featurise {
    /// The skeleton of each of its affordances, in order: the `skeletons` input's file for it
    /// when there is one, else the built-in one.
    fn skeletons(&self, ctx: &StageCtx<'_>) -> Result<Vec<Placed>, StageError> {
        let given = match ctx.input_opt("skeletons") {
            Some(i) => {
                let dir = i.path()?;
                read_dir(dir).map_err(|e| StageError::invalid_input(dir, e))?
            }
            None => std::collections::BTreeMap::new(),
        };
        self.params
            .affordances
            .iter()
            .map(|a| match given.get(a) {
                Some((_, p)) => Ok(p.clone()),
                None => Placed::builtin(*a).ok_or_else(|| {
                    StageError::Failed(format!(
                        "affordance {a} has no skeleton: affmap ships skeletons for {} only; \
                         give featurise a skeleton file for it (`inputs = {{ skeletons = {{ dir = \
                         \"<dir>\" }} }}`, a JSON file per affordance as in data/skeletons/)",
                        Affordance::list(&Affordance::BUILTIN)
                    ))
                }),
            })
            .collect()
    }

    /// The grid's points when the normal cube averages cell points.
    fn cell_points(&self, gdir: &Path, grid: &Grid) -> Result<Option<CellPoints>, StageError> {
        if !self.params.normals || self.params.normal_cube.source != NormalSource::CellPoints {
            return Ok(None);
        }
        let path = points_file(gdir);
        if !path.exists() {
            return Err(StageError::invalid_input(
                &path,
                "normal_cube.source = \"cell_points\" averages the normals of the points in \
                 each cube cell, but the voxel grid has no points.arrow: add \
                 `point_normals = {}` to the voxelise stage's params (or use source = \
                 \"voxel_centre\")",
            ));
        }
        let pts = CellPoints::read(&path)?;
        let (gm, pm) = (&grid.meta, &pts.meta);
        if gm.dims != pm.dims || gm.origin_m != pm.origin_m || gm.voxel_size_m != pm.voxel_size_m {
            return Err(StageError::invalid_input(
                &path,
                format!(
                    "the points are indexed for a grid of dims {:?}, origin {:?}, voxel {} m, \
                     but grid.arrow has dims {:?}, origin {:?}, voxel {} m; rerun voxelise",
                    pm.dims, pm.origin_m, pm.voxel_size_m, gm.dims, gm.origin_m, gm.voxel_size_m
                ),
            ));
        }
        Ok(Some(pts))
    }
}

/// What one skeleton's sweep wrote.
#[derive(Debug, Default)]
pub struct SweepReport {
    /// Poses written.
    pub poses: u64,
    /// Poses skipped by pruning.
    pub pruned: u64,
    /// Bytes of Parquet written.
    pub bytes: u64,
    /// Shard file → rows.
    pub shards: Vec<(String, u64)>,
}

/// Poses per parallel task.
const BLOCK: usize = 256;

/// A block of computed poses, column by column.
#[derive(Debug, Default)]
struct Block {
    /// (ix, iy) of each pose.
    cell: Vec<[u32; 2]>,
    /// z level.
    level: Vec<i8>,
    /// Heading index.
    heading: Vec<u16>,
    /// Metric pose.
    pose: Vec<[f32; 4]>,
    /// 15 distances then 15 collisions per pose.
    joint: Vec<f32>,
    /// Normal values stored per pose.
    len: Vec<u32>,
    /// The poses' normal values, one after the other.
    normals: SparseNormals,
}

/// What every block of one skeleton's sweep shares.
struct SweepCtx<'a> {
    grid: &'a Grid,
    s: &'a Skeleton,
    p: &'a FeaturiseParams,
    cells: &'a [(u32, u32)],
    /// The voxel-centre sampler (when the normals come from voxel centres).
    tables: Option<CubeTables>,
    /// The grid's points (when the normals are the mean of the points in each cell).
    points: Option<&'a CellPoints>,
}

impl SweepCtx<'_> {
    /// Poses `range` of the sweep's fixed order (column, then level, then heading).
    fn block(&self, sampler: Option<&mut CellNormals<'_>>, range: std::ops::Range<usize>) -> Block {
        let (grid, s, p) = (self.grid, self.s, self.p);
        let (v, o) = (grid.meta.voxel_size_m, grid.meta.origin_m);
        let steps = p.theta_steps as usize;
        let per_cell = p.z_levels.len() * steps;
        let mut b = Block::default();
        let mut sampler = sampler;
        // Cell-point normals: the z levels of one column and heading are binned together, at
        // the column's first pose of that heading (the order is column, level, heading), and
        // kept here for its other levels.
        let zs: Vec<f64> = p
            .z_levels
            .iter()
            .map(|l| s.torso_height_m + f64::from(*l) * v)
            .collect();
        let mut levels: Vec<Option<Vec<SparseNormals>>> = vec![None; steps];
        let mut levels_of = usize::MAX;
        for k in range {
            let (ci, rest) = (k / per_cell, k % per_cell);
            let (li, ti) = (rest / steps, rest % steps);
            let (ix, iy) = self.cells[ci];
            let lvl = p.z_levels[li];
            let x = o[0] + (f64::from(ix) + 0.5) * v;
            let y = o[1] + (f64::from(iy) + 0.5) * v;
            let z = s.torso_height_m + f64::from(lvl) * v;
            let th = ti as f64 * p.theta_step_rad;
            if p.prune_torso_in_obstacle
                && grid
                    .voxel_of([x, y, z])
                    .is_some_and(|vx| grid.occupied[grid.index(vx[0], vx[1], vx[2])])
            {
                continue;
            }
            let pose = [x, y, z, th];
            joint_features(grid, s, pose, p.lookup, &mut b.joint);
            let before = b.normals.len();
            if let Some(t) = &self.tables {
                t.voxel_centre(grid, [ix, iy], li, ti, &mut b.normals);
            } else if let Some(c) = sampler.as_deref_mut() {
                if levels_of != ci {
                    levels.iter_mut().for_each(|l| *l = None);
                    levels_of = ci;
                }
                let at = levels[ti].get_or_insert_with(|| {
                    let mut outs = vec![SparseNormals::default(); zs.len()];
                    c.sparse_heights(s, pose, &zs, &p.normal_cube, &mut outs);
                    outs
                });
                b.normals.append(&at[li]);
            }
            b.len.push((b.normals.len() - before) as u32);
            b.cell.push([ix, iy]);
            b.level.push(lvl);
            b.heading.push(ti as u16);
            b.pose.push([x as f32, y as f32, z as f32, th as f32]);
        }
        b
    }
}

/// The Parquet path of a list column's values.
fn list_item(column: &str) -> parquet::schema::types::ColumnPath {
    parquet::schema::types::ColumnPath::new(vec![column.into(), "list".into(), "item".into()])
}

fn pq(path: &Path, e: impl std::fmt::Display) -> StageError {
    StageError::Failed(format!("cannot write {}: {e}", path.display()))
}

/// Sweep every pose of `grid` with skeleton `s`, writing shards into `dir` (normal features
/// sampled at the voxels of the cube cells' centres).
///
/// # Errors
/// On write failure, or when `p.normal_cube.source` needs points.
pub fn featurise_skeleton(
    grid: &Grid,
    s: &Placed,
    scene: &str,
    p: &FeaturiseParams,
    dir: &Path,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<SweepReport, StageError> {
    featurise_skeleton_with(grid, None, s, scene, p, dir, tick)
}

/// [`featurise_skeleton`] with the grid's points, which `normal_cube.source = "cell_points"`
/// needs.
///
/// # Errors
/// On write failure, or when the source needs points and `points` is `None`.
pub fn featurise_skeleton_with(
    grid: &Grid,
    points: Option<&CellPoints>,
    placed: &Placed,
    scene: &str,
    p: &FeaturiseParams,
    dir: &Path,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<SweepReport, StageError> {
    let s: &Skeleton = placed;
    let points = match (p.normals, p.normal_cube.source, points) {
        (true, NormalSource::CellPoints, None) => {
            return Err(StageError::Failed(
                "normal_cube.source = \"cell_points\" needs the grid's points (voxelise with \
                 point_normals)"
                    .into(),
            ));
        }
        (true, NormalSource::CellPoints, Some(pts)) => Some(pts),
        _ => None,
    };
    let cells = pose_cells(grid, p.xy_stride).map_err(StageError::Failed)?;
    let v = grid.meta.voxel_size_m;
    let cube = &p.normal_cube;
    let nvals = if p.normals { cube.len() } else { 0 };
    // Every pose as (cell index, level index, heading index), in a fixed order.
    let per_cell = p.z_levels.len() * p.theta_steps as usize;
    let total = cells.len() * per_cell;
    // About 16 bytes per value in flight: the f32 features, the Arrow builder and the Parquet
    // writer's buffers (levels included) for the chunk.
    let per_pose = 16 * (30 + nvals) + 64;
    let budget = (p.memory_budget_mb as usize) << 20;
    let chunk = (p.chunk_poses as usize).min((budget / per_pose).max(256));
    let path = dir.join("part-00000.parquet");
    let names = super::features::feature_names(cube);
    let meta = serde_json::json!({
        "scene": scene, "affordance": s.affordance.name(), "torso_height_m": s.torso_height_m,
        "joints": JOINTS, "lookup": p.lookup, "normal_cube": if p.normals { serde_json::to_value(cube).unwrap_or_default() } else { serde_json::Value::Null },
        "normal_encoding": "sparse: normal_index lists the positions (in normal_names order) of the values that are not zero, normal_value their int8 values, round(component * 127)",
        "normal_values_per_pose": nvals, "normal_names": &names[30..],
        "frame": "grid floor-aligned frame (see the voxel grid's aligned_from_map)",
        "theta_step_rad": p.theta_step_rad, "z_levels": p.z_levels,
        "theta_steps": p.theta_steps, "xy_stride": p.xy_stride,
        "prune_torso_in_obstacle": p.prune_torso_in_obstacle,
        "skeleton": placed.to_meta(),
    });
    let (schema, index_item, value_item) = shard_schema(p.normals);
    let props = shard_properties(chunk, &meta);
    let file = std::fs::File::create(&path).map_err(|e| StageError::io("create", &path, e))?;
    let mut w =
        ArrowWriter::try_new(file, schema.clone(), Some(props)).map_err(|e| pq(&path, e))?;
    let mut report = SweepReport::default();
    let ctx = SweepCtx {
        grid,
        s,
        p,
        cells: &cells,
        tables: (p.normals && points.is_none()).then(|| {
            let thetas: Vec<f64> = (0..p.theta_steps)
                .map(|t| f64::from(t) * p.theta_step_rad)
                .collect();
            let zs: Vec<f64> = p
                .z_levels
                .iter()
                .map(|l| s.torso_height_m + f64::from(*l) * v)
                .collect();
            CubeTables::new(grid, s, cube, &thetas, &zs)
        }),
        points,
    };
    // Poses per task: whole voxel columns for the cell-point normals, whose levels share
    // their binning (a column cut between tasks would be binned in both).
    let per_cell = p.z_levels.len() * p.theta_steps as usize;
    let block = if ctx.points.is_some() {
        per_cell * (BLOCK / per_cell).max(1)
    } else {
        BLOCK
    };
    // Chunks are computed and written side by side: a writer thread turns each computed
    // chunk into columns and encodes it (one row group) while the threads compute the next,
    // so at most two chunks are in flight — the one being computed, whose blocks hold its
    // values in the compact form the shard stores (≈ 3 B per stored normal value), and the one
    // being written (its columns and the writer's buffers) — inside the 16 B per value the
    // chunk is sized by. The row groups and their bytes are those of writing each chunk in
    // turn.
    let (nonzero, mut w) = std::thread::scope(|scope| -> Result<_, StageError> {
        let (send, recv) = std::sync::mpsc::sync_channel::<(Vec<Block>, usize)>(0);
        let (schema, path) = (&schema, &path);
        let (index_item, value_item) = (&index_item, &value_item);
        let writer = scope.spawn(move || -> Result<_, StageError> {
            let mut nonzero = 0u64;
            for (blocks, n) in recv {
                let (cols, stored) =
                    chunk_columns(&blocks, n, scene, p.normals, (index_item, value_item));
                nonzero += stored;
                drop(blocks);
                let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| pq(path, e))?;
                w.write(&batch).map_err(|e| pq(path, e))?;
                // Flush each chunk as its own row group so memory stays at the chunks in flight.
                w.flush().map_err(|e| pq(path, e))?;
            }
            Ok((nonzero, w))
        });
        let mut start = 0;
        while start < total {
            let end = (start + chunk).min(total);
            // Compute the chunk's poses in parallel, a block of poses per task; order is
            // kept. Task boundaries at multiples of `block` (whole columns), whatever the
            // chunk's start.
            let starts: Vec<usize> = std::iter::once(start)
                .chain(
                    (start / block + 1..)
                        .map(|i| i * block)
                        .take_while(|&b| b < end),
                )
                .collect();
            let blocks: Vec<Block> = starts
                .into_par_iter()
                .map_init(
                    || ctx.points.map(CellNormals::new),
                    |sampler, b0| {
                        let b1 = ((b0 / block + 1) * block).min(end);
                        ctx.block(sampler.as_mut(), b0..b1)
                    },
                )
                .collect();
            tick((end - start) as u64);
            let n: usize = blocks.iter().map(|b| b.cell.len()).sum();
            report.pruned += ((end - start) - n) as u64;
            start = end;
            if n == 0 {
                continue;
            }
            report.poses += n as u64;
            // A closed channel means the writer stopped on an error: it is reported below.
            if send.send((blocks, n)).is_err() {
                break;
            }
        }
        drop(send);
        writer
            .join()
            .map_err(|_| StageError::Failed(format!("writing {} panicked", path.display())))?
    })?;
    // Bytes per pose: the raw layout, and as encoded and compressed in this shard's row groups.
    let raw = 2 * 4 + 1 + 2 + 4 * 4 + 15 * 4 + 15 + nvals;
    let poses = report.poses.max(1) as f64;
    let encoded = w.bytes_written() as f64 / poses;
    w.append_key_value_metadata(KeyValue::new(
        "affmap.bytes_per_pose".into(),
        serde_json::json!({
            "raw": raw, "encoded": encoded, "poses": report.poses, "pruned": report.pruned,
            "normal_values_stored": nonzero as f64 / poses,
        })
        .to_string(),
    ));
    w.close().map_err(|e| pq(&path, e))?;
    report.bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    report
        .shards
        .push(("part-00000.parquet".into(), report.poses));
    Ok(report)
}

/// A shard's schema (the pose and joint columns; the sparse normal columns when `normals`)
/// and the item fields of its two list columns.
fn shard_schema(normals: bool) -> (Arc<Schema>, Arc<Field>, Arc<Field>) {
    let mut fields = vec![Field::new("scene", DataType::Utf8, false)];
    fields.extend(crate::core::formats::features::pose_fields());
    for j in JOINTS {
        fields.push(Field::new(format!("dist_{j}"), DataType::Float32, false));
    }
    for j in JOINTS {
        fields.push(Field::new(format!("coll_{j}"), DataType::UInt8, false));
    }
    let index_item = Arc::new(Field::new("item", DataType::UInt16, false));
    let value_item = Arc::new(Field::new("item", DataType::Int8, false));
    if normals {
        fields.push(Field::new(
            "normal_index",
            DataType::List(index_item.clone()),
            false,
        ));
        fields.push(Field::new(
            "normal_value",
            DataType::List(value_item.clone()),
            false,
        ));
    }
    (Arc::new(Schema::new(fields)), index_item, value_item)
}

/// A shard's writer settings: row groups of `chunk` poses, the features' metadata `meta`.
fn shard_properties(chunk: usize, meta: &serde_json::Value) -> WriterProperties {
    let zstd3 = Compression::ZSTD(ZstdLevel::try_new(3).unwrap_or_default());
    WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).unwrap_or_default()))
        .set_max_row_group_row_count(Some(chunk))
        // The sparse positions ascend within a row: delta-encoded (no dictionary). The two
        // normal columns are most of a shard's bytes: zstd level 3 there (pyarrow on a paper
        // room: a fifth smaller than level 1 for a tenth more write time).
        .set_column_dictionary_enabled(list_item("normal_index"), false)
        .set_column_encoding(list_item("normal_index"), Encoding::DELTA_BINARY_PACKED)
        .set_column_compression(list_item("normal_index"), zstd3)
        .set_column_compression(list_item("normal_value"), zstd3)
        .set_key_value_metadata(Some(vec![KeyValue::new(
            "affmap.features".into(),
            meta.to_string(),
        )]))
        .build()
}

/// One chunk's columns in the shard's order, from its blocks of computed poses, and the
/// number of normal values stored.
fn chunk_columns(
    blocks: &[Block],
    n: usize,
    scene: &str,
    normals: bool,
    (index_item, value_item): (&Arc<Field>, &Arc<Field>),
) -> (Vec<ArrayRef>, u64) {
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![scene; n])),
        Arc::new(UInt32Array::from_iter_values(
            blocks.iter().flat_map(|b| b.cell.iter().map(|c| c[0])),
        )),
        Arc::new(UInt32Array::from_iter_values(
            blocks.iter().flat_map(|b| b.cell.iter().map(|c| c[1])),
        )),
        Arc::new(Int8Array::from_iter_values(
            blocks.iter().flat_map(|b| b.level.iter().copied()),
        )),
        Arc::new(UInt16Array::from_iter_values(
            blocks.iter().flat_map(|b| b.heading.iter().copied()),
        )),
    ];
    for c in 0..4 {
        cols.push(Arc::new(Float32Array::from_iter_values(
            blocks.iter().flat_map(|b| b.pose.iter().map(move |q| q[c])),
        )));
    }
    for j in 0..15 {
        cols.push(Arc::new(Float32Array::from_iter_values(
            blocks
                .iter()
                .flat_map(|b| b.joint.chunks_exact(30).map(move |r| r[j])),
        )));
    }
    for j in 0..15 {
        cols.push(Arc::new(UInt8Array::from_iter_values(
            blocks
                .iter()
                .flat_map(|b| b.joint.chunks_exact(30).map(move |r| r[15 + j] as u8)),
        )));
    }
    let mut nonzero = 0u64;
    if normals {
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0i32);
        let (mut index, mut value) = (Vec::new(), Vec::new());
        for b in blocks {
            for &l in &b.len {
                let last = offsets[offsets.len() - 1];
                offsets.push(last + l as i32);
            }
            index.extend_from_slice(&b.normals.index);
            value.extend_from_slice(&b.normals.value);
        }
        nonzero += index.len() as u64;
        let offsets = OffsetBuffer::new(ScalarBuffer::from(offsets));
        cols.push(Arc::new(ListArray::new(
            index_item.clone(),
            offsets.clone(),
            Arc::new(UInt16Array::from(index)),
            None,
        )));
        cols.push(Arc::new(ListArray::new(
            value_item.clone(),
            offsets,
            Arc::new(Int8Array::from(value)),
            None,
        )));
    }
    (cols, nonzero)
}
