//! The multivariate structural SVM optimised for a contingency-table loss (eqs. 4–15 of the
//! S-SVM paper; Joachims 2005), 1-slack formulation with margin rescaling (Joachims, Finley &
//! Yu 2009):
//!
//! min P(w) = ½‖w‖² + C·R(w),  R(w) = max_ȳ′ Δ(ȳ′, ȳ) − w·[Ψ(x̄, ȳ) − Ψ(x̄, ȳ′)],
//!
//! with Ψ(x̄, ȳ) = (1/n₊) Σ y_i z_i, z_i the standardised features with a bias feature 1
//! appended, y_i ∈ {−1, +1} and n₊ the number of positives. The 1/n₊ (eq. 5 has none) only
//! rescales C; it keeps C meaningful across dataset sizes and imbalance ratios, since a plane
//! g then has the size of a mean over positives. Δ is the loss in [0, 1] (SVM-perf reports
//! it in percent). R(0) = max Δ, so P(0) = C for the F1 loss: a solution with ξ = R(w) ≥ 1
//! is no better than w = 0 on the bound, whatever its direction.
//!
//! Solved by cutting planes with a line search (OCAS, Franc & Sonnenburg, JMLR 2009; the
//! line-search BMRM of Teo et al., JMLR 2010), which needs far fewer iterations than the plain
//! cutting-plane method at the same certified accuracy:
//!
//! 1. w_t = argmin of the working-set model ½‖w‖² + C·max(0, max_k Δ_k − w·g_k), by the
//!    warm-started SMO dual ([`super::qp::WorkingSetDual`]); its dual value D is a lower bound
//!    of min P.
//! 2. A line search on P between the best point so far w_b and w_t: scores are linear in w, so
//!    every point of the line is scored from the two score vectors, and R there is one exact
//!    argmax (no pass over the features). w_b moves to the best point found.
//! 3. A new plane at w_c = (1 − μ)·w_b + μ·w_t (μ = 0.1): the most violated labelling by the
//!    exact contingency-table argmax ([`super::contingency::argmax`]), g = (2/n₊)·(Σ_FN z − Σ_FP z).
//! 4. Stop when the certified gap P(w_b) − D ≤ C·ε (ε in loss units, as SVM-perf's `-e`
//!    divided by 100) — `converged` — or at the iteration cap — `stopped_at_cap`, with the gap.
//!
//! Planes whose α has been exactly 0 for `drop_after` iterations leave the working set. Every
//! iteration's w_b, primal and bound is kept in the trace.

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::contingency::{TableLoss, Tables, Violator, argmax};
use super::data::{CHUNK, Matrix, RawLinear, Standardiser, row_sum};
use super::qp::WorkingSetDual;

/// Training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SsvmSettings {
    /// The trade-off C.
    pub c: f64,
    /// The loss optimised.
    pub loss: TableLoss,
    /// Stop when P(w) − (lower bound) ≤ C·ε (loss units).
    pub epsilon: f64,
    /// Iteration cap (a safety net; reaching it is recorded as `stopped_at_cap`).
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
            max_iterations: 1000,
            drop_after: 20,
        }
    }
}

/// One iteration of the solver and what it cost.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Iterate {
    /// 0 for the start (w = 0), then one per working-set solve.
    pub iteration: u32,
    /// The best point so far w_b, standardised space, bias last.
    #[serde(skip)]
    pub w: Vec<f64>,
    /// P(w_b) = ½‖w_b‖² + C·R(w_b), the primal objective.
    pub primal: f64,
    /// The lower bound D on min P (the working-set dual).
    pub dual_bound: f64,
    /// (P(w_b) − D) / C: the certified gap in loss units, compared with ε.
    pub gap: f64,
    /// R(w_b): the structural slack ξ at w_b (≥ 1 means the bound is vacuous there).
    pub slack: f64,
    /// The line-search step from w_b towards the working-set solution (0 at the start).
    pub step: f64,
    /// The loss Δ of the plane added at this iteration.
    pub violator_loss: f64,
    /// Training F1 of sign(w_b·z).
    pub train_f1: f64,
    /// Planes in the working set after this iteration.
    pub planes: usize,
    /// SMO pair steps of this iteration's working-set solve.
    pub qp_steps: u32,
    /// Seconds scoring the training set. Kept in `timings.json`, not in the model file.
    #[serde(skip_serializing, default)]
    pub time_score_s: f64,
    /// Seconds in the argmax (line search and new plane). Kept in `timings.json`.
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
    /// The certified gap reached ε.
    Converged,
    /// `max_iterations` reached first.
    StoppedAtCap,
}

