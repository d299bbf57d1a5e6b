//! Featurise at paper scale: a 10 m × 10 m room (100 × 100 cells × 3 heights × 63 headings =
//! 1.89 M poses) with all three feature groups and the paper's 1 m cube of 10 cm cells
//! (3000 normal values per pose), written to Parquet; then the distance + collision part alone.
//! Prints poses/s, joint lookups/s, bytes written and peak memory. One timed run each (a
//! criterion loop would write tens of gigabytes).
//!
//! Then the two sources of the normal features on one synthetic 10 m office scanned, ingested
//! and voxelised as `configs/paper.toml` does (with `point_normals`): the voxel at each cube
//! cell's centre against the paper's mean of the points inside each cell, same poses.
//!
//! `cargo bench -p affmap-stages --bench featurise` (needs ~6 GB of free disk in the temp dir).
//! `AFFMAP_BENCH_SECTIONS=grid`, `sweep` or `sources` (comma-separated) runs only those
//! sections: `sweep` is the whole paper-settings sweep of the scanned office with each normal
//! source, every skeleton, Parquet included (the figure `configs/paper.toml` pays per room);
//! `AFFMAP_BENCH_SOURCE=voxel_centre` or `cell_points` sweeps with that source only, and
//! `AFFMAP_BENCH_AFFORDANCE=sitting_working` (say) that skeleton only.
//! `learn`: the sitting-working shard of that sweep (voxel centres) loaded as `train` loads
//! it — in memory, or with `AFFMAP_BENCH_SPILL_MB=n` at most n MiB of it in memory and the rest
//! in a spill file — and the S-SVM run for `AFFMAP_BENCH_ITERATIONS` (default 20) cutting-plane
//! iterations on a stand-in label (the 2 % of poses nearest a surface with the first distance
//! column): seconds per iteration and per phase, peak RSS. Run it once per setting: the peak is
//! the process's. `AFFMAP_BENCH_PATHS=k` then trains `k` paths on `k` overlapping row sets
//! (each leaving out a k-th of the rows, as folds leave out rooms) one after the other and in
//! lockstep, and prints both times (the same bits, checked).
#![allow(clippy::unwrap_used, clippy::print_stdout, missing_docs)]

use std::time::Instant;

use stages::core::affordance::Affordance;
use stages::core::formats::grid::Grid;
use stages::core::formats::points::CellPoints;
use stages::core::formats::rooms::RoomKind;
use stages::core::pose::pose_cells;
use stages::core::rng::Rng;
use stages::core::skeleton::Placed;
use stages::featurise::stage::{FeaturiseParams, featurise_skeleton};
use stages::peak_rss_mb;
use stages::synth_scenes::room::generate;

/// A 10 × 10 × 3 m office grid from the room's solids (surfaces only), with normals.
fn room_grid() -> Grid {
    let room = generate(
        "bench",
        RoomKind::Office,
        [10.0, 10.0],
        &stages::synth_scenes::realism::Realism::TIDY,
        &mut Rng::new(7),
        0,
    );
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
    let sections = std::env::var("AFFMAP_BENCH_SECTIONS").unwrap_or_else(|_| "all".into());
    let on = |name: &str| sections == "all" || sections.split(',').any(|s| s.trim() == name);
    if on("grid") {
        grid_sections();
    }
    if on("sources") || on("sweep") || on("learn") {
        let (cloud, _dir) = scanned_office();
        if on("sweep") {
            sweeps(&cloud);
        }
        if on("learn") {
            learn(&cloud);
        }
        if on("sources") {
            normal_sources(&cloud);
        }
    }
}

