//! The planning core of the affordance-driven object search (the object-search paper, eqs.
//! 8–11), free of I/O: the robot–human relationship, the viewpoint likelihood over free-space
//! poses, viewpoint selection, shortest collision-free paths on the grid and the
//! nearest-neighbour tour, and a lawn-mower baseline.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::{PI, TAU};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::core::geom::wrap;

/// The robot pose distribution in a skeleton's frame (x right, y forward, θ relative to the
/// skeleton's heading): R_s ~ N(μ_s, Σ_s), Σ_s diagonal (eq. 8; z is the camera height, fixed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotRelation {
    /// μ_s: (x, y, θ) in the skeleton's frame.
    pub mean: [f64; 3],
    /// Standard deviations of (x, y, θ).
    pub sigma: [f64; 3],
}

impl Default for RobotRelation {
    /// Behind the person's shoulder looking where they look: 0.9 m behind (−y), facing the same
    /// way (θ = 0), so the camera sees the desk and what is on it.
    fn default() -> Self {
        Self {
            mean: [0.0, -0.9, 0.0],
            sigma: [0.35, 0.35, 0.4],
        }
    }
}

impl RobotRelation {
    /// Fit μ and σ (diagonal) to example viewing poses given in the skeleton's frame.
    ///
    /// # Errors
    /// With fewer than two examples.
    pub fn fit(examples: &[[f64; 3]]) -> Result<Self, String> {
        if examples.len() < 2 {
            return Err(format!(
                "needs at least two example viewing poses, got {}",
                examples.len()
            ));
        }
        let n = examples.len() as f64;
        let mut mean = [0.0; 3];
        for e in examples {
            for k in 0..2 {
                mean[k] += e[k] / n;
            }
        }
        // Circular mean for θ.
        let (s, c) = examples
            .iter()
            .fold((0.0, 0.0), |(s, c), e| (s + e[2].sin(), c + e[2].cos()));
        mean[2] = s.atan2(c);
        let mut var = [0.0; 3];
        for e in examples {
            var[0] += (e[0] - mean[0]).powi(2) / n;
            var[1] += (e[1] - mean[1]).powi(2) / n;
            var[2] += wrap(e[2] - mean[2]).powi(2) / n;
        }
        Ok(Self {
            mean,
            sigma: var.map(|v| v.sqrt().max(0.05)),
        })
    }
    /// The world distribution for a skeleton at (x, y, θ): mean η_k = (x, y) + B(θ)·(μx, μy),
    /// θ + μθ, and the rotated covariance B Σ Bᵀ (eqs. 9–10), as (mean, inverse 2×2, det, σθ).
    pub fn world(&self, x: f64, y: f64, theta: f64) -> WorldGaussian {
        let (s, c) = theta.sin_cos();
        let mx = x + c * self.mean[0] - s * self.mean[1];
        let my = y + s * self.mean[0] + c * self.mean[1];
        let (a, b) = (self.sigma[0].powi(2), self.sigma[1].powi(2));
        // B diag(a, b) Bᵀ.
        let sxx = c * c * a + s * s * b;
        let syy = s * s * a + c * c * b;
        let sxy = c * s * (a - b);
        let det = sxx * syy - sxy * sxy;
        WorldGaussian {
            mean: [mx, my, theta + self.mean[2]],
            inv: [syy / det, -sxy / det, sxx / det],
            norm: 1.0 / (2.0 * PI * det.sqrt() * (TAU).sqrt() * self.sigma[2]),
            sigma_theta: self.sigma[2],
        }
    }
}

/// One skeleton's robot-pose Gaussian in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldGaussian {
    /// (x, y, θ).
    pub mean: [f64; 3],
    /// Inverse covariance of (x, y): (xx, xy, yy).
    pub inv: [f64; 3],
    /// The normalising constant of the 3-D density.
    pub norm: f64,
    /// σ of θ.
    pub sigma_theta: f64,
}

