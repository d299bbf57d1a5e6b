//! `rooms.json`, the synth_scenes stage's ground truth per generated room: its solids, the
//! furniture's footprints, the affordance label boxes and the objects (for object search).

use std::path::Path;

use serde::{Deserialize, Serialize};

use pipeline::StageError;

use crate::core::affordance::Affordance;

/// `rooms.json`'s name in the synth stage's `rooms` slot.
pub const ROOMS_FILE: &str = "rooms.json";

/// Write `rooms` as `rooms.json` (pretty JSON) into `dir`.
///
/// # Errors
/// On write failure.
pub fn write_rooms(dir: &Path, rooms: &[Room]) -> Result<(), StageError> {
    let json = serde_json::to_vec_pretty(rooms).map_err(|e| StageError::Failed(e.to_string()))?;
    let p = dir.join(ROOMS_FILE);
    std::fs::write(&p, json).map_err(|e| StageError::io("write", &p, e))
}

/// Read a `rooms.json`.
///
/// # Errors
/// When unreadable or not a list of rooms (the message names the file).
pub fn read_rooms(path: &Path) -> Result<Vec<Room>, StageError> {
    let t = std::fs::read_to_string(path).map_err(|e| StageError::io("read", path, e))?;
    serde_json::from_str(&t).map_err(|e| {
        StageError::invalid_input(path, format!("not the synth stage's rooms.json: {e}"))
    })
}

/// Tolerance of label θ ranges around the facing direction, radians.
pub const THETA_TOL_RAD: f64 = 0.3;

/// An oriented box (rotated about z only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Part {
    /// Centre, metres.
    pub center: [f64; 3],
    /// Half extents in the box's own axes.
    pub half: [f64; 3],
    /// Rotation about z, radians.
    pub yaw: f64,
    /// Colour.
    pub colour: [u8; 3],
}

impl Part {
    /// `p` in the box's own axes, relative to its centre.
    pub fn to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        let d = [
            p[0] - self.center[0],
            p[1] - self.center[1],
            p[2] - self.center[2],
        ];
        [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
    }
    /// Whether `p` lies inside the box grown by `margin` on every side.
    pub fn contains(&self, p: [f64; 3], margin: f64) -> bool {
        let l = self.to_local(p);
        (0..3).all(|a| l[a].abs() <= self.half[a] + margin)
    }
    /// Distance from `p` to the solid box (0 inside).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        let l = self.to_local(p);
        (0..3)
            .map(|a| (l[a].abs() - self.half[a]).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    }
}

/// Kinds of rooms the generator makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomKind {
    /// Desks, office chairs, partitions, shelves.
    Office,
    /// Sofas, armchairs, a coffee table, shelves.
    LivingRoom,
    /// Counters, a workbench, a dining table with chairs.
    Kitchen,
    /// Some of everything.
    Mixed,
}

impl RoomKind {
    /// All kinds, in order.
    pub const ALL: [RoomKind; 4] = [
        RoomKind::Office,
        RoomKind::LivingRoom,
        RoomKind::Kitchen,
        RoomKind::Mixed,
    ];
    /// snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            RoomKind::Office => "office",
            RoomKind::LivingRoom => "living_room",
            RoomKind::Kitchen => "kitchen",
            RoomKind::Mixed => "mixed",
        }
    }
}

/// A 4-D box of skeleton torso poses supporting an affordance (map frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelBox {
    /// Affordance.
    pub affordance: Affordance,
    /// x range, metres.
    pub x: [f64; 2],
    /// y range.
    pub y: [f64; 2],
    /// z range.
    pub z: [f64; 2],
    /// θ range (read modulo 2π).
    pub theta: [f64; 2],
    /// The furniture item it comes from.
    pub source: String,
}

/// An object in the room (furniture and things on it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// Unique within the room.
    pub id: String,
    /// Class: `monitor`, `keyboard`, `sofa`, `desk`, …
    pub class: String,
    /// Centre of its bounding box.
    pub center: [f64; 3],
    /// Yaw, radians (its front faces R_z(yaw)·(0, 1)).
    pub yaw: f64,
    /// Size (x, y, z) in its own axes.
    pub size: [f64; 3],
    /// The id of the item it stands on ("" for the floor).
    pub on: String,
}

/// A generated room.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// Scene id.
    pub id: String,
    /// Kind.
    pub kind: RoomKind,
    /// Interior extent along x and y; the room spans [0, size] on each.
    pub size: [f64; 2],
    /// Ceiling height.
    pub height: f64,
    /// Every solid: floor, walls, ceiling, furniture parts.
    pub parts: Vec<Part>,
    /// Footprints of furniture (for free-space checks): (centre, half extents, yaw).
    pub footprints: Vec<([f64; 2], [f64; 2], f64)>,
    /// Ground truth.
    pub labels: Vec<LabelBox>,
    /// Objects.
    pub objects: Vec<Object>,
}

/// Whether the floor point (x, y) is at least `r` from every furniture footprint and wall.
pub fn floor_free(room: &Room, x: f64, y: f64, r: f64) -> bool {
    if x < r || y < r || x > room.size[0] - r || y > room.size[1] - r {
        return false;
    }
    !room
        .footprints
        .iter()
        .any(|f| obb_overlap(*f, ([x, y], [r, r], 0.0)))
}

/// 2-D oriented rectangle overlap (separating axes).
pub fn obb_overlap(a: ([f64; 2], [f64; 2], f64), b: ([f64; 2], [f64; 2], f64)) -> bool {
    let axes = |yaw: f64| {
        let (s, c) = yaw.sin_cos();
        [[c, s], [-s, c]]
    };
    let (aa, ba) = (axes(a.2), axes(b.2));
    let d = [b.0[0] - a.0[0], b.0[1] - a.0[1]];
    for ax in aa.iter().chain(ba.iter()) {
        let proj = |h: [f64; 2], u: [[f64; 2]; 2]| {
            h[0] * (u[0][0] * ax[0] + u[0][1] * ax[1]).abs()
                + h[1] * (u[1][0] * ax[0] + u[1][1] * ax[1]).abs()
        };
        let dist = (d[0] * ax[0] + d[1] * ax[1]).abs();
        if dist > proj(a.1, aa) + proj(b.1, ba) {
            return false;
        }
    }
    true
}
