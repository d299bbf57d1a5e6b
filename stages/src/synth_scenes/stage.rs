//! The `synth_scenes` stage kind (see the module docs of [`super`]).

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use nalgebra::Isometry3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, bounded, closed, positive};
use pipeline::{Bound, Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::camera::{self, CameraParams, FramePose};
use super::realism::{Realism, RealismParams};
use super::room;
use crate::core::formats::rooms::{Room, RoomKind};
use crate::core::mcapio::{ChunkCompression, Ros2Writer};
use crate::core::rng::Rng;
use crate::core::ros::msgs::{
    Header, POINTCLOUD2, PointCloud2, PointField, TFMESSAGE, TfMessage, Time, TransformStamped,
    datatype, pointcloud2_schema, tfmessage_schema,
};

/// Compression choice in params.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CompressionParam {
    /// zstd chunks.
    #[default]
    Zstd,
    /// lz4 chunks.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// `synth_scenes` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthParams {
    /// Number of rooms.
    pub rooms: u32,
    /// Seed.
    #[serde(default)]
    pub seed: u64,
    /// Kinds, cycled over the rooms.
    #[serde(default = "all_kinds")]
    pub room_kinds: Vec<RoomKind>,
    /// Side-length range, metres.
    #[serde(default = "d_size")]
    pub room_size_m: [f64; 2],
    /// The camera.
    #[serde(default)]
    pub camera: CameraParams,
    /// Chunk compression.
    #[serde(default)]
    pub compression: CompressionParam,
    /// Also write the registered map cloud per room.
    #[serde(default)]
    pub write_map_cloud: bool,
    /// How far the rooms depart from a tidy showroom (see [`super::realism`]); unset: the
    /// `tidy` preset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realism: Option<RealismParams>,
}

impl SynthParams {
    /// The realism knobs, resolved.
    ///
    /// # Errors
    /// A knob out of its range.
    pub fn realism(&self) -> Result<Realism, ParamError> {
        self.realism.clone().unwrap_or_default().resolve()
    }
}

fn all_kinds() -> Vec<RoomKind> {
    RoomKind::ALL.to_vec()
}
fn d_size() -> [f64; 2] {
    [3.0, 10.0]
}

/// The stage.
#[derive(Debug, Clone)]
pub struct SynthScenes {
    params: SynthParams,
}

impl SynthScenes {
    /// Validate params (shared by the stage and `affmap synth`).
    ///
    /// # Errors
    /// A [`ParamError`] for the first bad value.
    pub fn new(p: SynthParams) -> Result<Self, ParamError> {
        // The bounds a pipeline file's params are held to at load, for `affmap synth`'s flags.
        if let Ok(v) = toml::Value::try_from(&p) {
            pipeline::stage::check_bounds(<Self as Stage>::BOUNDS, &v)?;
        }
        <Self as Stage>::from_params(p)
    }
}

/// Pitches per heading at most.
const MAX_PITCHES: usize = 64;
/// Headings per viewpoint at most (0.1° apart).
const MAX_HEADINGS: u32 = 3600;
/// What one frame may hold while it is rendered: every ray's hit, colour and the
/// PointCloud2 message built from them, about 48 bytes a ray.
const BYTES_PER_RAY: u64 = 48;
const MAX_FRAME_BYTES: u64 = 1 << 30;
/// What one room's recording may hold, uncompressed (16 bytes a point in the MCAP).
const BYTES_PER_POINT: u64 = 16;
const MAX_ROOM_SCAN_BYTES: u64 = 64 << 30;

