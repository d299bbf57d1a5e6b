//! Featurise shards: every pose of the grid is written once, in chunked row groups, and the
//! values read back equal the per-pose reference computation.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use arrow::array::{Array, Float32Array, Int8Array, UInt8Array, UInt16Array, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use stages::core::affordance::Affordance;
use stages::core::pose::pose_cells;
use stages::core::skeleton::Placed;
use stages::featurise::features::{Lookup, NormalCube, pose_features};
use stages::featurise::stage::{FeaturiseParams, featurise_skeleton};
use stages::ingest_mcap::{IngestMcapParams, ingest_file};
use stages::voxelise::{VoxeliseParams, voxelise};

/// Row `i`'s normal values, dense (zeros where the sparse columns store none), checking the
/// positions ascend and the two lists pair up.
fn dense_normals(batch: &arrow::array::RecordBatch, i: usize, width: usize) -> Vec<i8> {
    use arrow::array::AsArray;
    use arrow::datatypes::{Int8Type, UInt16Type};
    let idx = batch
        .column_by_name("normal_index")
        .unwrap()
        .as_list::<i32>();
    let val = batch
        .column_by_name("normal_value")
        .unwrap()
        .as_list::<i32>();
    let (iv, vv) = (idx.value(i), val.value(i));
    let (iv, vv) = (
        iv.as_primitive::<UInt16Type>(),
        vv.as_primitive::<Int8Type>(),
    );
    assert_eq!(iv.len(), vv.len());
    let mut out = vec![0i8; width];
    let mut last = None;
    for (j, v) in iv.values().iter().zip(vv.values()) {
        assert!(last < Some(*j), "positions ascend");
        assert_ne!(*v, 0, "zeros are left out");
        last = Some(*j);
        out[*j as usize] = *v;
    }
    out
}

fn office_grid() -> stages::core::formats::grid::Grid {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/external/mcap/derived/office1_map_ps16_rgb_zstd.mcap");
    let (c, _) = ingest_file(&p, &IngestMcapParams::default(), |_| {}).unwrap();
    voxelise(&c, &VoxeliseParams::default()).unwrap()
}

