//! The exact Euclidean distance transform of a 3-D occupancy grid (eq. 1 of both papers),
//! by the separable lower-envelope-of-parabolas algorithm of Felzenszwalb & Huttenlocher
//! ("Distance Transforms of Sampled Functions", 2012): one exact 1-D squared-distance pass
//! along z, then y, then x, each parallel over its lines with rayon. O(n) per line, exact
//! (no chamfer approximation), with any spacing per axis.
//!
//! The result is the distance in metres from each voxel centre to the nearest occupied
//! voxel centre. With no occupied voxel at all, every distance is +∞. Only voxels inside the
//! grid count as obstacles; see [`super::formats::grid::Grid::dt_at`] for queries outside it.

use rayon::prelude::*;

/// 1-D squared distance transform with sample spacing `s`: `out[q] = min_p s²(q−p)² + f[p]`.
/// `f[p]` is `f64::INFINITY` for "no obstacle". `v`/`z` are scratch (len n and n+1).
fn dt1d(f: &[f64], s: f64, out: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    let s2 = s * s;
    // Parabola from sample p: s²(q − p)² + f[p]; intersection of parabolas p < q at
    // position ((f[q] + s²q²) − (f[p] + s²p²)) / (2 s² (q − p)).
    let mut k: isize = -1;
    for q in 0..n {
        if f[q].is_infinite() {
            continue;
        }
        loop {
            if k < 0 {
                k = 0;
                v[0] = q;
                z[0] = f64::NEG_INFINITY;
                z[1] = f64::INFINITY;
                break;
            }
            let p = v[k as usize];
            let (qf, pf) = (q as f64, p as f64);
            let x = ((f[q] + s2 * qf * qf) - (f[p] + s2 * pf * pf)) / (2.0 * s2 * (qf - pf));
            if x <= z[k as usize] {
                k -= 1;
                continue;
            }
            k += 1;
            v[k as usize] = q;
            z[k as usize] = x;
            z[k as usize + 1] = f64::INFINITY;
            break;
        }
    }
    if k < 0 {
        out.fill(f64::INFINITY);
        return;
    }
    let mut j = 0usize;
    for (q, o) in out.iter_mut().enumerate() {
        let qf = q as f64;
        while z[j + 1] < qf {
            j += 1;
        }
        let p = v[j] as f64;
        *o = s2 * (qf - p) * (qf - p) + f[v[j]];
    }
}

/// Squared-distance pass along one axis of a C-order (x, y, z) grid, in place.
fn pass(d: &mut [f64], dims: [usize; 3], axis: usize, s: f64) {
    let [nx, ny, nz] = dims;
    let n = dims[axis];
    if n == 0 {
        return;
    }
    match axis {
        2 => d.par_chunks_mut(nz).for_each_init(
            || {
                (
                    vec![0.0; nz],
                    vec![0usize; nz],
                    vec![0.0; nz + 1],
                    vec![0.0; nz],
                )
            },
            |(out, v, z, f), line| {
                f.copy_from_slice(line);
                dt1d(f, s, out, v, z);
                line.copy_from_slice(out);
            },
        ),
        1 => d.par_chunks_mut(ny * nz).for_each_init(
            || {
                (
                    vec![0.0; ny],
                    vec![0usize; ny],
                    vec![0.0; ny + 1],
                    vec![0.0; ny],
                )
            },
            |(out, v, z, f), slab| {
                for iz in 0..nz {
                    for iy in 0..ny {
                        f[iy] = slab[iy * nz + iz];
                    }
                    dt1d(f, s, out, v, z);
                    for iy in 0..ny {
                        slab[iy * nz + iz] = out[iy];
                    }
                }
            },
        ),
        _ => {
            // Lines along x are strided by ny·nz: compute them in parallel, then scatter.
            let plane = ny * nz;
            let lines: Vec<Vec<f64>> = (0..plane)
                .into_par_iter()
                .map_init(
                    || (vec![0usize; nx], vec![0.0; nx + 1], vec![0.0; nx]),
                    |(v, z, f), j| {
                        for (ix, fx) in f.iter_mut().enumerate() {
                            *fx = d[ix * plane + j];
                        }
                        let mut out = vec![0.0; nx];
                        dt1d(f, s, &mut out, v, z);
                        out
                    },
                )
                .collect();
            for (j, line) in lines.iter().enumerate() {
                for (ix, val) in line.iter().enumerate() {
                    d[ix * plane + j] = *val;
                }
            }
        }
    }
}