/// The result of training.
#[derive(Debug, Clone)]
pub struct SsvmFit {
    /// Every iteration; the last one's w is the solution.
    pub iterates: Vec<Iterate>,
    /// Why it stopped.
    pub stop: Stop,
    /// P(0) = C·R(0): what the solution is compared with.
    pub primal_at_zero: f64,
}

impl SsvmFit {
    /// The solution (the best point found).
    pub fn solution(&self) -> &Iterate {
        self.iterates.last().expect("at least the start")
    }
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

/// The training problem: rows, labels and what every argmax needs.
struct Problem<'a> {
    m: &'a Matrix,
    st: &'a Standardiser,
    rows: &'a [u32],
    labels: Vec<bool>,
    pos_rows: Vec<u32>,
    neg_rows: Vec<u32>,
    scale: f64,
    loss: TableLoss,
    /// The number of top negatives the last argmax needed: the first guess of the next.
    top_hint: std::sync::atomic::AtomicUsize,
}

/// The most violated labelling at one score vector.
struct Found {
    v: Violator,
    /// R at these scores.
    risk: f64,
    /// Positives (score, row), descending.
    pos: Vec<(f64, u32)>,
    /// The highest negatives (score, row), descending.
    neg: Vec<(f64, u32)>,
}

impl<'a> Problem<'a> {
    fn new(
        m: &'a Matrix,
        y: &[bool],
        rows: &'a [u32],
        st: &'a Standardiser,
        loss: TableLoss,
    ) -> Self {
        let (pos_rows, neg_rows) = super::data::split_by_label(y, rows);
        Problem {
            m,
            st,
            rows,
            labels: rows.iter().map(|&i| y[i as usize]).collect(),
            scale: 1.0 / pos_rows.len().max(1) as f64,
            pos_rows,
            neg_rows,
            loss,
            top_hint: 0.into(),
        }
    }

    /// The exact loss-augmented argmax at `scores` (one per row of `rows`).
    fn most_violated(&self, scores: &[f64]) -> Found {
        let (np, nn) = (self.pos_rows.len(), self.neg_rows.len());
        // Only the highest negatives can be labelled positive: keep those above the rank-0 cut.
        let cut = Tables::negative_cut(&self.loss, np, nn, self.scale, 0);
        let mut pos: Vec<(f64, u32)> = Vec::with_capacity(np);
        let mut neg: Vec<(f64, u32)> = Vec::new();
        for (k, &i) in self.rows.iter().enumerate() {
            if self.labels[k] {
                pos.push((scores[k], i));
            } else if scores[k] > cut {
                neg.push((scores[k], i));
            }
        }
        self.argmax_of(pos, neg, self.negative_sum(scores), usize::MAX)
            .expect("every negative above the cut is present")
    }

    /// Σ of the negatives' scores (fixed chunks, ordered reduction: thread-count independent).
    fn negative_sum(&self, scores: &[f64]) -> f64 {
        scores
            .par_chunks(CHUNK)
            .zip(self.labels.par_chunks(CHUNK))
            .map(|(s, l)| s.iter().zip(l).filter(|x| !*x.1).map(|x| x.0).sum::<f64>())
            .collect::<Vec<f64>>()
            .iter()
            .sum()
    }

