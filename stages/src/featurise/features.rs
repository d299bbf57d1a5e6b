//! Per-pose features (first paper, section III.C): a skeleton placed at g = (x, y, z, θ) by
//! H_w = t + R_z(θ)·H_l (second paper, eq. 3) gives
//! - distance features d_i = DT(H_w,i) (eq. 2), by nearest-voxel or trilinear lookup;
//! - collision features c_i = OC(H_w,i) ∈ {0, 1} (eq. 3);
//! - normal features: a cube in front of the torso, in the skeleton's frame, split into
//!   cells; each cell holds, rotated into the skeleton's frame (zero where empty), either
//!   the mean surface normal of the voxel at its centre (`source = "voxel_centre"`, the
//!   default), or the paper's own definition (section III.C.2), the mean of the normals of
//!   the cloud's points inside the cell (`source = "cell_points"`, from the grid's
//!   `points.arrow`, see [`crate::core::formats::points`]).
//!
//! Coordinates are the grid's floor-aligned frame.

use serde::{Deserialize, Serialize};

use crate::core::formats::grid::Grid;
use crate::core::formats::points::CellPoints;
use crate::core::skeleton::{Skeleton, place};

/// Where a cube cell's normal comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalSource {
    /// The mean normal of the grid voxel at the cell's centre.
    #[default]
    VoxelCentre,
    /// The mean normal of the points inside the cell (the paper's definition).
    CellPoints,
}

impl NormalSource {
    fn is_default(&self) -> bool {
        *self == Self::VoxelCentre
    }
}

/// How DT is sampled at a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lookup {
    /// The voxel containing the joint.
    Nearest,
    /// Trilinear interpolation between the eight surrounding voxel centres.
    Trilinear,
}

/// The normal-feature cube.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalCube {
    /// Edge of the cube, metres.
    pub size_m: f64,
    /// Edge of a cell, metres.
    pub cell_m: f64,
    /// Which normal components to keep (0 = x, 1 = y, 2 = z of the skeleton frame).
    pub components: Vec<usize>,
    /// Where each cell's normal comes from.
    #[serde(default, skip_serializing_if = "NormalSource::is_default")]
    pub source: NormalSource,
}

impl Default for NormalCube {
    fn default() -> Self {
        Self {
            size_m: 1.0,
            cell_m: 0.1,
            components: vec![0, 1, 2],
            source: NormalSource::VoxelCentre,
        }
    }
}

impl NormalCube {
    /// Cells per edge.
    pub fn cells(&self) -> usize {
        (self.size_m / self.cell_m).round().max(1.0) as usize
    }
    /// Values per pose.
    pub fn len(&self) -> usize {
        self.cells().pow(3) * self.components.len()
    }
    /// Whether the cube yields no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Centres of the cells in the skeleton frame: the cube spans x ∈ [−s/2, s/2],
    /// y ∈ [0, s] (in front of the torso), z ∈ [−s/2, s/2]; order x slowest, z fastest.
    pub fn cell_centres(&self) -> Vec<[f64; 3]> {
        let n = self.cells();
        let c = self.size_m / n as f64;
        let mut out = Vec::with_capacity(n * n * n);
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    out.push([
                        -self.size_m / 2.0 + (i as f64 + 0.5) * c,
                        (j as f64 + 0.5) * c,
                        -self.size_m / 2.0 + (k as f64 + 0.5) * c,
                    ]);
                }
            }
        }
        out
    }
}

/// DT at `p` by `lookup`.
pub fn dt(grid: &Grid, p: [f64; 3], lookup: Lookup) -> f64 {
    match lookup {
        Lookup::Nearest => grid.dt_at(p),
        Lookup::Trilinear => {
            let v = grid.meta.voxel_size_m;
            let o = grid.meta.origin_m;
            let dims = grid.meta.dims;
            // Continuous index of p relative to voxel centres.
            let f: Vec<f64> = (0..3).map(|a| (p[a] - o[a]) / v - 0.5).collect();
            let inside = (0..3).all(|a| f[a] >= 0.0 && f[a] <= dims[a] as f64 - 1.0);
            if !inside {
                return grid.dt_at(p);
            }
            let i0: Vec<usize> = (0..3)
                .map(|a| (f[a].floor() as usize).min(dims[a].saturating_sub(2)))
                .collect();
            let t: Vec<f64> = (0..3)
                .map(|a| (f[a] - i0[a] as f64).clamp(0.0, 1.0))
                .collect();
            let mut acc = 0.0;
            for dx in 0..2 {
                for dy in 0..2 {
                    for dz in 0..2 {
                        let ix = (i0[0] + dx).min(dims[0] - 1);
                        let iy = (i0[1] + dy).min(dims[1] - 1);
                        let iz = (i0[2] + dz).min(dims[2] - 1);
                        let w = (if dx == 1 { t[0] } else { 1.0 - t[0] })
                            * (if dy == 1 { t[1] } else { 1.0 - t[1] })
                            * (if dz == 1 { t[2] } else { 1.0 - t[2] });
                        acc += w * f64::from(grid.dt[grid.index(ix, iy, iz)]);
                    }
                }
            }
            acc
        }
    }
}

/// Features of one pose, appended to `out`: 15 distances, 15 collisions (0/1), then the
/// normal cube's values sampled at the voxels of the cells' centres (`cube_cells`).
pub fn pose_features(
    grid: &Grid,
    s: &Skeleton,
    pose: [f64; 4],
    lookup: Lookup,
    cube: &NormalCube,
    cube_cells: &[[f64; 3]],
    out: &mut Vec<f32>,
) {
    let joints = joint_features(grid, s, pose, lookup, out);
    let (sn, cs) = pose[3].sin_cos();
    let torso = joints[2];
    for c in cube_cells {
        let w = [
            torso[0] + cs * c[0] - sn * c[1],
            torso[1] + sn * c[0] + cs * c[1],
            torso[2] + c[2],
        ];
        let n = grid
            .voxel_of(w)
            .map_or([0.0f32; 3], |v| grid.normal[grid.index(v[0], v[1], v[2])]);
        push_local(cube, [n[0].into(), n[1].into(), n[2].into()], sn, cs, out);
    }
}

/// The 15 distances and 15 collisions of a pose, appended to `out`; returns the joints.
pub fn joint_features(
    grid: &Grid,
    s: &Skeleton,
    pose: [f64; 4],
    lookup: Lookup,
    out: &mut Vec<f32>,
) -> [[f64; 3]; 15] {
    let joints = place(s, pose);
    for j in &joints {
        out.push(dt(grid, *j, lookup) as f32);
    }
    for j in &joints {
        let c = grid
            .voxel_of(*j)
            .is_some_and(|v| grid.occupied[grid.index(v[0], v[1], v[2])]);
        out.push(if c { 1.0 } else { 0.0 });
    }
    joints
}

