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
//!
//! [`Slack::PerScene`] is the paper's eq. 6, one slack per training scene: R(w) = (1/m)·Σ_s
//! R_s(w), each R_s the same structural hinge on scene s's own rows and loss. Its n-slack
//! problem equals the 1-slack problem whose planes are means of one labelling per scene
//! (Joachims, Finley & Yu 2009), so the solver above runs unchanged on `Parts`: every argmax,
//! plane and line evaluation is a fixed-order sum over the scenes' own. Ψ's factor is m/n₊ in
//! every scene (Σ_s Ψ_s/m is then the pooled Ψ, and C means the same in both forms); the paper's
//! unnormalised form at C_paper = C·m/n₊² has the solution (m/n₊)·w.
//!
//! **Over ranks** ([`train_path_on`], [`train_paths_lockstep_on`]; see [`super::ranks`]) each
//! process holds a share of the scenes and scores only its rows; every sum over rows is a fold
//! of per-scene partial sums in scene order (so one process computes the same bits), the
//! argmax gathers each rank's positives and top negatives, the line search's candidate
//! negatives likewise, and the zero plane's coordinate descent visits the ranks in turn. The
//! working set, its QP and every w are computed the same on every rank, so every rank ends with
//! the model one process trains, whatever the number of ranks.

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::affine::{Affine, AffineVec};
use super::contingency::{TableLoss, Tables, Violator, argmax};
use super::data::{CHUNK, Matrix, RawLinear, Standardiser, row_sum};
use super::qp::WorkingSetDual;
use super::ranks::Net;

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
    /// One slack for the pooled training set, or one per training scene (eq. 6).
    pub slack: Slack,
    /// Whether Ψ carries the bias feature 1 (false: the learnt w has no offset in the space it
    /// is learnt in).
    pub bias: bool,
}

impl Default for SsvmSettings {
    fn default() -> Self {
        Self {
            c: 10.0,
            loss: TableLoss::F1,
            epsilon: 1e-3,
            max_iterations: 1000,
            drop_after: 20,
            slack: Slack::Pooled,
            bias: true,
        }
    }
}

/// Where the structural loss is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Slack {
    /// One slack, the loss of the labelling of all training poses pooled (Joachims 2005).
    #[default]
    Pooled,
    /// One slack per training scene, the loss of each scene's labelling (the S-SVM paper's
    /// eq. 6): R(w) = (1/m)·Σ_s R_s(w) over the m training scenes.
    PerScene,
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

/// (true positives, false positives, positives) of the positives predicted where score > 0.
pub fn sign_counts(scores: &[f64], y: &[bool]) -> [u64; 3] {
    let (mut tp, mut fp, mut p) = (0u64, 0u64, 0u64);
    for (s, &l) in scores.iter().zip(y) {
        p += u64::from(l);
        if *s > 0.0 {
            if l {
                tp += 1;
            } else {
                fp += 1;
            }
        }
    }
    [tp, fp, p]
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

/// The training problem: rows, labels and what every argmax needs. Its rows may be split
/// over ranks ([`Net`]): `rows`, `labels`, `pos_rows` and `neg_rows` are this rank's, `np`
/// and `nn` count every rank's, and the rows in [`Found`] and [`Line`] are global.
struct Problem<'a> {
    m: &'a Matrix,
    st: &'a Standardiser,
    net: Net<'a>,
    rows: &'a [u32],
    labels: Vec<bool>,
    pos_rows: Vec<u32>,
    neg_rows: Vec<u32>,
    /// Positives and negatives over every rank.
    np: usize,
    nn: usize,
    /// The scenes' position ranges in `rows` (non-empty, in order) and their first rows:
    /// every sum over rows is a fold of per-scene partial sums (see [`super::ranks`]), so it
    /// is the same bits however the scenes are dealt.
    segs: Vec<std::ops::Range<usize>>,
    starts: Vec<u32>,
    scale: f64,
    loss: TableLoss,
    /// The bias feature's value: 1, or 0 without a bias.
    bias: f64,
    /// The number of top negatives the last argmax needed: the first guess of the next.
    top_hint: std::sync::atomic::AtomicUsize,
}

/// The most violated labelling at one score vector.
struct Found {
    v: Violator,
    /// R at these scores.
    risk: f64,
    /// Positives (score, global row), descending.
    pos: Vec<(f64, u32)>,
    /// The highest negatives (score, global row), descending.
    neg: Vec<(f64, u32)>,
}

impl<'a> Problem<'a> {
    /// The problem over `rows` (its scenes at the position ranges `segs`, covering it) with
    /// Ψ's factor `scale` (1/n₊ for the pooled form).
    #[allow(clippy::too_many_arguments)]
    fn new(
        net: Net<'a>,
        m: &'a Matrix,
        y: &[bool],
        rows: &'a [u32],
        segs: &[std::ops::Range<usize>],
        st: &'a Standardiser,
        loss: TableLoss,
        scale: f64,
        bias: bool,
    ) -> Self {
        let (pos_rows, neg_rows) = super::data::split_by_label(y, rows);
        let counts = net.sum_counts(&[pos_rows.len() as u64, neg_rows.len() as u64]);
        let segs: Vec<std::ops::Range<usize>> =
            segs.iter().filter(|r| !r.is_empty()).cloned().collect();
        debug_assert_eq!(
            segs.iter().map(|r| r.len()).sum::<usize>(),
            rows.len(),
            "the scenes must cover the rows"
        );
        Problem {
            m,
            st,
            net,
            rows,
            labels: rows.iter().map(|&i| y[i as usize]).collect(),
            np: counts[0] as usize,
            nn: counts[1] as usize,
            starts: segs.iter().map(|r| rows[r.start]).collect(),
            segs,
            scale,
            pos_rows,
            neg_rows,
            loss,
            bias: if bias { 1.0 } else { 0.0 },
            top_hint: 0.into(),
        }
    }

    /// Σ of the raw rows `rows` (this rank's, ascending, among the problem's): per-scene
    /// partial sums folded in scene order over every rank.
    fn sum_rows(&self, rows: &[u32]) -> Vec<f64> {
        let mut partials = Vec::with_capacity(self.starts.len());
        let mut from = 0;
        for k in 0..self.starts.len() {
            let end = match self.starts.get(k + 1) {
                Some(&next) => from + rows[from..].partition_point(|&i| i < next),
                None => rows.len(),
            };
            if end > from {
                partials.push(row_sum(self.m, &rows[from..end]));
            }
            from = end;
        }
        self.net.fold(&partials, self.m.d)
    }

    /// The rows of `list` this rank holds, as local ids, ascending.
    fn mine(&self, list: &[(f64, u32)]) -> Vec<u32> {
        sorted(list.iter().filter_map(|p| self.net.mine(p.1)).collect())
    }

    /// The first number of top negatives [`Self::argmax_of`] selects.
    fn first_selection(&self) -> usize {
        let hint = self.top_hint.load(std::sync::atomic::Ordering::Relaxed);
        (4 * self.np).max(1024).max(2 * hint)
    }

