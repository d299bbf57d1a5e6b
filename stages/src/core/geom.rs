//! Frame and heading conventions shared by every stage.
//!
//! - The map frame is z-up, metres. After voxelisation the floor is at z = 0.
//! - A skeleton's own frame is torso-centred with x right, y forward, z up. A pose
//!   g = (x, y, z, θ) places it by H_w = t + R_z(θ)·H_l, so the skeleton faces the direction
//!   R_z(θ)·(0, 1, 0) = (−sin θ, cos θ). [`theta_facing`] inverts this.
//! - Angles of label boxes are in radians; a range [θ_min, θ_max] with θ_max − θ_min < 2π is
//!   read modulo 2π ([`angle_in_range`]), so ranges may straddle 0.

use std::f64::consts::{PI, TAU};

/// The θ at which a skeleton faces the horizontal direction (dx, dy).
pub fn theta_facing(dx: f64, dy: f64) -> f64 {
    (-dx).atan2(dy).rem_euclid(TAU)
}

/// The horizontal unit direction a skeleton at θ faces.
pub fn facing(theta: f64) -> (f64, f64) {
    (-theta.sin(), theta.cos())
}

/// Wrap an angle to (−π, π]; `wrap(a − b).abs()` is the difference of two headings.
pub fn wrap(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    if r > PI { r - TAU } else { r }
}

/// Whether angle `a` lies in [lo, hi] read modulo 2π (hi ≥ lo; a full turn if hi − lo ≥ 2π).
pub fn angle_in_range(a: f64, lo: f64, hi: f64, tol: f64) -> bool {
    if hi - lo + 2.0 * tol >= TAU {
        return true;
    }
    ((a - (lo - tol)).rem_euclid(TAU)) <= (hi - lo) + 2.0 * tol
}

/// Axis-aligned boxes (x range, y range) inside the rectangle centred at `c` with unit axis
/// `u` and half extents `half` (along u, along its normal). A rectangle within 2° of the
/// axes is its own box; a turned one is cut into near-square pieces along its long side, each
/// replaced by the axis-aligned square inscribed in it — so no box reaches outside the
/// rectangle.
pub fn rect_boxes(c: [f64; 2], u: [f64; 2], half: [f64; 2]) -> Vec<([f64; 2], [f64; 2])> {
    let phi = u[1].atan2(u[0]).rem_euclid(std::f64::consts::FRAC_PI_2);
    let off = phi.min(std::f64::consts::FRAC_PI_2 - phi);
    if off < 2f64.to_radians() {
        // Which world axis u lies along decides which half goes where.
        let (hx, hy) = if u[0].abs() >= u[1].abs() {
            (half[0], half[1])
        } else {
            (half[1], half[0])
        };
        return vec![([c[0] - hx, c[0] + hx], [c[1] - hy, c[1] + hy])];
    }
    let v = [-u[1], u[0]];
    let (long, short, along) = if half[0] >= half[1] {
        (half[0], half[1], u)
    } else {
        (half[1], half[0], v)
    };
    let n = (long / short).ceil().max(1.0) as usize;
    let piece = long / n as f64;
    let s = piece.min(short) / (off.cos() + off.sin());
    (0..n)
        .map(|k| {
            let t = -long + piece * (2 * k + 1) as f64;
            let p = [c[0] + along[0] * t, c[1] + along[1] * t];
            ([p[0] - s, p[0] + s], [p[1] - s, p[1] + s])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn facing_round_trip() {
        for k in 0..63 {
            let t = f64::from(k) * 0.1;
            let (dx, dy) = facing(t);
            assert!((theta_facing(dx, dy) - t).abs() < 1e-9);
        }
        assert!((theta_facing(0.0, 1.0)).abs() < 1e-12);
        assert!((theta_facing(-1.0, 0.0) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn wrapped_ranges() {
        assert!(angle_in_range(0.1, 6.0, 6.6, 0.0));
        assert!(angle_in_range(6.1, 6.0, 6.6, 0.0));
        assert!(!angle_in_range(1.0, 6.0, 6.6, 0.0));
        assert!(angle_in_range(3.0, 0.0, 7.0, 0.0));
        assert!(angle_in_range(0.95, 1.0, 2.0, 0.06));
    }
}

/// An axis-aligned box, metres (a crop box of the ingest stages).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropBox {
    /// Lower corner.
    pub min_m: [f64; 3],
    /// Upper corner.
    pub max_m: [f64; 3],
}

impl CropBox {
    /// Check that the box is finite and not empty on any axis.
    ///
    /// # Errors
    /// Naming `key` otherwise.
    pub fn check(&self, key: &str) -> Result<(), pipeline::ParamError> {
        if (0..3).all(|i| {
            self.min_m[i].is_finite() && self.max_m[i].is_finite() && self.min_m[i] < self.max_m[i]
        }) {
            Ok(())
        } else {
            Err(pipeline::ParamError::invalid(
                key,
                self,
                "needs finite min_m < max_m on every axis",
            ))
        }
    }
}