impl WorldGaussian {
    /// The density at (x, y, θ) (θ difference wrapped to (−π, π]).
    pub fn density(&self, x: f64, y: f64, theta: f64) -> f64 {
        let (dx, dy) = (x - self.mean[0], y - self.mean[1]);
        let dt = wrap(theta - self.mean[2]) / self.sigma_theta;
        let q =
            self.inv[0] * dx * dx + 2.0 * self.inv[1] * dx * dy + self.inv[2] * dy * dy + dt * dt;
        self.norm * (-0.5 * q).exp()
    }
}

/// A 2-D free-space grid (x, y cells of the voxel grid).
#[derive(Debug, Clone)]
pub struct FreeMap {
    /// (nx, ny).
    pub dims: [usize; 2],
    /// Cell size, metres.
    pub cell_m: f64,
    /// Origin (x, y) of cell (0, 0)'s corner.
    pub origin: [f64; 2],
    /// Whether the robot's footprint fits centred on the cell.
    pub free: Vec<bool>,
}

impl FreeMap {
    /// Centre of cell k.
    pub fn centre(&self, k: usize) -> [f64; 2] {
        let (ix, iy) = (k / self.dims[1], k % self.dims[1]);
        [
            self.origin[0] + (ix as f64 + 0.5) * self.cell_m,
            self.origin[1] + (iy as f64 + 0.5) * self.cell_m,
        ]
    }
    /// The free cell nearest to (x, y).
    pub fn nearest_free(&self, p: [f64; 2]) -> Option<usize> {
        (0..self.free.len())
            .filter(|&k| self.free[k])
            .min_by(|&a, &b| {
                let (ca, cb) = (self.centre(a), self.centre(b));
                let da = (ca[0] - p[0]).powi(2) + (ca[1] - p[1]).powi(2);
                let db = (cb[0] - p[0]).powi(2) + (cb[1] - p[1]).powi(2);
                da.total_cmp(&db).then(a.cmp(&b))
            })
    }
    /// Keep only the free cells connected (8-connected, no corner cutting) to the largest
    /// connected free region, and return the free cell of that region nearest to `p`: the
    /// robot can only stand where it can drive to.
    pub fn keep_largest_region(&mut self, p: [f64; 2]) -> Option<usize> {
        let n = self.free.len();
        let mut label = vec![usize::MAX; n];
        let mut sizes = Vec::new();
        for k in 0..n {
            if !self.free[k] || label[k] != usize::MAX {
                continue;
            }
            let (dist, _) = self.dijkstra(k);
            let id = sizes.len();
            let mut size = 0;
            for (j, d) in dist.iter().enumerate() {
                if d.is_finite() {
                    label[j] = id;
                    size += 1;
                }
            }
            sizes.push(size);
        }
        let best = (0..sizes.len()).max_by_key(|&i| (sizes[i], std::cmp::Reverse(i)))?;
        for (f, l) in self.free.iter_mut().zip(&label) {
            *f = *f && *l == best;
        }
        self.nearest_free(p)
    }
    /// Shortest 8-connected path lengths (metres) from `src` over free cells (∞ where
    /// unreachable), and each cell's predecessor.
    pub fn dijkstra(&self, src: usize) -> (Vec<f64>, Vec<usize>) {
        let n = self.free.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut prev = vec![usize::MAX; n];
        #[derive(PartialEq)]
        struct Item(f64, usize);
        impl Eq for Item {}
        impl PartialOrd for Item {
            fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
                Some(self.cmp(o))
            }
        }
        impl Ord for Item {
            fn cmp(&self, o: &Self) -> Ordering {
                o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
            }
        }
        if src >= n || !self.free[src] {
            return (dist, prev);
        }
        dist[src] = 0.0;
        let mut heap = BinaryHeap::from([Item(0.0, src)]);
        let ny = self.dims[1] as isize;
        let nx = self.dims[0] as isize;
        while let Some(Item(d, k)) = heap.pop() {
            if d > dist[k] {
                continue;
            }
            let (ix, iy) = ((k / self.dims[1]) as isize, (k % self.dims[1]) as isize);
            for (dx, dy) in [
                (-1, 0),
                (1, 0),
                (0, -1),
                (0, 1),
                (-1, -1),
                (-1, 1),
                (1, -1),
                (1, 1),
            ] {
                let (jx, jy) = (ix + dx, iy + dy);
                if jx < 0 || jy < 0 || jx >= nx || jy >= ny {
                    continue;
                }
                let j = (jx * ny + jy) as usize;
                if !self.free[j] {
                    continue;
                }
                // No corner cutting past an obstacle.
                if dx != 0 && dy != 0 {
                    let a = (ix + dx) * ny + iy;
                    let b = ix * ny + iy + dy;
                    if !self.free[a as usize] || !self.free[b as usize] {
                        continue;
                    }
                }
                let step = if dx != 0 && dy != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                } * self.cell_m;
                let nd = d + step;
                if nd < dist[j] {
                    dist[j] = nd;
                    prev[j] = k;
                    heap.push(Item(nd, j));
                }
            }
        }
        (dist, prev)
    }
}

