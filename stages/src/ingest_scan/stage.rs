//! The `ingest_scan` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use pipeline::progress::Progress;
use pipeline::stage::{ParamBound, closed};
use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::las::LasReader;
use super::npy::NpyReader;
use super::pcd::PcdReader;
use super::ply::PlyReader;
use super::reader::ScanReader;
use crate::core::formats::cloud::{CloudWriter, Columns, Extra, Kind, SceneCloud};

/// The file format of a scan.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScanFormat {
    /// By the file's extension (`.ply`, `.pcd`, `.las`, `.laz`, `.npy`, `.npz`).
    #[default]
    Auto,
    /// PLY.
    Ply,
    /// PCD.
    Pcd,
    /// LAS or LAZ.
    Las,
    /// NumPy `.npy`.
    Npy,
    /// NumPy `.npz`.
    Npz,
}

impl ScanFormat {
    /// The format of `path`: `self`, or by its extension for `Auto`.
    ///
    /// # Errors
    /// For `Auto` and an extension that names no format.
    pub fn of(self, path: &Path) -> Result<Self, String> {
        if self != Self::Auto {
            return Ok(self);
        }
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        Ok(match ext.as_str() {
            "ply" => Self::Ply,
            "pcd" => Self::Pcd,
            "las" | "laz" => Self::Las,
            "npy" => Self::Npy,
            "npz" => Self::Npz,
            "mcap" => {
                return Err("is an MCAP recording: read it with the ingest_mcap stage kind".into());
            }
            _ => {
                return Err(format!(
                    "has the extension {ext:?}, which names no scan format; name the format with \
                     format = \"ply\" | \"pcd\" | \"las\" | \"npy\" | \"npz\""
                ));
            }
        })
    }
}

/// The length unit of a scan's coordinates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Units {
    /// Metres.
    #[default]
    M,
    /// Decimetres.
    Dm,
    /// Centimetres.
    Cm,
    /// Millimetres.
    Mm,
    /// Inches.
    In,
    /// Feet.
    Ft,
}

impl Units {
    /// Metres per unit.
    pub fn metres(self) -> f64 {
        match self {
            Self::M => 1.0,
            Self::Dm => 0.1,
            Self::Cm => 0.01,
            Self::Mm => 0.001,
            Self::In => 0.0254,
            Self::Ft => 0.3048,
        }
    }
}

/// Which of the scan's axes points up (affmap's frames are z-up).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum UpAxis {
    /// +z (no change).
    #[default]
    #[serde(rename = "+z", alias = "z")]
    PlusZ,
    /// −z.
    #[serde(rename = "-z")]
    MinusZ,
    /// +y (most meshes from graphics tools and RGB-D reconstruction).
    #[serde(rename = "+y", alias = "y")]
    PlusY,
    /// −y (a camera's optical frame).
    #[serde(rename = "-y")]
    MinusY,
    /// +x.
    #[serde(rename = "+x", alias = "x")]
    PlusX,
    /// −x.
    #[serde(rename = "-x")]
    MinusX,
}

impl UpAxis {
    /// The rotation taking the scan's axes to z-up ones (a proper rotation: right-handed
    /// frames stay right-handed).
    pub fn rotation(self) -> Matrix3<f64> {
        #[rustfmt::skip]
        let m = match self {
            Self::PlusZ => [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            Self::MinusZ => [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0],
            // (x, y, z) → (x, −z, y)
            Self::PlusY => [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0],
            // (x, y, z) → (x, z, −y)
            Self::MinusY => [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0],
            // (x, y, z) → (−z, y, x)
            Self::PlusX => [0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0],
            // (x, y, z) → (z, y, −x)
            Self::MinusX => [0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0],
        };
        Matrix3::from_row_slice(&m)
    }
    fn name(self) -> &'static str {
        match self {
            Self::PlusZ => "+z",
            Self::MinusZ => "-z",
            Self::PlusY => "+y",
            Self::MinusY => "-y",
            Self::PlusX => "+x",
            Self::MinusX => "-x",
        }
    }
}

