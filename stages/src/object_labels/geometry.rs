//! The geometry the rules read off an object's points: the local floor, an object's support
//! surface and its oriented footprint, the free floor around it, and the axis-aligned boxes
//! that cover an oriented rectangle from inside.

use std::collections::{BTreeMap, HashMap};

/// Side of the floor model's cells, metres.
pub const FLOOR_CELL_M: f64 = 0.5;
/// Side of the free-floor grid's cells, metres.
pub const FREE_CELL_M: f64 = 0.1;

fn cell(x: f64, y: f64, s: f64) -> (i64, i64) {
    ((x / s).floor() as i64, (y / s).floor() as i64)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The floor's height under each place: the median height of the floor points in each cell,
/// the nearest cell's within 2 m, else the median of all floor points.
#[derive(Debug, Clone)]
pub struct Floor {
    cells: HashMap<(i64, i64), f64>,
    /// The median of every floor point.
    pub global: f64,
}

impl Floor {
    /// From the floor points' positions (at least one).
    pub fn new(points: &[[f64; 3]]) -> Self {
        let mut by: BTreeMap<(i64, i64), Vec<f64>> = BTreeMap::new();
        for p in points {
            by.entry(cell(p[0], p[1], FLOOR_CELL_M))
                .or_default()
                .push(p[2]);
        }
        let mut all: Vec<f64> = points.iter().map(|p| p[2]).collect();
        let global = if all.is_empty() {
            0.0
        } else {
            median(&mut all)
        };
        Self {
            cells: by
                .into_iter()
                .map(|(k, mut v)| (k, median(&mut v)))
                .collect(),
            global,
        }
    }
    /// The floor's height at (x, y).
    pub fn at(&self, x: f64, y: f64) -> f64 {
        let (cx, cy) = cell(x, y, FLOOR_CELL_M);
        for r in 0..=4i64 {
            let mut best: Option<(f64, f64)> = None;
            for dx in -r..=r {
                for dy in -r..=r {
                    if dx.abs().max(dy.abs()) != r {
                        continue;
                    }
                    if let Some(&z) = self.cells.get(&(cx + dx, cy + dy)) {
                        let d = (dx * dx + dy * dy) as f64;
                        if best.is_none_or(|(bd, _)| d < bd) {
                            best = Some((d, z));
                        }
                    }
                }
            }
            if let Some((_, z)) = best {
                return z;
            }
        }
        self.global
    }
}

/// The mean of 2-D points and the unit direction of their largest spread (the principal axis
/// of their covariance); the x axis for fewer than two points.
pub fn principal_axis(points: impl Iterator<Item = [f64; 2]> + Clone) -> ([f64; 2], [f64; 2]) {
    let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for p in points.clone() {
        n += 1.0;
        sx += p[0];
        sy += p[1];
    }
    if n == 0.0 {
        return ([0.0, 0.0], [1.0, 0.0]);
    }
    let m = [sx / n, sy / n];
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - m[0], p[1] - m[1]);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    let phi = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    (m, [phi.cos(), phi.sin()])
}

/// The value at fraction `f` of sorted, non-empty `v` (nearest rank).
pub fn quantile(v: &[f64], f: f64) -> f64 {
    v[((v.len() - 1) as f64 * f).round() as usize]
}

/// A horizontal surface of an object and its oriented footprint.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    /// Height above the local floor, metres.
    pub height: f64,
    /// The local floor's height under it.
    pub floor: f64,
    /// Centre of the footprint.
    pub centre: [f64; 2],
    /// Unit major axis; the minor is its left normal.
    pub u: [f64; 2],
    /// Half extents along u and along the minor axis.
    pub half: [f64; 2],
    /// Points in the surface's layer.
    pub points: usize,
}