/// A grid-frame normal into the skeleton frame (R_z(−θ)), its kept components appended.
fn push_local(cube: &NormalCube, n: [f64; 3], sn: f64, cs: f64, out: &mut Vec<f32>) {
    let local = [cs * n[0] + sn * n[1], -sn * n[0] + cs * n[1], n[2]];
    for &k in &cube.components {
        out.push(local[k] as f32);
    }
}

/// A normal component as the shards store it: round(v × 127), clamped to −127..=127.
#[inline]
pub fn quantise(v: f32) -> i8 {
    // Clamped first (the same result: the clamp's bounds are whole numbers), then rounded
    // half away from zero as `f32::round` does, without its libm call: x − trunc(x) is exact
    // for |x| ≤ 127 (Sterbenz), and NaN gives 0 as the cast of a NaN does.
    let x = (v * 127.0).clamp(-127.0, 127.0);
    let t = x as i32;
    let f = x - t as f32;
    (t + i32::from(f >= 0.5) - i32::from(f <= -0.5)) as i8
}

/// One or more poses' normal features, sparse: the non-zero int8 values (see [`quantise`])
/// and their positions in the cube's value order ([`feature_names`] after the 30 joint
/// features), ascending within a pose.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SparseNormals {
    /// Positions in the cube's value order.
    pub index: Vec<u16>,
    /// Their values.
    pub value: Vec<i8>,
}

impl SparseNormals {
    /// Append `other`'s values.
    pub fn append(&mut self, other: &SparseNormals) {
        self.index.extend_from_slice(&other.index);
        self.value.extend_from_slice(&other.value);
    }
    /// Values stored.
    pub fn len(&self) -> usize {
        self.index.len()
    }
    /// Whether none is stored.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
    /// The cell at `base` (its first value's position) holding grid-frame normal `n`, rotated
    /// into the skeleton frame (R_z(−θ)): its kept components that quantise to non-zero.
    #[inline]
    fn push_cell(&mut self, cube: &NormalCube, n: [f64; 3], sn: f64, cs: f64, base: usize) {
        let local = [cs * n[0] + sn * n[1], -sn * n[0] + cs * n[1], n[2]];
        for (q, &k) in cube.components.iter().enumerate() {
            let v = quantise(local[k] as f32);
            if v != 0 {
                self.index.push((base + q) as u16);
                self.value.push(v);
            }
        }
    }
}

/// The most values per pose the sparse positions (uint16) can address.
pub const MAX_CUBE_VALUES: usize = 1 << 16;

/// The voxel-centre sampler of a whole sweep, with the cube's geometry worked out once: poses
/// stand at voxel-column centres, so for each heading the voxel offset of every cell's centre
/// from the pose's column is the same everywhere in the room, and for each z level so is the
/// voxel layer of every cell's centre; and each voxel's normal, rotated into the skeleton
/// frame and quantised, is the same for every pose at one heading. Per pose it is then n³
/// table reads, no trigonometry, division or rounding; [`pose_features`] (the per-pose definition) gives the same
/// values except where a cell's centre lies exactly on a voxel face (to rounding), where the
/// table puts it in the upper voxel ([lo, hi) as everywhere else) while the per-pose
/// arithmetic goes either way, depending on the column's rounding.
#[derive(Debug, Clone)]
pub struct CubeTables {
    n: usize,
    ncomp: usize,
    /// Per heading, per cube column (i, j): the voxel offset (dx, dy) of its cells' centres.
    xy: Vec<[i64; 2]>,
    /// Voxels with a normal (the length of each heading's part of `rotated`).
    surfaces: usize,
    /// Per voxel: its index among the voxels with a normal, or `u32::MAX`.
    surface: Vec<u32>,
    /// Per heading, per voxel with a normal: the kept components of that normal in the
    /// skeleton frame, quantised ([`quantise`]).
    rotated: Vec<[i8; 3]>,
    /// Per z level: the cube layers whose cells' centres lie inside the grid, as (k, voxel
    /// layer).
    layers: Vec<Vec<(usize, usize)>>,
    /// Per z level, per voxel column: whether any of those layers has a normal there.
    busy: Vec<Vec<bool>>,
}

impl CubeTables {
    /// Tables for skeleton `s` at headings `thetas` (rad) and pose heights `zs` (m), on
    /// `grid`.
    pub fn new(grid: &Grid, s: &Skeleton, cube: &NormalCube, thetas: &[f64], zs: &[f64]) -> Self {
        let n = cube.cells();
        let centres = cube.cell_centres();
        let v = grid.meta.voxel_size_m;
        let o = grid.meta.origin_m;
        let torso = s.joints[2];
        let rot: Vec<(f64, f64)> = thetas.iter().map(|t| t.sin_cos()).collect();
        let mut xy = Vec::with_capacity(thetas.len() * n * n);
        for &(sn, cs) in &rot {
            for i in 0..n {
                for j in 0..n {
                    let c = centres[(i * n + j) * n];
                    // The pose sits at its column's centre, (i + 0.5) voxels from the origin.
                    let rx = (cs * torso[0] - sn * torso[1] + cs * c[0] - sn * c[1]) / v;
                    let ry = (sn * torso[0] + cs * torso[1] + sn * c[0] + cs * c[1]) / v;
                    xy.push([(0.5 + rx).floor() as i64, (0.5 + ry).floor() as i64]);
                }
            }
        }
        let mut z = Vec::with_capacity(zs.len() * n);
        for &pz in zs {
            for c in centres.iter().take(n) {
                // As `place` and `pose_features` compute it.
                let w = (pz + torso[2]) + c[2];
                z.push(((w - o[2]) / v).floor() as i64);
            }
        }
        let mut surface = vec![u32::MAX; grid.normal.len()];
        let mut normals = Vec::new();
        for (k, nv) in grid.normal.iter().enumerate() {
            if *nv != [0.0; 3] {
                surface[k] = normals.len() as u32;
                normals.push(nv.map(f64::from));
            }
        }
        let mut rotated = Vec::with_capacity(rot.len() * normals.len());
        for &(sn, cs) in &rot {
            for nv in &normals {
                let local = [cs * nv[0] + sn * nv[1], -sn * nv[0] + cs * nv[1], nv[2]];
                let mut q = [0i8; 3];
                for (o, &k) in q.iter_mut().zip(&cube.components) {
                    *o = quantise(local[k] as f32);
                }
                rotated.push(q);
            }
        }
        let nz = grid.meta.dims[2];
        let layers: Vec<Vec<(usize, usize)>> = z
            .chunks(n.max(1))
            .map(|zs| {
                zs.iter()
                    .enumerate()
                    .filter(|(_, gz)| (0..nz as i64).contains(gz))
                    .map(|(k, gz)| (k, *gz as usize))
                    .collect()
            })
            .collect();
        let busy = layers
            .iter()
            .map(|ls| {
                surface
                    .chunks(nz.max(1))
                    .map(|col| ls.iter().any(|(_, gz)| col[*gz] != u32::MAX))
                    .collect()
            })
            .collect();
        Self {
            n,
            ncomp: cube.components.len(),
            xy,
            surfaces: normals.len(),
            surface,
            rotated,
            layers,
            busy,
        }
    }

