//! The linear SVM of [`super::dcd`] — min P(w) = ½‖w‖² + Σ_i C_i max(0, 1 − y_i w·z_i), the
//! same z (standardised features and a bias feature 1), the same per-class or per-example
//! costs — solved in the primal by cutting planes with a line search (OCAS, Franc &
//! Sonnenburg, JMLR 2009), the S-SVM's solver ([`super::ssvm`]) with the hinge loss as its
//! risk, stopped by a certified relative duality gap.
//!
//! With S = Σ_i C_i and the risk R(w) = (1/S)·Σ_i C_i max(0, 1 − y_i w·z_i), P = ½‖w‖² + S·R.
//! At a point with margin violators V the plane R(w′) ≥ Δ − w′·g, Δ = (1/S)Σ_V C_i,
//! g = (1/S)Σ_V C_i y_i z_i, is exact there. The working-set model's dual value D is a lower
//! bound of min P, so the run stops when P(w_b) − D ≤ `tolerance`·P(w_b): w_b's objective is
//! then within that fraction of the optimum — a guarantee the dual coordinate descent's
//! projected-gradient test does not give (measured in the README: at liblinear's ε = 0.1 and
//! the class costs of the different-cost SVM its fits were 0.1–79 % from the optimum).
//!
//! Each iteration scores the training rows once (at the working-set solution) and sums the
//! violators' rows once (the plane); sums are over fixed chunks in order, so the bits do not
//! depend on the thread count.

use rayon::prelude::*;

use super::data::{CHUNK, Matrix, RawLinear, Standardiser, chunked_total};
use super::dcd::DcdSettings;
use super::qp::WorkingSetDual;
use super::ssvm::{MU, combine, dot, lerp};