    /// The exact loss-augmented argmax at `scores` (one per row of `rows`).
    fn most_violated(&self, scores: &[f64]) -> Found {
        // Only the highest negatives can be labelled positive: keep those above the rank-0 cut.
        let cut = Tables::negative_cut(&self.loss, self.np, self.nn, self.scale, 0);
        let mut pos: Vec<(f64, u32)> = Vec::with_capacity(self.pos_rows.len());
        let mut neg: Vec<(f64, u32)> = Vec::new();
        for (k, &i) in self.rows.iter().enumerate() {
            if self.labels[k] {
                pos.push((scores[k], i));
            } else if scores[k] > cut {
                neg.push((scores[k], i));
            }
        }
        let total = self.negative_sum(scores);
        let (pos, _) = self.net.top(pos, usize::MAX);
        if self.net.size() > 1 {
            // Over ranks, each sends its highest few first: enough unless the argmax needs
            // more than they hold (then every candidate, below).
            let keep = 4 * self.first_selection();
            let (top, some_left) = self.net.top(neg.clone(), keep);
            if !some_left {
                return self
                    .argmax_of(pos, top, total, usize::MAX)
                    .expect("every negative above the cut is present");
            }
            if let Some(f) = self.argmax_of(pos.clone(), top, total, keep) {
                return f;
            }
        }
        let (neg, _) = self.net.top(neg, usize::MAX);
        self.argmax_of(pos, neg, total, usize::MAX)
            .expect("every negative above the cut is present")
    }

    /// Σ of the negatives' scores (fixed chunks within each scene, the scenes' partial sums
    /// folded in order: thread- and rank-count independent).
    fn negative_sum(&self, scores: &[f64]) -> f64 {
        let partials: Vec<f64> = self
            .segs
            .iter()
            .map(|r| {
                scores[r.clone()]
                    .par_chunks(CHUNK)
                    .zip(self.labels[r.clone()].par_chunks(CHUNK))
                    .map(|(s, l)| s.iter().zip(l).filter(|x| !*x.1).map(|x| x.0).sum::<f64>())
                    .collect::<Vec<f64>>()
                    .iter()
                    .sum()
            })
            .collect();
        self.net.fold1(&partials)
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
        let (np, nn) = (self.np, self.nn);
        let order = super::ranks::desc;
        pos.par_sort_unstable_by(order);
        // Select the top B (B growing ×4) until the one ranked B is below the rank-B cut, and
        // sort only those B: O(n) selection instead of an O(n log n) sort of everything. Start
        // from twice what the previous argmax (a nearby w) needed: usually one selection.
        let mut bsel = self.first_selection();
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
        let k = 4 * self.first_selection();
        let (pos, neg) = if k < self.nn {
            let mut lows: Vec<f64> = (0..self.rows.len())
                .filter(|&j| !self.labels[j])
                .map(|j| sa[j].min(sb[j]))
                .collect();
            // The one ranked k over every rank is among each rank's k + 1 highest.
            if lows.len() > k + 1 {
                lows.select_nth_unstable_by(k, |a, b| b.total_cmp(a));
                lows.truncate(k + 1);
            }
            let mut lows = self.net.concat(lows);
            let (_, l, _) = lows.select_nth_unstable_by(k, |a, b| b.total_cmp(a));
            let l = *l;
            let mut pos = Vec::with_capacity(self.pos_rows.len());
            let mut neg = Vec::new();
            for (j, &i) in self.rows.iter().enumerate() {
                if self.labels[j] {
                    pos.push((sa[j], sb[j], i));
                } else if sa[j].max(sb[j]) >= l {
                    neg.push((sa[j], sb[j], i));
                }
            }
            (self.net.pairs(pos), Some(self.net.pairs(neg)))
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
            let cut = Tables::negative_cut(&p.loss, p.np, p.nn, p.scale, 0);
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
        let (st, d) = (self.st, self.m.d);
        let (pos, neg, v) = (&f.pos, &f.neg, &f.v);
        // Σ_S z for a set S given its raw sum and size.
        let zsum = |raw: &[f64], count: usize| -> Vec<f64> {
            let mut out: Vec<f64> = (0..d)
                .map(|j| (raw[j] - count as f64 * st.mean[j]) * st.inv_std[j])
                .collect();
            out.push(count as f64 * self.bias);
            out
        };
        // False negatives: positives after the a-th; false positives: the first b negatives.
        let fn_sum = if pos.len() - v.a <= pos.len() / 2 {
            self.sum_rows(&self.mine(&pos[v.a..]))
        } else {
            sub(pos_total, &self.sum_rows(&self.mine(&pos[..v.a])))
        };
        let fp_sum = if v.b <= self.nn / 2 {
            self.sum_rows(&self.mine(&neg[..v.b]))
        } else {
            // Most negatives are false positives: sum the others (kept ones past b and every
            // negative at or below the cut).
            let chosen: std::collections::HashSet<u32> =
                self.mine(&neg[..v.b]).into_iter().collect();
            let r: Vec<u32> = self
                .neg_rows
                .iter()
                .copied()
                .filter(|i| !chosen.contains(i))
                .collect();
            sub(neg_total, &self.sum_rows(&r))
        };
        let zf = zsum(&fn_sum, pos.len() - v.a);
        let zp = zsum(&fp_sum, v.b);
        zf.iter()
            .zip(&zp)
            .map(|(a, b)| 2.0 * self.scale * (a - b))
            .collect()
    }
}

/// The structural risk R as a weighted sum of independent argmax problems over disjoint row
/// ranges: one problem for the pooled form, one per training scene for eq. 6. Ψ's factor is
/// the same for every part, (number of parts)/n₊, and each part's weight is 1/(number of
/// parts), so Σ_parts weight·Ψ_part equals the pooled Ψ: the two forms differ only in where
/// the loss is measured, and C means the same in both.
///
/// Over ranks ([`Net`]) the pooled problem spans them (its steps exchange candidates and
/// partial sums), while a scene's problem lies wholly on the rank that holds the scene: each
/// rank solves its own parts, and their risks and planes are gathered and added in scene order.
struct Parts<'a> {
    net: Net<'a>,
    m: &'a Matrix,
    st: &'a Standardiser,
    /// This rank's parts: the pooled problem, or one per scene of this rank.
    parts: Vec<Part<'a>>,
    pooled: bool,
    /// Every part's weight: 1 / (parts over every rank).
    weight: f64,
    /// Ψ's factor, (parts over every rank) / n₊.
    scale: f64,
    /// This rank's labels, in the order of `rows`.
    labels: Vec<bool>,
    loss: TableLoss,
    bias: f64,
    /// Training positives in all.
    n_pos: usize,
}

struct Part<'a> {
    /// Its positions in `rows` (and in every score vector).
    at: std::ops::Range<usize>,
    pr: Problem<'a>,
    /// Raw feature sums of its positives and of its negatives.
    pos_total: Vec<f64>,
    neg_total: Vec<f64>,
}

/// The most violated labelling of every part at one score vector.
struct Violated {
    /// This rank's parts' labellings.
    found: Vec<Found>,
    /// R there: Σ weight·R_part.
    risk: f64,
    /// Δ of the joint labelling: Σ weight·Δ_part.
    loss: f64,
}