/// The whole paper-settings sweep of the scanned office, as `configs/paper.toml` runs it
/// (voxelise with 2 cm merged points, then featurise with each normal source), every skeleton.
fn sweeps(cloud: &stages::core::formats::cloud::SceneCloud) {
    use stages::featurise::stage::featurise_skeleton_with;
    use stages::voxelise::{PointNormalsParams, VoxeliseParams, voxelise_with_points};
    let vp = VoxeliseParams {
        point_normals: Some(PointNormalsParams { merge_m: 0.02 }),
        ..VoxeliseParams::default()
    };
    let (grid, pts) = voxelise_with_points(cloud, &vp, u64::MAX).unwrap();
    let pts = pts.unwrap();
    let threads = rayon::current_num_threads();
    let only = std::env::var("AFFMAP_BENCH_SOURCE").ok();
    let only_affordance = std::env::var("AFFMAP_BENCH_AFFORDANCE").ok();
    for source in ["voxel_centre", "cell_points"] {
        if only.as_deref().is_some_and(|o| o != source) {
            continue;
        }
        let p: FeaturiseParams = serde_json::from_value(serde_json::json!({
            "normal_cube": { "size_m": 1.0, "cell_m": 0.1, "components": [0, 1, 2], "source": source }
        }))
        .unwrap();
        for a in Affordance::BUILTIN {
            if only_affordance.as_deref().is_some_and(|o| o != a.name()) {
                continue;
            }
            let s = Placed::builtin(a).unwrap();
            let dir = tempfile::tempdir().unwrap();
            let t0 = Instant::now();
            let r =
                featurise_skeleton_with(&grid, Some(&pts), &s, "office", &p, dir.path(), &|_| {})
                    .unwrap();
            let secs = t0.elapsed().as_secs_f64();
            let f = std::fs::File::open(dir.path().join("part-00000.parquet")).unwrap();
            let meta = parquet::file::reader::SerializedFileReader::new(f).unwrap();
            let kv = parquet::file::reader::FileReader::metadata(&meta)
                .file_metadata()
                .key_value_metadata()
                .unwrap()
                .iter()
                .find(|k| k.key == "affmap.bytes_per_pose")
                .and_then(|k| k.value.clone())
                .unwrap();
            let bpp: serde_json::Value = serde_json::from_str(&kv).unwrap();
            println!(
                "sweep, scanned 10 m office, paper settings, {source}, {}: {} poses in {secs:.1} s \
                 = {:.0} k poses/s ({:.1} µs/pose/core, Parquet included); {:.0} normal values \
                 stored per pose of 3000; {:.1} B/pose on disk; peak RSS {:.0} MB; {threads} threads",
                a.name(),
                r.poses,
                r.poses as f64 / secs / 1e3,
                secs * threads as f64 / r.poses as f64 * 1e6,
                bpp["normal_values_stored"].as_f64().unwrap(),
                r.bytes as f64 / r.poses as f64,
                peak_rss_mb()
            );
        }
    }
}

