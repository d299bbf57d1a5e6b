//! Stage kind `ingest_mcap` (per-scene): a ROS 2 MCAP recording → one registered point cloud.
//!
//! Reads every `sensor_msgs/msg/PointCloud2` message (of the configured topics, default all),
//! decodes it whatever its field layout (fields by name, datatypes 1–8, float32 or float64
//! xyz, padding, organised clouds, either byte order), drops NaN and (0,0,0) no-returns
//! whatever `is_dense` claims, carries `rgb`/`rgba`, `intensity` and normals through,
//! registers each cloud into `target_frame` through `/tf` and `/tf_static` at the cloud's
//! header stamp, then crops, optionally removes outliers, and writes the scene cloud
//! ([`crate::cloud`]).
//!
//! | param | type | default | meaning |
//! |---|---|---|---|
//! | `topics` | `[string]` | `[]` (all) | PointCloud2 topics to read |
//! | `target_frame` | string | `"map"` | frame the scene cloud is expressed in |
//! | `assume_target_frame` | bool | `false` | a cloud whose frame has no TF path to the target is taken as already in it (else an error) |
//! | `tf_tolerance_secs` | float ≥ 0 | `0.05` | how far a stamp may lie outside the TF samples |
//! | `crop` | `{ min_m, max_m }` | none | keep points inside this box (target frame) |
//! | `outliers` | `{ radius_m, min_neighbours }` | none | drop points with fewer neighbours within the radius |
//! | `max_bad_messages` | int | `0` | undecodable clouds tolerated (each a warning) before the scene fails |
//!
//! Input `scan`: the scene's `.mcap`. Output `cloud`: `cloud.parquet`. Errors name the file,
//! topic and message index.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pipeline::progress::Progress;
use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::cloud::{SceneCloud, write_parquet};
use crate::mcapio::{ReadError, for_each_message_in};
use crate::ros::msgs::{POINTCLOUD2, PointCloud2, TFMESSAGE, TfMessage, datatype};
use crate::ros::tf::TfBuffer;

/// An axis-aligned box, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropBox {
    /// Lower corner.
    pub min_m: [f64; 3],
    /// Upper corner.
    pub max_m: [f64; 3],
}

/// Radius outlier removal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutlierParams {
    /// Neighbourhood radius, metres (> 0).
    pub radius_m: f64,
    /// Points with fewer neighbours (not counting themselves) are dropped.
    pub min_neighbours: u32,
}

/// `ingest_mcap` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IngestMcapParams {
    /// PointCloud2 topics to read (empty: all).
    #[serde(default)]
    pub topics: Vec<String>,
    /// Frame of the output cloud.
    #[serde(default = "default_target")]
    pub target_frame: String,
    /// Take unconnected clouds as already in the target frame.
    #[serde(default)]
    pub assume_target_frame: bool,
    /// TF stamp tolerance, seconds.
    #[serde(default = "default_tol")]
    pub tf_tolerance_secs: f64,
    /// Crop box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop: Option<CropBox>,
    /// Outlier removal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outliers: Option<OutlierParams>,
    /// Undecodable clouds tolerated.
    #[serde(default)]
    pub max_bad_messages: u64,
}

fn default_target() -> String {
    "map".into()
}
fn default_tol() -> f64 {
    0.05
}

impl Default for IngestMcapParams {
    fn default() -> Self {
        Self {
            topics: vec![],
            target_frame: default_target(),
            assume_target_frame: false,
            tf_tolerance_secs: default_tol(),
            crop: None,
            outliers: None,
            max_bad_messages: 0,
        }
    }
}

/// The stage.
#[derive(Debug, Clone)]
pub struct IngestMcap {
    params: IngestMcapParams,
}

impl Stage for IngestMcap {
    const KIND: &'static str = "ingest_mcap";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::PerScene;
    type Params = IngestMcapParams;

