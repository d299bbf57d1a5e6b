//! Synthetic rooms end to end at the library level: generate, scan into MCAP, ingest, and check
//! that the registered points lie on the room's solids (so the camera model, the TF chain and
//! its interpolation, and the ingest agree), that labels and objects are readable Parquet, and
//! that generation is deterministic.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::path::Path;

use parquet::file::reader::{FileReader as _, SerializedFileReader};
use stages::ingest_mcap::{IngestMcapParams, ingest_file};
use stages::synth_scenes::camera::CameraParams;
use stages::synth_scenes::{LABEL_COLUMNS, OutDirs, SynthParams, generate_dataset, rooms};

fn params(noise: bool) -> SynthParams {
    SynthParams {
        rooms: 4,
        seed: 11,
        room_kinds: stages::core::formats::rooms::RoomKind::ALL.to_vec(),
        room_size_m: [4.0, 5.5],
        camera: CameraParams {
            downsample: 16,
            noise,
            dropout: 0.0,
            ..CameraParams::default()
        },
        compression: stages::synth_scenes::CompressionParam::Zstd,
        write_map_cloud: true,
        realism: None,
    }
}

fn dirs(root: &Path) -> OutDirs {
    let d = OutDirs {
        scans: root.join("scans"),
        maps: root.join("maps"),
        labels: root.to_path_buf(),
        objects: root.to_path_buf(),
        rooms: root.to_path_buf(),
    };
    std::fs::create_dir_all(&d.scans).unwrap();
    std::fs::create_dir_all(&d.maps).unwrap();
    d
}

#[test]
fn scanned_points_lie_on_the_solids_after_registration() {
    let tmp = tempfile::tempdir().unwrap();
    let p = params(false);
    let summary = generate_dataset(&p, &dirs(tmp.path()), &|| {}).unwrap();
    assert_eq!(summary.rooms, 4);
    assert!(summary.labels >= 4, "{summary:?}");
    for room in rooms(&p) {
        let scan = tmp.path().join("scans").join(format!("{}.mcap", room.id));
        let (cloud, _) = ingest_file(&scan, &IngestMcapParams::default(), |_| {}).unwrap();
        assert!(cloud.len() > 2000, "{}: {} points", room.id, cloud.len());
        let mut far = 0;
        for i in (0..cloud.len()).step_by(7) {
            let q = [cloud.x[i], cloud.y[i], cloud.z[i]];
            let d = room.distance_to_solids(q);
            if d > 0.005 {
                far += 1;
            }
        }
        assert_eq!(far, 0, "{}: points off the surfaces", room.id);
        // The floor and some furniture top are seen.
        assert!(cloud.z.iter().filter(|z| z.abs() < 0.01).count() > 100);
        assert!(cloud.z.iter().any(|z| (0.3..1.0).contains(z)));
        // The registered map cloud, read the same way, matches the ingested scan exactly
        // up to float32 storage.
        let map = tmp.path().join("maps").join(format!("{}.mcap", room.id));
        let (mc, _) = ingest_file(&map, &IngestMcapParams::default(), |_| {}).unwrap();
        assert_eq!(mc.len(), cloud.len());
        for i in (0..mc.len()).step_by(97) {
            assert!((mc.x[i] - cloud.x[i]).abs() < 1e-4 && (mc.z[i] - cloud.z[i]).abs() < 1e-4);
        }
    }
}

#[test]
fn noisy_scans_stay_near_the_surfaces() {
    let tmp = tempfile::tempdir().unwrap();
    let mut p = params(true);
    p.rooms = 1;
    p.write_map_cloud = false;
    // Chunked but uncompressed MCAP this time.
    p.compression = stages::synth_scenes::CompressionParam::None;
    generate_dataset(&p, &dirs(tmp.path()), &|| {}).unwrap();
    let room = &rooms(&p)[0];
    let (cloud, _) = ingest_file(
        &tmp.path().join("scans/room_000.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap();
    let mut within = 0usize;
    let n = cloud.len();
    for i in 0..n {
        let q = [cloud.x[i], cloud.y[i], cloud.z[i]];
        let d = room.distance_to_solids(q);
        // 3 σ at the 4 m range limit plus quantisation.
        if d < 0.1 {
            within += 1;
        }
    }
    assert!(within as f64 > 0.995 * n as f64, "{within} of {n}");
}

#[test]
fn labels_and_objects_are_parquet_and_generation_is_deterministic() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let mut p = params(true);
    p.rooms = 2;
    generate_dataset(&p, &dirs(a.path()), &|| {}).unwrap();
    generate_dataset(&p, &dirs(b.path()), &|| {}).unwrap();
    for f in [
        "labels.parquet",
        "objects.parquet",
        "rooms.json",
        "scans/room_000.mcap",
        "scans/room_001.mcap",
        "maps/room_001.mcap",
    ] {
        assert_eq!(
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
            "{f}"
        );
    }
    let r =
        SerializedFileReader::new(std::fs::File::open(a.path().join("labels.parquet")).unwrap())
            .unwrap();
    let schema = r.metadata().file_metadata().schema_descr();
    let names: Vec<&str> = schema.columns().iter().map(|c| c.name()).collect();
    assert_eq!(names, LABEL_COLUMNS);
    let total: usize = rooms(&p).iter().map(|r| r.labels.len()).sum();
    assert_eq!(r.metadata().file_metadata().num_rows() as usize, total);
}
