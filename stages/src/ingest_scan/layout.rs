//! What each field of a scan's point record means, and how a chunk of decoded fields becomes
//! a piece of the scene cloud — shared by the PLY, PCD and NumPy readers.

use crate::core::formats::cloud::{Columns, Extra, Kind, RESERVED_COLUMNS, SceneCloud, Values};

/// What a field is in the scene cloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Coordinate 0, 1 or 2.
    Xyz(usize),
    /// Colour channel 0 (red), 1 or 2.
    Rgb(usize),
    /// PCL's packed `rgb`/`rgba` (a float32 or uint32 holding 0x00RRGGBB).
    PackedRgb,
    /// Normal component 0, 1 or 2.
    Normal(usize),
    /// `intensity`.
    Intensity,
    /// Carried as an extra column under its name.
    Extra,
    /// Read past and left out (`skip_properties`, PCD `_` padding).
    Skip,
}

/// One field of a point record.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    /// Its name in the file.
    pub name: String,
    /// Its stored type.
    pub kind: Kind,
    /// What it becomes.
    pub role: Role,
}

/// The role a field's name gives it (by the names PLY, PCL and NumPy exports use).
pub fn role_of(name: &str) -> Role {
    match name.to_ascii_lowercase().as_str() {
        "x" => Role::Xyz(0),
        "y" => Role::Xyz(1),
        "z" => Role::Xyz(2),
        "red" | "r" | "diffuse_red" => Role::Rgb(0),
        "green" | "g" | "diffuse_green" => Role::Rgb(1),
        "blue" | "b" | "diffuse_blue" => Role::Rgb(2),
        "rgb" | "rgba" => Role::PackedRgb,
        "nx" | "normal_x" => Role::Normal(0),
        "ny" | "normal_y" => Role::Normal(1),
        "nz" | "normal_z" => Role::Normal(2),
        "intensity" => Role::Intensity,
        "_" => Role::Skip,
        _ => Role::Extra,
    }
}

/// The fields of a record, checked, with the scene-cloud columns they make.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The fields, in record order.
    pub fields: Vec<Field>,
    /// The scene-cloud columns beside x, y, z and frame.
    pub columns: Columns,
    /// The extra columns, in record order.
    pub extra: Vec<(String, Kind)>,
}

impl Layout {
    /// Give each field its role (the ones named in `skip` are skipped) and check that the
    /// record has x, y and z, and whole colours and normals (a lone `red` or `nx` is carried
    /// as an extra column).
    ///
    /// # Errors
    /// Naming the field: no x/y/z, a coordinate twice, a non-numeric packed colour, or an
    /// extra column named like one of the scene cloud's own.
    pub fn new(fields: Vec<(String, Kind)>, skip: &[String]) -> Result<Self, String> {
        let mut fields: Vec<Field> = fields
            .into_iter()
            .map(|(name, kind)| {
                let role = if skip.contains(&name) {
                    Role::Skip
                } else {
                    role_of(&name)
                };
                Field { name, kind, role }
            })
            .collect();
        let count = |fields: &[Field], r: Role| fields.iter().filter(|f| f.role == r).count();
        for a in 0..3 {
            let name = ["x", "y", "z"][a];
            match count(&fields, Role::Xyz(a)) {
                1 => {}
                0 => {
                    return Err(format!(
                        "the points have no {name:?} field (fields: {}); affmap needs x, y and z",
                        names(&fields)
                    ));
                }
                _ => return Err(format!("the field {name:?} is given twice")),
            }
        }
        // Colour and normals only when whole and unrepeated; otherwise the parts are extras.
        for group in [Role::Rgb as fn(usize) -> Role, Role::Normal] {
            if !(0..3).all(|i| count(&fields, group(i)) == 1) {
                for f in &mut fields {
                    if (0..3).any(|i| f.role == group(i)) {
                        f.role = Role::Extra;
                    }
                }
            }
        }
        if count(&fields, Role::PackedRgb) > 0 && (0..3).all(|i| count(&fields, Role::Rgb(i)) == 1)
            || count(&fields, Role::PackedRgb) > 1
        {
            for f in &mut fields {
                if f.role == Role::PackedRgb {
                    f.role = Role::Extra;
                }
            }
        }
        if count(&fields, Role::Intensity) > 1 {
            for f in &mut fields {
                if f.role == Role::Intensity {
                    f.role = Role::Extra;
                }
            }
        }
        for f in &fields {
            if f.role == Role::PackedRgb && !matches!(f.kind, Kind::F32 | Kind::U32 | Kind::I32) {
                return Err(format!(
                    "the packed colour field {:?} is {}, not a 4-byte float or integer",
                    f.name,
                    f.kind.name()
                ));
            }
        }
        let mut extra = Vec::new();
        for f in &fields {
            if f.role != Role::Extra {
                continue;
            }
            if RESERVED_COLUMNS.contains(&f.name.as_str()) || f.name == "frame" {
                return Err(format!(
                    "the property {:?} would be carried as an extra column, but the scene cloud \
                     has a column of that name; leave it out with skip_properties = [{:?}]",
                    f.name, f.name
                ));
            }
            if extra.iter().any(|(n, _): &(String, Kind)| *n == f.name) {
                return Err(format!(
                    "the property {:?} is given twice; leave it out with skip_properties = [{:?}]",
                    f.name, f.name
                ));
            }
            extra.push((f.name.clone(), f.kind));
        }
        let has = |r: Role| fields.iter().any(|f| f.role == r);
        let columns = Columns {
            rgb: has(Role::Rgb(0)) || has(Role::PackedRgb),
            intensity: has(Role::Intensity),
            normals: has(Role::Normal(0)),
        };
        Ok(Self {
            fields,
            columns,
            extra,
        })
    }

