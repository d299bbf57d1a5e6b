//! The ingest stage against every file in `../shared/external/mcap/`: real recordings, real
//! points in newly written containers, and synthetic rooms, checked against their
//! `*.truth.json` (point counts, per-frame poses, bounds, occupied voxels); and the rosbag2
//! files that hold no point cloud or a wrong encoding, which must fail clearly.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use stages::ingest_mcap::{IngestMcapParams, ingest_file};

fn external() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/external/mcap");
    assert!(
        p.is_dir(),
        "the shared test data is missing: {} (CI lays shared/ beside the clone)",
        p.display()
    );
    p
}

fn truth(mcap: &Path) -> serde_json::Value {
    let t = mcap.with_extension("truth.json");
    serde_json::from_slice(&std::fs::read(&t).unwrap()).unwrap()
}

fn check_against_truth(rel: &str) {
    let path = external().join(rel);
    let t = truth(&path);
    let mut warnings = Vec::new();
    let (cloud, _) =
        ingest_file(&path, &IngestMcapParams::default(), |w| warnings.push(w)).unwrap();
    assert!(warnings.is_empty(), "{rel}: {warnings:?}");
    assert_eq!(
        cloud.len() as u64,
        t["total_valid_points"].as_u64().unwrap(),
        "{rel}: point count"
    );
    let meta: serde_json::Value = serde_json::from_str(&cloud.metadata["cloud"]).unwrap();
    let frames = meta["frames"].as_array().unwrap();
    let tf = t["frames"].as_array().unwrap();
    assert_eq!(frames.len(), tf.len(), "{rel}: frame count");
    for (i, (ours, theirs)) in frames.iter().zip(tf).enumerate() {
        assert_eq!(ours["frame_id"], theirs["frame_id"], "{rel} frame {i}");
        assert_eq!(
            ours["stamp_ns"].as_i64(),
            theirs["stamp_ns"].as_i64(),
            "{rel} frame {i}"
        );
        assert_eq!(ours["points"], theirs["points"], "{rel} frame {i}");
        assert_eq!(
            ours["valid_points"], theirs["valid_points"],
            "{rel} frame {i}"
        );
        assert_eq!(ours["height"], theirs["height"], "{rel} frame {i}");
        for r in 0..4 {
            for c in 0..4 {
                let a = ours["target_from_cloud"][r][c].as_f64().unwrap();
                let b = theirs["T_map_cloud"][r][c].as_f64().unwrap();
                assert!(
                    (a - b).abs() < 1e-9,
                    "{rel} frame {i}: T[{r}][{c}] = {a}, truth {b}"
                );
            }
        }
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let mut voxels = BTreeSet::new();
    for i in 0..cloud.len() {
        let p = [cloud.x[i], cloud.y[i], cloud.z[i]];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
        voxels.insert((
            (p[0] / 0.1).floor() as i64,
            (p[1] / 0.1).floor() as i64,
            (p[2] / 0.1).floor() as i64,
        ));
    }
    for a in 0..3 {
        assert!(
            (lo[a] - t["bbox_min"][a].as_f64().unwrap()).abs() < 1e-6,
            "{rel}: bbox_min {lo:?}"
        );
        assert!(
            (hi[a] - t["bbox_max"][a].as_f64().unwrap()).abs() < 1e-6,
            "{rel}: bbox_max {hi:?}"
        );
    }
    let expect = t["occupied_voxels"].as_u64().unwrap();
    // The truth notes that points exactly on a voxel boundary may flip with other rounding.
    let got = voxels.len() as u64;
    assert_eq!(got, expect, "{rel}: occupied voxels");
}

#[test]
fn office_map_rgb_zstd() {
    check_against_truth("derived/office1_map_ps16_rgb_zstd.mcap");
}

#[test]
fn office_kinect_organized_nan_lz4() {
    check_against_truth("derived/office1_kinect_organized_ps32_lz4.mcap");
}

#[test]
fn office_six_frames_through_a_tf_chain() {
    check_against_truth("derived/office1_frames6_tfchain_ps32_zstd.mcap");
}

#[test]
fn pcl_grabber_rgba_lz4() {
    check_against_truth("derived/pcl_grabber_seq3_tfchain_ps16_lz4.mcap");
}

#[test]
fn five_people() {
    check_against_truth("derived/five_people_map_ps16_rgb_zstd.mcap");
}

#[test]
fn synthetic_room_frames_with_normals() {
    check_against_truth("synthetic/synthetic_room_frames8_ps48_zstd.mcap");
    let (cloud, _) = ingest_file(
        &external().join("synthetic/synthetic_room_frames8_ps48_zstd.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap();
    let n = cloud.normals.as_ref().expect("normals carried through");
    assert!(cloud.intensity.is_some() && cloud.rgb.is_some());
    for v in n.iter().take(1000) {
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        assert!(
            (len - 1.0).abs() < 1e-3,
            "normal rotated into the map frame keeps unit length"
        );
    }
}

#[test]
fn synthetic_room_unchunked() {
    check_against_truth("synthetic/synthetic_room_map_ps12_nochunk.mcap");
}

#[test]
fn colours_are_unpacked() {
    let (cloud, _) = ingest_file(
        &external().join("derived/office1_map_ps16_rgb_zstd.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap();
    let rgb = cloud.rgb.unwrap();
    let distinct: BTreeSet<[u8; 3]> = rgb.iter().copied().collect();
    assert!(
        distinct.len() > 1000,
        "a real office has many colours, got {}",
        distinct.len()
    );
}

#[test]
fn ouster_organized_with_padding_and_no_returns() {
    let path = external().join("derived/ouster_os1_64_ros2.mcap");
    // No map frame in this recording: the root is os1_sensor.
    let err = ingest_file(&path, &IngestMcapParams::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no TF path from frame \"os1_lidar\" to \"map\""),
        "{err}"
    );
    assert!(err.contains("ouster_os1_64_ros2.mcap"), "{err}");
    let p = IngestMcapParams {
        target_frame: "os1_sensor".into(),
        ..IngestMcapParams::default()
    };
    let (cloud, _) = ingest_file(&path, &p, |_| {}).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&cloud.metadata["cloud"]).unwrap();
    let frames = meta["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 2);
    for f in frames {
        assert_eq!(f["points"], 64 * 2048);
        assert_eq!(f["height"], 64);
        let valid = f["valid_points"].as_u64().unwrap();
        // About 65 % are (0,0,0) no-returns, dropped although is_dense = true.
        assert!(valid > 30_000 && valid < 60_000, "{valid}");
        // os1_sensor → os1_lidar is a half-turn about z (quaternion w = 0).
        let t = &f["target_from_cloud"];
        assert!(
            (t[0][0].as_f64().unwrap() + 1.0).abs() < 1e-9
                && (t[1][1].as_f64().unwrap() + 1.0).abs() < 1e-9
        );
    }
    assert!(cloud.intensity.is_some());
    assert!((0..cloud.len()).all(|i| cloud.x[i] != 0.0 || cloud.y[i] != 0.0 || cloud.z[i] != 0.0));
    // Taking the clouds as already in the target frame is an explicit choice with a warning.
    let p = IngestMcapParams {
        assume_target_frame: true,
        ..IngestMcapParams::default()
    };
    let mut w = Vec::new();
    ingest_file(&path, &p, |m| w.push(m)).unwrap();
    assert!(
        w.iter()
            .any(|m| m.contains("no TF path to \"map\"; taken as already in it")),
        "{w:?}"
    );
}

#[test]
fn ros1_encoding_is_refused_by_name() {
    let path = external().join("real/pointcloudset_ouster_os1_ros1.mcap");
    let err = ingest_file(&path, &IngestMcapParams::default(), |_| {})
        .unwrap_err()
        .to_string();
    // Its /tf_static comes first, in the same encoding.
    assert!(err.contains("topic \"/tf_static\", message 0"), "{err}");
    assert!(
        err.contains("message encoding \"ros1\" is not supported"),
        "{err}"
    );
    assert!(err.contains("pointcloudset_ouster_os1_ros1.mcap"), "{err}");
}

#[test]
fn rosbag2_files_without_point_clouds() {
    for f in [
        "talker.mcap",
        "cdr_test_0.mcap",
        "only_topics.mcap",
        "multiple_files_0.mcap",
        "wrong_rmw_test_0.mcap",
    ] {
        let path = external().join("real/rosbag2").join(f);
        let err = ingest_file(&path, &IngestMcapParams::default(), |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no sensor_msgs/msg/PointCloud2 messages to ingest"),
            "{f}: {err}"
        );
        assert!(err.contains(f), "{f}: {err}");
    }
    let err = ingest_file(
        &external().join("real/rosbag2/talker.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("/topic [std_msgs/msg/String"), "{err}");
}

#[test]
fn named_topics_must_exist_and_be_clouds() {
    let path = external().join("derived/office1_frames6_tfchain_ps32_zstd.mcap");
    let p = IngestMcapParams {
        topics: vec!["/nope".into()],
        ..IngestMcapParams::default()
    };
    let err = ingest_file(&path, &p, |_| {}).unwrap_err().to_string();
    assert!(err.contains("topic \"/nope\" is not in the file"), "{err}");
    let p = IngestMcapParams {
        topics: vec!["/tf".into()],
        ..IngestMcapParams::default()
    };
    let err = ingest_file(&path, &p, |_| {}).unwrap_err().to_string();
    assert!(err.contains("carries \"tf2_msgs/msg/TFMessage\""), "{err}");
}

#[test]
fn cut_files_are_read_as_far_as_they_are_whole_and_corrupt_ones_fail_cleanly() {
    let src =
        std::fs::read(external().join("derived/pcl_grabber_seq3_tfchain_ps16_lz4.mcap")).unwrap();
    let (whole, _) = ingest_file(
        &external().join("derived/pcl_grabber_seq3_tfchain_ps16_lz4.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cut.mcap");
    for cut in [0, 7] {
        std::fs::write(&p, &src[..cut]).unwrap();
        let err = ingest_file(&p, &IngestMcapParams::default(), |_| {})
            .unwrap_err()
            .to_string();
        assert!(err.contains("cut.mcap"), "cut {cut}: {err}");
        assert!(
            err.contains("shorter than the MCAP magic"),
            "cut {cut}: {err}"
        );
    }
    for cut in [
        8,
        100,
        src.len() / 3,
        src.len() / 2,
        src.len() - 9,
        src.len() - 1,
    ] {
        std::fs::write(&p, &src[..cut]).unwrap();
        let mut warnings = Vec::new();
        match ingest_file(&p, &IngestMcapParams::default(), |w| warnings.push(w)) {
            // What was read is the whole file's first frames.
            Ok((c, _)) => {
                assert_eq!(c.x, whole.x[..c.len()], "cut {cut}");
                assert!(
                    warnings.iter().any(|w| w.contains("before its footer")),
                    "cut {cut}: {warnings:?}"
                );
            }
            Err(e) => {
                let err = e.to_string();
                assert!(err.contains("cut.mcap"), "cut {cut}: {err}");
                assert!(err.contains("no sensor_msgs"), "cut {cut}: {err}");
            }
        }
    }
    // Cut in the summary: every frame is there.
    std::fs::write(&p, &src[..src.len() - 1]).unwrap();
    assert_eq!(
        ingest_file(&p, &IngestMcapParams::default(), |_| {})
            .unwrap()
            .0
            .len(),
        whole.len()
    );
    // Flip bytes inside the first chunk: the chunk CRC (or decompression) catches it.
    let mut bad = src.clone();
    for b in &mut bad[2000..2010] {
        *b ^= 0x5A;
    }
    std::fs::write(&p, &bad).unwrap();
    let err = ingest_file(&p, &IngestMcapParams::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("invalid MCAP"), "{err}");
}

#[test]
fn fuzz_regressions_fail_fast_without_huge_allocations() {
    // Found by `cargo fuzz run mcap_ingest`: a schema string whose length field claims
    // 3.6 GB made the mcap crate's record parser allocate it; and a slow unit.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz");
    for f in ["oom_string_length.mcap", "slow_unit.mcap"] {
        let t0 = std::time::Instant::now();
        let r = ingest_file(&dir.join(f), &IngestMcapParams::default(), |_| {});
        assert!(r.is_err(), "{f}");
        assert!(t0.elapsed().as_secs() < 5, "{f}: {:?}", t0.elapsed());
    }
}