/// The S-SVM's cutting-plane iterations on one paper-scale room's sitting-working examples.
fn learn(cloud: &stages::core::formats::cloud::SceneCloud) {
    use stages::featurise::stage::featurise_skeleton_with;
    use stages::learn::data::{FeatureGroups, SpillTo, Standardiser, load_examples};
    use stages::learn::ssvm::{SsvmSettings, train};
    use stages::voxelise::{VoxeliseParams, voxelise_with_points};
    let (grid, _) = voxelise_with_points(cloud, &VoxeliseParams::default(), u64::MAX).unwrap();
    let p: FeaturiseParams = serde_json::from_value(serde_json::json!({
        "normal_cube": { "size_m": 1.0, "cell_m": 0.1, "components": [0, 1, 2] }
    }))
    .unwrap();
    let a = Affordance::SITTING_WORKING;
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("office");
    let shards = scene.join("features").join(a.name());
    std::fs::create_dir_all(&shards).unwrap();
    let t0 = Instant::now();
    featurise_skeleton_with(
        &grid,
        None,
        &Placed::builtin(a).unwrap(),
        "office",
        &p,
        &shards,
        &|_| {},
    )
    .unwrap();
    let feat_s = t0.elapsed().as_secs_f64();
    let feat_rss = peak_rss_mb();
    // The peak from here on is learning's alone (Linux ≥ 4.0 resets VmHWM on "5").
    let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
    let rss_before = stages::rss_mb();
    let spill = std::env::var("AFFMAP_BENCH_SPILL_MB")
        .ok()
        .map(|v| SpillTo {
            dir: dir.path().join("scratch"),
            limit: v.parse::<usize>().expect("AFFMAP_BENCH_SPILL_MB: MiB") << 20,
        });
    let features =
        std::collections::BTreeMap::from([("office".to_owned(), scene.join("features"))]);
    let t0 = Instant::now();
    let ex = load_examples(
        &features,
        a.name(),
        FeatureGroups::ALL,
        &std::collections::BTreeMap::new(),
        spill.as_ref(),
    )
    .unwrap();
    let load_s = t0.elapsed().as_secs_f64();
    let rows: Vec<u32> = (0..ex.m.n as u32).collect();
    let first: Vec<f32> = rows
        .iter()
        .map(|&i| ex.m.with_parts(i as usize, |h, _, _| h[0]))
        .collect();
    let mut sorted = first.clone();
    sorted.sort_by(f32::total_cmp);
    let cut = sorted[sorted.len() / 50];
    let y: Vec<bool> = first.iter().map(|v| *v < cut).collect();
    let t0 = Instant::now();
    let st = Standardiser::fit(&ex.m, &rows);
    let std_s = t0.elapsed().as_secs_f64();
    let iterations: u32 = std::env::var("AFFMAP_BENCH_ITERATIONS")
        .ok()
        .map_or(20, |v| v.parse().expect("AFFMAP_BENCH_ITERATIONS: a count"));
    let s = SsvmSettings {
        c: 1.0,
        epsilon: 1e-9,
        max_iterations: iterations,
        ..SsvmSettings::default()
    };
    let t0 = Instant::now();
    let fit = train(&ex.m, &y, &rows, &st, &s);
    let secs = t0.elapsed().as_secs_f64();
    let its = fit.iterates.len().saturating_sub(1).max(1) as f64;
    let sum =
        |f: fn(&stages::learn::ssvm::Iterate) -> f64| fit.iterates.iter().map(f).sum::<f64>() / its;
    let mpf = ex.m.n as f64 * ex.m.d as f64 / 1e6;
    println!(
        "learn, scanned 10 m office, paper settings (voxel centres), {}: featurised {} poses in \
         {feat_s:.1} s; loaded {} × {} in {load_s:.1} s ({:.0} MB in memory, {:.0} MB on disk{}); \
         standardiser fitted in {std_s:.1} s; S-SVM {} iterations in {secs:.1} s = {:.2} s per \
         iteration (score {:.2}, argmax {:.2}, plane {:.2}, QP {:.2}) = {:.3} s per iteration per \
         10⁹ pose-features; peak RSS {:.0} MB {} (from {rss_before:.0} MB before loading; featurise's peak {feat_rss:.0} MB); {} threads",
        a.name(),
        ex.m.n,
        ex.m.n,
        ex.m.d,
        ex.m.bytes() as f64 / 1e6,
        ex.m.disk_bytes() as f64 / 1e6,
        spill
            .as_ref()
            .map_or(String::new(), |s| format!(", limit {} MiB", s.limit >> 20)),
        fit.iterates.len() - 1,
        secs / its,
        sum(|i| i.time_score_s),
        sum(|i| i.time_argmax_s),
        sum(|i| i.time_plane_s),
        sum(|i| i.time_qp_s),
        secs / its / mpf * 1e3,
        peak_rss_mb(),
        if reset {
            "loading and training"
        } else {
            "of the process"
        },
        rayon::current_num_threads()
    );
    if let Ok(k) = std::env::var("AFFMAP_BENCH_PATHS") {
        lockstep(
            &ex.m,
            &y,
            k.parse().expect("AFFMAP_BENCH_PATHS: a count ≥ 2"),
            &s,
        );
    }
}

