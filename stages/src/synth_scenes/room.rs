//! Room layouts: floor, walls, ceiling and furniture as oriented boxes, with the ground-truth
//! affordance boxes and object list that follow from the furniture's semantics.
//!
//! Every furniture item is built in a local frame — origin on the floor at the centre of its
//! footprint, +y towards the side a person uses it from ("front"), z up — and placed by a yaw
//! that is a multiple of 90°, so its label boxes stay exact axis-aligned boxes in the map frame.
//! Placement is rejection sampling: an item's footprint plus the clear floor it needs in front
//! (its usage zone) may overlap no other item's footprint or usage zone, and must lie inside
//! the room.
//!
//! Ground truth (torso positions of the virtual skeletons, see `data/skeletons/`):
//! - **sitting-relaxing**: on a sofa or armchair seat, torso 0.15–0.35 m in front of the
//!   backrest cushion, 0.22–0.40 m above the seat, facing out of the backrest;
//! - **sitting-working**: on a chair at a desk with knee space or at a dining table, torso over
//!   the seat (±0.1 m), 0.25–0.45 m above it, facing the desk;
//! - **standing-working**: standing 0.18–0.42 m in front of a counter or workbench top (0.85–
//!   0.95 m high) along its length less 0.25 m at each end, torso 1.08–1.32 m above the floor,
//!   facing it, on floor that is clear of other furniture.
//!
//! θ ranges are ±0.3 rad around the facing direction ([`crate::core::geom::theta_facing`]).

use std::f64::consts::FRAC_PI_2;

use crate::core::affordance::Affordance;
use crate::core::formats::rooms::*;
use crate::core::geom::theta_facing;
use crate::core::rng::Rng;

use super::realism::Realism;

const WOOD: [u8; 3] = [150, 111, 72];
const DARK: [u8; 3] = [60, 60, 66];
const FABRIC: [u8; 3] = [70, 98, 140];
const WHITE: [u8; 3] = [225, 225, 218];
const GREY: [u8; 3] = [150, 150, 150];
const STEEL: [u8; 3] = [175, 180, 186];
const BLACK: [u8; 3] = [25, 25, 28];

/// How far an item's own annotation box reaches past its parts on each side, metres (a
/// sub-object's box — a monitor, a chair at a desk, clutter — grows by this in all, half on
/// each side): a scan's points carry depth noise of a few millimetres, and a point just
/// outside its object's box would be annotated as nothing.
const BOX_MARGIN_M: f64 = 0.02;

/// A furniture item under construction, in its local frame.
struct Item {
    class: &'static str,
    half: [f64; 2],
    /// Clear floor needed in front (local +y), metres.
    front_clear: f64,
    parts: Vec<Part>,
    /// How many of the first `parts` make the item's own object box (the rest are its
    /// sub-objects: a desk's monitors and chair); `None`: all of them.
    own: Option<usize>,
    /// Whether the item is an object itself (a row of chairs is only its chairs).
    own_object: bool,
    /// Its work top, if clutter may stand on it.
    top: Option<Top>,
    labels: Vec<LocalLabel>,
    objects: Vec<(&'static str, [f64; 3], [f64; 3], f64)>,
}

/// A work top in the item's frame: its x and y extents and height.
#[derive(Clone, Copy)]
struct Top {
    x: [f64; 2],
    y: [f64; 2],
    z: f64,
}

impl Top {
    /// A w × d top at height z, centred on the item's origin.
    fn centred(w: f64, d: f64, z: f64) -> Option<Self> {
        Some(Self {
            x: [-w / 2.0, w / 2.0],
            y: [-d / 2.0, d / 2.0],
            z,
        })
    }
}

/// A label in the item's local frame: ranges in x/y/z, facing as a local direction.
struct LocalLabel {
    affordance: Affordance,
    x: [f64; 2],
    y: [f64; 2],
    z: [f64; 2],
    /// Local facing direction (unit, axis-aligned).
    facing: [f64; 2],
}

fn bx(c: [f64; 3], size: [f64; 3], colour: [u8; 3]) -> Part {
    Part {
        center: c,
        half: [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0],
        yaw: 0.0,
        colour,
    }
}

/// A box from its min corner and size (local).
fn bmin(min: [f64; 3], size: [f64; 3], colour: [u8; 3]) -> Part {
    bx(
        [
            min[0] + size[0] / 2.0,
            min[1] + size[1] / 2.0,
            min[2] + size[2] / 2.0,
        ],
        size,
        colour,
    )
}

impl Item {
    fn new(class: &'static str, w: f64, d: f64, front_clear: f64) -> Self {
        Self {
            class,
            half: [w / 2.0, d / 2.0],
            front_clear,
            parts: vec![],
            own: None,
            own_object: true,
            top: None,
            labels: vec![],
            objects: vec![],
        }
    }
    /// The item's own box in its frame: centre and size, from 1.5 cm above the floor (the
    /// floor's points under it stay floor) to 2 cm above its top, 2 cm wider than its parts
    /// on every side (the scan's noisy points on its faces stay inside).
    fn own_box(&self) -> ([f64; 3], [f64; 3]) {
        let n = self.own.unwrap_or(self.parts.len());
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &self.parts[..n] {
            let (s, c) = p.yaw.sin_cos();
            let ext = [
                p.half[0] * c.abs() + p.half[1] * s.abs(),
                p.half[0] * s.abs() + p.half[1] * c.abs(),
                p.half[2],
            ];
            for k in 0..3 {
                lo[k] = lo[k].min(p.center[k] - ext[k]);
                hi[k] = hi[k].max(p.center[k] + ext[k]);
            }
        }
        for k in 0..2 {
            lo[k] -= BOX_MARGIN_M;
            hi[k] += BOX_MARGIN_M;
        }
        lo[2] = 0.015;
        hi[2] += BOX_MARGIN_M;
        (
            [
                (lo[0] + hi[0]) / 2.0,
                (lo[1] + hi[1]) / 2.0,
                (lo[2] + hi[2]) / 2.0,
            ],
            [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
        )
    }
    fn legs(&mut self, w: f64, d: f64, h: f64, t: f64, colour: [u8; 3]) {
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                self.parts.push(bx(
                    [sx * (w / 2.0 - t / 2.0), sy * (d / 2.0 - t / 2.0), h / 2.0],
                    [t, t, h],
                    colour,
                ));
            }
        }
    }
}

