//! Ingest on small recordings written here: what happens to a cloud that cannot be registered
//! (`on_missing_tf`), the hints each failure gives (exact messages), message numbers counted
//! per topic, recordings cut off before their footer, and the streamed Parquet file against the
//! in-memory cloud.
#![allow(clippy::unwrap_used)]

use std::borrow::Cow;
use std::path::Path;

use stages::core::formats::cloud::read_parquet;
use stages::core::mcapio::{ChunkCompression, Ros2Writer};
use stages::core::ros::msgs::{
    Header, POINTCLOUD2, PointCloud2, PointField, TFMESSAGE, TfMessage, Time, TransformStamped,
    datatype, pointcloud2_schema, tfmessage_schema,
};
use stages::ingest_mcap::{IngestMcapParams, OnMissingTf, ingest_file, ingest_to_parquet};

const S: i64 = 1_000_000_000;

/// A message of the recording.
enum Msg {
    /// A `/tf` transform parent → child at a stamp, translated by x.
    Tf(&'static str, &'static str, i64, f64),
    /// A `/points` cloud in a frame at a stamp, with n points.
    Cloud(&'static str, i64, usize),
}

fn cloud(frame: &str, stamp: i64, n: usize) -> Vec<u8> {
    let mut data = Vec::new();
    for i in 0..n {
        for v in [1.0 + i as f32 * 0.01, 2.0, 0.5] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    let f = |n: &str, o: u32| PointField {
        name: n.into(),
        offset: o,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    PointCloud2 {
        header: Header {
            stamp: Time::from_nanos(stamp),
            frame_id: frame.into(),
        },
        height: 1,
        width: n as u32,
        fields: vec![f("x", 0), f("y", 4), f("z", 8)],
        is_bigendian: false,
        point_step: 12,
        row_step: 12 * n as u32,
        data: Cow::Owned(data),
        is_dense: true,
    }
    .encode()
}

fn write(path: &Path, msgs: &[Msg]) {
    let mut w = Ros2Writer::create(path, ChunkCompression::Zstd).unwrap();
    let tf = w.add_topic("/tf", TFMESSAGE, &tfmessage_schema()).unwrap();
    let pc = w
        .add_topic("/points", POINTCLOUD2, &pointcloud2_schema())
        .unwrap();
    for m in msgs {
        match *m {
            Msg::Tf(parent, child, t, x) => {
                let msg = TfMessage {
                    transforms: vec![TransformStamped {
                        header: Header {
                            stamp: Time::from_nanos(t),
                            frame_id: parent.into(),
                        },
                        child_frame_id: child.into(),
                        translation: [x, 0.0, 0.0],
                        rotation: [0.0, 0.0, 0.0, 1.0],
                    }],
                };
                w.write(tf, t as u64, &msg.encode()).unwrap();
            }
            Msg::Cloud(frame, t, n) => w.write(pc, t as u64, &cloud(frame, t, n)).unwrap(),
        }
    }
    w.finish().unwrap();
}

/// TF for base_link over 1–2 s, then a good cloud, one in a frame TF never names and one
/// 1.25 s after the last TF sample.
fn recording(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("rec.mcap");
    write(
        &p,
        &[
            Msg::Tf("map", "base_link", S, 1.0),
            Msg::Tf("map", "base_link", 2 * S, 1.0),
            Msg::Cloud("base_link", 3 * S / 2, 4),
            Msg::Cloud("lidar", 8 * S / 5, 3),
            Msg::Cloud("base_link", 13 * S / 4, 2),
        ],
    );
    p
}

fn params(policy: OnMissingTf) -> IngestMcapParams {
    IngestMcapParams {
        on_missing_tf: policy,
        ..IngestMcapParams::default()
    }
}

#[test]
fn a_cloud_without_a_tf_path_fails_the_scene_by_default_and_names_what_helps() {
    let d = tempfile::tempdir().unwrap();
    let p = recording(d.path());
    let err = ingest_file(&p, &IngestMcapParams::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        format!(
            "topic \"/points\", message 1 (message 3 of the file) (frame \"lidar\", stamp \
             1.600000000 s): no TF path from frame \"lidar\" to \"map\" (known frames: base_link, \
             map); set target_frame to a frame of this recording, on_missing_tf = \"skip\" to \
             leave out the clouds that cannot be registered, or on_missing_tf = \"identity\" if \
             they are already in the target frame: {}",
            p.display()
        )
    );
}

#[test]
fn a_stamp_outside_the_tf_samples_names_the_tolerance_that_would_reach_them() {
    let d = tempfile::tempdir().unwrap();
    let p = recording(d.path());
    // The lidar cloud taken as in the map frame, the late cloud still fails: its frame is
    // connected, so it is not in the map frame.
    let err = ingest_file(&p, &params(OnMissingTf::Identity), |_| {})
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        format!(
            "topic \"/points\", message 2 (message 4 of the file) (frame \"base_link\", stamp \
             3.250000000 s): no TF for \"map\" -> \"base_link\" at t = 3.250000000 s: its samples \
             cover 1.000000000 s to 2.000000000 s; the nearest TF sample is 1.250000000 s away: \
             raise tf_tolerance_secs (now 0.05) to at least 1.25 to use it, or set on_missing_tf \
             = \"skip\" to leave such clouds out: {}",
            p.display()
        )
    );
    // The tolerance it names is enough.
    let (c, _) = ingest_file(
        &p,
        &IngestMcapParams {
            on_missing_tf: OnMissingTf::Identity,
            tf_tolerance_secs: 1.25,
            ..IngestMcapParams::default()
        },
        |_| {},
    )
    .unwrap();
    assert_eq!(c.len(), 9);
}

#[test]
fn skip_leaves_out_the_clouds_that_cannot_be_registered_and_names_them() {
    let d = tempfile::tempdir().unwrap();
    let p = recording(d.path());
    let mut warnings = Vec::new();
    let (c, report) = ingest_file(&p, &params(OnMissingTf::Skip), |w| warnings.push(w)).unwrap();
    assert_eq!(c.len(), 4);
    assert_eq!(c.frame, vec![0; 4]);
    // Registered through TF: x shifted by 1 m.
    assert_eq!(c.x[0], 2.0);
    assert_eq!(report["skipped_frames"], 2);
    assert_eq!(report["frames"], 1);
    let meta: serde_json::Value = serde_json::from_str(&c.metadata["cloud"]).unwrap();
    let skipped = meta["skipped_frames"].as_array().unwrap();
    assert_eq!(skipped.len(), 2);
    assert_eq!(skipped[0]["frame_id"], "lidar");
    assert_eq!(skipped[0]["topic_message"], 1);
    assert_eq!(skipped[0]["message_index"], 3);
    assert_eq!(skipped[1]["stamp_ns"], 13 * S / 4);
    assert_eq!(
        warnings,
        vec![
            "topic \"/points\", message 1 (message 3 of the file) (frame \"lidar\", stamp \
             1.600000000 s): no TF path from frame \"lidar\" to \"map\" (known frames: \
             base_link, map); left out (on_missing_tf = \"skip\")"
                .to_owned(),
            "2 of 3 clouds could not be registered into \"map\" and were left out \
             (on_missing_tf = \"skip\"; each is named in the cloud's metadata, `skipped_frames`)"
                .to_owned(),
        ]
    );
    // Nothing left to use is an error that says so.
    let only_bad = d.path().join("bad.mcap");
    write(&only_bad, &[Msg::Cloud("lidar", S, 3)]);
    let err = ingest_file(&only_bad, &params(OnMissingTf::Skip), |_| {})
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        format!(
            "none of the 1 clouds can be used: 1 could not be registered into \"map\" \
             (on_missing_tf = \"skip\"), 0 could not be decoded: {}",
            only_bad.display()
        )
    );
}

#[test]
fn identity_takes_an_unconnected_frame_as_the_target_frame() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("rec.mcap");
    write(
        &p,
        &[
            Msg::Tf("map", "base_link", S, 1.0),
            Msg::Cloud("base_link", S, 2),
            Msg::Cloud("lidar", S, 3),
        ],
    );
    let mut warnings = Vec::new();
    let (c, _) = ingest_file(&p, &params(OnMissingTf::Identity), |w| warnings.push(w)).unwrap();
    assert_eq!(c.len(), 5);
    assert_eq!((c.x[0], c.x[2]), (2.0, 1.0));
    assert_eq!(
        warnings,
        vec!["1 clouds in frame \"lidar\" have no TF path to \"map\"; taken as already in it"]
    );
    // The older spelling does the same; contradicting on_missing_tf is refused.
    let old = IngestMcapParams {
        assume_target_frame: true,
        ..IngestMcapParams::default()
    };
    assert_eq!(ingest_file(&p, &old, |_| {}).unwrap().0, c);
    use pipeline::Stage as _;
    let err = stages::ingest_mcap::IngestMcap::from_params(IngestMcapParams {
        assume_target_frame: true,
        on_missing_tf: OnMissingTf::Skip,
        ..IngestMcapParams::default()
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains(
            "is the older spelling of on_missing_tf = \"identity\", which contradicts \
             on_missing_tf = \"skip\"; set on_missing_tf only"
        ),
        "{err}"
    );
}

#[test]
fn message_numbers_count_within_their_topic() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("rec.mcap");
    let mut bad = cloud("map", S, 2);
    bad.truncate(bad.len() - 20);
    let mut w = Ros2Writer::create(&p, ChunkCompression::None).unwrap();
    let tf = w.add_topic("/tf", TFMESSAGE, &tfmessage_schema()).unwrap();
    let pc = w
        .add_topic("/points", POINTCLOUD2, &pointcloud2_schema())
        .unwrap();
    for i in 0..5 {
        w.write(tf, i, &TfMessage::default().encode()).unwrap();
    }
    w.write(pc, 6, &cloud("map", S, 2)).unwrap();
    w.write(pc, 7, &bad).unwrap();
    w.finish().unwrap();
    let err = ingest_file(&p, &IngestMcapParams::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with(
            "topic \"/points\", message 1 (message 6 of the file): cannot decode PointCloud2:"
        ),
        "{err}"
    );
    assert!(
        err.ends_with(&format!("(max_bad_messages = 0): {}", p.display())),
        "{err}"
    );
}

