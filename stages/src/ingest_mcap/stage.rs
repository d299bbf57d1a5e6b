//! The `ingest_mcap` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pipeline::progress::Progress;
use pipeline::stage::{ParamBound, bounded, closed, positive};
use pipeline::{Bound, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::formats::cloud::{CloudFrame, CloudWriter, Columns, SceneCloud, write_parquet};
use crate::core::mcapio::{ReadError, ReadStats, for_each_message_in};
use crate::core::ros::msgs::{POINTCLOUD2, PointCloud2, TFMESSAGE, TfMessage, datatype};
use crate::core::ros::tf::{TfBuffer, TfError, secs};

pub use crate::core::geom::CropBox;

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
#[serde(default, deny_unknown_fields)]
pub struct IngestMcapParams {
    /// PointCloud2 topics to read (empty: all).
    pub topics: Vec<String>,
    /// Frame of the output cloud.
    pub target_frame: String,
    /// What to do with a cloud that cannot be registered.
    pub on_missing_tf: OnMissingTf,
    /// The older spelling of `on_missing_tf = "identity"`.
    pub assume_target_frame: bool,
    /// TF stamp tolerance, seconds.
    pub tf_tolerance_secs: f64,
    /// Crop box (serialised as `null` when unset, so `affmap config show` lists it).
    pub crop: Option<CropBox>,
    /// Outlier removal (as `crop`).
    pub outliers: Option<OutlierParams>,
    /// Undecodable clouds tolerated.
    pub max_bad_messages: u64,
}

/// What ingest does with a cloud it cannot register into the target frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnMissingTf {
    /// The scene fails, naming the cloud and what would help.
    #[default]
    Fail,
    /// The cloud is left out, counted and named in the metadata and the run summary.
    Skip,
    /// A cloud whose frame has no TF path to the target is taken as already in it.
    Identity,
}

impl OnMissingTf {
    fn name(self) -> &'static str {
        match self {
            Self::Fail => "fail",
            Self::Skip => "skip",
            Self::Identity => "identity",
        }
    }
}

impl IngestMcapParams {
    /// The registration policy in force (`assume_target_frame = true` is `identity`).
    pub fn policy(&self) -> OnMissingTf {
        if self.assume_target_frame {
            OnMissingTf::Identity
        } else {
            self.on_missing_tf
        }
    }
}

impl Default for IngestMcapParams {
    fn default() -> Self {
        Self {
            topics: vec![],
            target_frame: "map".into(),
            on_missing_tf: OnMissingTf::Fail,
            assume_target_frame: false,
            tf_tolerance_secs: 0.05,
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
    // The rest (topics, frames, crop, tolerances) belongs to one recording.
    const MODEL_SETTINGS: &'static [&'static str] = &["outliers"];
    // 2: the cloud's metadata in the Arrow schema too; per-topic message numbers and
    // `topic_message` in the frames' metadata; skipped frames and cut-off recordings.
    const VERSION: u32 = 2;
    const MODE: Mode = Mode::PerScene;
    type Params = IngestMcapParams;
    const BOUNDS: &'static [ParamBound] = &[
        bounded(
            "tf_tolerance_secs",
            Bound::Closed(0.0),
            Bound::Closed(3600.0),
        )
        .note(" s"),
        closed("crop.min_m[]", -100_000.0, 100_000.0).note(" m"),
        closed("crop.max_m[]", -100_000.0, 100_000.0).note(" m"),
        positive("outliers.radius_m", 10.0).note(" m"),
        closed("outliers.min_neighbours", 0.0, 10_000.0),
        bounded("max_bad_messages", Bound::Closed(0.0), Bound::Unbounded),
    ];

