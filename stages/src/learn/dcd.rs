//! A linear L1-loss SVM by dual coordinate descent with shrinking — the liblinear algorithm
//! (Hsieh, Chang, Lin, Keerthi & Sundararajan 2008, Algorithm 3) — with a cost per class:
//!
//! min ½‖w‖² + Σ_i C_{y_i} max(0, 1 − y_i w·z_i),
//!
//! z_i the standardised features with a bias feature 1 (regularised, as liblinear's `-B 1`).
//! (or a cost per example). The dual variables α_i ∈ [0, C_i] are updated one at a time in a seeded random order;
//! variables at a bound whose projected gradient points outwards past the previous sweep's
//! extremes are shrunk away, and the run stops when the projected-gradient spread is below ε on
//! the full set. Sequential, so deterministic for a seed whatever the thread count.

use serde::{Deserialize, Serialize};

use rayon::prelude::*;

use super::affine::{Affine, AffineVec};
use super::data::{Matrix, RawLinear, Standardiser, chunked_total};
use super::ssvm::dot;
use crate::core::rng::Rng;

/// Solver settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DcdSettings {
    /// Cost of a positive example's slack.
    pub c_pos: f64,
    /// Cost of a negative example's slack.
    pub c_neg: f64,
    /// Stop when max PG − min PG ≤ ε (liblinear's default is 0.1).
    pub epsilon: f64,
    /// Sweep cap.
    pub max_epochs: u32,
    /// Shuffling seed.
    pub seed: u64,
    /// Shrinking on/off.
    pub shrinking: bool,
    /// Per-example costs, in the order of the training rows; they replace the class costs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub example_costs: Option<Vec<f64>>,
}

impl DcdSettings {
    /// The cost of training example `k` (position in the rows) with label `y`.
    #[inline]
    pub fn cost(&self, k: usize, y: bool) -> f64 {
        match &self.example_costs {
            Some(c) => c[k],
            None if y => self.c_pos,
            None => self.c_neg,
        }
    }
}

impl Default for DcdSettings {
    fn default() -> Self {
        Self {
            c_pos: 1.0,
            c_neg: 1.0,
            epsilon: 0.1,
            max_epochs: 1000,
            seed: 1,
            shrinking: true,
            example_costs: None,
        }
    }
}

/// A trained linear SVM.
#[derive(Debug, Clone)]
pub struct DcdFit {
    /// Weights in the standardised space, bias last.
    pub w: Vec<f64>,
    /// Dual variables, in the order of the training rows.
    pub alpha: Vec<f64>,
    /// Sweeps done.
    pub epochs: u32,
    /// Whether ε was reached before the sweep cap.
    pub converged: bool,
    /// The relative duality gap (P(w) − D) / P(w) where the solver stopped: a certificate
    /// that w's objective is within this fraction of the optimum, whatever the stopping test.
    pub relative_gap: f64,
    /// The positive examples' part of w when the solver gives it directly (cutting planes,
    /// which keep no α per example); else it is worked out from α.
    pub positive: Option<Vec<f64>>,
}

impl DcdFit {
    /// The part of w contributed by positive examples (Σ_{y_i = +1} α_i z_i), used by Z-SVM.
    pub fn positive_part(
        &self,
        m: &Matrix,
        y: &[bool],
        rows: &[u32],
        st: &Standardiser,
    ) -> Vec<f64> {
        if let Some(p) = &self.positive {
            return p.clone();
        }
        let aff = Affine::new(st, 1.0);
        let mut wp = AffineVec::zeros(&aff);
        for (k, &i) in rows.iter().enumerate() {
            if y[i as usize] && self.alpha[k] > 0.0 {
                wp.add_row(&aff, m, i as usize, self.alpha[k]);
            }
        }
        wp.to_dense(&aff)
    }
}