#[test]
fn a_recording_cut_off_before_its_footer_is_read_as_far_as_it_is_whole() {
    let d = tempfile::tempdir().unwrap();
    let full = d.path().join("full.mcap");
    // Every message in its own chunk would need a chunk-size option: an unchunked file lets
    // a cut fall between any two messages.
    let mut w = Ros2Writer::create(&full, ChunkCompression::Unchunked).unwrap();
    let tf = w.add_topic("/tf", TFMESSAGE, &tfmessage_schema()).unwrap();
    let pc = w
        .add_topic("/points", POINTCLOUD2, &pointcloud2_schema())
        .unwrap();
    let tfm = TfMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp: Time::from_nanos(0),
                frame_id: "map".into(),
            },
            child_frame_id: "base_link".into(),
            translation: [0.0; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
        }],
    };
    w.write(tf, 0, &tfm.encode()).unwrap();
    for i in 0..6 {
        w.write(pc, i, &cloud("base_link", 0, 10 + i as usize))
            .unwrap();
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let (whole, _) = ingest_file(&full, &IngestMcapParams::default(), |_| {}).unwrap();
    assert_eq!(whole.len(), (10..16).sum::<usize>());
    let cut = d.path().join("cut.mcap");
    let mut frames_seen = Vec::new();
    for at in (200..bytes.len())
        .step_by(97)
        .chain([bytes.len() - 1, bytes.len() - 9])
    {
        std::fs::write(&cut, &bytes[..at]).unwrap();
        let mut warnings = Vec::new();
        match ingest_file(&cut, &IngestMcapParams::default(), |w| warnings.push(w)) {
            Ok((c, _)) => {
                // A prefix of the whole recording's frames, every point as in the whole.
                let n = c.frame.iter().max().map_or(0, |f| f + 1) as usize;
                let k: usize = (10..10 + n).sum();
                assert_eq!(c.x, whole.x[..k], "cut at {at}");
                assert_eq!(warnings.len(), 1, "cut at {at}: {warnings:?}");
                assert!(
                    warnings[0].contains("inside a record or before its footer"),
                    "{warnings:?}"
                );
                let meta: serde_json::Value = serde_json::from_str(&c.metadata["cloud"]).unwrap();
                assert!(meta["cut_off"].as_str().unwrap().contains("were read"));
                frames_seen.push(n);
            }
            Err(e) => {
                let e = e.to_string();
                assert!(
                    e.contains("no sensor_msgs/msg/PointCloud2"),
                    "cut at {at}: {e}"
                );
            }
        }
    }
    // Cuts fell after each of the clouds, and one after the last.
    assert!(
        frames_seen.contains(&1) && frames_seen.contains(&6),
        "{frames_seen:?}"
    );
    // Shorter than the magic: not MCAP at all.
    std::fs::write(&cut, &bytes[..5]).unwrap();
    let e = ingest_file(&cut, &IngestMcapParams::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("the file is 5 bytes, shorter than the MCAP magic"),
        "{e}"
    );
}

