//! The multivariate structural SVM optimised for a contingency-table loss (eqs. 4–15 of the
//! S-SVM paper; Joachims 2005), trained by the 1-slack cutting-plane algorithm with margin
//! rescaling (Joachims, Finley & Yu 2009):
//!
//! min ½‖w‖² + C·ξ  s.t.  ∀ȳ′: w·[Ψ(x̄, ȳ) − Ψ(x̄, ȳ′)] ≥ Δ(ȳ′, ȳ) − ξ,
//!
//! with Ψ(x̄, ȳ) = (1/n₊) Σ y_i z_i, z_i the standardised features with a bias feature 1
//! appended, y_i ∈ {−1, +1} and n₊ the number of positives. The 1/n₊ (eq. 5 has none) only
//! rescales C; it keeps C meaningful across dataset sizes and imbalance ratios, since a plane
//! g then has the size of a mean over positives. Δ is the loss in [0, 1] (SVM-perf reports
//! it in percent).
//!
//! Each iteration: score every training example once (parallel, f32 features, f64
//! accumulation), find the most violated labelling by the exact contingency-table argmax
//! ([`super::contingency::argmax`]), stop if it is violated by no more than ξ + ε, otherwise add
//! its cutting plane g = (2/n₊)·(Σ_{false negatives} z_i − Σ_{false positives} z_i) and re-solve the
//! dual QP over the working set (clarabel). Planes whose α stayed 0 for `drop_after` iterations
//! leave the working set. Every iterate's w is returned; the caller picks one on validation data.

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::contingency::{TableLoss, Tables, argmax};
use super::data::{Matrix, RawLinear, Standardiser, row_sum};
use super::qp::{QpError, cutting_plane_dual};

/// Training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SsvmSettings {
    /// The trade-off C.
    pub c: f64,
    /// The loss optimised.
    pub loss: TableLoss,
    /// Stop when the most violated constraint exceeds the slack by at most ε (loss units).
    pub epsilon: f64,
    /// Iteration cap.
    pub max_iterations: u32,
    /// Drop a plane after this many iterations with α = 0.
    pub drop_after: u32,
}

impl Default for SsvmSettings {
    fn default() -> Self {
        Self {
            c: 10.0,
            loss: TableLoss::F1,
            epsilon: 1e-3,
            max_iterations: 200,
            drop_after: 50,
        }
    }
}

/// One iterate of the cutting-plane algorithm and what it cost.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Iterate {
    /// 0 for the start (w = 0), then one per QP solve.
    pub iteration: u32,
    /// Weights in the standardised space, bias last.
    #[serde(skip)]
    pub w: Vec<f64>,
    /// ½‖w‖² + C·ξ over the working set.
    pub objective: f64,
    /// ξ over the working set.
    pub slack: f64,
    /// Δ − w·g of the most violated constraint found at this w (before adding it).
    pub violation: f64,
    /// The loss of the most violated labelling.
    pub violator_loss: f64,
    /// Training F1 of sign(w·z) at this w.
    pub train_f1: f64,
    /// Planes in the working set after this iteration.
    pub planes: usize,
    /// Seconds scoring the training set. Kept in `timings.json`, not in the model file.
    #[serde(skip_serializing, default)]
    pub time_score_s: f64,
    /// Seconds sorting and in the argmax. Kept in `timings.json`, not in the model file.
    #[serde(skip_serializing, default)]
    pub time_argmax_s: f64,
    /// Seconds building the plane. Kept in `timings.json`, not in the model file.
    #[serde(skip_serializing, default)]
    pub time_plane_s: f64,
    /// Seconds in the QP. Kept in `timings.json`, not in the model file.
    #[serde(skip_serializing, default)]
    pub time_qp_s: f64,
}

/// Why training stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stop {
    /// No constraint violated by more than ε.
    Converged,
    /// `max_iterations` reached.
    IterationCap,
}

/// The result of training.
#[derive(Debug, Clone)]
pub struct SsvmFit {
    /// Every iterate, the last one the final solution.
    pub iterates: Vec<Iterate>,
    /// Why it stopped.
    pub stop: Stop,
}

struct Plane {
    g: Vec<f64>,
    delta: f64,
    idle: u32,
}