    fn from_params(p: IngestMcapParams) -> Result<Self, ParamError> {
        if p.target_frame.trim().is_empty() {
            return Err(ParamError::invalid(
                "target_frame",
                &p.target_frame,
                "must not be empty",
            ));
        }
        if !(p.tf_tolerance_secs.is_finite() && p.tf_tolerance_secs >= 0.0) {
            return Err(ParamError::out_of_range(
                "tf_tolerance_secs",
                p.tf_tolerance_secs,
                ">= 0",
            ));
        }
        if let Some(c) = &p.crop
            && !(0..3).all(|i| {
                c.min_m[i].is_finite() && c.max_m[i].is_finite() && c.min_m[i] < c.max_m[i]
            })
        {
            return Err(ParamError::invalid(
                "crop",
                c,
                "needs finite min_m < max_m on every axis",
            ));
        }
        if let Some(o) = &p.outliers
            && !(o.radius_m.is_finite() && o.radius_m > 0.0)
        {
            return Err(ParamError::out_of_range(
                "outliers.radius_m",
                o.radius_m,
                "> 0",
            ));
        }
        Ok(Self { params: p })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::per_scene("scan", "the scene's MCAP recording")];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene(
            "cloud",
            "cloud.parquet: the registered scene cloud",
        )];
        O
    }
    fn describe(&self) -> String {
        format!("MCAP → scene cloud in frame {:?}", self.params.target_frame)
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let path = ctx.input("scan")?.path()?.to_path_buf();
        let progress = ctx.progress().clone();
        let mut warnings = Vec::new();
        let (cloud, report) =
            ingest_file_with_progress(&path, &self.params, |w| warnings.push(w), &progress)?;
        for w in warnings {
            ctx.warn(w);
        }
        let out = ctx.output_dir("cloud")?.join("cloud.parquet");
        let n = write_parquet(&out, &cloud)?;
        let mut s = RunSummary::default().with_rows("cloud/cloud.parquet", n);
        for (k, v) in report {
            s = s.with_metric(&k, v);
        }
        Ok(s)
    }
}

/// A decoded cloud, or why it could not be decoded.
type DecodeResult<'a> = Result<(PointCloud2<'a>, Decoded), String>;

/// One PointCloud2 message kept for registration.
struct PendingCloud {
    topic: String,
    index: u64,
    payload: Vec<u8>,
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Refused(String);

fn invalid(path: &Path, msg: impl Into<String>) -> StageError {
    StageError::invalid_input(path, msg)
}

/// Points of one cloud in its own frame.
#[derive(Debug, Default)]
struct Decoded {
    xyz: Vec<[f64; 3]>,
    rgb: Option<Vec<[u8; 3]>>,
    intensity: Option<Vec<f32>>,
    normals: Option<Vec<[f64; 3]>>,
    total: u64,
}

#[derive(Clone, Copy)]
struct FieldReader {
    offset: usize,
    dt: u8,
    big: bool,
}

impl FieldReader {
    #[inline]
    fn get(&self, p: &[u8]) -> f64 {
        let o = self.offset;
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut b = [0u8; $n];
                b.copy_from_slice(&p[o..o + $n]);
                if self.big {
                    <$t>::from_be_bytes(b)
                } else {
                    <$t>::from_le_bytes(b)
                }
            }};
        }
        match self.dt {
            datatype::INT8 => f64::from(p[o] as i8),
            datatype::UINT8 => f64::from(p[o]),
            datatype::INT16 => f64::from(rd!(i16, 2)),
            datatype::UINT16 => f64::from(rd!(u16, 2)),
            datatype::INT32 => f64::from(rd!(i32, 4)),
            datatype::UINT32 => f64::from(rd!(u32, 4)),
            datatype::FLOAT32 => f64::from(rd!(f32, 4)),
            _ => rd!(f64, 8),
        }
    }
    /// The raw 32 bits (for packed colours).
    #[inline]
    fn bits32(&self, p: &[u8]) -> u32 {
        let o = self.offset;
        let mut b = [0u8; 4];
        b.copy_from_slice(&p[o..o + 4]);
        if self.big {
            u32::from_be_bytes(b)
        } else {
            u32::from_le_bytes(b)
        }
    }
}

