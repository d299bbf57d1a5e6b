//! Ray casting against a room's solids (parry3d's ray–cuboid test behind a world-AABB slab
//! test): the synthetic depth camera's scans and object search's viewpoint visibility.

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::query::{Ray, RayCast as _};
use parry3d::shape::Cuboid;

use crate::core::formats::rooms::Room;

/// One solid: its parry3d shape and pose, world AABB (min, max) and colour.
type CastShape = (Cuboid, nalgebra::Isometry3<f32>, [f64; 6], [u8; 3]);

/// The room's solids, ready for ray casting.
pub struct Caster {
    shapes: Vec<CastShape>,
}

impl Caster {
    /// Prepare every part of `room`.
    pub fn new(room: &Room) -> Self {
        let shapes = room
            .parts
            .iter()
            .map(|p| {
                let half = Vector3::new(p.half[0] as f32, p.half[1] as f32, p.half[2] as f32);
                let iso = nalgebra::Isometry3::<f32>::from_parts(
                    Translation3::new(p.center[0] as f32, p.center[1] as f32, p.center[2] as f32),
                    UnitQuaternion::from_euler_angles(0.0, 0.0, p.yaw as f32),
                );
                let (s, c) = p.yaw.sin_cos();
                let ex = p.half[0] * c.abs() + p.half[1] * s.abs() + 1e-3;
                let ey = p.half[0] * s.abs() + p.half[1] * c.abs() + 1e-3;
                let ez = p.half[2] + 1e-3;
                let aabb = [
                    p.center[0] - ex,
                    p.center[1] - ey,
                    p.center[2] - ez,
                    p.center[0] + ex,
                    p.center[1] + ey,
                    p.center[2] + ez,
                ];
                (Cuboid::new(half), iso, aabb, p.colour)
            })
            .collect();
        Self { shapes }
    }
    /// Nearest hit along `o + t·d` (|d| = 1) up to `max_t`: (t, normal, colour).
    pub fn cast(&self, o: [f64; 3], d: [f64; 3], max_t: f64) -> Option<(f64, [f64; 3], [u8; 3])> {
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        let ray = Ray::new(
            Point3::new(o[0] as f32, o[1] as f32, o[2] as f32),
            Vector3::new(d[0] as f32, d[1] as f32, d[2] as f32),
        );
        let mut best: Option<(f64, [f64; 3], [u8; 3])> = None;
        for (shape, iso, b, colour) in &self.shapes {
            // Slab test on the world AABB first.
            let mut t0 = 0.0f64;
            let mut t1 = best.map_or(max_t, |b| b.0);
            let mut hit = true;
            for a in 0..3 {
                let (mut ta, mut tb) = ((b[a] - o[a]) * inv[a], (b[a + 3] - o[a]) * inv[a]);
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                t0 = t0.max(ta);
                t1 = t1.min(tb);
                if t0 > t1 {
                    hit = false;
                    break;
                }
            }
            if !hit {
                continue;
            }
            let limit = best.map_or(max_t, |b| b.0) as f32;
            if let Some(h) = shape.cast_ray_and_get_normal(iso, &ray, limit, true) {
                let t = f64::from(h.time_of_impact);
                if best.is_none_or(|b| t < b.0) {
                    best = Some((
                        t,
                        [
                            f64::from(h.normal.x),
                            f64::from(h.normal.y),
                            f64::from(h.normal.z),
                        ],
                        *colour,
                    ));
                }
            }
        }
        best
    }
}
