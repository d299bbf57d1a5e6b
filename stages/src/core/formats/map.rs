//! The affordance map of a scene as `affordance_map` writes it: per affordance a Parquet
//! table of every scored pose (`x_m`, `y_m`, `z_m`, `theta_rad` float32, `score` float64).

use pipeline::StageError;

/// The poses of a map's `scores.parquet`, `cells.parquet` or `detections.parquet`, in the
/// file's order: ((x, y, z, θ) in the grid's aligned frame, score).
///
/// # Errors
/// When the file is unreadable or lacks a column.
pub fn read_map_poses(path: &std::path::Path) -> Result<Vec<([f64; 4], f64)>, StageError> {
    use arrow::array::AsArray;
    use arrow::datatypes::{Float32Type, Float64Type};
    let mut out = Vec::new();
    for b in crate::core::table::read_batches(path)? {
        let bad =
            |c: &str| StageError::invalid_input(path, format!("column {c} missing or mistyped"));
        let f32c = |c: &str| {
            b.column_by_name(c)
                .and_then(|a| a.as_primitive_opt::<Float32Type>().cloned())
                .ok_or_else(|| bad(c))
        };
        let (x, y, z, t) = (f32c("x_m")?, f32c("y_m")?, f32c("z_m")?, f32c("theta_rad")?);
        let s = b
            .column_by_name("score")
            .and_then(|a| a.as_primitive_opt::<Float64Type>().cloned())
            .ok_or_else(|| bad("score"))?;
        for i in 0..b.num_rows() {
            out.push((
                [x.value(i), y.value(i), z.value(i), t.value(i)].map(f64::from),
                s.value(i),
            ));
        }
    }
    Ok(out)
}

/// `<affordance>/model.json` of a map: which model scored it and how. Fields in the file's
/// (alphabetical) order.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapModel {
    /// The affordance.
    pub affordance: crate::core::affordance::Affordance,
    /// Platt calibration (a, b) of the model's scores, when it has one.
    pub calibration: Option<[f64; 2]>,
    /// Detections kept after NMS.
    pub detections: usize,
    /// The fold whose model scored the map; `None` for the final model.
    pub fold: Option<u32>,
    /// The method's name.
    pub method: String,
    /// The model file's stem (`final`, `fold-<k>`).
    pub model: String,
    /// Poses scored.
    pub poses: usize,
    /// The decision threshold.
    pub threshold: f64,
    /// The rule that chose it.
    pub threshold_rule: String,
}

impl MapModel {
    /// The file inside a map's affordance directory.
    pub fn file(affordance_dir: &std::path::Path) -> std::path::PathBuf {
        affordance_dir.join("model.json")
    }

    /// Read `<affordance_dir>/model.json`.
    ///
    /// # Errors
    /// When missing or not a map's model file (the message names the file and what to do).
    pub fn read(affordance_dir: &std::path::Path) -> Result<Self, StageError> {
        let p = Self::file(affordance_dir);
        let text = std::fs::read_to_string(&p).map_err(|e| StageError::io("read", &p, e))?;
        serde_json::from_str(&text).map_err(|e| {
            StageError::invalid_input(
                &p,
                format!("not an affordance map's model.json ({e}): rerun the map stage"),
            )
        })
    }

    /// Write it (pretty JSON) into `affordance_dir`.
    ///
    /// # Errors
    /// On write failure.
    pub fn write(&self, affordance_dir: &std::path::Path) -> Result<(), StageError> {
        let p = Self::file(affordance_dir);
        let text =
            serde_json::to_string_pretty(self).map_err(|e| StageError::Failed(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| StageError::io("write", &p, e))
    }
}