/// The primal objective of `w` on `rows`.
pub fn primal_objective(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &DcdSettings,
    w: &[f64],
) -> f64 {
    let sc = RawLinear::from_standardised(w, st).scores(m, rows);
    let loss = chunked_total(rows.len(), |ks| {
        ks.map(|k| {
            let yi = y[rows[k] as usize];
            let sgn = if yi { 1.0 } else { -1.0 };
            s.cost(k, yi) * (1.0 - sgn * sc[k]).max(0.0)
        })
        .sum::<f64>()
    });
    0.5 * dot(w, w) + loss
}

/// (P(w) − D(α)) / P(w): w's objective is within this fraction of the optimum (0 when P is 0).
pub fn relative_gap(primal: f64, dual: f64) -> f64 {
    if primal > 0.0 {
        ((primal - dual) / primal).max(0.0)
    } else {
        0.0
    }
}

/// The dual objective D(α) = Σ α_i − ½‖w‖² of a solver state whose w is Σ α_i y_i z_i: a lower
/// bound of the primal optimum, so [`primal_objective`] of w minus it bounds how far w is from
/// optimal (the duality gap; the projected-gradient test that stops [`train`] does not bound
/// it).
pub fn dual_objective(alpha: &[f64], w: &[f64]) -> f64 {
    alpha.iter().sum::<f64>() - 0.5 * dot(w, w)
}

/// Sweeps between two duality-gap lines of `AFFMAP_DCD_TRACE`.
const TRACE_EVERY: u32 = 10;

/// What one coordinate step did.
enum Step {
    /// The variable left the active set.
    Shrunk,
    /// Its projected gradient, and its new value if it moved.
    Done(f64, Option<f64>),
}

