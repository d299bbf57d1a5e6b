//! L2-regularised logistic regression by truncated Newton (Newton–CG with a backtracking line
//! search; the primal route of liblinear's `-s 0`, Lin, Weng & Keerthi 2008):
//!
//! min ½‖w‖² + C Σ_i log(1 + exp(−y_i w·z_i)),
//!
//! z_i the standardised features with a bias feature 1 (regularised, as the SVMs here). It is
//! the *plug-in* route to F1 of Koyejo et al. (NeurIPS 2014) and Narasimhan et al. (ICML 2014):
//! a calibrated estimate of P(y = 1 | x), thresholded where F1 is best (the validation-tuned
//! operating point), which is F1-consistent where the structural hinge bound is not.
//!
//! Every pass over the rows is a fixed-chunk, ordered reduction, so the result does not depend
//! on the thread count.

use rayon::prelude::*;

use super::data::{CHUNK, Matrix, RawLinear, Standardiser, chunked_sum};
use super::ssvm::dot;

/// Solver settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LogisticSettings {
    /// Cost of each example's log-loss.
    pub c: f64,
    /// Stop when ‖∇f(w)‖ ≤ ε·‖∇f(0)‖.
    pub epsilon: f64,
    /// Newton-step cap.
    pub max_iterations: u32,
}

/// A trained logistic regression.
#[derive(Debug, Clone)]
pub struct LogisticFit {
    /// Weights in the standardised space, bias last.
    pub w: Vec<f64>,
    /// The objective at `w`.
    pub objective: f64,
    /// Newton steps taken.
    pub iterations: u32,
    /// CG steps taken (one pass over the rows each).
    pub cg_steps: u32,
    /// Whether ε was reached before the cap.
    pub converged: bool,
}

/// log(1 + exp(−m)), without overflow.
fn log_loss(m: f64) -> f64 {
    if m > 0.0 {
        (-m).exp().ln_1p()
    } else {
        -m + m.exp().ln_1p()
    }
}

/// σ(m) = 1 / (1 + exp(−m)).
fn sigmoid(m: f64) -> f64 {
    if m >= 0.0 {
        1.0 / (1.0 + (-m).exp())
    } else {
        let e = m.exp();
        e / (1.0 + e)
    }
}

/// `width` sums over `rows` (each with its `coef`), accumulated by `add(acc, row, coef)`:
/// [`chunked_sum`] over the positions in `rows`, so the same bits whatever the thread count.
fn weighted_sum(
    m: &Matrix,
    rows: &[u32],
    coef: &[f64],
    width: usize,
    add: impl Fn(&mut [f64], &[f32], f64) + Sync + Send,
) -> Vec<f64> {
    let positions: Vec<u32> = (0..rows.len() as u32).collect();
    chunked_sum(&positions, width, |k, acc| {
        m.with_row(rows[k] as usize, |r| add(acc, r, coef[k]));
    })
}

/// Σ_k coef_k z_k in the standardised space (bias last), from one pass over the raw rows.
fn weighted_z_sum(m: &Matrix, rows: &[u32], coef: &[f64], st: &Standardiser) -> Vec<f64> {
    let d = m.d;
    let raw = weighted_sum(m, rows, coef, d + 1, |acc, row, ck| {
        if ck != 0.0 {
            for (a, v) in acc.iter_mut().zip(row) {
                *a += ck * f64::from(*v);
            }
            acc[d] += ck;
        }
    });
    let total = raw[d];
    let mut out: Vec<f64> = (0..d)
        .map(|j| (raw[j] - st.mean[j] * total) * st.inv_std[j])
        .collect();
    out.push(total);
    out
}

/// Σ_k D_k z_kj² for every j (bias last): the data part of the Hessian's diagonal.
fn hessian_diagonal(m: &Matrix, rows: &[u32], dk: &[f64], st: &Standardiser) -> Vec<f64> {
    let d = m.d;
    // Per column Σ D x and Σ D x² (raw), then z = (x − μ)·s expanded.
    let t = weighted_sum(m, rows, dk, 2 * d + 1, |acc, row, ck| {
        for (j, v) in row.iter().enumerate() {
            let x = f64::from(*v);
            acc[j] += ck * x;
            acc[d + j] += ck * x * x;
        }
        acc[2 * d] += ck;
    });
    let total = t[2 * d];
    let mut out: Vec<f64> = (0..d)
        .map(|j| {
            let mu = st.mean[j];
            let s2 = st.inv_std[j] * st.inv_std[j];
            (s2 * (t[d + j] - 2.0 * mu * t[j] + mu * mu * total)).max(0.0)
        })
        .collect();
    out.push(total);
    out
}

