//! Featurise at paper scale: a 10 m × 10 m room (100 × 100 cells × 3 heights × 63 headings =
//! 1.89 M poses) with all three feature groups and the paper's 1 m cube of 10 cm cells
//! (3000 normal values per pose), written to Parquet; then the distance + collision part alone.
//! Prints poses/s, joint lookups/s, bytes written and peak memory. One timed run each (a
//! criterion loop would write tens of gigabytes).
//!
//! `cargo bench -p affmap-stages --bench featurise` (needs ~6 GB of free disk in the temp dir).
#![allow(clippy::unwrap_used, clippy::print_stdout, missing_docs)]

use std::time::Instant;

use stages::featurise::skeleton::builtin;
use stages::featurise::stage::{FeaturiseParams, featurise_skeleton, pose_cells};
use stages::peak_rss_mb;
use stages::synth::rng::Rng;
use stages::synth::room::{Affordance, RoomKind, generate};
use stages::voxelise::grid::Grid;

/// A 10 × 10 × 3 m office grid from the room's solids (surfaces only), with normals.
fn room_grid() -> Grid {
    let room = generate("bench", RoomKind::Office, [10.0, 10.0], &mut Rng::new(7));
    let v = 0.1;
    let dims = [100usize, 100, 30];
    let n: usize = dims.iter().product();
    let mut occupied = vec![false; n];
    let mut normal = vec![[0.0f32; 3]; n];
    for ix in 0..100 {
        for iy in 0..100 {
            for iz in 0..30 {
                let p = [
                    (ix as f64 + 0.5) * v,
                    (iy as f64 + 0.5) * v,
                    (iz as f64 + 0.5) * v - 0.05,
                ];
                for b in &room.parts {
                    // Surface voxels: within half a voxel of the box, not deep inside it.
                    if b.contains(p, v / 2.0) && !b.contains(p, -v / 2.0) {
                        let k = (ix * 100 + iy) * 30 + iz;
                        occupied[k] = true;
                        normal[k] = [0.0, 0.0, 1.0];
                    }
                }
            }
        }
    }
    Grid::from_occupancy(
        v,
        [0.0, 0.0, -0.05],
        dims,
        occupied,
        normal,
        serde_json::json!({"extent_min_m": [0.0, 0.0, 0.0], "extent_max_m": [10.0, 10.0, 3.0]}),
    )
}

fn main() {
    let grid = room_grid();
    let s = builtin(Affordance::SittingWorking);
    let dir = tempfile::tempdir().unwrap();
    let cells = pose_cells(&grid, 1).len();
    // The lookups alone, no Parquet: every pose's 15 DT + 15 OC lookups, in parallel.
    {
        use rayon::prelude::*;
        use stages::featurise::features::{Lookup, NormalCube, pose_features};
        let cube = NormalCube {
            size_m: 1.0,
            cell_m: 1.0,
            components: vec![],
        };
        let poses: Vec<[f64; 4]> = (0..cells * 3 * 63)
            .map(|k| {
                let (c, r) = (k / 189, k % 189);
                [
                    (c / 100) as f64 * 0.1 + 0.05,
                    (c % 100) as f64 * 0.1 + 0.05,
                    s.torso_height_m + ((r / 63) as f64 - 1.0) * 0.1,
                    (r % 63) as f64 * 0.1,
                ]
            })
            .collect();
        let t0 = Instant::now();
        let sum: f64 = poses
            .par_chunks(4096)
            .map(|ch| {
                let mut f = Vec::with_capacity(30);
                let mut acc = 0.0;
                for p in ch {
                    f.clear();
                    pose_features(&grid, &s, *p, Lookup::Nearest, &cube, &[], &mut f);
                    acc += f64::from(f[0]);
                }
                acc
            })
            .sum();
        let secs = t0.elapsed().as_secs_f64();
        println!(
            "featurise, distance + collision lookups only (no Parquet): {} poses in {secs:.2} s = {:.1} M joint lookups/s/core (checksum {sum:.0})",
            poses.len(),
            poses.len() as f64 * 30.0 / secs / 1e6 / rayon::current_num_threads() as f64
        );
    }
    for (label, normals) in [
        ("all three feature groups (3000 normal values)", true),
        ("distance + collision only", false),
    ] {
        let p: FeaturiseParams =
            serde_json::from_value(serde_json::json!({ "normals": normals })).unwrap();
        let t0 = Instant::now();
        let r = featurise_skeleton(&grid, &s, "bench", &p, dir.path(), &|_| {}).unwrap();
        let secs = t0.elapsed().as_secs_f64();
        let threads = rayon::current_num_threads();
        println!(
            "featurise, {label}: {} poses ({cells} cells × 3 × 63) in {secs:.1} s = {:.0} k poses/s; \
             {:.1} M joint lookups/s/core; {:.2} GB written ({:.0} B/pose); peak RSS {:.0} MB; {threads} threads",
            r.poses,
            r.poses as f64 / secs / 1e3,
            r.poses as f64 * 30.0 / secs / 1e6 / threads as f64,
            r.bytes as f64 / 1e9,
            r.bytes as f64 / r.poses as f64,
            peak_rss_mb()
        );
    }
}
