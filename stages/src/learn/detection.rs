//! Detection-level scores: what a map user sees. Pose-level F1 counts a detection 10 cm or one
//! heading step away from a labelled pose as wrong, although it is the same affordance; here a
//! room's detections (poses above the threshold after greedy non-maximum suppression, as
//! `affordance_map` produces them) are matched one-to-one to its labelled regions (the label
//! boxes, each the set of poses it holds, from the split's `regions.parquet`), as object
//! detectors are scored.
//!
//! Matching: detections in descending score order; each takes the still unmatched region it is
//! nearest to, where a detection is *at* a region when some pose of the region lies within
//! `position_tol_m` (3-D torso distance) and, at the same pose, within `heading_tol_rad` of its
//! heading. A matched detection is a true positive, an unmatched one a false positive (so is a
//! second detection on a region already taken: a duplicate), an unmatched region a false
//! negative. Precision = matched / detections, recall = matched / regions.

use serde::{Deserialize, Serialize};

use pipeline::ParamError;

use crate::core::geom::wrap;

/// `evaluate`'s `detection` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectionMatch {
    /// NMS radius between detections, metres (horizontal torso distance), as `affordance_map`.
    pub nms_radius_m: f64,
    /// Detections kept per room after NMS, best first.
    pub max_per_room: u32,
    /// A detection is at a region when a pose of the region is this close (3-D torso distance).
    pub position_tol_m: f64,
    /// … and, at that pose, the headings differ by at most this much.
    pub heading_tol_rad: f64,
}

impl Default for DetectionMatch {
    fn default() -> Self {
        Self {
            nms_radius_m: 0.3,
            max_per_room: 50,
            position_tol_m: 0.2,
            heading_tol_rad: 0.8,
        }
    }
}

impl DetectionMatch {
    /// Check the ranges.
    ///
    /// # Errors
    /// A negative or non-finite distance or angle, an angle above π, or no detection per room.
    pub fn check(&self) -> Result<(), ParamError> {
        for (k, v) in [
            ("detection.nms_radius_m", self.nms_radius_m),
            ("detection.position_tol_m", self.position_tol_m),
        ] {
            ParamError::check_non_negative(k, v, " (metres)")?;
        }
        let h = self.heading_tol_rad;
        if !(h.is_finite() && (0.0..=std::f64::consts::PI).contains(&h)) {
            return Err(ParamError::out_of_range(
                "detection.heading_tol_rad",
                h,
                "in [0, π] (radians)",
            ));
        }
        ParamError::check_range(
            "detection.max_per_room",
            self.max_per_room,
            1,
            1_000_000,
            " (detections kept per room after NMS)",
        )
    }
}

/// One room's match.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RoomMatch {
    /// Per detection, the region (index into `regions`) it matched.
    pub matched: Vec<Option<usize>>,
    /// Matched detections (= matched regions).
    pub tp: u64,
    /// Unmatched detections.
    pub fp: u64,
    /// Unmatched regions.
    pub fn_: u64,
}

