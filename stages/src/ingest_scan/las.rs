//! LAS and LAZ (ASPRS LAS 1.0–1.4, point formats 0–10), through las-rs and laz-rs.
//!
//! Positions are the scaled and offset coordinates; `intensity` (uint16) becomes the
//! intensity column; colour (16-bit per the specification) becomes `r`, `g`, `b` by its high
//! byte; `classification`, `return_number`, `number_of_returns`, `user_data`,
//! `point_source_id`, `scan_angle` (degrees) and, where the point format has them,
//! `gps_time` and `nir` become extra columns. Extra bytes are not decoded (their size is
//! recorded).

use std::path::Path;

use las::{PointData, PointDataBuilder, Reader};

use super::reader::{CHUNK, ScanReader};
use crate::core::formats::cloud::{Columns, Extra, Kind, SceneCloud, Values};

/// A LAS/LAZ file's points, a chunk at a time.
pub struct LasReader {
    r: Reader,
    pd: PointData,
    points: u64,
    done: u64,
    gps: bool,
    color: bool,
    nir: bool,
    extended: bool,
    header: serde_json::Value,
    skip: Vec<String>,
}

const EXTRAS: &[(&str, Kind)] = &[
    ("classification", Kind::U8),
    ("return_number", Kind::U8),
    ("number_of_returns", Kind::U8),
    ("user_data", Kind::U8),
    ("point_source_id", Kind::U16),
    ("scan_angle", Kind::F32),
    ("gps_time", Kind::F64),
    ("nir", Kind::U16),
];

impl LasReader {
    /// Open `path` (LAZ by its content, whatever its extension).
    ///
    /// # Errors
    /// When it is not LAS/LAZ or its header is malformed.
    pub fn open(path: &Path, skip: &[String]) -> Result<Self, String> {
        let r = Reader::from_path(path).map_err(|e| format!("not a readable LAS/LAZ file: {e}"))?;
        let h = r.header();
        let f = h.point_format();
        let b = h.bounds();
        let header = serde_json::json!({
            "format": if f.is_compressed { "laz" } else { "las" },
            "version": h.version().to_string(),
            "point_format": f.to_u8().ok(),
            "points": h.number_of_points(),
            "bounds_min": [b.min.x, b.min.y, b.min.z],
            "bounds_max": [b.max.x, b.max.y, b.max.z],
            "extra_bytes": f.extra_bytes,
            "system_identifier": h.system_identifier(),
            "generating_software": h.generating_software(),
        });
        let pd = PointDataBuilder::new().for_header(h).build();
        Ok(Self {
            points: h.number_of_points(),
            gps: f.has_gps_time,
            color: f.has_color,
            nir: f.has_nir,
            extended: f.is_extended,
            pd,
            r,
            done: 0,
            header,
            skip: skip.to_vec(),
        })
    }
    fn has(&self, name: &str) -> bool {
        !self.skip.iter().any(|s| s == name)
            && match name {
                "gps_time" => self.gps,
                "nir" => self.nir,
                _ => true,
            }
    }
}

impl ScanReader for LasReader {
    fn columns(&self) -> Columns {
        Columns {
            rgb: self.color && self.has("color"),
            intensity: self.has("intensity"),
            normals: false,
        }
    }
    fn extra(&self) -> Vec<(String, Kind)> {
        EXTRAS
            .iter()
            .filter(|(n, _)| self.has(n))
            .map(|(n, k)| ((*n).to_owned(), *k))
            .collect()
    }
    fn next_chunk(&mut self) -> Result<Option<SceneCloud>, String> {
        if self.done >= self.points {
            return Ok(None);
        }
        let want = (self.points - self.done).min(CHUNK as u64);
        let got = self
            .r
            .fill_points(want, &mut self.pd)
            .map_err(|e| format!("point {}: {e}", self.done))?;
        if got == 0 {
            return Err(format!(
                "the file ends at point {}; its header says {}: it is cut short",
                self.done, self.points
            ));
        }
        let cols = self.columns();
        let mut c = SceneCloud {
            rgb: cols.rgb.then(Vec::new),
            intensity: cols.intensity.then(Vec::new),
            ..SceneCloud::default()
        };
        let extra = self.extra();
        let mut ex: Vec<Values> = extra.iter().map(|(_, k)| k.column(got as usize)).collect();
        let raw = self.pd.raw_bytes();
        let rec = self.pd.record_len();
        for (i, p) in self.pd.points().enumerate() {
            let p = p.map_err(|e| format!("point {}: {e}", self.done + i as u64))?;
            c.x.push(p.x);
            c.y.push(p.y);
            c.z.push(p.z);
            c.frame.push(0);
            if let Some(v) = &mut c.intensity {
                v.push(f32::from(p.intensity));
            }
            if let Some(v) = &mut c.rgb {
                let col = p.color.unwrap_or_default();
                v.push([
                    (col.red >> 8) as u8,
                    (col.green >> 8) as u8,
                    (col.blue >> 8) as u8,
                ]);
            }
            for ((name, _), v) in extra.iter().zip(ex.iter_mut()) {
                match (name.as_str(), v) {
                    // From the record's own byte: las-rs reinterprets class 12 (overlap) and
                    // its aliases in the legacy formats.
                    ("classification", Values::U8(v)) => v.push(if self.extended {
                        raw[i * rec + 16]
                    } else {
                        raw[i * rec + 15] & 0x1f
                    }),
                    ("return_number", Values::U8(v)) => v.push(p.return_number),
                    ("number_of_returns", Values::U8(v)) => v.push(p.number_of_returns),
                    ("user_data", Values::U8(v)) => v.push(p.user_data),
                    ("point_source_id", Values::U16(v)) => v.push(p.point_source_id),
                    ("scan_angle", Values::F32(v)) => v.push(p.scan_angle),
                    ("gps_time", Values::F64(v)) => v.push(p.gps_time.unwrap_or(f64::NAN)),
                    ("nir", Values::U16(v)) => v.push(p.nir.unwrap_or(0)),
                    _ => {}
                }
            }
        }
        c.extra = extra
            .into_iter()
            .zip(ex)
            .map(|((name, _), values)| Extra { name, values })
            .collect();
        self.done += got;
        Ok(Some(c))
    }
    fn points(&self) -> u64 {
        self.points
    }
    fn header(&self) -> serde_json::Value {
        self.header.clone()
    }
}
