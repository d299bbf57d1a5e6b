//! The scan formats real scans come in (issue 47, item 1): PLY, PCD, LAS/LAZ, NPY/NPZ read
//! exactly as independent writers wrote them (plyfile, pypcd4 and a hand-written PCD writer,
//! laspy with lazrs, numpy; `tests/python/scan_formats.py`), the real PCL files in
//! `../shared/external`, units, up axes and transforms, clear errors, and a scan bigger than
//! the run's memory budget streamed through a pipeline.
#![allow(clippy::unwrap_used)]

mod common;

use std::ffi::OsStr;
use std::io::Write;
use std::path::{Path, PathBuf};

use common::{job_outputs, python_run, text};
use pipeline::progress::Progress;
use stages::core::formats::cloud::{Values, read_parquet};
use stages::ingest_scan::{IngestScanParams, Units, UpAxis, ingest_to_parquet, read_scan};

fn shared(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/external")
        .join(rel)
}

#[test]
fn every_format_reads_exactly_what_an_independent_writer_wrote() {
    let d = tempfile::tempdir().unwrap();
    python_run(
        "scan_formats.py",
        &[OsStr::new("write"), d.path().as_os_str()],
    );
    let mut n = 0;
    for e in std::fs::read_dir(d.path()).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".truth.npy") {
            continue;
        }
        let mut params = IngestScanParams::default();
        if name == "npy_six.npy" {
            params.columns = ["x", "y", "z", "red", "green", "blue"]
                .map(String::from)
                .to_vec();
        }
        let out = d.path().join(format!(
            "{}.parquet",
            p.file_stem().unwrap().to_string_lossy()
        ));
        ingest_to_parquet(&p, &params, &out, u64::MAX, &Progress::hidden())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        n += 1;
    }
    assert_eq!(n, 19, "every file the writer made was read");
    let said = python_run(
        "scan_formats.py",
        &[OsStr::new("check"), d.path().as_os_str()],
    );
    let v: serde_json::Value = serde_json::from_str(said.trim()).unwrap();
    assert_eq!(v["checked"].as_array().unwrap().len(), 19, "{said}");
}

#[test]
fn the_real_pcl_files_read_with_their_no_returns_dropped() {
    // (file, points, valid points: the counts ../shared/external/README.md gives)
    for (f, points, valid, cols) in [
        ("office1.pcd", 307_200, 254_456, "rgb"),
        ("five_people.pcd", 307_200, 239_075, "rgb"),
        ("sac_plane_test.pcd", 3_283, 3_283, "normals"),
        ("colored_cloud.pcd", 1_000, 1_000, "rgb+normals"),
        ("cube.ply", 24, 24, "normals"),
    ] {
        let c = read_scan(
            &shared(&format!("pointclouds/pcl/{f}")),
            &IngestScanParams::default(),
        )
        .unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(c.len(), valid, "{f}");
        let meta: serde_json::Value = serde_json::from_str(&c.metadata["cloud"]).unwrap();
        assert_eq!(meta["read_points"], points, "{f}");
        assert_eq!(meta["non_finite_points"], points - valid, "{f}");
        assert_eq!(c.rgb.is_some(), cols.contains("rgb"), "{f}");
        // cube.ply is a mesh without normals: they come from its faces.
        assert_eq!(c.normals.is_some(), cols.contains("normals"), "{f}");
    }
    // The cube's faces give each corner vertex a unit normal pointing out of the cube
    // (24 vertices: each corner once per face, so each normal is its face's).
    let c = read_scan(
        &shared("pointclouds/pcl/cube.ply"),
        &IngestScanParams::default(),
    )
    .unwrap();
    let (cx, cy, cz) = (
        c.x.iter().sum::<f64>() / 24.0,
        c.y.iter().sum::<f64>() / 24.0,
        c.z.iter().sum::<f64>() / 24.0,
    );
    for (i, n) in c.normals.as_ref().unwrap().iter().enumerate() {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-6, "vertex {i}: |n| = {len}");
        let out = (c.x[i] - cx) * f64::from(n[0])
            + (c.y[i] - cy) * f64::from(n[1])
            + (c.z[i] - cz) * f64::from(n[2]);
        assert!(out > 0.0, "vertex {i}'s normal points into the cube");
    }
    // The PCD's curvature field is carried as an extra column.
    let c = read_scan(
        &shared("pointclouds/pcl/sac_plane_test.pcd"),
        &IngestScanParams::default(),
    )
    .unwrap();
    assert_eq!(c.extra.len(), 1);
    assert_eq!(c.extra[0].name, "curvature");
    assert!(matches!(c.extra[0].values, Values::F32(_)));
}

/// A little ASCII PLY with one point and a normal.
fn one_point(dir: &Path) -> PathBuf {
    let p = dir.join("one.ply");
    std::fs::write(
        &p,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
         property float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n\
         100 200 300 0 1 0\n0 0 0 0 0 1\n",
    )
    .unwrap();
    p
}

