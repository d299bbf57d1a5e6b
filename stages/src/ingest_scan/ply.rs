//! PLY (ASCII, binary little- and big-endian; point clouds and meshes).
//!
//! The `vertex` element's scalar properties become columns: `x`/`y`/`z`, `red`/`green`/
//! `blue`, `nx`/`ny`/`nz`, `intensity`, and every other scalar property an extra column in its
//! stored type. List properties on vertices are read past. A mesh without vertex normals gets
//! them from its faces (`normals_from_faces`): each polygon, fanned into triangles, adds its
//! area-weighted normal to its vertices; a vertex that no face with area touches gets (0,0,0).
//! Other elements are read past. Points stream a chunk at a time; normals from faces need a
//! first pass that holds every vertex's position and normal (36 bytes a vertex).

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use super::layout::Layout;
use super::reader::{CHUNK, ScanReader, Tokens, header_line, read_exact};
use crate::core::formats::cloud::{Columns, Kind, SceneCloud, Values};

/// A property of an element.
#[derive(Debug, Clone, PartialEq)]
enum Prop {
    Scalar(String, Kind),
    List {
        name: String,
        count: Kind,
        item: Kind,
    },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Prop>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    Binary { big_endian: bool },
}

/// The parsed header.
#[derive(Debug, Clone)]
struct Header {
    format: Format,
    elements: Vec<Element>,
    comments: Vec<String>,
}

fn kind(t: &str) -> Option<Kind> {
    Some(match t {
        "char" | "int8" => Kind::I8,
        "uchar" | "uint8" => Kind::U8,
        "short" | "int16" => Kind::I16,
        "ushort" | "uint16" => Kind::U16,
        "int" | "int32" => Kind::I32,
        "uint" | "uint32" => Kind::U32,
        "float" | "float32" => Kind::F32,
        "double" | "float64" => Kind::F64,
        _ => return None,
    })
}

fn parse_header(r: &mut impl BufRead) -> Result<Header, String> {
    let magic = header_line(r, "PLY")?.unwrap_or_default();
    if magic.trim() != "ply" {
        return Err("the file does not start with \"ply\": it is not a PLY file".into());
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut comments = Vec::new();
    let mut n = 1;
    loop {
        n += 1;
        let Some(line) = header_line(r, "PLY")? else {
            return Err("the PLY header has no end_header line".into());
        };
        let words: Vec<&str> = line.split_whitespace().collect();
        let bad = |what: &str| format!("PLY header line {n} ({line:?}): {what}");
        match words.as_slice() {
            [] => {}
            ["end_header"] => break,
            ["comment", ..] | ["obj_info", ..] => {
                comments.push(line.split_once(' ').map_or("", |x| x.1).to_owned());
            }
            ["format", f, v] => {
                if !v.starts_with('1') {
                    return Err(bad("only PLY version 1.0 is known"));
                }
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Binary { big_endian: false },
                    "binary_big_endian" => Format::Binary { big_endian: true },
                    _ => {
                        return Err(bad(
                            "the format is not ascii, binary_little_endian or binary_big_endian",
                        ));
                    }
                });
            }
            ["element", name, count] => elements.push(Element {
                name: (*name).to_owned(),
                count: count
                    .parse()
                    .map_err(|_| bad("the element count is not a number"))?,
                props: Vec::new(),
            }),
            ["property", "list", c, i, name] => {
                let e = elements
                    .last_mut()
                    .ok_or_else(|| bad("a property before any element"))?;
                let (Some(count), Some(item)) = (kind(c), kind(i)) else {
                    return Err(bad("unknown list types"));
                };
                if count.is_float() {
                    return Err(bad("a list's count type must be an integer"));
                }
                e.props.push(Prop::List {
                    name: (*name).to_owned(),
                    count,
                    item,
                });
            }
            ["property", t, name] => {
                let e = elements
                    .last_mut()
                    .ok_or_else(|| bad("a property before any element"))?;
                let k = kind(t).ok_or_else(|| bad(&format!("unknown property type {t:?}")))?;
                e.props.push(Prop::Scalar((*name).to_owned(), k));
            }
            _ => return Err(bad("not a PLY header line")),
        }
    }
    let format = format.ok_or("the PLY header has no format line")?;
    Ok(Header {
        format,
        elements,
        comments,
    })
}

