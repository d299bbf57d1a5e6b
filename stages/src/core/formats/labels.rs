//! Label files (`labels.parquet`): 4-D boxes of skeleton torso poses, one row a box. The
//! synth_scenes stage writes them for its rooms; users write their own; the split stage reads
//! any of them (`split::read_labels`).

/// The columns of a label file, in the order synth_scenes writes them: `scene, affordance`
/// (strings), the box's bounds in metres and radians (float64), and `source` (a string).
pub const LABEL_COLUMNS: [&str; 11] = [
    "scene",
    "affordance",
    "x_min_m",
    "x_max_m",
    "y_min_m",
    "y_max_m",
    "z_min_m",
    "z_max_m",
    "theta_min_rad",
    "theta_max_rad",
    "source",
];

/// The columns a label file must have: all but `source`, which is optional.
pub const REQUIRED_LABEL_COLUMNS: &[&str] = LABEL_COLUMNS.split_at(10).0;