#[test]
fn the_streamed_file_is_the_in_memory_cloud() {
    let d = tempfile::tempdir().unwrap();
    let p = recording(d.path());
    let par = params(OnMissingTf::Skip);
    let out = d.path().join("cloud.parquet");
    // What the stage writes, read back, with its run summary.
    let streamed = |src: &Path, par: &IngestMcapParams| {
        let r = ingest_to_parquet(
            src,
            par,
            &out,
            |_| {},
            &pipeline::progress::Progress::hidden(),
        )
        .unwrap();
        (read_parquet(&out).unwrap(), r)
    };
    assert_eq!(streamed(&p, &par), ingest_file(&p, &par, |_| {}).unwrap());
    // With a crop box too, over the shared recordings' multi-frame files.
    let ext = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/external/mcap/derived/office1_frames6_tfchain_ps32_zstd.mcap");
    let (all, _) = ingest_file(&ext, &IngestMcapParams::default(), |_| {}).unwrap();
    let lo = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min) - 1.0;
    let hi = |v: &[f64]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max) + 1.0;
    // The lower half in x, every y and z.
    let mid = (lo(&all.x) + hi(&all.x)) / 2.0;
    let par = IngestMcapParams {
        crop: Some(stages::ingest_mcap::CropBox {
            min_m: [lo(&all.x), lo(&all.y), lo(&all.z)],
            max_m: [mid, hi(&all.y), hi(&all.z)],
        }),
        ..IngestMcapParams::default()
    };
    let (mem, report) = ingest_file(&ext, &par, |_| {}).unwrap();
    assert_eq!(streamed(&ext, &par), (mem, report.clone()));
    assert!(report["cropped_points"].as_u64().unwrap() > 0);
}
