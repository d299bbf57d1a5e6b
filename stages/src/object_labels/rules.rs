//! The rules that turn annotated objects into affordance boxes — data, in the pipeline's TOML —
//! and the class tables that name a scan's class ids.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// One affordance's rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Rule {
    /// A seat with a backrest (a sofa, an armchair): the torso in front of the backrest, over
    /// the seat, facing away from it; a seat without a back is sat on facing any way.
    Seat {
        /// The affordance it gives.
        affordance: String,
        /// Object classes it applies to.
        classes: Vec<String>,
        /// Height band of the seat surface above the local floor, metres.
        seat_band_m: [f64; 2],
        /// Torso height above the seat surface, metres.
        torso_above_seat_m: [f64; 2],
        /// Torso distance in front of the backrest's edge of the seat, metres.
        from_back_m: [f64; 2],
        /// Kept clear of each lateral end of the seat (armrests), metres.
        lateral_inset_m: f64,
        /// Points this far above the seat (and up to 1 m) make its backrest, metres.
        back_above_seat_m: f64,
    },
    /// A seat within reach of a work surface (a chair at a desk or table): the torso over the
    /// seat, facing the surface; a seat with no surface within reach gets no box.
    SeatAtSurface {
        /// The affordance it gives.
        affordance: String,
        /// Seat classes.
        classes: Vec<String>,
        /// Height band of the seat surface above the local floor, metres.
        seat_band_m: [f64; 2],
        /// Torso height above the seat surface, metres.
        torso_above_seat_m: [f64; 2],
        /// Half the side of the torso's square over the seat centre, metres.
        half_width_m: f64,
        /// The square's shift from the seat centre toward the surface, metres.
        toward_surface_m: f64,
        /// Work-surface classes.
        surface_classes: Vec<String>,
        /// Height band of the work surface above the local floor, metres.
        surface_band_m: [f64; 2],
        /// The most the seat centre may lie from the surface's footprint, metres.
        within_m: f64,
    },
    /// Free floor in front of a work top (a counter, a workbench): the torso standing at
    /// each side of the top whose floor is clear, facing it.
    StandAtSurface {
        /// The affordance it gives.
        affordance: String,
        /// Work-top classes.
        classes: Vec<String>,
        /// Height band of the top above the local floor, metres.
        surface_band_m: [f64; 2],
        /// Torso distance out from the top's edge, metres.
        from_edge_m: [f64; 2],
        /// Kept clear of each end of the edge, metres.
        end_inset_m: f64,
        /// Torso height above the local floor, metres.
        torso_above_floor_m: [f64; 2],
        /// Points in this band above the floor, in the standing strip, block it, metres.
        clear_band_m: [f64; 2],
        /// The largest share of the strip's 10 cm cells that may be blocked.
        max_blocked: f64,
        /// The smallest share of them with floor seen in or next to them (a strip beyond a
        /// wall, outside the scan, has none).
        min_floor_seen: f64,
    },
}

impl Rule {
    /// The affordance's name.
    pub fn affordance(&self) -> &str {
        match self {
            Self::Seat { affordance, .. }
            | Self::SeatAtSurface { affordance, .. }
            | Self::StandAtSurface { affordance, .. } => affordance,
        }
    }
    /// The classes it applies to.
    pub fn classes(&self) -> &[String] {
        match self {
            Self::Seat { classes, .. }
            | Self::SeatAtSurface { classes, .. }
            | Self::StandAtSurface { classes, .. } => classes,
        }
    }
    /// Every `[lo, hi]` band, named, for checking.
    pub fn bands(&self) -> Vec<(&'static str, [f64; 2])> {
        match self {
            Self::Seat {
                seat_band_m,
                torso_above_seat_m,
                from_back_m,
                ..
            } => vec![
                ("seat_band_m", *seat_band_m),
                ("torso_above_seat_m", *torso_above_seat_m),
                ("from_back_m", *from_back_m),
            ],
            Self::SeatAtSurface {
                seat_band_m,
                torso_above_seat_m,
                surface_band_m,
                ..
            } => vec![
                ("seat_band_m", *seat_band_m),
                ("torso_above_seat_m", *torso_above_seat_m),
                ("surface_band_m", *surface_band_m),
            ],
            Self::StandAtSurface {
                surface_band_m,
                from_edge_m,
                torso_above_floor_m,
                clear_band_m,
                ..
            } => vec![
                ("surface_band_m", *surface_band_m),
                ("from_edge_m", *from_edge_m),
                ("torso_above_floor_m", *torso_above_floor_m),
                ("clear_band_m", *clear_band_m),
            ],
        }
    }
}

