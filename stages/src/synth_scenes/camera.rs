//! A simulated depth camera (defaults like the ASUS Xtion), ray-cast against the room with
//! parry3d, moved on a robot through free space.
//!
//! Rays leave the optical centre through each (down-sampled) pixel; parry3d's ray–cuboid test
//! finds the nearest solid, so what the camera never sees is missing, as in a real scan. The
//! measured depth gets axial noise growing with range (σ = 1.2 mm + 1.9 mm·(z − 0.4 m)², the
//! Kinect/Xtion model of Nguyen et al. 2012), disparity-style quantisation (step
//! 2.85e-3·z² m), random dropout, and no return beyond the range limits or at grazing angles.
//!
//! Frames: `map → base_link` (robot pose, `/tf`), `base_link → camera_link` (the pan-tilt head:
//! fixed mount, varying pitch, `/tf`), `camera_link → camera_depth_optical_frame` (the optical
//! rotation, `/tf_static`). Clouds are organised (rows × columns, NaN for no return) in the
//! optical frame (x right, y down, z forward).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::core::formats::rooms::{Room, floor_free};
use crate::core::raycast::Caster;
use crate::core::rng::Rng;

/// Camera and scanning settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraParams {
    /// Sensor width, pixels.
    pub width_px: u32,
    /// Sensor height, pixels.
    pub height_px: u32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Vertical field of view, degrees.
    pub vfov_deg: f64,
    /// Nearest valid depth, metres.
    pub min_range_m: f64,
    /// Farthest valid depth, metres.
    pub max_range_m: f64,
    /// Keep every n-th pixel in each direction (1 = full resolution).
    pub downsample: u32,
    /// Add depth noise and quantisation.
    pub noise: bool,
    /// Fraction of returns dropped at random.
    pub dropout: f64,
    /// Height of the camera above the floor, metres.
    pub height_m: f64,
    /// Pitch angles visited at each heading, degrees (negative: looking down).
    pub pitches_deg: Vec<f64>,
    /// Headings per viewpoint (a full turn).
    pub headings: u32,
    /// Spacing of the viewpoint grid, metres.
    pub viewpoint_spacing_m: f64,
}

impl Default for CameraParams {
    fn default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            hfov_deg: 58.0,
            vfov_deg: 45.0,
            min_range_m: 0.5,
            max_range_m: 4.0,
            downsample: 4,
            noise: true,
            dropout: 0.01,
            height_m: 1.1,
            pitches_deg: vec![-12.0, -40.0],
            headings: 8,
            viewpoint_spacing_m: 1.8,
        }
    }
}

/// The camera mount on the robot: forward offset of the pan-tilt head, metres.
pub const HEAD_OFFSET_M: f64 = 0.1;

/// One captured frame's pose and time.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePose {
    /// Capture stamp, ns.
    pub stamp_ns: i64,
    /// Robot (x, y, yaw) in the map.
    pub robot: [f64; 3],
    /// Head pitch, radians (negative: down).
    pub pitch: f64,
}

/// `base_link` in `map`.
pub fn map_from_base(robot: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(robot[0], robot[1], 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, robot[2]),
    )
}

/// `camera_link` in `base_link` (x forward, z up; positive pitch about y looks down, so a
/// negative `pitch` here means looking down as in [`CameraParams::pitches_deg`]).
pub fn base_from_camera(height_m: f64, pitch: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(HEAD_OFFSET_M, 0.0, height_m),
        UnitQuaternion::from_euler_angles(0.0, -pitch, 0.0),
    )
}