/// A candidate robot pose and its likelihood P(z | Y_j).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Viewpoint {
    /// The free cell.
    pub cell: usize,
    /// (x, y), metres (grid frame).
    pub xy: [f64; 2],
    /// Heading: the camera looks along (−sin θ, cos θ), the skeleton convention.
    pub theta: f64,
    /// P(z | Y_j), unnormalised (eq. 11).
    pub likelihood: f64,
}

/// eq. 11 at every free cell × heading: Σ_k P(A_k) N(Y_j; η_k). Returns, per cell, the best
/// heading's (likelihood, θ) — (0, 0) on occupied cells.
pub fn viewpoint_likelihood(
    map: &FreeMap,
    skeletons: &[([f64; 3], f64)],
    rel: &RobotRelation,
    headings: usize,
) -> Vec<(f64, f64)> {
    let gs: Vec<(WorldGaussian, f64)> = skeletons
        .iter()
        .map(|(p, w)| (rel.world(p[0], p[1], p[2]), *w))
        .collect();
    (0..map.free.len())
        .into_par_iter()
        .map(|k| {
            if !map.free[k] {
                return (0.0, 0.0);
            }
            let c = map.centre(k);
            let mut best = (0.0, 0.0);
            for h in 0..headings {
                let th = TAU * h as f64 / headings as f64;
                let l: f64 = gs.iter().map(|(g, w)| w * g.density(c[0], c[1], th)).sum();
                if l > best.0 {
                    best = (l, th);
                }
            }
            best
        })
        .collect()
}

/// Local maxima of the per-cell likelihood with non-maximum suppression: the best first,
/// dropping any within `radius` of a kept one, at most `budget`.
pub fn select_viewpoints(
    map: &FreeMap,
    lik: &[(f64, f64)],
    radius: f64,
    budget: usize,
) -> Vec<Viewpoint> {
    let mut order: Vec<usize> = (0..lik.len()).filter(|&k| lik[k].0 > 0.0).collect();
    order.sort_unstable_by(|&a, &b| lik[b].0.total_cmp(&lik[a].0).then(a.cmp(&b)));
    let mut out: Vec<Viewpoint> = Vec::new();
    for k in order {
        if out.len() >= budget {
            break;
        }
        let c = map.centre(k);
        if out
            .iter()
            .all(|v| (v.xy[0] - c[0]).hypot(v.xy[1] - c[1]) > radius)
        {
            out.push(Viewpoint {
                cell: k,
                xy: c,
                theta: lik[k].1,
                likelihood: lik[k].0,
            });
        }
    }
    out
}

/// A tour: viewpoints in visiting order, the path (cell centres) and its length.
#[derive(Debug, Clone, Default)]
pub struct Tour {
    /// Indices into the viewpoint list, in visiting order.
    pub order: Vec<usize>,
    /// Path length to each visited viewpoint from the previous stop, metres.
    pub legs_m: Vec<f64>,
    /// The path through every stop, cell centres.
    pub path: Vec<[f64; 2]>,
    /// Viewpoints that cannot be reached from the start.
    pub unreachable: Vec<usize>,
}

