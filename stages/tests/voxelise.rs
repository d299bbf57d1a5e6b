//! Voxelise: occupancy against the shared truth, floor levelling, normals on planes and boxes,
//! and the grid artefact round trip.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use nalgebra::{Rotation3, Vector3};
use stages::core::formats::cloud::SceneCloud;
use stages::core::formats::grid::Grid;
use stages::ingest_mcap::{IngestMcapParams, ingest_file};
use stages::voxelise::{VoxeliseParams, point_normals, voxelise};

fn external(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/external/mcap")
        .join(rel)
}

fn office() -> SceneCloud {
    ingest_file(
        &external("derived/office1_map_ps16_rgb_zstd.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap()
    .0
}

#[test]
fn office_occupied_voxels_match_the_truth() {
    let p = VoxeliseParams {
        min_points_per_voxel: 1,
        floor_alignment: false,
        margin_m: 0.0,
        ..VoxeliseParams::default()
    };
    let g = voxelise(&office(), &p).unwrap();
    assert_eq!(g.occupied.iter().filter(|o| **o).count(), 4925);
    // The origin is a multiple of the voxel size, so indices are floor(p / 0.1) + constant.
    for a in 0..3 {
        let k = g.meta.origin_m[a] / 0.1;
        assert!((k - k.round()).abs() < 1e-9, "origin {:?}", g.meta.origin_m);
    }
    // Every voxel's DT is 0 where occupied and positive elsewhere.
    for k in 0..g.len() {
        assert_eq!(g.occupied[k], g.dt[k] == 0.0);
    }
    // Round trip through grid.arrow.
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("grid.arrow");
    g.write(&f).unwrap();
    let back = Grid::read(&f).unwrap();
    assert_eq!(back.meta, g.meta);
    assert!(back == g, "grid.arrow does not round-trip");
}

#[test]
fn a_tilted_room_comes_out_level() {
    let mut c = office();
    // Tilt the (level) office by 5° about x and 2° about y, and lift it by 0.7 m.
    let r = Rotation3::from_euler_angles(5f64.to_radians(), 2f64.to_radians(), 0.3);
    for i in 0..c.len() {
        let v = r * Vector3::new(c.x[i], c.y[i], c.z[i]);
        c.x[i] = v.x;
        c.y[i] = v.y;
        c.z[i] = v.z + 0.7;
    }
    let g = voxelise(&c, &VoxeliseParams::default()).unwrap();
    let tilt = g.meta.info["floor"]["tilt_deg"].as_f64().unwrap();
    assert!((tilt - 5.38).abs() < 0.5, "tilt {tilt}");
    let m = g.aligned_from_map();
    // Aligned floor points: regress z on x and y; the slope must vanish and z be ≈ 0.
    let mut rows = Vec::new();
    for i in 0..c.len() {
        let q = m * nalgebra::Vector4::new(c.x[i], c.y[i], c.z[i], 1.0);
        if q.z.abs() < 0.05 {
            rows.push([q.x, q.y, q.z]);
        }
    }
    assert!(rows.len() > 5_000, "{} floor points", rows.len());
    let n = rows.len() as f64;
    let mean = |k: usize| rows.iter().map(|r| r[k]).sum::<f64>() / n;
    let (mx, my, mz) = (mean(0), mean(1), mean(2));
    let cov = |a: usize, b: usize, ma: f64, mb: f64| {
        rows.iter().map(|r| (r[a] - ma) * (r[b] - mb)).sum::<f64>() / n
    };
    let (sxx, syy, sxy, sxz, syz) = (
        cov(0, 0, mx, mx),
        cov(1, 1, my, my),
        cov(0, 1, mx, my),
        cov(0, 2, mx, mz),
        cov(1, 2, my, mz),
    );
    let det = sxx * syy - sxy * sxy;
    let bx = (sxz * syy - syz * sxy) / det;
    let by = (syz * sxx - sxz * sxy) / det;
    // This real floor is uneven by ±5 cm (see the data README): level to within 0.6°.
    assert!(bx.abs() < 0.0105 && by.abs() < 0.0105, "slopes {bx} {by}");
    assert!(mz.abs() < 0.02, "floor at z = {mz}");
    // The floor voxels sit in one layer: the one containing z = 0.
    let iz0 = ((0.0 - g.meta.origin_m[2]) / g.meta.voxel_size_m).floor() as usize;
    let [nx, ny, nz] = g.meta.dims;
    let layer = |iz: usize| {
        (0..nx)
            .flat_map(|x| (0..ny).map(move |y| (x, y)))
            .filter(|(x, y)| g.occupied[(x * ny + y) * nz + iz])
            .count()
    };
    assert!(
        layer(iz0) > 3 * layer(iz0 + 1),
        "{} vs {}",
        layer(iz0),
        layer(iz0 + 1)
    );
    // The floor is horizontal surface.
    let h0 = (0..nx)
        .flat_map(|x| (0..ny).map(move |y| (x, y)))
        .filter(|(x, y)| g.horizontal[(x * ny + y) * nz + iz0])
        .count();
    assert!(
        h0 as f64 > 0.7 * layer(iz0) as f64,
        "{h0} of {}",
        layer(iz0)
    );
}

fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let la = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let lb = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
    (d / (la * lb)).clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn normals_on_a_plane_and_a_box_are_within_3_degrees() {
    let mut rng = stages::core::rng::Rng::new(4);
    // A tilted plane through the origin, with 2 mm noise.
    let n_true = Vector3::new(0.2, -0.1, 1.0).normalize();
    let (u, v) = (
        Vector3::new(1.0, 0.0, -0.2).normalize(),
        n_true.cross(&Vector3::new(1.0, 0.0, -0.2).normalize()),
    );
    let pts: Vec<[f64; 3]> = (0..20_000)
        .map(|_| {
            let q =
                u * rng.range(-1.0, 1.0) + v * rng.range(-1.0, 1.0) + n_true * 0.002 * rng.normal();
            [q.x, q.y, q.z]
        })
        .collect();
    let ns = point_normals(&pts, 0.04, &|_, p| {
        [p[0] + n_true.x, p[1] + n_true.y, p[2] + n_true.z]
    });
    let worst = ns
        .iter()
        .filter(|n| n.iter().any(|x| *x != 0.0))
        .map(|n| angle_deg(*n, [n_true.x, n_true.y, n_true.z]))
        .fold(0.0, f64::max);
    assert!(worst < 3.0, "plane: worst {worst}°");
    assert!(ns.iter().filter(|n| n.iter().any(|x| *x != 0.0)).count() > 19_000);
    // A 1 m box, oriented outwards; points near edges (within 0.15 m) are excluded.
    let mut pts = Vec::new();
    let mut faces = Vec::new();
    for axis in 0..3 {
        for side in [-0.5, 0.5] {
            for _ in 0..6000 {
                let mut q = [
                    rng.range(-0.5, 0.5),
                    rng.range(-0.5, 0.5),
                    rng.range(-0.5, 0.5),
                ];
                q[axis] = side;
                let mut n = [0.0; 3];
                n[axis] = side * 2.0;
                pts.push(q);
                faces.push((n, q));
            }
        }
    }
    let ns = point_normals(&pts, 0.04, &|_, p| [p[0] * 3.0, p[1] * 3.0, p[2] * 3.0]);
    let mut checked = 0;
    for (n, (truth, q)) in ns.iter().zip(&faces) {
        let near_edge = (0..3).filter(|a| (q[*a].abs() - 0.5).abs() < 0.15).count() > 1;
        if near_edge {
            continue;
        }
        assert!(
            angle_deg(*n, *truth) < 3.0,
            "box: {n:?} vs {truth:?} at {q:?}"
        );
        checked += 1;
    }
    assert!(checked > 10_000);
}

#[test]
fn empty_and_non_finite_clouds_are_errors() {
    assert!(
        voxelise(&SceneCloud::default(), &VoxeliseParams::default())
            .unwrap_err()
            .contains("empty")
    );
    let c = SceneCloud {
        x: vec![f64::NAN],
        y: vec![0.0],
        z: vec![0.0],
        frame: vec![0],
        ..SceneCloud::default()
    };
    assert!(
        voxelise(&c, &VoxeliseParams::default())
            .unwrap_err()
            .contains("non-finite")
    );
}

#[test]
fn a_tilted_synthetic_room_comes_out_exactly_level() {
    use stages::synth_scenes::camera::CameraParams;
    let dir = tempfile::tempdir().unwrap();
    let p = stages::synth_scenes::SynthParams {
        rooms: 1,
        seed: 3,
        room_kinds: vec![stages::core::formats::rooms::RoomKind::LivingRoom],
        room_size_m: [4.0, 4.5],
        camera: CameraParams {
            downsample: 8,
            noise: false,
            dropout: 0.0,
            ..CameraParams::default()
        },
        compression: stages::synth_scenes::CompressionParam::Lz4,
        write_map_cloud: false,
        realism: None,
    };
    let out = stages::synth_scenes::OutDirs {
        scans: dir.path().join("scans"),
        maps: dir.path().join("maps"),
        labels: dir.path().to_path_buf(),
        objects: dir.path().to_path_buf(),
        rooms: dir.path().to_path_buf(),
    };
    std::fs::create_dir_all(&out.scans).unwrap();
    std::fs::create_dir_all(&out.maps).unwrap();
    stages::synth_scenes::generate_dataset(&p, &out, &|| {}).unwrap();
    let (mut c, _) = ingest_file(
        &out.scans.join("room_000.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap();
    let g0 = voxelise(&c, &VoxeliseParams::default()).unwrap();
    assert!(
        g0.meta.info["floor"]["tilt_deg"].as_f64().unwrap() < 0.01,
        "{}",
        g0.meta.info["floor"]
    );
    let r = Rotation3::from_euler_angles(0.0, 4f64.to_radians(), 0.0);
    for i in 0..c.len() {
        let v = r * Vector3::new(c.x[i], c.y[i], c.z[i]);
        c.x[i] = v.x;
        c.y[i] = v.y;
        c.z[i] = v.z - 0.4;
    }
    let g = voxelise(&c, &VoxeliseParams::default()).unwrap();
    let tilt = g.meta.info["floor"]["tilt_deg"].as_f64().unwrap();
    assert!((tilt - 4.0).abs() < 0.01, "tilt {tilt}");
    assert!((g.meta.info["floor"]["offset_m"].as_f64().unwrap().abs() - 0.4).abs() < 0.05);
}

#[test]
fn template_and_normal_surface_maps_agree_on_a_floor_and_a_wall() {
    // A 2 m × 2 m floor at z = 0 and a wall at x = 0, densely sampled.
    let mut c = SceneCloud::default();
    let mut push = |x: f64, y: f64, z: f64| {
        c.x.push(x);
        c.y.push(y);
        c.z.push(z);
        c.frame.push(0);
    };
    for i in 0..200 {
        for j in 0..200 {
            let (u, v) = (0.005 + f64::from(i) * 0.01, 0.005 + f64::from(j) * 0.01);
            push(u + 0.1, v, 0.0);
            push(0.0, u, v);
        }
    }
    for method in ["normals", "template"] {
        let p: VoxeliseParams = serde_json::from_value(serde_json::json!({
            "floor_alignment": false, "surface_method": method, "margin_m": 0.3
        }))
        .unwrap();
        let g = voxelise(&c, &p).unwrap();
        let at = |x: f64, y: f64, z: f64| {
            let v = g.voxel_of([x, y, z]).unwrap();
            g.index(v[0], v[1], v[2])
        };
        // Middle of the floor: horizontal; middle of the wall: vertical.
        assert!(
            g.horizontal[at(1.0, 1.0, 0.0)] && !g.vertical[at(1.0, 1.0, 0.0)],
            "{method}: floor"
        );
        assert!(
            g.vertical[at(0.0, 1.0, 1.0)] && !g.horizontal[at(0.0, 1.0, 1.0)],
            "{method}: wall"
        );
        // DT of OC_h: 1 m above the floor's middle, the nearest horizontal voxel is 1 m down.
        let k = at(1.0, 1.0, 1.0);
        assert!(
            (f64::from(g.dt_h[k]) - 1.0).abs() < 0.051,
            "{method}: dt_h {}",
            g.dt_h[k]
        );
        // And beyond the grid the DT grows with the distance to it.
        assert!(g.dt_at([1.0, 1.0, 9.0]) > g.dt_at([1.0, 1.0, 2.0]));
    }
}