/// Decode a CDR PointCloud2 payload and count its valid points (for fuzzing and tools).
///
/// # Errors
/// A message saying what is malformed.
pub fn count_valid_points(payload: &[u8]) -> Result<usize, String> {
    let pc = PointCloud2::decode(payload).map_err(|e| e.to_string())?;
    Ok(decode_points(&pc)?.xyz.len())
}

/// Decode a PointCloud2's points. Errors are messages (the caller adds file/topic/index).
fn decode_points(pc: &PointCloud2<'_>) -> Result<Decoded, String> {
    let step = pc.point_step as usize;
    let (w, h) = (pc.width as usize, pc.height as usize);
    let total = w.checked_mul(h).ok_or("width × height overflows")?;
    if total == 0 {
        return Ok(Decoded::default());
    }
    if step == 0 {
        return Err("point_step is 0".into());
    }
    let row_step = if h == 1 && pc.row_step == 0 {
        w * step
    } else {
        pc.row_step as usize
    };
    if row_step < w.saturating_mul(step) {
        return Err(format!(
            "row_step {row_step} is smaller than width × point_step = {}",
            w * step
        ));
    }
    let needed = (h - 1)
        .checked_mul(row_step)
        .and_then(|v| v.checked_add(w * step))
        .ok_or("size overflows")?;
    if pc.data.len() < needed {
        return Err(format!(
            "data holds {} bytes, but {h} rows of {w} points (point_step {step}, row_step {row_step}) need {needed}",
            pc.data.len()
        ));
    }
    let field = |name: &str| -> Result<Option<FieldReader>, String> {
        let Some(f) = pc.fields.iter().find(|f| f.name == name) else {
            return Ok(None);
        };
        let size = datatype::size(f.datatype)
            .ok_or_else(|| format!("field {name:?} has unknown datatype {}", f.datatype))?;
        if f.offset as usize + size > step {
            return Err(format!(
                "field {name:?} at offset {} (size {size}) overruns point_step {step}",
                f.offset
            ));
        }
        Ok(Some(FieldReader {
            offset: f.offset as usize,
            dt: f.datatype,
            big: pc.is_bigendian,
        }))
    };
    let names: Vec<&str> = pc.fields.iter().map(|f| f.name.as_str()).collect();
    let xyz_field = |n: &str| -> Result<FieldReader, String> {
        let f = field(n)?
            .ok_or_else(|| format!("cloud has no {n:?} field (fields: {})", names.join(", ")))?;
        if f.dt != datatype::FLOAT32 && f.dt != datatype::FLOAT64 {
            return Err(format!(
                "field {n:?} has datatype {}; x, y, z must be float32 (7) or float64 (8)",
                f.dt
            ));
        }
        Ok(f)
    };
    let (fx, fy, fz) = (xyz_field("x")?, xyz_field("y")?, xyz_field("z")?);
    let colour = match (field("rgb")?, field("rgba")?) {
        (Some(f), _) | (None, Some(f)) if datatype::size(f.dt) == Some(4) => Some(f),
        (Some(_), _) | (None, Some(_)) => {
            return Err("rgb/rgba field must be 4 bytes (float32 or uint32)".into());
        }
        (None, None) => None,
    };
    let fi = field("intensity")?;
    let normals = match (field("normal_x")?, field("normal_y")?, field("normal_z")?) {
        (Some(a), Some(b), Some(c)) => Some((a, b, c)),
        _ => None,
    };
    let mut d = Decoded {
        rgb: colour.map(|_| Vec::new()),
        intensity: fi.map(|_| Vec::new()),
        normals: normals.map(|_| Vec::new()),
        total: total as u64,
        ..Decoded::default()
    };
    d.xyz.reserve(total);
    for r in 0..h {
        let row = &pc.data[r * row_step..r * row_step + w * step];
        for p in row.chunks_exact(step) {
            let (x, y, z) = (fx.get(p), fy.get(p), fz.get(p));
            if !(x.is_finite() && y.is_finite() && z.is_finite())
                || (x == 0.0 && y == 0.0 && z == 0.0)
            {
                continue;
            }
            d.xyz.push([x, y, z]);
            if let (Some(f), Some(v)) = (colour, d.rgb.as_mut()) {
                let bits = f.bits32(p);
                v.push([(bits >> 16) as u8, (bits >> 8) as u8, bits as u8]);
            }
            if let (Some(f), Some(v)) = (fi, d.intensity.as_mut()) {
                v.push(f.get(p) as f32);
            }
            if let (Some((a, b, c)), Some(v)) = (normals, d.normals.as_mut()) {
                v.push([a.get(p), b.get(p), c.get(p)]);
            }
        }
    }
    Ok(d)
}