impl Tour {
    /// Total length, metres.
    pub fn length_m(&self) -> f64 {
        self.legs_m.iter().sum()
    }
}

fn walk_back(prev: &[usize], from: usize, to: usize) -> Vec<usize> {
    let mut p = vec![to];
    let mut k = to;
    while k != from && prev[k] != usize::MAX {
        k = prev[k];
        p.push(k);
    }
    p.reverse();
    p
}

/// Nearest-neighbour travelling-salesman heuristic over shortest collision-free path lengths,
/// from cell `start`. `fixed_order` visits the viewpoints in the given order instead (the
/// baseline sweep).
pub fn tour(map: &FreeMap, start: usize, vps: &[Viewpoint], fixed_order: bool) -> Tour {
    let mut t = Tour::default();
    let mut at = start;
    let mut left: Vec<usize> = (0..vps.len()).collect();
    t.path.push(map.centre(start));
    while !left.is_empty() {
        let (dist, prev) = map.dijkstra(at);
        let pick = if fixed_order {
            Some(0)
        } else {
            (0..left.len())
                .filter(|&i| dist[vps[left[i]].cell].is_finite())
                .min_by(|&a, &b| {
                    dist[vps[left[a]].cell]
                        .total_cmp(&dist[vps[left[b]].cell])
                        .then(left[a].cmp(&left[b]))
                })
        };
        let Some(i) = pick else {
            t.unreachable.append(&mut left);
            break;
        };
        let v = left.remove(i);
        let d = dist[vps[v].cell];
        if !d.is_finite() {
            t.unreachable.push(v);
            continue;
        }
        for k in walk_back(&prev, at, vps[v].cell).into_iter().skip(1) {
            t.path.push(map.centre(k));
        }
        t.order.push(v);
        t.legs_m.push(d);
        at = vps[v].cell;
    }
    t
}