pub use crate::core::geom::CropBox;

/// `ingest_scan` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IngestScanParams {
    /// The file format (`auto`: by extension).
    pub format: ScanFormat,
    /// The unit of the file's coordinates.
    pub units: Units,
    /// Which of the file's axes points up.
    pub up_axis: UpAxis,
    /// A fixed rigid transform (4×4, row-major) applied after units and the up axis: the map
    /// frame ← the scan's (z-up, metres) frame.
    pub transform: Option<[[f64; 4]; 4]>,
    /// Keep only points inside this box (map frame, after the transform).
    pub crop: Option<CropBox>,
    /// Column names of a plain 2-D `.npy` array (or of an `.npz`'s positions array).
    pub columns: Vec<String>,
    /// Properties (PLY), fields (PCD), arrays (NPZ) or LAS attributes to leave out.
    pub skip_properties: Vec<String>,
    /// Compute a PLY mesh's vertex normals from its faces when it has none.
    pub normals_from_faces: bool,
    /// Apply a PCD file's `VIEWPOINT` (the sensor's pose) before everything else.
    pub apply_viewpoint: bool,
}

impl Default for IngestScanParams {
    fn default() -> Self {
        Self {
            format: ScanFormat::Auto,
            units: Units::M,
            up_axis: UpAxis::PlusZ,
            transform: None,
            crop: None,
            columns: vec![],
            skip_properties: vec![],
            normals_from_faces: true,
            apply_viewpoint: false,
        }
    }
}

/// The stage.
#[derive(Debug, Clone)]
pub struct IngestScan {
    params: IngestScanParams,
}

/// `transform` checked: a rotation (orthonormal, determinant +1, to 1e-6) and a translation.
fn rigid(t: &[[f64; 4]; 4]) -> Result<(Matrix3<f64>, Vector3<f64>), String> {
    if !t.iter().flatten().all(|v| v.is_finite()) {
        return Err("has a value that is not finite".into());
    }
    if t[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("has last row {:?}, not [0, 0, 0, 1]", t[3]));
    }
    let r = Matrix3::from_fn(|i, j| t[i][j]);
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > 1e-6 || r.determinant() < 0.0 {
        return Err(format!(
            "is not rigid: its upper 3×3 must be a rotation (orthonormal, determinant +1; it is off by {err:.2e}, determinant {:.6}); scale with units and turn the up axis with up_axis",
            r.determinant()
        ));
    }
    Ok((r, Vector3::new(t[0][3], t[1][3], t[2][3])))
}

impl Stage for IngestScan {
    const KIND: &'static str = "ingest_scan";
    // Everything here belongs to one file: how to read it.
    const MODEL_SETTINGS: &'static [&'static str] = &[];
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::PerScene;
    type Params = IngestScanParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("transform[][]", -100_000.0, 100_000.0),
        closed("crop.min_m[]", -100_000.0, 100_000.0).note(" m"),
        closed("crop.max_m[]", -100_000.0, 100_000.0).note(" m"),
    ];

    fn from_params(p: IngestScanParams) -> Result<Self, ParamError> {
        if let Some(t) = &p.transform {
            rigid(t).map_err(|m| ParamError::invalid("transform", t, &m))?;
        }
        if let Some(c) = &p.crop {
            c.check("crop")?;
        }
        for (i, c) in p.columns.iter().enumerate() {
            if c.trim().is_empty() || p.columns[..i].contains(c) {
                return Err(ParamError::invalid(
                    "columns",
                    &p.columns,
                    "needs distinct, non-empty names",
                ));
            }
        }
        Ok(Self { params: p })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::per_scene(
            "scan",
            "the scene's scan: .ply, .pcd, .las, .laz, .npy or .npz",
        )];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene(
            "cloud",
            "cloud.parquet: the scan as a scene cloud",
        )];
        O
    }
    fn describe(&self) -> String {
        format!(
            "scan file → scene cloud (units {:?}, up {})",
            self.params.units,
            self.params.up_axis.name()
        )
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let path = ctx.input("scan")?.path()?.to_path_buf();
        let out = ctx.output_dir("cloud")?.join("cloud.parquet");
        let budget = ctx.run_memory_budget();
        let progress = ctx.progress().clone();
        let report = ingest_to_parquet(&path, &self.params, &out, budget, &progress)?;
        let mut s = RunSummary::default().with_rows("cloud/cloud.parquet", report.points);
        for (k, v) in [
            ("points", report.points),
            ("read_points", report.read),
            ("non_finite_points", report.non_finite),
            ("cropped_points", report.cropped),
        ] {
            s = s.with_metric(k, serde_json::json!(v));
        }
        Ok(s)
    }
}