    /// The normal features of the pose at voxel column (ix, iy), z level `li` and heading
    /// `ti` (indices into the tables' heights and headings), appended to `out`.
    pub fn voxel_centre(
        &self,
        grid: &Grid,
        [ix, iy]: [u32; 2],
        li: usize,
        ti: usize,
        out: &mut SparseNormals,
    ) {
        let n = self.n;
        let rotated = &self.rotated[ti * self.surfaces..(ti + 1) * self.surfaces];
        let [nx, ny, nz] = grid.meta.dims.map(|d| d as i64);
        let (layers, busy) = (&self.layers[li], &self.busy[li]);
        for i in 0..n {
            for j in 0..n {
                let [dx, dy] = self.xy[(ti * n + i) * n + j];
                let (gx, gy) = (i64::from(ix) + dx, i64::from(iy) + dy);
                if gx < 0 || gx >= nx || gy < 0 || gy >= ny {
                    continue;
                }
                let c = (gx * ny + gy) as usize;
                if !busy[c] {
                    continue;
                }
                let column = &self.surface[c * nz as usize..(c + 1) * nz as usize];
                for &(k, gz) in layers {
                    let id = column[gz];
                    if id == u32::MAX {
                        continue;
                    }
                    let q = rotated[id as usize];
                    let base = ((i * n + j) * n + k) * self.ncomp;
                    for (c, &v) in q[..self.ncomp].iter().enumerate() {
                        if v != 0 {
                            out.index.push((base + c) as u16);
                            out.value.push(v);
                        }
                    }
                }
            }
        }
    }
}

/// The paper's normal features from a grid's points, with per-thread scratch sums: make one
/// per thread.
#[derive(Debug)]
pub struct CellNormals<'a> {
    points: &'a CellPoints,
    /// One cube's sums per height binned at once.
    heights: Vec<CellSums>,
    /// The heights' sums in one stack of cells (see [`CellNormals::bin`]).
    stack: CellSums,
    /// Calls binned through the stack.
    stacked: u64,
    /// Scratch of the stack: per stack cell the torsos whose window covers it, per voxel
    /// layer the torsos whose layers hold it (a bit each).
    window: Vec<u32>,
    layer_bits: Vec<u32>,
}

/// One cube's weighted normal sums and weights per cell — (x, y, z, weight), one cache line
/// apart from its neighbour's — and the cells touched.
#[derive(Debug, Default)]
struct CellSums {
    cells: Vec<[f64; 4]>,
    touched: Vec<usize>,
}

impl CellSums {
    /// Add an entry of weight `w` and normal `nn` to cell `c`.
    #[inline]
    fn add(&mut self, c: usize, w: f64, nn: [f32; 3]) {
        let cell = &mut self.cells[c];
        if cell[3] == 0.0 {
            self.touched.push(c);
        }
        cell[3] += w;
        for (acc, x) in cell.iter_mut().zip(nn) {
            *acc += w * f64::from(x);
        }
    }
    /// Clear the sums of the cells the last pose touched (sized for `cells` cells).
    fn reset(&mut self, cells: usize) {
        if self.cells.len() == cells {
            for c in self.touched.drain(..) {
                self.cells[c] = [0.0; 4];
            }
        } else {
            self.cells = vec![[0.0; 4]; cells];
            self.touched.clear();
        }
    }
}

impl<'a> CellNormals<'a> {
    /// A sampler over `points`.
    pub fn new(points: &'a CellPoints) -> Self {
        Self {
            points,
            heights: vec![],
            stack: CellSums::default(),
            stacked: 0,
            window: vec![],
            layer_bits: vec![],
        }
    }

    /// Features of one pose, appended to `out`, with the paper's normal features: each cube
    /// cell holds the mean normal of the points inside it (weighted by each entry's point
    /// count), rotated into the skeleton frame, zero where the cell holds no point. A cell is
    /// half-open, [lo, lo + cell) along each skeleton axis, so a point on a shared face counts
    /// once.
    pub fn pose_features(
        &mut self,
        grid: &Grid,
        s: &Skeleton,
        pose: [f64; 4],
        lookup: Lookup,
        cube: &NormalCube,
        out: &mut Vec<f32>,
    ) {
        let joints = joint_features(grid, s, pose, lookup, out);
        self.cube_normals(joints[2], pose[3], cube, out);
    }

    /// The normal features of `pose` (skeleton `s`), sparse, appended to `out`: the values
    /// [`CellNormals::pose_features`] writes, quantised, zeros left out.
    pub fn sparse(
        &mut self,
        s: &Skeleton,
        pose: [f64; 4],
        cube: &NormalCube,
        out: &mut SparseNormals,
    ) {
        self.sparse_heights(s, pose, &[pose[2]], cube, std::slice::from_mut(out));
    }

    /// [`CellNormals::sparse`] of the poses at `pose`'s x, y and θ at each height of `zs`,
    /// pose i's values appended to `outs[i]`, the same bits. Which cell of the rotated square
    /// a point falls in does not depend on the height, so each point of the column is placed
    /// in x and y once and only its z is binned per height (the sweep's z levels share it).
    pub fn sparse_heights(
        &mut self,
        s: &Skeleton,
        pose: [f64; 4],
        zs: &[f64],
        cube: &NormalCube,
        outs: &mut [SparseNormals],
    ) {
        debug_assert_eq!(zs.len(), outs.len());
        let torsos: Vec<[f64; 3]> = zs
            .iter()
            .map(|z| place(s, [pose[0], pose[1], *z, pose[3]])[2])
            .collect();
        let (sn, cs) = pose[3].sin_cos();
        self.bin(&torsos, sn, cs, cube);
        let ncomp = cube.components.len();
        for (h, out) in self.heights.iter_mut().zip(outs) {
            h.touched.sort_unstable();
            for &c in &h.touched {
                let [x, y, z, k] = h.cells[c];
                out.push_cell(cube, [x / k, y / k, z / k], sn, cs, c * ncomp);
            }
        }
    }