/// A cutting-plane fit.
#[derive(Debug, Clone)]
pub struct CpFit {
    /// Weights in the standardised space, bias last.
    pub w: Vec<f64>,
    /// The positive examples' part of w: w is a mix of the planes, each a sum over its
    /// violators, and this is the same mix of the sums over their positives (what Z-SVM
    /// shifts, as it shifts Σ_{y_i = +1} α_i z_i of the dual solution).
    pub positive_part: Vec<f64>,
    /// Iterations (one scoring pass and one plane each).
    pub iterations: u32,
    /// Whether the relative gap reached the tolerance before the cap.
    pub converged: bool,
    /// P(w) and the bound D at the end.
    pub primal: f64,
    /// The lower bound of min P at the end.
    pub dual: f64,
    /// Seconds this fit took (on a path, its own multiplier's iterations).
    pub seconds: f64,
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpSettings {
    /// The relative duality gap: stop when P(w) − D ≤ this × P(w).
    pub gap: f64,
    /// The iteration cap.
    pub max_iterations: u32,
    /// A plane whose α has been 0 for this many iterations leaves the working set.
    pub drop_after: u32,
}

/// One plane: Δ, g and g's positive part.
struct Plane {
    delta: f64,
    g: Vec<f64>,
    g_pos: Vec<f64>,
    /// How many rows violated the margin where it was taken.
    violators: usize,
}

/// Train on `rows` with the costs of `s` (its ε, sweep cap, seed and shrinking are the dual
/// solver's and unused), as `cp` says when to stop.
pub fn train(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &DcdSettings,
    cp: CpSettings,
) -> CpFit {
    train_path(m, y, rows, st, s, &[1.0], cp).remove(0)
}

/// Train at every cost multiplier of `scales` — example k's cost `scales[i] · s.cost(k)` — each
/// to the certified gap of `cp`, returned in the order given.
///
/// The multipliers are solved in increasing order, each warm-started from the previous one:
/// with every cost scaled alike the normalised risk R = Σ C_k·hinge_k / Σ C_k is the same
/// function, so every plane found so far is still a lower bound of it. The working set
/// carries over (its α rescaled to the new box, a feasible start, so its bound is valid from
/// the first step) and the previous solution is the starting point.
pub fn train_path(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &DcdSettings,
    scales: &[f64],
    cp: CpSettings,
) -> Vec<CpFit> {
    let CpSettings {
        gap: tolerance,
        max_iterations,
        drop_after,
    } = cp;
    let n = rows.len();
    let dim = m.d + 1;
    let cost: Vec<f64> = (0..n).map(|k| s.cost(k, y[rows[k] as usize])).collect();
    let sgn: Vec<f64> = rows
        .iter()
        .map(|&i| if y[i as usize] { 1.0 } else { -1.0 })
        .collect();
    let total: f64 = cost.iter().sum();
    // R and the planes are in units of the base costs' total; P at multiplier μ is
    // ½‖w‖² + μ·norm·R.
    let norm = if total > 0.0 { total } else { 1.0 };
    let risk = |sc: &[f64]| -> f64 {
        chunked_total(n, |ks| {
            ks.map(|k| cost[k] * (1.0 - sgn[k] * sc[k]).max(0.0))
                .sum::<f64>()
        }) / norm
    };
    let plane_at = |sc: &[f64]| -> Plane {
        let v = violator_sums(m, rows, &cost, &sgn, y, sc);
        let delta = v.cost / norm;
        let to_z = |raw: &[f64], w: f64| -> Vec<f64> {
            let mut g: Vec<f64> = (0..m.d)
                .map(|j| (raw[j] - w * st.mean[j]) * st.inv_std[j] / norm)
                .collect();
            g.push(w / norm);
            g
        };
        Plane {
            delta,
            g: to_z(&v.all, v.weight),
            g_pos: to_z(&v.pos, v.weight_pos),
            violators: v.count,
        }
    };
    let mut order: Vec<usize> = (0..scales.len()).collect();
    order.sort_by(|&a, &b| scales[a].total_cmp(&scales[b]).then(a.cmp(&b)));
    // w_b and its positives' part wp_b: every point is a mix of the planes, so its part is
    // the same mix of theirs.
    let mut w_b = vec![0.0; dim];
    let mut wp_b = vec![0.0; dim];
    let mut s_b = vec![0.0; n];
    let mut r_b = risk(&s_b);
    let mut ws = WorkingSetDual::new(norm * order.first().map_or(1.0, |&i| scales[i]));
    let mut planes: Vec<Plane> = Vec::new();
    let mut idle: Vec<u32> = Vec::new();
    let mut next = Some(plane_at(&s_b));
    let trace = std::env::var_os("AFFMAP_CP_TRACE").is_some();
    let mut fits: Vec<Option<CpFit>> = vec![None; scales.len()];
    for ci in order {
        let scale = norm * scales[ci];
        let primal = |w: &[f64], r: f64| 0.5 * dot(w, w) + scale * r;
        if ws.c() != scale {
            ws.set_c(scale);
        }
        let mut p_b = primal(&w_b, r_b);
        let mut iterations = 0;
        let mut converged = false;
        let mut dual = 0.0;
        let started = std::time::Instant::now();
        while iterations < max_iterations {
            iterations += 1;
            // A new plane (none at the first step of a warm start: the working set's own
            // solution at the new box comes first).
            if let Some(pl) = next.take() {
                let mut row: Vec<f64> = planes.iter().map(|p| dot(&p.g, &pl.g)).collect();
                row.push(dot(&pl.g, &pl.g));
                ws.push(pl.delta, &row);
                planes.push(pl);
                idle.push(0);
            }
            // The working set solved to a tenth of the gap asked for (in risk units).
            ws.solve(
                0.1 * tolerance * p_b.abs() / scale,
                1000.max(20 * planes.len()),
            );
            dual = ws.objective();
            if trace && (iterations % 10 == 1 || p_b - dual <= tolerance * p_b.abs()) {
                eprintln!(
                    "hinge_cp n={n} c_neg={} it={iterations} planes={} P={p_b:.6e} D={dual:.6e} \
                     gap={:.3e} violators={} t={:.1}s",
                    scales[ci] * s.c_neg,
                    planes.len(),
                    (p_b - dual) / p_b.abs().max(f64::MIN_POSITIVE),
                    planes.last().map_or(0, |p| p.violators),
                    started.elapsed().as_secs_f64()
                );
            }
            if p_b - dual <= tolerance * p_b.abs() {
                converged = true;
                break;
            }
            let w_t = combine(ws.alpha(), planes.iter().map(|p| p.g.as_slice()), dim);
            let wp_t = combine(ws.alpha(), planes.iter().map(|p| p.g_pos.as_slice()), dim);
            let s_t = RawLinear::from_standardised(&w_t, st).scores(m, rows);
            // The best point on the segment [w_b, w_t]: ½‖w(t)‖² is a quadratic in t and the
            // risk a sum over the two score vectors, so no point of the line is built until
            // the best is known.
            let (bb, bd, dd) = {
                let d: Vec<f64> = w_t.iter().zip(&w_b).map(|(t, b)| t - b).collect();
                (dot(&w_b, &w_b), dot(&w_b, &d), dot(&d, &d))
            };
            let line_risk = |t: f64| -> f64 {
                chunked_total(n, |ks| {
                    ks.map(|k| {
                        let sc = s_b[k] + t * (s_t[k] - s_b[k]);
                        cost[k] * (1.0 - sgn[k] * sc).max(0.0)
                    })
                    .sum::<f64>()
                }) / norm
            };
            let f = |t: f64| 0.5 * (bb + 2.0 * t * bd + t * t * dd) + scale * line_risk(t);
            let (t, p_t) = super::ssvm::golden_min(f, p_b);
            if t > 0.0 {
                lerp_into(&mut w_b, &w_t, t);
                lerp_into(&mut s_b, &s_t, t);
                lerp_into(&mut wp_b, &wp_t, t);
                p_b = p_t;
                r_b = risk(&s_b);
            }
            // The next plane at w_c = w_b + μ·(w_t − w_b).
            let w_c = lerp(&w_b, &w_t, MU);
            let s_c = lerp(&s_b, &s_t, MU);
            let r_c = risk(&s_c);
            let p_c = primal(&w_c, r_c);
            next = Some(plane_at(&s_c));
            if p_c < p_b {
                (w_b, s_b, p_b, r_b) = (w_c, s_c, p_c, r_c);
                lerp_into(&mut wp_b, &wp_t, MU);
            }
            // Idle planes (α exactly 0 for `drop_after` iterations) leave the working set.
            let keep: Vec<bool> = ws
                .alpha()
                .iter()
                .zip(idle.iter_mut())
                .map(|(a, i)| {
                    *i = if *a > 0.0 { 0 } else { *i + 1 };
                    *i <= drop_after
                })
                .collect();
            if keep.iter().any(|k| !k) {
                ws.retain(&keep);
                let mut k = 0;
                planes.retain(|_| {
                    k += 1;
                    keep[k - 1]
                });
                idle.retain(|i| *i <= drop_after);
            }
        }
        fits[ci] = Some(CpFit {
            positive_part: wp_b.clone(),
            w: w_b.clone(),
            iterations,
            converged,
            primal: p_b,
            dual,
            seconds: started.elapsed().as_secs_f64(),
        });
    }
    fits.into_iter().flatten().collect()
}

fn lerp_into(a: &mut [f64], b: &[f64], t: f64) {
    for (x, y) in a.iter_mut().zip(b) {
        *x += t * (y - *x);
    }
}

/// Sums over the margin violators at some scores.
struct Violators {
    /// Σ_V c_k y_k x_k (raw features).
    all: Vec<f64>,
    /// The same over the positive violators.
    pos: Vec<f64>,
    /// Σ_V c_k y_k.
    weight: f64,
    /// The same over the positive violators.
    weight_pos: f64,
    /// Σ_V c_k (the plane's Δ times S).
    cost: f64,
    /// |V|.
    count: usize,
}

/// [`Violators`] at scores `sc`, in one pass (fixed chunks, in order).
fn violator_sums(
    m: &Matrix,
    rows: &[u32],
    cost: &[f64],
    sgn: &[f64],
    y: &[bool],
    sc: &[f64],
) -> Violators {
    let d = m.d;
    let n = rows.len();
    let zero = || Violators {
        all: vec![0.0; d],
        pos: vec![0.0; d],
        weight: 0.0,
        weight_pos: 0.0,
        cost: 0.0,
        count: 0,
    };
    let starts: Vec<usize> = (0..n).step_by(CHUNK).collect();
    let parts: Vec<Violators> = starts
        .par_iter()
        .map(|&a| {
            let mut v = zero();
            for k in a..(a + CHUNK).min(n) {
                if sgn[k] * sc[k] >= 1.0 {
                    continue;
                }
                let i = rows[k] as usize;
                let wk = cost[k] * sgn[k];
                let is_pos = y[i];
                let (all, pos) = (&mut v.all, &mut v.pos);
                m.with_parts(i, |head, idx, val| {
                    for (j, x) in head.iter().enumerate() {
                        let x = wk * f64::from(*x);
                        all[j] += x;
                        if is_pos {
                            pos[j] += x;
                        }
                    }
                    let off = head.len();
                    for (j, x) in idx.iter().zip(val) {
                        let x = wk * f64::from(f32::from(*x) / 127.0);
                        all[off + usize::from(*j)] += x;
                        if is_pos {
                            pos[off + usize::from(*j)] += x;
                        }
                    }
                });
                v.weight += wk;
                v.cost += cost[k];
                v.count += 1;
                if is_pos {
                    v.weight_pos += wk;
                }
            }
            v
        })
        .collect();
    let mut total = zero();
    for p in parts {
        for (t, x) in total.all.iter_mut().zip(p.all) {
            *t += x;
        }
        for (t, x) in total.pos.iter_mut().zip(p.pos) {
            *t += x;
        }
        total.weight += p.weight;
        total.weight_pos += p.weight_pos;
        total.cost += p.cost;
        total.count += p.count;
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;
    use crate::learn::dcd;

    /// The same optimum as the dual coordinate descent run to a tight ε, within the relative
    /// gap asked for, with class costs and with per-example costs, dense and sparse rows.
    #[test]
    fn reaches_the_dual_solvers_optimum_within_its_certified_gap() {
        let mut rng = Rng::new(11);
        for case in 0..6 {
            let (n, d) = (400 + 50 * case, 5);
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
                .collect();
            let y: Vec<bool> = rows
                .iter()
                .map(|r| f64::from(r[0]) - 0.5 * f64::from(r[3]) + 0.9 * rng.normal() > 1.6)
                .collect();
            let m = Matrix::from_rows(&rows);
            let all: Vec<u32> = (0..n as u32).collect();
            let st = Standardiser::fit(&m, &all);
            let s = DcdSettings {
                c_pos: [1.0, 20.0, 80.0][case % 3],
                c_neg: [1.0, 0.5, 0.1][case % 3],
                epsilon: 1e-7,
                max_epochs: 1_000_000,
                example_costs: (case >= 4).then(|| (0..n).map(|_| rng.range(0.1, 5.0)).collect()),
                ..DcdSettings::default()
            };
            let exact = dcd::train(&m, &y, &all, &st, &s);
            let p_star = dcd::primal_objective(&m, &y, &all, &st, &s, &exact.w);
            let d_star = dcd::dual_objective(&exact.alpha, &exact.w);
            assert!(
                (p_star - d_star) / p_star < 1e-6,
                "case {case}: the reference is not tight"
            );
            let cp = CpSettings {
                gap: 1e-4,
                max_iterations: 10_000,
                drop_after: 20,
            };
            let fit = train(&m, &y, &all, &st, &s, cp);
            assert!(fit.converged, "case {case}");
            let p = dcd::primal_objective(&m, &y, &all, &st, &s, &fit.w);
            assert!(
                (p - fit.primal).abs() <= 1e-9 * p,
                "case {case}: {p} vs {}",
                fit.primal
            );
            assert!(
                fit.dual <= p_star * (1.0 + 1e-9),
                "case {case}: the bound is not a bound"
            );
            assert!(
                p <= p_star * (1.0 + 1e-4) && p >= p_star * (1.0 - 1e-9),
                "case {case}: {p} vs {p_star}"
            );
        }
    }

    /// A warm-started path over cost multipliers reaches every multiplier's optimum within the
    /// certified gap (each against the dual solver run tight at those costs), in the order
    /// asked for, in fewer iterations in all than cold fits.
    #[test]
    fn a_path_over_cost_multipliers_reaches_each_optimum() {
        let mut rng = Rng::new(23);
        let (n, d) = (600, 5);
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = rows
            .iter()
            .map(|r| f64::from(r[1]) + 0.4 * f64::from(r[2]) + 0.8 * rng.normal() > 1.4)
            .collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let st = Standardiser::fit(&m, &all);
        let base = DcdSettings {
            c_pos: 6.0,
            c_neg: 1.0,
            ..DcdSettings::default()
        };
        let cp = CpSettings {
            gap: 1e-4,
            max_iterations: 10_000,
            drop_after: 20,
        };
        let scales = [0.1, 0.01, 1.0];
        let path = train_path(&m, &y, &all, &st, &base, &scales, cp);
        assert_eq!(path.len(), 3);
        let mut cold_iterations = 0;
        for (fit, &c) in path.iter().zip(&scales) {
            let s = DcdSettings {
                c_pos: c * base.c_pos,
                c_neg: c * base.c_neg,
                epsilon: 1e-7,
                max_epochs: 1_000_000,
                ..DcdSettings::default()
            };
            let exact = dcd::train(&m, &y, &all, &st, &s);
            let p_star = dcd::primal_objective(&m, &y, &all, &st, &s, &exact.w);
            let p = dcd::primal_objective(&m, &y, &all, &st, &s, &fit.w);
            assert!(fit.converged, "C×{c}");
            assert!(
                (p - fit.primal).abs() <= 1e-9 * p,
                "C×{c}: {p} vs {}",
                fit.primal
            );
            assert!(fit.dual <= p_star * (1.0 + 1e-9), "C×{c}: not a bound");
            assert!(p <= p_star * (1.0 + 1e-4), "C×{c}: {p} vs {p_star}");
            let cold = train(&m, &y, &all, &st, &s, cp);
            cold_iterations += cold.iterations;
        }
        let warm: u32 = path.iter().map(|f| f.iterations).sum();
        assert!(warm < cold_iterations, "{warm} vs {cold_iterations}");
    }
}