/// Refuse camera settings whose frames or recordings would not fit, before allocating.
fn check_scan_size(p: &SynthParams) -> Result<(), ParamError> {
    let c = &p.camera;
    ParamError::check_range(
        "camera.headings",
        c.headings,
        1,
        MAX_HEADINGS,
        " (a full turn in 0.1° steps)",
    )?;
    let ds = c.downsample.max(1);
    let rays = u64::from(c.width_px / ds) * u64::from(c.height_px / ds);
    let frame = rays * BYTES_PER_RAY;
    if frame > MAX_FRAME_BYTES {
        return Err(ParamError::too_large(
            "camera.width_px",
            (c.width_px, c.height_px, c.downsample),
            &format!(
                "one frame of {} × {} rays (width_px × height_px / downsample²)",
                c.width_px / ds,
                c.height_px / ds
            ),
            frame,
            MAX_FRAME_BYTES,
        ));
    }
    // The viewpoint grid of the largest room (see camera::trajectory).
    let spacing = c.viewpoint_spacing_m.max(0.5);
    let per_side = ((p.room_size_m[1] - 1.0).max(0.0) / spacing).floor() as u64 + 1;
    let frames = per_side * per_side * u64::from(c.headings) * c.pitches_deg.len() as u64;
    let room = frames * rays * BYTES_PER_POINT;
    if room > MAX_ROOM_SCAN_BYTES {
        return Err(ParamError::too_large(
            "camera.headings",
            (c.headings, c.pitches_deg.len(), c.viewpoint_spacing_m),
            &format!(
                "a room's recording of {frames} frames ({per_side}² viewpoints × headings × \
                 pitches) of {rays} points"
            ),
            room,
            MAX_ROOM_SCAN_BYTES,
        ));
    }
    Ok(())
}

