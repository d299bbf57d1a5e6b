//! Object annotations as one row per object with an oriented 3-D box — the layout
//! `synth_scenes` writes as `objects.parquet` — turned into per-point class and instance
//! columns: each point takes the smallest box that holds it.

use std::collections::BTreeMap;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{DataType, Float64Type};
use pipeline::StageError;

use super::rules::norm;
use crate::core::formats::cloud::{Extra, SceneCloud, Values};

/// The columns of a per-object box file.
pub const BOX_COLUMNS: [&str; 10] = [
    "scene",
    "object_id",
    "class",
    "x_m",
    "y_m",
    "z_m",
    "yaw_rad",
    "size_x_m",
    "size_y_m",
    "size_z_m",
];

/// One object's box.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectBox {
    /// Its id in the file.
    pub id: String,
    /// Its class (normalised).
    pub class: String,
    /// Centre, metres.
    pub centre: [f64; 3],
    /// Yaw about z, radians.
    pub yaw: f64,
    /// Full sizes along its own x, y, z.
    pub size: [f64; 3],
}

impl ObjectBox {
    fn holds(&self, p: [f64; 3]) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let d = [
            p[0] - self.centre[0],
            p[1] - self.centre[1],
            p[2] - self.centre[2],
        ];
        let l = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
        (0..3).all(|k| l[k].abs() <= self.size[k] / 2.0 + 1e-9)
    }
    fn volume(&self) -> f64 {
        self.size.iter().product()
    }
}

/// Read a box file: scene → its objects.
///
/// # Errors
/// A missing column (naming the columns needed), a null, a size that is not positive.
pub fn read_boxes(path: &Path) -> Result<BTreeMap<String, Vec<ObjectBox>>, StageError> {
    let bad = |m: String| StageError::invalid_input(path, m);
    let mut out: BTreeMap<String, Vec<ObjectBox>> = BTreeMap::new();
    let mut row = 0usize;
    for b in crate::core::table::read_batches(path)? {
        let col = |c: &str, t: &DataType| -> Result<arrow::array::ArrayRef, StageError> {
            let a = b.column_by_name(c).ok_or_else(|| {
                bad(format!(
                    "the object file has no column {c:?}; it needs {}",
                    BOX_COLUMNS.join(", ")
                ))
            })?;
            let a = arrow::compute::cast(a, t)
                .map_err(|e| bad(format!("column {c} cannot be read as {t}: {e}")))?;
            if let Some(i) = (0..a.len()).find(|&i| a.is_null(i)) {
                return Err(bad(format!("row {}: column {c} is empty", row + i + 1)));
            }
            Ok(a)
        };
        let strs: Vec<_> = BOX_COLUMNS[..3]
            .iter()
            .map(|c| col(c, &DataType::Utf8))
            .collect::<Result<_, _>>()?;
        let nums: Vec<_> = BOX_COLUMNS[3..]
            .iter()
            .map(|c| col(c, &DataType::Float64))
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            let s = |k: usize| strs[k].as_string::<i32>().value(i).to_owned();
            let n = |k: usize| nums[k].as_primitive::<Float64Type>().value(i);
            let o = ObjectBox {
                id: s(1),
                class: norm(&s(2)),
                centre: [n(0), n(1), n(2)],
                yaw: n(3),
                size: [n(4), n(5), n(6)],
            };
            if !o.size.iter().all(|v| *v > 0.0 && v.is_finite())
                || !o.centre.iter().all(|v| v.is_finite())
            {
                return Err(bad(format!(
                    "row {}: object {:?} has size {:?} at {:?}; sizes must be positive and finite",
                    row + i + 1,
                    o.id,
                    o.size,
                    o.centre
                )));
            }
            out.entry(s(0)).or_default().push(o);
        }
        row += b.num_rows();
    }
    Ok(out)
}

/// The cloud with `class` and `instance` columns from `boxes`: each point the smallest box
/// holding it (instance = the box's index + 1, class = an index into the returned names);
/// points in no box get class 0 (`unannotated`) and instance 0.
pub fn annotate(
    cloud: &mut SceneCloud,
    boxes: &[ObjectBox],
    class_column: &str,
    instance_column: &str,
) -> BTreeMap<i64, String> {
    let mut names: BTreeMap<String, i64> = BTreeMap::from([("unannotated".to_owned(), 0)]);
    for b in boxes {
        let next = names.len() as i64;
        names.entry(b.class.clone()).or_insert(next);
    }
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| boxes[a].volume().total_cmp(&boxes[b].volume()));
    let mut class = Vec::with_capacity(cloud.len());
    let mut inst = Vec::with_capacity(cloud.len());
    for i in 0..cloud.len() {
        let p = [cloud.x[i], cloud.y[i], cloud.z[i]];
        match order.iter().find(|&&k| boxes[k].holds(p)) {
            Some(&k) => {
                class.push(names[&boxes[k].class] as i32);
                inst.push(k as i32 + 1);
            }
            None => {
                class.push(0);
                inst.push(0);
            }
        }
    }
    cloud
        .extra
        .retain(|e| e.name != class_column && e.name != instance_column);
    cloud.extra.push(Extra {
        name: class_column.to_owned(),
        values: Values::I32(class),
    });
    cloud.extra.push(Extra {
        name: instance_column.to_owned(),
        values: Values::I32(inst),
    });
    names.into_iter().map(|(n, id)| (id, n)).collect()
}