/// `k` training problems over one matrix, problem j leaving out the j-th of `k` bands of rows
/// (as folds leave out rooms), each with its own standardisation: their C paths trained one
/// after the other, then in lockstep (one scoring pass per round for all), checked to be the
/// same bits.
fn lockstep(
    m: &stages::learn::data::Matrix,
    y: &[bool],
    k: u32,
    s: &stages::learn::ssvm::SsvmSettings,
) {
    use stages::learn::data::Standardiser;
    use stages::learn::ssvm::{PathProblem, train_path_scenes, train_paths_lockstep};
    let n = m.n as u32;
    let sets: Vec<Vec<u32>> = (0..k)
        .map(|j| {
            (0..n)
                .filter(|i| u64::from(*i) * u64::from(k) / u64::from(n) != u64::from(j))
                .collect()
        })
        .collect();
    let sts: Vec<Standardiser> = sets.iter().map(|r| Standardiser::fit(m, r)).collect();
    let problems: Vec<PathProblem<'_>> = sets
        .iter()
        .zip(&sts)
        .map(|(r, st)| PathProblem {
            rows: r,
            scenes: std::iter::once(0..r.len()).collect(),
            st,
            keep_iterates: true,
        })
        .collect();
    let t0 = Instant::now();
    let alone: Vec<_> = problems
        .iter()
        .map(|p| train_path_scenes(m, y, p.rows, &p.scenes, p.st, s, &[s.c]))
        .collect();
    let alone_s = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let together = train_paths_lockstep(m, y, &problems, s, &[s.c]);
    let together_s = t0.elapsed().as_secs_f64();
    let bits = |f: &[stages::learn::ssvm::SsvmFit]| {
        f.iter()
            .flat_map(|f| {
                f.iterates
                    .iter()
                    .flat_map(|i| i.w.iter().map(|v| v.to_bits()))
            })
            .collect::<Vec<_>>()
    };
    let same = alone.iter().zip(&together).all(|(a, b)| bits(a) == bits(b));
    let rounds: usize = alone.iter().map(|f| f[0].iterates.len() - 1).sum();
    let score = |f: &[Vec<stages::learn::ssvm::SsvmFit>]| {
        f.iter()
            .flat_map(|f| f[0].iterates.iter().map(|i| i.time_score_s))
            .sum::<f64>()
    };
    println!(
        "lockstep, {k} paths of {} rows each ({} iterations in all): one after the other \
         {alone_s:.1} s (scoring {:.1} s), in lockstep {together_s:.1} s (scoring {:.1} s); \
         {:.2}× faster; same bits: {same}; peak RSS {:.0} MB",
        sets[0].len(),
        rounds,
        score(&alone),
        score(&together),
        alone_s / together_s,
        peak_rss_mb()
    );
    assert!(same, "lockstep changed a path");
}

/// One synthetic 10 m office, scanned and ingested as the paper pipeline does; the temp dir
/// that holds its files.
fn scanned_office() -> (stages::core::formats::cloud::SceneCloud, tempfile::TempDir) {
    use stages::ingest_mcap::{IngestMcapParams, ingest_file};
    let dir = tempfile::tempdir().unwrap();
    let sub = |n: &str| {
        let d = dir.path().join(n);
        std::fs::create_dir_all(&d).unwrap();
        d
    };
    let out = stages::synth_scenes::OutDirs {
        scans: sub("scans"),
        maps: sub("maps"),
        labels: sub("labels"),
        objects: sub("objects"),
        rooms: sub("rooms"),
    };
    let sp: stages::synth_scenes::SynthParams = serde_json::from_value(serde_json::json!({
        "rooms": 1, "seed": 2024, "room_kinds": ["office"], "room_size_m": [10.0, 10.0]
    }))
    .unwrap();
    stages::synth_scenes::generate_dataset(&sp, &out, &|| {}).unwrap();
    let (cloud, _) = ingest_file(
        &out.scans.join("room_000.mcap"),
        &IngestMcapParams::default(),
        |_| {},
    )
    .unwrap();
    (cloud, dir)
}