enum Body<R> {
    Ascii(Tokens<R>),
    Binary { r: R, big_endian: bool },
}

impl<R: BufRead> Body<R> {
    fn new(r: R, f: Format) -> Self {
        match f {
            Format::Ascii => Self::Ascii(Tokens::new(r)),
            Format::Binary { big_endian } => Self::Binary { r, big_endian },
        }
    }
    /// Read one value of `k` into `into` (or past it when `None`).
    fn value(
        &mut self,
        k: Kind,
        into: Option<&mut Values>,
        what: &dyn Fn() -> String,
    ) -> Result<(), String> {
        match self {
            Self::Ascii(t) => {
                let line = t.line_no;
                let tok = t
                    .next_token()?
                    .ok_or_else(|| format!("the file ends inside {}: it is cut short", what()))?;
                match into {
                    Some(v) => v
                        .push_str(tok)
                        .map_err(|e| format!("{} (line {line} of the body): {e}", what())),
                    None => {
                        let mut v = k.column(1);
                        v.push_str(tok)
                            .map_err(|e| format!("{} (line {line} of the body): {e}", what()))
                    }
                }
            }
            Self::Binary { r, big_endian } => {
                let mut b = [0u8; 8];
                let b = &mut b[..k.size()];
                read_exact(r, b, what)?;
                if let Some(v) = into {
                    v.push_bytes(b, *big_endian);
                }
                Ok(())
            }
        }
    }
    /// One value of `k` as f64.
    fn number(&mut self, k: Kind, what: &dyn Fn() -> String) -> Result<f64, String> {
        let mut v = k.column(1);
        self.value(k, Some(&mut v), what)?;
        Ok(v.f64_at(0))
    }
    /// A list's count.
    fn count(&mut self, k: Kind, what: &dyn Fn() -> String) -> Result<usize, String> {
        let c = self.number(k, what)?;
        if !(0.0..=1e9).contains(&c) || c.fract() != 0.0 {
            return Err(format!("{}: a list length of {c}", what()));
        }
        Ok(c as usize)
    }
    /// Read past one record of `e`.
    fn skip_record(&mut self, e: &Element, i: u64) -> Result<(), String> {
        let what = || format!("{} {i}", e.name);
        for p in &e.props {
            match p {
                Prop::Scalar(_, k) => self.value(*k, None, &what)?,
                Prop::List { count, item, .. } => {
                    let c = self.count(*count, &what)?;
                    match self {
                        Self::Binary { r, .. } => {
                            let len = (c * item.size()) as u64;
                            let got =
                                std::io::copy(&mut r.by_ref().take(len), &mut std::io::sink())
                                    .map_err(|e| format!("cannot read {}: {e}", what()))?;
                            if got < len {
                                return Err(format!(
                                    "the file ends inside {}: it is cut short",
                                    what()
                                ));
                            }
                        }
                        Self::Ascii(_) => {
                            for _ in 0..c {
                                self.value(*item, None, &what)?;
                            }
                        }
                    }
                }
            }
        }
        Ok(())
    }
    fn skip_element(&mut self, e: &Element) -> Result<(), String> {
        for i in 0..e.count {
            self.skip_record(e, i)?;
        }
        Ok(())
    }
}

fn open(path: &Path) -> Result<(Header, Body<BufReader<File>>), String> {
    let f = File::open(path).map_err(|e| format!("cannot open it: {e}"))?;
    let mut r = BufReader::with_capacity(1 << 20, f);
    let h = parse_header(&mut r)?;
    let body = Body::new(r, h.format);
    Ok((h, body))
}

