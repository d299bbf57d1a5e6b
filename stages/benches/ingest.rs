//! Ingest throughput: a large MCAP recording (organised 640×480 depth clouds with TF, zstd
//! chunks) read three ways — merely decompressing every chunk (the bar), the full ingest
//! (decode, register, merge), and the ingest plus writing the scene cloud Parquet.
//!
//! `cargo bench -p affmap-stages --bench ingest`; prints MB/s of file and points/s.
//!
//! `AFFMAP_INGEST_LONG_GB=2 cargo bench -p affmap-stages --bench ingest` instead writes a
//! recording of at least that many GB (uncompressed chunks, the same frames over and over,
//! kept in `target/ingest-long/long.mcap` for other runs) and ingests it once to a scene-cloud
//! file the way the stage does, printing the time and the peak RSS of the ingest alone — the
//! figure for bounded memory on long recordings.

#![allow(clippy::unwrap_used, clippy::print_stdout, missing_docs)]

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use stages::core::mcapio::{ChunkCompression, Ros2Writer, for_each_message};
use stages::core::rng::Rng;
use stages::core::ros::msgs::*;
use stages::ingest_mcap::{IngestMcapParams, ingest_file, ingest_to_parquet};
use stages::synth_scenes::camera::{self, CameraParams};

const FRAMES: usize = 60;

fn make_file(dir: &std::path::Path) -> (std::path::PathBuf, u64) {
    make_file_with(&dir.join("bench.mcap"), FRAMES, ChunkCompression::Zstd)
}

fn make_file_with(
    path: &std::path::Path,
    n_frames: usize,
    compression: ChunkCompression,
) -> (std::path::PathBuf, u64) {
    let room = stages::synth_scenes::room::generate(
        "bench",
        stages::core::formats::rooms::RoomKind::Office,
        [8.0, 8.0],
        &stages::synth_scenes::realism::Realism::TIDY,
        &mut Rng::new(1),
        0,
    );
    let cam = CameraParams {
        downsample: 1,
        ..CameraParams::default()
    };
    let caster = stages::core::raycast::Caster::new(&room);
    let frames = camera::trajectory(&room, &cam, 0, 0, &mut Rng::new(2));
    let path = path.to_path_buf();
    let mut w = Ros2Writer::create(&path, compression).unwrap();
    let tf = w.add_topic("/tf", TFMESSAGE, &tfmessage_schema()).unwrap();
    let pc = w
        .add_topic("/camera/depth/points", POINTCLOUD2, &pointcloud2_schema())
        .unwrap();
    let opt = camera::camera_from_optical();
    let mut points = 0u64;
    // Rendered once per distinct pose (a long recording repeats them).
    let mut rendered = std::collections::HashMap::new();
    for (k, f) in frames.iter().cycle().take(n_frames).enumerate() {
        let t = k as i64 * 100_000_000;
        let pose =
            camera::map_from_base(f.robot) * camera::base_from_camera(cam.height_m, f.pitch) * opt;
        let r = rendered
            .entry(k % frames.len())
            .or_insert_with(|| camera::render(&caster, &cam, &pose, k as u64));
        let tr = pose.translation.vector;
        let q = pose.rotation;
        let msg = TfMessage {
            transforms: vec![TransformStamped {
                header: Header {
                    stamp: Time::from_nanos(t),
                    frame_id: "map".into(),
                },
                child_frame_id: "cam".into(),
                translation: [tr.x, tr.y, tr.z],
                rotation: [q.i, q.j, q.k, q.w],
            }],
        };
        w.write(tf, t as u64, &msg.encode()).unwrap();
        let mut data = Vec::with_capacity(r.xyz.len() * 16);
        for (p, c) in r.xyz.iter().zip(&r.rgb) {
            points += u64::from(p[0].is_finite());
            for v in p {
                data.extend_from_slice(&v.to_le_bytes());
            }
            let packed = (u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2]);
            data.extend_from_slice(&packed.to_le_bytes());
        }
        let fields = ["x", "y", "z", "rgb"]
            .iter()
            .enumerate()
            .map(|(i, n)| PointField {
                name: (*n).into(),
                offset: 4 * i as u32,
                datatype: 7,
                count: 1,
            })
            .collect();
        let m = PointCloud2 {
            header: Header {
                stamp: Time::from_nanos(t),
                frame_id: "cam".into(),
            },
            height: r.rows,
            width: r.cols,
            fields,
            is_bigendian: false,
            point_step: 16,
            row_step: 16 * r.cols,
            data: std::borrow::Cow::Owned(data),
            is_dense: false,
        };
        w.write(pc, t as u64, &m.encode()).unwrap();
    }
    w.finish().unwrap();
    (path, points)
}