impl<'a> Parts<'a> {
    /// `scenes`: the scenes' position ranges in `rows`, in order and covering it (per-scene
    /// sums, and the per-scene slack's parts; empty scenes are skipped).
    #[allow(clippy::too_many_arguments)]
    fn new(
        net: Net<'a>,
        m: &'a Matrix,
        y: &[bool],
        rows: &'a [u32],
        scenes: &[std::ops::Range<usize>],
        st: &'a Standardiser,
        s: &SsvmSettings,
    ) -> Self {
        let labels: Vec<bool> = rows.iter().map(|&i| y[i as usize]).collect();
        let segs: Vec<std::ops::Range<usize>> =
            scenes.iter().filter(|r| !r.is_empty()).cloned().collect();
        debug_assert!(
            segs.first().is_none_or(|r| r.start == 0)
                && segs.windows(2).all(|w| w[0].end == w[1].start)
                && segs.last().map_or(rows.is_empty(), |r| r.end == rows.len()),
            "the scenes must cover the rows, in order"
        );
        let pooled = s.slack == Slack::Pooled;
        let mine = [
            labels.iter().filter(|l| **l).count() as u64,
            segs.len() as u64,
        ];
        let counts = net.sum_counts(&mine);
        let n_pos = counts[0] as usize;
        let k = if pooled { 1.0 } else { counts[1].max(1) as f64 };
        let scale = k / n_pos.max(1) as f64;
        let part = |net: Net<'a>, at: std::ops::Range<usize>, segs: &[std::ops::Range<usize>]| {
            let pr = Problem::new(
                net,
                m,
                y,
                &rows[at.clone()],
                segs,
                st,
                s.loss,
                scale,
                s.bias,
            );
            Part {
                pos_total: pr.sum_rows(&pr.pos_rows),
                neg_total: pr.sum_rows(&pr.neg_rows),
                at,
                pr,
            }
        };
        let parts = if pooled {
            vec![part(net, 0..rows.len(), &segs)]
        } else {
            segs.iter()
                .map(|at| {
                    part(
                        net.local(),
                        at.clone(),
                        std::slice::from_ref(&(0..at.len())),
                    )
                })
                .collect()
        };
        Parts {
            net,
            m,
            st,
            parts,
            pooled,
            weight: 1.0 / k,
            scale,
            labels,
            loss: s.loss,
            bias: if s.bias { 1.0 } else { 0.0 },
            n_pos,
        }
    }

    /// Every part's values over every rank, in scene order (this rank's given): the pooled
    /// problem's are already global.
    fn gathered(&self, mine: Vec<f64>) -> Vec<f64> {
        if self.pooled {
            mine
        } else {
            self.net.f64s(&mine).concat()
        }
    }

    /// Training F1 of sign(scores) over every rank.
    fn sign_f1(&self, scores: &[f64]) -> f64 {
        let c = self.net.sum_counts(&sign_counts(scores, &self.labels));
        f1(c[0] as usize, c[1] as usize, c[2] as usize)
    }

    /// The exact loss-augmented argmax of every part at `scores` (one per row of `rows`).
    fn most_violated(&self, scores: &[f64]) -> Violated {
        let found: Vec<Found> = if self.pooled {
            let p = &self.parts[0];
            vec![p.pr.most_violated(&scores[p.at.clone()])]
        } else {
            self.parts
                .par_iter()
                .map(|p| p.pr.most_violated(&scores[p.at.clone()]))
                .collect()
        };
        let all = self.gathered(found.iter().flat_map(|f| [f.risk, f.v.loss]).collect());
        let (mut risk, mut loss) = (0.0, 0.0);
        for x in all.chunks_exact(2) {
            risk += self.weight * x[0];
            loss += self.weight * x[1];
        }
        Violated { found, risk, loss }
    }

    /// The cutting plane of the joint labelling: Σ weight·g_part.
    fn plane(&self, v: &Violated) -> Vec<f64> {
        let gs: Vec<Vec<f64>> = if self.pooled {
            let p = &self.parts[0];
            vec![p.pr.plane(&v.found[0], &p.pos_total, &p.neg_total)]
        } else {
            self.parts
                .par_iter()
                .zip(&v.found)
                .map(|(p, f)| p.pr.plane(f, &p.pos_total, &p.neg_total))
                .collect()
        };
        let weighted: Vec<Vec<f64>> = gs
            .iter()
            .map(|g| g.iter().map(|b| self.weight * b).collect())
            .collect();
        let net = if self.pooled {
            self.net.local()
        } else {
            self.net
        };
        net.fold(&weighted, self.m.d + 1)
    }

    /// R on the line s_a + t·(s_b − s_a), t ∈ [0, 1]: this rank's parts' lines.
    fn line<'l>(&'l self, sa: &'l [f64], sb: &'l [f64]) -> Vec<Line<'l>> {
        let one = |p: &'l Part<'a>| p.pr.line(&sa[p.at.clone()], &sb[p.at.clone()]);
        if self.pooled {
            vec![one(&self.parts[0])]
        } else {
            self.parts.par_iter().map(one).collect()
        }
    }

    /// R at `t` on the lines [`Self::line`] gave, summed over every part.
    fn line_risk(&self, lines: &[Line<'_>], t: f64) -> f64 {
        let risks: Vec<f64> = if self.pooled {
            lines.iter().map(|l| l.risk(t)).collect()
        } else {
            lines.par_iter().map(|l| l.risk(t)).collect()
        };
        self.gathered(risks).iter().map(|r| self.weight * r).sum()
    }

    /// `r` as rank `from` left it, on every rank.
    fn pass(&self, r: AffineVec, from: usize) -> AffineVec {
        if self.net.size() == 1 {
            r
        } else {
            AffineVec::from_flat(self.net.pass(&r.to_flat(), from))
        }
    }

    /// One cutting plane that holds all of R's subdifferential at w = 0, when the loss is an
    /// F_β loss. At w = 0 every score ties and, in a part with positives, every labelling with
    /// no true positive attains R_part(0) = Δ = 1; in a part without positives, every labelling
    /// with a false positive does. So ∂R(0) contains g(λ) = (2/n₊)·(Σ_pos z − Σ_neg λ_i z_i)
    /// for every λ ∈ [0, 1]^{n₋} that labels at least one negative of each positive-free part
    /// (λ_i: the probability that negative i is labelled positive, a product distribution over
    /// those labellings; g(λ) is the mixture of their planes, itself a valid plane with Δ = 1).
    /// In a positive-free part with n₋ negatives, λ_i ≥ 1/n₋ keeps the part's λ sum ≥ 1 (its
    /// labellings' hull is {λ ∈ [0, 1]^{n₋} : Σ λ ≥ 1}). Over that box the minimum-norm
    /// element, by projected coordinate descent on the box-constrained least squares
    /// min ‖Σ_pos z − Σ λ_i z_i‖², bounds the primal from below by C − ½C²‖g‖² at once
    /// (descent runs until ‖g‖² ≤ `target`): where w = 0 is optimal (or nearly), the gap closes
    /// in one iteration instead of the hundreds of single-labelling planes it takes to rebuild
    /// this mixture. `None` for other losses or when R(0) ≠ 1.
    ///
    /// Over ranks each sweep visits the negatives rank after rank, r passed along: the same
    /// steps in the same order as one process.
    fn zero_plane(&self, risk_at_zero: f64, target: f64) -> Option<Vec<f64>> {
        if !matches!(self.loss, TableLoss::FBeta { .. })
            || self.n_pos == 0
            || (risk_at_zero - 1.0).abs() > 1e-12
        {
            return None;
        }
        let (m, st, d, bias) = (self.m, self.st, self.m.d, self.bias);
        let (rank, ranks) = (self.net.rank(), self.net.size());
        // Every part's weight × scale is 1/n₊.
        let factor = 2.0 * self.weight * self.scale;
        let totals: Vec<Vec<f64>> = self.parts.iter().map(|p| p.pos_total.clone()).collect();
        let net = if self.pooled {
            self.net.local()
        } else {
            self.net
        };
        let pos_total = net.fold(&totals, d);
        // Each negative with its lower bound on λ: 0, or 1/n₋ in a positive-free part (so its
        // λ sum is ≥ 1 whatever the descent does: a box, not a coupled constraint).
        let mut free: Vec<(u32, f64)> = Vec::new();
        for p in &self.parts {
            let lo = if p.pr.np == 0 {
                1.0 / p.pr.nn.max(1) as f64
            } else {
                0.0
            };
            free.extend(p.pr.neg_rows.iter().map(|&i| (i, lo)));
        }
        // r = Σ_pos z − Σ λ_i z_i, from λ at its lower bounds; kept as r̃ + γ·u so that each
        // step reads a row's stored values only (see `affine`).
        let aff = Affine::new(st, bias);
        let np = self.n_pos as f64;
        let mut r0 = vec![0.0; d + 1];
        for j in 0..d {
            r0[j] += (pos_total[j] - np * st.mean[j]) * st.inv_std[j];
        }
        r0[d] += np * bias;
        let mut r = AffineVec::from_dense(&aff, r0);
        for turn in 0..ranks {
            if turn == rank {
                for &(i, lo) in &free {
                    if lo > 0.0 {
                        r.add_row(&aff, m, i as usize, -lo);
                    }
                }
            }
            r = self.pass(r, turn);
        }
        let mut lambda: Vec<f64> = free.iter().map(|f| f.1).collect();
        let norm2_of = |r: &AffineVec| {
            let v = r.to_dense(&aff);
            dot(&v, &v)
        };
        let mut norm2 = norm2_of(&r);
        let start = norm2;
        // ‖g‖² = factor²·‖r‖² ≤ target closes the gap at w = 0 to ½·C·target.
        let target_r = target / factor.powi(2);
        // Shrinking (as liblinear's): a λ that stayed at a bound, pushed outwards, for
        // `ZERO_PLANE_SHRINK` sweeps in a row leaves the sweeps; when the others stall, one
        // full sweep over every λ decides whether to stop or to carry on with all of them.
        // Any λ in the box gives a valid plane, so this only changes how fast ‖g‖ falls.
        // Per negative: p = u·(a ⊙ x) and ‖z‖², worked out on its first visit.
        let mut q: Vec<(f64, f64)> = vec![(f64::NAN, f64::NAN); free.len()];
        let mut idle = vec![0u8; free.len()];
        let all = || (0..free.len() as u32).collect::<Vec<u32>>();
        let mut active = all();
        let mut sweeps = 0;
        let mut full = true;
        while sweeps < ZERO_PLANE_SWEEPS && norm2 > target_r {
            sweeps += 1;
            r.refresh(&aff);
            let mut kept = Vec::with_capacity(active.len());
            for turn in 0..ranks {
                if turn == rank {
                    for &k in &active {
                        let k = k as usize;
                        let (i, lo) = free[k];
                        let l = &mut lambda[k];
                        let qk = &mut q[k];
                        let moved = m.with_parts(i as usize, |h, ix, v| {
                            if qk.1.is_nan() {
                                let c = aff.consts_parts(h, ix, v);
                                *qk = (c.p, aff.z_norm2(c));
                            }
                            let (p, qq) = *qk;
                            if qq == 0.0 {
                                return None;
                            }
                            let next = (*l + r.dot_parts(&aff, h, ix, v, p) / qq).clamp(lo, 1.0);
                            let step = next - *l;
                            if step != 0.0 {
                                r.add_parts(&aff, h, ix, v, -step, p);
                                *l = next;
                            }
                            Some(step != 0.0)
                        });
                        let Some(moved) = moved else {
                            continue;
                        };
                        if moved {
                            idle[k] = 0;
                        } else {
                            idle[k] = idle[k].saturating_add(1);
                        }
                        if full || idle[k] < ZERO_PLANE_SHRINK {
                            kept.push(k as u32);
                        }
                    }
                }
                r = self.pass(r, turn);
            }
            let now = norm2_of(&r);
            let gain = norm2 - now;
            norm2 = now;
            let stalled = gain <= 1e-6 * start;
            if stalled && full {
                break;
            }
            // After a stall on the shrunk set, or a full sweep that still gained: the next
            // sweep is over everything once more, then shrinking resumes.
            full = stalled;
            if full {
                kept = all();
                idle.iter_mut().for_each(|x| *x = 0);
            }
            active = kept;
        }
        if std::env::var_os("AFFMAP_SSVM_TRACE").is_some() {
            eprintln!(
                "zero plane: {sweeps} sweeps, |g|² {:.3e} (target {target:.3e})",
                norm2 * factor.powi(2)
            );
        }
        Some(r.to_dense(&aff).iter().map(|x| factor * x).collect())
    }
}