fn names(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| (*s).to_owned()).collect()
}

/// The three rules of the first paper's affordances, with the generator's geometry (see
/// `synth_scenes/room.rs`): torso 0.22–0.40 m above a sofa's seat 0.15–0.35 m in front of
/// its backrest; 0.25–0.45 m above a chair's seat at a desk or table within 0.8 m, facing it;
/// standing 0.18–0.42 m in front of a counter or workbench top, torso 1.08–1.32 m up.
pub fn default_rules() -> Vec<Rule> {
    vec![
        Rule::Seat {
            affordance: "sitting_relaxing".into(),
            classes: names(&["sofa", "couch", "armchair"]),
            seat_band_m: [0.3, 0.55],
            torso_above_seat_m: [0.22, 0.40],
            from_back_m: [0.15, 0.35],
            lateral_inset_m: 0.2,
            back_above_seat_m: 0.25,
        },
        Rule::SeatAtSurface {
            affordance: "sitting_working".into(),
            classes: names(&["chair", "office_chair", "stool"]),
            seat_band_m: [0.35, 0.6],
            torso_above_seat_m: [0.25, 0.45],
            half_width_m: 0.1,
            toward_surface_m: 0.03,
            surface_classes: names(&["desk", "table", "dining_table"]),
            surface_band_m: [0.6, 0.9],
            within_m: 0.8,
        },
        Rule::StandAtSurface {
            affordance: "standing_working".into(),
            classes: names(&["counter", "kitchen_counter", "workbench"]),
            surface_band_m: [0.8, 1.05],
            from_edge_m: [0.18, 0.42],
            end_inset_m: 0.25,
            torso_above_floor_m: [1.08, 1.32],
            clear_band_m: [0.1, 1.8],
            max_blocked: 0.1,
            min_floor_seen: 0.25,
        },
    ]
}

/// A class name as rules compare it: lower case, spaces and hyphens as `_`.
pub fn norm(name: &str) -> String {
    name.trim().to_ascii_lowercase().replace([' ', '-'], "_")
}

/// The NYU40 classes (the ids ScanNet's `nyu40id` and many indoor datasets use); 0 is
/// unannotated.
pub const NYU40: [&str; 41] = [
    "unannotated",
    "wall",
    "floor",
    "cabinet",
    "bed",
    "chair",
    "sofa",
    "table",
    "door",
    "window",
    "bookshelf",
    "picture",
    "counter",
    "blinds",
    "desk",
    "shelves",
    "curtain",
    "dresser",
    "pillow",
    "mirror",
    "floor_mat",
    "clothes",
    "ceiling",
    "books",
    "refrigerator",
    "television",
    "paper",
    "towel",
    "shower_curtain",
    "box",
    "whiteboard",
    "person",
    "night_stand",
    "toilet",
    "sink",
    "lamp",
    "bathtub",
    "bag",
    "otherstructure",
    "otherfurniture",
    "otherprop",
];

/// How a scan's class ids are named: a built-in table (`"nyu40"`) or a table of the
/// pipeline's own (`{ "5" = "chair", … }`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ClassNames {
    /// A built-in table, by name.
    Builtin(String),
    /// id → name.
    Table(BTreeMap<String, String>),
}

impl ClassNames {
    /// id → normalised name.
    ///
    /// # Errors
    /// An unknown built-in table, or an id that is not an integer.
    pub fn table(&self) -> Result<BTreeMap<i64, String>, String> {
        match self {
            Self::Builtin(n) if n == "nyu40" => Ok(NYU40
                .iter()
                .enumerate()
                .map(|(i, s)| (i as i64, (*s).to_owned()))
                .collect()),
            Self::Builtin(n) => Err(format!(
                "{n:?} is not a built-in class table (\"nyu40\"); give the table itself, \
                 class_names = {{ \"5\" = \"chair\", … }}"
            )),
            Self::Table(t) => t
                .iter()
                .map(|(k, v)| {
                    k.trim()
                        .parse::<i64>()
                        .map(|id| (id, norm(v)))
                        .map_err(|_| format!("class id {k:?} is not an integer"))
                })
                .collect(),
        }
    }
}