/// Σ in fixed chunks, ordered.
fn ordered_sum(v: &[f64]) -> f64 {
    v.par_chunks(CHUNK)
        .map(|c| c.iter().sum::<f64>())
        .collect::<Vec<f64>>()
        .iter()
        .sum()
}

/// Train on `rows` of `m` (labels `y` indexed by row), standardised by `st`.
pub fn train(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &LogisticSettings,
) -> LogisticFit {
    train_from(m, y, rows, st, s, None)
}

/// [`train`] from `start` (a solution at a nearby C: Newton then needs a few steps), or from
/// w = 0. The tolerance is relative to the gradient at w = 0 either way.
pub fn train_from(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &LogisticSettings,
    start: Option<&[f64]>,
) -> LogisticFit {
    let dim = m.d + 1;
    let sign: Vec<f64> = rows
        .iter()
        .map(|&i| if y[i as usize] { 1.0 } else { -1.0 })
        .collect();
    let scores = |w: &[f64]| RawLinear::from_standardised(w, st).scores(m, rows);
    let objective = |w: &[f64], sc: &[f64]| -> f64 {
        let losses: Vec<f64> = sc.iter().zip(&sign).map(|(s, y)| log_loss(y * s)).collect();
        0.5 * dot(w, w) + s.c * ordered_sum(&losses)
    };
    // ‖∇f(0)‖ = C·‖Σ −½·y·z‖: the tolerance's reference, whatever the start.
    let half: Vec<f64> = sign.iter().map(|y| -0.5 * y).collect();
    let g_zero = weighted_z_sum(m, rows, &half, st);
    let g0n = s.c * dot(&g_zero, &g_zero).sqrt();
    let mut w = start.map_or_else(|| vec![0.0; dim], <[f64]>::to_vec);
    let mut sc = scores(&w);
    let mut f = objective(&w, &sc);
    let (mut iterations, mut cg_steps) = (0u32, 0u32);
    let converged = loop {
        // ∇f = w + C Σ (σ(y s) − 1) y z; the Hessian's weights D = σ(y s)(1 − σ(y s)).
        let coef: Vec<f64> = sc.iter().zip(&sign).map(|(s, y)| s_c(s * y) * y).collect();
        let dvec: Vec<f64> = sc
            .iter()
            .zip(&sign)
            .map(|(s, y)| {
                let p = sigmoid(s * y);
                p * (1.0 - p)
            })
            .collect();
        let mut g = weighted_z_sum(m, rows, &coef, st);
        for (gj, wj) in g.iter_mut().zip(&w) {
            *gj = s.c * *gj + wj;
        }
        let gn = dot(&g, &g).sqrt();
        if gn <= s.epsilon * g0n || gn == 0.0 {
            break true;
        }
        if iterations >= s.max_iterations {
            break false;
        }
        iterations += 1;
        // CG on H p = −g, to a relative residual min(0.5, √(‖g‖/‖g₀‖)).
        let hv = |v: &[f64]| -> Vec<f64> {
            let zv = scores(v);
            let c: Vec<f64> = zv.iter().zip(&dvec).map(|(a, b)| a * b).collect();
            let mut out = weighted_z_sum(m, rows, &c, st);
            for (o, vj) in out.iter_mut().zip(v) {
                *o = s.c * *o + vj;
            }
            out
        };
        // Preconditioned by H's diagonal (most rows have D ≈ 0 at this imbalance, so H is far
        // from a multiple of I and plain CG needs ~2·dim steps a Newton step).
        let inv_diag: Vec<f64> = hessian_diagonal(m, rows, &dvec, st)
            .iter()
            .map(|h| 1.0 / (1.0 + s.c * h))
            .collect();
        let tol = (gn / g0n).sqrt().min(0.5) * gn;
        let mut p = vec![0.0; dim];
        let mut r: Vec<f64> = g.iter().map(|x| -x).collect();
        let mut zr: Vec<f64> = r.iter().zip(&inv_diag).map(|(a, b)| a * b).collect();
        let mut q = zr.clone();
        let mut rz = dot(&r, &zr);
        for _ in 0..(2 * dim).max(10) {
            if dot(&r, &r).sqrt() <= tol {
                break;
            }
            let hq = hv(&q);
            cg_steps += 1;
            let alpha = rz / dot(&q, &hq);
            for j in 0..dim {
                p[j] += alpha * q[j];
                r[j] -= alpha * hq[j];
            }
            zr = r.iter().zip(&inv_diag).map(|(a, b)| a * b).collect();
            let rz_new = dot(&r, &zr);
            let beta = rz_new / rz;
            rz = rz_new;
            for j in 0..dim {
                q[j] = zr[j] + beta * q[j];
            }
        }
        // Backtracking (Armijo) along p: the scores move linearly, so each trial is O(n).
        let sp = scores(&p);
        let slope = dot(&g, &p);
        let mut t = 1.0;
        let accepted = loop {
            let wt: Vec<f64> = w.iter().zip(&p).map(|(a, b)| a + t * b).collect();
            let st_: Vec<f64> = sc.iter().zip(&sp).map(|(a, b)| a + t * b).collect();
            let ft = objective(&wt, &st_);
            if ft <= f + 1e-4 * t * slope {
                break Some((wt, st_, ft));
            }
            t *= 0.5;
            if t < 1e-10 {
                break None;
            }
        };
        match accepted {
            Some((wt, st_, ft)) => (w, sc, f) = (wt, st_, ft),
            // No decrease along a descent direction: at the optimum to rounding.
            None => break true,
        }
    };
    if std::env::var_os("AFFMAP_LOGISTIC_TRACE").is_some() {
        eprintln!(
            "logistic C={} newton={iterations} cg={cg_steps} objective={f:.6} converged={converged}",
            s.c
        );
    }
    LogisticFit {
        w,
        objective: f,
        iterations,
        cg_steps,
        converged,
    }
}