/// What ingesting a scan did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IngestReport {
    /// Points read from the file.
    pub read: u64,
    /// Points left out because a coordinate was NaN or infinite (no-returns).
    pub non_finite: u64,
    /// Points left out by the crop box.
    pub cropped: u64,
    /// Points written.
    pub points: u64,
}

/// A scan's reader and, for a PCD, its `VIEWPOINT`.
pub type Opened = (Box<dyn ScanReader>, Option<[f64; 7]>);

/// Open the reader for `path`'s format.
///
/// # Errors
/// As the format's reader, naming the file.
pub fn open_reader(path: &Path, p: &IngestScanParams, budget: u64) -> Result<Opened, StageError> {
    let e = |m: String| StageError::invalid_input(path, m);
    let format = p.format.of(path).map_err(e)?;
    Ok(match format {
        ScanFormat::Ply => (
            Box::new(
                PlyReader::open(path, &p.skip_properties, p.normals_from_faces, budget)
                    .map_err(e)?,
            ),
            None,
        ),
        ScanFormat::Pcd => {
            let r = PcdReader::open(path, &p.skip_properties, budget).map_err(e)?;
            let vp = r.viewpoint;
            (Box::new(r), Some(vp))
        }
        ScanFormat::Las => (
            Box::new(LasReader::open(path, &p.skip_properties).map_err(e)?),
            None,
        ),
        ScanFormat::Npy | ScanFormat::Npz => (
            Box::new(
                NpyReader::open(
                    path,
                    format == ScanFormat::Npz,
                    &p.columns,
                    &p.skip_properties,
                )
                .map_err(e)?,
            ),
            None,
        ),
        ScanFormat::Auto => unreachable!("ScanFormat::of never returns Auto"),
    })
}

/// The affine map from the file's coordinates to the map frame (`q = a·p + b`) and the
/// rotation for normals.
fn placement(
    p: &IngestScanParams,
    viewpoint: Option<[f64; 7]>,
) -> (Matrix3<f64>, Vector3<f64>, Matrix3<f64>) {
    let s = p.units.metres();
    let up = p.up_axis.rotation();
    let (tr, tt) = p
        .transform
        .as_ref()
        .and_then(|t| rigid(t).ok())
        .unwrap_or((Matrix3::identity(), Vector3::zeros()));
    let (vr, vt) = match viewpoint {
        Some(v) if p.apply_viewpoint => {
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                v[3], v[4], v[5], v[6],
            ));
            (
                q.to_rotation_matrix().into_inner(),
                Vector3::new(v[0], v[1], v[2]),
            )
        }
        _ => (Matrix3::identity(), Vector3::zeros()),
    };
    let rot = tr * up * vr;
    let a = rot * s;
    let b = tr * up * (vt * s) + tt;
    (a, b, rot)
}