/// Train on `rows`. Each step reads the row's stored values only ([`super::affine`]): w is
/// kept as w̃ + γ·u, so a step costs the row's non-zeros, not the d columns of its dense
/// standardised form.
pub fn train(m: &Matrix, y: &[bool], rows: &[u32], st: &Standardiser, s: &DcdSettings) -> DcdFit {
    let aff = Affine::new(st, 1.0);
    let n = rows.len();
    let mut w = AffineVec::zeros(&aff);
    let mut alpha = vec![0.0; n];
    // Per row: p = u·(a ⊙ x) and Q_ii = ‖z_i‖² (each row's own sums: thread-count free).
    let (p, qd): (Vec<f64>, Vec<f64>) = rows
        .par_iter()
        .map(|&i| {
            let c = aff.consts(m, i as usize);
            (c.p, aff.z_norm2(c))
        })
        .unzip();
    let mut rng = Rng::new(s.seed);
    let mut active: Vec<usize> = (0..n).collect();
    let mut active_len = n;
    let (mut pg_max_old, mut pg_min_old) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut epochs = 0;
    let mut converged = false;
    // A diagnostic, as the S-SVM's AFFMAP_SSVM_TRACE: every few sweeps, P(w), D(α) and their
    // relative gap on stderr (reads the state only: the fit is the same bits with or without).
    let trace = std::env::var_os("AFFMAP_DCD_TRACE").is_some();
    while epochs < s.max_epochs {
        epochs += 1;
        w.refresh(&aff);
        rng.shuffle(&mut active[..active_len]);
        let (mut pg_max, mut pg_min) = (f64::NEG_INFINITY, f64::INFINITY);
        let mut k = 0;
        while k < active_len {
            let idx = active[k];
            let row = rows[idx] as usize;
            let yi = y[row];
            let sgn = if yi { 1.0 } else { -1.0 };
            let u = s.cost(idx, yi);
            let a = alpha[idx];
            let step = m.with_parts(row, |h, ix, v| {
                let g = sgn * w.dot_parts(&aff, h, ix, v, p[idx]) - 1.0;
                let mut pg = 0.0;
                if a == 0.0 {
                    if s.shrinking && g > pg_max_old {
                        return Step::Shrunk;
                    } else if g < 0.0 {
                        pg = g;
                    }
                } else if a == u {
                    if s.shrinking && g < pg_min_old {
                        return Step::Shrunk;
                    } else if g > 0.0 {
                        pg = g;
                    }
                } else {
                    pg = g;
                }
                if pg.abs() > 1e-12 {
                    let new = (a - g / qd[idx]).clamp(0.0, u);
                    w.add_parts(&aff, h, ix, v, (new - a) * sgn, p[idx]);
                    Step::Done(pg, Some(new))
                } else {
                    Step::Done(pg, None)
                }
            });
            match step {
                Step::Shrunk => {
                    active_len -= 1;
                    active.swap(k, active_len);
                    continue;
                }
                Step::Done(pg, new) => {
                    pg_max = pg_max.max(pg);
                    pg_min = pg_min.min(pg);
                    if let Some(new) = new {
                        alpha[idx] = new;
                    }
                }
            }
            k += 1;
        }
        if pg_max - pg_min <= s.epsilon {
            if active_len == n {
                converged = true;
                break;
            }
            // Re-check every variable without shrinking.
            active_len = n;
            pg_max_old = f64::INFINITY;
            pg_min_old = f64::NEG_INFINITY;
            continue;
        }
        if trace && epochs % TRACE_EVERY == 0 {
            let wd = w.to_dense(&aff);
            let primal = primal_objective(m, y, rows, st, s, &wd);
            let dual = dual_objective(&alpha, &wd);
            eprintln!(
                "dcd n={n} c+={} c-={} epoch {epochs}: P {primal:.6e} D {dual:.6e} relative gap \
                 {:.3e} active {active_len} pg spread {:.3e}",
                s.c_pos,
                s.c_neg,
                (primal - dual) / primal.abs(),
                pg_max - pg_min
            );
        }
        pg_max_old = if pg_max <= 0.0 { f64::INFINITY } else { pg_max };
        pg_min_old = if pg_min >= 0.0 {
            f64::NEG_INFINITY
        } else {
            pg_min
        };
    }
    let w = w.to_dense(&aff);
    let primal = primal_objective(m, y, rows, st, s, &w);
    let dual = dual_objective(&alpha, &w);
    let relative_gap = relative_gap(primal, dual);
    if trace {
        eprintln!(
            "dcd n={n} c+={} c-={} done after {epochs} sweeps, converged {converged}: P \
             {primal:.6e} D {dual:.6e} relative gap {relative_gap:.3e}",
            s.c_pos, s.c_neg,
        );
    }
    DcdFit {
        w,
        alpha,
        epochs,
        converged,
        relative_gap,
        positive: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::qp::svm_primal;

    /// P(w) − D(α) ≥ 0 always; tiny at a tight ε, larger after a single sweep.
    #[test]
    fn the_duality_gap_bounds_the_fit() {
        let mut rng = Rng::new(5);
        let (n, d) = (300, 4);
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = rows
            .iter()
            .map(|r| f64::from(r[0]) + 0.5 * f64::from(r[1]) + 0.8 * rng.normal() > 1.5)
            .collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let st = Standardiser::fit(&m, &all);
        let gap = |max_epochs: u32| {
            let s = DcdSettings {
                c_pos: 8.0,
                c_neg: 0.5,
                epsilon: 1e-6,
                max_epochs,
                ..DcdSettings::default()
            };
            let fit = train(&m, &y, &all, &st, &s);
            let p = primal_objective(&m, &y, &all, &st, &s, &fit.w);
            let dual = dual_objective(&fit.alpha, &fit.w);
            assert!(p >= dual - 1e-9 * p.abs(), "{p} < {dual}");
            (fit.converged, (p - dual) / p)
        };
        let (tight, g_tight) = gap(100_000);
        let (one, g_one) = gap(1);
        assert!(tight && !one);
        assert!(g_tight < 1e-5, "{g_tight}");
        assert!(g_one > 100.0 * g_tight, "{g_one} vs {g_tight}");
    }

    #[test]
    fn matches_the_direct_qp() {
        let mut rng = Rng::new(21);
        for case in 0..16 {
            let n = 20 + 3 * case;
            let d = 3;
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
                .collect();
            let y: Vec<bool> = rows
                .iter()
                .map(|r| f64::from(r[0]) - 0.7 * f64::from(r[2]) + 0.6 * rng.normal() > 0.8)
                .collect();
            let m = Matrix::from_rows(&rows);
            let all: Vec<u32> = (0..n as u32).collect();
            let st = if case % 2 == 0 {
                Standardiser::fit(&m, &all)
            } else {
                Standardiser::identity(d)
            };
            let s = DcdSettings {
                c_pos: [1.0, 5.0, 0.3, 20.0][case % 4],
                c_neg: [1.0, 0.5, 0.3, 1.0][case % 4],
                epsilon: 1e-6,
                max_epochs: 100_000,
                seed: case as u64,
                shrinking: case % 3 != 0,
                // Every fourth case: a cost per example.
                example_costs: (case % 4 == 3)
                    .then(|| (0..n).map(|_| rng.range(0.1, 5.0)).collect()),
            };
            let fit = train(&m, &y, &all, &st, &s);
            assert!(fit.converged, "case {case}");
            let z: Vec<Vec<f64>> = rows
                .iter()
                .map(|r| {
                    let mut v = vec![0.0; d + 1];
                    st.z_into(r, &mut v);
                    v
                })
                .collect();
            let cost: Vec<f64> = y.iter().enumerate().map(|(k, &l)| s.cost(k, l)).collect();
            let qp = svm_primal(&z, &y, &cost).unwrap();
            let ours = primal_objective(&m, &y, &all, &st, &s, &fit.w);
            assert!(
                (ours - qp.objective).abs() <= 1e-5 * qp.objective.max(1.0),
                "case {case}: DCD {ours} vs QP {}",
                qp.objective
            );
            for j in 0..=d {
                assert!(
                    (fit.w[j] - qp.x[j]).abs() < 1e-3,
                    "case {case}: w {:?} vs {:?}",
                    fit.w,
                    &qp.x[..=d]
                );
            }
            // w = Σ α_i y_i z_i.
            let wp = fit.positive_part(&m, &y, &all, &st);
            let mut wn = vec![0.0; d + 1];
            for (k, zi) in z.iter().enumerate() {
                if !y[k] {
                    for j in 0..=d {
                        wn[j] -= fit.alpha[k] * zi[j];
                    }
                }
            }
            for j in 0..=d {
                assert!((wp[j] + wn[j] - fit.w[j]).abs() < 1e-9);
            }
        }
    }

    /// The DCD as it was written before its steps read the stored values only: every row
    /// standardised densely, w a dense vector.
    fn dense_reference(
        m: &Matrix,
        y: &[bool],
        rows: &[u32],
        st: &Standardiser,
        s: &DcdSettings,
    ) -> DcdFit {
        let dim = m.d + 1;
        let n = rows.len();
        let mut w = vec![0.0; dim];
        let mut alpha = vec![0.0; n];
        let mut z = vec![0.0; dim];
        let qd: Vec<f64> = rows
            .iter()
            .map(|&i| {
                m.with_row(i as usize, |r| st.z_into(r, &mut z));
                dot(&z, &z)
            })
            .collect();
        let mut rng = Rng::new(s.seed);
        let mut active: Vec<usize> = (0..n).collect();
        let mut active_len = n;
        let (mut pg_max_old, mut pg_min_old) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut epochs = 0;
        let mut converged = false;
        while epochs < s.max_epochs {
            epochs += 1;
            rng.shuffle(&mut active[..active_len]);
            let (mut pg_max, mut pg_min) = (f64::NEG_INFINITY, f64::INFINITY);
            let mut k = 0;
            while k < active_len {
                let idx = active[k];
                let row = rows[idx] as usize;
                let yi = y[row];
                let sgn = if yi { 1.0 } else { -1.0 };
                let u = s.cost(idx, yi);
                m.with_row(row, |r| st.z_into(r, &mut z));
                let g = sgn * dot(&w, &z) - 1.0;
                let a = alpha[idx];
                let mut pg = 0.0;
                if a == 0.0 {
                    if s.shrinking && g > pg_max_old {
                        active_len -= 1;
                        active.swap(k, active_len);
                        continue;
                    } else if g < 0.0 {
                        pg = g;
                    }
                } else if a == u {
                    if s.shrinking && g < pg_min_old {
                        active_len -= 1;
                        active.swap(k, active_len);
                        continue;
                    } else if g > 0.0 {
                        pg = g;
                    }
                } else {
                    pg = g;
                }
                pg_max = pg_max.max(pg);
                pg_min = pg_min.min(pg);
                if pg.abs() > 1e-12 {
                    let new = (a - g / qd[idx]).clamp(0.0, u);
                    let step = (new - a) * sgn;
                    alpha[idx] = new;
                    for (wj, zj) in w.iter_mut().zip(&z) {
                        *wj += step * zj;
                    }
                }
                k += 1;
            }
            if pg_max - pg_min <= s.epsilon {
                if active_len == n {
                    converged = true;
                    break;
                }
                // Re-check every variable without shrinking.
                active_len = n;
                pg_max_old = f64::INFINITY;
                pg_min_old = f64::NEG_INFINITY;
                continue;
            }
            pg_max_old = if pg_max <= 0.0 { f64::INFINITY } else { pg_max };
            pg_min_old = if pg_min >= 0.0 {
                f64::NEG_INFINITY
            } else {
                pg_min
            };
        }
        let relative_gap = relative_gap(
            primal_objective(m, y, rows, st, s, &w),
            dual_objective(&alpha, &w),
        );
        DcdFit {
            w,
            alpha,
            epochs,
            converged,
            relative_gap,
            positive: None,
        }
    }

    /// On sparse rows with non-zero column means (so every dense standardised row is dense),
    /// the sparse steps make the dense loop's decisions: the same epochs, w and α to 1e-9.
    #[test]
    fn sparse_steps_follow_the_dense_loop() {
        for (case, (c_pos, c_neg)) in [(1.0, 1.0), (20.0, 0.5), (0.05, 0.05)]
            .into_iter()
            .enumerate()
        {
            let m = crate::learn::affine::tests::sparse_problem(400, 5, 60, 7 + case as u64);
            let mut rng = Rng::new(case as u64);
            let y: Vec<bool> = (0..m.n)
                .map(|i| {
                    m.with_row(i, |r| {
                        f64::from(r[0]) + 2.0 * f64::from(r[7]) - f64::from(r[20])
                    }) + 0.5 * rng.normal()
                        > 0.9
                })
                .collect();
            let rows: Vec<u32> = (0..m.n as u32).filter(|i| i % 5 != 0).collect();
            let st = Standardiser::fit(&m, &rows);
            let s = DcdSettings {
                c_pos,
                c_neg,
                epsilon: 1e-4,
                max_epochs: 2000,
                seed: 3,
                shrinking: true,
                example_costs: None,
            };
            let (a, b) = (
                train(&m, &y, &rows, &st, &s),
                dense_reference(&m, &y, &rows, &st, &s),
            );
            assert_eq!(
                (a.epochs, a.converged),
                (b.epochs, b.converged),
                "case {case}"
            );
            for (x, r) in a.w.iter().zip(&b.w) {
                assert!(
                    (x - r).abs() <= 1e-9 * r.abs().max(1.0),
                    "case {case}: w {x} vs {r}"
                );
            }
            for (x, r) in a.alpha.iter().zip(&b.alpha) {
                assert!(
                    (x - r).abs() <= 1e-9 * r.abs().max(1.0),
                    "case {case}: α {x} vs {r}"
                );
            }
            let obj = primal_objective(&m, &y, &rows, &st, &s, &a.w);
            let want = {
                let mut z = vec![0.0; m.d + 1];
                let mut loss = 0.0;
                for (k, &i) in rows.iter().enumerate() {
                    m.with_row(i as usize, |r| st.z_into(r, &mut z));
                    let yi = y[i as usize];
                    let sg = if yi { 1.0 } else { -1.0 };
                    loss += s.cost(k, yi) * (1.0 - sg * dot(&a.w, &z)).max(0.0);
                }
                0.5 * dot(&a.w, &a.w) + loss
            };
            assert!(
                (obj - want).abs() <= 1e-9 * want,
                "case {case}: {obj} vs {want}"
            );
        }
    }
}
