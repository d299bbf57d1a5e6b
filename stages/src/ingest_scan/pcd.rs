//! PCD, the Point Cloud Library's format (versions 0.6 and 0.7; `DATA ascii`, `binary` and
//! `binary_compressed`).
//!
//! Fields by name: `x`/`y`/`z`, packed `rgb`/`rgba` (float32 or uint32 holding 0x00RRGGBB),
//! `normal_x`/`normal_y`/`normal_z`, `intensity`; `_` is padding; a field with `COUNT` k > 1
//! becomes k extra columns `name_0` … `name_{k-1}`; every other field an extra column in its
//! stored type. `ascii` and `binary` stream a chunk at a time; `binary_compressed` is one LZF
//! block laid out field by field, so it is decompressed whole (within the memory budget).
//! `VIEWPOINT` (the sensor pose) is recorded and, with `apply_viewpoint`, applied.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use super::layout::Layout;
use super::reader::{CHUNK, ScanReader, Tokens, header_line, read_exact};
use crate::core::formats::cloud::{Columns, Kind, SceneCloud};

#[derive(Debug, Clone, Copy, PartialEq)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

/// A field as the header gives it.
#[derive(Debug, Clone)]
struct PcdField {
    name: String,
    kind: Kind,
    count: usize,
}

fn kind(t: &str, size: &str) -> Option<Kind> {
    Some(match (t, size) {
        ("I", "1") => Kind::I8,
        ("U", "1") => Kind::U8,
        ("I", "2") => Kind::I16,
        ("U", "2") => Kind::U16,
        ("I", "4") => Kind::I32,
        ("U", "4") => Kind::U32,
        ("I", "8") => Kind::I64,
        ("U", "8") => Kind::U64,
        ("F", "4") => Kind::F32,
        ("F", "8") => Kind::F64,
        _ => return None,
    })
}

enum Body {
    Ascii(Tokens<BufReader<File>>),
    Binary(BufReader<File>),
    /// The decompressed block (field-major) and the byte offset of each field's column.
    Compressed {
        data: Vec<u8>,
        offsets: Vec<usize>,
    },
}

/// A PCD file's points, a chunk at a time.
pub struct PcdReader {
    fields: Vec<PcdField>,
    layout: Layout,
    data: Data,
    body: Body,
    points: u64,
    done: u64,
    width: u64,
    height: u64,
    version: String,
    /// tx ty tz qw qx qy qz.
    pub viewpoint: [f64; 7],
}

/// LZF decompression (the liblzf format PCL uses): literal runs and back references.
///
/// # Errors
/// When the stream is malformed or does not give exactly `out_len` bytes.
pub fn lzf_decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(out_len);
    let mut i = 0;
    let bad = || "the LZF-compressed data is corrupt".to_owned();
    while i < input.len() {
        let ctrl = input[i] as usize;
        i += 1;
        if ctrl < 32 {
            let len = ctrl + 1;
            let lit = input.get(i..i + len).ok_or_else(bad)?;
            if out.len() + len > out_len {
                return Err(bad());
            }
            out.extend_from_slice(lit);
            i += len;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += *input.get(i).ok_or_else(bad)? as usize;
                i += 1;
            }
            len += 2;
            let back = ((ctrl & 0x1f) << 8) + *input.get(i).ok_or_else(bad)? as usize + 1;
            i += 1;
            if back > out.len() || out.len() + len > out_len {
                return Err(bad());
            }
            let start = out.len() - back;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != out_len {
        return Err(format!(
            "the LZF-compressed data gives {} bytes, the header says {out_len}",
            out.len()
        ));
    }
    Ok(out)
}