impl Stage for SynthScenes {
    const KIND: &'static str = "synth_scenes";
    /// 2: `labels.parquet` and `objects.parquet` written at affmap's one zstd level (1, was 3);
    /// same rows. 3: a chair's box in `objects.parquet` reaches from the floor to the top of
    /// its backrest (it was centred at half the seat's height). 4: the objects are the
    /// annotation the rules read: each item's box is its own parts' (a desk's no longer holds
    /// its chair's floor), and the floor, ceiling and walls are objects too; the same rooms.
    /// 5: each realism knob draws from a stream of its own (the realistic preset's rooms
    /// change; the tidy preset's do not).
    const VERSION: u32 = 5;
    const MODE: Mode = Mode::DatasetWide;
    type Params = SynthParams;
    const BOUNDS: &'static [ParamBound] = &[
        closed("rooms", 1.0, 1000.0),
        bounded("seed", Bound::Closed(0.0), Bound::Unbounded),
        closed("room_size_m[]", 3.0, 10.0).note(" m"),
        closed("camera.width_px", 1.0, 100_000.0),
        closed("camera.height_px", 1.0, 100_000.0),
        bounded("camera.hfov_deg", Bound::Open(1.0), Bound::Open(179.0)).note(" degrees"),
        bounded("camera.vfov_deg", Bound::Open(1.0), Bound::Open(179.0)).note(" degrees"),
        positive("camera.min_range_m", 20.0).note(" m"),
        positive("camera.max_range_m", 20.0).note(" m"),
        closed("camera.downsample", 1.0, 100_000.0),
        bounded("camera.dropout", Bound::Closed(0.0), Bound::Open(0.9)),
        bounded("camera.height_m", Bound::Closed(0.3), Bound::Open(2.5)).note(" m"),
        closed("camera.pitches_deg[]", -89.0, 89.0).note(" degrees"),
        closed("camera.headings", 1.0, 3600.0).note(" (a full turn in 0.1° steps)"),
        closed("camera.viewpoint_spacing_m", 0.5, 20.0).note(" m"),
        closed("realism.wall_yaw_jitter_deg", 0.0, 45.0).note(" degrees"),
        closed("realism.spare_chairs[]", 0.0, 50.0),
        closed("realism.surface_clutter", 0.0, 1.0),
        closed("realism.distractors[]", 0.0, 50.0),
        closed("realism.notched_rooms", 0.0, 1.0),
        closed("realism.viewpoints", 0.0, 10_000.0).note(" (0: the whole grid)"),
    ];

    fn from_params(p: SynthParams) -> Result<Self, ParamError> {
        ParamError::check_range("rooms", p.rooms, 1, 1000, "")?;
        let [lo, hi] = p.room_size_m;
        if !(lo.is_finite()
            && hi.is_finite()
            && (3.0..=10.0).contains(&lo)
            && (lo..=10.0).contains(&hi))
        {
            return Err(ParamError::out_of_range(
                "room_size_m",
                p.room_size_m,
                "within 3..=10 m with min <= max",
            ));
        }
        if p.room_kinds.is_empty() {
            return Err(ParamError::invalid(
                "room_kinds",
                &p.room_kinds,
                "must name at least one kind",
            ));
        }
        let c = &p.camera;
        if c.width_px == 0
            || c.height_px == 0
            || c.downsample == 0
            || c.downsample > c.width_px.min(c.height_px)
        {
            return Err(ParamError::invalid(
                "camera",
                c,
                "needs width_px, height_px >= 1 and 1 <= downsample <= min(width, height)",
            ));
        }
        if !(c.hfov_deg > 1.0 && c.hfov_deg < 179.0 && c.vfov_deg > 1.0 && c.vfov_deg < 179.0) {
            return Err(ParamError::out_of_range(
                "camera.hfov_deg",
                (c.hfov_deg, c.vfov_deg),
                "in (1, 179) degrees for both fields of view",
            ));
        }
        if !(c.min_range_m > 0.0 && c.max_range_m > c.min_range_m && c.max_range_m <= 20.0) {
            return Err(ParamError::out_of_range(
                "camera.max_range_m",
                (c.min_range_m, c.max_range_m),
                "0 < min_range_m < max_range_m <= 20",
            ));
        }
        ParamError::check_within(
            "camera.dropout",
            c.dropout,
            Bound::Closed(0.0),
            Bound::Open(0.9),
            "",
        )?;
        ParamError::check_within(
            "camera.height_m",
            c.height_m,
            Bound::Closed(0.3),
            Bound::Open(2.5),
            " m",
        )?;
        if c.pitches_deg.is_empty()
            || c.pitches_deg.len() > MAX_PITCHES
            || c.pitches_deg.iter().any(|p| !(-89.0..=89.0).contains(p))
            || c.headings == 0
        {
            return Err(ParamError::invalid(
                "camera.pitches_deg",
                &c.pitches_deg,
                &format!("needs 1 to {MAX_PITCHES} pitches in [-89, 89] and headings >= 1"),
            ));
        }
        check_scan_size(&p)?;
        p.realism()?;
        Ok(Self { params: p })
    }
    fn inputs(&self) -> &'static [Slot] {
        &[]
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[
            Slot::scene_set("scans", "one ROS 2 MCAP recording per room"),
            Slot::scene_set(
                "maps",
                "the registered map of each room as one cloud (if write_map_cloud)",
            ),
            Slot::single("labels", "labels.parquet: ground-truth affordance boxes"),
            Slot::single(
                "objects",
                "objects.parquet: furniture and objects with poses and sizes",
            ),
            Slot::single("rooms", "rooms.json: the full room layouts"),
        ];
        O
    }
    fn describe(&self) -> String {
        format!(
            "{} synthetic rooms, seed {}",
            self.params.rooms, self.params.seed
        )
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let dirs = OutDirs {
            scans: ctx.output_dir("scans")?,
            maps: ctx.output_dir("maps")?,
            labels: ctx.output_dir("labels")?,
            objects: ctx.output_dir("objects")?,
            rooms: ctx.output_dir("rooms")?,
        };
        let progress = ctx.progress().clone();
        progress.set_length(u64::from(self.params.rooms), "rooms");
        let summary = generate_dataset(&self.params, &dirs, &|| progress.inc(1))?;
        Ok(RunSummary::default()
            .with_metric("rooms", summary.rooms)
            .with_metric("frames", summary.frames)
            .with_metric("points", summary.points)
            .with_metric("labels", summary.labels)
            .with_rows("labels/labels.parquet", summary.labels)
            .with_rows("objects/objects.parquet", summary.objects))
    }
}