/// Distance (metres) from every voxel centre to the nearest occupied voxel centre.
/// `occupied` is C-order over `dims` = (nx, ny, nz); `spacing` is the voxel edge per axis.
pub fn edt(occupied: &[bool], dims: [usize; 3], spacing: [f64; 3]) -> Vec<f64> {
    let mut d: Vec<f64> = occupied
        .iter()
        .map(|o| if *o { 0.0 } else { f64::INFINITY })
        .collect();
    pass(&mut d, dims, 2, spacing[2]);
    pass(&mut d, dims, 1, spacing[1]);
    pass(&mut d, dims, 0, spacing[0]);
    d.par_iter_mut().for_each(|x| *x = x.sqrt());
    d
}

/// The obvious reference: for every voxel, the minimum over all occupied voxels. O(n²);
/// for tests and the benchmark's baseline only.
pub fn edt_brute_force(occupied: &[bool], dims: [usize; 3], spacing: [f64; 3]) -> Vec<f64> {
    let [_, ny, nz] = dims;
    let occ: Vec<[f64; 3]> = occupied
        .iter()
        .enumerate()
        .filter(|(_, o)| **o)
        .map(|(i, _)| {
            let (ix, iy, iz) = (i / (ny * nz), (i / nz) % ny, i % nz);
            [
                ix as f64 * spacing[0],
                iy as f64 * spacing[1],
                iz as f64 * spacing[2],
            ]
        })
        .collect();
    (0..occupied.len())
        .into_par_iter()
        .map(|i| {
            let (ix, iy, iz) = (i / (ny * nz), (i / nz) % ny, i % nz);
            let p = [
                ix as f64 * spacing[0],
                iy as f64 * spacing[1],
                iz as f64 * spacing[2],
            ];
            occ.iter()
                .map(|o| (o[0] - p[0]).powi(2) + (o[1] - p[1]).powi(2) + (o[2] - p[2]).powi(2))
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn grid_strategy() -> impl Strategy<Value = ([usize; 3], [f64; 3], Vec<bool>)> {
        (
            1usize..9,
            1usize..9,
            1usize..9,
            0.02f64..0.3,
            0.02f64..0.3,
            0.02f64..0.3,
            0.0f64..0.4,
        )
            .prop_flat_map(|(nx, ny, nz, sx, sy, sz, density)| {
                let n = nx * ny * nz;
                (
                    Just([nx, ny, nz]),
                    Just([sx, sy, sz]),
                    proptest::collection::vec(proptest::bool::weighted(density.max(1e-3)), n),
                )
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        #[test]
        fn equals_brute_force((dims, spacing, occ) in grid_strategy()) {
            let fast = edt(&occ, dims, spacing);
            let slow = edt_brute_force(&occ, dims, spacing);
            for (a, b) in fast.iter().zip(&slow) {
                if b.is_infinite() {
                    prop_assert!(a.is_infinite());
                } else {
                    prop_assert!((a - b).abs() < 1e-9, "{} vs {}", a, b);
                }
            }
        }
    }

    #[test]
    fn empty_full_and_single() {
        let dims = [3, 4, 5];
        let n = 60;
        assert!(
            edt(&vec![false; n], dims, [0.1; 3])
                .iter()
                .all(|d| d.is_infinite())
        );
        assert!(
            edt(&vec![true; n], dims, [0.1; 3])
                .iter()
                .all(|d| *d == 0.0)
        );
        let mut occ = vec![false; n];
        occ[0] = true;
        let d = edt(&occ, dims, [0.1, 0.2, 0.3]);
        let last = d[n - 1];
        let expect = ((0.2f64).powi(2) + (0.6f64).powi(2) + (1.2f64).powi(2)).sqrt();
        assert!((last - expect).abs() < 1e-12);
    }
}