    /// The cube's values for a torso at `t` facing `theta`.
    fn cube_normals(&mut self, t: [f64; 3], theta: f64, cube: &NormalCube, out: &mut Vec<f32>) {
        let (sn, cs) = theta.sin_cos();
        self.bin(&[t], sn, cs, cube);
        let h = &self.heights[0];
        let n = cube.cells();
        for c in 0..n * n * n {
            let [x, y, z, k] = h.cells[c];
            let mean = if k > 0.0 {
                [x / k, y / k, z / k]
            } else {
                [0.0; 3]
            };
            push_local(cube, mean, sn, cs, out);
        }
    }

    /// Sum the weighted normals of the points in each cell of the cube of a torso at each of
    /// `torsos` (the same x and y) facing (sin, cos) = (`sn`, `cs`) into `heights[i]`, whose
    /// cells touched are listed in its `touched`. Per torso, the points are visited voxel
    /// column by column, each column's from its lowest voxel in reach up, as for one torso
    /// alone: every sum is added in the same order, so the bits do not depend on the others.
    ///
    /// Torsos a whole number of cells apart in z (the sweep's z levels, one voxel apart, with
    /// cells of a voxel) share their sums: cell (i, j, k) of a torso is cell (i, j, k + its
    /// offset) of one stack of cells covering them all, so each point is added once instead of
    /// once per torso, and each torso's cells are then read off the stack. That is exact only
    /// if every point lands in the stack cell each torso's own arithmetic puts it in; every
    /// point is checked, and at the first that does not (a point on a cell face, to rounding)
    /// the torsos are binned one by one instead.
    fn bin(&mut self, torsos: &[[f64; 3]], sn: f64, cs: f64, cube: &NormalCube) {
        let n = cube.cells();
        self.heights.resize_with(torsos.len(), CellSums::default);
        self.heights.truncate(torsos.len());
        for h in &mut self.heights {
            h.reset(n * n * n);
        }
        let Some(scan) = Scan::new(self.points, torsos, sn, cs, cube) else {
            return;
        };
        if let Some(offsets) = stack_offsets(torsos, cube) {
            if self.bin_stacked(&scan, torsos, &offsets) {
                return;
            }
            for h in &mut self.heights {
                h.reset(n * n * n);
            }
        }
        let (points, heights) = (self.points, &mut self.heights);
        scan.each(points, |iz, e, ij| {
            let pz = f64::from(points.pos[e][2]);
            let w = f64::from(points.weight[e]);
            let nn = points.normal[e];
            for ((h, tz), layer) in heights.iter_mut().zip(torsos).zip(&scan.layers) {
                let Some(k) = scan.level_cell(pz, tz[2], *layer, iz) else {
                    continue;
                };
                h.add(ij * n + k, w, nn);
            }
            true
        });
    }

    /// [`CellNormals::bin`] through one stack of cells, torso `h`'s cell k at stack cell
    /// k + `offsets[h]`; false (the sums left unfinished) where a point's cells disagree.
    ///
    /// A point's stack cell is worked out from the lowest torso alone: the others stand a
    /// whole number of cells higher (to 1e-9 of a cell), so where the point's position in the
    /// lowest torso's cells is more than 1e-6 of a cell from a face, each torso's own
    /// arithmetic puts it in the same stack cell (rounding moves it by < 1e-12 of a cell) and
    /// which torsos hold it is a matter of their windows and voxel layers. Nearer a face each
    /// torso's arithmetic is run and compared, as it is.
    fn bin_stacked(&mut self, scan: &Scan, torsos: &[[f64; 3]], offsets: &[usize]) -> bool {
        const SAFE: f64 = 1e-6;
        let n = scan.n;
        let nz = n + offsets.iter().copied().max().unwrap_or(0);
        let points = self.points;
        let stack = &mut self.stack;
        stack.reset(n * n * nz);
        // Bit h: torso h's window covers stack cell k / its voxel layers hold layer z.
        let (window, layer_bits) = (&mut self.window, &mut self.layer_bits);
        window.clear();
        window.extend((0..nz).map(|k| {
            offsets
                .iter()
                .enumerate()
                .filter(|(_, o)| (**o..**o + n).contains(&k))
                .fold(0, |m, (h, _)| m | 1 << h)
        }));
        layer_bits.clear();
        layer_bits.extend((scan.z.0..=scan.z.1).map(|iz| {
            scan.layers
                .iter()
                .enumerate()
                .filter(|(_, l)| l.is_some_and(|(a, b)| (a..=b).contains(&iz)))
                .fold(0, |m, (h, _)| m | 1 << h)
        }));
        let low = offsets.iter().position(|o| *o == 0).unwrap_or(0);
        let (tlow, half, inv, nzf) = (torsos[low][2], scan.half, scan.inv, nz as f64);
        let exact = scan.each(points, |iz, e, ij| {
            let pz = f64::from(points.pos[e][2]);
            let u = (pz - tlow + half) * inv;
            // Far below or above every torso's cube: no torso holds it.
            if !(u > -SAFE && u < nzf + SAFE) {
                return true;
            }
            // u > 0 off the faces, so truncation is the floor (no libm call); through i32,
            // which converts in one instruction each way (u < nz + 1e-6, far below 2³¹;
            // for u in (−1e-6, 0) it gives 0, as the saturating conversion to usize did).
            let ki = u as i32;
            let frac = u - f64::from(ki);
            let k = ki as usize;
            let at = if u < SAFE || !(SAFE..=1.0 - SAFE).contains(&frac) {
                // Each torso's own cell, as alone.
                let mut at = None;
                for ((tz, layer), off) in torsos.iter().zip(&scan.layers).zip(offsets) {
                    if let Some(k) = scan.level_cell(pz, tz[2], *layer, iz) {
                        match at {
                            None => at = Some(k + off),
                            Some(a) if a != k + off => return false,
                            Some(_) => {}
                        }
                    }
                }
                let Some(k) = at else {
                    return true;
                };
                for ((tz, layer), off) in torsos.iter().zip(&scan.layers).zip(offsets) {
                    if (*off..off + n).contains(&k)
                        && scan.level_cell(pz, tz[2], *layer, iz).is_none()
                    {
                        return false;
                    }
                }
                k
            } else {
                if k >= nz {
                    return true;
                }
                let (w, l) = (window[k], layer_bits[iz - scan.z.0]);
                // A torso whose window covers the cell but whose layers leave the point out
                // would not hold it: the stack cannot serve it.
                if w & !l != 0 {
                    return false;
                }
                if w == 0 {
                    return true;
                }
                k
            };
            stack.add(ij * nz + at, f64::from(points.weight[e]), points.normal[e]);
            true
        });
        if !exact {
            return false;
        }
        stack.touched.sort_unstable();
        for (h, off) in self.heights.iter_mut().zip(offsets) {
            for &c in &stack.touched {
                let (ij, k) = (c / nz, c % nz);
                if (*off..off + n).contains(&k) {
                    let at = ij * n + (k - off);
                    h.cells[at] = stack.cells[c];
                    h.touched.push(at);
                }
            }
        }
        self.stacked += 1;
        true
    }
}