#[test]
fn units_up_axis_and_transform_compose() {
    let d = tempfile::tempdir().unwrap();
    let p = one_point(d.path());
    let params = IngestScanParams {
        units: Units::Cm,
        up_axis: UpAxis::PlusY,
        // A quarter turn about z, then 10 m along x.
        transform: Some([
            [0.0, -1.0, 0.0, 10.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]),
        ..IngestScanParams::default()
    };
    let c = read_scan(&p, &params).unwrap();
    // cm → (1, 2, 3) m; +y up → (1, −3, 2); the turn → (3, 1, 2); + 10 m x → (13, 1, 2).
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    assert!(
        close(c.x[0], 13.0) && close(c.y[0], 1.0) && close(c.z[0], 2.0),
        "{c:?}"
    );
    // The normal (0, 1, 0) was "up" in the file: it is up now.
    assert_eq!(c.normals.as_ref().unwrap()[0], [0.0, 0.0, 1.0]);
    // The same file in metres with z up is left alone.
    let c = read_scan(&p, &IngestScanParams::default()).unwrap();
    assert_eq!((c.x[0], c.y[0], c.z[0]), (100.0, 200.0, 300.0));
}

#[test]
fn bad_scans_get_errors_that_say_what_is_wrong() {
    let d = tempfile::tempdir().unwrap();
    let cases: &[(&str, &[u8], &str)] = &[
        ("a.ply", b"plx\n", "not a PLY file"),
        (
            "b.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0",
            "cut short",
        ),
        (
            "c.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            "no \"z\" field",
        ),
        (
            "d.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 zebra\n",
            "\"zebra\" is not a float32",
        ),
        (
            "e.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
            "face 0 names vertex 7, but there are 3 vertices",
        ),
        (
            "f.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
            "3 FIELDS, 2 SIZE",
        ),
        (
            "g.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n",
            "the header says 2 points",
        ),
        (
            "h.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\nnan nan nan\n",
            "the scan is empty",
        ),
        ("i.npy", b"\x93NUMPY\x01\x00\x40\x00{'descr': '<f4',", "cut short"),
        ("j.npz", b"PK not really", "not a .npz"),
        ("k.las", b"LASF but not", "not a readable LAS/LAZ file"),
        ("l.xyz", b"1 2 3\n", "names no scan format"),
    ];
    for (name, bytes, want) in cases {
        let p = d.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = read_scan(&p, &IngestScanParams::default())
            .err()
            .unwrap_or_else(|| panic!("{name} was accepted"))
            .to_string();
        assert!(e.contains(want), "{name}: {e}");
        assert!(e.contains(name), "{name}: the error names the file: {e}");
    }
}

/// A binary PLY of `n` vertices (x, y, z float32, red/green/blue uchar, label ushort).
fn big_ply(path: &Path, n: u32) {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n\
         property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
         property uchar blue\nproperty ushort label\nend_header\n"
    )
    .unwrap();
    for i in 0..n {
        let (x, y, z) = (
            (i % 1000) as f32 * 0.01,
            (i / 1000 % 1000) as f32 * 0.01,
            (i / 1_000_000) as f32 * 0.1,
        );
        for v in [x, y, z] {
            f.write_all(&v.to_le_bytes()).unwrap();
        }
        f.write_all(&[(i % 256) as u8, 7, 9]).unwrap();
        f.write_all(&((i % 40) as u16).to_le_bytes()).unwrap();
    }
    f.flush().unwrap();
}

#[test]
fn a_scan_larger_than_the_memory_budget_streams_through_a_pipeline() {
    let d = tempfile::tempdir().unwrap();
    let scans = d.path().join("scans");
    std::fs::create_dir(&scans).unwrap();
    let n = 5_000_000u32;
    let ply = scans.join("big.ply");
    big_ply(&ply, n);
    let file_mb = std::fs::metadata(&ply).unwrap().len() as f64 / 1048576.0;
    std::fs::write(
        d.path().join("p.toml"),
        r#"version = 1
name = "big"
[resources]
memory_mb = 64
[dataset.scenes.rooms]
glob = "scans/*.ply"
[stages.clouds]
kind = "ingest_scan"
inputs = { scan = "dataset.scenes" }
"#,
    )
    .unwrap();
    let out = std::process::Command::new("/usr/bin/time")
        .args(["-f", "peak_rss_kb=%M"])
        .arg(env!("CARGO_BIN_EXE_affmap-e2e"))
        .args(["run", "p.toml", "--quiet", "--json"])
        .current_dir(d.path())
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert!(out.status.success(), "{}{err}", text(&out.stdout));
    let peak_mb = err
        .lines()
        .find_map(|l| l.strip_prefix("peak_rss_kb="))
        .unwrap()
        .trim()
        .parse::<f64>()
        .unwrap()
        / 1024.0;
    // The whole cloud in memory would be 33 bytes a point (f64 x/y/z, u32 frame, rgb, u16).
    let held_mb = f64::from(n) * 33.0 / 1048576.0;
    eprintln!("file {file_mb:.0} MiB, whole cloud {held_mb:.0} MiB, peak RSS {peak_mb:.0} MiB");
    assert!(file_mb > 64.0, "the file is bigger than the budget");
    assert!(
        peak_mb < file_mb * 0.75,
        "peak RSS {peak_mb:.0} MiB, file {file_mb:.0} MiB: it was not streamed"
    );
    // Everything arrived.
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let cloud = job_outputs(d.path(), &v, "clouds", "cloud")["rooms.big"].join("cloud.parquet");
    let c = read_parquet(&cloud).unwrap();
    assert_eq!(c.len(), n as usize);
    assert_eq!(c.extra[0].name, "label");
    assert_eq!(
        c.extra[0].values.f64_at(n as usize - 1),
        f64::from((n - 1) % 40)
    );
}