/// σ(m) − 1, the log-loss's derivative in the margin m.
fn s_c(m: f64) -> f64 {
    sigmoid(m) - 1.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// A small generated problem: two informative features, one noise feature.
    fn problem(n: usize, seed: u64) -> (Matrix, Vec<bool>) {
        let mut rng = Rng::new(seed);
        let mut rows = Vec::new();
        let mut y = Vec::new();
        for _ in 0..n {
            let a = rng.range(-2.0, 2.0) as f32;
            let b = rng.range(-2.0, 2.0) as f32;
            let c = rng.unit() as f32;
            let logit = 2.0 * f64::from(a) - f64::from(b) - 1.0;
            y.push(rng.unit() < sigmoid(logit));
            rows.push(vec![a, b, c]);
        }
        (Matrix::from_rows(&rows), y)
    }

    /// The objective by a naive per-row loop.
    fn naive_objective(m: &Matrix, y: &[bool], st: &Standardiser, c: f64, w: &[f64]) -> f64 {
        let mut z = vec![0.0; m.d + 1];
        let mut loss = 0.0;
        for (i, &yi) in y.iter().enumerate() {
            m.with_row(i, |r| st.z_into(r, &mut z));
            let sgn = if yi { 1.0 } else { -1.0 };
            loss += (1.0 + (-sgn * dot(w, &z)).exp()).ln();
        }
        0.5 * dot(w, w) + c * loss
    }

    #[test]
    fn reaches_the_optimum_and_is_thread_count_independent() {
        // More rows than three reduction chunks, so the thread count could matter.
        let (m, y) = problem(3 * CHUNK + 1000, 7);
        let rows: Vec<u32> = (0..m.n as u32).collect();
        let st = Standardiser::fit(&m, &rows);
        let s = LogisticSettings {
            c: 0.1,
            epsilon: 1e-8,
            max_iterations: 100,
        };
        let fit = train(&m, &y, &rows, &st, &s);
        assert!(fit.converged, "{fit:?}");
        let f = naive_objective(&m, &y, &st, s.c, &fit.w);
        assert!(
            (f - fit.objective).abs() < 1e-9 * f,
            "{f} {}",
            fit.objective
        );
        // Optimality: every coordinate perturbation raises the objective (convex, so a local
        // check at a small step suffices), and the naive gradient is ~0.
        for j in 0..fit.w.len() {
            for h in [1e-4, -1e-4] {
                let mut w = fit.w.clone();
                w[j] += h;
                assert!(
                    naive_objective(&m, &y, &st, s.c, &w) >= f - 1e-9,
                    "coordinate {j}"
                );
            }
        }
        // The informative weights have the generating signs; the noise weight is small.
        assert!(
            fit.w[0] > 0.5 && fit.w[1] < -0.3 && fit.w[2].abs() < 0.2,
            "{:?}",
            fit.w
        );
        for threads in [1, 3] {
            let other = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| train(&m, &y, &rows, &st, &s));
            assert_eq!(other.w, fit.w, "{threads} threads");
        }
    }

    #[test]
    fn separable_data_stays_finite() {
        let rows_x: Vec<Vec<f32>> = (0..200).map(|i| vec![i as f32]).collect();
        let y: Vec<bool> = (0..200).map(|i| i >= 100).collect();
        let m = Matrix::from_rows(&rows_x);
        let rows: Vec<u32> = (0..200).collect();
        let st = Standardiser::fit(&m, &rows);
        let fit = train(
            &m,
            &y,
            &rows,
            &st,
            &LogisticSettings {
                c: 10.0,
                epsilon: 1e-6,
                max_iterations: 100,
            },
        );
        assert!(
            fit.w.iter().all(|w| w.is_finite()) && fit.w[0] > 0.0,
            "{fit:?}"
        );
    }
}