/// Where torso h's cells sit in one stack of cells (its lowest cell's index there), when
/// there are several torsos and each stands a whole number of cells above the lowest (to
/// 1e-9 of a cell; the check of every point decides the rest).
fn stack_offsets(torsos: &[[f64; 3]], cube: &NormalCube) -> Option<Vec<usize>> {
    // Up to 32 torsos (a bit each).
    if !(2..=32).contains(&torsos.len()) {
        return None;
    }
    let cell = cube.size_m / cube.cells() as f64;
    let low = torsos.iter().map(|t| t[2]).fold(f64::INFINITY, f64::min);
    torsos
        .iter()
        .map(|t| {
            let k = (t[2] - low) / cell;
            let r = k.round();
            // A stack taller than four cubes would hold more sums than binning one by one.
            ((k - r).abs() < 1e-9 && r <= 4.0 * cube.cells() as f64).then_some(r as usize)
        })
        .collect()
}

/// The voxels the cubes of torsos at one x, y and heading cover, and the arithmetic that
/// places a point in a cube cell.
struct Scan {
    t: [f64; 3],
    sn: f64,
    cs: f64,
    half: f64,
    inv: f64,
    n: usize,
    size_m: f64,
    /// Each torso's voxel layers.
    layers: Vec<Option<(usize, usize)>>,
    /// All of them together, and the columns of the rotated square's bounding box.
    z: (usize, usize),
    x: (usize, usize),
    y: (usize, usize),
}

impl Scan {
    fn new(
        points: &CellPoints,
        torsos: &[[f64; 3]],
        sn: f64,
        cs: f64,
        cube: &NormalCube,
    ) -> Option<Self> {
        let n = cube.cells();
        let cell = cube.size_m / n as f64;
        let half = cube.size_m / 2.0;
        let t = torsos.first().copied()?;
        // The voxels the rotated cube's bounding box covers.
        let m = &points.meta;
        let (v, o, dims) = (m.voxel_size_m, m.origin_m, m.dims);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for (lx, ly) in [
            (-half, 0.0),
            (half, 0.0),
            (-half, cube.size_m),
            (half, cube.size_m),
        ] {
            let w = [t[0] + cs * lx - sn * ly, t[1] + sn * lx + cs * ly];
            for a in 0..2 {
                lo[a] = lo[a].min(w[a]);
                hi[a] = hi[a].max(w[a]);
            }
        }
        let range = |lo: f64, hi: f64, a: usize| -> Option<(usize, usize)> {
            let i0 = ((lo - o[a]) / v).floor();
            let i1 = ((hi - o[a]) / v).floor();
            if i1 < 0.0 || i0 > dims[a] as f64 - 1.0 {
                return None;
            }
            Some((i0.max(0.0) as usize, (i1 as usize).min(dims[a] - 1)))
        };
        let layers: Vec<Option<(usize, usize)>> = torsos
            .iter()
            .map(|t| range(t[2] - half, t[2] + half, 2))
            .collect();
        let z = layers
            .iter()
            .flatten()
            .fold(None, |acc, &(a, b)| match acc {
                None => Some((a, b)),
                Some((x, y)) => Some((a.min(x), b.max(y))),
            })?;
        Some(Self {
            t,
            sn,
            cs,
            half,
            inv: 1.0 / cell,
            n,
            size_m: cube.size_m,
            layers,
            z,
            x: range(lo[0], hi[0], 0)?,
            y: range(lo[1], hi[1], 1)?,
        })
    }

    /// The cube cell along z of a point at height `pz` in voxel layer `iz` for a torso at
    /// height `tz` whose voxel layers are `layer`.
    #[inline]
    fn level_cell(
        &self,
        pz: f64,
        tz: f64,
        layer: Option<(usize, usize)>,
        iz: usize,
    ) -> Option<usize> {
        if !layer.is_some_and(|(a, b)| (a..=b).contains(&iz)) {
            return None;
        }
        let fk = (pz - tz + self.half) * self.inv;
        // In [0, n): the conversion through u32 is the truncation, and cheaper than to usize.
        (0.0..self.n as f64)
            .contains(&fk)
            .then_some(fk as u32 as usize)
    }

    /// Call `f(iz, entry, i·n + j)` for every entry inside the rotated square, voxel column
    /// by column, each column's from its lowest voxel in reach up; stop (returning false) when
    /// `f` returns false.
    #[inline]
    fn each(&self, points: &CellPoints, mut f: impl FnMut(usize, usize, usize) -> bool) -> bool {
        let (t, sn, cs, half, inv, n) = (self.t, self.sn, self.cs, self.half, self.inv, self.n);
        let nf = n as f64;
        let m = &points.meta;
        let (v, o, dims) = (m.voxel_size_m, m.origin_m, m.dims);
        for ix in self.x.0..=self.x.1 {
            for iy in self.y.0..=self.y.1 {
                // Skip a column whose square lies wholly outside the cube's footprint along
                // one of the cube's axes (the bounding box took care of the grid's axes); the
                // margin keeps the test conservative to rounding.
                let (mut lx, mut ly) = (
                    [f64::INFINITY, f64::NEG_INFINITY],
                    [f64::INFINITY, f64::NEG_INFINITY],
                );
                for (cx, cy) in [(0.0, 0.0), (v, 0.0), (0.0, v), (v, v)] {
                    let d = [
                        o[0] + ix as f64 * v + cx - t[0],
                        o[1] + iy as f64 * v + cy - t[1],
                    ];
                    let (a, b) = (cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1]);
                    lx = [lx[0].min(a), lx[1].max(a)];
                    ly = [ly[0].min(b), ly[1].max(b)];
                }
                const MARGIN: f64 = 1e-6;
                if lx[1] < -half - MARGIN
                    || lx[0] > half + MARGIN
                    || ly[1] < -MARGIN
                    || ly[0] > self.size_m + MARGIN
                {
                    continue;
                }
                let base = (ix * dims[1] + iy) * dims[2];
                for iz in self.z.0..=self.z.1 {
                    let (e0, e1) = (
                        points.start[base + iz] as usize,
                        points.start[base + iz + 1] as usize,
                    );
                    for e in e0..e1 {
                        let p = points.pos[e];
                        let d = [f64::from(p[0]) - t[0], f64::from(p[1]) - t[1]];
                        let fi = (cs * d[0] + sn * d[1] + half) * inv;
                        let fj = (-sn * d[0] + cs * d[1]) * inv;
                        if !(0.0..nf).contains(&fi) || !(0.0..nf).contains(&fj) {
                            continue;
                        }
                        // Both in [0, n): through u32 is the truncation, in one instruction.
                        if !f(iz, e, fi as u32 as usize * n + fj as u32 as usize) {
                            return false;
                        }
                    }
                }
            }
        }
        true
    }
}