    /// The argmax from the positives and the negatives above the rank-0 cut (`neg`, any order)
    /// and the sum of all negative scores. When `trusted` is finite, `neg` holds only
    /// candidates known to include the `trusted` highest negatives: then the result is exact if
    /// the argmax needs no more than those, and `None` otherwise.
    fn argmax_of(
        &self,
        mut pos: Vec<(f64, u32)>,
        mut neg: Vec<(f64, u32)>,
        neg_score_total: f64,
        trusted: usize,
    ) -> Option<Found> {
        let (np, nn) = (self.pos_rows.len(), self.neg_rows.len());
        let order = |a: &(f64, u32), b: &(f64, u32)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        pos.par_sort_unstable_by(order);
        // Select the top B (B growing ×4) until the one ranked B is below the rank-B cut, and
        // sort only those B: O(n) selection instead of an O(n log n) sort of everything. Start
        // from twice what the previous argmax (a nearby w) needed: usually one selection.
        let hint = self.top_hint.load(std::sync::atomic::Ordering::Relaxed);
        let mut bsel = (4 * np).max(1024).max(2 * hint);
        let mut verified = false;
        while bsel < neg.len() {
            if bsel >= trusted {
                return None;
            }
            neg.select_nth_unstable_by(bsel, order);
            if neg[bsel].0 <= Tables::negative_cut(&self.loss, np, nn, self.scale, bsel) {
                neg.truncate(bsel);
                verified = true;
                break;
            }
            bsel *= 4;
        }
        if !verified && trusted != usize::MAX {
            return None;
        }
        neg.par_sort_unstable_by(order);
        let t = Tables::from_top_negatives(
            pos.iter().map(|p| p.0).collect(),
            neg.iter().map(|p| p.0).collect(),
            nn,
            neg_score_total,
            self.scale,
        );
        let v = argmax(&t, &self.loss);
        self.top_hint
            .store(v.b, std::sync::atomic::Ordering::Relaxed);
        // objective(a, b) = Δ − w·g + scale·(Σ_pos s − Σ_neg s), so R = objective − that.
        let risk = v.objective - self.scale * (t.pos_prefix[np] - neg_score_total);
        Some(Found { v, risk, pos, neg })
    }

    /// R on the line s_a + t·(s_b − s_a), t ∈ [0, 1], evaluated on a candidate set built once:
    /// with K the number of top negatives an argmax is expected to need and L the K-th highest
    /// min(s_a, s_b) over negatives, at least K negatives score ≥ L everywhere on the line, so
    /// the K highest at any t are among those with max(s_a, s_b) ≥ L. An evaluation that would
    /// need more than K falls back to the full argmax, so every value is exact.
    fn line<'l>(&'l self, sa: &'l [f64], sb: &'l [f64]) -> Line<'l> {
        let np = self.pos_rows.len();
        let hint = self.top_hint.load(std::sync::atomic::Ordering::Relaxed);
        let k = 4 * (4 * np).max(1024).max(2 * hint);
        let mut lows: Vec<f64> = (0..self.rows.len())
            .filter(|&k| !self.labels[k])
            .map(|k| sa[k].min(sb[k]))
            .collect();
        let (pos, neg) = if k < lows.len() {
            let (_, l, _) = lows.select_nth_unstable_by(k, |a, b| b.total_cmp(a));
            let l = *l;
            let mut pos = Vec::with_capacity(np);
            let mut neg = Vec::new();
            for (j, &i) in self.rows.iter().enumerate() {
                if self.labels[j] {
                    pos.push((sa[j], sb[j], i));
                } else if sa[j].max(sb[j]) >= l {
                    neg.push((sa[j], sb[j], i));
                }
            }
            (pos, Some(neg))
        } else {
            (vec![], None)
        };
        Line {
            p: self,
            sa,
            sb,
            trusted: k,
            pos,
            neg,
            totals: (self.negative_sum(sa), self.negative_sum(sb)),
        }
    }
}

/// A line of score vectors and its candidate negatives (see [`Problem::line`]).
struct Line<'a> {
    p: &'a Problem<'a>,
    sa: &'a [f64],
    sb: &'a [f64],
    trusted: usize,
    pos: Vec<(f64, f64, u32)>,
    neg: Option<Vec<(f64, f64, u32)>>,
    totals: (f64, f64),
}

impl Line<'_> {
    /// R at s_a + t·(s_b − s_a).
    fn risk(&self, t: f64) -> f64 {
        let at = |a: f64, b: f64| a + t * (b - a);
        if let Some(neg) = &self.neg {
            let p = self.p;
            let cut = Tables::negative_cut(&p.loss, p.pos_rows.len(), p.neg_rows.len(), p.scale, 0);
            let pos = self.pos.iter().map(|x| (at(x.0, x.1), x.2)).collect();
            let neg = neg
                .iter()
                .map(|x| (at(x.0, x.1), x.2))
                .filter(|x| x.0 > cut)
                .collect();
            let total = at(self.totals.0, self.totals.1);
            if let Some(f) = p.argmax_of(pos, neg, total, self.trusted) {
                return f.risk;
            }
        }
        self.p.most_violated(&lerp_par(self.sa, self.sb, t)).risk
    }
}

