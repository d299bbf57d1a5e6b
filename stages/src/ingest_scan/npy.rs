//! NumPy `.npy` arrays and `.npz` archives of them.
//!
//! A `.npy` holds the points either as a 2-D array (N, k) of one number type — columns named
//! by `columns`, `x`, `y`, `z` by default when k = 3 — or as a 1-D structured array whose
//! field names name the columns (a sub-array field `normal (3,)` gives `normal_0` …). A
//! `.npz` holds named arrays of N rows each: the positions in `points` (or `xyz`, `coords`,
//! `coord`, `positions`, `vertices`, `pos`), (N, 3) colours in `colors` (`colours`, `rgb`,
//! `color`), (N, 3) normals in `normals` (`normal`); every other array becomes columns under
//! its name (`name` for (N,), `name_0` … for (N, k)); 0-d arrays are recorded in the
//! metadata. Arrays are read a chunk of rows at a time, deflated entries included; a
//! Fortran-ordered 2-D array is read column by column from the `.npy` (or a stored `.npz`
//! entry).

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::layout::Layout;
use super::reader::{CHUNK, ScanReader, read_exact};
use crate::core::formats::cloud::{Columns, Kind, SceneCloud, Values};

/// A Python literal of the kinds an NPY header uses.
#[derive(Debug, Clone, PartialEq)]
enum Py {
    Str(String),
    Int(i64),
    Bool(bool),
    Seq(Vec<Py>),
    Dict(Vec<(Py, Py)>),
}

struct PyParser<'a> {
    s: &'a [u8],
    i: usize,
}

impl PyParser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }
    fn value(&mut self) -> Result<Py, String> {
        self.ws();
        let bad = |i: usize| format!("the NPY header is not a Python literal (at byte {i})");
        match self.s.get(self.i) {
            Some(b'\'' | b'"') => {
                let q = self.s[self.i];
                let start = self.i + 1;
                let end = self.s[start..]
                    .iter()
                    .position(|&c| c == q)
                    .ok_or_else(|| bad(start))?
                    + start;
                self.i = end + 1;
                Ok(Py::Str(
                    String::from_utf8_lossy(&self.s[start..end]).into_owned(),
                ))
            }
            Some(b'(' | b'[') => {
                let close = if self.s[self.i] == b'(' { b')' } else { b']' };
                self.i += 1;
                let mut v = Vec::new();
                loop {
                    self.ws();
                    if self.s.get(self.i) == Some(&close) {
                        self.i += 1;
                        return Ok(Py::Seq(v));
                    }
                    v.push(self.value()?);
                    self.ws();
                    match self.s.get(self.i) {
                        Some(b',') => self.i += 1,
                        Some(c) if *c == close => {}
                        _ => return Err(bad(self.i)),
                    }
                }
            }
            Some(b'{') => {
                self.i += 1;
                let mut v = Vec::new();
                loop {
                    self.ws();
                    if self.s.get(self.i) == Some(&b'}') {
                        self.i += 1;
                        return Ok(Py::Dict(v));
                    }
                    let k = self.value()?;
                    self.ws();
                    if self.s.get(self.i) != Some(&b':') {
                        return Err(bad(self.i));
                    }
                    self.i += 1;
                    let val = self.value()?;
                    v.push((k, val));
                    self.ws();
                    match self.s.get(self.i) {
                        Some(b',') => self.i += 1,
                        Some(b'}') => {}
                        _ => return Err(bad(self.i)),
                    }
                }
            }
            Some(c) if c.is_ascii_digit() || *c == b'-' => {
                let start = self.i;
                self.i += 1;
                while self.i < self.s.len() && self.s[self.i].is_ascii_digit() {
                    self.i += 1;
                }
                // Python 2 wrote long integers as `3L`.
                let text = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
                if self.s.get(self.i) == Some(&b'L') {
                    self.i += 1;
                }
                text.parse().map(Py::Int).map_err(|_| bad(start))
            }
            _ if self.s[self.i..].starts_with(b"True") => {
                self.i += 4;
                Ok(Py::Bool(true))
            }
            _ if self.s[self.i..].starts_with(b"False") => {
                self.i += 5;
                Ok(Py::Bool(false))
            }
            _ => Err(bad(self.i)),
        }
    }
}

/// One item of a record: a number of `kind`, or `bytes` of padding.
#[derive(Debug, Clone, PartialEq)]
enum Item {
    Num {
        name: String,
        kind: Kind,
        big_endian: bool,
    },
    Pad(usize),
}