/// A PLY file's vertices, a chunk at a time.
pub struct PlyReader {
    header: Header,
    body: Body<BufReader<File>>,
    vertex: usize,
    layout: Layout,
    left: u64,
    done: u64,
    normals: Option<Vec<[f32; 3]>>,
    faces: u64,
}

impl PlyReader {
    /// Open `path`: the header, and (for a mesh without vertex normals, when
    /// `normals_from_faces`) a first pass computing normals from the faces, within
    /// `budget_bytes`.
    ///
    /// # Errors
    /// Said in words: not PLY, no vertex element, malformed or cut-short records, a face
    /// naming a vertex that does not exist, a mesh too big for the budget.
    pub fn open(
        path: &Path,
        skip: &[String],
        normals_from_faces: bool,
        budget_bytes: u64,
    ) -> Result<Self, String> {
        let (header, mut body) = open(path)?;
        let vertex = header
            .elements
            .iter()
            .position(|e| e.name == "vertex")
            .ok_or("the PLY file has no \"vertex\" element")?;
        let scalars: Vec<(String, Kind)> = header.elements[vertex]
            .props
            .iter()
            .filter_map(|p| match p {
                Prop::Scalar(n, k) => Some((n.clone(), *k)),
                Prop::List { .. } => None,
            })
            .collect();
        let mut layout = Layout::new(scalars, skip)?;
        let face = header.elements.iter().position(|e| e.name == "face");
        let mut normals = None;
        let mut faces = 0;
        if let Some(fi) = face
            && normals_from_faces
            && !layout.columns.normals
        {
            if fi < vertex {
                return Err("the faces come before the vertices, so their normals cannot be computed as the file streams; set normals_from_faces = false".into());
            }
            let (n, f) = face_normals(path, &header, vertex, fi, &layout, budget_bytes)?;
            normals = Some(n);
            faces = f;
            layout.columns.normals = true;
        }
        for e in &header.elements[..vertex] {
            body.skip_element(e)?;
        }
        let left = header.elements[vertex].count;
        Ok(Self {
            header,
            body,
            vertex,
            layout,
            left,
            done: 0,
            normals,
            faces,
        })
    }

    /// Read up to `n` vertex records into columns.
    fn read_vertices(&mut self, n: usize) -> Result<Vec<Option<Values>>, String> {
        let e = &self.header.elements[self.vertex];
        read_vertices(&mut self.body, e, &self.layout, self.done, n)
    }
}

/// Vertices `first..first + n` of `e` into the layout's columns (list properties read past).
fn read_vertices<R: BufRead>(
    body: &mut Body<R>,
    e: &Element,
    layout: &Layout,
    first: u64,
    n: usize,
) -> Result<Vec<Option<Values>>, String> {
    let mut cols = layout.chunk(n);
    for i in 0..n as u64 {
        let index = first + i;
        let what = || format!("vertex {index}");
        let mut f = 0;
        for p in &e.props {
            match p {
                Prop::Scalar(_, k) => {
                    body.value(*k, cols[f].as_mut(), &what)?;
                    f += 1;
                }
                Prop::List { count, item, .. } => {
                    let c = body.count(*count, &what)?;
                    for _ in 0..c {
                        body.value(*item, None, &what)?;
                    }
                }
            }
        }
    }
    Ok(cols)
}