impl Problem<'_> {
    /// The cutting plane g of the labelling found.
    fn plane(&self, f: &Found, pos_total: &[f64], neg_total: &[f64]) -> Vec<f64> {
        let (m, st, d) = (self.m, self.st, self.m.d);
        let (pos, neg, v) = (&f.pos, &f.neg, &f.v);
        // Σ_S z for a set S given its raw sum and size.
        let zsum = |raw: &[f64], count: usize| -> Vec<f64> {
            let mut out: Vec<f64> = (0..d)
                .map(|j| (raw[j] - count as f64 * st.mean[j]) * st.inv_std[j])
                .collect();
            out.push(count as f64);
            out
        };
        // False negatives: positives after the a-th; false positives: the first b negatives.
        let fn_sum = if pos.len() - v.a <= pos.len() / 2 {
            let r: Vec<u32> = pos[v.a..].iter().map(|p| p.1).collect();
            row_sum(m, &sorted(r))
        } else {
            let r: Vec<u32> = pos[..v.a].iter().map(|p| p.1).collect();
            sub(pos_total, &row_sum(m, &sorted(r)))
        };
        let fp_sum = if v.b <= self.neg_rows.len() / 2 {
            let r: Vec<u32> = neg[..v.b].iter().map(|p| p.1).collect();
            row_sum(m, &sorted(r))
        } else {
            // Most negatives are false positives: sum the others (kept ones past b and every
            // negative at or below the cut).
            let chosen: std::collections::HashSet<u32> = neg[..v.b].iter().map(|p| p.1).collect();
            let r: Vec<u32> = self
                .neg_rows
                .iter()
                .copied()
                .filter(|i| !chosen.contains(i))
                .collect();
            sub(neg_total, &row_sum(m, &r))
        };
        let zf = zsum(&fn_sum, pos.len() - v.a);
        let zp = zsum(&fp_sum, v.b);
        zf.iter()
            .zip(&zp)
            .map(|(a, b)| 2.0 * self.scale * (a - b))
            .collect()
    }
}

impl Problem<'_> {
    /// One cutting plane that holds all of R's subdifferential at w = 0, when the loss is an
    /// F_β loss. At w = 0 every score ties and every labelling with no true positive attains
    /// R(0) = Δ = 1, so ∂R(0) contains g(λ) = 2·scale·(Σ_pos z − Σ_neg λ_i z_i) for every
    /// λ ∈ [0, 1]^{n₋} (λ_i: the probability that negative i is labelled positive, a product
    /// distribution over those labellings; g(λ) is the mixture of their planes, itself a valid
    /// plane with Δ = 1). Its minimum-norm element, by projected coordinate descent on the
    /// box-constrained least squares min ‖Σ_pos z − Σ λ_i z_i‖², bounds the primal from below
    /// by C − ½C²‖g‖² at once (descent runs until ‖g‖² ≤ `target`): where w = 0 is optimal (or nearly), the gap closes in one
    /// iteration instead of the hundreds of single-labelling planes it takes to rebuild this
    /// mixture. `None` for other losses or when R(0) ≠ 1.
    fn zero_plane(&self, pos_total: &[f64], risk_at_zero: f64, target: f64) -> Option<Vec<f64>> {
        if !matches!(self.loss, TableLoss::FBeta { .. })
            || self.pos_rows.is_empty()
            || (risk_at_zero - 1.0).abs() > 1e-12
        {
            return None;
        }
        let (m, st, d) = (self.m, self.st, self.m.d);
        let np = self.pos_rows.len() as f64;
        // r = Σ_pos z − Σ λ_i z_i, from λ = 0.
        let mut r: Vec<f64> = (0..d)
            .map(|j| (pos_total[j] - np * st.mean[j]) * st.inv_std[j])
            .collect();
        r.push(np);
        let mut lambda = vec![0.0f64; self.neg_rows.len()];
        let mut z = vec![0.0; d + 1];
        let mut norm2 = dot(&r, &r);
        let start = norm2;
        // ‖g‖² = (2·scale)²·‖r‖² ≤ target closes the gap at w = 0 to ½·C·target.
        let target_r = target / (2.0 * self.scale).powi(2);
        let mut sweeps = 0;
        while sweeps < ZERO_PLANE_SWEEPS && norm2 > target_r {
            sweeps += 1;
            for (l, &i) in lambda.iter_mut().zip(&self.neg_rows) {
                st.z_into(m.row(i as usize), &mut z);
                let q = dot(&z, &z);
                let next = (*l + dot(&r, &z) / q).clamp(0.0, 1.0);
                let step = next - *l;
                if step != 0.0 {
                    for (rj, zj) in r.iter_mut().zip(&z) {
                        *rj -= step * zj;
                    }
                    *l = next;
                }
            }
            let now = dot(&r, &r);
            let gain = norm2 - now;
            norm2 = now;
            if gain <= 1e-6 * start {
                break;
            }
        }
        if std::env::var_os("AFFMAP_SSVM_TRACE").is_some() {
            eprintln!(
                "zero plane: {sweeps} sweeps, |g|² {:.3e} (target {target:.3e})",
                norm2 * (2.0 * self.scale).powi(2)
            );
        }
        Some(r.iter().map(|x| 2.0 * self.scale * x).collect())
    }
}