/// An array's header.
#[derive(Debug, Clone)]
struct ArrayHead {
    items: Vec<Item>,
    rows: u64,
    fortran: bool,
    /// Columns of a plain 2-D array (1 for a structured or 1-D array).
    width: usize,
    /// Offset of the data in its stream.
    data_offset: u64,
    shape: Vec<i64>,
    descr: String,
}

impl ArrayHead {
    fn record(&self) -> usize {
        self.items
            .iter()
            .map(|i| match i {
                Item::Num { kind, .. } => kind.size(),
                Item::Pad(n) => *n,
            })
            .sum()
    }
}

fn descr_text(p: &Py) -> String {
    match p {
        Py::Str(s) => s.clone(),
        Py::Int(i) => i.to_string(),
        Py::Bool(b) => b.to_string(),
        Py::Seq(v) => format!(
            "({})",
            v.iter().map(descr_text).collect::<Vec<_>>().join(", ")
        ),
        Py::Dict(_) => "{…}".into(),
    }
}

/// Read an NPY header from `r`; `names` name a plain 2-D array's columns, `base` names a plain
/// array's columns when `names` is empty (`base` for width 1, `base_j` otherwise).
fn read_head(
    r: &mut impl Read,
    what: &str,
    names: &[String],
    base: Option<&str>,
) -> Result<ArrayHead, String> {
    let mut pre = [0u8; 8];
    read_exact(r, &mut pre, || format!("the header of {what}"))?;
    if &pre[..6] != b"\x93NUMPY" {
        return Err(format!(
            "{what} is not a NumPy .npy array (no \\x93NUMPY magic)"
        ));
    }
    let major = pre[6];
    let (len, off) = if major == 1 {
        let mut l = [0u8; 2];
        read_exact(r, &mut l, || format!("the header of {what}"))?;
        (u16::from_le_bytes(l) as usize, 10)
    } else if major == 2 || major == 3 {
        let mut l = [0u8; 4];
        read_exact(r, &mut l, || format!("the header of {what}"))?;
        (u32::from_le_bytes(l) as usize, 12)
    } else {
        return Err(format!(
            "{what} is NPY version {major}, which affmap does not know"
        ));
    };
    if len > 1 << 24 {
        return Err(format!("{what} claims a header of {len} bytes"));
    }
    let mut h = vec![0u8; len];
    read_exact(r, &mut h, || format!("the header of {what}"))?;
    let dict = PyParser { s: &h, i: 0 }.value()?;
    let Py::Dict(entries) = dict else {
        return Err(format!("the header of {what} is not a dict"));
    };
    let get = |k: &str| {
        entries
            .iter()
            .find(|(kk, _)| *kk == Py::Str(k.into()))
            .map(|(_, v)| v.clone())
    };
    let descr = get("descr").ok_or_else(|| format!("the header of {what} has no 'descr'"))?;
    let fortran = matches!(get("fortran_order"), Some(Py::Bool(true)));
    let shape: Vec<i64> = match get("shape") {
        Some(Py::Seq(v)) => v
            .iter()
            .map(|x| match x {
                Py::Int(i) if *i >= 0 => Ok(*i),
                _ => Err(format!("the shape of {what} is not a tuple of sizes")),
            })
            .collect::<Result<_, _>>()?,
        _ => return Err(format!("the header of {what} has no 'shape' tuple")),
    };
    let rows = shape.first().copied().unwrap_or(0) as u64;
    let mut items = Vec::new();
    let mut width = 1;
    match &descr {
        Py::Str(code) => {
            let (kind, big_endian) = Kind::from_numpy(code).ok_or_else(|| {
                format!("{what} holds {code:?}, not a fixed-size number type (int8–64, uint8–64, float32/64)")
            })?;
            match shape.len() {
                0 | 1 => width = 1,
                2 => width = shape[1] as usize,
                _ => {
                    return Err(format!(
                        "{what} has shape {shape:?}; affmap reads (N,) and (N, k) arrays"
                    ));
                }
            }
            let col_names: Vec<String> = if !names.is_empty() {
                if names.len() != width {
                    return Err(format!(
                        "{what} has {width} columns (shape {shape:?}) but columns names {}: give one name per column",
                        names.len()
                    ));
                }
                names.to_vec()
            } else if let Some(b) = base {
                if width == 1 && shape.len() == 1 {
                    vec![b.to_owned()]
                } else {
                    (0..width).map(|j| format!("{b}_{j}")).collect()
                }
            } else if width == 3 && shape.len() == 2 {
                vec!["x".into(), "y".into(), "z".into()]
            } else {
                return Err(format!(
                    "{what} has shape {shape:?}: say what its columns are with columns = [\"x\", \"y\", \"z\", …]"
                ));
            };
            for name in col_names {
                items.push(Item::Num {
                    name,
                    kind,
                    big_endian,
                });
            }
        }
        Py::Seq(fields) => {
            if shape.len() != 1 {
                return Err(format!(
                    "{what} is a structured array of shape {shape:?}; affmap reads (N,) ones"
                ));
            }
            if fortran {
                return Err(format!("{what} is a Fortran-ordered structured array"));
            }
            for f in fields {
                let Py::Seq(parts) = f else {
                    return Err(format!(
                        "{what}: a field of its dtype is not (name, type[, shape])"
                    ));
                };
                let (Some(Py::Str(name)), Some(Py::Str(code))) = (parts.first(), parts.get(1))
                else {
                    return Err(format!(
                        "{what}: the dtype field {} is not (name, type[, shape]); nested dtypes are not read",
                        descr_text(f)
                    ));
                };
                let count = match parts.get(2) {
                    None => None,
                    Some(Py::Seq(s)) => Some(
                        s.iter()
                            .map(|x| if let Py::Int(i) = x { *i as usize } else { 0 })
                            .product::<usize>(),
                    ),
                    Some(Py::Int(i)) => Some(*i as usize),
                    Some(_) => {
                        return Err(format!(
                            "{what}: the dtype field {name:?} has a shape that is not a tuple"
                        ));
                    }
                };
                if let Some(n) = code.strip_prefix("|V").or_else(|| code.strip_prefix("V")) {
                    let n: usize = n.parse().map_err(|_| format!("{what}: padding {code:?}"))?;
                    items.push(Item::Pad(n * count.unwrap_or(1)));
                    continue;
                }
                let (kind, big_endian) = Kind::from_numpy(code).ok_or_else(|| {
                    format!("{what}: the field {name:?} holds {code:?}, not a fixed-size number type; leave it out of the array")
                })?;
                match count {
                    None => items.push(Item::Num {
                        name: name.clone(),
                        kind,
                        big_endian,
                    }),
                    Some(c) => items.extend((0..c).map(|j| Item::Num {
                        name: format!("{name}_{j}"),
                        kind,
                        big_endian,
                    })),
                }
            }
        }
        other => {
            return Err(format!(
                "{what} has dtype {}, which affmap does not read",
                descr_text(other)
            ));
        }
    }
    Ok(ArrayHead {
        items,
        rows,
        fortran,
        width,
        data_offset: off as u64 + len as u64,
        shape,
        descr: descr_text(&descr),
    })
}