/// Where [`generate_dataset`] writes.
pub struct OutDirs {
    /// MCAP scans.
    pub scans: std::path::PathBuf,
    /// Map clouds.
    pub maps: std::path::PathBuf,
    /// labels.parquet.
    pub labels: std::path::PathBuf,
    /// objects.parquet.
    pub objects: std::path::PathBuf,
    /// rooms.json.
    pub rooms: std::path::PathBuf,
}

/// Counts of what was generated.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DatasetSummary {
    /// Rooms.
    pub rooms: u64,
    /// Depth frames.
    pub frames: u64,
    /// Valid points over all frames.
    pub points: u64,
    /// Label boxes.
    pub labels: u64,
    /// Objects.
    pub objects: u64,
}

/// The rooms of a dataset (layout only, no scanning); params are as [`SynthScenes::new`]
/// checked them (realism knobs out of range read as the tidy preset).
pub fn rooms(p: &SynthParams) -> Vec<Room> {
    let realism = p.realism().unwrap_or(Realism::TIDY);
    (0..p.rooms)
        .map(|i| {
            let kind = p.room_kinds[i as usize % p.room_kinds.len()];
            let mut rng = Rng::stream(p.seed, u64::from(i));
            // The realism knobs' extras draw from streams of their own (see room::generate).
            let knobs = Rng::stream(p.seed ^ 0x4EA1_15ED, u64::from(i)).next_u64();
            room::generate(
                &format!("room_{i:03}"),
                kind,
                p.room_size_m,
                &realism,
                &mut rng,
                knobs,
            )
        })
        .collect()
}

fn mcap_err(path: &Path, e: mcap::McapError) -> StageError {
    StageError::Failed(format!("cannot write MCAP {}: {e}", path.display()))
}

/// Generate, scan and write a whole dataset.
///
/// # Errors
/// On write failure.
pub fn generate_dataset(
    p: &SynthParams,
    out: &OutDirs,
    tick: &(dyn Fn() + Sync),
) -> Result<DatasetSummary, StageError> {
    let rooms = rooms(p);
    let per_room: Vec<(u64, u64)> = rooms
        .par_iter()
        .enumerate()
        .map(|(i, r)| {
            let res = scan_room(p, r, i as u64, out);
            tick();
            res
        })
        .collect::<Result<_, _>>()?;
    write_labels(&out.labels.join("labels.parquet"), &rooms)?;
    write_objects(&out.objects.join("objects.parquet"), &rooms)?;
    crate::core::formats::rooms::write_rooms(&out.rooms, &rooms)?;
    Ok(DatasetSummary {
        rooms: rooms.len() as u64,
        frames: per_room.iter().map(|x| x.0).sum(),
        points: per_room.iter().map(|x| x.1).sum(),
        labels: rooms.iter().map(|r| r.labels.len() as u64).sum(),
        objects: rooms.iter().map(|r| r.objects.len() as u64).sum(),
    })
}

fn tf_msg(parent: &str, child: &str, stamp_ns: i64, iso: &Isometry3<f64>) -> TransformStamped {
    let t = iso.translation.vector;
    let q = iso.rotation;
    TransformStamped {
        header: Header {
            stamp: Time::from_nanos(stamp_ns),
            frame_id: parent.into(),
        },
        child_frame_id: child.into(),
        translation: [t.x, t.y, t.z],
        rotation: [q.i, q.j, q.k, q.w],
    }
}

/// Epoch of the first frame of room 0, ns (2023-11-14T22:13:20Z).
const T0_NS: i64 = 1_700_000_000_000_000_000;
/// TF publication period, ns.
const TF_PERIOD_NS: i64 = 50_000_000;

fn xyz_rgb_fields() -> Vec<PointField> {
    ["x", "y", "z", "rgb"]
        .iter()
        .enumerate()
        .map(|(i, n)| PointField {
            name: (*n).into(),
            offset: 4 * i as u32,
            datatype: datatype::FLOAT32,
            count: 1,
        })
        .collect()
}