    fn from_params(p: IngestMcapParams) -> Result<Self, ParamError> {
        if p.assume_target_frame && p.on_missing_tf == OnMissingTf::Skip {
            return Err(ParamError::invalid(
                "assume_target_frame",
                p.assume_target_frame,
                &format!(
                    "is the older spelling of on_missing_tf = \"identity\", which contradicts on_missing_tf = \"{}\"; set on_missing_tf only",
                    p.on_missing_tf.name()
                ),
            ));
        }
        if p.target_frame.trim().is_empty() {
            return Err(ParamError::invalid(
                "target_frame",
                &p.target_frame,
                "must not be empty",
            ));
        }
        ParamError::check_non_negative("tf_tolerance_secs", p.tf_tolerance_secs, "")?;
        if let Some(c) = &p.crop {
            c.check("crop")?;
        }
        if let Some(o) = &p.outliers {
            ParamError::check_positive("outliers.radius_m", o.radius_m, "")?;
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
        let out = ctx.output_dir("cloud")?.join("cloud.parquet");
        let report = ingest_to_parquet(&path, &self.params, &out, |w| warnings.push(w), &progress)?;
        for w in warnings {
            ctx.warn(w);
        }
        let n = report
            .get("points")
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(0);
        let mut s = RunSummary::default().with_rows("cloud/cloud.parquet", n);
        for (k, v) in report {
            s = s.with_metric(&k, v);
        }
        Ok(s)
    }
}

/// Why the callback of a pass over the file stopped it.
#[derive(Debug, thiserror::Error)]
enum Refused {
    /// A message affmap cannot take, said in words.
    #[error("{0}")]
    Msg(String),
    /// Writing the cloud failed.
    #[error(transparent)]
    Stage(#[from] StageError),
}

fn invalid(path: &Path, msg: impl Into<String>) -> StageError {
    StageError::invalid_input(path, msg)
}

/// Where a message is: its topic, its index among that topic's messages, and the file's.
fn at(topic: &str, n: u64, index: u64) -> String {
    format!("topic {topic:?}, message {n} (message {index} of the file)")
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

/// Decode a PointCloud2's points, its layout checked first.
fn decode_points(pc: &PointCloud2<'_>) -> Result<Decoded, String> {
    Ok(Layout::of(pc)?.decode(pc))
}

/// A PointCloud2's layout, checked: everything that can be wrong with a cloud is wrong here,
/// so a first pass over a file finds every undecodable cloud without decoding any points.
struct Layout {
    step: usize,
    w: usize,
    h: usize,
    row_step: usize,
    total: usize,
    xyz: Option<[FieldReader; 3]>,
    colour: Option<FieldReader>,
    intensity: Option<FieldReader>,
    normals: Option<[FieldReader; 3]>,
}

impl Layout {
    /// Check `pc`'s layout. Errors are messages (the caller adds file/topic/index).
    fn of(pc: &PointCloud2<'_>) -> Result<Self, String> {
        let step = pc.point_step as usize;
        let (w, h) = (pc.width as usize, pc.height as usize);
        let total = w.checked_mul(h).ok_or("width × height overflows")?;
        let mut l = Layout {
            step,
            w,
            h,
            row_step: 0,
            total,
            xyz: None,
            colour: None,
            intensity: None,
            normals: None,
        };
        if total == 0 {
            return Ok(l);
        }
        if step == 0 {
            return Err("point_step is 0".into());
        }
        l.row_step = if h == 1 && pc.row_step == 0 {
            w * step
        } else {
            pc.row_step as usize
        };
        let row_step = l.row_step;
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
            let f = field(n)?.ok_or_else(|| {
                format!("cloud has no {n:?} field (fields: {})", names.join(", "))
            })?;
            if f.dt != datatype::FLOAT32 && f.dt != datatype::FLOAT64 {
                return Err(format!(
                    "field {n:?} has datatype {}; x, y, z must be float32 (7) or float64 (8)",
                    f.dt
                ));
            }
            Ok(f)
        };
        l.xyz = Some([xyz_field("x")?, xyz_field("y")?, xyz_field("z")?]);
        l.colour = match (field("rgb")?, field("rgba")?) {
            (Some(f), _) | (None, Some(f)) if datatype::size(f.dt) == Some(4) => Some(f),
            (Some(_), _) | (None, Some(_)) => {
                return Err("rgb/rgba field must be 4 bytes (float32 or uint32)".into());
            }
            (None, None) => None,
        };
        l.intensity = field("intensity")?;
        l.normals = match (field("normal_x")?, field("normal_y")?, field("normal_z")?) {
            (Some(a), Some(b), Some(c)) => Some([a, b, c]),
            _ => None,
        };
        Ok(l)
    }
    /// The attribute columns this cloud carries.
    fn columns(&self) -> Columns {
        Columns {
            rgb: self.colour.is_some(),
            intensity: self.intensity.is_some(),
            normals: self.normals.is_some(),
        }
    }
    /// The cloud's valid points (NaN and (0,0,0) no-returns dropped) and their attributes.
    fn decode(&self, pc: &PointCloud2<'_>) -> Decoded {
        let Some([fx, fy, fz]) = self.xyz else {
            return Decoded::default();
        };
        let (step, w, row_step) = (self.step, self.w, self.row_step);
        let mut d = Decoded {
            rgb: self.colour.map(|_| Vec::new()),
            intensity: self.intensity.map(|_| Vec::new()),
            normals: self.normals.map(|_| Vec::new()),
            total: self.total as u64,
            ..Decoded::default()
        };
        d.xyz.reserve(self.total);
        for r in 0..self.h {
            let row = &pc.data[r * row_step..r * row_step + w * step];
            for p in row.chunks_exact(step) {
                let (x, y, z) = (fx.get(p), fy.get(p), fz.get(p));
                if !(x.is_finite() && y.is_finite() && z.is_finite())
                    || (x == 0.0 && y == 0.0 && z == 0.0)
                {
                    continue;
                }
                d.xyz.push([x, y, z]);
                if let (Some(f), Some(v)) = (self.colour, d.rgb.as_mut()) {
                    let bits = f.bits32(p);
                    v.push([(bits >> 16) as u8, (bits >> 8) as u8, bits as u8]);
                }
                if let (Some(f), Some(v)) = (self.intensity, d.intensity.as_mut()) {
                    v.push(f.get(p) as f32);
                }
                if let (Some([a, b, c]), Some(v)) = (self.normals, d.normals.as_mut()) {
                    v.push([a.get(p), b.get(p), c.get(p)]);
                }
            }
        }
        d
    }
}

/// A PointCloud2 message as the first pass saw it.
struct Scanned {
    topic: String,
    /// Its index among its topic's messages.
    n: u64,
    /// Its index in the file.
    index: u64,
    /// Its header and layout, or why it cannot be decoded.
    head: Result<Head, String>,
}

/// What the first pass keeps of a decodable cloud.
struct Head {
    frame: String,
    stamp: i64,
    columns: Columns,
}

impl Scanned {
    fn at(&self) -> String {
        at(&self.topic, self.n, self.index)
    }
}

/// Where the registered points go, a cloud at a time.
trait Sink {
    /// Called once, before any points, with the columns every point will carry.
    fn begin(&mut self, columns: Columns) -> Result<(), StageError>;
    /// The next registered (and cropped) points.
    fn write(&mut self, part: SceneCloud) -> Result<(), StageError>;
}

impl Sink for SceneCloud {
    fn begin(&mut self, c: Columns) -> Result<(), StageError> {
        self.rgb = c.rgb.then(Vec::new);
        self.intensity = c.intensity.then(Vec::new);
        self.normals = c.normals.then(Vec::new);
        Ok(())
    }
    fn write(&mut self, part: SceneCloud) -> Result<(), StageError> {
        self.x.extend(part.x);
        self.y.extend(part.y);
        self.z.extend(part.z);
        self.frame.extend(part.frame);
        if let (Some(v), Some(s)) = (self.rgb.as_mut(), part.rgb) {
            v.extend(s);
        }
        if let (Some(v), Some(s)) = (self.intensity.as_mut(), part.intensity) {
            v.extend(s);
        }
        if let (Some(v), Some(s)) = (self.normals.as_mut(), part.normals) {
            v.extend(s);
        }
        Ok(())
    }
}

/// Streams the points into the scene cloud's Parquet file.
struct FileSink<'p> {
    path: &'p Path,
    w: Option<CloudWriter>,
}

impl Sink for FileSink<'_> {
    fn begin(&mut self, c: Columns) -> Result<(), StageError> {
        self.w = Some(CloudWriter::create(self.path, c)?);
        Ok(())
    }
    fn write(&mut self, part: SceneCloud) -> Result<(), StageError> {
        match &mut self.w {
            Some(w) => w.write(&part),
            None => Err(invalid(self.path, "points before the columns were known")),
        }
    }
}