/// A scan being read: its reader and where its points go.
pub struct Ingest {
    path: std::path::PathBuf,
    reader: Box<dyn ScanReader>,
    viewpoint: Option<[f64; 7]>,
    a: Matrix3<f64>,
    b: Vector3<f64>,
    rot: Matrix3<f32>,
    crop: Option<CropBox>,
    /// What it did so far.
    pub report: IngestReport,
}

impl Ingest {
    /// Open `path` (its header; see [`open_reader`]).
    ///
    /// # Errors
    /// As [`open_reader`].
    pub fn open(path: &Path, p: &IngestScanParams, budget: u64) -> Result<Self, StageError> {
        let (reader, viewpoint) = open_reader(path, p, budget)?;
        let (a, b, rot) = placement(p, viewpoint);
        Ok(Self {
            path: path.to_path_buf(),
            reader,
            viewpoint,
            a,
            b,
            rot: rot.cast::<f32>(),
            crop: p.crop.clone(),
            report: IngestReport {
                read: 0,
                non_finite: 0,
                cropped: 0,
                points: 0,
            },
        })
    }
    /// The scene cloud's columns and extra columns.
    pub fn columns(&self) -> (Columns, Vec<(String, Kind)>) {
        (self.reader.columns(), self.reader.extra())
    }
    /// The next chunk in the map frame, with the points that are not finite or cropped away
    /// left out; `None` at the end.
    ///
    /// # Errors
    /// As the reader, naming the file.
    pub fn next_piece(&mut self) -> Result<Option<SceneCloud>, StageError> {
        let Some(mut piece) = self
            .reader
            .next_chunk()
            .map_err(|m| StageError::invalid_input(&self.path, m))?
        else {
            return Ok(None);
        };
        let n = piece.len();
        self.report.read += n as u64;
        let mut keep = vec![true; n];
        for (i, k) in keep.iter_mut().enumerate() {
            let q = self.a * Vector3::new(piece.x[i], piece.y[i], piece.z[i]) + self.b;
            if !(q.x.is_finite() && q.y.is_finite() && q.z.is_finite()) {
                *k = false;
                self.report.non_finite += 1;
                continue;
            }
            if let Some(c) = &self.crop
                && !(0..3).all(|a| q[a] >= c.min_m[a] && q[a] <= c.max_m[a])
            {
                *k = false;
                self.report.cropped += 1;
                continue;
            }
            piece.x[i] = q.x;
            piece.y[i] = q.y;
            piece.z[i] = q.z;
        }
        if let Some(nv) = &mut piece.normals {
            for v in nv.iter_mut() {
                let m = self.rot * Vector3::new(v[0], v[1], v[2]);
                *v = [m.x, m.y, m.z];
            }
        }
        if keep.iter().any(|k| !k) {
            piece.retain_mask(&keep);
        }
        self.report.points += piece.len() as u64;
        Ok(Some(piece))
    }
    /// The cloud's `affmap.*` metadata, once every piece is read.
    ///
    /// # Errors
    /// When no point is left.
    pub fn metadata(&self, p: &IngestScanParams) -> Result<BTreeMap<String, String>, StageError> {
        let rep = &self.report;
        if rep.points == 0 {
            return Err(StageError::invalid_input(
                &self.path,
                format!(
                    "the scan is empty: {} points read, {} with a coordinate that is not finite, {} cropped away; check the crop box",
                    rep.read, rep.non_finite, rep.cropped
                ),
            ));
        }
        let source = self
            .path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let summary = serde_json::json!({
            "source": source,
            "file": self.reader.header(),
            "units": p.units,
            "up_axis": p.up_axis.name(),
            "transform": p.transform,
            "viewpoint_applied": p.apply_viewpoint && self.viewpoint.is_some(),
            "read_points": rep.read,
            "non_finite_points": rep.non_finite,
            "cropped_points": rep.cropped,
            "points": rep.points,
        });
        let mut meta = BTreeMap::new();
        meta.insert("cloud".to_owned(), summary.to_string());
        meta.insert("source".to_owned(), source);
        meta.insert("frame".to_owned(), "map".to_owned());
        Ok(meta)
    }
}