/// Where an array's bytes are and how to read them from a given offset.
#[derive(Debug, Clone)]
enum Source {
    /// A file, or a stored (uncompressed) entry at `start` of one.
    Plain { path: PathBuf, start: u64 },
    /// A deflated `.npz` entry of `len` compressed bytes at `start`.
    Deflated { path: PathBuf, start: u64, len: u64 },
}

impl Source {
    /// A reader at the start of the stream.
    fn open(&self) -> Result<Box<dyn Read>, String> {
        match self {
            Self::Plain { path, start } => {
                let mut f = File::open(path).map_err(|e| format!("cannot open it: {e}"))?;
                f.seek(SeekFrom::Start(*start))
                    .map_err(|e| format!("cannot seek: {e}"))?;
                Ok(Box::new(BufReader::with_capacity(1 << 20, f)))
            }
            Self::Deflated { path, start, len } => {
                let mut f = File::open(path).map_err(|e| format!("cannot open it: {e}"))?;
                f.seek(SeekFrom::Start(*start))
                    .map_err(|e| format!("cannot seek: {e}"))?;
                let raw = BufReader::with_capacity(1 << 20, f).take(*len);
                Ok(Box::new(BufReader::new(flate2::read::DeflateDecoder::new(
                    raw,
                ))))
            }
        }
    }
    /// A reader at byte `off` of the (uncompressed) stream, for Fortran-ordered columns.
    fn open_at(&self, off: u64, what: &str) -> Result<Box<dyn Read>, String> {
        match self {
            Self::Plain { path, start } => Self::Plain {
                path: path.clone(),
                start: start + off,
            }
            .open(),
            Self::Deflated { .. } => Err(format!(
                "{what} is Fortran-ordered inside a compressed .npz; save it with np.ascontiguousarray (or np.savez, uncompressed)"
            )),
        }
    }
}