/// Ingest one MCAP file into a scene cloud. `warn` receives partial-failure warnings.
///
/// # Errors
/// Bad input (naming file, topic, message index), or I/O failure.
pub fn ingest_file(
    path: &Path,
    p: &IngestMcapParams,
    warn: impl FnMut(String),
) -> Result<(SceneCloud, BTreeMap<String, serde_json::Value>), StageError> {
    ingest_file_with_progress(path, p, warn, &Progress::hidden())
}

/// As [`ingest_file`], reporting progress per decoded cloud.
///
/// # Errors
/// As [`ingest_file`].
pub fn ingest_file_with_progress(
    path: &Path,
    p: &IngestMcapParams,
    warn: impl FnMut(String),
    progress: &Progress,
) -> Result<(SceneCloud, BTreeMap<String, serde_json::Value>), StageError> {
    let file = std::fs::File::open(path).map_err(|e| StageError::io("open", path, e))?;
    ingest_reader(
        path,
        std::io::BufReader::with_capacity(1 << 20, file),
        p,
        warn,
        progress,
    )
}

/// As [`ingest_file`], from any reader; `path` only names the source in messages.
///
/// # Errors
/// As [`ingest_file`].
pub fn ingest_reader(
    path: &Path,
    reader: impl std::io::Read,
    p: &IngestMcapParams,
    mut warn: impl FnMut(String),
    progress: &Progress,
) -> Result<(SceneCloud, BTreeMap<String, serde_json::Value>), StageError> {
    progress.set_message("reading");
    let mut tf = TfBuffer::new();
    let mut pending: Vec<PendingCloud> = Vec::new();
    let mut topics_seen: BTreeMap<String, (String, String, u64)> = BTreeMap::new();
    let stats = for_each_message_in(reader, |m| {
        let ch = m.channel;
        let e = topics_seen
            .entry(ch.topic.clone())
            .or_insert_with(|| (ch.schema_name.clone(), ch.message_encoding.clone(), 0));
        e.2 += 1;
        let wanted = p.topics.is_empty() || p.topics.iter().any(|t| t == &ch.topic);
        // ROS 1 names drop the "/msg/" part: recognise them so the encoding error is precise.
        let schema = ch.schema_name.replace("/msg/", "/");
        if schema == TFMESSAGE.replace("/msg/", "/") {
            if ch.message_encoding != "cdr" {
                return Err(Refused(format!(
                    "topic {:?}, message {}: message encoding {:?} is not supported; affmap reads ROS 2 \
                     CDR (convert the recording to ROS 2, e.g. with rosbags-convert)",
                    ch.topic, m.index, ch.message_encoding
                )));
            }
            let msg = TfMessage::decode(m.data).map_err(|e| {
                Refused(format!("topic {:?}, message {}: cannot decode TFMessage: {e}", ch.topic, m.index))
            })?;
            let is_static = ch.topic.ends_with("tf_static");
            for t in &msg.transforms {
                tf.insert(t, is_static)
                    .map_err(|e| Refused(format!("topic {:?}, message {}: {e}", ch.topic, m.index)))?;
            }
        } else if schema == POINTCLOUD2.replace("/msg/", "/") && wanted {
            if ch.message_encoding != "cdr" {
                return Err(Refused(format!(
                    "topic {:?}, message {}: message encoding {:?} is not supported; affmap reads ROS 2 \
                     CDR (convert the recording to ROS 2, e.g. with rosbags-convert)",
                    ch.topic, m.index, ch.message_encoding
                )));
            }
            pending.push(PendingCloud { topic: ch.topic.clone(), index: m.index, payload: m.data.to_vec() });
        }
        Ok(())
    })
    .map_err(|e| match e {
        ReadError::Io(io) => StageError::io("read", path, io),
        ReadError::Mcap { .. } => invalid(path, format!("{e}; the file is truncated or corrupt (re-copy or re-record it)")),
        ReadError::Callback(Refused(m)) => invalid(path, m),
    })?;
    for t in &p.topics {
        match topics_seen.get(t) {
            None => {
                let known: Vec<&str> = topics_seen.keys().map(String::as_str).collect();
                return Err(invalid(
                    path,
                    format!(
                        "topic {t:?} is not in the file (topics: {})",
                        known.join(", ")
                    ),
                ));
            }
            Some((schema, _, _))
                if schema.replace("/msg/", "/") != POINTCLOUD2.replace("/msg/", "/") =>
            {
                return Err(invalid(
                    path,
                    format!("topic {t:?} carries {schema:?}, not {POINTCLOUD2}"),
                ));
            }
            _ => {}
        }
    }
    if pending.is_empty() {
        let list: Vec<String> = topics_seen
            .iter()
            .map(|(t, (s, _, n))| format!("{t} [{s}, {n} msgs]"))
            .collect();
        return Err(invalid(
            path,
            format!(
                "no {POINTCLOUD2} messages to ingest (topics: {}); record the depth camera's point cloud topic",
                if list.is_empty() {
                    "none".to_owned()
                } else {
                    list.join(", ")
                }
            ),
        ));
    }

    // Decode every cloud in parallel, then register it.
    progress.set_length(pending.len() as u64, "clouds");
    progress.set_message("decoding");
    let tol = (p.tf_tolerance_secs * 1e9) as i64;
    let decoded: Vec<(usize, DecodeResult<'_>)> = pending
        .par_iter()
        .enumerate()
        .map(|(i, pc)| {
            let r = PointCloud2::decode(&pc.payload)
                .map_err(|e| e.to_string())
                .and_then(|m| decode_points(&m).map(|d| (m, d)));
            progress.inc(1);
            (i, r)
        })
        .collect();
    let mut cloud = SceneCloud::default();
    let mut frames_meta = Vec::new();
    let mut bad = 0u64;
    let mut unconnected: BTreeMap<String, u64> = BTreeMap::new();
    let mut has_rgb = true;
    let mut has_int = true;
    let mut has_normals = true;
    let mut parts: Vec<(usize, Isometry3<f64>, Decoded)> = Vec::new();
    for (i, r) in decoded {
        let pc = &pending[i];
        let (msg, d) = match r {
            Ok(v) => v,
            Err(e) => {
                bad += 1;
                let m = format!(
                    "topic {:?}, message {}: cannot decode PointCloud2: {e}",
                    pc.topic, pc.index
                );
                if bad > p.max_bad_messages {
                    return Err(invalid(
                        path,
                        format!("{m} (max_bad_messages = {})", p.max_bad_messages),
                    ));
                }
                warn(m);
                continue;
            }
        };
        let frame = msg.header.frame_id.trim_start_matches('/').to_owned();
        let stamp = msg.header.stamp.as_nanos();
        let t = match tf.lookup(&p.target_frame, &frame, stamp, tol) {
            Ok(t) => t,
            Err(crate::ros::tf::TfError::NoPath { .. }) if p.assume_target_frame => {
                *unconnected.entry(frame.clone()).or_default() += 1;
                Isometry3::identity()
            }
            Err(e) => {
                return Err(invalid(
                    path,
                    format!(
                        "topic {:?}, message {} (frame {frame:?}): {e}; set target_frame to a frame of this \
                         recording, or assume_target_frame = true if the clouds are already in it",
                        pc.topic, pc.index
                    ),
                ));
            }
        };
        if d.xyz.is_empty() {
            warn(format!(
                "topic {:?}, message {}: the cloud has no valid points",
                pc.topic, pc.index
            ));
        }
        let m = t.to_homogeneous();
        let rows: Vec<Vec<f64>> = (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect())
            .collect();
        frames_meta.push(serde_json::json!({
            "topic": pc.topic, "message_index": pc.index, "frame_id": frame, "stamp_ns": stamp,
            "points": d.total, "valid_points": d.xyz.len(), "height": msg.height,
            "target_from_cloud": rows,
        }));
        has_rgb &= d.rgb.is_some();
        has_int &= d.intensity.is_some();
        has_normals &= d.normals.is_some();
        parts.push((frames_meta.len() - 1, t, d));
    }
    for (name, count) in [
        (
            "rgb/rgba",
            parts.iter().filter(|p| p.2.rgb.is_some()).count(),
        ),
        (
            "intensity",
            parts.iter().filter(|p| p.2.intensity.is_some()).count(),
        ),
        (
            "normals",
            parts.iter().filter(|p| p.2.normals.is_some()).count(),
        ),
    ] {
        if count > 0 && count < parts.len() {
            warn(format!(
                "only {count} of {} clouds carry {name}; the scene cloud omits it (columns must cover every point)",
                parts.len()
            ));
        }
    }
    for (k, n) in &unconnected {
        warn(format!(
            "{n} clouds in frame {k:?} have no TF path to {:?}; taken as already in it",
            p.target_frame
        ));
    }
    let total: usize = parts.iter().map(|(_, _, d)| d.xyz.len()).sum();
    cloud.x.reserve(total);
    cloud.y.reserve(total);
    cloud.z.reserve(total);
    cloud.frame.reserve(total);
    if has_rgb && !parts.is_empty() {
        cloud.rgb = Some(Vec::with_capacity(total));
    }
    if has_int && !parts.is_empty() {
        cloud.intensity = Some(Vec::with_capacity(total));
    }
    if has_normals && !parts.is_empty() {
        cloud.normals = Some(Vec::with_capacity(total));
    }
    for (fi, t, d) in &parts {
        let rot = t.rotation.to_rotation_matrix();
        let tr = t.translation.vector;
        for p in &d.xyz {
            let q = rot * Vector3::new(p[0], p[1], p[2]) + tr;
            cloud.x.push(q.x);
            cloud.y.push(q.y);
            cloud.z.push(q.z);
        }
        cloud
            .frame
            .extend(std::iter::repeat_n(*fi as u32, d.xyz.len()));
        if let (Some(v), Some(src)) = (cloud.rgb.as_mut(), &d.rgb) {
            v.extend_from_slice(src);
        }
        if let (Some(v), Some(src)) = (cloud.intensity.as_mut(), &d.intensity) {
            v.extend_from_slice(src);
        }
        if let (Some(v), Some(src)) = (cloud.normals.as_mut(), &d.normals) {
            v.extend(src.iter().map(|n| {
                let r = rot * Vector3::new(n[0], n[1], n[2]);
                [r.x as f32, r.y as f32, r.z as f32]
            }));
        }
    }
    let registered = cloud.len();
    let mut cropped = 0;
    if let Some(c) = &p.crop {
        let keep: Vec<bool> = (0..cloud.len())
            .map(|i| {
                let v = [cloud.x[i], cloud.y[i], cloud.z[i]];
                (0..3).all(|a| v[a] >= c.min_m[a] && v[a] <= c.max_m[a])
            })
            .collect();
        cropped = keep.iter().filter(|k| !**k).count();
        cloud.retain_mask(&keep);
    }
    let mut outliers = 0;
    if let Some(o) = &p.outliers {
        let keep = radius_filter(&cloud, o.radius_m, o.min_neighbours);
        outliers = keep.iter().filter(|k| !**k).count();
        cloud.retain_mask(&keep);
    }
    if cloud.is_empty() {
        return Err(invalid(
            path,
            format!(
                "the scan is empty: {registered} points registered, {cropped} cropped away, {outliers} \
                 removed as outliers; check the crop box and topics"
            ),
        ));
    }
    let source = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let summary = serde_json::json!({
        "source": source,
        "target_frame": p.target_frame,
        "frames": frames_meta,
        "registered_points": registered,
        "cropped_points": cropped,
        "outlier_points": outliers,
        "points": cloud.len(),
        "bad_messages": bad,
        "file_bytes": stats.file_bytes,
        "messages": stats.messages,
    });
    cloud.metadata.insert("cloud".into(), summary.to_string());
    cloud.metadata.insert("source".into(), source);
    cloud
        .metadata
        .insert("frame".into(), p.target_frame.clone());
    let mut report = BTreeMap::new();
    report.insert("points".to_owned(), serde_json::json!(cloud.len()));
    report.insert("frames".to_owned(), serde_json::json!(parts.len()));
    report.insert("cropped_points".to_owned(), serde_json::json!(cropped));
    report.insert("outlier_points".to_owned(), serde_json::json!(outliers));
    report.insert("bad_messages".to_owned(), serde_json::json!(bad));
    Ok((cloud, report))
}

/// Keep points with at least `min_n` other points within `r` (a hash grid of cell `r`).
fn radius_filter(c: &SceneCloud, r: f64, min_n: u32) -> Vec<bool> {
    let key = |i: usize| -> (i64, i64, i64) {
        (
            (c.x[i] / r).floor() as i64,
            (c.y[i] / r).floor() as i64,
            (c.z[i] / r).floor() as i64,
        )
    };
    let mut grid: BTreeMap<(i64, i64, i64), Vec<u32>> = BTreeMap::new();
    for i in 0..c.len() {
        grid.entry(key(i)).or_default().push(i as u32);
    }
    let r2 = r * r;
    (0..c.len())
        .into_par_iter()
        .map(|i| {
            let (kx, ky, kz) = key(i);
            let p = Point3::new(c.x[i], c.y[i], c.z[i]);
            let mut n = 0u32;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(v) = grid.get(&(kx + dx, ky + dy, kz + dz)) {
                            for &j in v {
                                let j = j as usize;
                                if j != i {
                                    let q = Point3::new(c.x[j], c.y[j], c.z[j]);
                                    if (p - q).norm_squared() <= r2 {
                                        n += 1;
                                        if n >= min_n {
                                            return true;
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
            n >= min_n
        })
        .collect()
}

/// The path of the scene cloud inside an `ingest_mcap` artefact's `cloud` slot.
pub fn cloud_file(slot_dir: &Path) -> PathBuf {
    slot_dir.join("cloud.parquet")
}

#[cfg(test)]
mod tests {
    use std::borrow::Cow;

    use super::*;
    use crate::ros::msgs::{Header, PointField, Time};

    /// An organised 2×3 big-endian cloud with float64 xyz, a uint16 `intensity`, padding, a
    /// NaN and a (0,0,0) no-return, and a row_step with slack at the end of each row.
    fn be_cloud() -> Vec<u8> {
        let step = 32usize;
        let row_step = 3 * step + 8;
        let mut data = vec![0xABu8; 2 * row_step];
        let pts: [[f64; 3]; 6] = [
            [1.0, 2.0, 3.0],
            [f64::NAN, 0.0, 1.0],
            [0.0, 0.0, 0.0],
            [-1.5, 0.25, 4.0],
            [7.0, 8.0, 9.0],
            [0.5, -0.5, 0.125],
        ];
        for (k, p) in pts.iter().enumerate() {
            let base = (k / 3) * row_step + (k % 3) * step;
            for (a, v) in p.iter().enumerate() {
                data[base + 8 * a..base + 8 * a + 8].copy_from_slice(&v.to_be_bytes());
            }
            data[base + 24..base + 26].copy_from_slice(&(100 + k as u16).to_be_bytes());
        }
        let f = |n: &str, o: u32, dt: u8| PointField {
            name: n.into(),
            offset: o,
            datatype: dt,
            count: 1,
        };
        PointCloud2 {
            header: Header {
                stamp: Time::from_nanos(5),
                frame_id: "lidar".into(),
            },
            height: 2,
            width: 3,
            fields: vec![
                f("x", 0, datatype::FLOAT64),
                f("y", 8, datatype::FLOAT64),
                f("z", 16, datatype::FLOAT64),
                f("intensity", 24, datatype::UINT16),
            ],
            is_bigendian: true,
            point_step: step as u32,
            row_step: row_step as u32,
            data: Cow::Owned(data),
            is_dense: true,
        }
        .encode()
    }

    #[test]
    fn float64_big_endian_organised_with_padding() {
        let payload = be_cloud();
        let pc = PointCloud2::decode(&payload).unwrap();
        let d = decode_points(&pc).unwrap();
        assert_eq!(d.total, 6);
        assert_eq!(
            d.xyz,
            vec![
                [1.0, 2.0, 3.0],
                [-1.5, 0.25, 4.0],
                [7.0, 8.0, 9.0],
                [0.5, -0.5, 0.125]
            ]
        );
        assert_eq!(d.intensity.unwrap(), vec![100.0, 103.0, 104.0, 105.0]);
        assert_eq!(count_valid_points(&payload).unwrap(), 4);
    }

    #[test]
    fn malformed_layouts_are_errors_not_panics() {
        let payload = be_cloud();
        let mut pc = PointCloud2::decode(&payload).unwrap();
        pc.fields[0].offset = 30; // overruns point_step
        assert!(
            decode_points(&pc)
                .unwrap_err()
                .contains("overruns point_step")
        );
        let mut pc = PointCloud2::decode(&payload).unwrap();
        pc.fields[0].datatype = 9;
        assert!(
            decode_points(&pc)
                .unwrap_err()
                .contains("unknown datatype 9")
        );
        let mut pc = PointCloud2::decode(&payload).unwrap();
        pc.height = 3;
        assert!(decode_points(&pc).unwrap_err().contains("need"));
        let mut pc = PointCloud2::decode(&payload).unwrap();
        pc.fields.remove(2);
        assert!(decode_points(&pc).unwrap_err().contains("no \"z\" field"));
        let mut pc = PointCloud2::decode(&payload).unwrap();
        pc.fields[3].name = "x".into();
        pc.fields.remove(0);
        assert!(
            decode_points(&pc)
                .unwrap_err()
                .contains("must be float32 (7) or float64 (8)")
        );
    }

    #[test]
    fn radius_outliers_and_crop() {
        let mut c = SceneCloud::default();
        for i in 0..100 {
            c.x.push(f64::from(i % 10) * 0.01);
            c.y.push(f64::from(i / 10) * 0.01);
            c.z.push(0.0);
            c.frame.push(0);
        }
        c.x.push(5.0);
        c.y.push(5.0);
        c.z.push(5.0);
        c.frame.push(0);
        let keep = radius_filter(&c, 0.05, 3);
        assert_eq!(keep.iter().filter(|k| **k).count(), 100);
        assert!(!keep[100]);
    }
}