fn sofa(rng: &mut Rng, seats: u32) -> Item {
    let arm = 0.16;
    let seat_w = rng.range(0.55, 0.65);
    let w = f64::from(seats) * seat_w + 2.0 * arm;
    let d = rng.range(0.82, 0.95);
    let seat_h = rng.range(0.40, 0.45);
    let back_t = 0.2;
    let back_h = rng.range(0.78, 0.88);
    let mut it = Item::new(if seats == 1 { "armchair" } else { "sofa" }, w, d, 0.6);
    let (y0, y1) = (-d / 2.0, d / 2.0);
    it.parts.push(bmin(
        [-w / 2.0 + arm, y0 + back_t, 0.08],
        [w - 2.0 * arm, d - back_t, seat_h - 0.08],
        FABRIC,
    ));
    it.parts.push(bmin(
        [-w / 2.0, y0, 0.08],
        [w, back_t, back_h - 0.08],
        FABRIC,
    ));
    for sx in [-1.0, 1.0] {
        let x0 = if sx < 0.0 { -w / 2.0 } else { w / 2.0 - arm };
        it.parts.push(bmin(
            [x0, y0 + back_t, 0.08],
            [arm, d - back_t, 0.6 - 0.08],
            FABRIC,
        ));
    }
    it.legs(w, d, 0.08, 0.05, DARK);
    let ly = y0 + back_t;
    it.labels.push(LocalLabel {
        affordance: Affordance::SITTING_RELAXING,
        x: [-w / 2.0 + arm + 0.2, w / 2.0 - arm - 0.2],
        y: [ly + 0.15, ly + 0.35],
        z: [seat_h + 0.22, seat_h + 0.40],
        facing: [0.0, 1.0],
    });
    let _ = y1;
    it
}

fn office_chair(rng: &mut Rng) -> (Vec<Part>, f64) {
    // Centred at the seat centre, backrest towards local −y (the user faces +y).
    let s = rng.range(0.46, 0.52);
    let h = rng.range(0.44, 0.50);
    let mut p = vec![
        bx([0.0, 0.0, 0.03], [0.62, 0.62, 0.06], DARK),
        bx(
            [0.0, 0.0, (h - 0.06) / 2.0 + 0.06],
            [0.06, 0.06, h - 0.06 - 0.06],
            STEEL,
        ),
        bx([0.0, 0.0, h - 0.04], [s, s, 0.08], BLACK),
        bx([0.0, -s / 2.0 + 0.04, h + 0.3], [s * 0.9, 0.06, 0.5], BLACK),
    ];
    p.push(bx(
        [0.0, -s / 2.0 + 0.04, h + 0.03],
        [0.05, 0.05, 0.1],
        STEEL,
    ));
    (p, h)
}

fn dining_chair(rng: &mut Rng) -> (Vec<Part>, f64) {
    let s = rng.range(0.40, 0.45);
    let h = rng.range(0.44, 0.47);
    let t = 0.035;
    let mut p = Vec::new();
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            p.push(bx(
                [
                    sx * (s / 2.0 - t / 2.0),
                    sy * (s / 2.0 - t / 2.0),
                    (h - 0.03) / 2.0,
                ],
                [t, t, h - 0.03],
                WOOD,
            ));
        }
    }
    p.push(bx([0.0, 0.0, h - 0.015], [s, s, 0.03], WOOD));
    p.push(bx([0.0, -s / 2.0 + 0.015, h + 0.25], [s, 0.03, 0.45], WOOD));
    (p, h)
}

fn place_local(parts: &[Part], dx: f64, dy: f64, yaw: f64) -> Vec<Part> {
    let (s, c) = yaw.sin_cos();
    parts
        .iter()
        .map(|p| Part {
            center: [
                dx + c * p.center[0] - s * p.center[1],
                dy + s * p.center[0] + c * p.center[1],
                p.center[2],
            ],
            half: p.half,
            yaw: p.yaw + yaw,
            colour: p.colour,
        })
        .collect()
}

fn desk(rng: &mut Rng, with_chair: bool, drawers: bool, monitors: u32) -> Item {
    let w = rng.range(1.2, 1.6);
    let d = rng.range(0.7, 0.8);
    let h = rng.range(0.72, 0.76);
    // Footprint includes the chair zone in front: the desk top spans local y ∈ [−D/2, D/2 − 0.75].
    let chair_zone = 0.75;
    let total_d = d + chair_zone;
    let mut it = Item::new("desk", w, total_d, 0.35);
    let y0 = -total_d / 2.0;
    let top_front = y0 + d;
    it.parts
        .push(bmin([-w / 2.0, y0, h - 0.03], [w, d, 0.03], WOOD));
    // Side panels leave the knee space open; a drawer block replaces one side.
    let t = 0.03;
    it.parts
        .push(bmin([-w / 2.0, y0, 0.0], [t, d, h - 0.03], WOOD));
    if drawers {
        it.parts.push(bmin(
            [w / 2.0 - 0.42, y0, 0.0],
            [0.42, d - 0.05, h - 0.03],
            WHITE,
        ));
    } else {
        it.parts
            .push(bmin([w / 2.0 - t, y0, 0.0], [t, d, h - 0.03], WOOD));
    }
    it.parts
        .push(bmin([-w / 2.0, y0, 0.3], [w, 0.02, h - 0.33], WOOD));
    it.own = Some(it.parts.len());
    it.top = Some(Top {
        x: [-w / 2.0, w / 2.0],
        y: [y0, top_front],
        z: h,
    });
    let knee_cx = if drawers { -0.21 } else { 0.0 };
    for k in 0..monitors {
        let mw = rng.range(0.5, 0.62);
        let cx = if monitors == 1 {
            knee_cx
        } else {
            knee_cx + (f64::from(k) - 0.5) * (mw + 0.04)
        };
        let my = y0 + 0.18;
        it.parts
            .push(bx([cx, my, h + 0.01], [0.22, 0.18, 0.02], DARK));
        it.parts
            .push(bx([cx, my - 0.03, h + 0.11], [0.05, 0.03, 0.2], DARK));
        let mh = rng.range(0.32, 0.38);
        let screen = [cx, my, h + 0.12 + mh / 2.0];
        it.parts.push(bx(screen, [mw, 0.04, mh], BLACK));
        it.objects.push(("monitor", screen, [mw, 0.04, mh], 0.0));
    }
    let kb = [knee_cx, top_front - 0.2, h + 0.015];
    it.parts.push(bx(kb, [0.44, 0.14, 0.03], GREY));
    it.objects.push(("keyboard", kb, [0.44, 0.14, 0.03], 0.0));
    if with_chair {
        let (cp, sh) = office_chair(rng);
        let cy = top_front + rng.range(0.32, 0.45);
        // The chair's user faces the desk (local −y): rotate the chair by π.
        it.parts
            .extend(place_local(&cp, knee_cx, cy, std::f64::consts::PI));
        it.objects.push((
            "chair",
            // The box from the floor to the top of the backrest (it was centred at half the
            // seat's height, cutting the backrest off at 0.275 m above the seat).
            [knee_cx, cy, (sh + 0.55) / 2.0],
            [0.6, 0.6, sh + 0.55],
            std::f64::consts::PI,
        ));
        it.labels.push(LocalLabel {
            affordance: Affordance::SITTING_WORKING,
            x: [knee_cx - 0.1, knee_cx + 0.1],
            y: [cy - 0.1 + 0.03, cy + 0.1 + 0.03],
            z: [sh + 0.25, sh + 0.45],
            facing: [0.0, -1.0],
        });
    }
    it
}