/// One array being read: its header and one stream per column (Fortran order) or one for all.
struct ArrayStream {
    head: ArrayHead,
    streams: Vec<Box<dyn Read>>,
    what: String,
    buf: Vec<u8>,
}

impl ArrayStream {
    fn new(
        src: &Source,
        what: String,
        names: &[String],
        base: Option<&str>,
    ) -> Result<Self, String> {
        let mut r = src.open()?;
        let head = read_head(&mut r, &what, names, base)?;
        let streams = if head.fortran && head.width > 1 {
            let col = head.rows
                * head.items.first().map_or(0, |i| {
                    if let Item::Num { kind, .. } = i {
                        kind.size() as u64
                    } else {
                        0
                    }
                });
            drop(r);
            (0..head.width)
                .map(|j| src.open_at(head.data_offset + j as u64 * col, &what))
                .collect::<Result<_, _>>()?
        } else {
            vec![r]
        };
        Ok(Self {
            head,
            streams,
            what,
            buf: Vec::new(),
        })
    }
    /// Read rows `first..first + n` into `cols` (one per item that is a number).
    fn read(&mut self, first: u64, n: usize, cols: &mut [Option<Values>]) -> Result<(), String> {
        let rec = self.head.record();
        if self.streams.len() == 1 {
            self.buf.resize(rec * n, 0);
            let what = &self.what;
            read_exact(&mut self.streams[0], &mut self.buf, || {
                format!("{what}, rows {first}–{}", first + n as u64)
            })?;
            for i in 0..n {
                let mut off = i * rec;
                let mut c = 0;
                for it in &self.head.items {
                    match it {
                        Item::Num {
                            kind, big_endian, ..
                        } => {
                            if let Some(v) = &mut cols[c] {
                                v.push_bytes(&self.buf[off..off + kind.size()], *big_endian);
                            }
                            off += kind.size();
                            c += 1;
                        }
                        Item::Pad(p) => off += p,
                    }
                }
            }
        } else {
            for (j, (s, it)) in self.streams.iter_mut().zip(&self.head.items).enumerate() {
                let Item::Num {
                    kind, big_endian, ..
                } = it
                else {
                    continue;
                };
                let size = kind.size();
                self.buf.resize(size * n, 0);
                let what = &self.what;
                read_exact(s, &mut self.buf, || {
                    format!("{what}, column {j}, rows {first}–{}", first + n as u64)
                })?;
                if let Some(v) = &mut cols[j] {
                    for i in 0..n {
                        v.push_bytes(&self.buf[i * size..(i + 1) * size], *big_endian);
                    }
                }
            }
        }
        Ok(())
    }
    fn columns(&self) -> Vec<(String, Kind)> {
        self.head
            .items
            .iter()
            .filter_map(|i| match i {
                Item::Num { name, kind, .. } => Some((name.clone(), *kind)),
                Item::Pad(_) => None,
            })
            .collect()
    }
}

/// The names an `.npz` array's role may go by.
const POINTS: &[&str] = &[
    "points",
    "xyz",
    "coords",
    "coord",
    "positions",
    "vertices",
    "pos",
];
const COLOURS: &[&str] = &["colors", "colours", "rgb", "color"];
const NORMALS: &[&str] = &["normals", "normal"];

/// A `.npy` or `.npz` file's points, a chunk at a time.
pub struct NpyReader {
    arrays: Vec<ArrayStream>,
    layout: Layout,
    rows: u64,
    done: u64,
    format: &'static str,
    scalars: Vec<(String, String)>,
}

