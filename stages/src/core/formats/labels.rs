//! Label files (`labels.parquet`): 4-D boxes of skeleton torso poses, one row a box. The
//! synth_scenes stage writes them for its rooms; users write their own; the split stage reads
//! any of them (`split::read_labels`); `affmap label` rewrites them ([`read_label_file`],
//! [`write_label_file`]).

use pipeline::StageError;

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

/// The eight bounds of a label row, in column order (`x_min_m` … `theta_max_rad`).
pub const BOUND_COLUMNS: &[&str] = REQUIRED_LABEL_COLUMNS.split_at(2).1;

/// One row of a label file as written: the scene as its source names it, the affordance's
/// name, the eight bounds in [`LABEL_COLUMNS`] order (metres, radians) and where the box came
/// from (`source`: who or what labelled it).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LabelRecord {
    /// `scene`.
    pub scene: String,
    /// `affordance`.
    pub affordance: String,
    /// `x_min_m` … `theta_max_rad`.
    pub bounds: [f64; 8],
    /// `source`.
    pub source: String,
}

/// Write a label file with the [`LABEL_COLUMNS`] (the layout synth_scenes writes, at affmap's
/// one zstd level).
///
/// # Errors
/// On write failure (the message names the file).
pub fn write_label_file(path: &std::path::Path, rows: &[LabelRecord]) -> Result<(), StageError> {
    use arrow::array::{ArrayRef, Float64Array, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};
    let mut fields = vec![
        Field::new("scene", DataType::Utf8, false),
        Field::new("affordance", DataType::Utf8, false),
    ];
    for n in &LABEL_COLUMNS[2..10] {
        fields.push(Field::new(*n, DataType::Float64, false));
    }
    fields.push(Field::new("source", DataType::Utf8, false));
    let strs = |f: &dyn Fn(&LabelRecord) -> &str| -> ArrayRef {
        std::sync::Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let mut cols = vec![strs(&|r| &r.scene), strs(&|r| &r.affordance)];
    for k in 0..8 {
        cols.push(std::sync::Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.bounds[k]),
        )));
    }
    cols.push(strs(&|r| &r.source));
    crate::core::table::write_parquet(path, std::sync::Arc::new(Schema::new(fields)), cols)
}

/// Read a label file's rows as written (strings and numbers cast as the split casts them; a
/// missing `source` reads as ""), for tools that rewrite it.
///
/// # Errors
/// An unreadable file, a missing column, a column other than the [`LABEL_COLUMNS`] (a rewrite
/// would drop it), or a null or non-numeric value — each naming the file and what to do.
pub fn read_label_file(path: &std::path::Path) -> Result<Vec<LabelRecord>, StageError> {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::{DataType, Float64Type};
    let mut out = Vec::new();
    for b in crate::core::table::read_batches(path)? {
        let schema = b.schema();
        if let Some(extra) = schema
            .fields()
            .iter()
            .find(|f| !LABEL_COLUMNS.contains(&f.name().as_str()))
        {
            return Err(StageError::invalid_input(
                path,
                format!(
                    "column {:?} is not a label column ({}); the editor rewrites the file with \
                     those columns alone, so it will not edit it: move that column to another \
                     file first",
                    extra.name(),
                    LABEL_COLUMNS.join(", ")
                ),
            ));
        }
        let col = |c: &str, to: &DataType| -> Result<arrow::array::ArrayRef, StageError> {
            let a = b.column_by_name(c).ok_or_else(|| {
                StageError::invalid_input(
                    path,
                    format!(
                        "label file lacks column {c:?} (needs {})",
                        REQUIRED_LABEL_COLUMNS.join(", ")
                    ),
                )
            })?;
            let cast = arrow::compute::cast(a, to).map_err(|e| {
                StageError::invalid_input(path, format!("column {c} cannot be read as {to}: {e}"))
            })?;
            if let Some(i) = (0..cast.len()).find(|&i| cast.is_null(i)) {
                return Err(StageError::invalid_input(
                    path,
                    format!(
                        "row {}: column {c} holds no value the editor can show ({}): fix the \
                         row with another tool first",
                        out.len() + i + 1,
                        arrow::util::display::array_value_to_string(a, i)
                            .unwrap_or_else(|_| "?".into())
                    ),
                ));
            }
            Ok(cast)
        };
        let scene = col("scene", &DataType::Utf8)?;
        let aff = col("affordance", &DataType::Utf8)?;
        let source = match b.column_by_name("source") {
            Some(_) => Some(col("source", &DataType::Utf8)?),
            None => None,
        };
        let bounds: Vec<arrow::array::ArrayRef> = LABEL_COLUMNS[2..10]
            .iter()
            .map(|c| col(c, &DataType::Float64))
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            out.push(LabelRecord {
                scene: scene.as_string::<i32>().value(i).to_owned(),
                affordance: aff.as_string::<i32>().value(i).to_owned(),
                bounds: std::array::from_fn(|k| bounds[k].as_primitive::<Float64Type>().value(i)),
                source: source
                    .as_ref()
                    .map_or_else(String::new, |s| s.as_string::<i32>().value(i).to_owned()),
            });
        }
    }
    Ok(out)
}