fn dining_set(rng: &mut Rng) -> Item {
    let tw = rng.range(1.2, 1.7);
    let td = rng.range(0.8, 0.95);
    let th = rng.range(0.73, 0.76);
    let chair_zone = 0.65;
    let mut it = Item::new("dining_table", tw, td + 2.0 * chair_zone, 0.0);
    it.parts
        .push(bx([0.0, 0.0, th - 0.02], [tw, td, 0.04], WOOD));
    it.legs(tw - 0.1, td - 0.1, th - 0.04, 0.06, WOOD);
    it.own = Some(it.parts.len());
    it.top = Top::centred(tw, td, th);
    let per_side = if tw > 1.45 { 2 } else { 1 };
    for side in [-1.0f64, 1.0] {
        for k in 0..per_side {
            if rng.chance(0.15) {
                continue; // an empty place
            }
            let cx = if per_side == 1 {
                0.0
            } else {
                (f64::from(k) - 0.5) * tw / 2.0
            };
            let cy = side * (td / 2.0 + rng.range(0.22, 0.32));
            let (cp, sh) = dining_chair(rng);
            // Chair backrest away from the table: the sitter faces the table (−side · y).
            let yaw = if side > 0.0 {
                std::f64::consts::PI
            } else {
                0.0
            };
            it.parts.extend(place_local(&cp, cx, cy, yaw));
            it.objects.push((
                "chair",
                [cx, cy, (sh + 0.45) / 2.0],
                [0.45, 0.45, sh + 0.45],
                yaw,
            ));
            it.labels.push(LocalLabel {
                affordance: Affordance::SITTING_WORKING,
                x: [cx - 0.1, cx + 0.1],
                y: [cy - 0.1 + side * 0.03, cy + 0.1 + side * 0.03],
                z: [sh + 0.25, sh + 0.45],
                facing: [0.0, -side],
            });
        }
    }
    it
}

fn counter(rng: &mut Rng, wall_cabinets: bool) -> Item {
    let l = rng.range(1.2, 2.6);
    let d = 0.6;
    let h = rng.range(0.88, 0.92);
    let mut it = Item::new("counter", l, d, 0.8);
    it.parts.push(bmin(
        [-l / 2.0, -d / 2.0 + 0.05, 0.0],
        [l, d - 0.1, 0.1],
        DARK,
    ));
    it.parts.push(bmin(
        [-l / 2.0, -d / 2.0, 0.1],
        [l, d - 0.05, h - 0.14],
        WHITE,
    ));
    it.parts
        .push(bmin([-l / 2.0, -d / 2.0, h - 0.04], [l, d, 0.04], GREY));
    if wall_cabinets {
        it.parts
            .push(bmin([-l / 2.0, -d / 2.0, 1.45], [l, 0.35, 0.7], WHITE));
    }
    it.top = Top::centred(l, d, h);
    standing_label(&mut it, l, d / 2.0);
    it
}

fn workbench(rng: &mut Rng) -> Item {
    let l = rng.range(1.4, 2.0);
    let d = rng.range(0.7, 0.8);
    let h = rng.range(0.86, 0.94);
    let mut it = Item::new("workbench", l, d, 0.8);
    it.parts.push(bx([0.0, 0.0, h - 0.03], [l, d, 0.06], WOOD));
    it.legs(l, d, h - 0.06, 0.07, STEEL);
    it.parts
        .push(bx([0.0, 0.0, 0.2], [l - 0.1, d - 0.1, 0.03], WOOD));
    it.top = Top::centred(l, d, h);
    standing_label(&mut it, l, d / 2.0);
    it
}

fn standing_label(it: &mut Item, l: f64, front: f64) {
    it.labels.push(LocalLabel {
        affordance: Affordance::STANDING_WORKING,
        x: [-l / 2.0 + 0.25, l / 2.0 - 0.25],
        y: [front + 0.18, front + 0.42],
        z: [1.08, 1.32],
        facing: [0.0, -1.0],
    });
}

fn shelf(rng: &mut Rng) -> Item {
    let w = rng.range(0.8, 1.2);
    let d = rng.range(0.3, 0.4);
    let h = rng.range(1.6, 2.0);
    let mut it = Item::new("shelf", w, d, 0.3);
    let t = 0.025;
    for sx in [-1.0, 1.0] {
        it.parts.push(bx(
            [sx * (w / 2.0 - t / 2.0), 0.0, h / 2.0],
            [t, d, h],
            WOOD,
        ));
    }
    it.parts
        .push(bx([0.0, -d / 2.0 + 0.005, h / 2.0], [w, 0.01, h], WOOD));
    let boards = rng.int(4, 5);
    for k in 0..=boards {
        let z = f64::from(k) * (h - t) / f64::from(boards) + t / 2.0;
        it.parts.push(bx([0.0, 0.0, z], [w - 2.0 * t, d, t], WOOD));
    }
    it
}