/// Sweeps of the coordinate descent behind [`Parts::zero_plane`] (each one pass over the
/// training negatives; it stops earlier at its target or once a sweep gains < 10⁻⁶ of the
/// start).
const ZERO_PLANE_SWEEPS: usize = 100;

/// Sweeps a λ may sit at a bound, pushed outwards, before the zero plane's descent skips it.
const ZERO_PLANE_SHRINK: u8 = 2;

/// Σ_k α_k g_k: the w of a dual solution.
pub(crate) fn combine<'g>(
    alpha: &[f64],
    planes: impl Iterator<Item = &'g [f64]>,
    dim: usize,
) -> Vec<f64> {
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
pub(crate) fn lerp(a: &[f64], b: &[f64], t: f64) -> Vec<f64> {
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
    let all = std::iter::once(0..rows.len()).collect::<Vec<_>>();
    train_path_scenes(m, y, rows, &all, st, s, cs)
}

/// [`train_path`] with the training scenes' position ranges in `rows` (in order, covering
/// it), which the per-scene slack ([`Slack::PerScene`]) measures its loss on.
pub fn train_path_scenes(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    scenes: &[std::ops::Range<usize>],
    st: &Standardiser,
    s: &SsvmSettings,
    cs: &[f64],
) -> Vec<SsvmFit> {
    train_path_on(Net::solo(m.n), m, y, rows, scenes, st, s, cs)
}

/// [`train_path_scenes`] on this rank's share of the scenes (see [`super::ranks`]): `m`, `y`,
/// `rows` and `scenes` are this rank's, and every rank gets the fits one process would.
#[allow(clippy::too_many_arguments)]
pub fn train_path_on(
    net: Net<'_>,
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    scenes: &[std::ops::Range<usize>],
    st: &Standardiser,
    s: &SsvmSettings,
    cs: &[f64],
) -> Vec<SsvmFit> {
    let mut path = PathSolver::new(net, m, y, rows, scenes, st, s, cs);
    while let Some(raw) = path.advance() {
        let t = Instant::now();
        let s_t = raw.scores(m, rows);
        path.resume(s_t, t.elapsed().as_secs_f64());
    }
    path.finish()
}

/// One training problem of [`train_paths_lockstep`]: rows (ascending), their scenes' position
/// ranges (as [`train_path_scenes`] takes them) and the standardisation.
pub struct PathProblem<'a> {
    /// Training rows, ascending.
    pub rows: &'a [u32],
    /// The scenes' position ranges in `rows`.
    pub scenes: Vec<std::ops::Range<usize>>,
    /// The standardisation fitted on `rows`.
    pub st: &'a Standardiser,
    /// Whether every iterate keeps its w (else only each C's solution does: the others are
    /// left empty, which is all the caller needs when it reads only the solutions).
    pub keep_iterates: bool,
}

