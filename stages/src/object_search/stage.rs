//! The `object_search` stage kind (see the module docs of [`super`]).

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, bounded, closed, positive};
use pipeline::{Bound, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::plan::{
    FreeMap, RobotRelation, Tour, Viewpoint, select_viewpoints, sweep, tour, viewpoint_likelihood,
};
use crate::core::affordance::Affordance;
use crate::core::formats::grid::Grid;
use crate::core::formats::map::MapModel;
use crate::core::formats::rooms::{ROOMS_FILE, Room, read_rooms};
use crate::core::raycast::Caster;
use crate::core::rng::Rng;
use crate::core::svg::{Plan as PlanFig, plan as plan_svg};
use crate::core::table::write_parquet;

/// How scores become P(A_k | X_k, λ).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Likelihood {
    /// exp(score − max): the score is a log-likelihood (the Gaussian model).
    Exp,
    /// The model's Platt calibration (fitted on its validation scores): σ(a·score + b).
    Calibrated,
    /// A logistic of (score − threshold) / temperature.
    Sigmoid,
}

/// The camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchCamera {
    /// Height above the floor, metres.
    pub height_m: f64,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Vertical field of view, degrees.
    pub vfov_deg: f64,
    /// Range, metres.
    pub range_m: f64,
}

impl Default for SearchCamera {
    fn default() -> Self {
        Self {
            height_m: 1.2,
            hfov_deg: 58.0,
            vfov_deg: 45.0,
            range_m: 3.5,
        }
    }
}

/// The simulated detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Detector {
    /// P(a visible monitor is found).
    pub hit_rate: f64,
    /// P(a snap without a monitor reports one).
    pub false_alarm_rate: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for Detector {
    fn default() -> Self {
        Self {
            hit_rate: 0.9,
            false_alarm_rate: 0.05,
            seed: 1,
        }
    }
}

/// `object_search` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchParams {
    /// The affordance whose map guides the search.
    pub affordance: Affordance,
    /// Score → likelihood.
    pub likelihood: Likelihood,
    /// Temperature of the sigmoid.
    pub temperature: f64,
    /// Share of the most likely poses that contribute.
    pub top_fraction: f64,
    /// Of those, only poses at least this likely contribute.
    pub min_likelihood: f64,
    /// The robot–human relationship (skeleton frame).
    pub robot: RobotRelation,
    /// Example viewing poses (x, y, θ in the skeleton frame) to fit `robot` from instead.
    pub robot_examples: Option<Vec<[f64; 3]>>,
    /// Robot footprint radius, metres.
    pub robot_radius_m: f64,
    /// Headings per cell.
    pub headings: u32,
    /// Snaps (viewpoints) at most.
    pub budget: u32,
    /// NMS radius between viewpoints, metres.
    pub nms_radius_m: f64,
    /// Start (x, y) in the grid frame; default the free cell nearest the room centre.
    pub start_m: Option<[f64; 2]>,
    /// The camera.
    pub camera: SearchCamera,
    /// The detector.
    pub detector: Detector,
    /// Row spacing of the lawn-mower baseline, metres.
    pub sweep_spacing_m: f64,
}

impl Default for SearchParams {
    fn default() -> Self {
        Self {
            affordance: Affordance::SITTING_WORKING,
            likelihood: Likelihood::Calibrated,
            temperature: 0.5,
            top_fraction: 0.02,
            min_likelihood: Default::default(),
            robot: Default::default(),
            robot_examples: Default::default(),
            robot_radius_m: 0.3,
            headings: 16,
            budget: 6,
            nms_radius_m: 0.8,
            start_m: Default::default(),
            camera: Default::default(),
            detector: Default::default(),
            sweep_spacing_m: 1.2,
        }
    }
}