#[test]
fn shards_hold_every_pose_once_and_match_the_reference() {
    let grid = office_grid();
    let params: FeaturiseParams = serde_json::from_value(serde_json::json!({
        "theta_steps": 8, "theta_step_rad": std::f64::consts::FRAC_PI_4, "xy_stride": 4, "chunk_poses": 1000,
        "normal_cube": { "size_m": 0.6, "cell_m": 0.2, "components": [0, 1, 2] }, "lookup": "trilinear"
    }))
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let s = Placed::builtin(Affordance::SITTING_WORKING).unwrap();
    let r = featurise_skeleton(&grid, &s, "office", &params, dir.path(), &|_| {}).unwrap();
    let expect = pose_cells(&grid, 4).unwrap().len() as u64 * 3 * 8;
    assert_eq!(r.poses, expect);
    let f = std::fs::File::open(dir.path().join("part-00000.parquet")).unwrap();
    let b = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
    assert_eq!(b.metadata().num_row_groups() as u64, expect.div_ceil(1000));
    let kv = b.metadata().file_metadata().key_value_metadata().unwrap();
    let bpp: serde_json::Value = serde_json::from_str(
        kv.iter()
            .find(|k| k.key == "affmap.bytes_per_pose")
            .unwrap()
            .value
            .as_ref()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(bpp["raw"], 2 * 4 + 1 + 2 + 16 + 60 + 15 + 81);
    assert!(bpp["encoded"].as_f64().unwrap() > 1.0);
    let cube = NormalCube {
        size_m: 0.6,
        cell_m: 0.2,
        components: vec![0, 1, 2],
        ..NormalCube::default()
    };
    let cells = cube.cell_centres();
    let mut seen = std::collections::BTreeSet::new();
    let mut rows = 0;
    for batch in b.build().unwrap() {
        let batch = batch.unwrap();
        let col = |n: &str| batch.column_by_name(n).unwrap().clone();
        let x = col("x_m");
        let x = x.as_any().downcast_ref::<Float32Array>().unwrap();
        let (y, z, t) = (col("y_m"), col("z_m"), col("theta_rad"));
        let (y, z, t) = (
            y.as_any().downcast_ref::<Float32Array>().unwrap(),
            z.as_any().downcast_ref::<Float32Array>().unwrap(),
            t.as_any().downcast_ref::<Float32Array>().unwrap(),
        );
        let (ix, iy, it) = (col("ix"), col("iy"), col("itheta"));
        let ix = ix.as_any().downcast_ref::<UInt32Array>().unwrap();
        let iy = iy.as_any().downcast_ref::<UInt32Array>().unwrap();
        let it = it.as_any().downcast_ref::<UInt16Array>().unwrap();
        let iz = col("iz");
        let iz = iz.as_any().downcast_ref::<Int8Array>().unwrap();
        for i in (0..batch.num_rows()).step_by(37) {
            assert!(seen.insert((ix.value(i), iy.value(i), iz.value(i), it.value(i))));
            let pose = [
                grid.meta.origin_m[0] + (f64::from(ix.value(i)) + 0.5) * 0.1,
                grid.meta.origin_m[1] + (f64::from(iy.value(i)) + 0.5) * 0.1,
                s.torso_height_m + f64::from(iz.value(i)) * 0.1,
                f64::from(it.value(i)) * std::f64::consts::FRAC_PI_4,
            ];
            assert!(
                (f64::from(x.value(i)) - pose[0]).abs() < 1e-5
                    && (f64::from(z.value(i)) - pose[2]).abs() < 1e-5
            );
            assert!(
                (f64::from(y.value(i)) - pose[1]).abs() < 1e-5
                    && (f64::from(t.value(i)) - pose[3]).abs() < 1e-5
            );
            let mut f = Vec::new();
            pose_features(&grid, &s, pose, Lookup::Trilinear, &cube, &cells, &mut f);
            for (j, name) in stages::core::skeleton::JOINTS.iter().enumerate() {
                let d = col(&format!("dist_{name}"));
                let d = d.as_any().downcast_ref::<Float32Array>().unwrap();
                assert_eq!(d.value(i), f[j], "dist_{name}");
                let c = col(&format!("coll_{name}"));
                let c = c.as_any().downcast_ref::<UInt8Array>().unwrap();
                assert_eq!(f32::from(c.value(i)), f[15 + j], "coll_{name}");
            }
            let nv = dense_normals(&batch, i, 81);
            for k in 0..81 {
                assert!((f32::from(nv[k]) / 127.0 - f[30 + k]).abs() <= 0.5 / 127.0 + 1e-6);
            }
        }
        rows += batch.num_rows();
    }
    assert_eq!(rows as u64, expect);
}

#[test]
fn pruning_skips_torsos_inside_obstacles_and_reports_it() {
    let grid = office_grid();
    let mut params: FeaturiseParams = serde_json::from_value(serde_json::json!({
        "theta_steps": 2, "xy_stride": 3, "normals": false
    }))
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let s = Placed::builtin(Affordance::STANDING_WORKING).unwrap();
    let full = featurise_skeleton(&grid, &s, "office", &params, dir.path(), &|_| {}).unwrap();
    params.prune_torso_in_obstacle = true;
    let pruned = featurise_skeleton(&grid, &s, "office", &params, dir.path(), &|_| {}).unwrap();
    assert!(pruned.pruned > 0);
    assert_eq!(pruned.poses + pruned.pruned, full.poses);
    assert!(pruned.bytes < full.bytes);
}

/// The paper's normal features: every cube cell's value is the mean normal of the cloud points
/// inside it, checked against a brute-force pass over every point at sampled poses.
#[test]
fn cell_point_normals_match_a_brute_force_mean_over_every_point() {
    use nalgebra::{Rotation3, Vector3};
    use stages::core::formats::points::CellPoints;
    use stages::featurise::stage::featurise_skeleton_with;
    use stages::voxelise::{PointNormalsParams, voxelise_with_points};
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/external/mcap/derived/office1_map_ps16_rgb_zstd.mcap");
    let (cloud, _) = ingest_file(&p, &IngestMcapParams::default(), |_| {}).unwrap();
    let vp = VoxeliseParams {
        point_normals: Some(PointNormalsParams::default()),
        ..VoxeliseParams::default()
    };
    let (grid, pts) = voxelise_with_points(&cloud, &vp, u64::MAX).unwrap();
    let pts = pts.unwrap();
    assert_eq!(
        pts.meta.points_kept + pts.meta.points_dropped,
        cloud.len() as u64
    );
    assert!(pts.weight.iter().all(|w| *w == 1));
    // Read back from disk, as the stage does.
    let dir = tempfile::tempdir().unwrap();
    let file = stages::core::formats::points::points_file(dir.path());
    pts.write(&file).unwrap();
    let pts = CellPoints::read(&file).unwrap();
    let params: FeaturiseParams = serde_json::from_value(serde_json::json!({
        "theta_steps": 5, "theta_step_rad": 1.3, "xy_stride": 5, "z_levels": [0],
        "normal_cube": { "size_m": 1.0, "cell_m": 0.1, "components": [0, 1, 2], "source": "cell_points" }
    }))
    .unwrap();
    let s = Placed::builtin(Affordance::SITTING_WORKING).unwrap();
    let out = dir.path().join("sw");
    std::fs::create_dir_all(&out).unwrap();
    // Without points the sweep refuses, naming the setting.
    let e = featurise_skeleton(&grid, &s, "office", &params, &out, &|_| {}).unwrap_err();
    assert!(e.to_string().contains("point_normals"), "{e}");
    let r =
        featurise_skeleton_with(&grid, Some(&pts), &s, "office", &params, &out, &|_| {}).unwrap();
    assert_eq!(r.poses, pose_cells(&grid, 5).unwrap().len() as u64 * 5);
    let f = std::fs::File::open(out.join("part-00000.parquet")).unwrap();
    let mut nonzero = 0;
    let mut checked = 0;
    for batch in ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap()
    {
        let batch = batch.unwrap();
        let col = |n: &str| batch.column_by_name(n).unwrap().clone();
        let (ix, iy, iz, it) = (col("ix"), col("iy"), col("iz"), col("itheta"));
        let ix = ix.as_any().downcast_ref::<UInt32Array>().unwrap();
        let iy = iy.as_any().downcast_ref::<UInt32Array>().unwrap();
        let iz = iz.as_any().downcast_ref::<Int8Array>().unwrap();
        let it = it.as_any().downcast_ref::<UInt16Array>().unwrap();
        for i in (0..batch.num_rows()).step_by(7) {
            // The pose as the stage computes it, from the grid indices.
            let o = grid.meta.origin_m;
            let theta = f64::from(it.value(i)) * 1.3;
            let pose = [
                o[0] + (f64::from(ix.value(i)) + 0.5) * 0.1,
                o[1] + (f64::from(iy.value(i)) + 0.5) * 0.1,
                s.torso_height_m + f64::from(iz.value(i)) * 0.1,
                theta,
            ];
            let torso = stages::core::skeleton::place(&s, pose)[2];
            let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), -theta);
            let mut sum = vec![Vector3::zeros(); 1000];
            let mut count = vec![0.0; 1000];
            for (q, nn) in pts.pos.iter().zip(&pts.normal) {
                let d = Vector3::new(
                    f64::from(q[0]) - torso[0],
                    f64::from(q[1]) - torso[1],
                    f64::from(q[2]) - torso[2],
                );
                let l = rot * d;
                let cell = [
                    ((l.x + 0.5) / 0.1).floor(),
                    (l.y / 0.1).floor(),
                    ((l.z + 0.5) / 0.1).floor(),
                ];
                if cell.iter().all(|c| (0.0..10.0).contains(c)) {
                    let c = (cell[0] as usize * 10 + cell[1] as usize) * 10 + cell[2] as usize;
                    sum[c] += Vector3::new(nn[0].into(), nn[1].into(), nn[2].into());
                    count[c] += 1.0;
                }
            }
            let nv = dense_normals(&batch, i, 3000);
            for c in 0..1000 {
                let expect = if count[c] > 0.0 {
                    rot * (sum[c] / count[c])
                } else {
                    Vector3::zeros()
                };
                for a in 0..3 {
                    let got = f64::from(nv[3 * c + a]) / 127.0;
                    assert!(
                        (got - expect[a]).abs() <= 0.5 / 127.0 + 1e-6,
                        "pose {pose:?} cell {c} axis {a}: {got} vs {}",
                        expect[a]
                    );
                }
                nonzero += usize::from(count[c] > 0.0);
            }
            checked += 1;
        }
    }
    assert!(
        checked > 20 && nonzero > 1000,
        "{checked} poses, {nonzero} filled cells"
    );
}