/// [`train_path_scenes`] for several problems over one matrix at once (the folds and
/// rotations of one affordance), in lockstep: each round, every path not yet finished runs to
/// the point where it needs its working-set solution scored on its rows, and one pass over the
/// union of their rows ([`RawLinear::scores_many`]) scores them all, each row read once. Every
/// path makes the same steps on the same numbers as alone, so the fits are the same bits; each
/// iterate's `time_score_s` is the shared pass's time times its share of the rows scored.
pub fn train_paths_lockstep(
    m: &Matrix,
    y: &[bool],
    problems: &[PathProblem<'_>],
    s: &SsvmSettings,
    cs: &[f64],
) -> Vec<Vec<SsvmFit>> {
    train_paths_lockstep_on(Net::solo(m.n), m, y, problems, s, cs)
}

/// [`train_paths_lockstep`] on this rank's share of the scenes (see [`train_path_on`]).
pub fn train_paths_lockstep_on(
    net: Net<'_>,
    m: &Matrix,
    y: &[bool],
    problems: &[PathProblem<'_>],
    s: &SsvmSettings,
    cs: &[f64],
) -> Vec<Vec<SsvmFit>> {
    let mut paths: Vec<PathSolver<'_>> = problems
        .iter()
        .map(|p| {
            let mut path = PathSolver::new(net, m, y, p.rows, &p.scenes, p.st, s, cs);
            path.keep_iterates = p.keep_iterates;
            path
        })
        .collect();
    loop {
        let asks: Vec<(usize, RawLinear)> = paths
            .iter_mut()
            .enumerate()
            .filter_map(|(k, p)| p.advance().map(|raw| (k, raw)))
            .collect();
        if asks.is_empty() {
            break;
        }
        let scored = RawLinear::score_round(m, &asks, |k| problems[k].rows);
        for ((k, _), (s_t, share)) in asks.iter().zip(scored) {
            paths[*k].resume(s_t, share);
        }
    }
    paths.into_iter().map(PathSolver::finish).collect()
}

/// The solver of one warm-started C path, advanced a step at a time: [`Self::advance`] runs
/// to where the next working-set solution must be scored on the training rows (or to the end
/// of the path), [`Self::resume`] takes those scores and carries on. The C values are solved
/// in increasing order, each warm-started from the previous one (see [`train_path`]).
struct PathSolver<'a> {
    st: &'a Standardiser,
    s: SsvmSettings,
    pr: Parts<'a>,
    cs: Vec<f64>,
    /// Indices of `cs`, increasing C; `next` is the next to start.
    order: Vec<usize>,
    next: usize,
    dim: usize,
    trace: bool,
    risk_at_zero: f64,
    /// The best point so far, its scores and R there.
    w_b: Vec<f64>,
    s_b: Vec<f64>,
    risk_b: f64,
    /// The most violated labelling at the last cutting point.
    found: Violated,
    time_argmax_s: f64,
    ws: WorkingSetDual,
    /// The working set's planes and how many iterations each has been idle.
    planes: Vec<(Vec<f64>, u32)>,
    fits: Vec<Option<SsvmFit>>,
    /// The C being solved.
    at: Option<AtC>,
    /// The working-set solution waiting for its scores.
    w_t: Vec<f64>,
    /// Whether iterates before each C's last keep their w.
    keep_iterates: bool,
}

/// A [`PathSolver`]'s state within one C.
struct AtC {
    ci: usize,
    c: f64,
    p_b: f64,
    iterates: Vec<Iterate>,
    iteration: u32,
    step: f64,
    qp_steps: u32,
    time_score_s: f64,
    time_plane_s: f64,
    time_qp_s: f64,
}

impl<'a> PathSolver<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        net: Net<'a>,
        m: &'a Matrix,
        y: &[bool],
        rows: &'a [u32],
        scenes: &[std::ops::Range<usize>],
        st: &'a Standardiser,
        s: &SsvmSettings,
        cs: &[f64],
    ) -> Self {
        let dim = m.d + 1;
        let pr = Parts::new(net, m, y, rows, scenes, st, s);
        let mut order: Vec<usize> = (0..cs.len()).collect();
        order.sort_by(|&a, &b| cs[a].total_cmp(&cs[b]).then(a.cmp(&b)));
        let trace = std::env::var_os("AFFMAP_SSVM_TRACE").is_some();
        // Start: w_b = 0, all scores 0.
        let w_b = vec![0.0; dim];
        let s_b = vec![0.0; rows.len()];
        let t1 = Instant::now();
        let found = pr.most_violated(&s_b);
        let risk_at_zero = found.risk;
        let risk_b = found.risk;
        let mut time_argmax_s = t1.elapsed().as_secs_f64();
        let mut ws = WorkingSetDual::new(order.first().map_or(1.0, |&i| cs[i]));
        let mut planes: Vec<(Vec<f64>, u32)> = Vec::new();
        let t0 = Instant::now();
        // A gap of at most ε/10 at w = 0 for the largest C.
        let c_max = cs.iter().copied().fold(0.0, f64::max);
        if let Some(g0) = pr.zero_plane(risk_at_zero, 0.2 * s.epsilon / c_max) {
            ws.push(1.0, &[dot(&g0, &g0)]);
            ws.solve(1e-2 * s.epsilon, 200_000);
            planes.push((g0, 0));
        }
        time_argmax_s += t0.elapsed().as_secs_f64();
        PathSolver {
            st,
            s: s.clone(),
            pr,
            cs: cs.to_vec(),
            order,
            next: 0,
            dim,
            trace,
            risk_at_zero,
            w_b,
            s_b,
            risk_b,
            found,
            time_argmax_s,
            ws,
            planes,
            fits: vec![None; cs.len()],
            at: None,
            w_t: Vec::new(),
            keep_iterates: true,
        }
    }

    /// Run to the next working-set solution to be scored and return it (raw space), or
    /// `None` when every C is solved.
    fn advance(&mut self) -> Option<RawLinear> {
        let s = &self.s;
        loop {
            if self.at.is_none() {
                let &ci = self.order.get(self.next)?;
                self.next += 1;
                let c = self.cs[ci];
                if self.ws.c() != c {
                    self.ws.set_c(c);
                    self.ws.solve(1e-2 * s.epsilon, 200_000);
                    self.found = self.pr.most_violated(&self.s_b);
                }
                self.at = Some(AtC {
                    ci,
                    c,
                    p_b: 0.5 * dot(&self.w_b, &self.w_b) + c * self.risk_b.max(0.0),
                    iterates: Vec::new(),
                    iteration: 0,
                    step: 0.0,
                    qp_steps: 0,
                    time_score_s: 0.0,
                    time_plane_s: 0.0,
                    time_qp_s: 0.0,
                });
            }
            let at = self.at.as_mut().expect("a C is being solved");
            let c = at.c;
            let dual = self.ws.objective();
            let gap = (at.p_b - dual) / c;
            if self.trace {
                eprintln!(
                    "C={c} it={} P={:.6} D={dual:.6} gap={gap:.2e} xi={:.4} step={:.3} \
                     planes={} qp={} |w|={:.3}",
                    at.iteration,
                    at.p_b,
                    self.risk_b,
                    at.step,
                    self.ws.planes(),
                    at.qp_steps,
                    dot(&self.w_b, &self.w_b).sqrt()
                );
            }
            if !self.keep_iterates
                && let Some(last) = at.iterates.last_mut()
            {
                last.w = Vec::new();
            }
            at.iterates.push(Iterate {
                iteration: at.iteration,
                w: self.w_b.clone(),
                primal: at.p_b,
                dual_bound: dual,
                gap,
                slack: self.risk_b,
                step: at.step,
                violator_loss: self.found.loss,
                train_f1: self.pr.sign_f1(&self.s_b),
                planes: self.ws.planes(),
                qp_steps: at.qp_steps,
                time_score_s: at.time_score_s,
                time_argmax_s: self.time_argmax_s,
                time_plane_s: at.time_plane_s,
                time_qp_s: at.time_qp_s,
            });
            let stop = if gap <= s.epsilon {
                Some(Stop::Converged)
            } else if at.iteration >= s.max_iterations {
                Some(Stop::StoppedAtCap)
            } else {
                None
            };
            if let Some(stop) = stop {
                let at = self.at.take().expect("a C is being solved");
                self.fits[at.ci] = Some(SsvmFit {
                    iterates: at.iterates,
                    stop,
                    primal_at_zero: c * self.risk_at_zero,
                });
                continue;
            }
            at.iteration += 1;
            // The plane at the current cutting point (its labelling is in `found`).
            let t2 = Instant::now();
            let g = self.pr.plane(&self.found);
            at.time_plane_s = t2.elapsed().as_secs_f64();
            // 1. The working-set model's minimiser.
            let t3 = Instant::now();
            let mut row: Vec<f64> = self.planes.iter().map(|p| dot(&p.0, &g)).collect();
            row.push(dot(&g, &g));
            self.ws.push(self.found.loss, &row);
            self.planes.push((g, 0));
            // An inexact working-set solve only weakens the bound D (still valid) and w_t.
            let (steps, _) = self.ws.solve(1e-2 * s.epsilon, 200_000);
            at.qp_steps = steps as u32;
            let w_t = combine(
                self.ws.alpha(),
                self.planes.iter().map(|p| p.0.as_slice()),
                self.dim,
            );
            // Idle planes (α exactly 0) leave after `drop_after` iterations; never the newest.
            let keep: Vec<bool> = self
                .ws
                .alpha()
                .iter()
                .zip(self.planes.iter_mut())
                .map(|(a, p)| {
                    p.1 = if *a > 0.0 { 0 } else { p.1 + 1 };
                    p.1 <= s.drop_after
                })
                .collect();
            if keep.iter().any(|k| !k) {
                self.ws.retain(&keep);
                let mut k = 0;
                self.planes.retain(|_| {
                    k += 1;
                    keep[k - 1]
                });
            }
            at.time_qp_s = t3.elapsed().as_secs_f64();
            // 2. w_t is scored by the caller.
            let raw = RawLinear::from_standardised(&w_t, self.st);
            self.w_t = w_t;
            return Some(raw);
        }
    }

    /// Carry on from [`Self::advance`] with the scores `s_t` of the solution it returned on
    /// the training rows (taking `secs` to compute): the line search between w_b and w_t, then
    /// the next cutting point.
    fn resume(&mut self, s_t: Vec<f64>, secs: f64) {
        let at = self.at.as_mut().expect("resume follows advance");
        let c = at.c;
        let primal = |w: &[f64], risk: f64| 0.5 * dot(w, w) + c * risk.max(0.0);
        let w_t = std::mem::take(&mut self.w_t);
        at.time_score_s = secs;
        let t1 = Instant::now();
        let (w_b, s_b) = (&self.w_b, &self.s_b);
        let line = self.pr.line(s_b, &s_t);
        let f_at = |t: f64| -> f64 { primal(&lerp(w_b, &w_t, t), self.pr.line_risk(&line, t)) };
        let (t_best, p_best) = golden_min(f_at, at.p_b);
        drop(line);
        at.step = t_best;
        if t_best > 0.0 {
            self.w_b = lerp(&self.w_b, &w_t, t_best);
            self.s_b = lerp_par(&self.s_b, &s_t, t_best);
            // f(t) = ½‖w‖² + C·max(R, 0), and R ≥ 0 (the labelling ȳ itself has Δ = 0).
            at.p_b = p_best;
            self.risk_b = (at.p_b - 0.5 * dot(&self.w_b, &self.w_b)) / c;
        }
        // 3. The next plane at w_c = w_b + μ·(w_t − w_b).
        let w_c = lerp(&self.w_b, &w_t, MU);
        let s_c = lerp_par(&self.s_b, &s_t, MU);
        self.found = self.pr.most_violated(&s_c);
        let p_c = primal(&w_c, self.found.risk);
        if p_c < at.p_b {
            (self.w_b, self.s_b, at.p_b, self.risk_b) = (w_c, s_c, p_c, self.found.risk);
        }
        self.time_argmax_s = t1.elapsed().as_secs_f64();
    }

    /// The fits, in the order of the C values given.
    fn finish(self) -> Vec<SsvmFit> {
        debug_assert!(self.at.is_none(), "finish after advance returned None");
        self.fits.into_iter().flatten().collect()
    }
}