/// Feature names in the order [`pose_features`] writes them.
pub fn feature_names(cube: &NormalCube) -> Vec<String> {
    let mut v: Vec<String> = crate::core::skeleton::JOINTS
        .iter()
        .map(|j| format!("dist_{j}"))
        .collect();
    v.extend(
        crate::core::skeleton::JOINTS
            .iter()
            .map(|j| format!("coll_{j}")),
    );
    let n = cube.cells();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                for &c in &cube.components {
                    v.push(format!("normal_{i}_{j}_{k}_{}", ["x", "y", "z"][c.min(2)]));
                }
            }
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::affordance::Affordance;

    #[test]
    fn quantise_rounds_as_f32_round_does() {
        let old = |v: f32| (v * 127.0).round().clamp(-127.0, 127.0) as i8;
        // Every 61st f32 up to 4 (and the same negated), the halfway points, and the edges.
        let vs = (0..0x4080_0000u32)
            .step_by(61)
            .map(f32::from_bits)
            .chain((-300..=300).map(|k| (k as f32 + 0.5) / 127.0))
            .chain([
                f32::NAN,
                f32::INFINITY,
                f32::MAX,
                f32::MIN_POSITIVE,
                0.0,
                -0.0,
            ]);
        for v in vs {
            assert_eq!(quantise(v), old(v), "{v:e}");
            assert_eq!(quantise(-v), old(-v), "{:e}", -v);
        }
    }

    /// A 2 m × 2 m × 2 m grid at 0.1 m with a wall at ix = 15 and the floor at iz = 0.
    fn grid() -> Grid {
        let dims = [20, 20, 20];
        let n = 8000;
        let mut occupied = vec![false; n];
        let mut normal = vec![[0.0f32; 3]; n];
        let idx = |x: usize, y: usize, z: usize| (x * 20 + y) * 20 + z;
        for a in 0..20 {
            for b in 0..20 {
                occupied[idx(15, a, b)] = true;
                normal[idx(15, a, b)] = [-1.0, 0.0, 0.0];
                occupied[idx(a, b, 0)] = true;
                normal[idx(a, b, 0)] = [0.0, 0.0, 1.0];
            }
        }
        Grid::from_occupancy(
            0.1,
            [0.0; 3],
            dims,
            occupied,
            normal,
            serde_json::Value::Null,
        )
    }

    /// The naive reference: distance from the joint's voxel centre to every occupied voxel;
    /// outside the grid, the nearest border voxel's plus the distance to that voxel's centre.
    fn naive_dt(g: &Grid, p: [f64; 3]) -> f64 {
        let v: Vec<f64> = (0..3)
            .map(|a| (p[a] / 0.1).floor().clamp(0.0, 19.0))
            .collect();
        let c = [(v[0] + 0.5) * 0.1, (v[1] + 0.5) * 0.1, (v[2] + 0.5) * 0.1];
        let outside: f64 = (0..3)
            .filter(|a| (p[*a] / 0.1).floor() != v[*a])
            .map(|a| (p[a] - c[a]).powi(2))
            .sum::<f64>()
            .sqrt();
        let mut best = f64::INFINITY;
        for k in 0..g.len() {
            if g.occupied[k] {
                let (x, y, z) = (k / 400, (k / 20) % 20, k % 20);
                let o = [
                    (x as f64 + 0.5) * 0.1,
                    (y as f64 + 0.5) * 0.1,
                    (z as f64 + 0.5) * 0.1,
                ];
                best = best.min(
                    ((o[0] - c[0]).powi(2) + (o[1] - c[1]).powi(2) + (o[2] - c[2]).powi(2)).sqrt(),
                );
            }
        }
        best + outside
    }

    #[test]
    fn features_equal_the_naive_reference_including_quarter_turns() {
        let g = grid();
        let s = crate::core::skeleton::builtin(Affordance::STANDING_WORKING).unwrap();
        let cube = NormalCube::default();
        let cells = cube.cell_centres();
        // Mid-room, and at the grid border where the skeleton's limbs leave the grid.
        for (theta, x, y) in [
            (0.0, 1.05, 1.05),
            (std::f64::consts::FRAC_PI_2, 1.05, 1.05),
            (1.0, 1.05, 1.05),
            (std::f64::consts::PI, 1.05, 1.05),
            (std::f64::consts::FRAC_PI_2, 0.05, 1.95),
            (0.0, 0.05, 0.05),
        ] {
            let pose = [x, y, 1.25, theta];
            let mut f = Vec::new();
            pose_features(&g, &s, pose, Lookup::Nearest, &cube, &cells, &mut f);
            assert_eq!(f.len(), 30 + cube.len());
            assert_eq!(feature_names(&cube).len(), f.len());
            let joints = place(&s, pose);
            for (i, j) in joints.iter().enumerate() {
                assert!(
                    (f64::from(f[i]) - naive_dt(&g, *j)).abs() < 1e-5,
                    "θ {theta}: joint {i}"
                );
                let occupied = g
                    .voxel_of(*j)
                    .is_some_and(|v| g.occupied[g.index(v[0], v[1], v[2])]);
                assert_eq!(f[15 + i] == 1.0, occupied, "θ {theta}: joint {i}");
            }
        }
        // θ = π/2: the skeleton faces −x, away from the wall at x = 1.5; at θ = 3π/2 it faces
        // the wall, and the cube's cells on the wall see its normal pointing back at the
        // skeleton: −y in the skeleton frame.
        let mut f = Vec::new();
        pose_features(
            &g,
            &s,
            [1.05, 1.05, 1.25, 1.5 * std::f64::consts::PI],
            Lookup::Nearest,
            &cube,
            &cells,
            &mut f,
        );
        let normals = &f[30..];
        let wall_cells = normals
            .chunks(3)
            .filter(|n| (n[1] + 1.0).abs() < 1e-5)
            .count();
        assert!(wall_cells >= 10, "{wall_cells} cells see the wall");
        assert!(normals.chunks(3).all(|n| n[0].abs() < 1e-5));
        // The hand joints of a standing skeleton facing the wall from 0.45 m are close to it.
        assert!(
            f[11] <= 0.100_01 && f[12] <= 0.100_01,
            "hands {} {}",
            f[11],
            f[12]
        );
    }

    /// The sparse form of dense f32 features: what the shards store.
    fn sparse_of(dense: &[f32]) -> SparseNormals {
        let mut out = SparseNormals::default();
        for (j, v) in dense.iter().enumerate() {
            let q = quantise(*v);
            if q != 0 {
                out.index.push(j as u16);
                out.value.push(q);
            }
        }
        out
    }

    /// The per-heading tables give the per-pose definition's values at every pose of a sweep
    /// (off-lattice origin, random surface normals, every skeleton, the paper's 63 headings and
    /// the demo's 8, the grid border), except at θ = 0, where the paper's cell centres lie on
    /// voxel faces: there the tables put each in the upper voxel.
    #[test]
    fn cube_tables_equal_the_per_pose_definition_over_a_sweep() {
        let dims = [16, 14, 20];
        let n: usize = dims.iter().product();
        let mut rng = crate::core::rng::Rng::new(5);
        let mut occupied = vec![false; n];
        let mut normal = vec![[0.0f32; 3]; n];
        for k in 0..n {
            if rng.unit() < 0.3 {
                occupied[k] = true;
                let v = [rng.normal(), rng.normal(), rng.normal()];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                normal[k] = v.map(|x| (x / l) as f32);
            }
        }
        let origin = [-0.37, 0.21, -0.05];
        let g = Grid::from_occupancy(0.1, origin, dims, occupied, normal, serde_json::Value::Null);
        for (cube, steps, step) in [
            (NormalCube::default(), 63, 0.1),
            (
                NormalCube {
                    size_m: 0.6,
                    cell_m: 0.2,
                    components: vec![0, 2],
                    ..NormalCube::default()
                },
                8,
                std::f64::consts::FRAC_PI_4,
            ),
        ] {
            let cells = cube.cell_centres();
            for a in Affordance::BUILTIN {
                let s = crate::core::skeleton::builtin(a).unwrap();
                let thetas: Vec<f64> = (0..steps).map(|t| f64::from(t) * step).collect();
                let zs: Vec<f64> = [-1.0, 0.0, 1.0]
                    .iter()
                    .map(|l| s.torso_height_m + l * 0.1)
                    .collect();
                let t = CubeTables::new(&g, &s, &cube, &thetas, &zs);
                let (mut same, mut ties) = (0, 0);
                for ix in (0..16u32).step_by(3) {
                    for iy in (0..14u32).step_by(3) {
                        for (li, z) in zs.iter().enumerate() {
                            for (ti, th) in thetas.iter().enumerate() {
                                let pose = [
                                    origin[0] + (f64::from(ix) + 0.5) * 0.1,
                                    origin[1] + (f64::from(iy) + 0.5) * 0.1,
                                    *z,
                                    *th,
                                ];
                                let mut f = Vec::new();
                                pose_features(&g, &s, pose, Lookup::Nearest, &cube, &cells, &mut f);
                                let want = sparse_of(&f[30..]);
                                let mut got = SparseNormals::default();
                                t.voxel_centre(&g, [ix, iy], li, ti, &mut got);
                                if got == want {
                                    same += 1;
                                } else {
                                    assert_eq!(ti, 0, "{a:?} pose {pose:?}");
                                    ties += 1;
                                }
                            }
                        }
                    }
                }
                assert!(
                    same > 500 && ties <= same / 20,
                    "{a:?}: {same} same, {ties} ties"
                );
                eprintln!("{a:?}, {steps} headings: {same} poses equal, {ties} ties at θ = 0");
            }
        }
    }

    #[test]
    fn the_default_source_stays_out_of_the_params_so_keys_do_not_change() {
        let d = serde_json::to_value(NormalCube::default()).unwrap();
        assert_eq!(
            d,
            serde_json::json!({"size_m": 1.0, "cell_m": 0.1, "components": [0, 1, 2]})
        );
        let c: NormalCube = serde_json::from_value(serde_json::json!({
            "size_m": 1.0, "cell_m": 0.1, "components": [0], "source": "cell_points"
        }))
        .unwrap();
        assert_eq!(c.source, NormalSource::CellPoints);
        assert_eq!(serde_json::to_value(&c).unwrap()["source"], "cell_points");
        let e = serde_json::from_value::<NormalCube>(serde_json::json!({
            "size_m": 1.0, "cell_m": 0.1, "components": [0], "source": "points"
        }))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("voxel_centre") && e.contains("cell_points"),
            "{e}"
        );
    }

    /// Points (and their normals) in a grid of 20³ voxels of 10 cm at the origin.
    fn points_in_20_cube(pts: &[[f64; 3]], nrm: &[[f64; 3]]) -> CellPoints {
        let idx = |p: &[f64; 3]| {
            let c = p.map(|x| ((x / 0.1) as usize).min(19));
            (c[0] * 20 + c[1]) * 20 + c[2]
        };
        CellPoints::build(
            pts,
            nrm,
            &|i| Some(idx(&pts[i])),
            0.1,
            [0.0; 3],
            [20; 3],
            0.0,
        )
    }

    /// Binning the z levels of a column together gives each level the bits it gets alone:
    /// random weighted points in a 2 m grid, poses at three heights a voxel apart (and one
    /// out of reach), headings including the quarter turns, cube cells on voxel faces.
    #[test]
    fn cell_points_of_several_heights_are_each_heights_own_bits() {
        use crate::core::rng::Rng;
        let mut rng = Rng::new(4);
        let (mut pts, mut nrm) = (vec![], vec![]);
        for i in 0..6000 {
            // A sixth of them on the heights of cell faces (to rounding), where the stack of
            // the three heights' cells and each height's own arithmetic may disagree.
            let z = if i % 6 == 0 {
                f64::from(rng.int(0, 19)) * 0.1
            } else {
                rng.range(0.0, 2.0)
            };
            pts.push([rng.range(0.0, 2.0), rng.range(0.0, 2.0), z]);
            let n = [rng.normal(), rng.normal(), rng.normal()];
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-9);
            nrm.push(n.map(|x| x / l));
        }
        let mut cp = points_in_20_cube(&pts, &nrm);
        for w in cp.weight.iter_mut() {
            *w = rng.int(1, 4);
        }
        let s = crate::core::skeleton::builtin(Affordance::SITTING_WORKING).unwrap();
        let mut sampler = CellNormals::new(&cp);
        for cube in [
            NormalCube {
                size_m: 1.0,
                cell_m: 0.1,
                components: vec![0, 1, 2],
                source: NormalSource::CellPoints,
            },
            NormalCube {
                size_m: 0.6,
                cell_m: 0.2,
                components: vec![2],
                source: NormalSource::CellPoints,
            },
        ] {
            let mut stored = 0;
            let stacked = sampler.stacked;
            for (x, y) in [(0.55, 0.65), (1.05, 1.25), (1.85, 0.15)] {
                for theta in [
                    0.0,
                    0.1,
                    std::f64::consts::FRAC_PI_2,
                    2.0,
                    std::f64::consts::PI,
                ] {
                    let zs = [0.5, 0.6, 0.7, 3.5];
                    let pose = [x, y, 0.0, theta];
                    let mut together = vec![SparseNormals::default(); zs.len()];
                    sampler.sparse_heights(&s, pose, &zs, &cube, &mut together);
                    for (z, got) in zs.iter().zip(&together) {
                        let mut alone = SparseNormals::default();
                        sampler.sparse(&s, [x, y, *z, theta], &cube, &mut alone);
                        assert_eq!(*got, alone, "({x}, {y}, {z}, {theta})");
                        stored += alone.len();
                    }
                    assert!(together[3].is_empty(), "out of reach");
                }
            }
            assert!(stored > 100, "{stored} values");
            // Cells of a voxel: the heights share one stack of cells (where every point
            // agrees); cells of two voxels: never.
            let shared = sampler.stacked - stacked;
            if cube.cell_m == 0.1 {
                assert!(shared > 0, "the stack was never used");
            } else {
                assert_eq!(shared, 0);
            }
        }
    }

    /// A wall of points facing the skeleton: the cells on it see the wall's normal pointing
    /// back at the skeleton (−y in its frame), weighted by each entry's count, whatever θ.
    #[test]
    fn cell_points_average_weighted_entries_in_the_skeleton_frame() {
        let g = grid();
        let s = crate::core::skeleton::builtin(Affordance::STANDING_WORKING).unwrap();
        let cube = NormalCube {
            size_m: 0.6,
            cell_m: 0.2,
            components: vec![0, 1, 2],
            source: NormalSource::CellPoints,
        };
        // Points on the plane x = 1.5 (facing −x), one merged entry of 3 points with a
        // tilted normal among them.
        let (mut pts, mut nrm, mut w) = (vec![], vec![], vec![]);
        for a in 0..40 {
            for b in 0..40 {
                pts.push([
                    1.5f64,
                    0.5 + 0.025 * f64::from(a),
                    0.6 + 0.025 * f64::from(b),
                ]);
                nrm.push([-1.0f64, 0.0, 0.0]);
                w.push(1u32);
            }
        }
        pts.push([1.5, 1.11, 1.21]);
        nrm.push([-0.6, 0.0, 0.8]);
        w.push(3);
        let mut cp = points_in_20_cube(&pts, &nrm);
        // Give the tilted entry its weight of 3 (as a merge would).
        let tilted = cp.pos.iter().position(|p| p[1] == 1.11).unwrap();
        cp.weight[tilted] = w[w.len() - 1];
        let mut sampler = CellNormals::new(&cp);
        for theta in [0.0f64, 0.3] {
            // Facing +x (the skeleton's y axis is its forward direction, R_z(θ) of +y):
            // θ = −π/2 + small turns keep the wall in front of the torso.
            let pose = [1.2, 1.05, 1.25, -std::f64::consts::FRAC_PI_2 + theta];
            let mut f = Vec::new();
            sampler.pose_features(&g, &s, pose, Lookup::Nearest, &cube, &mut f);
            let mut fv = Vec::new();
            pose_features(
                &g,
                &s,
                pose,
                Lookup::Nearest,
                &cube,
                &cube.cell_centres(),
                &mut fv,
            );
            assert_eq!(f[..30], fv[..30], "distances and collisions are shared");
            assert_eq!(f.len(), 30 + 27 * 3);
            // Brute force over the entries, weighted.
            let (sn, cs) = pose[3].sin_cos();
            let torso = place(&s, pose)[2];
            let mut sum = [[0.0f64; 3]; 27];
            let mut cnt = [0.0f64; 27];
            for e in 0..cp.len() {
                let d: Vec<f64> = (0..3).map(|a| f64::from(cp.pos[e][a]) - torso[a]).collect();
                let l = [cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]];
                let c = [
                    ((l[0] + 0.3) / 0.2).floor(),
                    (l[1] / 0.2).floor(),
                    ((l[2] + 0.3) / 0.2).floor(),
                ];
                if c.iter().all(|x| (0.0..3.0).contains(x)) {
                    let k = (c[0] as usize * 3 + c[1] as usize) * 3 + c[2] as usize;
                    let wt = f64::from(cp.weight[e]);
                    cnt[k] += wt;
                    for (acc, x) in sum[k].iter_mut().zip(cp.normal[e]) {
                        *acc += wt * f64::from(x);
                    }
                }
            }
            let mut on_wall = 0;
            for k in 0..27 {
                let m = if cnt[k] > 0.0 {
                    sum[k].map(|x| x / cnt[k])
                } else {
                    [0.0; 3]
                };
                let local = [cs * m[0] + sn * m[1], -sn * m[0] + cs * m[1], m[2]];
                for a in 0..3 {
                    assert!(
                        (f64::from(f[30 + 3 * k + a]) - local[a]).abs() < 1e-6,
                        "θ {theta} cell {k}"
                    );
                }
                if cnt[k] > 0.0 {
                    on_wall += 1;
                    assert!(local[1] < -0.5, "θ {theta} cell {k}: {local:?}");
                }
            }
            assert!(on_wall >= 6, "{on_wall} cells on the wall");
        }
        // The scratch sums are left clean: a pose with nothing in reach gives zeros.
        let mut f = Vec::new();
        sampler.pose_features(
            &g,
            &s,
            [0.3, 0.3, 1.25, 0.0],
            Lookup::Nearest,
            &cube,
            &mut f,
        );
        assert!(f[30..].iter().all(|x| *x == 0.0));
    }

    #[test]
    fn trilinear_agrees_at_voxel_centres_and_interpolates_between() {
        let g = grid();
        let c = [0.55, 0.55, 0.55];
        assert!((dt(&g, c, Lookup::Trilinear) - dt(&g, c, Lookup::Nearest)).abs() < 1e-6);
        let a = dt(&g, [0.55, 0.55, 0.55], Lookup::Nearest);
        let b = dt(&g, [0.55, 0.55, 0.65], Lookup::Nearest);
        let mid = dt(&g, [0.55, 0.55, 0.60], Lookup::Trilinear);
        assert!((mid - (a + b) / 2.0).abs() < 1e-6);
        // Near the border, lookups fall back to the documented out-of-grid rule.
        assert!(
            dt(&g, [-0.5, 1.0, 1.0], Lookup::Trilinear)
                > dt(&g, [0.05, 1.0, 1.0], Lookup::Trilinear)
        );
    }
}