fn cabinet(rng: &mut Rng) -> Item {
    let w = rng.range(0.6, 1.2);
    let d = rng.range(0.4, 0.55);
    let h = rng.range(0.75, 1.25);
    let mut it = Item::new("cabinet", w, d, 0.3);
    it.parts.push(bx([0.0, 0.0, h / 2.0], [w, d, h], WHITE));
    it
}

fn partition(rng: &mut Rng) -> Item {
    let l = rng.range(1.2, 1.8);
    let h = rng.range(1.2, 1.6);
    let mut it = Item::new("partition", l, 0.06, 0.0);
    it.parts.push(bx([0.0, 0.0, h / 2.0], [l, 0.05, h], GREY));
    it
}

fn coffee_table(rng: &mut Rng) -> Item {
    let w = rng.range(0.9, 1.2);
    let d = rng.range(0.5, 0.6);
    let h = rng.range(0.4, 0.46);
    let mut it = Item::new("coffee_table", w, d, 0.0);
    it.parts.push(bx([0.0, 0.0, h - 0.02], [w, d, 0.04], WOOD));
    it.legs(w, d, h - 0.04, 0.05, WOOD);
    it.top = Top::centred(w, d, h);
    it
}

fn clutter(rng: &mut Rng) -> Item {
    let s = [
        rng.range(0.2, 0.6),
        rng.range(0.2, 0.6),
        rng.range(0.15, 0.5),
    ];
    let mut it = Item::new("box", s[0], s[1], 0.0);
    it.parts.push(bx([0.0, 0.0, s[2] / 2.0], s, [160, 130, 90]));
    it
}

const GREEN: [u8; 3] = [62, 120, 58];
const TERRACOTTA: [u8; 3] = [170, 92, 60];

/// A chair where nobody works: alone, its user facing local +y (into the room when its back
/// is to a wall).
fn spare_chair(rng: &mut Rng) -> Item {
    let office = rng.chance(0.5);
    let (parts, _) = if office {
        office_chair(rng)
    } else {
        dining_chair(rng)
    };
    let half = if office { 0.31 } else { 0.23 };
    let mut it = Item::new("chair", 2.0 * half, 2.0 * half, 0.3);
    it.parts = parts;
    it
}

/// A row of 2–4 dining chairs side by side, all facing local +y (a waiting area's).
fn chair_row(rng: &mut Rng) -> Item {
    let n = rng.int(2, 4);
    let pitch = rng.range(0.5, 0.6);
    let w = f64::from(n) * pitch;
    let mut it = Item::new("chair_row", w, 0.48, 0.35);
    it.own_object = false;
    for k in 0..n {
        let cx = -w / 2.0 + pitch * (f64::from(k) + 0.5);
        let (cp, sh) = dining_chair(rng);
        it.parts.extend(place_local(&cp, cx, 0.0, 0.0));
        it.objects.push((
            "chair",
            [cx, 0.0, (sh + 0.45) / 2.0],
            [0.45, 0.45, sh + 0.45],
            0.0,
        ));
    }
    it
}

/// Something on the floor that affords nothing: a plant, a floor lamp, a bin or a box.
fn distractor(rng: &mut Rng) -> Item {
    match rng.int(0, 3) {
        0 => {
            let pot = rng.range(0.25, 0.4);
            let ph = rng.range(0.25, 0.4);
            let leaf = rng.range(0.4, 0.7);
            let lh = rng.range(0.4, 1.1);
            let mut it = Item::new("plant", leaf, leaf, 0.0);
            it.parts
                .push(bx([0.0, 0.0, ph / 2.0], [pot, pot, ph], TERRACOTTA));
            it.parts
                .push(bx([0.0, 0.0, ph + lh / 2.0], [leaf, leaf, lh], GREEN));
            it
        }
        1 => {
            let h = rng.range(1.4, 1.8);
            let shade = rng.range(0.3, 0.45);
            let mut it = Item::new("lamp", shade, shade, 0.0);
            it.parts.push(bx([0.0, 0.0, 0.015], [0.3, 0.3, 0.03], DARK));
            it.parts
                .push(bx([0.0, 0.0, h / 2.0], [0.03, 0.03, h], STEEL));
            it.parts
                .push(bx([0.0, 0.0, h + 0.12], [shade, shade, 0.25], WHITE));
            it
        }
        2 => {
            let w = rng.range(0.25, 0.4);
            let h = rng.range(0.3, 0.6);
            let mut it = Item::new("bin", w, w, 0.0);
            it.parts.push(bx([0.0, 0.0, h / 2.0], [w, w, h], GREY));
            it
        }
        _ => clutter(rng),
    }
}

/// Clutter on an item's work top: 1–4 of books, cups, a desk lamp, a small plant, each its
/// own object on the item.
fn add_surface_clutter(it: &mut Item, rng: &mut Rng) {
    let Some(top) = it.top else {
        return;
    };
    // What stands on the top is not part of the item's own box.
    it.own.get_or_insert(it.parts.len());
    for _ in 0..rng.int(1, 4) {
        let (class, size, colour): (&'static str, [f64; 3], [u8; 3]) = match rng.int(0, 3) {
            0 => (
                "books",
                [
                    rng.range(0.15, 0.3),
                    rng.range(0.2, 0.3),
                    rng.range(0.03, 0.12),
                ],
                [120, 40, 40],
            ),
            1 => ("cup", [0.09, 0.09, rng.range(0.08, 0.12)], WHITE),
            2 => ("lamp", [0.15, 0.15, rng.range(0.35, 0.5)], DARK),
            _ => ("plant", [0.14, 0.14, rng.range(0.2, 0.35)], GREEN),
        };
        let m = 0.5 * size[0].max(size[1]) + 0.02;
        if top.x[1] - top.x[0] < 2.0 * m || top.y[1] - top.y[0] < 2.0 * m {
            continue;
        }
        let c = [
            rng.range(top.x[0] + m, top.x[1] - m),
            rng.range(top.y[0] + m, top.y[1] - m),
            top.z + size[2] / 2.0,
        ];
        let yaw = rng.range(0.0, std::f64::consts::PI);
        it.parts.push(Part {
            center: c,
            half: [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0],
            yaw,
            colour,
        });
        it.objects.push((class, c, size, yaw));
    }
}

