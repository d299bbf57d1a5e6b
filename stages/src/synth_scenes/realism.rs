//! How far the generated rooms depart from a tidy showroom: the `realism` table of
//! `synth_scenes`' params.
//!
//! The `tidy` preset (the default, and the generator as it was) puts free-standing furniture on
//! a 90° lattice, backs everything flat against a wall, seats a chair only at a desk or a
//! dining table, and scans each room from a viewpoint grid covering its floor. Its label boxes
//! come from where the generator put things, so the label leaks into the geometry: a chair
//! means a sitting-working place.
//!
//! The `realistic` preset (the demo's) breaks those leaks; every knob can also be set alone,
//! over either preset:
//!
//! | knob | tidy | realistic | what it does |
//! |---|---|---|---|
//! | `free_yaw` | `false` | `true` | free-standing furniture at any yaw, not a multiple of 90° |
//! | `wall_yaw_jitter_deg` | `0` | `6` | furniture against a wall turned off it by up to this |
//! | `spare_chairs` | `[0, 0]` | `[1, 3]` | chairs where nobody works, per room: alone against a wall or free-standing, or a row of 2–4 against a wall |
//! | `surface_clutter` | `0` | `0.7` | the chance that a work top (desk, table, counter, workbench, coffee table) carries clutter: books, cups, a lamp, a plant |
//! | `distractors` | `[0, 0]` | `[2, 5]` | plants, floor lamps, bins and boxes on the floor, per room |
//! | `notched_rooms` | `0` | `0.5` | the chance that a room is L-shaped (a solid block in one corner, floor to ceiling) |
//! | `viewpoints` | `0` | `6` | viewpoints the camera scans from, at random among the grid's (`0`: all of them): fewer viewpoints, more occlusion |
//!
//! Each knob draws from a random stream of its own (a sub-stream of the room's seed), so
//! turning spare chairs, distractors or clutter off leaves the room's own furniture exactly
//! where it was, and an ablation compares the same rooms (a free yaw, a wall jitter or a
//! notch turns or crowds the furniture, so what is placed after it moves too).
//!
//! The knobs change the geometry only; what a pose affords is up to the labelling. Label the
//! rooms by the object rules — an `object_labels` stage on the scanned clouds with
//! `objects = "<stage>.objects"` — so a chair against a wall is labelled by the same rule as
//! one at a desk (the demo does). The generator's own `labels` are where it meant a place to
//! be: it gives spare chairs none, and a box turned off the map axes gets the axis-aligned box
//! inscribed about its centre.

use serde::{Deserialize, Serialize};

use pipeline::ParamError;

/// The named starting points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Lattice furniture, chairs only where one works, full coverage.
    #[default]
    Tidy,
    /// Every knob on (see the module docs).
    Realistic,
}

/// `realism` params: a preset and any knob over it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RealismParams {
    /// The preset the unset knobs come from.
    #[serde(default)]
    pub preset: Preset,
    /// Free-standing furniture at any yaw.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub free_yaw: Option<bool>,
    /// Furniture against a wall turned off it by up to this, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_yaw_jitter_deg: Option<f64>,
    /// Chairs where nobody works, per room, [min, max].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spare_chairs: Option<[u32; 2]>,
    /// The chance that a work top carries clutter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface_clutter: Option<f64>,
    /// Plants, floor lamps, bins and boxes per room, [min, max].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distractors: Option<[u32; 2]>,
    /// The chance that a room is L-shaped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub notched_rooms: Option<f64>,
    /// Viewpoints scanned from (0: the whole grid).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub viewpoints: Option<u32>,
}

/// The knobs resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Realism {
    /// See [`RealismParams::free_yaw`].
    pub free_yaw: bool,
    /// Radians.
    pub wall_yaw_jitter_rad: f64,
    /// See [`RealismParams::spare_chairs`].
    pub spare_chairs: [u32; 2],
    /// See [`RealismParams::surface_clutter`].
    pub surface_clutter: f64,
    /// See [`RealismParams::distractors`].
    pub distractors: [u32; 2],
    /// See [`RealismParams::notched_rooms`].
    pub notched_rooms: f64,
    /// See [`RealismParams::viewpoints`].
    pub viewpoints: u32,
}