/// Match one room's detections (best first, as [`nms`] returns them) to its
/// regions, each a list of rows into `poses` (the room's poses: x, y, z, θ in one frame).
pub fn match_room(
    detections: &[Detection],
    poses: &[[f32; 4]],
    regions: &[&[u32]],
    tol: &DetectionMatch,
) -> RoomMatch {
    let mut taken = vec![false; regions.len()];
    let mut matched = Vec::with_capacity(detections.len());
    let r2 = tol.position_tol_m * tol.position_tol_m;
    for d in detections {
        let mut best: Option<(f64, usize)> = None;
        for (g, rows) in regions.iter().enumerate() {
            if taken[g] {
                continue;
            }
            // The nearest pose of the region within both tolerances.
            let near = rows
                .iter()
                .filter_map(|&r| {
                    let p = poses[r as usize].map(f64::from);
                    let e2 = (0..3).map(|k| (p[k] - d.pose[k]).powi(2)).sum::<f64>();
                    (e2 <= r2 && wrap(p[3] - d.pose[3]).abs() <= tol.heading_tol_rad).then_some(e2)
                })
                .reduce(f64::min);
            if let Some(e2) = near
                && best.is_none_or(|(b, _)| e2 < b)
            {
                best = Some((e2, g));
            }
        }
        if let Some((_, g)) = best {
            taken[g] = true;
        }
        matched.push(best.map(|b| b.1));
    }
    let tp = matched.iter().filter(|m| m.is_some()).count() as u64;
    RoomMatch {
        tp,
        fp: detections.len() as u64 - tp,
        fn_: regions.len() as u64 - tp,
        matched,
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x: f64, y: f64, th: f64, score: f64) -> Detection {
        Detection {
            row: 0,
            pose: [x, y, 0.5, th],
            score,
        }
    }

    #[test]
    fn heading_difference_wraps() {
        let diff = |a: f64, b: f64| wrap(a - b).abs();
        assert!((diff(0.1, std::f64::consts::TAU - 0.1) - 0.2).abs() < 1e-12);
        assert!((diff(3.0, -3.0) - (std::f64::consts::TAU - 6.0)).abs() < 1e-12);
        assert_eq!(diff(1.0, 1.0), 0.0);
        assert!((diff(0.0, std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    }

    #[test]
    fn one_to_one_greedy_by_score_nearest_region() {
        // Region 0: poses along x at y = 0 facing θ = 0; region 1: one pose at (1, 0) facing 0.
        let poses: Vec<[f32; 4]> = vec![
            [0.0, 0.0, 0.5, 0.0],
            [0.1, 0.0, 0.5, 0.0],
            [0.2, 0.0, 0.5, 0.0],
            [1.0, 0.0, 0.5, 0.0],
        ];
        let regions: Vec<&[u32]> = vec![&[0, 1, 2], &[3]];
        let tol = DetectionMatch::default();
        let dets = [
            det(0.05, 0.1, 0.1, 3.0),                         // at region 0
            det(0.15, 0.0, 0.0, 2.5),                         // region 0 again: a duplicate
            det(0.85, 0.0, std::f64::consts::TAU - 0.3, 2.0), // region 1, θ wraps
            det(3.0, 3.0, 0.0, 1.0),                          // nowhere
        ];
        let m = match_room(&dets, &poses, &regions, &tol);
        assert_eq!(m.matched, vec![Some(0), None, Some(1), None]);
        assert_eq!((m.tp, m.fp, m.fn_), (2, 2, 0));
        // A detection between both regions takes the nearer one; the next one takes the other.
        let dets = [det(0.65, 0.0, 0.0, 2.0), det(0.3, 0.0, 0.0, 1.0)];
        let wide = DetectionMatch {
            position_tol_m: 0.5,
            ..tol.clone()
        };
        let m = match_room(&dets, &poses, &regions, &wide);
        assert_eq!(m.matched, vec![Some(1), Some(0)]);
        // The heading test applies at the same pose: turned by more than the tolerance, no match.
        let m = match_room(&[det(0.0, 0.0, 1.0, 1.0)], &poses, &regions, &tol);
        assert_eq!((m.tp, m.fp, m.fn_), (0, 1, 2));
        // Just outside the position tolerance (3-D distance, z counts).
        let mut d = det(1.0, 0.0, 0.0, 1.0);
        d.pose[2] = 0.5 + 0.21;
        assert_eq!(match_room(&[d], &poses, &regions, &tol).tp, 0);
        d.pose[2] = 0.5 + 0.19;
        assert_eq!(match_room(&[d], &poses, &regions, &tol).tp, 1);
        // No detections: every region is missed; no regions: every detection is false.
        let m = match_room(&[], &poses, &regions, &tol);
        assert_eq!((m.tp, m.fp, m.fn_), (0, 0, 2));
        let m = match_room(&dets, &poses, &[], &tol);
        assert_eq!((m.tp, m.fp, m.fn_), (0, 2, 0));
    }

    /// Against a brute-force reference: on random rooms, the greedy match equals the obvious
    /// quadratic procedure written independently (all pairs' distances, then assign in order).
    #[test]
    fn matches_a_naive_reference() {
        let mut rng = crate::core::rng::Rng::new(5);
        let tol = DetectionMatch::default();
        for _ in 0..200 {
            let n = 1 + (rng.range(0.0, 30.0) as usize);
            let poses: Vec<[f32; 4]> = (0..n)
                .map(|_| {
                    [
                        rng.range(0.0, 2.0) as f32,
                        rng.range(0.0, 2.0) as f32,
                        rng.range(0.4, 0.6) as f32,
                        rng.range(0.0, std::f64::consts::TAU) as f32,
                    ]
                })
                .collect();
            let mut owned: Vec<Vec<u32>> = Vec::new();
            for r in 0..n as u32 {
                let g = rng.range(0.0, 4.0) as usize;
                if owned.len() <= g {
                    owned.resize(g + 1, Vec::new());
                }
                owned[g].push(r);
            }
            let regions: Vec<&[u32]> = owned.iter().map(Vec::as_slice).collect();
            let k = rng.range(0.0, 8.0) as usize;
            let dets: Vec<Detection> = (0..k)
                .map(|i| {
                    det(
                        rng.range(0.0, 2.0),
                        rng.range(0.0, 2.0),
                        rng.range(0.0, std::f64::consts::TAU),
                        -(i as f64),
                    )
                })
                .collect();
            let m = match_room(&dets, &poses, &regions, &tol);
            // Reference.
            let dist = |d: &Detection, g: usize| -> Option<f64> {
                let mut best = None::<f64>;
                for &r in regions[g] {
                    let p = poses[r as usize];
                    let dx = f64::from(p[0]) - d.pose[0];
                    let dy = f64::from(p[1]) - d.pose[1];
                    let dz = f64::from(p[2]) - d.pose[2];
                    let e = (dx * dx + dy * dy + dz * dz).sqrt();
                    let mut a = (f64::from(p[3]) - d.pose[3]).abs() % std::f64::consts::TAU;
                    if a > std::f64::consts::PI {
                        a = std::f64::consts::TAU - a;
                    }
                    if e <= 0.2 && a <= 0.8 {
                        best = Some(best.map_or(e, |b: f64| b.min(e)));
                    }
                }
                best
            };
            let mut free: Vec<bool> = vec![true; regions.len()];
            let mut want = Vec::new();
            for d in &dets {
                let mut pick: Option<(f64, usize)> = None;
                for (g, &is_free) in free.iter().enumerate() {
                    if let (true, Some(e)) = (is_free, dist(d, g))
                        && pick.is_none_or(|p| e < p.0)
                    {
                        pick = Some((e, g));
                    }
                }
                if let Some((_, g)) = pick {
                    free[g] = false;
                }
                want.push(pick.map(|p| p.1));
            }
            assert_eq!(m.matched, want);
            assert_eq!(m.tp + m.fn_, regions.len() as u64);
            assert_eq!(m.tp + m.fp, dets.len() as u64);
        }
    }
}