/// F1 of positives predicted where score > 0.
pub fn sign_f1(scores: &[f64], y: &[bool]) -> f64 {
    let (mut tp, mut fp, mut p) = (0usize, 0usize, 0usize);
    for (s, &l) in scores.iter().zip(y) {
        p += usize::from(l);
        if *s > 0.0 {
            if l {
                tp += 1;
            } else {
                fp += 1;
            }
        }
    }
    f1(tp, fp, p)
}

/// F1 from true positives, false positives and the positives in all (1 when there is nothing to
/// find and nothing is predicted).
pub fn f1(tp: usize, fp: usize, p: usize) -> f64 {
    let den = tp + fp + p;
    if den == 0 {
        1.0
    } else {
        2.0 * tp as f64 / den as f64
    }
}

/// Train on `rows` of `m` (labels `y` indexed by row), standardised by `st`.
///
/// # Errors
/// When the QP solver fails.
pub fn train(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &SsvmSettings,
) -> Result<SsvmFit, QpError> {
    let d = m.d;
    let dim = d + 1;
    let (pos_rows, neg_rows) = super::data::split_by_label(y, rows);
    let labels: Vec<bool> = rows.iter().map(|&i| y[i as usize]).collect();
    let scale = 1.0 / pos_rows.len().max(1) as f64;
    let pos_total = row_sum(m, &pos_rows);
    let neg_total = row_sum(m, &neg_rows);
    // Σ_S z for a set S given its raw sum and size.
    let zsum = |raw: &[f64], count: usize| -> Vec<f64> {
        let mut out: Vec<f64> = (0..d)
            .map(|j| (raw[j] - count as f64 * st.mean[j]) * st.inv_std[j])
            .collect();
        out.push(count as f64);
        out
    };
    let mut w = vec![0.0; dim];
    let mut planes: Vec<Plane> = Vec::new();
    let mut gram: Vec<Vec<f64>> = Vec::new();
    let mut iterates = Vec::new();
    let (mut objective, mut slack) = (0.0, 0.0);
    let mut iteration = 0u32;
    loop {
        let t0 = Instant::now();
        let scorer = RawLinear::from_standardised(&w, st);
        let scores = scorer.scores(m, rows);
        let time_score_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        // Only the highest negatives can be labelled positive: keep those above the rank-0 cut,
        // then select the top B (B growing ×4) until the one ranked B is below the rank-B cut,
        // and sort only those B. O(n) selection instead of an O(n log n) sort of everything.
        let (np, nn) = (pos_rows.len(), neg_rows.len());
        let cut = Tables::negative_cut(&s.loss, np, nn, scale, 0);
        let mut pos: Vec<(f64, u32)> = Vec::with_capacity(pos_rows.len());
        let mut neg: Vec<(f64, u32)> = Vec::new();
        for (k, &i) in rows.iter().enumerate() {
            if labels[k] {
                pos.push((scores[k], i));
            } else if scores[k] > cut {
                neg.push((scores[k], i));
            }
        }
        let neg_score_total: f64 = scores
            .par_chunks(super::data::CHUNK)
            .zip(labels.par_chunks(super::data::CHUNK))
            .map(|(s, l)| s.iter().zip(l).filter(|x| !*x.1).map(|x| x.0).sum::<f64>())
            .collect::<Vec<f64>>()
            .iter()
            .sum();
        let order = |a: &(f64, u32), b: &(f64, u32)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        pos.par_sort_unstable_by(order);
        let mut bsel = (4 * np).max(1024);
        while bsel < neg.len() {
            neg.select_nth_unstable_by(bsel, order);
            if neg[bsel].0 <= Tables::negative_cut(&s.loss, np, nn, scale, bsel) {
                neg.truncate(bsel);
                break;
            }
            bsel *= 4;
        }
        neg.par_sort_unstable_by(order);
        let t = Tables::from_top_negatives(
            pos.iter().map(|p| p.0).collect(),
            neg.iter().map(|p| p.0).collect(),
            neg_rows.len(),
            neg_score_total,
            scale,
        );
        let v = argmax(&t, &s.loss);
        let time_argmax_s = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        // False negatives: positives after the a-th; false positives: the first b negatives.
        let fn_sum = if pos.len() - v.a <= pos.len() / 2 {
            let r: Vec<u32> = pos[v.a..].iter().map(|p| p.1).collect();
            row_sum(m, &sorted(r))
        } else {
            let r: Vec<u32> = pos[..v.a].iter().map(|p| p.1).collect();
            sub(&pos_total, &row_sum(m, &sorted(r)))
        };
        let fp_sum = if v.b <= neg_rows.len() / 2 {
            let r: Vec<u32> = neg[..v.b].iter().map(|p| p.1).collect();
            row_sum(m, &sorted(r))
        } else {
            // Most negatives are false positives: sum the others (kept ones past b and every
            // negative at or below the cut).
            let chosen: std::collections::HashSet<u32> = neg[..v.b].iter().map(|p| p.1).collect();
            let r: Vec<u32> = neg_rows
                .iter()
                .copied()
                .filter(|i| !chosen.contains(i))
                .collect();
            sub(&neg_total, &row_sum(m, &r))
        };
        let zf = zsum(&fn_sum, pos.len() - v.a);
        let zp = zsum(&fp_sum, v.b);
        let g: Vec<f64> = zf
            .iter()
            .zip(&zp)
            .map(|(a, b)| 2.0 * scale * (a - b))
            .collect();
        let violation = v.loss - dot(&w, &g);
        let time_plane_s = t2.elapsed().as_secs_f64();
        let mut it = Iterate {
            iteration,
            w: w.clone(),
            objective,
            slack,
            violation,
            violator_loss: v.loss,
            train_f1: sign_f1(&scores, &labels),
            planes: planes.len(),
            time_score_s,
            time_argmax_s,
            time_plane_s,
            time_qp_s: 0.0,
        };
        if violation <= slack + s.epsilon {
            iterates.push(it);
            return Ok(SsvmFit {
                iterates,
                stop: Stop::Converged,
            });
        }
        if iteration >= s.max_iterations {
            iterates.push(it);
            return Ok(SsvmFit {
                iterates,
                stop: Stop::IterationCap,
            });
        }
        // Add the plane, solve the QP.
        let t3 = Instant::now();
        let row: Vec<f64> = planes.iter().map(|p| dot(&p.g, &g)).collect();
        for (k, r) in gram.iter_mut().enumerate() {
            r.push(row[k]);
        }
        let mut own = row;
        own.push(dot(&g, &g));
        gram.push(own);
        planes.push(Plane {
            g,
            delta: v.loss,
            idle: 0,
        });
        let deltas: Vec<f64> = planes.iter().map(|p| p.delta).collect();
        let sol = cutting_plane_dual(&gram, &deltas, s.c)?;
        w = vec![0.0; dim];
        for (a, p) in sol.x.iter().zip(&planes) {
            if *a > 0.0 {
                for (wj, gj) in w.iter_mut().zip(&p.g) {
                    *wj += a * gj;
                }
            }
        }
        slack = planes
            .iter()
            .map(|p| p.delta - dot(&w, &p.g))
            .fold(0.0, f64::max);
        objective = 0.5 * dot(&w, &w) + s.c * slack;
        let threshold = 1e-9 * s.c;
        for (a, p) in sol.x.iter().zip(planes.iter_mut()) {
            p.idle = if *a > threshold { 0 } else { p.idle + 1 };
        }
        // Drop planes idle too long (never the newest).
        let keep: Vec<bool> = planes.iter().map(|p| p.idle <= s.drop_after).collect();
        if keep.iter().any(|k| !k) {
            let mut k = 0;
            planes.retain(|_| {
                k += 1;
                keep[k - 1]
            });
            gram = gram
                .into_iter()
                .zip(&keep)
                .filter(|(_, k)| **k)
                .map(|(r, _)| {
                    r.into_iter()
                        .zip(&keep)
                        .filter(|(_, k)| **k)
                        .map(|(v, _)| v)
                        .collect()
                })
                .collect();
        }
        it.time_qp_s = t3.elapsed().as_secs_f64();
        iterates.push(it);
        iteration += 1;
    }
}