/// Read the scan at `path` into the scene cloud `out`, a chunk at a time.
///
/// # Errors
/// A clear error naming the file: its format unknown or malformed, cut short, or no point
/// left.
pub fn ingest_to_parquet(
    path: &Path,
    p: &IngestScanParams,
    out: &Path,
    budget: u64,
    progress: &Progress,
) -> Result<IngestReport, StageError> {
    let mut ing = Ingest::open(path, p, budget)?;
    let (cols, extra) = ing.columns();
    let mut w = CloudWriter::create_with_extra(out, cols, extra)?;
    progress.set_length(ing.reader.points(), "points");
    while let Some(piece) = ing.next_piece()? {
        w.write(&piece)?;
        progress.inc(piece.len() as u64);
    }
    let meta = ing.metadata(p)?;
    w.finish(&meta)?;
    Ok(ing.report)
}

/// Read a whole scan into memory (tests and tools; the stage streams).
///
/// # Errors
/// As [`ingest_to_parquet`].
pub fn read_scan(path: &Path, p: &IngestScanParams) -> Result<SceneCloud, StageError> {
    let mut ing = Ingest::open(path, p, u64::MAX)?;
    let (cols, extra) = ing.columns();
    let mut c = SceneCloud {
        rgb: cols.rgb.then(Vec::new),
        intensity: cols.intensity.then(Vec::new),
        normals: cols.normals.then(Vec::new),
        extra: extra
            .into_iter()
            .map(|(name, k)| Extra {
                name,
                values: k.column(0),
            })
            .collect(),
        ..SceneCloud::default()
    };
    while let Some(piece) = ing.next_piece()? {
        c.append(&piece);
    }
    c.metadata = ing.metadata(p)?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn up_axes_are_rotations_taking_up_to_z() {
        for (u, v) in [
            (UpAxis::PlusZ, [0.0, 0.0, 1.0]),
            (UpAxis::MinusZ, [0.0, 0.0, -1.0]),
            (UpAxis::PlusY, [0.0, 1.0, 0.0]),
            (UpAxis::MinusY, [0.0, -1.0, 0.0]),
            (UpAxis::PlusX, [1.0, 0.0, 0.0]),
            (UpAxis::MinusX, [-1.0, 0.0, 0.0]),
        ] {
            let r = u.rotation();
            assert!((r.determinant() - 1.0).abs() < 1e-12, "{u:?}");
            assert_eq!(r * Vector3::from(v), Vector3::new(0.0, 0.0, 1.0), "{u:?}");
        }
    }

    #[test]
    fn transforms_must_be_rigid() {
        let mut t = [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        assert!(rigid(&t).is_ok());
        t[0][0] = 2.0;
        assert!(rigid(&t).unwrap_err().contains("not rigid"));
        t[0][0] = 0.0;
        t[3][3] = 2.0;
        assert!(rigid(&t).unwrap_err().contains("last row"));
        let mirror = [
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        assert!(rigid(&mirror).unwrap_err().contains("determinant"));
    }

    #[test]
    fn formats_by_extension() {
        assert_eq!(ScanFormat::Auto.of(Path::new("a.PLY")), Ok(ScanFormat::Ply));
        assert_eq!(ScanFormat::Auto.of(Path::new("a.laz")), Ok(ScanFormat::Las));
        assert!(
            ScanFormat::Auto
                .of(Path::new("a.mcap"))
                .unwrap_err()
                .contains("ingest_mcap")
        );
        assert!(
            ScanFormat::Auto
                .of(Path::new("a.xyz"))
                .unwrap_err()
                .contains("format =")
        );
        assert_eq!(ScanFormat::Pcd.of(Path::new("a.xyz")), Ok(ScanFormat::Pcd));
    }
}
