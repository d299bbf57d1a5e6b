//! The `voxelise` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Matrix4, Rotation3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, bounded, closed, positive};
use pipeline::{Bound, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::formats::cloud::{SceneCloud, cloud_frames, read_parquet};
use crate::core::formats::grid::{GRID_FORMAT, Grid, GridExtent, GridInfo, GridMeta, grid_file};
use crate::core::rng::Rng;

/// Floor RANSAC settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FloorParams {
    /// Candidates lie at most this far above the 1st percentile of z, metres.
    pub max_height_m: f64,
    /// Candidate normals within this angle of vertical, degrees.
    pub normal_tolerance_deg: f64,
    /// Inlier distance, metres.
    pub inlier_m: f64,
    /// RANSAC iterations.
    pub iterations: u32,
    /// Seed.
    pub seed: u64,
}

impl Default for FloorParams {
    fn default() -> Self {
        Self {
            max_height_m: 0.3,
            normal_tolerance_deg: 15.0,
            inlier_m: 0.02,
            iterations: 300,
            seed: 0,
        }
    }
}

/// How normals are oriented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// `sensor` when the cloud records sensor poses, else `inward`.
    Auto,
    /// Towards the sensor that saw the point.
    Sensor,
    /// Towards the room's centre at 1.2 m.
    Inward,
}

/// How OC_h and OC_v are found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SurfaceMethod {
    /// Mean-normal direction thresholds.
    Normals,
    /// Correlation with flat slab templates.
    Template,
}

/// Which voxels are OC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OccupancyParam {
    /// Every voxel with enough points.
    All,
    /// OC_h ∪ OC_v (second paper, eq. 2).
    Surfaces,
}

/// What `dt_m` measures distance to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DtSource {
    /// OC.
    Occupied,
    /// OC_h.
    Horizontal,
}

/// `voxelise` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoxeliseParams {
    /// Voxel edge, metres.
    #[serde(default = "d_voxel")]
    pub voxel_size_m: f64,
    /// Minimum points per occupied voxel.
    #[serde(default = "d_min_points")]
    pub min_points_per_voxel: u32,
    /// Level the floor at z = 0.
    #[serde(default = "d_true")]
    pub floor_alignment: bool,
    /// Floor fit.
    #[serde(default)]
    pub floor: FloorParams,
    /// Margin around the cloud.
    #[serde(default = "d_margin")]
    pub margin_m: f64,
    /// Minimum grid height.
    #[serde(default = "d_height")]
    pub min_height_m: f64,
    /// Normal neighbourhood cell.
    #[serde(default = "d_ncell")]
    pub normal_cell_m: f64,
    /// Normal orientation.
    #[serde(default = "d_orient")]
    pub normal_orientation: Orientation,
    /// Surface classification.
    #[serde(default = "d_method")]
    pub surface_method: SurfaceMethod,
    /// Surface angle tolerance, degrees.
    #[serde(default = "d_angle")]
    pub surface_angle_deg: f64,
    /// OC definition.
    #[serde(default = "d_occ")]
    pub occupancy: OccupancyParam,
    /// DT source.
    #[serde(default = "d_dt")]
    pub dt_source: DtSource,
    /// Also write the points with their normals (`points.arrow`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub point_normals: Option<PointNormalsParams>,
}

/// `point_normals` settings.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointNormalsParams {
    /// Merge the points of each cube of this edge (metres, aligned to the grid origin) into
    /// one entry; 0 keeps every point.
    #[serde(default)]
    pub merge_m: f64,
}

fn d_voxel() -> f64 {
    0.1
}
fn d_min_points() -> u32 {
    2
}
fn d_true() -> bool {
    true
}
fn d_margin() -> f64 {
    0.3
}
fn d_height() -> f64 {
    2.0
}
fn d_ncell() -> f64 {
    0.04
}
fn d_orient() -> Orientation {
    Orientation::Auto
}
fn d_method() -> SurfaceMethod {
    SurfaceMethod::Normals
}
fn d_angle() -> f64 {
    20.0
}
fn d_occ() -> OccupancyParam {
    OccupancyParam::All
}
fn d_dt() -> DtSource {
    DtSource::Occupied
}

