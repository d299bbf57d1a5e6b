//! Featurise shards: every pose of the grid is written once, in chunked row groups, and the
//! values read back equal the per-pose reference computation.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use arrow::array::{
    Array, FixedSizeListArray, Float32Array, Int8Array, UInt8Array, UInt16Array, UInt32Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use stages::featurise::features::{Lookup, NormalCube, pose_features};
use stages::featurise::skeleton::builtin;
use stages::featurise::stage::{FeaturiseParams, featurise_skeleton, pose_cells};
use stages::ingest_mcap::{IngestMcapParams, ingest_file};
use stages::synth::room::Affordance;
use stages::voxelise::{VoxeliseParams, voxelise};

fn office_grid() -> stages::voxelise::grid::Grid {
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
    let s = builtin(Affordance::SittingWorking);
    let r = featurise_skeleton(&grid, &s, "office", &params, dir.path(), &|_| {}).unwrap();
    let expect = pose_cells(&grid, 4).len() as u64 * 3 * 8;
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
        let normals = col("normals");
        let normals = normals
            .as_any()
            .downcast_ref::<FixedSizeListArray>()
            .unwrap();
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
            for (j, name) in stages::featurise::skeleton::JOINTS.iter().enumerate() {
                let d = col(&format!("dist_{name}"));
                let d = d.as_any().downcast_ref::<Float32Array>().unwrap();
                assert_eq!(d.value(i), f[j], "dist_{name}");
                let c = col(&format!("coll_{name}"));
                let c = c.as_any().downcast_ref::<UInt8Array>().unwrap();
                assert_eq!(f32::from(c.value(i)), f[15 + j], "coll_{name}");
            }
            let nv = normals.value(i);
            let nv = nv.as_any().downcast_ref::<Int8Array>().unwrap();
            assert_eq!(nv.len(), 81);
            for k in 0..81 {
                assert!((f32::from(nv.value(k)) / 127.0 - f[30 + k]).abs() <= 0.5 / 127.0 + 1e-6);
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
    let s = builtin(Affordance::StandingWorking);
    let full = featurise_skeleton(&grid, &s, "office", &params, dir.path(), &|_| {}).unwrap();
    params.prune_torso_in_obstacle = true;
    let pruned = featurise_skeleton(&grid, &s, "office", &params, dir.path(), &|_| {}).unwrap();
    assert!(pruned.pruned > 0);
    assert_eq!(pruned.poses + pruned.pruned, full.poses);
    assert!(pruned.bytes < full.bytes);
}