impl Realism {
    /// The tidy generator.
    pub const TIDY: Self = Self {
        free_yaw: false,
        wall_yaw_jitter_rad: 0.0,
        spare_chairs: [0, 0],
        surface_clutter: 0.0,
        distractors: [0, 0],
        notched_rooms: 0.0,
        viewpoints: 0,
    };
    /// Every knob on.
    pub const REALISTIC: Self = Self {
        free_yaw: true,
        wall_yaw_jitter_rad: 6.0 * std::f64::consts::PI / 180.0,
        spare_chairs: [1, 3],
        surface_clutter: 0.7,
        distractors: [2, 5],
        notched_rooms: 0.5,
        viewpoints: 6,
    };
}

/// The largest count a `[min, max]` knob may ask for.
const MAX_COUNT: u32 = 50;

impl RealismParams {
    /// The knobs, each from the table or its preset.
    ///
    /// # Errors
    /// A knob out of its range, naming it.
    pub fn resolve(&self) -> Result<Realism, ParamError> {
        let base = match self.preset {
            Preset::Tidy => Realism::TIDY,
            Preset::Realistic => Realism::REALISTIC,
        };
        let chance = |key: &str, v: Option<f64>, d: f64| -> Result<f64, ParamError> {
            let v = v.unwrap_or(d);
            if !(0.0..=1.0).contains(&v) {
                return Err(ParamError::out_of_range(key, v, "a chance, in 0..=1"));
            }
            Ok(v)
        };
        let count = |key: &str, v: Option<[u32; 2]>, d: [u32; 2]| -> Result<[u32; 2], ParamError> {
            let v = v.unwrap_or(d);
            if v[0] > v[1] || v[1] > MAX_COUNT {
                return Err(ParamError::out_of_range(
                    key,
                    v,
                    &format!("[min, max] with min <= max <= {MAX_COUNT}"),
                ));
            }
            Ok(v)
        };
        let jitter = self
            .wall_yaw_jitter_deg
            .unwrap_or(base.wall_yaw_jitter_rad.to_degrees());
        if !(0.0..=45.0).contains(&jitter) {
            return Err(ParamError::out_of_range(
                "realism.wall_yaw_jitter_deg",
                jitter,
                "in 0..=45 degrees",
            ));
        }
        let viewpoints = self.viewpoints.unwrap_or(base.viewpoints);
        if viewpoints > 10_000 {
            return Err(ParamError::out_of_range(
                "realism.viewpoints",
                viewpoints,
                "0 (the whole grid) to 10000",
            ));
        }
        Ok(Realism {
            free_yaw: self.free_yaw.unwrap_or(base.free_yaw),
            wall_yaw_jitter_rad: jitter.to_radians(),
            spare_chairs: count("realism.spare_chairs", self.spare_chairs, base.spare_chairs)?,
            surface_clutter: chance(
                "realism.surface_clutter",
                self.surface_clutter,
                base.surface_clutter,
            )?,
            distractors: count("realism.distractors", self.distractors, base.distractors)?,
            notched_rooms: chance(
                "realism.notched_rooms",
                self.notched_rooms,
                base.notched_rooms,
            )?,
            viewpoints,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knobs_come_from_the_preset_unless_set() {
        let r = RealismParams::default().resolve().unwrap();
        assert_eq!(r, Realism::TIDY);
        let p = RealismParams {
            preset: Preset::Realistic,
            viewpoints: Some(0),
            ..RealismParams::default()
        };
        let r = p.resolve().unwrap();
        assert_eq!(r.viewpoints, 0);
        assert!(r.free_yaw && r.surface_clutter > 0.0);
        let bad = RealismParams {
            spare_chairs: Some([3, 1]),
            ..RealismParams::default()
        };
        let e = bad.resolve().unwrap_err().to_string();
        assert!(e.contains("realism.spare_chairs"), "{e}");
        let bad = RealismParams {
            surface_clutter: Some(1.5),
            ..RealismParams::default()
        };
        assert!(
            bad.resolve()
                .unwrap_err()
                .to_string()
                .contains("realism.surface_clutter")
        );
    }
}