/// The baseline: a lawn-mower sweep over the free space, rows `spacing` apart, with the same
/// number of snaps, evenly spread along the sweep; each snap faces the room's centre.
pub fn sweep(map: &FreeMap, spacing: f64, budget: usize) -> Vec<Viewpoint> {
    let step = ((spacing / map.cell_m).round() as usize).max(1);
    let mut seq = Vec::new();
    for (r, ix) in (step / 2..map.dims[0]).step_by(step).enumerate() {
        let mut row: Vec<usize> = (0..map.dims[1])
            .map(|iy| ix * map.dims[1] + iy)
            .filter(|&k| map.free[k])
            .collect();
        if r % 2 == 1 {
            row.reverse();
        }
        seq.extend(row);
    }
    if seq.is_empty() || budget == 0 {
        return vec![];
    }
    let centre = [
        map.origin[0] + map.dims[0] as f64 * map.cell_m / 2.0,
        map.origin[1] + map.dims[1] as f64 * map.cell_m / 2.0,
    ];
    let n = budget.min(seq.len());
    (0..n)
        .map(|i| {
            let k = seq[(i * seq.len()) / n + seq.len() / (2 * n)];
            let c = map.centre(k);
            Viewpoint {
                cell: k,
                xy: c,
                theta: crate::core::geom::theta_facing(centre[0] - c[0], centre[1] - c[1]),
                likelihood: 0.0,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open(nx: usize, ny: usize) -> FreeMap {
        FreeMap {
            dims: [nx, ny],
            cell_m: 0.1,
            origin: [0.0, 0.0],
            free: vec![true; nx * ny],
        }
    }

    #[test]
    fn the_relation_rotates_with_the_skeleton() {
        let rel = RobotRelation::default();
        // A skeleton at the origin facing +y (θ = 0): the robot 0.9 m behind, at (0, −0.9).
        let g = rel.world(0.0, 0.0, 0.0);
        assert!((g.mean[0]).abs() < 1e-12 && (g.mean[1] + 0.9).abs() < 1e-12);
        // Facing −x (θ = π/2, the skeleton convention): behind is +x.
        let g = rel.world(1.0, 2.0, PI / 2.0);
        assert!(
            (g.mean[0] - 1.9).abs() < 1e-12 && (g.mean[1] - 2.0).abs() < 1e-12,
            "{:?}",
            g.mean
        );
        assert!(g.density(1.9, 2.0, PI / 2.0) > g.density(1.9, 2.5, PI / 2.0));
        assert!(g.density(1.9, 2.0, PI / 2.0) > g.density(1.9, 2.0, PI / 2.0 + 1.0));
        // Fitting recovers a relation from its examples.
        let ex = [[0.1, -1.0, 0.1], [-0.1, -0.8, -0.1], [0.0, -0.9, 0.0]];
        let f = RobotRelation::fit(&ex).unwrap();
        assert!((f.mean[1] + 0.9).abs() < 1e-12 && f.mean[2].abs() < 1e-12);
        assert!(RobotRelation::fit(&ex[..1]).is_err());
    }

    #[test]
    fn paths_go_around_walls_and_the_tour_is_nearest_first() {
        // A 20 × 20 room with a wall at ix = 10 except a gap at iy = 18.
        let mut m = open(20, 20);
        for iy in 0..18 {
            m.free[10 * 20 + iy] = false;
        }
        let (d, _) = m.dijkstra(5 * 20 + 5);
        let straight = 1.0; // 10 cells × 0.1 m
        assert!(
            d[15 * 20 + 5] > straight + 1.0,
            "went through the wall: {}",
            d[15 * 20 + 5]
        );
        let vps: Vec<Viewpoint> = [2 * 20 + 5, 15 * 20 + 5, 6 * 20 + 5]
            .iter()
            .map(|&k| Viewpoint {
                cell: k,
                xy: m.centre(k),
                theta: 0.0,
                likelihood: 1.0,
            })
            .collect();
        let t = tour(&m, 5 * 20 + 5, &vps, false);
        assert_eq!(t.order, vec![2, 0, 1]);
        assert!((t.legs_m[0] - 0.1).abs() < 1e-9);
        assert!((t.length_m() - t.legs_m.iter().sum::<f64>()).abs() < 1e-12);
        // The largest region is kept; the start is its cell nearest the point asked for.
        let mut m2 = m.clone();
        m2.free[10 * 20 + 18] = false;
        m2.free[10 * 20 + 19] = false;
        m2.free[..9 * 20].iter_mut().for_each(|f| *f = false); // left part: ix 9 only
        let s = m2.keep_largest_region([0.0, 0.0]).unwrap();
        assert!(s / 20 > 10, "start {s} not in the large right part");
        assert!(m2.free.iter().enumerate().all(|(k, f)| !f || k / 20 > 10));
        // An unreachable viewpoint is reported, not silently dropped.
        m.free[10 * 20 + 18] = false;
        m.free[10 * 20 + 19] = false;
        let t = tour(&m, 5 * 20 + 5, &vps, false);
        assert_eq!(t.unreachable, vec![1]);
    }

    #[test]
    fn viewpoints_peak_behind_the_skeletons_and_nms_spreads_them() {
        let m = open(40, 40);
        // Two skeletons facing +y at (1, 3) and (3, 3).
        let sk = [([1.0, 3.0, 0.0], 1.0), ([3.0, 3.0, 0.0], 1.0)];
        let lik = viewpoint_likelihood(&m, &sk, &RobotRelation::default(), 16);
        let v = select_viewpoints(&m, &lik, 0.8, 5);
        assert!(v.len() >= 2);
        for p in &v[..2] {
            assert!((p.xy[1] - 2.1).abs() < 0.15, "{p:?}");
            assert!(wrap(p.theta).abs() < 0.4, "{p:?}");
        }
        for i in 0..v.len() {
            for j in 0..i {
                assert!((v[i].xy[0] - v[j].xy[0]).hypot(v[i].xy[1] - v[j].xy[1]) > 0.8);
            }
        }
        let s = sweep(&m, 1.0, 6);
        assert_eq!(s.len(), 6);
    }
}