impl NpyReader {
    /// Open a `.npy` (`npz = false`) or `.npz` file.
    ///
    /// # Errors
    /// Said in words, naming the array: not NumPy, a type that is not a number, arrays of
    /// different lengths, no positions.
    pub fn open(path: &Path, npz: bool, names: &[String], skip: &[String]) -> Result<Self, String> {
        let mut arrays = Vec::new();
        let mut scalars = Vec::new();
        if !npz {
            let src = Source::Plain {
                path: path.to_path_buf(),
                start: 0,
            };
            arrays.push(ArrayStream::new(&src, "the array".into(), names, None)?);
        } else {
            let f = File::open(path).map_err(|e| format!("cannot open it: {e}"))?;
            let mut z = zip::ZipArchive::new(BufReader::new(f))
                .map_err(|e| format!("not a .npz (zip) archive: {e}"))?;
            let mut entries = Vec::new();
            for i in 0..z.len() {
                let e = z
                    .by_index_raw(i)
                    .map_err(|e| format!("entry {i} of the archive: {e}"))?;
                let name = e
                    .name()
                    .map_err(|x| format!("entry {i} of the archive: {x}"))?
                    .trim_end_matches(".npy")
                    .to_owned();
                let start = e
                    .data_start()
                    .ok_or_else(|| format!("entry {name:?}: no data offset"))?;
                let src = match e.compression() {
                    zip::CompressionMethod::Stored => Source::Plain {
                        path: path.to_path_buf(),
                        start,
                    },
                    zip::CompressionMethod::Deflated => Source::Deflated {
                        path: path.to_path_buf(),
                        start,
                        len: e.compressed_size(),
                    },
                    m => {
                        return Err(format!(
                            "the array {name:?} is compressed with {m}; affmap reads stored and deflated entries (np.savez, np.savez_compressed)"
                        ));
                    }
                };
                entries.push((name, src));
            }
            let pick = |cands: &[&str]| {
                entries
                    .iter()
                    .position(|(n, _)| cands.contains(&n.to_ascii_lowercase().as_str()))
            };
            let Some(pi) = pick(POINTS) else {
                return Err(format!(
                    "the archive has no array of positions: name it one of {POINTS:?} (it holds {:?})",
                    entries.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>()
                ));
            };
            let ci = pick(COLOURS);
            let ni = pick(NORMALS);
            let mut order = vec![pi];
            order.extend(ci);
            order.extend(ni);
            let rest: Vec<usize> = (0..entries.len()).filter(|i| !order.contains(i)).collect();
            order.extend(rest);
            for i in order {
                let (name, src) = &entries[i];
                if skip.contains(name) && i != pi {
                    continue;
                }
                let what = format!("the array {name:?}");
                let role_names: Vec<String> = if i == pi {
                    names.to_vec()
                } else if Some(i) == ci {
                    vec!["red".into(), "green".into(), "blue".into()]
                } else if Some(i) == ni {
                    vec!["nx".into(), "ny".into(), "nz".into()]
                } else {
                    vec![]
                };
                let base = (role_names.is_empty() && i != pi).then_some(name.as_str());
                let a = ArrayStream::new(src, what, &role_names, base)?;
                // A 0-d array is a scalar of the scene, not a column.
                if a.head.shape.is_empty() {
                    scalars.push((name.clone(), a.head.descr.clone()));
                    continue;
                }
                arrays.push(a);
            }
        }
        let rows = arrays[0].head.rows;
        for a in &arrays[1..] {
            if a.head.rows != rows {
                return Err(format!(
                    "{} has {} rows but the positions have {rows}: every array must have one row per point (leave it out with skip_properties = [{:?}])",
                    a.what,
                    a.head.rows,
                    a.what.trim_start_matches("the array ").trim_matches('"')
                ));
            }
        }
        let all: Vec<(String, Kind)> = arrays.iter().flat_map(ArrayStream::columns).collect();
        let layout = Layout::new(all, skip)?;
        Ok(Self {
            arrays,
            layout,
            rows,
            done: 0,
            format: if npz { "npz" } else { "npy" },
            scalars,
        })
    }
}

impl ScanReader for NpyReader {
    fn columns(&self) -> Columns {
        self.layout.columns
    }
    fn extra(&self) -> Vec<(String, Kind)> {
        self.layout.extra.clone()
    }
    fn next_chunk(&mut self) -> Result<Option<SceneCloud>, String> {
        if self.done >= self.rows {
            return Ok(None);
        }
        let n = (self.rows - self.done).min(CHUNK as u64) as usize;
        let mut cols = self.layout.chunk(n);
        let mut at = 0;
        for a in &mut self.arrays {
            let k = a.columns().len();
            a.read(self.done, n, &mut cols[at..at + k])?;
            at += k;
        }
        self.done += n as u64;
        Ok(Some(self.layout.assemble(cols)))
    }
    fn points(&self) -> u64 {
        self.rows
    }
    fn header(&self) -> serde_json::Value {
        serde_json::json!({
            "format": self.format,
            "rows": self.rows,
            "arrays": self.arrays.iter().map(|a| serde_json::json!({
                "name": a.what, "dtype": a.head.descr, "shape": a.head.shape, "fortran_order": a.head.fortran,
            })).collect::<Vec<_>>(),
            "scalars": self.scalars.iter().map(|(n, d)| serde_json::json!({"name": n, "dtype": d})).collect::<Vec<_>>(),
        })
    }
}