fn pack(xyz: [f32; 3], rgb: [u8; 3], out: &mut Vec<u8>) {
    for v in xyz {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let packed = (u32::from(rgb[0]) << 16) | (u32::from(rgb[1]) << 8) | u32::from(rgb[2]);
    out.extend_from_slice(&f32::from_bits(packed).to_le_bytes());
}

/// Scan one room into its MCAP file; returns (frames, valid points).
fn scan_room(
    p: &SynthParams,
    room: &Room,
    index: u64,
    out: &OutDirs,
) -> Result<(u64, u64), StageError> {
    let cam = &p.camera;
    let mut rng = Rng::stream(p.seed ^ 0x5CA1_AB1E, index);
    let t0 = T0_NS + index as i64 * 3_600_000_000_000;
    let viewpoints = p.realism().map_or(0, |r| r.viewpoints);
    let frames = camera::trajectory(room, cam, viewpoints, t0, &mut rng);
    let caster = crate::core::raycast::Caster::new(room);
    let compression = match p.compression {
        CompressionParam::Zstd => ChunkCompression::Zstd,
        CompressionParam::Lz4 => ChunkCompression::Lz4,
        CompressionParam::None => ChunkCompression::None,
    };
    let path = out.scans.join(format!("{}.mcap", room.id));
    let mut w = Ros2Writer::create(&path, compression).map_err(|e| mcap_err(&path, e))?;
    let tf_ch = w
        .add_topic("/tf", TFMESSAGE, &tfmessage_schema())
        .map_err(|e| mcap_err(&path, e))?;
    let tfs_ch = w
        .add_topic("/tf_static", TFMESSAGE, &tfmessage_schema())
        .map_err(|e| mcap_err(&path, e))?;
    let pc_ch = w
        .add_topic("/camera/depth/points", POINTCLOUD2, &pointcloud2_schema())
        .map_err(|e| mcap_err(&path, e))?;
    let optical = camera::camera_from_optical();
    let stat = TfMessage {
        transforms: vec![tf_msg(
            "camera_link",
            "camera_depth_optical_frame",
            t0,
            &optical,
        )],
    };
    w.write(tfs_ch, t0 as u64, &stat.encode())
        .map_err(|e| mcap_err(&path, e))?;

    // Robot motion: hold each frame pose for 200 ms around its stamp, move linearly between.
    let pose_at = |t: i64| -> ([f64; 3], f64) {
        let i = frames.partition_point(|f| f.stamp_ns <= t);
        let hold = 100_000_000;
        if i == 0 {
            return (frames[0].robot, frames[0].pitch);
        }
        let a = &frames[i - 1];
        if i == frames.len() || t <= a.stamp_ns + hold {
            return (a.robot, a.pitch);
        }
        let b = &frames[i];
        let (ta, tb) = (a.stamp_ns + hold, b.stamp_ns - hold);
        if t >= tb {
            return (b.robot, b.pitch);
        }
        let f = (t - ta) as f64 / (tb - ta) as f64;
        let lerp = |x: f64, y: f64| x + (y - x) * f;
        (
            [
                lerp(a.robot[0], b.robot[0]),
                lerp(a.robot[1], b.robot[1]),
                lerp(a.robot[2], b.robot[2]),
            ],
            lerp(a.pitch, b.pitch),
        )
    };
    let t_end = frames.last().map_or(t0, |f| f.stamp_ns) + 200_000_000;
    let mut next_tf = t0 - 100_000_000;
    let mut points = 0u64;
    let mut map_cloud: Vec<u8> = Vec::new();
    let write_tf = |w: &mut Ros2Writer, t: i64| -> Result<(), StageError> {
        let (robot, pitch) = pose_at(t);
        let msg = TfMessage {
            transforms: vec![
                tf_msg("map", "base_link", t, &camera::map_from_base(robot)),
                tf_msg(
                    "base_link",
                    "camera_link",
                    t,
                    &camera::base_from_camera(cam.height_m, pitch),
                ),
            ],
        };
        w.write(tf_ch, t as u64, &msg.encode())
            .map_err(|e| mcap_err(&path, e))
    };
    for (k, f) in frames.iter().enumerate() {
        while next_tf <= f.stamp_ns {
            write_tf(&mut w, next_tf)?;
            next_tf += TF_PERIOD_NS;
        }
        let FramePose {
            robot,
            pitch,
            stamp_ns,
        } = f;
        // Frame stamps fall between TF samples: the reader must interpolate.
        let stamp = stamp_ns + 25_000_000;
        let map_from_optical = camera::map_from_base(*robot)
            * camera::base_from_camera(cam.height_m, *pitch)
            * optical;
        let render = camera::render(
            &caster,
            cam,
            &map_from_optical,
            p.seed ^ (index << 20) ^ k as u64,
        );
        let mut data = Vec::with_capacity(render.xyz.len() * 16);
        for (xyz, rgb) in render.xyz.iter().zip(&render.rgb) {
            pack(*xyz, *rgb, &mut data);
            if xyz[0].is_finite() {
                points += 1;
                if p.write_map_cloud {
                    let q = map_from_optical
                        * nalgebra::Point3::new(
                            f64::from(xyz[0]),
                            f64::from(xyz[1]),
                            f64::from(xyz[2]),
                        );
                    pack([q.x as f32, q.y as f32, q.z as f32], *rgb, &mut map_cloud);
                }
            }
        }
        let pc = PointCloud2 {
            header: Header {
                stamp: Time::from_nanos(stamp),
                frame_id: "camera_depth_optical_frame".into(),
            },
            height: render.rows,
            width: render.cols,
            fields: xyz_rgb_fields(),
            is_bigendian: false,
            point_step: 16,
            row_step: 16 * render.cols,
            data: std::borrow::Cow::Owned(data),
            is_dense: false,
        };
        w.write(pc_ch, stamp as u64, &pc.encode())
            .map_err(|e| mcap_err(&path, e))?;
    }
    while next_tf <= t_end {
        write_tf(&mut w, next_tf)?;
        next_tf += TF_PERIOD_NS;
    }
    w.finish().map_err(|e| mcap_err(&path, e))?;
    if p.write_map_cloud {
        let mpath = out.maps.join(format!("{}.mcap", room.id));
        let mut mw = Ros2Writer::create(&mpath, compression).map_err(|e| mcap_err(&mpath, e))?;
        let ch = mw
            .add_topic("/map/points", POINTCLOUD2, &pointcloud2_schema())
            .map_err(|e| mcap_err(&mpath, e))?;
        let n = (map_cloud.len() / 16) as u32;
        let pc = PointCloud2 {
            header: Header {
                stamp: Time::from_nanos(t0),
                frame_id: "map".into(),
            },
            height: 1,
            width: n,
            fields: xyz_rgb_fields(),
            is_bigendian: false,
            point_step: 16,
            row_step: 16 * n,
            data: std::borrow::Cow::Owned(map_cloud),
            is_dense: true,
        };
        mw.write(ch, t0 as u64, &pc.encode())
            .map_err(|e| mcap_err(&mpath, e))?;
        mw.finish().map_err(|e| mcap_err(&mpath, e))?;
    }
    Ok((frames.len() as u64, points))
}

fn write_batch(path: &Path, fields: Vec<Field>, cols: Vec<ArrayRef>) -> Result<(), StageError> {
    crate::core::table::write_parquet(path, Arc::new(Schema::new(fields)), cols)
}

fn f64col(v: Vec<f64>) -> ArrayRef {
    Arc::new(Float64Array::from(v))
}
fn strcol(v: Vec<String>) -> ArrayRef {
    Arc::new(StringArray::from(v))
}

pub use crate::core::formats::labels::LABEL_COLUMNS;
use crate::core::formats::labels::LabelRecord;

fn write_labels(path: &Path, rooms: &[Room]) -> Result<(), StageError> {
    let rows: Vec<LabelRecord> = rooms
        .iter()
        .flat_map(|r| {
            r.labels.iter().map(|l| LabelRecord {
                scene: r.id.clone(),
                affordance: l.affordance.name().to_owned(),
                bounds: [
                    l.x[0], l.x[1], l.y[0], l.y[1], l.z[0], l.z[1], l.theta[0], l.theta[1],
                ],
                source: l.source.clone(),
            })
        })
        .collect();
    crate::core::formats::labels::write_label_file(path, &rows)
}

fn write_objects(path: &Path, rooms: &[Room]) -> Result<(), StageError> {
    let rows: Vec<(&Room, &crate::core::formats::rooms::Object)> = rooms
        .iter()
        .flat_map(|r| r.objects.iter().map(move |o| (r, o)))
        .collect();
    let s = |n: &str| Field::new(n, DataType::Utf8, false);
    let f = |n: &str| Field::new(n, DataType::Float64, false);
    let fields = vec![
        s("scene"),
        s("object_id"),
        s("class"),
        f("x_m"),
        f("y_m"),
        f("z_m"),
        f("yaw_rad"),
        f("size_x_m"),
        f("size_y_m"),
        f("size_z_m"),
        s("on"),
    ];
    let g = |h: &dyn Fn(&crate::core::formats::rooms::Object) -> f64| {
        f64col(rows.iter().map(|(_, o)| h(o)).collect())
    };
    let cols = vec![
        strcol(rows.iter().map(|(r, _)| r.id.clone()).collect()),
        strcol(rows.iter().map(|(_, o)| o.id.clone()).collect()),
        strcol(rows.iter().map(|(_, o)| o.class.clone()).collect()),
        g(&|o| o.center[0]),
        g(&|o| o.center[1]),
        g(&|o| o.center[2]),
        g(&|o| o.yaw),
        g(&|o| o.size[0]),
        g(&|o| o.size[1]),
        g(&|o| o.size[2]),
        strcol(rows.iter().map(|(_, o)| o.on.clone()).collect()),
    ];
    write_batch(path, fields, cols)
}

/// `affmap synth`: the same generator on the command line.
pub fn cli_extension() -> pipeline::cli::Extension {
    let command = clap::Command::new("synth")
        .about("Generate synthetic rooms: MCAP scans, labels.parquet, objects.parquet, rooms.json")
        .arg(
            clap::Arg::new("rooms")
                .long("rooms")
                .value_parser(clap::value_parser!(u32))
                .default_value("12")
                .help("number of rooms"),
        )
        .arg(
            clap::Arg::new("seed")
                .long("seed")
                .value_parser(clap::value_parser!(u64))
                .default_value("0")
                .help("seed"),
        )
        .arg(
            clap::Arg::new("min-size")
                .long("min-size")
                .value_parser(clap::value_parser!(f64))
                .default_value("3")
                .help("smallest side, metres"),
        )
        .arg(
            clap::Arg::new("max-size")
                .long("max-size")
                .value_parser(clap::value_parser!(f64))
                .default_value("10")
                .help("largest side, metres"),
        )
        .arg(
            clap::Arg::new("downsample")
                .long("downsample")
                .value_parser(clap::value_parser!(u32))
                .default_value("4")
                .help("keep every n-th pixel"),
        )
        .arg(
            clap::Arg::new("realism")
                .long("realism")
                .value_parser(["tidy", "realistic"])
                .default_value("tidy")
                .help(
                    "the rooms' realism preset: tidy (lattice furniture, chairs only where one \
                     works) or realistic (any yaw, spare chairs, clutter, distractors, L-shaped \
                     rooms, few viewpoints)",
                ),
        )
        .arg(
            clap::Arg::new("map")
                .long("map")
                .action(clap::ArgAction::SetTrue)
                .help("also write the registered map cloud per room"),
        )
        .arg(
            clap::Arg::new("out")
                .long("out")
                .required(true)
                .value_parser(clap::value_parser!(std::path::PathBuf))
                .help("output directory (created)"),
        )
        .arg(
            clap::Arg::new("force")
                .long("force")
                .action(clap::ArgAction::SetTrue)
                .help(
                    "replace files in --out that were changed since synth wrote them (or that \
                     it never wrote), keeping each as <file>.bak",
                ),
        );
    pipeline::cli::Extension {
        command,
        handler: run_cli,
    }
}

fn run_cli(m: &clap::ArgMatches) -> std::process::ExitCode {
    let get_f = |k: &str| m.get_one::<f64>(k).copied().unwrap_or_default();
    let camera = CameraParams {
        downsample: m.get_one::<u32>("downsample").copied().unwrap_or(4),
        ..CameraParams::default()
    };
    let p = SynthParams {
        rooms: m.get_one::<u32>("rooms").copied().unwrap_or(12),
        seed: m.get_one::<u64>("seed").copied().unwrap_or(0),
        room_kinds: all_kinds(),
        room_size_m: [get_f("min-size"), get_f("max-size")],
        camera,
        compression: CompressionParam::Zstd,
        write_map_cloud: m.get_flag("map"),
        realism: match m.get_one::<String>("realism").map(String::as_str) {
            Some("realistic") => Some(RealismParams {
                preset: super::realism::Preset::Realistic,
                ..RealismParams::default()
            }),
            _ => None,
        },
    };
    if let Err(e) = SynthScenes::new(p.clone()) {
        eprintln!("error: affmap synth: {e}");
        return std::process::ExitCode::from(pipeline::cli::EXIT_USAGE);
    }
    let Some(out) = m.get_one::<std::path::PathBuf>("out") else {
        return std::process::ExitCode::from(2);
    };
    if let Err(e) = std::fs::create_dir_all(out) {
        let why = if out.exists() && !out.is_dir() {
            "it is a file, not a folder; name a folder for the dataset".to_owned()
        } else {
            e.to_string()
        };
        eprintln!(
            "error: affmap synth: cannot create --out {}: {why}",
            out.display()
        );
        return std::process::ExitCode::from(pipeline::cli::EXIT_USAGE);
    }
    // Generated beside the files it may replace, then moved in (see `out_dir`).
    let staged = out.join(format!(".affmap-synth-tmp-{}", std::process::id()));
    let _cleanup = pipeline::interrupt::Cleanup::register(&staged);
    let code = generate_into(&p, out, &staged, m.get_flag("force"));
    let _ = std::fs::remove_dir_all(&staged);
    code
}

fn generate_into(
    p: &SynthParams,
    out: &Path,
    staged: &Path,
    force: bool,
) -> std::process::ExitCode {
    let dirs = OutDirs {
        scans: staged.join("scans"),
        maps: staged.join("maps"),
        labels: staged.to_path_buf(),
        objects: staged.to_path_buf(),
        rooms: staged.to_path_buf(),
    };
    for d in [
        &dirs.scans,
        &dirs.maps,
        &out.join("scans"),
        &out.join("maps"),
    ] {
        if let Err(e) = std::fs::create_dir_all(d) {
            eprintln!("error: cannot create {}: {e}", d.display());
            return std::process::ExitCode::from(1);
        }
    }
    let summary = match generate_dataset(p, &dirs, &|| {}) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: affmap synth: {e}");
            return std::process::ExitCode::from(1);
        }
    };
    match super::out_dir::publish(staged, out, force) {
        Ok(done) => {
            for (file, bak) in &done.backups {
                eprintln!(
                    "synth: replaced {} (changed since synth wrote it); the previous version \
                     is kept as {}",
                    file.display(),
                    bak.display()
                );
            }
            if !done.removed.is_empty() {
                eprintln!(
                    "synth: removed {} files an earlier synth wrote that this one does not \
                     (fewer rooms), unchanged since",
                    done.removed.len()
                );
            }
        }
        Err((code, msg)) => {
            eprintln!("error: affmap synth: {msg}");
            return std::process::ExitCode::from(code);
        }
    }
    let s = summary;
    eprintln!(
        "synth: {} rooms, {} frames, {} points, {} label boxes, {} objects -> {}",
        s.rooms,
        s.frames,
        s.points,
        s.labels,
        s.objects,
        out.display()
    );
    std::process::ExitCode::SUCCESS
}
