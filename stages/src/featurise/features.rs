//! Per-pose features (first paper, section III.C): a skeleton placed at g = (x, y, z, θ) by
//! H_w = t + R_z(θ)·H_l (second paper, eq. 3) gives
//! - distance features d_i = DT(H_w,i) (eq. 2), by nearest-voxel or trilinear lookup;
//! - collision features c_i = OC(H_w,i) ∈ {0, 1} (eq. 3);
//! - normal features: a cube in front of the torso, in the skeleton's frame, split into
//!   cells; each cell holds the mean surface normal of the voxel at its centre, rotated into
//!   the skeleton's frame (zero where empty).
//!
//! Coordinates are the grid's floor-aligned frame.

use serde::{Deserialize, Serialize};

use super::skeleton::Skeleton;
use crate::voxelise::grid::Grid;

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
}

impl Default for NormalCube {
    fn default() -> Self {
        Self {
            size_m: 1.0,
            cell_m: 0.1,
            components: vec![0, 1, 2],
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

/// A skeleton placed at a pose: joint positions in the grid frame.
pub fn place(s: &Skeleton, pose: [f64; 4]) -> [[f64; 3]; 15] {
    let (sn, cs) = pose[3].sin_cos();
    let mut out = [[0.0; 3]; 15];
    for (o, j) in out.iter_mut().zip(&s.joints) {
        *o = [
            pose[0] + cs * j[0] - sn * j[1],
            pose[1] + sn * j[0] + cs * j[1],
            pose[2] + j[2],
        ];
    }
    out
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
/// normal cube's values.
pub fn pose_features(
    grid: &Grid,
    s: &Skeleton,
    pose: [f64; 4],
    lookup: Lookup,
    cube: &NormalCube,
    cube_cells: &[[f64; 3]],
    out: &mut Vec<f32>,
) {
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
        // Into the skeleton frame: R_z(−θ).
        let (nx, ny) = (f64::from(n[0]), f64::from(n[1]));
        let local = [cs * nx + sn * ny, -sn * nx + cs * ny, f64::from(n[2])];
        for &k in &cube.components {
            out.push(local[k] as f32);
        }
    }
}

/// Feature names in the order [`pose_features`] writes them.
pub fn feature_names(cube: &NormalCube) -> Vec<String> {
    let mut v: Vec<String> = super::skeleton::JOINTS
        .iter()
        .map(|j| format!("dist_{j}"))
        .collect();
    v.extend(super::skeleton::JOINTS.iter().map(|j| format!("coll_{j}")));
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
    use crate::synth::room::Affordance;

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
        let s = crate::featurise::skeleton::builtin(Affordance::StandingWorking);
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