impl PcdReader {
    /// Open `path` and read its header (and, for `binary_compressed`, its data, within
    /// `budget_bytes`).
    ///
    /// # Errors
    /// Said in words: not PCD, header lines that disagree, unknown types, cut-short data.
    pub fn open(path: &Path, skip: &[String], budget_bytes: u64) -> Result<Self, String> {
        let f = File::open(path).map_err(|e| format!("cannot open it: {e}"))?;
        let mut r = BufReader::with_capacity(1 << 20, f);
        let mut keys: std::collections::BTreeMap<String, Vec<String>> = Default::default();
        let data = loop {
            let Some(line) = header_line(&mut r, "PCD")? else {
                return Err(
                    "the PCD header has no DATA line: it is not a PCD file, or it is cut short"
                        .into(),
                );
            };
            let line = line.split('#').next().unwrap_or("").trim().to_owned();
            if line.is_empty() {
                continue;
            }
            let mut w = line.split_whitespace();
            let key = w.next().unwrap_or("").to_ascii_uppercase();
            let vals: Vec<String> = w.map(str::to_owned).collect();
            if key == "DATA" {
                break match vals.first().map(|s| s.to_ascii_lowercase()).as_deref() {
                    Some("ascii") => Data::Ascii,
                    Some("binary") => Data::Binary,
                    Some("binary_compressed") => Data::Compressed,
                    other => {
                        return Err(format!(
                            "PCD DATA {other:?} is not ascii, binary or binary_compressed"
                        ));
                    }
                };
            }
            if ![
                "VERSION",
                "FIELDS",
                "COLUMNS",
                "SIZE",
                "TYPE",
                "COUNT",
                "WIDTH",
                "HEIGHT",
                "VIEWPOINT",
                "POINTS",
            ]
            .contains(&key.as_str())
            {
                return Err(format!(
                    "{key:?} is not a PCD header line: it is not a PCD file"
                ));
            }
            keys.insert(
                if key == "COLUMNS" {
                    "FIELDS".into()
                } else {
                    key
                },
                vals,
            );
        };
        let get = |k: &str| keys.get(k).cloned().unwrap_or_default();
        let names = get("FIELDS");
        let sizes = get("SIZE");
        let types = get("TYPE");
        let mut counts = get("COUNT");
        if counts.is_empty() {
            counts = vec!["1".into(); names.len()];
        }
        if names.is_empty()
            || sizes.len() != names.len()
            || types.len() != names.len()
            || counts.len() != names.len()
        {
            return Err(format!(
                "the PCD header gives {} FIELDS, {} SIZE, {} TYPE and {} COUNT entries; they must be as many",
                names.len(),
                sizes.len(),
                types.len(),
                counts.len()
            ));
        }
        let mut fields = Vec::new();
        for i in 0..names.len() {
            let k = kind(&types[i].to_ascii_uppercase(), &sizes[i]).ok_or_else(|| {
                format!(
                    "the PCD field {:?} has TYPE {} and SIZE {}, not a known number type",
                    names[i], types[i], sizes[i]
                )
            })?;
            let count: usize = counts[i]
                .parse()
                .ok()
                .filter(|c| (1..=1 << 16).contains(c))
                .ok_or_else(|| format!("the PCD field {:?} has COUNT {:?}", names[i], counts[i]))?;
            fields.push(PcdField {
                name: names[i].clone(),
                kind: k,
                count,
            });
        }
        let num = |k: &str, d: u64| -> Result<u64, String> {
            match keys.get(k).and_then(|v| v.first()) {
                None => Ok(d),
                Some(s) => s
                    .parse()
                    .map_err(|_| format!("PCD {k} {s:?} is not a count")),
            }
        };
        let width = num("WIDTH", 0)?;
        let height = num("HEIGHT", 1)?;
        let points = num("POINTS", width.saturating_mul(height))?;
        if width.saturating_mul(height) != points {
            return Err(format!(
                "PCD WIDTH {width} × HEIGHT {height} is not POINTS {points}"
            ));
        }
        let mut viewpoint = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        if let Some(v) = keys.get("VIEWPOINT") {
            if v.len() != 7 {
                return Err(format!(
                    "PCD VIEWPOINT has {} numbers, not 7 (tx ty tz qw qx qy qz)",
                    v.len()
                ));
            }
            for (i, s) in v.iter().enumerate() {
                viewpoint[i] = s
                    .parse()
                    .map_err(|_| format!("PCD VIEWPOINT {s:?} is not a number"))?;
            }
        }
        // The record's columns: a field with COUNT k gives k columns.
        let mut cols: Vec<(String, Kind)> = Vec::new();
        for f in &fields {
            if f.count == 1 {
                cols.push((f.name.clone(), f.kind));
            } else if f.name == "_" {
                cols.extend((0..f.count).map(|_| ("_".to_owned(), f.kind)));
            } else {
                cols.extend((0..f.count).map(|j| (format!("{}_{j}", f.name), f.kind)));
            }
        }
        let layout = Layout::new(cols, skip)?;
        let record: usize = fields.iter().map(|f| f.kind.size() * f.count).sum();
        let body = match data {
            Data::Ascii => Body::Ascii(Tokens::new(r)),
            Data::Binary => Body::Binary(r),
            Data::Compressed => {
                let mut hdr = [0u8; 8];
                read_exact(&mut r, &mut hdr, || "the compressed block's sizes".into())?;
                let comp = u32::from_le_bytes([hdr[0], hdr[1], hdr[2], hdr[3]]) as usize;
                let raw = u32::from_le_bytes([hdr[4], hdr[5], hdr[6], hdr[7]]) as usize;
                if raw as u64 != points * record as u64 {
                    return Err(format!(
                        "the compressed block holds {raw} bytes, but {points} points of {record} bytes need {}",
                        points * record as u64
                    ));
                }
                if (comp + 2 * raw) as u64 > budget_bytes {
                    return Err(format!(
                        "the binary_compressed block ({} MiB unpacked) is decompressed whole and does not fit the run's memory budget of {} MiB; raise [resources] memory_mb or save the cloud as binary",
                        raw >> 20,
                        budget_bytes >> 20
                    ));
                }
                let mut c = vec![0u8; comp];
                read_exact(&mut r, &mut c, || "the compressed block".into())?;
                let data = lzf_decompress(&c, raw)?;
                let mut offsets = Vec::new();
                let mut off = 0;
                for f in &fields {
                    offsets.push(off);
                    off += f.kind.size() * f.count * points as usize;
                }
                Body::Compressed { data, offsets }
            }
        };
        Ok(Self {
            fields,
            layout,
            data,
            body,
            points,
            done: 0,
            width,
            height,
            version: keys
                .get("VERSION")
                .and_then(|v| v.first())
                .cloned()
                .unwrap_or_default(),
            viewpoint,
        })
    }
}