impl Default for VoxeliseParams {
    fn default() -> Self {
        Self {
            voxel_size_m: d_voxel(),
            min_points_per_voxel: d_min_points(),
            floor_alignment: true,
            floor: FloorParams::default(),
            margin_m: d_margin(),
            min_height_m: d_height(),
            normal_cell_m: d_ncell(),
            normal_orientation: d_orient(),
            surface_method: d_method(),
            surface_angle_deg: d_angle(),
            occupancy: d_occ(),
            dt_source: d_dt(),
            point_normals: None,
        }
    }
}

/// The stage.
#[derive(Debug, Clone)]
pub struct Voxelise {
    params: VoxeliseParams,
}

impl Stage for Voxelise {
    const KIND: &'static str = "voxelise";
    const MODEL_SETTINGS: &'static [&'static str] = &[
        "voxel_size_m",
        "min_points_per_voxel",
        "floor_alignment",
        "floor",
        "normal_cell_m",
        "normal_orientation",
        "surface_method",
        "surface_angle_deg",
        "occupancy",
        "dt_source",
    ];
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::PerScene;
    type Params = VoxeliseParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("voxel_size_m", 0.005, 1.0).note(" m"),
        closed("min_points_per_voxel", 1.0, 1_000_000.0),
        closed("margin_m", 0.0, 5.0).note(" m"),
        bounded("min_height_m", Bound::Closed(0.0), Bound::Closed(10.0)).note(" m"),
        positive("normal_cell_m", 0.5).note(" m"),
        bounded("surface_angle_deg", Bound::Open(0.0), Bound::Open(45.0)).note(" degrees"),
        closed("point_normals.merge_m", 0.0, 1.0)
            .note(" m (at most voxel_size_m; 0 keeps every point)"),
        positive("floor.max_height_m", 10.0).note(" m"),
        bounded(
            "floor.normal_tolerance_deg",
            Bound::Open(0.0),
            Bound::Open(60.0),
        )
        .note(" degrees"),
        positive("floor.inlier_m", 1.0).note(" m"),
        closed("floor.iterations", 1.0, 100_000.0)
            .note(" (RANSAC tries; 300 finds a floor in any room)"),
        bounded("floor.seed", Bound::Closed(0.0), Bound::Unbounded),
    ];

    fn from_params(p: VoxeliseParams) -> Result<Self, ParamError> {
        use pipeline::Bound::{Closed, Open, Unbounded};
        ParamError::check_within(
            "voxel_size_m",
            p.voxel_size_m,
            Closed(0.005),
            Closed(1.0),
            " m",
        )?;
        ParamError::check_at_least("min_points_per_voxel", p.min_points_per_voxel, 1, "")?;
        ParamError::check_within("margin_m", p.margin_m, Closed(0.0), Closed(5.0), " m")?;
        ParamError::check_within(
            "min_height_m",
            p.min_height_m,
            Unbounded,
            Closed(10.0),
            " m",
        )?;
        ParamError::check_within(
            "normal_cell_m",
            p.normal_cell_m,
            Open(0.0),
            Closed(0.5),
            " m",
        )?;
        ParamError::check_within(
            "surface_angle_deg",
            p.surface_angle_deg,
            Open(0.0),
            Open(45.0),
            " degrees",
        )?;
        if let Some(pn) = &p.point_normals {
            ParamError::check_within(
                "point_normals.merge_m",
                pn.merge_m,
                Closed(0.0),
                Closed(p.voxel_size_m),
                " m (at most voxel_size_m; 0 keeps every point)",
            )?;
        }
        let f = &p.floor;
        if !(f.max_height_m > 0.0
            && f.normal_tolerance_deg > 0.0
            && f.normal_tolerance_deg < 60.0
            && f.inlier_m > 0.0
            && f.iterations > 0)
        {
            return Err(ParamError::invalid(
                "floor",
                f,
                "needs max_height_m > 0, 0 < normal_tolerance_deg < 60, inlier_m > 0, iterations > 0",
            ));
        }
        Ok(Self { params: p })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::per_scene("cloud", "the scene cloud (ingest_mcap)")];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene(
            "grid",
            "grid.arrow: occupancy, DT, normals, surfaces; points.arrow with point_normals",
        )];
        O
    }
    fn describe(&self) -> String {
        format!(
            "{} m voxels, floor alignment {}",
            self.params.voxel_size_m,
            if self.params.floor_alignment {
                "on"
            } else {
                "off"
            }
        )
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let dir = ctx.input("cloud")?.path()?.to_path_buf();
        let path = crate::core::formats::cloud::cloud_file(&dir);
        let cloud = read_parquet(&path)?;
        // The whole run's budget bounds the grid; a job's equal share is only what it gets
        // while others run beside it.
        let budget = ctx.run_memory_budget();
        let (grid, points) = voxelise_with_points(&cloud, &self.params, budget)
            .map_err(|m| StageError::invalid_input(&path, m))?;
        let slot = ctx.output_dir("grid")?;
        grid.write(&grid_file(&slot))?;
        let mut summary = RunSummary::default();
        if let Some(pts) = &points {
            pts.write(&crate::core::formats::points::points_file(&slot))?;
            summary = summary
                .with_rows("grid/points.arrow", pts.len() as u64)
                .with_metric("points_kept", pts.meta.points_kept)
                .with_metric("points_dropped", pts.meta.points_dropped);
        }
        let occ = grid.occupied.iter().filter(|o| **o).count();
        Ok(summary
            .with_rows("grid/grid.arrow", grid.len() as u64)
            .with_metric("occupied_voxels", occ)
            .with_metric(
                "horizontal_voxels",
                grid.horizontal.iter().filter(|o| **o).count(),
            )
            .with_metric(
                "vertical_voxels",
                grid.vertical.iter().filter(|o| **o).count(),
            )
            .with_metric("dims", serde_json::json!(grid.meta.dims))
            .with_metric("floor", grid.meta.info["floor"].clone()))
    }
}