/// The long-recording measurement (see the module docs).
fn long(gb: f64) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/ingest-long");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("long.mcap");
    // One 640×480 frame of 16-byte points is 4.9 MB.
    let frames = (gb * 1e9 / (640.0 * 480.0 * 16.0)).ceil() as usize;
    let fresh = std::fs::metadata(&path).map_or(true, |m| (m.len() as f64) < gb * 1e9);
    if fresh {
        make_file_with(&path, frames, ChunkCompression::None);
    }
    let bytes = std::fs::metadata(&path).unwrap().len();
    let out = dir.join("cloud.parquet");
    let rss_before = stages::rss_mb();
    let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
    let t0 = Instant::now();
    let report = ingest_to_parquet(
        &path,
        &IngestMcapParams::default(),
        &out,
        |_| {},
        &pipeline::progress::Progress::hidden(),
    )
    .unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let peak = stages::peak_rss_mb();
    println!(
        "ingest of a long recording: {} ({:.2} GB, {} frames of 640×480, uncompressed chunks) \
         → {} ({:.2} GB): {} points in {secs:.1} s ({:.0} MB/s); RSS {rss_before:.0} MiB before, \
         peak {peak:.0} MiB during the ingest{}",
        path.display(),
        bytes as f64 / 1e9,
        report["frames"],
        out.display(),
        std::fs::metadata(&out).unwrap().len() as f64 / 1e9,
        report["points"],
        bytes as f64 / secs / 1e6,
        if reset {
            ""
        } else {
            " (the peak could not be reset: it includes writing the recording)"
        }
    );
}

fn bench(c: &mut Criterion) {
    if let Ok(gb) = std::env::var("AFFMAP_INGEST_LONG_GB") {
        long(gb.parse().expect("AFFMAP_INGEST_LONG_GB: a number of GB"));
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (path, points) = make_file(dir.path());
    let bytes = std::fs::metadata(&path).unwrap().len();
    let mut g = c.benchmark_group("ingest");
    g.sample_size(10).throughput(Throughput::Bytes(bytes));
    g.bench_function("decompress_only", |b| {
        b.iter(|| {
            for_each_message::<std::io::Error, _>(&path, |m| {
                black_box(m.data.len());
                Ok(())
            })
            .unwrap()
        })
    });
    let p = IngestMcapParams::default();
    g.bench_function("ingest", |b| {
        b.iter(|| black_box(ingest_file(&path, &p, |_| {}).unwrap()))
    });
    let out = dir.path().join("cloud.parquet");
    g.bench_function("ingest_and_write_parquet", |b| {
        b.iter(|| {
            ingest_to_parquet(
                &path,
                &p,
                &out,
                |_| {},
                &pipeline::progress::Progress::hidden(),
            )
            .unwrap()
        })
    });
    g.finish();
    // One explicit timing for the points/s figure.
    let t0 = Instant::now();
    let (cloud, _) = ingest_file(&path, &p, |_| {}).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    assert_eq!(cloud.len() as u64, points);
    println!(
        "ingest: {FRAMES} frames, {points} valid points, {:.1} MB file: {:.1} M points/s, {:.0} MB/s",
        bytes as f64 / 1e6,
        points as f64 / secs / 1e6,
        bytes as f64 / secs / 1e6
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