    /// Empty columns for a chunk of `cap` records (`None` for skipped fields).
    pub fn chunk(&self, cap: usize) -> Vec<Option<Values>> {
        self.fields
            .iter()
            .map(|f| (f.role != Role::Skip).then(|| f.kind.column(cap)))
            .collect()
    }

    /// The scene-cloud piece a chunk of decoded fields makes (positions in the source's
    /// coordinates; every point has frame 0).
    pub fn assemble(&self, cols: Vec<Option<Values>>) -> SceneCloud {
        let n = cols.iter().flatten().map(Values::len).next().unwrap_or(0);
        let mut c = SceneCloud {
            frame: vec![0; n],
            rgb: self.columns.rgb.then(|| vec![[0u8; 3]; n]),
            intensity: self.columns.intensity.then(|| vec![0f32; n]),
            normals: self.columns.normals.then(|| vec![[0f32; 3]; n]),
            ..SceneCloud::default()
        };
        let mut xyz: [Vec<f64>; 3] = Default::default();
        for (f, v) in self.fields.iter().zip(cols) {
            let Some(v) = v else { continue };
            match f.role {
                Role::Xyz(a) => xyz[a] = (0..n).map(|i| v.f64_at(i)).collect(),
                Role::Rgb(ch) => {
                    if let Some(rgb) = &mut c.rgb {
                        for (i, px) in rgb.iter_mut().enumerate() {
                            px[ch] = channel(&v, i);
                        }
                    }
                }
                Role::PackedRgb => {
                    if let Some(rgb) = &mut c.rgb {
                        for (i, px) in rgb.iter_mut().enumerate() {
                            let bits = match &v {
                                Values::F32(x) => x[i].to_bits(),
                                Values::U32(x) => x[i],
                                Values::I32(x) => x[i] as u32,
                                _ => 0,
                            };
                            *px = [(bits >> 16) as u8, (bits >> 8) as u8, bits as u8];
                        }
                    }
                }
                Role::Normal(a) => {
                    if let Some(nv) = &mut c.normals {
                        for (i, nn) in nv.iter_mut().enumerate() {
                            nn[a] = v.f64_at(i) as f32;
                        }
                    }
                }
                Role::Intensity => {
                    if let Some(iv) = &mut c.intensity {
                        for (i, x) in iv.iter_mut().enumerate() {
                            *x = v.f64_at(i) as f32;
                        }
                    }
                }
                Role::Extra => c.extra.push(Extra {
                    name: f.name.clone(),
                    values: v,
                }),
                Role::Skip => {}
            }
        }
        let [x, y, z] = xyz;
        c.x = x;
        c.y = y;
        c.z = z;
        c
    }
}

/// A colour channel as 8 bits: 8-bit values as stored, 16-bit ones by their high byte (exact
/// for both 8→16-bit conventions, ×256 and ×257), floats as fractions of 1 (clamped,
/// rounded), other integers clamped to 0–255.
pub fn channel(v: &Values, i: usize) -> u8 {
    match v {
        Values::U8(x) => x[i],
        Values::U16(x) => (x[i] >> 8) as u8,
        Values::F32(_) | Values::F64(_) => {
            let f = v.f64_at(i);
            if f.is_nan() {
                0
            } else {
                (f.clamp(0.0, 1.0) * 255.0).round() as u8
            }
        }
        _ => v.f64_at(i).clamp(0.0, 255.0) as u8,
    }
}

fn names(fields: &[Field]) -> String {
    fields
        .iter()
        .map(|f| f.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(names: &[(&str, Kind)]) -> Result<Layout, String> {
        Layout::new(
            names.iter().map(|(n, k)| ((*n).to_owned(), *k)).collect(),
            &["skipme".to_owned()],
        )
    }

    #[test]
    fn roles_by_name() {
        let l = layout(&[
            ("x", Kind::F32),
            ("y", Kind::F32),
            ("z", Kind::F32),
            ("red", Kind::U8),
            ("green", Kind::U8),
            ("blue", Kind::U8),
            ("nx", Kind::F32),
            ("label", Kind::U16),
            ("skipme", Kind::F64),
        ])
        .unwrap();
        assert!(l.columns.rgb && !l.columns.normals && !l.columns.intensity);
        // A lone nx is an extra column.
        assert_eq!(
            l.extra,
            vec![
                ("nx".to_owned(), Kind::F32),
                ("label".to_owned(), Kind::U16)
            ]
        );
        assert!(
            layout(&[("x", Kind::F32), ("y", Kind::F32)])
                .unwrap_err()
                .contains("\"z\"")
        );
        assert!(
            layout(&[
                ("x", Kind::F32),
                ("y", Kind::F32),
                ("z", Kind::F32),
                ("frame", Kind::U8)
            ])
            .unwrap_err()
            .contains("skip_properties")
        );
    }

    #[test]
    fn channels() {
        assert_eq!(channel(&Values::U16(vec![200 * 257]), 0), 200);
        assert_eq!(channel(&Values::U16(vec![200 * 256]), 0), 200);
        assert_eq!(channel(&Values::F32(vec![1.5]), 0), 255);
        assert_eq!(channel(&Values::F64(vec![0.5]), 0), 128);
        assert_eq!(channel(&Values::I32(vec![-4]), 0), 0);
    }
}