/// Sensor origins per frame index, from the ingest's metadata (None if not recorded, or if
/// every frame is at the map's origin: a registered map rather than sensor frames).
fn sensor_origins(cloud: &SceneCloud) -> Result<Option<Vec<[f64; 3]>>, String> {
    let Some(frames) = cloud_frames(cloud)? else {
        return Ok(None);
    };
    let mut out = Vec::new();
    let mut any_moving = false;
    for f in &frames {
        let t = &f.target_from_cloud;
        let o = [t[0][3], t[1][3], t[2][3]];
        let identity = (0..3)
            .all(|r| (0..3).all(|c| (t[r][c] - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12))
            && o.iter().all(|v| v.abs() < 1e-12);
        any_moving |= !identity;
        out.push(o);
    }
    Ok(any_moving.then_some(out))
}

type Key = (i64, i64, i64);

fn cell_key(p: [f64; 3], c: f64) -> Key {
    (
        (p[0] / c).floor() as i64,
        (p[1] / c).floor() as i64,
        (p[2] / c).floor() as i64,
    )
}

/// Per-point unit normals (zero where the neighbourhood is degenerate), each flipped to face
/// `orient(index, point)`. `cell` is the neighbourhood cell (PCA over a 3×3×3 block of cells).
pub fn point_normals(
    pts: &[[f64; 3]],
    cell: f64,
    orient: &(dyn Fn(usize, [f64; 3]) -> [f64; 3] + Sync),
) -> Vec<[f64; 3]> {
    // Moments per cell: count, sum, sum of outer products.
    let mut cells: BTreeMap<Key, (f64, Vector3<f64>, Matrix3<f64>)> = BTreeMap::new();
    for p in pts {
        let v = Vector3::new(p[0], p[1], p[2]);
        let e =
            cells
                .entry(cell_key(*p, cell))
                .or_insert((0.0, Vector3::zeros(), Matrix3::zeros()));
        e.0 += 1.0;
        e.1 += v;
        e.2 += v * v.transpose();
    }
    // Normal per cell from its 3×3×3 neighbourhood.
    let keys: Vec<Key> = cells.keys().copied().collect();
    let normals: BTreeMap<Key, Vector3<f64>> = keys
        .par_iter()
        .map(|k| {
            let (mut n, mut s, mut ss) = (0.0, Vector3::zeros(), Matrix3::zeros());
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(c) = cells.get(&(k.0 + dx, k.1 + dy, k.2 + dz)) {
                            n += c.0;
                            s += c.1;
                            ss += c.2;
                        }
                    }
                }
            }
            if n < 5.0 {
                return (*k, Vector3::zeros());
            }
            let mean = s / n;
            let cov = ss / n - mean * mean.transpose();
            let eig = SymmetricEigen::new(cov);
            let (mut best, mut bi) = (f64::INFINITY, 0);
            for i in 0..3 {
                if eig.eigenvalues[i] < best {
                    best = eig.eigenvalues[i];
                    bi = i;
                }
            }
            // A planar patch: smallest eigenvalue well below the others.
            let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
            ev.sort_by(f64::total_cmp);
            if ev[1] <= 1e-12 || ev[0] > 0.3 * ev[1] {
                return (*k, Vector3::zeros());
            }
            (*k, eig.eigenvectors.column(bi).into_owned().normalize())
        })
        .collect();
    pts.par_iter()
        .enumerate()
        .map(|(i, p)| {
            let n = normals
                .get(&cell_key(*p, cell))
                .copied()
                .unwrap_or_else(Vector3::zeros);
            if n == Vector3::zeros() {
                return [0.0; 3];
            }
            let t = orient(i, *p);
            let d = Vector3::new(t[0] - p[0], t[1] - p[1], t[2] - p[2]);
            let n = if n.dot(&d) < 0.0 { -n } else { n };
            [n.x, n.y, n.z]
        })
        .collect()
}