/// The two normal sources on a sample of the scanned office's poses, per pose (no Parquet).
fn normal_sources(cloud: &stages::core::formats::cloud::SceneCloud) {
    use rayon::prelude::*;
    use stages::featurise::features::{CellNormals, Lookup, NormalCube, pose_features};
    use stages::voxelise::{PointNormalsParams, VoxeliseParams, voxelise_with_points};
    let t0 = Instant::now();
    let vp = VoxeliseParams {
        point_normals: Some(PointNormalsParams::default()),
        ..VoxeliseParams::default()
    };
    let (grid, exact) = voxelise_with_points(cloud, &vp, u64::MAX).unwrap();
    let exact = exact.unwrap();
    println!(
        "voxelise with point normals: {} points, {} kept, {:.1} s",
        cloud.len(),
        exact.meta.points_kept,
        t0.elapsed().as_secs_f64()
    );
    let s = Placed::builtin(Affordance::SITTING_WORKING).unwrap();
    // A sample of the paper grid's poses: every 97th of (column, level, heading).
    let cols = pose_cells(&grid, 1).unwrap();
    let (v, o) = (grid.meta.voxel_size_m, grid.meta.origin_m);
    let poses: Vec<[f64; 4]> = (0..cols.len() * 189)
        .step_by(97)
        .map(|k| {
            let (c, r) = (cols[k / 189], k % 189);
            [
                o[0] + (f64::from(c.0) + 0.5) * v,
                o[1] + (f64::from(c.1) + 0.5) * v,
                s.torso_height_m + ((r / 63) as f64 - 1.0) * v,
                (r % 63) as f64 * 0.1,
            ]
        })
        .collect();
    let cube: NormalCube = serde_json::from_value(serde_json::json!({
        "size_m": 1.0, "cell_m": 0.1, "components": [0, 1, 2]
    }))
    .unwrap();
    let centres = cube.cell_centres();
    let sample = |pts: Option<&CellPoints>| -> (Vec<Vec<f32>>, f64) {
        let t0 = Instant::now();
        let out = poses
            .par_iter()
            .map_init(
                || pts.map(CellNormals::new),
                |sampler, pose| {
                    let mut f = Vec::with_capacity(3030);
                    match sampler {
                        Some(c) => {
                            c.pose_features(&grid, &s, *pose, Lookup::Nearest, &cube, &mut f)
                        }
                        None => pose_features(
                            &grid,
                            &s,
                            *pose,
                            Lookup::Nearest,
                            &cube,
                            &centres,
                            &mut f,
                        ),
                    }
                    f
                },
            )
            .collect();
        (out, t0.elapsed().as_secs_f64())
    };
    let threads = rayon::current_num_threads() as f64;
    let (reference, secs) = sample(Some(&exact));
    println!(
        "normal features on {} sampled poses: cell_points, every point ({} entries): {:.0} µs/pose/core",
        poses.len(),
        exact.len(),
        secs * threads / poses.len() as f64 * 1e6
    );
    let (vc, secs) = sample(None);
    println!(
        "  voxel_centre: {:.0} µs/pose/core; {}",
        secs * threads / poses.len() as f64 * 1e6,
        difference(&vc, &reference)
    );
    for merge in [0.005, 0.01, 0.02, 0.05] {
        let vp = VoxeliseParams {
            point_normals: Some(PointNormalsParams { merge_m: merge }),
            ..VoxeliseParams::default()
        };
        let (_, merged) = voxelise_with_points(cloud, &vp, u64::MAX).unwrap();
        let merged = merged.unwrap();
        let (m, secs) = sample(Some(&merged));
        println!(
            "  cell_points, merge_m = {merge} ({} entries): {:.0} µs/pose/core; {}",
            merged.len(),
            secs * threads / poses.len() as f64 * 1e6,
            difference(&m, &reference)
        );
    }
}

/// How far normal features are from the per-point reference: mean and max |Δ| over every
/// normal value, and the share of values off by more than the int8 encoding's step.
fn difference(a: &[Vec<f32>], reference: &[Vec<f32>]) -> String {
    let (mut sum, mut max, mut off, mut n) = (0.0f64, 0.0f64, 0u64, 0u64);
    for (x, r) in a.iter().zip(reference) {
        for (p, q) in x[30..].iter().zip(&r[30..]) {
            let d = f64::from((p - q).abs());
            sum += d;
            max = max.max(d);
            off += u64::from(d > 1.0 / 127.0);
            n += 1;
        }
    }
    format!(
        "vs every point: mean |Δ| {:.4}, max |Δ| {:.3}, {:.2} % of values off by > 1/127",
        sum / n as f64,
        max,
        100.0 * off as f64 / n as f64
    )
}

/// The synthetic grid's sections: lookups alone, then every feature group, then no normals.
fn grid_sections() {
    let grid = room_grid();
    let s = Placed::builtin(Affordance::SITTING_WORKING).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cells = pose_cells(&grid, 1).unwrap().len();
    // The lookups alone, no Parquet: every pose's 15 DT + 15 OC lookups, in parallel.
    {
        use rayon::prelude::*;
        use stages::featurise::features::{Lookup, NormalCube, pose_features};
        let cube = NormalCube {
            size_m: 1.0,
            cell_m: 1.0,
            components: vec![],
            ..NormalCube::default()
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