/// What streaming a recording into a sink found.
struct Streamed {
    frames_meta: Vec<CloudFrame>,
    skipped: Vec<serde_json::Value>,
    bad: u64,
    registered: usize,
    cropped: usize,
    stats: ReadStats,
}

impl Streamed {
    /// The `affmap.*` metadata of the finished cloud and the run-summary metrics.
    fn finish(
        &self,
        path: &Path,
        p: &IngestMcapParams,
        outliers: usize,
        points: usize,
    ) -> (
        BTreeMap<String, String>,
        BTreeMap<String, serde_json::Value>,
    ) {
        let source = path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut summary = serde_json::json!({
            "source": source,
            "target_frame": p.target_frame,
            "frames": self.frames_meta,
            "registered_points": self.registered,
            "cropped_points": self.cropped,
            "outlier_points": outliers,
            "points": points,
            "bad_messages": self.bad,
            "file_bytes": self.stats.file_bytes,
            "messages": self.stats.messages,
        });
        if p.policy() == OnMissingTf::Skip {
            summary["skipped_frames"] = serde_json::json!(self.skipped);
        }
        if let Some(c) = &self.stats.cut_off {
            summary["cut_off"] = serde_json::json!(c);
        }
        let mut meta = BTreeMap::new();
        meta.insert("cloud".to_owned(), summary.to_string());
        meta.insert("source".to_owned(), source);
        meta.insert("frame".to_owned(), p.target_frame.clone());
        let mut report = BTreeMap::new();
        report.insert("points".to_owned(), serde_json::json!(points));
        report.insert(
            "frames".to_owned(),
            serde_json::json!(self.frames_meta.len()),
        );
        report.insert("cropped_points".to_owned(), serde_json::json!(self.cropped));
        report.insert("outlier_points".to_owned(), serde_json::json!(outliers));
        report.insert("bad_messages".to_owned(), serde_json::json!(self.bad));
        report.insert(
            "skipped_frames".to_owned(),
            serde_json::json!(self.skipped.len()),
        );
        (meta, report)
    }
}