/// OCAS's cutting point: this far from the best point towards the working-set solution.
pub(crate) const MU: f64 = 0.1;

/// The t ∈ [0, 1] minimising the convex `f` on a line, with f(0) = `f0` known, and f there;
/// (0, f0) when nothing beats f0. If f(δ) ≥ f(0) for a small δ, convexity puts the minimum in
/// [0, δ]: t = 0, after one evaluation (the common case while the bound is flat around w_b).
/// Otherwise golden-section search on [δ, 1] (9 evaluations, then t = 1).
pub(crate) fn golden_min(f: impl Fn(f64) -> f64, f0: f64) -> (f64, f64) {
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
    use crate::core::rng::Rng;
    use crate::learn::contingency::TableLoss;
    use crate::learn::qp::{self, structural_primal};

    /// The exact structural SVM: one constraint per labelling ȳ′ (2^n of them).
    fn exact(z: &[Vec<f64>], y: &[bool], c: f64, loss: &TableLoss) -> (Vec<f64>, f64) {
        let n = z.len();
        let p = y.iter().filter(|v| **v).count();
        let dim = z[0].len();
        let all = std::iter::once(0..n).collect::<Vec<_>>();
        let planes: Vec<(Vec<f64>, f64)> = scene_planes(z, y, &all, 1.0 / p.max(1) as f64, loss)
            .into_iter()
            .map(|(_, g, d)| (g, d))
            .collect();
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
                ..SsvmSettings::default()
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
            assert_certified(last, &w_star, opt, c, settings.epsilon, case);
        }
    }

    /// The solution `last` is certified against the exact optimum (w*, opt): the bound is below
    /// the optimum, the primal above it within Cε, the gap ≤ ε, and by strong convexity
    /// ‖w − w*‖² ≤ 2Cε.
    fn assert_certified(last: &Iterate, w_star: &[f64], opt: f64, c: f64, eps: f64, case: usize) {
        assert!(
            last.dual_bound <= opt + 1e-6,
            "case {case}: {} > {opt}",
            last.dual_bound
        );
        assert!(
            last.primal >= opt - 1e-6 && last.primal <= opt + c * eps + 1e-6,
            "case {case}: primal {} vs {opt}",
            last.primal
        );
        assert!(last.gap <= eps);
        let dist2: f64 = last
            .w
            .iter()
            .zip(w_star)
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        assert!(dist2 <= 2.0 * c * eps + 1e-6, "case {case}: {dist2}");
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
        let np = rows.iter().filter(|&&i| y[i as usize]).count();
        let pr = Problem::new(
            Net::solo(m.n),
            m,
            y,
            rows,
            std::slice::from_ref(&(0..rows.len())),
            st,
            TableLoss::F1,
            1.0 / np as f64,
            true,
        );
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
        // Labels independent of the features: w = 0 is (nearly) optimal at every C. Eight
        // scenes of 500 rows, the third without positives.
        let mut rng = Rng::new(21);
        let n = 4000;
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..4).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = (0..n)
            .map(|i| rng.chance(0.02) && !(1000..1500).contains(&i))
            .collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let scenes: Vec<std::ops::Range<usize>> = (0..8).map(|k| 500 * k..500 * (k + 1)).collect();
        let st = Standardiser::fit(&m, &all);
        for (slack, bias) in [
            (Slack::Pooled, true),
            (Slack::PerScene, true),
            (Slack::PerScene, false),
        ] {
            let s = SsvmSettings {
                slack,
                bias,
                ..SsvmSettings::default()
            };
            let pr = Parts::new(Net::solo(m.n), &m, &y, &all, &scenes, &st, &s);
            let r0 = pr.most_violated(&vec![0.0; n]).risk;
            assert!((r0 - 1.0).abs() < 1e-12, "R(0) = {r0}");
            let g0 = pr.zero_plane(r0, 1e-8).expect("an F1 loss with R(0) = 1");
            if !bias {
                assert_eq!(g0[4], 0.0);
            }
            // A valid cut: R(w) ≥ 1 − w·g0 for any w (R is computed exactly by the argmax).
            for k in 0..50 {
                let mut w: Vec<f64> = (0..5)
                    .map(|_| rng.normal() * 0.3 * (1 + k % 5) as f64)
                    .collect();
                if !bias {
                    w[4] = 0.0;
                }
                let sc = RawLinear::from_standardised(&w, &st).scores(&m, &all);
                let r = pr.most_violated(&sc).risk;
                assert!(
                    r >= 1.0 - dot(&w, &g0) - 1e-9,
                    "{slack:?}: R(w) = {r} below the cut"
                );
            }
            // It closes the gap at w = 0 without a single further plane at small and large C.
            for c in [0.1, 10.0] {
                let fit = train_path_scenes(
                    &m,
                    &y,
                    &all,
                    &scenes,
                    &st,
                    &SsvmSettings {
                        c,
                        epsilon: 1e-3,
                        ..s.clone()
                    },
                    &[c],
                )
                .remove(0);
                let sol = fit.solution();
                assert_eq!(fit.stop, Stop::Converged);
                assert!(sol.iteration <= 1, "C = {c}: {} iterations", sol.iteration);
                assert!(sol.primal <= fit.primal_at_zero + 1e-12);
            }
        }
        // Not for the error rate: there Δ varies over the no-true-positive labellings.
        let s = SsvmSettings {
            loss: TableLoss::ErrorRate,
            ..SsvmSettings::default()
        };
        let er = Parts::new(Net::solo(m.n), &m, &y, &all, &scenes, &st, &s);
        let r_er = er.most_violated(&vec![0.0; n]).risk;
        assert!(er.zero_plane(r_er, 1e-8).is_none());
    }

    /// Every labelling of every scene with Ψ's factor `scale` on the raw sums: the planes of
    /// eq. 6, tagged by scene.
    fn scene_planes(
        z: &[Vec<f64>],
        y: &[bool],
        scenes: &[std::ops::Range<usize>],
        scale: f64,
        loss: &TableLoss,
    ) -> Vec<(usize, Vec<f64>, f64)> {
        let dim = z[0].len();
        let mut planes = Vec::new();
        for (k, sc) in scenes.iter().enumerate() {
            let len = sc.len();
            let p = sc.clone().filter(|&i| y[i]).count();
            for mask in 0u32..(1 << len) {
                let mut g = vec![0.0; dim];
                let (mut a, mut b) = (0, 0);
                for (bit, i) in sc.clone().enumerate() {
                    let pred = mask >> bit & 1 == 1;
                    match (y[i], pred) {
                        (true, true) => a += 1,
                        (false, true) => b += 1,
                        _ => {}
                    }
                    if y[i] != pred {
                        let sgn = if y[i] { 2.0 } else { -2.0 };
                        for j in 0..dim {
                            g[j] += sgn * scale * z[i][j];
                        }
                    }
                }
                planes.push((k, g, loss.loss(a, b, p, len - p)));
            }
        }
        planes
    }

    #[test]
    fn per_scene_slack_equals_the_exact_n_slack_qp_and_the_papers_scaling() {
        let mut rng = Rng::new(5);
        let mut differs = 0;
        for case in 0..18 {
            let k = 2 + case % 2; // scenes
            let lens: Vec<usize> = (0..k).map(|j| 3 + (case + j) % 3).collect();
            let n: usize = lens.iter().sum();
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|_| vec![rng.normal() as f32, rng.normal() as f32])
                .collect();
            let mut y: Vec<bool> = (0..n)
                .map(|i| rows[i][0] + 0.5 * rows[i][1] > 0.4)
                .collect();
            y[0] = true;
            let mut scenes = Vec::new();
            let mut at = 0;
            for l in &lens {
                scenes.push(at..at + l);
                at += l;
            }
            // Every other case, the last scene has no positives.
            if case % 2 == 1 {
                for i in scenes[k - 1].clone() {
                    y[i] = false;
                }
            }
            let bias = case % 3 != 2;
            let loss = [TableLoss::F1, TableLoss::FBeta { beta: 2.0 }][case % 2];
            let c = [1.0, 10.0, 100.0][case % 3];
            let m = Matrix::from_rows(&rows);
            let st = Standardiser::identity(2);
            let settings = SsvmSettings {
                c,
                loss,
                epsilon: 1e-4,
                max_iterations: 2000,
                slack: Slack::PerScene,
                bias,
                ..SsvmSettings::default()
            };
            let all: Vec<u32> = (0..n as u32).collect();
            let fit = train_path_scenes(&m, &y, &all, &scenes, &st, &settings, &[c]).remove(0);
            assert_eq!(fit.stop, Stop::Converged, "case {case}");
            let last = fit.solution();
            let z: Vec<Vec<f64>> = rows
                .iter()
                .map(|r| {
                    vec![
                        f64::from(r[0]),
                        f64::from(r[1]),
                        if bias { 1.0 } else { 0.0 },
                    ]
                })
                .collect();
            let np = y.iter().filter(|v| **v).count() as f64;
            let scale = k as f64 / np;
            let planes = scene_planes(&z, &y, &scenes, scale, &loss);
            let sol = qp::n_slack_primal(&planes, k, c / k as f64).unwrap();
            let (w_star, opt) = (sol.x[..3].to_vec(), sol.objective);
            assert_certified(last, &w_star, opt, c, settings.epsilon, case);
            if !bias {
                assert_eq!(last.w[2], 0.0);
            }
            // The pooled problem is a different one.
            let (_, pooled) = exact(&z, &y, c, &loss);
            if (pooled - opt).abs() > 1e-3 * opt {
                differs += 1;
            }
            // The paper's eq. 6 as written (Ψ = Σ y_i z_i, C_paper·Σ ξ_s) has the solution
            // v* = (m/n₊)·w* at C_paper = C·m/n₊² (the mapping docs/learning.md documents).
            let paper = scene_planes(&z, &y, &scenes, 1.0, &loss);
            let c_paper = c * k as f64 / (np * np);
            let v = qp::n_slack_primal(&paper, k, c_paper).unwrap();
            for j in 0..3 {
                assert!(
                    (v.x[j] - scale * w_star[j]).abs() <= 1e-5 * (1.0 + v.x[j].abs()),
                    "case {case}: v {:?} vs (m/n₊)·w* {:?}",
                    &v.x[..3],
                    w_star.iter().map(|x| x * scale).collect::<Vec<_>>()
                );
            }
        }
        assert!(
            differs >= 9,
            "only {differs} of 18 differ from the pooled optimum"
        );
    }

    #[test]
    fn per_scene_training_is_thread_count_independent() {
        let mut rng = Rng::new(13);
        let n = 3000;
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..4).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = rows.iter().map(|r| r[0] + r[1] > 2.6).collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let scenes: Vec<std::ops::Range<usize>> = (0..6).map(|k| 500 * k..500 * (k + 1)).collect();
        let st = Standardiser::fit(&m, &all);
        let s = SsvmSettings {
            slack: Slack::PerScene,
            epsilon: 1e-3,
            ..SsvmSettings::default()
        };
        let a = train_path_scenes(&m, &y, &all, &scenes, &st, &s, &[1.0, 100.0]);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| train_path_scenes(&m, &y, &all, &scenes, &st, &s, &[1.0, 100.0]));
        for (fa, fb) in a.iter().zip(&b) {
            assert_eq!(fa.stop, Stop::Converged);
            assert_eq!(fa.iterates.len(), fb.iterates.len());
            for (x, z) in fa.iterates.iter().zip(&fb.iterates) {
                assert_eq!(x.w, z.w);
                assert_eq!(x.primal, z.primal);
            }
        }
        // It learns: training F1 at s > 0 well above the base rate at C = 100.
        assert!(
            a[1].solution().train_f1 > 0.6,
            "{}",
            a[1].solution().train_f1
        );
    }

    /// Every field of two paths' fits, bit for bit.
    fn same_fits(a: &[SsvmFit], b: &[SsvmFit], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (fa, fb) in a.iter().zip(b) {
            assert_eq!(fa.stop, fb.stop, "{what}");
            assert_eq!(
                fa.primal_at_zero.to_bits(),
                fb.primal_at_zero.to_bits(),
                "{what}"
            );
            assert_eq!(fa.iterates.len(), fb.iterates.len(), "{what}");
            for (x, z) in fa.iterates.iter().zip(&fb.iterates) {
                let bits = |i: &Iterate| {
                    let mut v: Vec<u64> = i.w.iter().map(|x| x.to_bits()).collect();
                    v.extend(
                        [
                            i.primal,
                            i.dual_bound,
                            i.gap,
                            i.slack,
                            i.step,
                            i.violator_loss,
                            i.train_f1,
                        ]
                        .map(f64::to_bits),
                    );
                    v.extend([i.iteration as u64, i.planes as u64, u64::from(i.qp_steps)]);
                    v
                };
                assert_eq!(bits(x), bits(z), "{what}, iteration {}", x.iteration);
            }
        }
    }

    #[test]
    fn ranks_holding_shares_of_the_scenes_train_the_single_process_bits() {
        use crate::learn::ranks::{Group, deal};
        // Seven scenes of unequal sizes, sparse trailing columns, rare positives (none in the
        // fourth scene): more negatives per rank than a rank sends of its top ones, so the
        // truncated exchanges and their fallbacks are exercised too.
        let sizes = [3000usize, 4200, 2500, 3300, 4000, 2600, 3400];
        let n: usize = sizes.iter().sum();
        let fx = crate::learn::ranks::fixture::Scenes::new(&sizes, 17, 3.0);
        let (m, y, train_a, train_b) = (&fx.m, &fx.y, &fx.train_a, &fx.train_b);
        let p = y.iter().filter(|v| **v).count();
        assert!(p > 100 && p < n / 20, "{p} positives");
        let positions = |rows: &[u32], scenes, offset| fx.positions(rows, scenes, offset);
        let st_a = Standardiser::fit(m, train_a);
        let st_b = Standardiser::fit(m, train_b);
        let cs = [0.01, 1.0, 30.0];
        // On `ranks` ranks: each rank's share of the matrix, labels and rows, trained as one.
        let run = |ranks: usize, slack: Slack, lockstep: bool| -> Vec<Vec<Vec<SsvmFit>>> {
            let s = SsvmSettings {
                slack,
                epsilon: 1e-3,
                ..SsvmSettings::default()
            };
            let shares = deal(&sizes, ranks);
            let members = Group::members(ranks);
            std::thread::scope(|sc| {
                let handles: Vec<_> = shares
                    .iter()
                    .enumerate()
                    .map(|(r, share)| {
                        let (members, s, fx, positions) = (&members, &s, &fx, &positions);
                        let (st_a, st_b) = (&st_a, &st_b);
                        let share = share.clone();
                        sc.spawn(move || {
                            let sh = fx.share(share.clone());
                            let (mm, yy, ra, rb) = (&sh.m, sh.y, &sh.train_a, &sh.train_b);
                            let net = Net::new(&members[r], sh.lo as u32, sh.hi - sh.lo);
                            let sa = positions(ra, share.clone(), sh.lo);
                            let sb = positions(rb, share.clone(), sh.lo);
                            if lockstep {
                                let problems = [
                                    PathProblem {
                                        rows: ra,
                                        scenes: sa,
                                        st: st_a,
                                        keep_iterates: true,
                                    },
                                    PathProblem {
                                        rows: rb,
                                        scenes: sb,
                                        st: st_b,
                                        keep_iterates: true,
                                    },
                                ];
                                train_paths_lockstep_on(net, mm, yy, &problems, s, &cs)
                            } else {
                                vec![train_path_on(net, mm, yy, ra, &sa, st_a, s, &cs)]
                            }
                        })
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().unwrap()).collect()
            })
        };
        for slack in [Slack::Pooled, Slack::PerScene] {
            // One process, as the stages call it.
            let one = train_path_scenes(
                m,
                y,
                train_a,
                &positions(train_a, 0..7, 0),
                &st_a,
                &SsvmSettings {
                    slack,
                    epsilon: 1e-3,
                    ..SsvmSettings::default()
                },
                &cs,
            );
            assert!(
                one.iter().any(
                    |f| f.solution().iteration >= 3 && f.solution().w.iter().any(|x| *x != 0.0)
                ),
                "{slack:?}: a non-trivial path"
            );
            assert!(one.iter().all(|f| f.stop == Stop::Converged), "{slack:?}");
            for ranks in [1, 2, 3] {
                for (r, fits) in run(ranks, slack, false).iter().enumerate() {
                    same_fits(
                        &one,
                        &fits[0],
                        &format!("{slack:?}, {ranks} ranks, rank {r}"),
                    );
                }
            }
            let together = train_paths_lockstep(
                m,
                y,
                &[
                    PathProblem {
                        rows: train_a,
                        scenes: positions(train_a, 0..7, 0),
                        st: &st_a,
                        keep_iterates: true,
                    },
                    PathProblem {
                        rows: train_b,
                        scenes: positions(train_b, 0..7, 0),
                        st: &st_b,
                        keep_iterates: true,
                    },
                ],
                &SsvmSettings {
                    slack,
                    epsilon: 1e-3,
                    ..SsvmSettings::default()
                },
                &cs,
            );
            same_fits(&one, &together[0], &format!("{slack:?}, lockstep"));
            for (r, fits) in run(3, slack, true).iter().enumerate() {
                for (k, f) in fits.iter().enumerate() {
                    same_fits(
                        &together[k],
                        f,
                        &format!("{slack:?}, lockstep on 3 ranks, rank {r}, path {k}"),
                    );
                }
            }
        }
    }
}