struct Placer {
    size: [f64; 2],
    taken: Vec<([f64; 2], [f64; 2], f64)>,
    /// The realism knobs' own draws (a free yaw's offset from the lattice, a wall jitter), so
    /// that turning a knob off leaves the base stream's draws where they were.
    yaw_rng: Rng,
    jitter_rng: Rng,
}

impl Placer {
    /// The footprint and the usage zone of an item placed at (c, yaw).
    fn zones(it: &Item, c: [f64; 2], yaw: f64) -> Vec<([f64; 2], [f64; 2], f64)> {
        let (s, co) = yaw.sin_cos();
        let mut z = vec![(c, [it.half[0] + 0.03, it.half[1] + 0.03], yaw)];
        if it.front_clear > 0.0 {
            let ly = it.half[1] + it.front_clear / 2.0;
            z.push((
                [c[0] - s * ly, c[1] + co * ly],
                [it.half[0], it.front_clear / 2.0],
                yaw,
            ));
        }
        z
    }
    fn fits(&self, it: &Item, c: [f64; 2], yaw: f64) -> bool {
        let zones = Self::zones(it, c, yaw);
        for (zc, zh, zy) in &zones {
            let (s, co) = zy.sin_cos();
            let ex = zh[0] * co.abs() + zh[1] * s.abs();
            let ey = zh[0] * s.abs() + zh[1] * co.abs();
            // The 3 cm clearance may touch the walls.
            let tol = 0.035;
            if zc[0] - ex < -tol
                || zc[0] + ex > self.size[0] + tol
                || zc[1] - ey < -tol
                || zc[1] + ey > self.size[1] + tol
            {
                return false;
            }
            if self.taken.iter().any(|t| obb_overlap(*t, (*zc, *zh, *zy))) {
                return false;
            }
        }
        true
    }
    /// Try to place against a wall (back to the wall, turned off it by up to `jitter`) or
    /// free-standing (at any yaw with `free_yaw`, else a multiple of 90°).
    fn place(
        &mut self,
        rng: &mut Rng,
        it: &Item,
        against_wall: bool,
        realism: &Realism,
    ) -> Option<([f64; 2], f64)> {
        for _ in 0..200 {
            let (c, yaw) = if against_wall {
                let wall = rng.int(0, 3);
                let j = if realism.wall_yaw_jitter_rad > 0.0 {
                    self.jitter_rng
                        .range(-realism.wall_yaw_jitter_rad, realism.wall_yaw_jitter_rad)
                } else {
                    0.0
                };
                // The footprint's extents along the wall and out of it, turned by j.
                let (sj, cj) = j.sin_cos();
                let along = it.half[0] * cj.abs() + it.half[1] * sj.abs();
                let out = it.half[0] * sj.abs() + it.half[1] * cj.abs();
                // yaw so that local +y points into the room.
                match wall {
                    0 => ([rng.range(along, self.size[0] - along), out + 0.01], j),
                    1 => (
                        [
                            self.size[0] - out - 0.01,
                            rng.range(along, self.size[1] - along),
                        ],
                        FRAC_PI_2 + j,
                    ),
                    2 => (
                        [
                            rng.range(along, self.size[0] - along),
                            self.size[1] - out - 0.01,
                        ],
                        std::f64::consts::PI + j,
                    ),
                    _ => (
                        [out + 0.01, rng.range(along, self.size[1] - along)],
                        (3.0 * FRAC_PI_2 + j).rem_euclid(std::f64::consts::TAU),
                    ),
                }
            } else {
                // The lattice draw always comes from the base stream; a free yaw adds an offset
                // of its own stream, uniform over the quarter turn (so uniform over the circle).
                let lattice = f64::from(rng.int(0, 3)) * FRAC_PI_2;
                let yaw = if realism.free_yaw {
                    lattice + self.yaw_rng.range(0.0, FRAC_PI_2)
                } else {
                    lattice
                };
                let m = it.half[0].max(it.half[1]) + 0.3;
                if self.size[0] < 2.0 * m || self.size[1] < 2.0 * m {
                    return None;
                }
                (
                    [
                        rng.range(m, self.size[0] - m),
                        rng.range(m, self.size[1] - m),
                    ],
                    yaw,
                )
            };
            if self.fits(it, c, yaw) {
                self.taken.extend(Self::zones(it, c, yaw));
                return Some((c, yaw));
            }
        }
        None
    }
}

/// The realism knobs' streams (sub-streams of a room's `knobs` seed): each knob draws only
/// from its own, so turning one off leaves every other draw of the room where it was.
const NOTCH: u64 = 1;
const JITTER: u64 = 2;
const SPARE: u64 = 3;
const DISTRACT: u64 = 4;
const CLUTTER: u64 = 5;
const YAW: u64 = 6;

/// Which stream places a planned item.
#[derive(Clone, Copy)]
enum Stream {
    Base,
    Spare,
    Distract,
}