/// Which cloud could not be registered and why.
fn tf_failure(sc: &Scanned, h: &Head, e: &TfError) -> String {
    format!(
        "{} (frame {:?}, stamp {}): {e}",
        sc.at(),
        h.frame,
        secs(h.stamp)
    )
}

/// What would register a cloud that failed with `e`.
fn tf_help(e: &TfError, p: &IngestMcapParams) -> String {
    match e {
        TfError::OutOfRange { .. } => {
            let gap = e.gap_ns().unwrap_or(0);
            // The smallest tolerance in whole ms that covers the gap.
            let need = (gap as f64 / 1e6).ceil() / 1e3;
            format!(
                "the nearest TF sample is {} away: raise tf_tolerance_secs (now {}) to at least \
                 {need} to use it, or set on_missing_tf = \"skip\" to leave such clouds out",
                secs(gap),
                p.tf_tolerance_secs
            )
        }
        _ => "set target_frame to a frame of this recording, on_missing_tf = \"skip\" to leave \
              out the clouds that cannot be registered, or on_missing_tf = \"identity\" if they \
              are already in the target frame"
            .to_owned(),
    }
}

fn read_failure(path: &Path, e: ReadError<Refused>) -> StageError {
    match e {
        ReadError::Io(io) => StageError::io("read", path, io),
        ReadError::Mcap { .. } => invalid(
            path,
            format!("{e}; the file is corrupt (re-copy or re-record it)"),
        ),
        ReadError::Callback(Refused::Msg(m)) => invalid(path, m),
        ReadError::Callback(Refused::Stage(e)) => e,
    }
}

/// Clouds decoded at once in the second pass: this many, or fewer once their payloads reach
/// [`BATCH_BYTES`] — what bounds the memory whatever the recording's length.
fn batch_clouds() -> usize {
    rayon::current_num_threads().max(1)
}

/// Payload bytes of one second-pass batch (at least one cloud).
const BATCH_BYTES: usize = 64 << 20;

/// Read the recording twice — first its TF, the clouds' headers and layouts (no points), then
/// each registered cloud's points, a few clouds at a time — and send the registered, cropped
/// points to `sink` in file order. Memory holds the TF tree, one small record per cloud and
/// one batch of clouds, never the file's clouds all at once.
fn stream<R: std::io::Read>(
    path: &Path,
    open: &dyn Fn() -> std::io::Result<R>,
    p: &IngestMcapParams,
    warn: &mut dyn FnMut(String),
    progress: &Progress,
    sink: &mut dyn Sink,
) -> Result<Streamed, StageError> {
    let open_failure = |e| StageError::io("open", path, e);
    progress.set_message("reading TF and headers");
    let mut first =
        first_pass(open().map_err(open_failure)?, p).map_err(|e| read_failure(path, e))?;
    check_topics(path, p, &first)?;
    if let Some(c) = &first.stats.cut_off {
        warn(format!(
            "{}: {c} (a recording cut off: re-copy it if the copy is what was cut short)",
            path.display()
        ));
    }
    let reg = register_all(path, p, &mut first, warn)?;
    let columns = common_columns(&reg.plan, &first.scanned, warn);
    sink.begin(columns)?;
    second_pass(path, open, p, warn, progress, sink, first, reg, columns)
}

