//! The exact distance transform on a 10 m × 10 m × 3 m room at 0.10 m and 0.05 m voxels,
//! against the brute-force reference on a small grid (its O(n·k) cost makes it unusable at
//! room size). The occupancy is a synthetic office's solids (walls, floor, furniture).
//!
//! `cargo bench -p affmap-stages --bench edt`. It also writes each grid to
//! `target/edt_bench_<voxel>.u8` (C order, dims in the file name's sidecar `.json`) so
//! `scripts/bench_edt_scipy.py` can time `scipy.ndimage.distance_transform_edt` on the very
//! same grids.

#![allow(clippy::unwrap_used, missing_docs)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use stages::core::edt::{edt, edt_brute_force};
use stages::core::rng::Rng;

fn room_grid(voxel: f64) -> (Vec<bool>, [usize; 3]) {
    let room = stages::synth_scenes::room::generate(
        "bench",
        stages::core::formats::rooms::RoomKind::Office,
        [10.0, 10.0],
        &stages::synth_scenes::realism::Realism::TIDY,
        &mut Rng::new(7),
        0,
    );
    let dims = [
        (10.0 / voxel) as usize,
        (10.0 / voxel) as usize,
        (3.0 / voxel) as usize,
    ];
    let mut occ = vec![false; dims.iter().product()];
    for ix in 0..dims[0] {
        for iy in 0..dims[1] {
            for iz in 0..dims[2] {
                let p = [
                    (ix as f64 + 0.5) * voxel,
                    (iy as f64 + 0.5) * voxel,
                    (iz as f64 + 0.5) * voxel,
                ];
                let inside = room.parts.iter().any(|b| b.contains(p, voxel / 2.0));
                occ[(ix * dims[1] + iy) * dims[2] + iz] = inside;
            }
        }
    }
    (occ, dims)
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("edt");
    g.sample_size(10);
    let target = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target");
    for voxel in [0.1, 0.05] {
        let (occ, dims) = room_grid(voxel);
        let n = occ.len();
        let _ = std::fs::write(
            target.join(format!("edt_bench_{voxel}.u8")),
            occ.iter().map(|o| u8::from(*o)).collect::<Vec<_>>(),
        );
        let _ = std::fs::write(
            target.join(format!("edt_bench_{voxel}.json")),
            format!("{{\"dims\": {dims:?}, \"voxel\": {voxel}}}"),
        );
        g.throughput(Throughput::Elements(n as u64));
        g.bench_function(
            format!("exact_room_{voxel}m_{}x{}x{}", dims[0], dims[1], dims[2]),
            |b| b.iter(|| black_box(edt(&occ, dims, [voxel; 3]))),
        );
    }
    // Small grid: the separable algorithm against the brute-force reference, same input.
    let (occ, dims) = room_grid(0.1);
    let small_dims = [25, 25, 30];
    let mut small = vec![false; small_dims.iter().product()];
    for ix in 0..25 {
        for iy in 0..25 {
            for iz in 0..30 {
                small[(ix * 25 + iy) * 30 + iz] = occ[(ix * dims[1] + iy) * dims[2] + iz];
            }
        }
    }
    g.throughput(Throughput::Elements(small.len() as u64));
    g.bench_function("exact_small_25x25x30", |b| {
        b.iter(|| black_box(edt(&small, small_dims, [0.1; 3])))
    });
    g.bench_function("brute_force_small_25x25x30", |b| {
        b.iter(|| black_box(edt_brute_force(&small, small_dims, [0.1; 3])))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