/// Sweeps of the coordinate descent behind [`Problem::zero_plane`] (each one pass over the
/// training negatives; it stops earlier at its target or once a sweep gains < 10⁻⁶ of the
/// start).
const ZERO_PLANE_SWEEPS: usize = 100;

/// Σ_k α_k g_k: the w of a dual solution.
fn combine<'g>(alpha: &[f64], planes: impl Iterator<Item = &'g [f64]>, dim: usize) -> Vec<f64> {
    let mut w = vec![0.0; dim];
    for (a, g) in alpha.iter().zip(planes) {
        if *a > 0.0 {
            for (wj, gj) in w.iter_mut().zip(g) {
                *wj += a * gj;
            }
        }
    }
    w
}

/// `a + t·(b − a)` elementwise.
fn lerp(a: &[f64], b: &[f64], t: f64) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + t * (y - x)).collect()
}

fn lerp_par(a: &[f64], b: &[f64], t: f64) -> Vec<f64> {
    let mut out = vec![0.0; a.len()];
    out.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .for_each(|(o, (x, y))| {
            for ((o, x), y) in o.iter_mut().zip(x).zip(y) {
                *o = x + t * (y - x);
            }
        });
    out
}

/// Train on `rows` of `m` (labels `y` indexed by row), standardised by `st`, at `s.c`.
pub fn train(m: &Matrix, y: &[bool], rows: &[u32], st: &Standardiser, s: &SsvmSettings) -> SsvmFit {
    train_path(m, y, rows, st, s, &[s.c]).remove(0)
}