/// `camera_depth_optical_frame` in `camera_link`: z forward, x right, y down.
pub fn camera_from_optical() -> Isometry3<f64> {
    // Columns: optical x (right) = −y_link, optical y (down) = −z_link, optical z = x_link.
    let m = nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let r = nalgebra::Rotation3::from_matrix_unchecked(m);
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// The viewpoints and frame sequence for a room: a serpentine over a grid of free floor
/// points (`viewpoints` of them at random when it is not 0 and the grid has more), a full
/// turn of headings at each, each heading at every pitch.
pub fn trajectory(
    room: &Room,
    cam: &CameraParams,
    viewpoints: u32,
    t0_ns: i64,
    rng: &mut Rng,
) -> Vec<FramePose> {
    let s = cam.viewpoint_spacing_m.max(0.5);
    let nx = ((room.size[0] - 1.0) / s).floor().max(0.0) as i64 + 1;
    let ny = ((room.size[1] - 1.0) / s).floor().max(0.0) as i64 + 1;
    let ox = (room.size[0] - (nx - 1) as f64 * s) / 2.0;
    let oy = (room.size[1] - (ny - 1) as f64 * s) / 2.0;
    let mut vps = Vec::new();
    for j in 0..ny {
        for ii in 0..nx {
            let i = if j % 2 == 0 { ii } else { nx - 1 - ii };
            let (x, y) = (ox + i as f64 * s, oy + j as f64 * s);
            // Nudge to the nearest free spot around the grid point.
            let mut best = None;
            'search: for r in [0.0, 0.2, 0.4, 0.6] {
                for k in 0..8 {
                    let a = f64::from(k) * std::f64::consts::FRAC_PI_4;
                    let (px, py) = (x + r * a.cos(), y + r * a.sin());
                    if floor_free(room, px, py, 0.6) {
                        best = Some((px, py));
                        break 'search;
                    }
                    if r == 0.0 {
                        break;
                    }
                }
            }
            if let Some(p) = best {
                vps.push(p);
            }
        }
    }
    if vps.is_empty() {
        vps.push((room.size[0] / 2.0, room.size[1] / 2.0));
    }
    let keep = viewpoints as usize;
    if keep > 0 && vps.len() > keep {
        let mut order: Vec<usize> = (0..vps.len()).collect();
        rng.shuffle(&mut order);
        order.truncate(keep);
        order.sort_unstable();
        vps = order.into_iter().map(|i| vps[i]).collect();
    }
    let mut frames = Vec::new();
    let mut t = t0_ns;
    let step = std::f64::consts::TAU / f64::from(cam.headings.max(1));
    for (x, y) in vps {
        let yaw0 = rng.range(0.0, std::f64::consts::TAU);
        for h in 0..cam.headings.max(1) {
            for p in &cam.pitches_deg {
                frames.push(FramePose {
                    stamp_ns: t,
                    robot: [x, y, yaw0 + f64::from(h) * step],
                    pitch: p.to_radians(),
                });
                t += 400_000_000;
            }
        }
        t += 1_000_000_000;
    }
    frames
}

/// A rendered organised frame: rows × cols of optical-frame points (NaN where no return)
/// and colours.
pub struct Render {
    /// Rows.
    pub rows: u32,
    /// Columns.
    pub cols: u32,
    /// Points, row-major.
    pub xyz: Vec<[f32; 3]>,
    /// Colours.
    pub rgb: Vec<[u8; 3]>,
}

/// Render one frame from `map_from_optical`.
pub fn render(
    caster: &Caster,
    cam: &CameraParams,
    map_from_optical: &Isometry3<f64>,
    seed: u64,
) -> Render {
    let ds = cam.downsample.max(1);
    let cols = cam.width_px / ds;
    let rows = cam.height_px / ds;
    let fx = (f64::from(cam.width_px) / 2.0) / (cam.hfov_deg.to_radians() / 2.0).tan();
    let fy = (f64::from(cam.height_px) / 2.0) / (cam.vfov_deg.to_radians() / 2.0).tan();
    let (cx, cy) = (
        f64::from(cam.width_px) / 2.0,
        f64::from(cam.height_px) / 2.0,
    );
    let origin = map_from_optical.translation.vector;
    let rot = map_from_optical.rotation;
    let grazing_cos = 80f64.to_radians().cos();
    let pixels: Vec<([f32; 3], [u8; 3])> = (0..rows * cols)
        .into_par_iter()
        .map(|k| {
            let (r, c) = (k / cols, k % cols);
            let u = f64::from(c * ds) + f64::from(ds) / 2.0;
            let v = f64::from(r * ds) + f64::from(ds) / 2.0;
            let dir_opt = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
            let norm = dir_opt.norm();
            let dw = rot * (dir_opt / norm);
            let nan = ([f32::NAN; 3], [0u8; 3]);
            let mut rng = Rng::stream(seed, u64::from(k));
            let Some((t, n, colour)) = caster.cast(
                [origin.x, origin.y, origin.z],
                [dw.x, dw.y, dw.z],
                cam.max_range_m * norm + 0.5,
            ) else {
                return nan;
            };
            let mut z = t / norm; // depth along the optical axis
            let cos_inc = (n[0] * dw.x + n[1] * dw.y + n[2] * dw.z).abs();
            if z < cam.min_range_m
                || z > cam.max_range_m
                || cos_inc < grazing_cos
                || rng.chance(cam.dropout)
            {
                return nan;
            }
            if cam.noise {
                let sigma = 0.0012 + 0.0019 * (z - 0.4).powi(2);
                z += sigma * rng.normal();
                let q = 2.85e-3 * z * z;
                z = (z / q).round() * q;
            }
            let p = dir_opt * z;
            ([p.x as f32, p.y as f32, p.z as f32], colour)
        })
        .collect();
    Render {
        rows,
        cols,
        xyz: pixels.iter().map(|p| p.0).collect(),
        rgb: pixels.iter().map(|p| p.1).collect(),
    }
}