/// The floor fit: (unit normal pointing up, offset d with n·p + d = 0, inliers).
fn fit_floor(
    pts: &[[f64; 3]],
    normals: &[[f64; 3]],
    fp: &FloorParams,
) -> Result<(Vector3<f64>, f64, usize), String> {
    let mut zs: Vec<f64> = pts.iter().map(|p| p[2]).collect();
    zs.sort_by(f64::total_cmp);
    let z_low = zs[(zs.len() as f64 * 0.01) as usize];
    let cos_tol = fp.normal_tolerance_deg.to_radians().cos();
    let cand: Vec<Vector3<f64>> = pts
        .iter()
        .zip(normals)
        .filter(|(p, n)| p[2] <= z_low + fp.max_height_m && n[2].abs() >= cos_tol)
        .map(|(p, _)| Vector3::new(p[0], p[1], p[2]))
        .collect();
    if cand.len() < 50 {
        return Err(format!(
            "cannot find the floor: only {} low, upward-facing points (within {} m of the lowest); \
             check the scan covers the floor, or set floor_alignment = false",
            cand.len(),
            fp.max_height_m
        ));
    }
    let mut rng = Rng::new(fp.seed);
    let mut best: Option<(Vector3<f64>, f64, usize)> = None;
    let sample: Vec<&Vector3<f64>> = cand.iter().step_by((cand.len() / 20_000).max(1)).collect();
    for _ in 0..fp.iterations {
        let a = sample[(rng.next_u64() % sample.len() as u64) as usize];
        let b = sample[(rng.next_u64() % sample.len() as u64) as usize];
        let c = sample[(rng.next_u64() % sample.len() as u64) as usize];
        let n = (b - a).cross(&(c - a));
        if n.norm() < 1e-9 {
            continue;
        }
        let mut n = n.normalize();
        if n.z < 0.0 {
            n = -n;
        }
        if n.z < cos_tol {
            continue;
        }
        let d = -n.dot(a);
        let inl = sample
            .iter()
            .filter(|p| (n.dot(p) + d).abs() < fp.inlier_m)
            .count();
        if best.is_none_or(|(_, _, k)| inl > k) {
            best = Some((n, d, inl));
        }
    }
    let (n0, d0, _) = best.ok_or(
        "cannot find the floor: no level plane among the low points; set floor_alignment = false",
    )?;
    // Least-squares refinement (PCA) over the inliers, iterated so the plane settles on the
    // whole floor rather than the sample RANSAC happened to draw.
    let (mut n, mut d) = (n0, d0);
    let mut count = 0;
    for _ in 0..3 {
        let inl: Vec<&Vector3<f64>> = cand
            .iter()
            .filter(|p| (n.dot(p) + d).abs() < fp.inlier_m)
            .collect();
        if inl.len() < 3 {
            break;
        }
        let mean = inl.iter().fold(Vector3::zeros(), |s, p| s + **p) / inl.len() as f64;
        let cov = inl.iter().fold(Matrix3::zeros(), |s, p| {
            s + (**p - mean) * (**p - mean).transpose()
        });
        let eig = SymmetricEigen::new(cov);
        let i = (0..3)
            .min_by(|a, b| eig.eigenvalues[*a].total_cmp(&eig.eigenvalues[*b]))
            .unwrap_or(0);
        n = eig.eigenvectors.column(i).into_owned().normalize();
        if n.z < 0.0 {
            n = -n;
        }
        d = -n.dot(&mean);
        count = inl.len();
    }
    Ok((n, d, count))
}