/// Train at every C of `cs` (each to its own gap ε), returned in the order given.
///
/// The C values are solved in increasing order, each warm-started from the previous one:
/// cutting planes are lower bounds of R whatever C is, so the working set carries over (its α
/// rescaled to the new C, a feasible start), and the previous solution is the starting w_b. The
/// planes that pin R near w = 0 — most of the work at small C — are then found once.
pub fn train_path(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &SsvmSettings,
    cs: &[f64],
) -> Vec<SsvmFit> {
    let dim = m.d + 1;
    let pr = Problem::new(m, y, rows, st, s.loss);
    let pos_total = row_sum(m, &pr.pos_rows);
    let neg_total = row_sum(m, &pr.neg_rows);
    let mut order: Vec<usize> = (0..cs.len()).collect();
    order.sort_by(|&a, &b| cs[a].total_cmp(&cs[b]).then(a.cmp(&b)));
    let trace = std::env::var_os("AFFMAP_SSVM_TRACE").is_some();
    // Start: w_b = 0, all scores 0.
    let mut w_b = vec![0.0; dim];
    let mut s_b = vec![0.0; rows.len()];
    let t1 = Instant::now();
    let mut found = pr.most_violated(&s_b);
    let risk_at_zero = found.risk;
    let mut risk_b = found.risk;
    let mut time_argmax_s = t1.elapsed().as_secs_f64();
    let mut ws = WorkingSetDual::new(order.first().map_or(1.0, |&i| cs[i]));
    let mut planes: Vec<(Vec<f64>, u32)> = Vec::new(); // (g, iterations idle)
    let t0 = Instant::now();
    // A gap of at most ε/10 at w = 0 for the largest C.
    let c_max = cs.iter().copied().fold(0.0, f64::max);
    if let Some(g0) = pr.zero_plane(&pos_total, risk_at_zero, 0.2 * s.epsilon / c_max) {
        ws.push(1.0, &[dot(&g0, &g0)]);
        ws.solve(1e-2 * s.epsilon, 200_000);
        planes.push((g0, 0));
    }
    time_argmax_s += t0.elapsed().as_secs_f64();
    let mut fits: Vec<Option<SsvmFit>> = vec![None; cs.len()];
    for &ci in &order {
        let c = cs[ci];
        let primal = |w: &[f64], risk: f64| 0.5 * dot(w, w) + c * risk.max(0.0);
        if ws.c() != c {
            ws.set_c(c);
            ws.solve(1e-2 * s.epsilon, 200_000);
            found = pr.most_violated(&s_b);
        }
        let mut p_b = primal(&w_b, risk_b);
        let mut iterates = Vec::new();
        let (mut step, mut time_score_s, mut qp_steps, mut time_qp_s) = (0.0, 0.0, 0u32, 0.0);
        let mut time_plane_s = 0.0;
        let mut iteration = 0u32;
        let stop = loop {
            let dual = ws.objective();
            let gap = (p_b - dual) / c;
            if trace {
                eprintln!(
                    "C={c} it={iteration} P={p_b:.6} D={dual:.6} gap={gap:.2e} xi={risk_b:.4} \
                     step={step:.3} planes={} qp={qp_steps} |w|={:.3}",
                    ws.planes(),
                    dot(&w_b, &w_b).sqrt()
                );
            }
            iterates.push(Iterate {
                iteration,
                w: w_b.clone(),
                primal: p_b,
                dual_bound: dual,
                gap,
                slack: risk_b,
                step,
                violator_loss: found.v.loss,
                train_f1: sign_f1(&s_b, &pr.labels),
                planes: ws.planes(),
                qp_steps,
                time_score_s,
                time_argmax_s,
                time_plane_s,
                time_qp_s,
            });
            if gap <= s.epsilon {
                break Stop::Converged;
            }
            if iteration >= s.max_iterations {
                break Stop::StoppedAtCap;
            }
            iteration += 1;
            // The plane at the current cutting point (its labelling is in `found`).
            let t2 = Instant::now();
            let g = pr.plane(&found, &pos_total, &neg_total);
            time_plane_s = t2.elapsed().as_secs_f64();
            // 1. The working-set model's minimiser.
            let t3 = Instant::now();
            let mut row: Vec<f64> = planes.iter().map(|p| dot(&p.0, &g)).collect();
            row.push(dot(&g, &g));
            ws.push(found.v.loss, &row);
            planes.push((g, 0));
            // An inexact working-set solve only weakens the bound D (still valid) and w_t.
            let (steps, _) = ws.solve(1e-2 * s.epsilon, 200_000);
            qp_steps = steps as u32;
            let w_t = combine(ws.alpha(), planes.iter().map(|p| p.0.as_slice()), dim);
            // Idle planes (α exactly 0) leave after `drop_after` iterations; never the newest.
            let keep: Vec<bool> = ws
                .alpha()
                .iter()
                .zip(planes.iter_mut())
                .map(|(a, p)| {
                    p.1 = if *a > 0.0 { 0 } else { p.1 + 1 };
                    p.1 <= s.drop_after
                })
                .collect();
            if keep.iter().any(|k| !k) {
                ws.retain(&keep);
                let mut k = 0;
                planes.retain(|_| {
                    k += 1;
                    keep[k - 1]
                });
            }
            time_qp_s = t3.elapsed().as_secs_f64();
            // 2. Score w_t, line search between w_b and w_t.
            let t0 = Instant::now();
            let s_t = RawLinear::from_standardised(&w_t, st).scores(m, rows);
            time_score_s = t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let line = pr.line(&s_b, &s_t);
            let f_at = |t: f64| -> f64 { primal(&lerp(&w_b, &w_t, t), line.risk(t)) };
            let (t_best, p_best) = golden_min(f_at, p_b);
            step = t_best;
            if t_best > 0.0 {
                w_b = lerp(&w_b, &w_t, t_best);
                s_b = lerp_par(&s_b, &s_t, t_best);
                // f(t) = ½‖w‖² + C·max(R, 0), and R ≥ 0 (the labelling ȳ itself has Δ = 0).
                p_b = p_best;
                risk_b = (p_b - 0.5 * dot(&w_b, &w_b)) / c;
            }
            // 3. The next plane at w_c = w_b + μ·(w_t − w_b).
            let w_c = lerp(&w_b, &w_t, MU);
            let s_c = lerp_par(&s_b, &s_t, MU);
            found = pr.most_violated(&s_c);
            let p_c = primal(&w_c, found.risk);
            if p_c < p_b {
                (w_b, s_b, p_b, risk_b) = (w_c, s_c, p_c, found.risk);
            }
            time_argmax_s = t1.elapsed().as_secs_f64();
        };
        fits[ci] = Some(SsvmFit {
            iterates,
            stop,
            primal_at_zero: c * risk_at_zero,
        });
    }
    fits.into_iter().flatten().collect()
}