fn sorted(mut v: Vec<u32>) -> Vec<u32> {
    v.sort_unstable();
    v
}

fn sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// Dot product.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::contingency::TableLoss;
    use crate::learn::qp::structural_primal;
    use crate::synth::rng::Rng;

    /// The exact structural SVM: one constraint per labelling ȳ′ (2^n of them).
    fn exact(z: &[Vec<f64>], y: &[bool], c: f64, loss: &TableLoss) -> (Vec<f64>, f64) {
        let n = z.len();
        let p = y.iter().filter(|v| **v).count();
        let dim = z[0].len();
        let mut planes = Vec::new();
        for mask in 0u32..(1 << n) {
            let mut g = vec![0.0; dim];
            let (mut a, mut b) = (0, 0);
            for i in 0..n {
                let pred = mask >> i & 1 == 1;
                match (y[i], pred) {
                    (true, true) => a += 1,
                    (false, true) => b += 1,
                    _ => {}
                }
                if y[i] != pred {
                    let sgn = if y[i] { 2.0 } else { -2.0 };
                    for j in 0..dim {
                        g[j] += sgn * z[i][j] / p.max(1) as f64;
                    }
                }
            }
            planes.push((g, loss.loss(a, b, p, n - p)));
        }
        let s = structural_primal(&planes, c).unwrap();
        (s.x[..dim].to_vec(), s.objective)
    }

    #[test]
    fn equals_the_exact_qp_on_tiny_problems() {
        let mut rng = Rng::new(3);
        for case in 0..24 {
            let n = 5 + case % 8; // up to 12
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|_| vec![rng.normal() as f32, rng.normal() as f32])
                .collect();
            let mut y: Vec<bool> = (0..n)
                .map(|i| rows[i][0] + 0.5 * rows[i][1] > 0.6)
                .collect();
            y[0] = true; // at least one positive
            y[1] = false;
            let m = Matrix::from_rows(&rows);
            let st = Standardiser::identity(2);
            let loss = [
                TableLoss::F1,
                TableLoss::ErrorRate,
                TableLoss::FBeta { beta: 2.0 },
            ][case % 3];
            let c = [1.0, 10.0, 100.0][case % 3];
            let settings = SsvmSettings {
                c,
                loss,
                epsilon: 1e-4,
                max_iterations: 500,
                drop_after: 1000,
            };
            let all: Vec<u32> = (0..n as u32).collect();
            let fit = train(&m, &y, &all, &st, &settings).unwrap();
            assert_eq!(fit.stop, Stop::Converged);
            let last = fit.iterates.last().unwrap();
            let z: Vec<Vec<f64>> = rows
                .iter()
                .map(|r| vec![f64::from(r[0]), f64::from(r[1]), 1.0])
                .collect();
            let (w_star, opt) = exact(&z, &y, c, &loss);
            // The working-set objective is a lower bound; (w, ξ + ε) is feasible.
            assert!(
                last.objective <= opt + 1e-6,
                "case {case}: {} > {opt}",
                last.objective
            );
            assert!(
                last.objective + c * settings.epsilon >= opt - 1e-6,
                "case {case}: {} + Cε < {opt}",
                last.objective
            );
            // Strong convexity: ‖w − w*‖² ≤ 2Cε.
            let dist2: f64 = last
                .w
                .iter()
                .zip(&w_star)
                .map(|(a, b)| (a - b).powi(2))
                .sum();
            assert!(
                dist2 <= 2.0 * c * settings.epsilon + 1e-6,
                "case {case}: {dist2}"
            );
        }
    }

    #[test]
    fn learns_a_rare_class_and_is_deterministic() {
        let mut rng = Rng::new(9);
        let n = 6000;
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..5).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = rows
            .iter()
            .map(|r| r[0] + r[1] > 3.2 + 0.2 * r[2])
            .collect();
        let p = y.iter().filter(|v| **v).count();
        assert!(p > 10 && p < 100, "{p} positives");
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let st = Standardiser::fit(&m, &all);
        let s = SsvmSettings {
            c: 100.0,
            ..SsvmSettings::default()
        };
        let a = train(&m, &y, &all, &st, &s).unwrap();
        let best = a.iterates.iter().map(|i| i.train_f1).fold(0.0, f64::max);
        assert!(best > 0.8, "training F1 {best}");
        // Same result on one thread.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| train(&m, &y, &all, &st, &s).unwrap());
        assert_eq!(a.iterates.len(), b.iterates.len());
        for (x, z) in a.iterates.iter().zip(&b.iterates) {
            assert_eq!(x.w, z.w);
        }
    }
}