/// Table I for one plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct TableI {
    /// Monitors in the room.
    pub monitors_in_room: u32,
    /// Snaps taken.
    pub snaps: u32,
    /// Snaps containing at least one monitor.
    pub snaps_with_monitor: u32,
    /// Distinct monitors visible in some snap.
    pub monitors_seen: u32,
    /// Distinct monitors the detector found.
    pub monitors_found: u32,
    /// Detector precision over snaps (reported snaps that hold a monitor / reported snaps);
    /// `None` when nothing was reported.
    pub precision: Option<f64>,
    /// Monitors found / monitors in the room.
    pub recall: f64,
    /// Tour length, metres.
    pub path_m: f64,
}

/// One planned search.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlanResult {
    /// Viewpoints in visiting order.
    pub viewpoints: Vec<Viewpoint>,
    /// Leg lengths, metres.
    pub legs_m: Vec<f64>,
    /// Viewpoints that could not be reached.
    pub unreachable: usize,
    /// Per visited viewpoint: the monitors visible.
    pub visible: Vec<Vec<String>>,
    /// Table I (when the room's layout is known).
    pub table: Option<TableI>,
}

/// The stage.
#[derive(Debug, Clone)]
pub struct ObjectSearch {
    p: SearchParams,
    rel: RobotRelation,
}

fn read_scores(path: &std::path::Path) -> Result<Vec<([f64; 3], f64)>, StageError> {
    Ok(crate::core::formats::map::read_map_poses(path)?
        .into_iter()
        .map(|(p, s)| ([p[0], p[1], p[3]], s))
        .collect())
}

/// Free space from the grid: obstacles are columns with an occupied voxel between 5 cm and
/// 1.8 m; a cell is free when the nearest obstacle is farther than `radius` and it lies in the
/// room's recorded extent.
pub fn free_map(grid: &Grid, radius: f64) -> Result<FreeMap, String> {
    let [nx, ny, nz] = grid.meta.dims;
    let v = grid.meta.voxel_size_m;
    let mut obst = vec![false; nx * ny];
    for ix in 0..nx {
        for iy in 0..ny {
            obst[ix * ny + iy] = (0..nz).any(|iz| {
                let z = grid.meta.origin_m[2] + (iz as f64 + 0.5) * v;
                z > 0.05 && z < 1.8 && grid.occupied[grid.index(ix, iy, iz)]
            });
        }
    }
    let d = crate::core::edt::edt(&obst, [nx, ny, 1], [v, v, v]);
    let cells: std::collections::BTreeSet<(u32, u32)> = crate::core::pose::pose_cells(grid, 1)?
        .into_iter()
        .collect();
    let free = (0..nx * ny)
        .map(|k| d[k] > radius && cells.contains(&((k / ny) as u32, (k % ny) as u32)))
        .collect();
    Ok(FreeMap {
        dims: [nx, ny],
        cell_m: v,
        origin: [grid.meta.origin_m[0], grid.meta.origin_m[1]],
        free,
    })
}

impl ObjectSearch {
    /// The simulated detector's draws for one room and plan: a stream of the detector's seed
    /// named by both, so rooms and plans draw independently (one shared stream made every
    /// room's snaps draw the same numbers).
    fn detector_rng(&self, scene: &str, plan: &str) -> Rng {
        let h = blake3::hash(format!("{scene}\0{plan}").as_bytes());
        let mut k = [0u8; 8];
        k.copy_from_slice(&h.as_bytes()[..8]);
        Rng::stream(self.p.detector.seed, u64::from_le_bytes(k))
    }

