//! S-SVM training at the scale of an earlier reference measurement: 1.29 M examples × 64 dense
//! f32 features at 1 : 523, trained to its certified gap ε (not for a fixed number of
//! iterations: a speed claim compares equal results, so compare the time to the same ε and
//! primal with another solver run on the same data).
//!
//! The data are synthetic but shaped like affmap's features: 15 distance-like columns (metres,
//! ≥ 0), 15 binary collision columns and 34 normal-like columns in [−1, 1], labelled positive
//! for the top 1/524 of a planted linear score plus noise (so the classes overlap, as real
//! affordance data do).
//!
//! Prints: status, iterations, primal, gap, time per iteration split into scoring / argmax / plane / QP, total time,
//! peak memory; the argmax speed-up over the O(n₊·n₋) oracle on the very same inputs; and our
//! liblinear-algorithm SVM (dual coordinate descent) on the same data for comparison.
//!
//! `cargo bench -p affmap-stages --bench ssvm` (AFFMAP_BENCH_N: examples, AFFMAP_BENCH_D:
//! features, default 64; AFFMAP_BENCH_C: the S-SVM's C, default 10; AFFMAP_BENCH_EPS: ε in
//! loss units, default 0.001 = SVM-perf's `-e 0.1`).
#![allow(clippy::unwrap_used, clippy::print_stdout, missing_docs)]

use std::time::Instant;

use stages::core::rng::Rng;
use stages::learn::contingency::{TableLoss, Tables, argmax, argmax_oracle};
use stages::learn::data::{Matrix, RawLinear, Standardiser};
use stages::learn::dcd::{self, DcdSettings};
use stages::learn::ssvm::{self, SsvmSettings};
use stages::peak_rss_mb;

fn data(n: usize, dim: usize) -> (Matrix, Vec<bool>) {
    let mut rng = Rng::new(2024);
    let w_star: Vec<f64> = (0..dim).map(|_| rng.normal()).collect();
    let mut x = Vec::with_capacity(n * dim);
    let mut s = Vec::with_capacity(n);
    for _ in 0..n {
        let mut t = 0.0;
        for (j, wj) in w_star.iter().enumerate() {
            let v = if j < 15 {
                (rng.normal() * 0.3 + 0.4).abs()
            } else if j < 30 {
                f64::from(u8::from(rng.chance(0.2)))
            } else {
                rng.range(-1.0, 1.0)
            };
            x.push(v as f32);
            t += v * wj;
        }
        s.push(t + 1.5 * rng.normal());
    }
    let mut sorted = s.clone();
    sorted.sort_unstable_by(|a, b| b.total_cmp(a));
    let cut = sorted[n / 524];
    let y = s.iter().map(|v| *v > cut).collect();
    (Matrix::dense(n, dim, x), y)
}

fn main() {
    let n: usize = std::env::var("AFFMAP_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_290_000);
    let dim: usize = std::env::var("AFFMAP_BENCH_D")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let threads = rayon::current_num_threads();
    let t = Instant::now();
    let (m, y) = data(n, dim);
    let p = y.iter().filter(|v| **v).count();
    println!(
        "data: {n} examples × {dim} features, {p} positives (1:{:.0}), generated in {:.1} s, {threads} threads",
        (n - p) as f64 / p as f64,
        t.elapsed().as_secs_f64()
    );
    let rows: Vec<u32> = (0..n as u32).collect();
    let st = Standardiser::fit(&m, &rows);

    // 1. The S-SVM to its gap ε.
    let env = |k: &str, d: f64| -> f64 {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let settings = SsvmSettings {
        c: env("AFFMAP_BENCH_C", 10.0),
        epsilon: env("AFFMAP_BENCH_EPS", 1e-3),
        ..SsvmSettings::default()
    };
    let t = Instant::now();
    let fit = ssvm::train(&m, &y, &rows, &st, &settings);
    let total = t.elapsed().as_secs_f64();
    let its = &fit.iterates;
    let k = (its.len() - 1).max(1) as f64;
    let sum = |f: fn(&ssvm::Iterate) -> f64| its.iter().map(f).sum::<f64>();
    let (ts, ta, tp, tq) = (
        sum(|i| i.time_score_s),
        sum(|i| i.time_argmax_s),
        sum(|i| i.time_plane_s),
        sum(|i| i.time_qp_s),
    );
    let last = its.last().unwrap();
    println!(
        "S-SVM (F1 loss, C = {}, ε = {}): {:?} after {} iterations in {total:.2} s = {:.1} ms/iteration \
         (scoring {:.1} ms, argmax incl. line search {:.1} ms, plane {:.1} ms, QP {:.1} ms); \
         primal {:.6}, gap {:.2e}, ξ {:.5}, P(0) {:.4}, training F1 at 0: {:.3}, best {:.3}; peak RSS {:.0} MB",
        settings.c,
        settings.epsilon,
        fit.stop,
        its.len() - 1,
        1e3 * total / k,
        1e3 * ts / k,
        1e3 * ta / k,
        1e3 * tp / k,
        1e3 * tq / k,
        last.primal,
        last.gap,
        last.slack,
        fit.primal_at_zero,
        last.train_f1,
        its.iter().map(|i| i.train_f1).fold(0.0, f64::max),
        peak_rss_mb()
    );
    // 2. The argmax alone, fast vs oracle, on the scores of the iterate half-way through.
    let w = &its[its.len() / 2].w;
    let scores = RawLinear::from_standardised(w, &st).scores(&m, &rows);
    let pos: Vec<f64> = scores
        .iter()
        .zip(&y)
        .filter(|x| *x.1)
        .map(|x| *x.0)
        .collect();
    let neg: Vec<f64> = scores
        .iter()
        .zip(&y)
        .filter(|x| !*x.1)
        .map(|x| *x.0)
        .collect();
    let tables = Tables::new(pos, neg, 1.0 / p as f64);
    let t = Instant::now();
    let reps = 20;
    let mut fast = None;
    for _ in 0..reps {
        fast = Some(argmax(&tables, &TableLoss::F1));
    }
    let t_fast = t.elapsed().as_secs_f64() / f64::from(reps);
    let t = Instant::now();
    let slow = argmax_oracle(&tables, &TableLoss::F1);
    let t_slow = t.elapsed().as_secs_f64();
    let fast = fast.unwrap();
    println!(
        "argmax on sorted scores ({} × {} tables): ours {:.3} ms, O(n₊·n₋) oracle {:.2} s: {:.0}× faster; \
         same table: {} (a = {}, b = {}), objectives {:.12} / {:.12}",
        p + 1,
        n - p + 1,
        1e3 * t_fast,
        t_slow,
        t_slow / t_fast,
        (fast.a, fast.b) == (slow.a, slow.b),
        fast.a,
        fast.b,
        fast.objective,
        slow.objective
    );

    // 3. The liblinear algorithm on the same data (C = 1 per example, ε = 0.1: liblinear's
    // defaults).
    let s = DcdSettings::default();
    let t = Instant::now();
    let f = dcd::train(&m, &y, &rows, &st, &s);
    let t_dcd = t.elapsed().as_secs_f64();
    let obj = dcd::primal_objective(&m, &y, &rows, &st, &s, &f.w);
    println!(
        "linear SVM by dual coordinate descent (liblinear's algorithm and defaults): {t_dcd:.2} s, \
         {} sweeps, converged {}, primal objective {obj:.1}; peak RSS {:.0} MB",
        f.epochs,
        f.converged,
        peak_rss_mb()
    );
}