/// What the first read of a recording finds: its TF, one record per cloud of the wanted
/// topics (header and layout, no points), and per topic its schema, encoding and message
/// count.
struct FirstPass {
    tf: TfBuffer,
    scanned: Vec<Scanned>,
    topics: BTreeMap<String, (String, String, u64)>,
    stats: ReadStats,
}

/// A schema name as the readers compare it: ROS 1 names drop ROS 2's "/msg/" part, so both
/// spellings of a type are recognised (and a ROS 1 recording gets the precise encoding error).
fn schema_key(name: &str) -> String {
    name.replace("/msg/", "/")
}

/// The first read: TF and the clouds' headers.
fn first_pass<R: std::io::Read>(
    file: R,
    p: &IngestMcapParams,
) -> Result<FirstPass, ReadError<Refused>> {
    let mut tf = TfBuffer::new();
    let mut scanned: Vec<Scanned> = Vec::new();
    let mut topics_seen: BTreeMap<String, (String, String, u64)> = BTreeMap::new();
    let wanted = |topic: &str| p.topics.is_empty() || p.topics.iter().any(|t| t == topic);
    let cdr_only = |topic: &str, n: u64, index: u64, enc: &str| -> Result<(), Refused> {
        if enc == "cdr" {
            Ok(())
        } else {
            Err(Refused::Msg(format!(
                "{}: message encoding {enc:?} is not supported; affmap reads ROS 2 CDR (convert \
                 the recording to ROS 2, e.g. with rosbags-convert)",
                at(topic, n, index)
            )))
        }
    };
    let tf_schema = schema_key(TFMESSAGE);
    let cloud_schema = schema_key(POINTCLOUD2);
    let stats = for_each_message_in(file, |m| {
        let ch = m.channel;
        let e = topics_seen
            .entry(ch.topic.clone())
            .or_insert_with(|| (ch.schema_name.clone(), ch.message_encoding.clone(), 0));
        let n = e.2;
        e.2 += 1;
        let schema = schema_key(&ch.schema_name);
        if schema == tf_schema {
            cdr_only(&ch.topic, n, m.index, &ch.message_encoding)?;
            let msg = TfMessage::decode(m.data).map_err(|e| {
                Refused::Msg(format!(
                    "{}: cannot decode TFMessage: {e}",
                    at(&ch.topic, n, m.index)
                ))
            })?;
            let is_static = ch.topic.ends_with("tf_static");
            for t in &msg.transforms {
                tf.insert(t, is_static)
                    .map_err(|e| Refused::Msg(format!("{}: {e}", at(&ch.topic, n, m.index))))?;
            }
        } else if schema == cloud_schema && wanted(&ch.topic) {
            cdr_only(&ch.topic, n, m.index, &ch.message_encoding)?;
            let head = PointCloud2::decode(m.data)
                .map_err(|e| e.to_string())
                .and_then(|pc| {
                    let l = Layout::of(&pc)?;
                    Ok(Head {
                        frame: pc.header.frame_id.trim_start_matches('/').to_owned(),
                        stamp: pc.header.stamp.as_nanos(),

                        columns: l.columns(),
                    })
                });
            scanned.push(Scanned {
                topic: ch.topic.clone(),
                n,
                index: m.index,
                head,
            });
        }
        Ok(())
    })?;
    Ok(FirstPass {
        tf,
        scanned,
        topics: topics_seen,
        stats,
    })
}

/// Every topic the params name is in the file and carries clouds, and there are clouds to
/// ingest.
fn check_topics(path: &Path, p: &IngestMcapParams, first: &FirstPass) -> Result<(), StageError> {
    let (topics_seen, scanned) = (&first.topics, &first.scanned);
    let cloud_schema = schema_key(POINTCLOUD2);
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
            Some((schema, _, _)) if schema_key(schema) != cloud_schema => {
                return Err(invalid(
                    path,
                    format!("topic {t:?} carries {schema:?}, not {POINTCLOUD2}"),
                ));
            }
            _ => {}
        }
    }
    if scanned.is_empty() {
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
    Ok(())
}