/// OCAS's cutting point: this far from the best point towards the working-set solution.
const MU: f64 = 0.1;

/// The t ∈ [0, 1] minimising the convex `f` on a line, with f(0) = `f0` known, and f there;
/// (0, f0) when nothing beats f0. If f(δ) ≥ f(0) for a small δ, convexity puts the minimum in
/// [0, δ]: t = 0, after one evaluation (the common case while the bound is flat around w_b).
/// Otherwise golden-section search on [δ, 1] (9 evaluations, then t = 1).
fn golden_min(f: impl Fn(f64) -> f64, f0: f64) -> (f64, f64) {
    const DELTA: f64 = 1e-3;
    let fd = f(DELTA);
    if fd >= f0 {
        return (0.0, f0);
    }
    let r = 0.5 * (5f64.sqrt() - 1.0);
    let (mut lo, mut hi) = (DELTA, 1.0f64);
    let mut x1 = hi - r * (hi - lo);
    let mut x2 = lo + r * (hi - lo);
    let (mut f1, mut f2) = (f(x1), f(x2));
    let mut best = (DELTA, fd);
    for e in [(x1, f1), (x2, f2)] {
        if e.1 < best.1 {
            best = e;
        }
    }
    for _ in 0..7 {
        let e = if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - r * (hi - lo);
            f1 = f(x1);
            (x1, f1)
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + r * (hi - lo);
            f2 = f(x2);
            (x2, f2)
        };
        if e.1 < best.1 {
            best = e;
        }
    }
    let one = f(1.0);
    if one < best.1 {
        best = (1.0, one);
    }
    best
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
                drop_after: [1000, 1, 5][case % 3],
            };
            let all: Vec<u32> = (0..n as u32).collect();
            let fit = train(&m, &y, &all, &st, &settings);
            assert_eq!(fit.stop, Stop::Converged);
            let last = fit.iterates.last().unwrap();
            let z: Vec<Vec<f64>> = rows
                .iter()
                .map(|r| vec![f64::from(r[0]), f64::from(r[1]), 1.0])
                .collect();
            let (w_star, opt) = exact(&z, &y, c, &loss);
            // The bound is below the optimum, the primal above it, within Cε of each other.
            assert!(
                last.dual_bound <= opt + 1e-6,
                "case {case}: {} > {opt}",
                last.dual_bound
            );
            assert!(
                last.primal >= opt - 1e-6 && last.primal <= opt + c * settings.epsilon + 1e-6,
                "case {case}: primal {} vs {opt}",
                last.primal
            );
            assert!(last.gap <= settings.epsilon);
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

    /// SVM-perf's algorithm (plain 1-slack cutting planes, the plane at the QP's solution, the
    /// working-set QP by clarabel from scratch) until the most violated constraint exceeds ξ
    /// by at most ε: an independent route to the same certified objective.
    fn reference_primal(
        m: &Matrix,
        y: &[bool],
        rows: &[u32],
        st: &Standardiser,
        c: f64,
        eps: f64,
    ) -> f64 {
        let pr = Problem::new(m, y, rows, st, TableLoss::F1);
        let (pt, nt) = (row_sum(m, &pr.pos_rows), row_sum(m, &pr.neg_rows));
        let dim = m.d + 1;
        let mut w = vec![0.0; dim];
        let mut planes: Vec<Vec<f64>> = Vec::new();
        let mut deltas = Vec::new();
        for _ in 0..5000 {
            let s = RawLinear::from_standardised(&w, st).scores(m, rows);
            let f = pr.most_violated(&s);
            let xi = planes
                .iter()
                .zip(&deltas)
                .map(|(g, d)| d - dot(&w, g))
                .fold(0.0, f64::max);
            if f.risk <= xi + eps {
                return 0.5 * dot(&w, &w) + c * f.risk.max(0.0);
            }
            planes.push(pr.plane(&f, &pt, &nt));
            deltas.push(f.v.loss);
            let gram: Vec<Vec<f64>> = planes
                .iter()
                .map(|a| planes.iter().map(|b| dot(a, b)).collect())
                .collect();
            let sol = crate::learn::qp::cutting_plane_dual(&gram, &deltas, c).unwrap();
            w = combine(&sol.x, planes.iter().map(Vec::as_slice), dim);
        }
        panic!("the reference did not converge");
    }

    #[test]
    fn matches_svm_perf_style_objectives_at_large_c() {
        let mut rng = Rng::new(21);
        let n = 400;
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..4).map(|_| rng.normal() as f32).collect())
            .collect();
        // Overlapping classes at about 1:25.
        let y: Vec<bool> = rows
            .iter()
            .map(|r| f64::from(r[0]) + 0.7 * f64::from(r[1]) + 0.8 * rng.normal() > 2.3)
            .collect();
        let p = y.iter().filter(|v| **v).count();
        assert!(p > 5 && p < 40, "{p} positives");
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let st = Standardiser::fit(&m, &all);
        let eps = 1e-3;
        let cs = [1.0, 10.0, 100.0, 1000.0];
        let s = SsvmSettings {
            epsilon: eps,
            max_iterations: 5000,
            ..SsvmSettings::default()
        };
        let path = train_path(&m, &y, &all, &st, &s, &cs);
        for (fit, &c) in path.iter().zip(&cs) {
            assert_eq!(fit.stop, Stop::Converged, "C = {c}");
            let ours = fit.solution().primal;
            let reference = reference_primal(&m, &y, &all, &st, c, eps);
            // Both lie in [opt, opt + Cε].
            assert!(
                (ours - reference).abs() <= c * eps * (1.0 + 1e-9),
                "C = {c}: ours {ours}, reference {reference}"
            );
            assert!(ours <= fit.primal_at_zero + 1e-9);
            // Cold (one C) and warm (the path) agree to the same certificate.
            let cold = train(&m, &y, &all, &st, &SsvmSettings { c, ..s.clone() });
            assert!((cold.solution().primal - ours).abs() <= c * eps * (1.0 + 1e-9));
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
        let a = train(&m, &y, &all, &st, &s);
        let best = a.iterates.iter().map(|i| i.train_f1).fold(0.0, f64::max);
        assert!(best > 0.8, "training F1 {best}");
        // Same result on one thread.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| train(&m, &y, &all, &st, &s));
        assert_eq!(a.iterates.len(), b.iterates.len());
        for (x, z) in a.iterates.iter().zip(&b.iterates) {
            assert_eq!(x.w, z.w);
        }
    }

    #[test]
    fn the_zero_plane_is_a_valid_cut_and_certifies_an_uninformative_problem_at_once() {
        // Labels independent of the features: w = 0 is (nearly) optimal at every C.
        let mut rng = Rng::new(21);
        let n = 4000;
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..4).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = (0..n).map(|_| rng.chance(0.02)).collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let st = Standardiser::fit(&m, &all);
        let pr = Problem::new(&m, &y, &all, &st, TableLoss::F1);
        let pos_total = row_sum(&m, &pr.pos_rows);
        let r0 = pr.most_violated(&vec![0.0; n]).risk;
        assert!((r0 - 1.0).abs() < 1e-12, "R(0) = {r0}");
        let g0 = pr
            .zero_plane(&pos_total, r0, 1e-8)
            .expect("an F1 loss with R(0) = 1");
        // A valid cut: R(w) ≥ 1 − w·g0 for any w (R is computed exactly by the argmax).
        for k in 0..50 {
            let w: Vec<f64> = (0..5)
                .map(|_| rng.normal() * 0.3 * (1 + k % 5) as f64)
                .collect();
            let sc = RawLinear::from_standardised(&w, &st).scores(&m, &all);
            let r = pr.most_violated(&sc).risk;
            assert!(r >= 1.0 - dot(&w, &g0) - 1e-9, "R(w) = {r} below the cut");
        }
        // It closes the gap at w = 0 without a single further plane at small and large C.
        for c in [0.1, 10.0] {
            let fit = train(
                &m,
                &y,
                &all,
                &st,
                &SsvmSettings {
                    c,
                    epsilon: 1e-3,
                    ..SsvmSettings::default()
                },
            );
            let sol = fit.solution();
            assert_eq!(fit.stop, Stop::Converged);
            assert!(sol.iteration <= 1, "C = {c}: {} iterations", sol.iteration);
            assert!(sol.primal <= fit.primal_at_zero + 1e-12);
        }
        // Not for the error rate: there Δ varies over the no-true-positive labellings.
        let er = Problem::new(&m, &y, &all, &st, TableLoss::ErrorRate);
        let r_er = er.most_violated(&vec![0.0; n]).risk;
        assert!(er.zero_plane(&pos_total, r_er, 1e-8).is_none());
    }
}