/// Generate one room: its layout from `rng`, the realism knobs' extras from sub-streams of
/// `knobs` (one per knob).
pub fn generate(
    id: &str,
    kind: RoomKind,
    size_range: [f64; 2],
    realism: &Realism,
    rng: &mut Rng,
    knobs: u64,
) -> Room {
    let size = [
        rng.range(size_range[0], size_range[1]),
        rng.range(size_range[0], size_range[1]),
    ];
    let height = rng.range(2.5, 2.9);
    let mut room = Room {
        id: id.to_owned(),
        kind,
        size,
        height,
        parts: vec![],
        footprints: vec![],
        labels: vec![],
        objects: vec![],
    };
    let t = 0.1;
    let (w, d) = (size[0], size[1]);
    room.parts.push(bmin(
        [-t, -t, -t],
        [w + 2.0 * t, d + 2.0 * t, t],
        [120, 110, 100],
    ));
    room.parts
        .push(bmin([-t, -t, height], [w + 2.0 * t, d + 2.0 * t, t], WHITE));
    room.parts
        .push(bmin([-t, -t, 0.0], [w + 2.0 * t, t, height], WHITE));
    room.parts
        .push(bmin([-t, d, 0.0], [w + 2.0 * t, t, height], WHITE));
    room.parts.push(bmin([-t, 0.0, 0.0], [t, d, height], WHITE));
    room.parts.push(bmin([w, 0.0, 0.0], [t, d, height], WHITE));
    // The shell as objects, each box reaching 3 cm into the room so the scan's noisy points
    // on it fall inside (a furniture box, being smaller, still takes its own points).
    let e = 0.03;
    let shell = [
        (
            "floor",
            "floor",
            [w / 2.0, d / 2.0, (e - t) / 2.0],
            [w, d, t + e],
        ),
        (
            "ceiling",
            "ceiling",
            [w / 2.0, d / 2.0, height + (t - e) / 2.0],
            [w, d, t + e],
        ),
        (
            "wall_0",
            "wall",
            [w / 2.0, (e - t) / 2.0, height / 2.0],
            [w, t + e, height],
        ),
        (
            "wall_1",
            "wall",
            [w / 2.0, d + (t - e) / 2.0, height / 2.0],
            [w, t + e, height],
        ),
        (
            "wall_2",
            "wall",
            [(e - t) / 2.0, d / 2.0, height / 2.0],
            [t + e, d, height],
        ),
        (
            "wall_3",
            "wall",
            [w + (t - e) / 2.0, d / 2.0, height / 2.0],
            [t + e, d, height],
        ),
    ];
    for (oid, class, center, size) in shell {
        room.objects.push(Object {
            id: oid.to_owned(),
            class: class.to_owned(),
            center,
            yaw: 0.0,
            size,
            on: String::new(),
        });
    }
    let mut placer = Placer {
        size,
        taken: vec![],
        yaw_rng: Rng::stream(knobs, YAW),
        jitter_rng: Rng::stream(knobs, JITTER),
    };
    // An L-shaped room: a solid block in one corner, floor to ceiling.
    let mut notch = Rng::stream(knobs, NOTCH);
    if realism.notched_rooms > 0.0 && notch.chance(realism.notched_rooms) {
        let nx = w * notch.range(0.25, 0.4);
        let ny = d * notch.range(0.25, 0.4);
        let corner = notch.int(0, 3);
        let x0 = if corner.is_multiple_of(2) {
            0.0
        } else {
            w - nx
        };
        let y0 = if corner < 2 { 0.0 } else { d - ny };
        room.parts
            .push(bmin([x0, y0, 0.0], [nx, ny, height], WHITE));
        let c = [x0 + nx / 2.0, y0 + ny / 2.0];
        room.footprints.push((c, [nx / 2.0, ny / 2.0], 0.0));
        placer
            .taken
            .push((c, [nx / 2.0 + 0.03, ny / 2.0 + 0.03], 0.0));
        room.objects.push(Object {
            id: "wall_4".to_owned(),
            class: "wall".to_owned(),
            center: [c[0], c[1], height / 2.0],
            yaw: 0.0,
            size: [nx + 2.0 * e, ny + 2.0 * e, height],
            on: String::new(),
        });
    }

    let area = w * d;
    let mut plan: Vec<(Item, bool)> = Vec::new();
    let mut extras: Vec<(Item, bool, Stream)> = Vec::new();
    let n_big = ((area / 9.0).ceil() as u32).clamp(1, 6);
    match kind {
        RoomKind::Office => {
            for _ in 0..n_big.max(2) {
                let drawers = rng.chance(0.5);
                let mons = rng.int(1, 2);
                let chair = rng.chance(0.85);
                let item = desk(rng, chair, drawers, mons);
                plan.push((item, rng.chance(0.7)));
            }
            if rng.chance(0.6) {
                plan.push((partition(rng), false));
            }
            plan.push((shelf(rng), true));
            plan.push((cabinet(rng), true));
        }
        RoomKind::LivingRoom => {
            let seats = rng.int(2, 3);
            plan.push((sofa(rng, seats), true));
            for _ in 0..rng.int(1, 2) {
                plan.push((sofa(rng, 1), rng.chance(0.5)));
            }
            if n_big > 2 {
                let seats = rng.int(2, 3);
                plan.push((sofa(rng, seats), true));
            }
            plan.push((coffee_table(rng), false));
            plan.push((shelf(rng), true));
            plan.push((cabinet(rng), true));
        }
        RoomKind::Kitchen => {
            let cab = rng.chance(0.6);
            plan.push((counter(rng, cab), true));
            if n_big > 1 {
                let cab = rng.chance(0.5);
                plan.push((counter(rng, cab), true));
            }
            plan.push((workbench(rng), rng.chance(0.5)));
            plan.push((dining_set(rng), false));
            plan.push((shelf(rng), true));
        }
        RoomKind::Mixed => {
            let drawers = rng.chance(0.5);
            plan.push((desk(rng, true, drawers, 1), true));
            let seats = rng.int(1, 3);
            plan.push((sofa(rng, seats), true));
            plan.push((counter(rng, false), true));
            if rng.chance(0.5) {
                plan.push((dining_set(rng), false));
            }
            plan.push((cabinet(rng), true));
        }
    }
    for _ in 0..rng.int(1, 3 + (area / 12.0) as u32) {
        plan.push((clutter(rng), rng.chance(0.3)));
    }
    let mut spare = Rng::stream(knobs, SPARE);
    if realism.spare_chairs[1] > 0 {
        for _ in 0..spare.int(realism.spare_chairs[0], realism.spare_chairs[1]) {
            if spare.chance(0.3) {
                extras.push((chair_row(&mut spare), true, Stream::Spare));
            } else {
                let wall = spare.chance(0.6);
                extras.push((spare_chair(&mut spare), wall, Stream::Spare));
            }
        }
    }
    let mut distract = Rng::stream(knobs, DISTRACT);
    if realism.distractors[1] > 0 {
        for _ in 0..distract.int(realism.distractors[0], realism.distractors[1]) {
            let wall = distract.chance(0.6);
            extras.push((distractor(&mut distract), wall, Stream::Distract));
        }
    }
    if realism.surface_clutter > 0.0 {
        let mut clutter_rng = Rng::stream(knobs, CLUTTER);
        for (it, _) in &mut plan {
            if it.top.is_some() && clutter_rng.chance(realism.surface_clutter) {
                add_surface_clutter(it, &mut clutter_rng);
            }
        }
    }
    let mut counts: std::collections::BTreeMap<&str, u32> = std::collections::BTreeMap::new();
    // The room's own furniture first, then the knobs' extras, each placed by its stream.
    let planned = plan
        .into_iter()
        .map(|(it, wall)| (it, wall, Stream::Base))
        .chain(extras);
    for (it, wall, stream) in planned {
        let r = match stream {
            Stream::Base => &mut *rng,
            Stream::Spare => &mut spare,
            Stream::Distract => &mut distract,
        };
        let Some((c, yaw)) = placer.place(r, &it, wall, realism) else {
            continue;
        };
        let n = counts.entry(it.class).or_default();
        let item_id = format!("{}_{n}", it.class);
        *n += 1;
        room.footprints.push((c, it.half, yaw));
        room.parts.extend(place_local(&it.parts, c[0], c[1], yaw));
        let (s, co) = yaw.sin_cos();
        let to_world = |x: f64, y: f64| [c[0] + co * x - s * y, c[1] + s * x + co * y];
        for l in &it.labels {
            let f = [
                co * l.facing[0] - s * l.facing[1],
                s * l.facing[0] + co * l.facing[1],
            ];
            let th = theta_facing(f[0], f[1]);
            // Off the map axes, the label is covered by axis-aligned squares inside it.
            let centre = to_world((l.x[0] + l.x[1]) / 2.0, (l.y[0] + l.y[1]) / 2.0);
            let half = [(l.x[1] - l.x[0]) / 2.0, (l.y[1] - l.y[0]) / 2.0];
            for (x, y) in crate::core::geom::rect_boxes(centre, [co, s], half) {
                room.labels.push(LabelBox {
                    affordance: l.affordance,
                    x,
                    y,
                    z: l.z,
                    theta: [th - THETA_TOL_RAD, th + THETA_TOL_RAD],
                    source: item_id.clone(),
                });
            }
        }
        if it.own_object {
            let (lc, sz) = it.own_box();
            let p = to_world(lc[0], lc[1]);
            room.objects.push(Object {
                id: item_id.clone(),
                class: it.class.to_owned(),
                center: [p[0], p[1], lc[2]],
                yaw: yaw.rem_euclid(std::f64::consts::TAU),
                size: sz,
                on: String::new(),
            });
        }
        for (k, (class, lc, sz, oyaw)) in it.objects.iter().enumerate() {
            let p = to_world(lc[0], lc[1]);
            room.objects.push(Object {
                id: format!("{item_id}/{class}_{k}"),
                class: (*class).to_owned(),
                center: [p[0], p[1], lc[2]],
                yaw: (yaw + oyaw).rem_euclid(std::f64::consts::TAU),
                size: [
                    sz[0] + BOX_MARGIN_M,
                    sz[1] + BOX_MARGIN_M,
                    sz[2] + BOX_MARGIN_M,
                ],
                on: if *class == "chair" || !it.own_object {
                    String::new()
                } else {
                    item_id.clone()
                },
            });
        }
    }
    room
}