/// The registration of every cloud (file order) into the target frame, as the policy says for
/// those that cannot be; the clouds left out and those that could not be decoded, warned of.
struct Registered {
    /// (index into the scanned clouds, target_from_cloud) of the clouds to ingest.
    plan: Vec<(usize, Isometry3<f64>)>,
    /// The clouds left out (`on_missing_tf = "skip"`), as the metadata records them.
    skipped: Vec<serde_json::Value>,
    /// Clouds that could not be decoded.
    bad: u64,
}

/// Registers every cloud the first pass found.
fn register_all(
    path: &Path,
    p: &IngestMcapParams,
    first: &mut FirstPass,
    warn: &mut dyn FnMut(String),
) -> Result<Registered, StageError> {
    let (tf, scanned) = (&mut first.tf, &first.scanned);
    // Register every cloud (file order), as the policy says for those that cannot be.
    let policy = p.policy();
    let tol = (p.tf_tolerance_secs * 1e9) as i64;
    let mut plan: Vec<(usize, Isometry3<f64>)> = Vec::new();
    let mut skipped = Vec::new();
    let mut bad = 0u64;
    let mut unconnected: BTreeMap<String, u64> = BTreeMap::new();
    for (k, sc) in scanned.iter().enumerate() {
        let h = match &sc.head {
            Ok(h) => h,
            Err(e) => {
                bad += 1;
                let m = format!("{}: cannot decode PointCloud2: {e}", sc.at());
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
        let t = match tf.lookup(&p.target_frame, &h.frame, h.stamp, tol) {
            Ok(t) => t,
            Err(TfError::NoPath { .. }) if policy == OnMissingTf::Identity => {
                *unconnected.entry(h.frame.clone()).or_default() += 1;
                Isometry3::identity()
            }
            Err(e) if policy == OnMissingTf::Skip => {
                skipped.push(serde_json::json!({
                    "topic": sc.topic, "topic_message": sc.n, "message_index": sc.index,
                    "frame_id": h.frame, "stamp_ns": h.stamp, "reason": e.to_string(),
                }));
                if skipped.len() == 1 {
                    warn(format!(
                        "{}; left out (on_missing_tf = \"skip\")",
                        tf_failure(sc, h, &e)
                    ));
                }
                continue;
            }
            Err(e) => {
                return Err(invalid(
                    path,
                    format!("{}; {}", tf_failure(sc, h, &e), tf_help(&e, p)),
                ));
            }
        };
        plan.push((k, t));
    }
    if skipped.len() > 1 {
        warn(format!(
            "{} of {} clouds could not be registered into {:?} and were left out (on_missing_tf = \
             \"skip\"; each is named in the cloud's metadata, `skipped_frames`)",
            skipped.len(),
            scanned.len(),
            p.target_frame
        ));
    }
    for (k, n) in &unconnected {
        warn(format!(
            "{n} clouds in frame {k:?} have no TF path to {:?}; taken as already in it",
            p.target_frame
        ));
    }
    if plan.is_empty() {
        return Err(invalid(
            path,
            format!(
                "none of the {} clouds can be used: {} could not be registered into {:?} \
                 (on_missing_tf = \"skip\"), {bad} could not be decoded",
                scanned.len(),
                skipped.len(),
                p.target_frame
            ),
        ));
    }
    Ok(Registered { plan, skipped, bad })
}

/// The columns every planned cloud carries (a column some clouds lack is left out, warned of).
fn common_columns(
    plan: &[(usize, Isometry3<f64>)],
    scanned: &[Scanned],
    warn: &mut dyn FnMut(String),
) -> Columns {
    let heads: Vec<&Head> = plan
        .iter()
        .filter_map(|(k, _)| scanned[*k].head.as_ref().ok())
        .collect();
    let count = |f: fn(&Columns) -> bool| heads.iter().filter(|h| f(&h.columns)).count();
    let columns = Columns {
        rgb: count(|c| c.rgb) == heads.len(),
        intensity: count(|c| c.intensity) == heads.len(),
        normals: count(|c| c.normals) == heads.len(),
    };
    for (name, n) in [
        ("rgb/rgba", count(|c| c.rgb)),
        ("intensity", count(|c| c.intensity)),
        ("normals", count(|c| c.normals)),
    ] {
        if n > 0 && n < heads.len() {
            warn(format!(
                "only {n} of {} clouds carry {name}; the scene cloud omits it (columns must cover every point)",
                heads.len()
            ));
        }
    }
    columns
}

/// The second read: decode, register and crop the planned clouds a batch at a time, in file
/// order, into `sink`.
#[allow(clippy::too_many_arguments)]
fn second_pass<R: std::io::Read>(
    path: &Path,
    open: &dyn Fn() -> std::io::Result<R>,
    p: &IngestMcapParams,
    warn: &mut dyn FnMut(String),
    progress: &Progress,
    sink: &mut dyn Sink,
    first: FirstPass,
    reg: Registered,
    columns: Columns,
) -> Result<Streamed, StageError> {
    let open_failure = |e| StageError::io("open", path, e);
    let FirstPass { scanned, stats, .. } = first;
    let Registered { plan, skipped, bad } = reg;
    progress.set_length(plan.len() as u64, "clouds");
    progress.set_message("registering");
    let mut out = Streamed {
        frames_meta: Vec::with_capacity(plan.len()),
        skipped,
        bad,
        registered: 0,
        cropped: 0,
        stats,
    };
    let mut next = 0usize;
    let mut batch: Vec<(usize, Vec<u8>)> = Vec::new();
    let mut batch_bytes = 0usize;
    let mut flush = |batch: &mut Vec<(usize, Vec<u8>)>,
                     out: &mut Streamed,
                     warn: &mut dyn FnMut(String)|
     -> Result<(), StageError> {
        let decoded: Vec<Result<(PointCloud2<'_>, Decoded), String>> = batch
            .par_iter()
            .map(|(_, payload)| {
                let r = PointCloud2::decode(payload)
                    .map_err(|e| e.to_string())
                    .and_then(|pc| decode_points(&pc).map(|d| (pc, d)));
                progress.inc(1);
                r
            })
            .collect();
        for ((j, _), r) in batch.iter().zip(decoded) {
            let (k, t) = &plan[*j];
            let sc = &scanned[*k];
            let (msg, d) = r.map_err(|e| {
                invalid(
                    path,
                    format!(
                        "{}: the message changed between the two reads of the file ({e})",
                        sc.at()
                    ),
                )
            })?;
            if d.xyz.is_empty() {
                warn(format!("{}: the cloud has no valid points", sc.at()));
            }
            let fi = out.frames_meta.len();
            let m = t.to_homogeneous();
            let mut target_from_cloud = [[0.0; 4]; 4];
            for (r, row) in target_from_cloud.iter_mut().enumerate() {
                for (c, x) in row.iter_mut().enumerate() {
                    *x = m[(r, c)];
                }
            }
            out.frames_meta.push(CloudFrame {
                frame_id: msg.header.frame_id.trim_start_matches('/').to_owned(),
                height: msg.height,
                message_index: sc.index,
                points: d.total,
                stamp_ns: msg.header.stamp.as_nanos(),
                target_from_cloud,
                topic: sc.topic.clone(),
                topic_message: sc.n,
                valid_points: d.xyz.len(),
            });
            out.registered += d.xyz.len();
            let part = register(&d, t, fi as u32, columns, p.crop.as_ref());
            out.cropped += d.xyz.len() - part.len();
            sink.write(part)?;
        }
        batch.clear();
        Ok(())
    };
    let stats2 = for_each_message_in(open().map_err(open_failure)?, |m| {
        let Some(&(k, _)) = plan.get(next) else {
            return Ok(());
        };
        if m.index != scanned[k].index {
            return Ok(());
        }
        batch_bytes += m.data.len();
        batch.push((next, m.data.to_vec()));
        next += 1;
        if batch.len() >= batch_clouds() || batch_bytes >= BATCH_BYTES {
            flush(&mut batch, &mut out, &mut *warn)?;
            batch_bytes = 0;
        }
        Ok(())
    })
    .map_err(|e| read_failure(path, e))?;
    flush(&mut batch, &mut out, &mut *warn)?;
    if next != plan.len() || stats2.messages != out.stats.messages {
        return Err(invalid(
            path,
            format!(
                "the file changed while it was read: the second read found {next} of the {} \
                 clouds and {} of {} messages",
                plan.len(),
                stats2.messages,
                out.stats.messages
            ),
        ));
    }
    Ok(out)
}

/// One cloud's points in the target frame (`t` applied), inside the crop box, as frame `fi`
/// with the scene's `columns`.
fn register(
    d: &Decoded,
    t: &Isometry3<f64>,
    fi: u32,
    columns: Columns,
    crop: Option<&CropBox>,
) -> SceneCloud {
    let rot = t.rotation.to_rotation_matrix();
    let tr = t.translation.vector;
    let mut c = SceneCloud {
        rgb: columns.rgb.then(Vec::new),
        intensity: columns.intensity.then(Vec::new),
        normals: columns.normals.then(Vec::new),
        ..SceneCloud::default()
    };
    for (i, p) in d.xyz.iter().enumerate() {
        let q = rot * Vector3::new(p[0], p[1], p[2]) + tr;
        if let Some(b) = crop
            && !(0..3).all(|a| q[a] >= b.min_m[a] && q[a] <= b.max_m[a])
        {
            continue;
        }
        c.x.push(q.x);
        c.y.push(q.y);
        c.z.push(q.z);
        c.frame.push(fi);
        if let (Some(v), Some(src)) = (c.rgb.as_mut(), &d.rgb) {
            v.push(src[i]);
        }
        if let (Some(v), Some(src)) = (c.intensity.as_mut(), &d.intensity) {
            v.push(src[i]);
        }
        if let (Some(v), Some(src)) = (c.normals.as_mut(), &d.normals) {
            let r = rot * Vector3::new(src[i][0], src[i][1], src[i][2]);
            v.push([r.x as f32, r.y as f32, r.z as f32]);
        }
    }
    c
}

/// Ingest one MCAP file into a scene cloud in memory. `warn` receives partial-failure
/// warnings.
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

fn open_file(path: &Path) -> std::io::Result<std::io::BufReader<std::fs::File>> {
    std::fs::File::open(path).map(|f| std::io::BufReader::with_capacity(1 << 20, f))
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
    ingest_reader(path, || open_file(path), p, warn, progress)
}

/// As [`ingest_file`], from any source that `open` opens afresh for each of the two reads;
/// `path` only names the source in messages.
///
/// # Errors
/// As [`ingest_file`].
pub fn ingest_reader<R: std::io::Read>(
    path: &Path,
    open: impl Fn() -> std::io::Result<R>,
    p: &IngestMcapParams,
    mut warn: impl FnMut(String),
    progress: &Progress,
) -> Result<(SceneCloud, BTreeMap<String, serde_json::Value>), StageError> {
    let mut cloud = SceneCloud::default();
    let s = stream(path, &open, p, &mut warn, progress, &mut cloud)?;
    let mut outliers = 0;
    if let Some(o) = &p.outliers {
        let keep = radius_filter(&cloud, o.radius_m, o.min_neighbours);
        outliers = keep.iter().filter(|k| !**k).count();
        cloud.retain_mask(&keep);
    }
    empty_check(path, &s, outliers, cloud.len())?;
    let (meta, report) = s.finish(path, p, outliers, cloud.len());
    cloud.metadata = meta;
    Ok((cloud, report))
}

/// Ingest `path` into the scene cloud file `out`. Without outlier removal the points stream
/// from the recording to the file (bounded memory: the recording is read twice, the points a
/// batch of clouds at a time); outlier removal needs every point's neighbours, so with it the
/// cloud is held in memory.
///
/// # Errors
/// As [`ingest_file`].
pub fn ingest_to_parquet(
    path: &Path,
    p: &IngestMcapParams,
    out: &Path,
    mut warn: impl FnMut(String),
    progress: &Progress,
) -> Result<BTreeMap<String, serde_json::Value>, StageError> {
    if p.outliers.is_some() {
        let (cloud, report) = ingest_file_with_progress(path, p, warn, progress)?;
        write_parquet(out, &cloud)?;
        return Ok(report);
    }
    let mut sink = FileSink { path: out, w: None };
    let s = stream(path, &|| open_file(path), p, &mut warn, progress, &mut sink)?;
    let points = s.registered - s.cropped;
    empty_check(path, &s, 0, points)?;
    let (meta, report) = s.finish(path, p, 0, points);
    match sink.w {
        Some(w) => w.finish(&meta)?,
        None => return Err(invalid(path, "no cloud was written")),
    };
    Ok(report)
}

fn empty_check(
    path: &Path,
    s: &Streamed,
    outliers: usize,
    points: usize,
) -> Result<(), StageError> {
    if points == 0 {
        return Err(invalid(
            path,
            format!(
                "the scan is empty: {} points registered, {} cropped away, {outliers} \
                 removed as outliers; check the crop box and topics",
                s.registered, s.cropped
            ),
        ));
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use std::borrow::Cow;

    use super::*;
    use crate::core::ros::msgs::{Header, PointField, Time};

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