    #[allow(clippy::too_many_arguments)]
    fn simulate(
        &self,
        vps: &[Viewpoint],
        t: &Tour,
        room: Option<&Room>,
        map_from_grid: &Matrix4<f64>,
        floor_z: f64,
        mut rng: Rng,
    ) -> (Vec<Vec<String>>, Option<TableI>) {
        let Some(room) = room else {
            return (vec![], None);
        };
        let monitors: Vec<&crate::core::formats::rooms::Object> = room
            .objects
            .iter()
            .filter(|o| o.class == "monitor")
            .collect();
        let caster = Caster::new(room);
        let cam = &self.p.camera;
        let mut visible = Vec::new();
        for &i in &t.order {
            let v = &vps[i];
            let o = map_from_grid * Vector4::new(v.xy[0], v.xy[1], floor_z + cam.height_m, 1.0);
            let (fx, fy) = crate::core::geom::facing(v.theta);
            let f = map_from_grid * Vector4::new(fx, fy, 0.0, 0.0);
            let o = [o[0], o[1], o[2]];
            let fh = f[0].hypot(f[1]).max(1e-12);
            let (fx, fy) = (f[0] / fh, f[1] / fh);
            let mut seen = Vec::new();
            for m in &monitors {
                let d = [m.center[0] - o[0], m.center[1] - o[1], m.center[2] - o[2]];
                let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                if dist > cam.range_m || dist < 1e-6 {
                    continue;
                }
                let horiz = d[0].hypot(d[1]).max(1e-12);
                let cosang = (d[0] * fx + d[1] * fy) / horiz;
                let yaw_off = cosang.clamp(-1.0, 1.0).acos();
                let pitch = d[2].atan2(horiz);
                if yaw_off > cam.hfov_deg.to_radians() / 2.0
                    || pitch.abs() > cam.vfov_deg.to_radians() / 2.0
                {
                    continue;
                }
                let dir = [d[0] / dist, d[1] / dist, d[2] / dist];
                // Visible when the first hit is the monitor itself (within its half depth).
                let reach = m.size.iter().copied().fold(0.0, f64::max) / 2.0 + 0.02;
                let clear = caster
                    .cast(o, dir, dist)
                    .is_none_or(|h| h.0 >= dist - reach);
                if clear {
                    seen.push(m.id.clone());
                }
            }
            visible.push(seen);
        }
        let mut found = std::collections::BTreeSet::new();
        let mut seen_any = std::collections::BTreeSet::new();
        let (mut reported, mut reported_true, mut with_monitor) = (0u32, 0u32, 0u32);
        for s in &visible {
            let mut hit = false;
            for m in s {
                seen_any.insert(m.clone());
                if rng.chance(self.p.detector.hit_rate) {
                    found.insert(m.clone());
                    hit = true;
                }
            }
            if !s.is_empty() {
                with_monitor += 1;
            }
            let false_alarm = s.is_empty() && rng.chance(self.p.detector.false_alarm_rate);
            if hit || false_alarm {
                reported += 1;
                reported_true += u32::from(hit);
            }
        }
        let n = monitors.len() as u32;
        let table = TableI {
            monitors_in_room: n,
            snaps: visible.len() as u32,
            snaps_with_monitor: with_monitor,
            monitors_seen: seen_any.len() as u32,
            monitors_found: found.len() as u32,
            precision: (reported > 0).then(|| f64::from(reported_true) / f64::from(reported)),
            recall: if n == 0 {
                0.0
            } else {
                found.len() as f64 / f64::from(n)
            },
            path_m: t.length_m(),
        };
        (visible, Some(table))
    }
}