impl Surface {
    /// The minor axis.
    pub fn v(&self) -> [f64; 2] {
        [-self.u[1], self.u[0]]
    }
    /// `p` in the footprint's frame.
    pub fn local(&self, p: [f64; 2]) -> [f64; 2] {
        let d = [p[0] - self.centre[0], p[1] - self.centre[1]];
        let v = self.v();
        [
            d[0] * self.u[0] + d[1] * self.u[1],
            d[0] * v[0] + d[1] * v[1],
        ]
    }
    /// The world point of local coordinates.
    pub fn world(&self, l: [f64; 2]) -> [f64; 2] {
        let v = self.v();
        [
            self.centre[0] + l[0] * self.u[0] + l[1] * v[0],
            self.centre[1] + l[0] * self.u[1] + l[1] * v[1],
        ]
    }
    /// The footprint's point nearest `p` and its distance.
    pub fn nearest(&self, p: [f64; 2]) -> ([f64; 2], f64) {
        let l = self.local(p);
        let c = [
            l[0].clamp(-self.half[0], self.half[0]),
            l[1].clamp(-self.half[1], self.half[1]),
        ];
        let q = self.world(c);
        (q, ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
    }
}

/// Points in the densest horizontal layer this thick, metres, make a surface.
pub const LAYER_M: f64 = 0.06;
/// The fewest points a surface layer may have.
pub const MIN_SURFACE_POINTS: usize = 20;

/// The support surface of an object (its points `pts`, the floor under it `floor`): the
/// densest [`LAYER_M`] layer of its points whose height above the floor lies in `band`; its
/// height is the median of the layer, its footprint the layer's principal axes with the 2nd
/// and 98th percentiles as extents. `None` when no layer has [`MIN_SURFACE_POINTS`].
pub fn surface(pts: &[[f64; 3]], floor: f64, band: [f64; 2]) -> Option<Surface> {
    let bin = 0.01;
    let nb = ((band[1] - band[0]) / bin).ceil().max(1.0) as usize;
    let mut hist = vec![0usize; nb];
    for p in pts {
        let h = p[2] - floor;
        if h >= band[0] && h < band[1] {
            hist[(((h - band[0]) / bin) as usize).min(nb - 1)] += 1;
        }
    }
    let w = ((LAYER_M / bin).round() as usize).clamp(1, nb);
    let (best, count) = (0..=nb - w)
        .map(|s| (s, hist[s..s + w].iter().sum::<usize>()))
        .max_by_key(|&(s, c)| (c, usize::MAX - s))?;
    if count < MIN_SURFACE_POINTS {
        return None;
    }
    let lo = band[0] + best as f64 * bin;
    let hi = lo + w as f64 * bin;
    let layer: Vec<[f64; 3]> = pts
        .iter()
        .filter(|p| (lo..hi).contains(&(p[2] - floor)))
        .copied()
        .collect();
    let mut hs: Vec<f64> = layer.iter().map(|p| p[2] - floor).collect();
    let height = median(&mut hs);
    let ([mx, my], u) = principal_axis(layer.iter().map(|p| [p[0], p[1]]));
    let v = [-u[1], u[0]];
    let mut a: Vec<f64> = layer
        .iter()
        .map(|p| (p[0] - mx) * u[0] + (p[1] - my) * u[1])
        .collect();
    let mut b: Vec<f64> = layer
        .iter()
        .map(|p| (p[0] - mx) * v[0] + (p[1] - my) * v[1])
        .collect();
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let q = quantile;
    let (a0, a1, b0, b1) = (q(&a, 0.02), q(&a, 0.98), q(&b, 0.02), q(&b, 0.98));
    let (ca, cb) = ((a0 + a1) / 2.0, (b0 + b1) / 2.0);
    Some(Surface {
        height,
        floor,
        centre: [mx + ca * u[0] + cb * v[0], my + ca * u[1] + cb * v[1]],
        u,
        half: [(a1 - a0) / 2.0, (b1 - b0) / 2.0],
        points: layer.len(),
    })
}

/// A seat's surface ([`surface`]) without the columns under its backrest: the points of the
/// seat's layer that share a 4 cm cell with a point `back_above`–1 m above the seat (the
/// backrest's faces reach down to the seat) are left out, so the footprint is the cushion's.
pub fn seat_surface(
    pts: &[[f64; 3]],
    floor: f64,
    band: [f64; 2],
    back_above: f64,
) -> Option<Surface> {
    let first = surface(pts, floor, band)?;
    let (lo, hi) = (
        floor + first.height + back_above,
        floor + first.height + 1.0,
    );
    let back: std::collections::HashSet<(i64, i64)> = pts
        .iter()
        .filter(|p| p[2] > lo && p[2] < hi)
        .map(|p| cell(p[0], p[1], 0.04))
        .collect();
    if back.is_empty() {
        return Some(first);
    }
    let rest: Vec<[f64; 3]> = pts
        .iter()
        .filter(|p| !back.contains(&cell(p[0], p[1], 0.04)))
        .copied()
        .collect();
    Some(surface(&rest, floor, band).unwrap_or(first))
}

/// Where the floor is free: 10 cm cells that hold a point of the floor, and cells that hold
/// an obstacle (a point that is not floor, in `clear_band` above the local floor).
#[derive(Debug, Default)]
pub struct FreeFloor {
    floor: std::collections::HashSet<(i64, i64)>,
    blocked: std::collections::HashSet<(i64, i64)>,
}

impl FreeFloor {
    /// From every point, with whether it is floor.
    pub fn new(
        points: &[[f64; 3]],
        is_floor: &[bool],
        floor: &Floor,
        clear_band: [f64; 2],
    ) -> Self {
        let mut f = Self::default();
        for (p, &fl) in points.iter().zip(is_floor) {
            let k = cell(p[0], p[1], FREE_CELL_M);
            let h = p[2] - floor.at(p[0], p[1]);
            if fl || h.abs() < 0.05 {
                f.floor.insert(k);
            } else if h >= clear_band[0] && h <= clear_band[1] {
                f.blocked.insert(k);
            }
        }
        f
    }
    /// Over the cells whose centres lie in the rectangle: (share blocked, share with floor
    /// seen in or next to them).
    pub fn shares(&self, c: [f64; 2], u: [f64; 2], half: [f64; 2]) -> (f64, f64) {
        let v = [-u[1], u[0]];
        let r = half[0].hypot(half[1]);
        let (x0, y0) = cell(c[0] - r, c[1] - r, FREE_CELL_M);
        let (x1, y1) = cell(c[0] + r, c[1] + r, FREE_CELL_M);
        let (mut n, mut blocked, mut seen) = (0usize, 0usize, 0usize);
        for i in x0..=x1 {
            for j in y0..=y1 {
                let p = [
                    (i as f64 + 0.5) * FREE_CELL_M - c[0],
                    (j as f64 + 0.5) * FREE_CELL_M - c[1],
                ];
                let (a, b) = (p[0] * u[0] + p[1] * u[1], p[0] * v[0] + p[1] * v[1]);
                if a.abs() > half[0] || b.abs() > half[1] {
                    continue;
                }
                n += 1;
                blocked += usize::from(self.blocked.contains(&(i, j)));
                // Sparse scans leave cells empty: floor seen within a cell of it counts.
                let near = (-1..=1).any(|a| (-1..=1).any(|b| self.floor.contains(&(i + a, j + b))));
                seen += usize::from(near || self.blocked.contains(&(i, j)));
            }
        }
        if n == 0 {
            return (1.0, 0.0);
        }
        (blocked as f64 / n as f64, seen as f64 / n as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::geom::rect_boxes;

    #[test]
    fn a_turned_rectangle_is_covered_from_inside() {
        let phi = 30f64.to_radians();
        let u = [phi.cos(), phi.sin()];
        let (c, half) = ([1.0, 2.0], [0.8, 0.2]);
        let boxes = rect_boxes(c, u, half);
        assert_eq!(boxes.len(), 4);
        let v = [-u[1], u[0]];
        for (x, y) in &boxes {
            for p in [[x[0], y[0]], [x[0], y[1]], [x[1], y[0]], [x[1], y[1]]] {
                let d = [p[0] - c[0], p[1] - c[1]];
                let (a, b) = (d[0] * u[0] + d[1] * u[1], d[0] * v[0] + d[1] * v[1]);
                assert!(
                    a.abs() <= half[0] + 1e-9 && b.abs() <= half[1] + 1e-9,
                    "{p:?} outside"
                );
            }
        }
        // Along the axes: one exact box, whichever axis is long.
        assert_eq!(
            rect_boxes([0.0, 0.0], [0.0, 1.0], [0.5, 0.1]),
            vec![([-0.1, 0.1], [-0.5, 0.5])]
        );
    }

    #[test]
    fn a_surface_is_the_densest_layer_with_its_turned_footprint() {
        // A 1.2 × 0.6 m top at 0.75 m turned 20°, with legs below it, on a floor at 0.3 m.
        let phi = 20f64.to_radians();
        let (u, v) = ([phi.cos(), phi.sin()], [-phi.sin(), phi.cos()]);
        let mut pts = Vec::new();
        for i in 0..=60 {
            for j in 0..=30 {
                let (a, b) = (-0.6 + i as f64 * 0.02, -0.3 + j as f64 * 0.02);
                pts.push([
                    3.0 + a * u[0] + b * v[0],
                    1.0 + a * u[1] + b * v[1],
                    0.3 + 0.75,
                ]);
            }
        }
        for k in 0..70 {
            pts.push([3.0, 1.0, 0.3 + k as f64 * 0.01]);
        }
        let s = surface(&pts, 0.3, [0.6, 0.9]).unwrap();
        assert!((s.height - 0.75).abs() < 1e-9);
        assert!((s.u[0] * u[0] + s.u[1] * u[1]).abs() > 0.999, "{:?}", s.u);
        assert!(
            (s.half[0] - 0.576).abs() < 0.03 && (s.half[1] - 0.288).abs() < 0.03,
            "{:?}",
            s.half
        );
        assert!((s.centre[0] - 3.0).abs() < 0.01 && (s.centre[1] - 1.0).abs() < 0.01);
        assert!(
            surface(&pts, 0.3, [0.1, 0.5]).is_none(),
            "legs alone are no surface"
        );
    }
}