/// Build the grid from a cloud.
///
/// # Errors
/// A message when the cloud is empty or the floor cannot be found.
pub fn voxelise(cloud: &SceneCloud, p: &VoxeliseParams) -> Result<Grid, String> {
    voxelise_with_points(cloud, p, u64::MAX).map(|(g, _)| g)
}

/// Bytes the grid's build holds per voxel at its peak: the point counts (4), the normal sums
/// (24), the mean normals (12), four occupancy masks (4), the two distance transforms as
/// stored (8) and the one being computed (8, f64) with its working row (8).
pub const GRID_BYTES_PER_VOXEL: u64 = 72;

/// The memory a grid of `dims` voxels takes to build, bytes.
pub fn grid_memory(dims: [usize; 3]) -> u64 {
    dims.iter()
        .fold(1_u64, |a, &d| a.saturating_mul(d as u64))
        .saturating_mul(GRID_BYTES_PER_VOXEL)
}

/// The grid and, when `p.point_normals` is set, the points indexed by voxel.
///
/// # Errors
/// A message when the cloud is empty or the floor cannot be found.
///
/// The grid's size is known before any of it is allocated: a grid whose build would take
/// more than `budget` bytes ([`grid_memory`]) is an error naming its extent, the voxel size
/// and what to set.
pub fn voxelise_with_points(
    cloud: &SceneCloud,
    p: &VoxeliseParams,
    budget: u64,
) -> Result<(Grid, Option<crate::core::formats::points::CellPoints>), String> {
    if cloud.is_empty() {
        return Err("the scene cloud is empty".into());
    }
    let mut pts: Vec<[f64; 3]> = (0..cloud.len())
        .map(|i| [cloud.x[i], cloud.y[i], cloud.z[i]])
        .collect();
    if let Some(i) = pts.iter().position(|q| !q.iter().all(|v| v.is_finite())) {
        return Err(format!(
            "point {i} has a non-finite coordinate {:?}",
            pts[i]
        ));
    }
    let origins = sensor_origins(cloud)?;
    let orientation = match (p.normal_orientation, &origins) {
        (Orientation::Sensor, None) => {
            return Err("normal_orientation = \"sensor\", but the cloud records no sensor poses; use \"inward\" or \"auto\"".into());
        }
        (Orientation::Auto | Orientation::Sensor, Some(_)) => Orientation::Sensor,
        _ => Orientation::Inward,
    };
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for q in &pts {
        for a in 0..3 {
            lo[a] = lo[a].min(q[a]);
            hi[a] = hi[a].max(q[a]);
        }
    }
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, lo[2] + 1.2];
    let frames = &cloud.frame;
    let orient = |i: usize, _: [f64; 3]| -> [f64; 3] {
        match (&origins, orientation) {
            (Some(o), Orientation::Sensor) => o.get(frames[i] as usize).copied().unwrap_or(centre),
            _ => centre,
        }
    };
    let mut normals = point_normals(&pts, p.normal_cell_m, &orient);

    // Floor alignment.
    let mut aligned_from_map = Matrix4::<f64>::identity();
    let mut floor_info = serde_json::Value::Null;
    if p.floor_alignment {
        let (n, d, inliers) = fit_floor(&pts, &normals, &p.floor)?;
        let rot =
            Rotation3::rotation_between(&n, &Vector3::z()).unwrap_or_else(Rotation3::identity);
        // After rotating, the floor is z = −d.
        let mut m = rot.to_homogeneous();
        m[(2, 3)] = d;
        aligned_from_map = m;
        let r = rot.matrix();
        for q in pts.iter_mut() {
            let v = r * Vector3::new(q[0], q[1], q[2]);
            *q = [v.x, v.y, v.z + d];
        }
        for nn in normals.iter_mut() {
            let v = r * Vector3::new(nn[0], nn[1], nn[2]);
            *nn = [v.x, v.y, v.z];
        }
        floor_info = serde_json::json!({
            "normal_in_map": [n.x, n.y, n.z], "offset_m": d, "tilt_deg": n.z.clamp(-1.0, 1.0).acos().to_degrees(),
            "inliers": inliers,
        });
        lo = [f64::INFINITY; 3];
        hi = [f64::NEG_INFINITY; 3];
        for q in &pts {
            for a in 0..3 {
                lo[a] = lo[a].min(q[a]);
                hi[a] = hi[a].max(q[a]);
            }
        }
    }
    let v = p.voxel_size_m;
    let m = (p.margin_m / v).ceil();
    let mut origin = [0.0; 3];
    let mut dims = [0usize; 3];
    for a in 0..3 {
        let (mut i0, mut i1) = ((lo[a] / v).floor() - m, (hi[a] / v).floor() + m);
        if a == 2 {
            if p.floor_alignment {
                // Floor points (z ≈ 0) fall in the middle of a voxel layer.
                i0 = ((lo[2] + v / 2.0) / v).floor().min(0.0);
                i1 = ((hi[2] + v / 2.0) / v)
                    .floor()
                    .max(((p.min_height_m + v / 2.0) / v).floor());
                origin[2] = i0 * v - v / 2.0;
                dims[2] = (i1 - i0 + 1.0) as usize;
                continue;
            }
            i1 = i1.max((p.min_height_m / v).floor());
        }
        origin[a] = i0 * v;
        dims[a] = (i1 - i0 + 1.0) as usize;
    }
    let need = grid_memory(dims);
    let total: usize = dims.iter().product();
    if need > budget || total > 400_000_000 {
        let ext: Vec<String> = (0..3)
            .map(|a| format!("{:.1}", dims[a] as f64 * v))
            .collect();
        let why = if need > budget {
            format!(
                "more than this job's memory budget of {} ([resources] memory_mb, --memory-mb)",
                pipeline::stage::human_bytes(budget)
            )
        } else {
            "more than the 400 M voxels a grid may hold".to_owned()
        };
        return Err(format!(
            "the grid would be {} × {} × {} = {total} voxels ({} m × {} m × {} m of points from \
             [{:.1}, {:.1}, {:.1}] to [{:.1}, {:.1}, {:.1}] m at voxel_size_m = {v}), about {} \
             to build: {why}. Crop the scan to the room (the ingest stage's crop = {{ min_m = \
             [x, y, z], max_m = [x, y, z] }}), set a larger voxel_size_m, or give the run more \
             memory",
            dims[0],
            dims[1],
            dims[2],
            ext[0],
            ext[1],
            ext[2],
            lo[0],
            lo[1],
            lo[2],
            hi[0],
            hi[1],
            hi[2],
            pipeline::stage::human_bytes(need),
        ));
    }
    let mut count = vec![0u32; total];
    let mut nsum = vec![[0f64; 3]; total];
    // Each point's voxel, once (the counts, the normal sums and the point index use it).
    let vox: Vec<u32> = pts
        .iter()
        .map(|q| {
            let i = [0, 1, 2]
                .map(|a| (((q[a] - origin[a]) / v).floor().max(0.0) as usize).min(dims[a] - 1));
            ((i[0] * dims[1] + i[1]) * dims[2] + i[2]) as u32
        })
        .collect();
    for (&k, n) in vox.iter().zip(&normals) {
        let k = k as usize;
        count[k] += 1;
        for a in 0..3 {
            nsum[k][a] += n[a];
        }
    }
    let occupied_pts: Vec<bool> = count.iter().map(|c| *c >= p.min_points_per_voxel).collect();
    let cell_points = p.point_normals.as_ref().map(|pn| {
        crate::core::formats::points::CellPoints::build(
            &pts,
            &normals,
            &|i| {
                let k = vox[i] as usize;
                occupied_pts[k].then_some(k)
            },
            v,
            origin,
            dims,
            pn.merge_m,
        )
    });
    let normal: Vec<[f32; 3]> = (0..total)
        .map(|k| {
            if count[k] == 0 || !occupied_pts[k] {
                [0.0; 3]
            } else {
                let c = f64::from(count[k]);
                [
                    (nsum[k][0] / c) as f32,
                    (nsum[k][1] / c) as f32,
                    (nsum[k][2] / c) as f32,
                ]
            }
        })
        .collect();
    let (horizontal, vertical) = surfaces(&occupied_pts, &normal, dims, p);
    let occupied: Vec<bool> = match p.occupancy {
        OccupancyParam::All => occupied_pts.clone(),
        OccupancyParam::Surfaces => (0..total).map(|k| horizontal[k] || vertical[k]).collect(),
    };
    let spacing = [v; 3];
    let dt_h: Vec<f32> = crate::core::edt::edt(&horizontal, dims, spacing)
        .into_iter()
        .map(|x| x as f32)
        .collect();
    let dt: Vec<f32> = match p.dt_source {
        DtSource::Occupied => crate::core::edt::edt(&occupied, dims, spacing)
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        DtSource::Horizontal => dt_h.clone(),
    };
    let mut afm = [[0.0; 4]; 4];
    for (r, row) in afm.iter_mut().enumerate() {
        for (c, x) in row.iter_mut().enumerate() {
            *x = aligned_from_map[(r, c)];
        }
    }
    let info = serde_json::to_value(GridInfo {
        extent: GridExtent {
            extent_min_m: lo,
            extent_max_m: hi,
        },
        floor: floor_info,
        normal_orientation: match orientation {
            Orientation::Sensor => "sensor",
            _ => "inward",
        }
        .into(),
        occupied_voxels: occupied.iter().filter(|o| **o).count(),
        points: pts.len(),
        points_with_normals: normals
            .iter()
            .filter(|n| n.iter().any(|x| *x != 0.0))
            .count(),
    })
    .map_err(|e| format!("grid info: {e}"))?;
    let grid = Grid {
        meta: GridMeta {
            format_version: GRID_FORMAT,
            voxel_size_m: v,
            origin_m: origin,
            dims,
            order: crate::core::formats::grid::ORDER.into(),
            frame: cloud
                .metadata
                .get("frame")
                .cloned()
                .unwrap_or_else(|| "map".into()),
            aligned_from_map: afm,
            min_points_per_voxel: p.min_points_per_voxel,
            dt_source: match p.dt_source {
                DtSource::Occupied => "occupied".into(),
                DtSource::Horizontal => "horizontal".into(),
            },
            info,
        },
        count,
        occupied,
        horizontal,
        vertical,
        dt,
        dt_h,
        normal,
    };
    Ok((grid, cell_points))
}