impl Stage for ObjectSearch {
    const KIND: &'static str = "object_search";
    const VERSION: u32 = 6;
    const MODE: Mode = Mode::PerScene;
    type Params = SearchParams;
    const BOUNDS: &'static [ParamBound] = &[
        positive("temperature", 1000.0),
        bounded("top_fraction", Bound::Open(0.0), Bound::Closed(1.0)),
        closed("min_likelihood", 0.0, 1.0),
        closed("robot.mean[]", -100.0, 100.0).note(" (m, m, rad in the skeleton frame)"),
        positive("robot.sigma[]", 100.0).note(" (m, m, rad)"),
        closed("robot_examples[][]", -100.0, 100.0)
            .note(" (x, y m and θ rad in the skeleton frame)"),
        positive("robot_radius_m", 10.0).note(" m"),
        closed("headings", 1.0, 3600.0).note(" (a full turn in 0.1° steps)"),
        closed("budget", 1.0, 10_000.0).note(" snaps"),
        positive("nms_radius_m", 100.0).note(" m"),
        closed("start_m[]", -100_000.0, 100_000.0).note(" m (in the grid frame)"),
        positive("camera.height_m", 10.0).note(" m"),
        bounded("camera.hfov_deg", Bound::Open(0.0), Bound::Open(180.0)).note(" degrees"),
        bounded("camera.vfov_deg", Bound::Open(0.0), Bound::Open(180.0)).note(" degrees"),
        positive("camera.range_m", 100.0).note(" m"),
        closed("detector.hit_rate", 0.0, 1.0),
        closed("detector.false_alarm_rate", 0.0, 1.0),
        bounded("detector.seed", Bound::Closed(0.0), Bound::Unbounded),
        positive("sweep_spacing_m", 100.0).note(" m"),
    ];

    fn from_params(p: SearchParams) -> Result<Self, ParamError> {
        for (k, v) in [
            ("temperature", p.temperature),
            ("robot_radius_m", p.robot_radius_m),
            ("nms_radius_m", p.nms_radius_m),
            ("sweep_spacing_m", p.sweep_spacing_m),
            ("camera.range_m", p.camera.range_m),
            ("camera.hfov_deg", p.camera.hfov_deg),
            ("camera.vfov_deg", p.camera.vfov_deg),
        ] {
            ParamError::check_positive(k, v, "")?;
        }
        for (k, v) in [
            ("min_likelihood", p.min_likelihood),
            ("detector.hit_rate", p.detector.hit_rate),
            ("detector.false_alarm_rate", p.detector.false_alarm_rate),
        ] {
            ParamError::check_within(k, v, Bound::Closed(0.0), Bound::Closed(1.0), "")?;
        }
        ParamError::check_within(
            "top_fraction",
            p.top_fraction,
            Bound::Open(0.0),
            Bound::Closed(1.0),
            "",
        )?;
        if p.robot.sigma.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(ParamError::invalid(
                "robot.sigma",
                p.robot.sigma,
                "must be three numbers > 0",
            ));
        }
        // The viewpoint likelihood holds cells × headings values; 0.1° is finer than any
        // robot turns.
        ParamError::check_range(
            "headings",
            p.headings,
            1,
            3600,
            " (a full turn in 0.1° steps)",
        )?;
        ParamError::check_range("budget", p.budget, 1, 10_000, " snaps")?;
        let rel = match &p.robot_examples {
            Some(ex) => RobotRelation::fit(ex)
                .map_err(|e| ParamError::invalid("robot_examples", ex.len(), &e))?,
            None => p.robot.clone(),
        };
        Ok(Self { p, rel })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("map", "the room's affordance map (affordance_map)"),
            Slot::per_scene("grid", "the voxel grid (voxelise)"),
            Slot::single(
                "rooms",
                "rooms.json with the monitors' poses (synth_scenes), for the simulated evaluation",
            )
            .optional(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene(
            "search",
            "search.json, viewpoints.parquet, likelihood/plan/baseline SVGs",
        )];
        O
    }
    fn describe(&self) -> String {
        format!(
            "object search on the {} map, {} snaps",
            self.p.affordance.name(),
            self.p.budget
        )
    }

    #[allow(clippy::too_many_lines)]
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let p = &self.p;
        let scene = ctx.scene_id()?.to_owned();
        let mdir = ctx.input("map")?.path()?.join(p.affordance.name());
        let gdir = ctx.input("grid")?.path()?.to_path_buf();
        let grid = Grid::read(&crate::core::formats::grid::grid_file(&gdir))?;
        let meta = MapModel::read(&mdir)?;
        let threshold = meta.threshold;
        let calib = match (meta.calibration, p.likelihood) {
            (Some(ab), _) => ab,
            (None, Likelihood::Calibrated) => {
                return Err(StageError::invalid_input(
                    MapModel::file(&mdir),
                    "the model has no calibration (trained before calibration existed): retrain, \
                     or set likelihood = \"sigmoid\" or \"exp\"",
                ));
            }
            (None, _) => [1.0, 0.0],
        };
        let room = room_truth(ctx, &scene)?;
        // 1. Likelihoods of the top poses.
        let scores = read_scores(&mdir.join("scores.parquet"))?;
        if scores.is_empty() {
            return Err(StageError::invalid_input(
                &mdir,
                "the affordance map has no poses",
            ));
        }
        let lik = self.likelihoods(&scores, threshold, calib);
        let keep = lik.len();
        if keep == 0 {
            ctx.warn(format!(
                "no pose reaches min_likelihood = {}: no viewpoint",
                p.min_likelihood
            ));
        }
        // 2–3. Free space and the viewpoint likelihood. Only free space the robot can reach
        // counts: the largest connected free region; the start is its cell nearest to
        // `start_m` (or the room centre).
        let mut fm = free_map(&grid, p.robot_radius_m).map_err(StageError::Failed)?;
        let centre = [
            fm.origin[0] + fm.dims[0] as f64 * fm.cell_m / 2.0,
            fm.origin[1] + fm.dims[1] as f64 * fm.cell_m / 2.0,
        ];
        let start = fm
            .keep_largest_region(p.start_m.unwrap_or(centre))
            .ok_or_else(|| {
                StageError::invalid_input(&gdir, "the room has no free cell for the robot")
            })?;
        let vl = viewpoint_likelihood(&fm, &lik, &self.rel, p.headings as usize);
        // 4. Viewpoints and the tour.
        let vps = select_viewpoints(&fm, &vl, p.nms_radius_m, p.budget as usize);
        let t = tour(&fm, start, &vps, false);
        let base_vps = sweep(&fm, p.sweep_spacing_m, vps.len().max(1));
        let bt = tour(&fm, start, &base_vps, true);
        if !t.unreachable.is_empty() {
            ctx.warn(format!(
                "{} viewpoint(s) cannot be reached from the start",
                t.unreachable.len()
            ));
        }
        // 5. Simulation.
        let map_from_grid = grid.aligned_from_map().try_inverse().ok_or_else(|| {
            StageError::invalid_input(&gdir, "the grid's aligned_from_map is singular")
        })?;
        let (vis, table) = self.simulate(
            &vps,
            &t,
            room.as_ref(),
            &map_from_grid,
            0.0,
            self.detector_rng(&scene, "affordance"),
        );
        let (bvis, btable) = self.simulate(
            &base_vps,
            &bt,
            room.as_ref(),
            &map_from_grid,
            0.0,
            self.detector_rng(&scene, "lawnmower"),
        );
        let result = |v: &[Viewpoint],
                      t: &Tour,
                      visible: Vec<Vec<String>>,
                      table: Option<TableI>| PlanResult {
            viewpoints: t.order.iter().map(|&i| v[i]).collect(),
            legs_m: t.legs_m.clone(),
            unreachable: t.unreachable.len(),
            visible,
            table,
        };
        let ours = result(&vps, &t, vis, table);
        let base = result(&base_vps, &bt, bvis, btable);
        let out = ctx.output_dir("search")?;
        let json = serde_json::json!({
            "scene": scene, "affordance": p.affordance, "method": meta.method,
            "model": meta.model, "fold": meta.fold, "likelihood": p.likelihood,
            "contributing_poses": keep, "robot": self.rel, "start_m": fm.centre(start),
            "affordance_search": ours, "baseline_sweep": base,
        });
        let jp = out.join("search.json");
        std::fs::write(
            &jp,
            serde_json::to_string_pretty(&json).map_err(|e| StageError::Failed(e.to_string()))?,
        )
        .map_err(|e| StageError::io("write", &jp, e))?;
        write_viewpoints(&out, &ours, &base)?;
        // Figures.
        let [nx, ny] = fm.dims;
        let occ: Vec<u8> = (0..nx * ny).map(|k| u8::from(!fm.free[k])).collect();
        // Affordance probability per cell (max over the contributing poses' headings).
        let mut aff = vec![0.0f64; nx * ny];
        for (pose, l) in &lik {
            let ix = ((pose[0] - fm.origin[0]) / fm.cell_m).floor();
            let iy = ((pose[1] - fm.origin[1]) / fm.cell_m).floor();
            if ix >= 0.0 && iy >= 0.0 && (ix as usize) < nx && (iy as usize) < ny {
                let k = ix as usize * ny + iy as usize;
                aff[k] = aff[k].max(*l);
            }
        }
        let amax = aff.iter().copied().fold(0.0, f64::max).max(1e-300);
        let vmax = vl.iter().map(|v| v.0).fold(0.0, f64::max).max(1e-300);
        let fig = |title: String, heat: Vec<Option<f64>>, pr: &PlanResult, path: &[[f64; 2]]| {
            plan_svg(&PlanFig {
                title,
                cell_m: fm.cell_m,
                origin: fm.origin,
                dims: fm.dims,
                cells: occ.clone(),
                heat,
                heat_stride: 1,
                truth: vec![],
                detections: pr
                    .viewpoints
                    .iter()
                    .map(|v| ([v.xy[0], v.xy[1], v.theta], true))
                    .collect(),
                path: path.to_vec(),
                marker_label: "viewpoint, view direction".into(),
            })
        };
        let empty = PlanResult {
            viewpoints: vec![],
            legs_m: vec![],
            unreachable: 0,
            visible: vec![],
            table: None,
        };
        let figs = [
            (
                "likelihood.svg",
                fig(
                    format!(
                        "{scene}: P({} affordance), top {keep} poses",
                        p.affordance.name()
                    ),
                    aff.iter().map(|a| (*a > 0.0).then(|| a / amax)).collect(),
                    &empty,
                    &[],
                ),
            ),
            (
                "plan.svg",
                fig(
                    format!(
                        "{scene}: viewpoints and tour ({:.1} m)",
                        ours.legs_m.iter().sum::<f64>()
                    ),
                    vl.iter().map(|v| (v.0 > 0.0).then(|| v.0 / vmax)).collect(),
                    &ours,
                    &t.path,
                ),
            ),
            (
                "baseline.svg",
                fig(
                    format!(
                        "{scene}: lawn-mower sweep ({:.1} m)",
                        base.legs_m.iter().sum::<f64>()
                    ),
                    vec![],
                    &base,
                    &bt.path,
                ),
            ),
        ];
        for (name, svg) in figs {
            let fp = out.join(name);
            std::fs::write(&fp, svg).map_err(|e| StageError::io("write", &fp, e))?;
        }
        let mut summary =
            RunSummary::default().with_metric("viewpoints", ours.viewpoints.len() as u64);
        if let (Some(a), Some(b)) = (&ours.table, &base.table) {
            summary = summary
                .with_metric("monitors_found", a.monitors_found)
                .with_metric("monitors_found_baseline", b.monitors_found)
                .with_metric("monitors_in_room", a.monitors_in_room);
        }
        Ok(summary)
    }
}