impl Room {
    /// Distance from `p` to the nearest solid (floor, walls, ceiling, furniture).
    pub fn distance_to_solids(&self, p: [f64; 3]) -> f64 {
        self.parts
            .iter()
            .map(|b| b.distance(p))
            .fold(f64::INFINITY, f64::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rooms_are_deterministic_and_non_overlapping() {
        for (i, kind) in RoomKind::ALL.iter().enumerate() {
            let a = generate(
                "r",
                *kind,
                [4.0, 8.0],
                &Realism::TIDY,
                &mut Rng::stream(5, i as u64),
                7,
            );
            let b = generate(
                "r",
                *kind,
                [4.0, 8.0],
                &Realism::TIDY,
                &mut Rng::stream(5, i as u64),
                7,
            );
            assert_eq!(a, b);
            for (j, f) in a.footprints.iter().enumerate() {
                for g in &a.footprints[j + 1..] {
                    assert!(!obb_overlap(*f, *g), "{kind:?}: overlapping furniture");
                }
            }
            assert!(!a.labels.is_empty(), "{kind:?} has no affordances");
            for l in &a.labels {
                assert!(l.x[0] <= l.x[1] && l.y[0] <= l.y[1] && l.z[0] < l.z[1]);
                assert!(
                    l.x[0] >= 0.0 && l.x[1] <= a.size[0] && l.y[0] >= 0.0 && l.y[1] <= a.size[1],
                    "{l:?}"
                );
            }
        }
    }

    /// The realistic preset makes what the tidy one never does — chairs with no work top
    /// near, furniture off the 90° lattice, clutter on work tops, things that afford nothing,
    /// L-shaped rooms — still without overlaps, and every object's box inside the room.
    #[test]
    fn realistic_rooms_break_the_generators_leaks() {
        let (mut lone_chairs, mut turned_seats, mut cluttered, mut distractors, mut notched) =
            (0, 0, 0, 0, 0);
        for i in 0..24u64 {
            let kind = RoomKind::ALL[i as usize % 4];
            let r = generate(
                "r",
                kind,
                [4.0, 7.0],
                &Realism::REALISTIC,
                &mut Rng::stream(11, i),
                100 + i,
            );
            for (j, f) in r.footprints.iter().enumerate() {
                for g in &r.footprints[j + 1..] {
                    assert!(!obb_overlap(*f, *g), "{kind:?} {i}: overlapping furniture");
                }
            }
            let tops: Vec<&Object> = r
                .objects
                .iter()
                .filter(|o| ["desk", "dining_table"].contains(&o.class.as_str()))
                .collect();
            for o in &r.objects {
                let off = (o.yaw / FRAC_PI_2 - (o.yaw / FRAC_PI_2).round()).abs() * FRAC_PI_2;
                let near_top = tops.iter().any(|t| {
                    (t.center[0] - o.center[0]).hypot(t.center[1] - o.center[1])
                        < 1.5 + t.size[0].max(t.size[1]) / 2.0
                });
                match o.class.as_str() {
                    "chair" if !near_top => lone_chairs += 1,
                    "sofa" | "armchair" if off > 10f64.to_radians() => turned_seats += 1,
                    "books" | "cup" | "lamp" | "plant" if !o.on.is_empty() => cluttered += 1,
                    "plant" | "lamp" | "bin" if o.on.is_empty() => distractors += 1,
                    _ => {}
                }
                if o.id == "wall_4" {
                    notched += 1;
                }
                if !["floor", "ceiling"].contains(&o.class.as_str()) && o.class != "wall" {
                    assert!(
                        o.center[0] > 0.0
                            && o.center[0] < r.size[0]
                            && o.center[1] > 0.0
                            && o.center[1] < r.size[1],
                        "{o:?} outside the room"
                    );
                }
            }
            for l in &r.labels {
                assert!(
                    l.x[0] <= l.x[1] && l.y[0] <= l.y[1] && l.z[0] < l.z[1],
                    "{l:?}"
                );
            }
        }
        assert!(
            lone_chairs >= 5,
            "{lone_chairs} chairs with no desk or table near"
        );
        assert!(turned_seats >= 2, "{turned_seats} sofas off the lattice");
        assert!(cluttered >= 10, "{cluttered} things on work tops");
        assert!(distractors >= 10, "{distractors} plants, lamps, bins");
        assert!(notched >= 3, "{notched} L-shaped rooms");
    }

    /// Each realism knob draws from a stream of its own: turning spare chairs, distractors
    /// or clutter off leaves the room's own furniture exactly where it was, so an ablation
    /// compares the same rooms.
    #[test]
    fn a_knob_turned_off_leaves_the_rest_of_the_room() {
        let own = |r: &Room| -> Vec<Object> {
            let base = [
                "desk",
                "sofa",
                "armchair",
                "dining_table",
                "counter",
                "workbench",
                "shelf",
                "cabinet",
                "partition",
                "coffee_table",
                "floor",
                "ceiling",
                "wall",
            ];
            r.objects
                .iter()
                .filter(|o| {
                    let head = o.id.split('/').next().unwrap_or_default();
                    let class = head.rsplit_once('_').map_or(head, |(c, _)| c);
                    let on_a_top = !o.on.is_empty()
                        && ["books", "cup", "lamp", "plant"].contains(&o.class.as_str());
                    base.contains(&class) && !on_a_top
                })
                .cloned()
                .collect()
        };
        for i in 0..12u64 {
            let kind = RoomKind::ALL[i as usize % 4];
            let make = |r: Realism| generate("r", kind, [4.0, 7.0], &r, &mut Rng::stream(2, i), i);
            let full = make(Realism::REALISTIC);
            for off in [
                Realism {
                    spare_chairs: [0, 0],
                    ..Realism::REALISTIC
                },
                Realism {
                    distractors: [0, 0],
                    ..Realism::REALISTIC
                },
                Realism {
                    surface_clutter: 0.0,
                    ..Realism::REALISTIC
                },
            ] {
                assert_eq!(own(&make(off)), own(&full), "room {i}, {off:?}");
            }
        }
    }

    /// The tidy preset is the generator as it was: the realism knobs at their tidy values
    /// draw nothing from the stream, so the same seed gives the same rooms.
    #[test]
    fn the_tidy_preset_draws_nothing_new() {
        for i in 0..8u64 {
            let kind = RoomKind::ALL[i as usize % 4];
            let a = generate(
                "r",
                kind,
                [4.0, 7.0],
                &Realism::TIDY,
                &mut Rng::stream(3, i),
                7,
            );
            assert!(a.objects.iter().all(|o| o.yaw.rem_euclid(FRAC_PI_2) < 1e-9
                || FRAC_PI_2 - o.yaw.rem_euclid(FRAC_PI_2) < 1e-9));
            assert!(!a.objects.iter().any(|o| o.id == "wall_4"));
            // Nothing is drawn from the knobs' streams: another knobs seed, the same room.
            let b = generate(
                "r",
                kind,
                [4.0, 7.0],
                &Realism::TIDY,
                &mut Rng::stream(3, i),
                7 + 1000,
            );
            assert_eq!(a, b, "room {i}: the tidy preset read a knob's stream");
            let near = |o: &Object| {
                a.objects.iter().any(|t| {
                    ["desk", "dining_table"].contains(&t.class.as_str())
                        && (t.center[0] - o.center[0]).hypot(t.center[1] - o.center[1]) < 1.5
                })
            };
            assert!(
                a.objects.iter().filter(|o| o.class == "chair").all(near),
                "a tidy chair away from any desk"
            );
        }
    }

    #[test]
    fn offices_have_monitors_on_desks() {
        let r = generate(
            "r",
            RoomKind::Office,
            [6.0, 8.0],
            &Realism::TIDY,
            &mut Rng::new(3),
            7,
        );
        let mons: Vec<&Object> = r.objects.iter().filter(|o| o.class == "monitor").collect();
        assert!(!mons.is_empty());
        for m in mons {
            assert!(m.on.starts_with("desk_"));
            assert!(m.center[2] > 0.8 && m.center[2] < 1.3, "{m:?}");
        }
    }

    #[test]
    fn sofa_label_faces_out_of_the_backrest() {
        let mut rng = Rng::new(9);
        let it = sofa(&mut rng, 3);
        let l = &it.labels[0];
        assert_eq!(l.facing, [0.0, 1.0]);
        let seat_top = it.parts[0].center[2] + it.parts[0].half[2];
        assert!(l.z[0] > seat_top && l.z[1] < seat_top + 0.5);
    }
}