impl ScanReader for PcdReader {
    fn columns(&self) -> Columns {
        self.layout.columns
    }
    fn extra(&self) -> Vec<(String, Kind)> {
        self.layout.extra.clone()
    }
    fn next_chunk(&mut self) -> Result<Option<SceneCloud>, String> {
        if self.done >= self.points {
            return Ok(None);
        }
        let n = (self.points - self.done).min(CHUNK as u64) as usize;
        let mut cols = self.layout.chunk(n);
        let record: usize = self.fields.iter().map(|f| f.kind.size() * f.count).sum();
        let mut buf = Vec::new();
        for i in 0..n {
            let index = self.done + i as u64;
            let what = || format!("point {index}");
            let mut c = 0;
            match &mut self.body {
                Body::Ascii(t) => {
                    for f in &self.fields {
                        for _ in 0..f.count {
                            let line = t.line_no;
                            let tok = t.next_token()?.ok_or_else(|| {
                                format!(
                                    "the file ends at point {index}: the header says {} points",
                                    self.points
                                )
                            })?;
                            if let Some(v) = &mut cols[c] {
                                v.push_str(tok).map_err(|e| {
                                    format!(
                                        "point {index} (line {line} of the data), field {:?}: {e}",
                                        f.name
                                    )
                                })?;
                            }
                            c += 1;
                        }
                    }
                }
                Body::Binary(r) => {
                    buf.resize(record, 0);
                    read_exact(r, &mut buf, what)?;
                    let mut off = 0;
                    for f in &self.fields {
                        let s = f.kind.size();
                        for _ in 0..f.count {
                            if let Some(v) = &mut cols[c] {
                                v.push_bytes(&buf[off..off + s], false);
                            }
                            off += s;
                            c += 1;
                        }
                    }
                }
                Body::Compressed { data, offsets } => {
                    let p = index as usize;
                    for (f, &o) in self.fields.iter().zip(offsets.iter()) {
                        let s = f.kind.size();
                        for j in 0..f.count {
                            if let Some(v) = &mut cols[c] {
                                let at = o + (p * f.count + j) * s;
                                v.push_bytes(&data[at..at + s], false);
                            }
                            c += 1;
                        }
                    }
                }
            }
        }
        self.done += n as u64;
        if self.done >= self.points
            && let Body::Ascii(t) = &mut self.body
        {
            t.skip_line();
        }
        Ok(Some(self.layout.assemble(cols)))
    }
    fn points(&self) -> u64 {
        self.points
    }
    fn header(&self) -> serde_json::Value {
        serde_json::json!({
            "format": "pcd",
            "version": self.version,
            "encoding": match self.data { Data::Ascii => "ascii", Data::Binary => "binary", Data::Compressed => "binary_compressed" },
            "points": self.points,
            "width": self.width,
            "height": self.height,
            "viewpoint": self.viewpoint,
            "fields": self.fields.iter().map(|f| serde_json::json!({"name": f.name, "type": f.kind.name(), "count": f.count})).collect::<Vec<_>>(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lzf_literals_and_back_references() {
        // "abcabcabc": a literal run of 3, then a back reference of 6 bytes, 3 back.
        let c = [2, b'a', b'b', b'c', (4 << 5), 2];
        assert_eq!(lzf_decompress(&c, 9).unwrap(), b"abcabcabc");
        assert!(lzf_decompress(&c, 8).is_err());
        assert!(
            lzf_decompress(&[(1 << 5), 9], 3).is_err(),
            "reference before the start"
        );
        assert!(lzf_decompress(&[5, b'a'], 6).is_err(), "literal cut short");
    }
}