/// The generated room's ground truth for `scene` from the wired `rooms` input (its
/// `rooms.json`), with a warning when the file has no such room; `None` without the input.
fn room_truth(ctx: &mut StageCtx<'_>, scene: &str) -> Result<Option<Room>, StageError> {
    let Some(i) = ctx.input_opt("rooms") else {
        return Ok(None);
    };
    let file = i
        .files()?
        .into_iter()
        .find(|f| f.file_name().is_some_and(|n| n == ROOMS_FILE));
    let name = ctx.scene_name()?.to_owned();
    let room = match file {
        Some(f) => read_rooms(&f)?.into_iter().find(|r| r.id == name),
        None => None,
    };
    if room.is_none() {
        let of = if name == scene {
            String::new()
        } else {
            format!(" (scene {scene:?})")
        };
        ctx.warn(format!(
            "rooms.json has no room {name:?}{of}: no simulated evaluation"
        ));
    }
    Ok(room)
}

impl ObjectSearch {
    /// Step 1: each pose's affordance likelihood (by the `likelihood` param), best first, the
    /// top `top_fraction` of them that reach `min_likelihood`.
    fn likelihoods(
        &self,
        scores: &[([f64; 3], f64)],
        threshold: f64,
        calib: [f64; 2],
    ) -> Vec<([f64; 3], f64)> {
        let p = &self.p;
        let smax = scores.iter().map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
        let mut lik: Vec<([f64; 3], f64)> = scores
            .iter()
            .map(|(pose, s)| {
                let l = match p.likelihood {
                    Likelihood::Exp => (s - smax).exp(),
                    Likelihood::Sigmoid => 1.0 / (1.0 + (-(s - threshold) / p.temperature).exp()),
                    Likelihood::Calibrated => 1.0 / (1.0 + (-(calib[0] * s + calib[1])).exp()),
                };
                (*pose, l)
            })
            .collect();
        lik.sort_by(|a, b| b.1.total_cmp(&a.1));
        let keep = ((lik.len() as f64 * p.top_fraction).ceil() as usize).max(1);
        lik.truncate(keep);
        lik.retain(|l| l.1 >= p.min_likelihood);
        lik
    }
}