/// First pass: every vertex's position, then the faces' area-weighted normals.
fn face_normals(
    path: &Path,
    h: &Header,
    vertex: usize,
    face: usize,
    layout: &Layout,
    budget: u64,
) -> Result<(Vec<[f32; 3]>, u64), String> {
    let nv = h.elements[vertex].count;
    let need = nv.saturating_mul(36);
    if need > budget {
        return Err(format!(
            "computing normals from the faces of {nv} vertices needs {} MiB, more than the run's \
             memory budget of {} MiB; raise [resources] memory_mb or set normals_from_faces = false",
            need >> 20,
            budget >> 20
        ));
    }
    let (_, mut body) = open(path)?;
    for e in &h.elements[..vertex] {
        body.skip_element(e)?;
    }
    let e = &h.elements[vertex];
    let mut pos: Vec<[f64; 3]> = Vec::with_capacity(nv as usize);
    let mut done = 0u64;
    while done < nv {
        let n = (nv - done).min(CHUNK as u64) as usize;
        let cols = read_vertices(&mut body, e, layout, done, n)?;
        let piece = layout.assemble(cols);
        pos.extend((0..n).map(|i| [piece.x[i], piece.y[i], piece.z[i]]));
        done += n as u64;
    }
    for e in &h.elements[vertex + 1..face] {
        body.skip_element(e)?;
    }
    let fe = &h.elements[face];
    let index_prop = fe
        .props
        .iter()
        .position(|p| matches!(p, Prop::List { name, .. } if name == "vertex_indices" || name == "vertex_index"))
        .ok_or("the face element has no vertex_indices list")?;
    let mut acc = vec![[0f64; 3]; nv as usize];
    let mut idx: Vec<usize> = Vec::new();
    for fi in 0..fe.count {
        let what = || format!("face {fi}");
        for (pi, p) in fe.props.iter().enumerate() {
            match p {
                Prop::Scalar(_, k) => body.value(*k, None, &what)?,
                Prop::List { count, item, .. } => {
                    let c = body.count(*count, &what)?;
                    if pi != index_prop {
                        for _ in 0..c {
                            body.value(*item, None, &what)?;
                        }
                        continue;
                    }
                    idx.clear();
                    for _ in 0..c {
                        let v = body.number(*item, &what)?;
                        if !(0.0..nv as f64).contains(&v) || v.fract() != 0.0 {
                            return Err(format!(
                                "face {fi} names vertex {v}, but there are {nv} vertices"
                            ));
                        }
                        idx.push(v as usize);
                    }
                }
            }
        }
        // Fan the polygon into triangles; each adds its cross product (twice its area, in
        // the direction of its normal) to its three vertices.
        for t in 1..idx.len().saturating_sub(1) {
            let (a, b, c) = (pos[idx[0]], pos[idx[t]], pos[idx[t + 1]]);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            for &k in &[idx[0], idx[t], idx[t + 1]] {
                for d in 0..3 {
                    acc[k][d] += n[d];
                }
            }
        }
    }
    let normals = acc
        .iter()
        .map(|n| {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if len > 0.0 && len.is_finite() {
                [
                    (n[0] / len) as f32,
                    (n[1] / len) as f32,
                    (n[2] / len) as f32,
                ]
            } else {
                [0.0; 3]
            }
        })
        .collect();
    Ok((normals, fe.count))
}

impl ScanReader for PlyReader {
    fn columns(&self) -> Columns {
        self.layout.columns
    }
    fn extra(&self) -> Vec<(String, Kind)> {
        self.layout.extra.clone()
    }
    fn next_chunk(&mut self) -> Result<Option<SceneCloud>, String> {
        if self.left == 0 {
            return Ok(None);
        }
        let n = self.left.min(CHUNK as u64) as usize;
        let cols = self.read_vertices(n)?;
        let mut piece = self.layout.assemble(cols);
        if let Some(all) = &self.normals {
            let s = self.done as usize;
            piece.normals = Some(all[s..s + n].to_vec());
        }
        self.done += n as u64;
        self.left -= n as u64;
        Ok(Some(piece))
    }
    fn points(&self) -> u64 {
        self.header.elements[self.vertex].count
    }
    fn header(&self) -> serde_json::Value {
        serde_json::json!({
            "format": "ply",
            "encoding": match self.header.format {
                Format::Ascii => "ascii",
                Format::Binary { big_endian: false } => "binary_little_endian",
                Format::Binary { big_endian: true } => "binary_big_endian",
            },
            "vertices": self.header.elements[self.vertex].count,
            "faces": self.header.elements.iter().find(|e| e.name == "face").map_or(0, |e| e.count),
            "normals_from_faces": self.normals.is_some(),
            "faces_read": self.faces,
            "comments": self.header.comments,
        })
    }
}