/// OC_h and OC_v.
fn surfaces(
    occ: &[bool],
    normal: &[[f32; 3]],
    dims: [usize; 3],
    p: &VoxeliseParams,
) -> (Vec<bool>, Vec<bool>) {
    let total = occ.len();
    match p.surface_method {
        SurfaceMethod::Normals => {
            let cos_h = p.surface_angle_deg.to_radians().cos();
            let sin_v = p.surface_angle_deg.to_radians().sin();
            let mut h = vec![false; total];
            let mut vv = vec![false; total];
            for k in 0..total {
                if !occ[k] {
                    continue;
                }
                let n = normal[k];
                let len =
                    (f64::from(n[0]).powi(2) + f64::from(n[1]).powi(2) + f64::from(n[2]).powi(2))
                        .sqrt();
                if len < 0.3 {
                    continue; // no consistent surface in this voxel
                }
                let nz = (f64::from(n[2]) / len).abs();
                h[k] = nz >= cos_h;
                vv[k] = nz <= sin_v;
            }
            (h, vv)
        }
        SurfaceMethod::Template => {
            // Correlate with flat 3×3 slabs: a horizontal patch fills its xy slab and leaves
            // the slabs just above and below mostly empty; likewise vertical in xz or yz.
            let [nx, ny, nz] = dims;
            let at = |x: i64, y: i64, z: i64| -> f64 {
                if x < 0 || y < 0 || z < 0 || x >= nx as i64 || y >= ny as i64 || z >= nz as i64 {
                    return 0.0;
                }
                f64::from(u8::from(
                    occ[((x as usize) * ny + y as usize) * nz + z as usize],
                ))
            };
            let score = |x: i64, y: i64, z: i64, axis: usize| -> f64 {
                let mut inside = 0.0;
                let mut off = 0.0;
                for a in -1..=1 {
                    for b in -1..=1 {
                        let (c0, cm, cp) = match axis {
                            2 => (
                                at(x + a, y + b, z),
                                at(x + a, y + b, z - 1),
                                at(x + a, y + b, z + 1),
                            ),
                            1 => (
                                at(x + a, y, z + b),
                                at(x + a, y - 1, z + b),
                                at(x + a, y + 1, z + b),
                            ),
                            _ => (
                                at(x, y + a, z + b),
                                at(x - 1, y + a, z + b),
                                at(x + 1, y + a, z + b),
                            ),
                        };
                        inside += c0;
                        off += cm.min(cp);
                    }
                }
                (inside - off) / 9.0
            };
            let mut h = vec![false; total];
            let mut vv = vec![false; total];
            for k in 0..total {
                if !occ[k] {
                    continue;
                }
                let (x, y, z) = (
                    (k / (ny * nz)) as i64,
                    ((k / nz) % ny) as i64,
                    (k % nz) as i64,
                );
                h[k] = score(x, y, z, 2) >= 0.6;
                vv[k] = !h[k] && (score(x, y, z, 1) >= 0.6 || score(x, y, z, 0) >= 0.6);
            }
            (h, vv)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_normals_stay_out_of_the_key_unless_set_and_merge_m_is_checked() {
        let d = serde_json::to_value(VoxeliseParams::default()).unwrap();
        assert!(d.get("point_normals").is_none(), "{d}");
        let p: VoxeliseParams =
            serde_json::from_value(serde_json::json!({"point_normals": {}})).unwrap();
        assert_eq!(p.point_normals, Some(PointNormalsParams { merge_m: 0.0 }));
        assert!(Voxelise::from_params(p).is_ok());
        for bad in [-0.01, 0.2, f64::NAN] {
            let p = VoxeliseParams {
                point_normals: Some(PointNormalsParams { merge_m: bad }),
                ..VoxeliseParams::default()
            };
            let e = Voxelise::from_params(p).unwrap_err().to_string();
            assert!(e.contains("point_normals.merge_m"), "{e}");
        }
        let e = serde_json::from_value::<VoxeliseParams>(
            serde_json::json!({"point_normals": {"merge": 0.01}}),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("merge_m"), "{e}");
    }
}