/// `viewpoints.parquet`: both plans' viewpoints in visiting order with their legs.
fn write_viewpoints(out: &Path, ours: &PlanResult, base: &PlanResult) -> Result<(), StageError> {
    let rows: Vec<(&str, usize, &Viewpoint, f64)> = ours
        .viewpoints
        .iter()
        .enumerate()
        .map(|(k, v)| ("affordance", k, v, ours.legs_m[k]))
        .chain(
            base.viewpoints
                .iter()
                .enumerate()
                .map(|(k, v)| ("sweep", k, v, base.legs_m[k])),
        )
        .collect();
    let schema = Arc::new(Schema::new(vec![
        Field::new("plan", DataType::Utf8, false),
        Field::new("order", DataType::UInt32, false),
        Field::new("x_m", DataType::Float64, false),
        Field::new("y_m", DataType::Float64, false),
        Field::new("theta_rad", DataType::Float64, false),
        Field::new("likelihood", DataType::Float64, false),
        Field::new("leg_m", DataType::Float64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0))),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| r.1 as u32),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.2.xy[0]),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.2.xy[1]),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.2.theta),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.2.likelihood),
        )),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.3))),
    ];
    write_parquet(&out.join("viewpoints.parquet"), schema, cols)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::formats::rooms::{Object, Part, RoomKind};

    fn room(with_wall: bool) -> Room {
        let mut parts = vec![Part {
            center: [2.0, 3.0, 1.0],
            half: [0.3, 0.02, 0.18],
            yaw: 0.0,
            colour: [0; 3],
        }];
        if with_wall {
            parts.push(Part {
                center: [2.0, 2.0, 1.0],
                half: [1.0, 0.05, 1.0],
                yaw: 0.0,
                colour: [0; 3],
            });
        }
        Room {
            id: "r".into(),
            kind: RoomKind::ALL[0],
            size: [4.0, 4.0],
            height: 2.5,
            parts,
            footprints: vec![],
            labels: vec![],
            objects: vec![Object {
                id: "monitor_0".into(),
                class: "monitor".into(),
                center: [2.0, 3.0, 1.0],
                yaw: 0.0,
                size: [0.6, 0.04, 0.36],
                on: String::new(),
            }],
        }
    }

    #[test]
    fn snaps_see_monitors_in_view_and_not_through_walls() {
        let s = ObjectSearch::from_params(serde_json::from_str("{}").unwrap()).unwrap();
        let id = Matrix4::identity();
        // The camera at (2, 1) facing +y (θ = 0), 2 m from the monitor; then facing away.
        let vps = vec![
            Viewpoint {
                cell: 0,
                xy: [2.0, 1.0],
                theta: 0.0,
                likelihood: 1.0,
            },
            Viewpoint {
                cell: 0,
                xy: [2.0, 1.0],
                theta: PI_,
                likelihood: 1.0,
            },
        ];
        let t = Tour {
            order: vec![0, 1],
            legs_m: vec![0.0, 0.0],
            path: vec![],
            unreachable: vec![],
        };
        let (vis, table) = s.simulate(
            &vps,
            &t,
            Some(&room(false)),
            &id,
            -0.2,
            s.detector_rng("r", "p"),
        );
        assert_eq!(vis, vec![vec!["monitor_0".to_owned()], vec![]]);
        let table = table.unwrap();
        assert_eq!(
            (
                table.monitors_in_room,
                table.snaps,
                table.snaps_with_monitor,
                table.monitors_seen
            ),
            (1, 2, 1, 1)
        );
        let (vis, _) = s.simulate(
            &vps,
            &t,
            Some(&room(true)),
            &id,
            -0.2,
            s.detector_rng("r", "p"),
        );
        assert_eq!(
            vis,
            vec![Vec::<String>::new(), vec![]],
            "seen through the wall"
        );
        // Out of range.
        let far = vec![Viewpoint {
            cell: 0,
            xy: [2.0, -3.0],
            theta: 0.0,
            likelihood: 1.0,
        }];
        let t1 = Tour {
            order: vec![0],
            legs_m: vec![0.0],
            path: vec![],
            unreachable: vec![],
        };
        assert_eq!(
            s.simulate(
                &far,
                &t1,
                Some(&room(false)),
                &id,
                -0.2,
                s.detector_rng("r", "p")
            )
            .0,
            vec![Vec::<String>::new()]
        );
    }

    #[test]
    fn the_detector_draws_differently_per_room_and_plan() {
        let s = ObjectSearch::from_params(serde_json::from_str("{}").unwrap()).unwrap();
        let id = Matrix4::identity();
        // 104 snaps that see no monitor (facing away from it): only false alarms.
        let vps: Vec<Viewpoint> = (0..104)
            .map(|_| Viewpoint {
                cell: 0,
                xy: [2.0, 1.0],
                theta: PI_,
                likelihood: 1.0,
            })
            .collect();
        let t = Tour {
            order: (0..104).collect(),
            legs_m: vec![0.0; 104],
            path: vec![],
            unreachable: vec![],
        };
        let alarms = |scene: &str, plan: &str| {
            let (_, table) = s.simulate(
                &vps,
                &t,
                Some(&room(false)),
                &id,
                -0.2,
                s.detector_rng(scene, plan),
            );
            // Every report is a false alarm: precision 0 when anything was reported.
            table.unwrap().precision
        };
        // Over 20 rooms × 2 plans at a 5 % false-alarm rate, 104 snaps each: every one
        // reports some (P(none) = 0.95^104 ≈ 0.5 %), and they do not all draw alike.
        let draws: Vec<Option<f64>> = (0..20)
            .flat_map(|i| {
                let room = format!("room_{i:02}");
                [alarms(&room, "affordance"), alarms(&room, "lawnmower")]
            })
            .collect();
        let reported = draws.iter().filter(|p| **p == Some(0.0)).count();
        assert!(
            reported >= 36,
            "false alarms in only {reported} of 40 plans"
        );
        // The same room and plan draw the same (the stage's bytes are reproducible).
        assert_eq!(
            alarms("room_00", "affordance"),
            alarms("room_00", "affordance")
        );
        let a: Vec<u64> = (0..8)
            .map(|_| s.detector_rng("room_00", "affordance").next_u64())
            .collect();
        let b = s.detector_rng("room_01", "affordance").next_u64();
        let c = s.detector_rng("room_00", "lawnmower").next_u64();
        assert!(a.iter().all(|x| *x == a[0]) && a[0] != b && a[0] != c && b != c);
    }

    const PI_: f64 = std::f64::consts::PI;
}
