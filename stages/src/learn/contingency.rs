//! Contingency-table losses and the loss-augmented argmax of eq. 13 of the S-SVM paper.
//!
//! For scores s_i = w·x_i and the labelling ȳ′, the loss-augmented objective is
//! Δ(a, b, c, d) + scale · Σ_i y′_i s_i. For a fixed table (a, b) (a true positives, b false
//! positives) the best labelling marks the a highest-scoring positives and the b
//! highest-scoring negatives positive (eq. 15), so with P, N the sorted-descending scores of
//! positives and negatives and their prefix sums SP, SN:
//!
//! objective(a, b) = Δ(a, b) + scale · (2·SP(a) − SP(p) + 2·SN(b) − SN(n)).
//!
//! [`argmax_oracle`] enumerates all (p + 1)(n + 1) tables — what SVM-perf does. [`argmax`] uses
//! that, for a fixed a, every supported loss is concave in b (its increments do not increase)
//! and 2·scale·N_b decreases, so the objective's increments in b are non-increasing: a binary
//! search finds the first b whose increment is ≤ 0, the best b for that a, in O(log n). With the
//! sort, O(n log n) in all. The increments are computed in closed form so that they are
//! non-increasing in floating point too (rounding is monotone), which makes the binary search
//! exact rather than approximately right; both functions evaluate the objective with the same
//! [`Tables::objective`] and break ties towards the smallest a, then the smallest b.

use serde::{Deserialize, Serialize};

/// A loss computed from the contingency table (a = TP, b = FP, c = FN, d = TN).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case", deny_unknown_fields)]
pub enum TableLoss {
    /// 1 − F_β (F_β = (1 + β²)·a / ((1 + β²)·a + β²·c + b)); β = 1 is the paper's F1 loss.
    /// When there is nothing to find and nothing is predicted (a + b + c = 0), F_β = 1.
    FBeta {
        /// β > 0: recall is β times as important as precision.
        beta: f64,
    },
    /// The error rate (b + c) / (a + b + c + d).
    ErrorRate,
}

impl TableLoss {
    /// The F1 loss.
    pub const F1: TableLoss = TableLoss::FBeta { beta: 1.0 };

    /// The loss for a = TP, b = FP with p positives and n negatives in all.
    pub fn loss(&self, a: usize, b: usize, p: usize, n: usize) -> f64 {
        match *self {
            TableLoss::FBeta { beta } => {
                let b2 = beta * beta;
                let den = a as f64 + b2 * p as f64 + b as f64;
                if den == 0.0 {
                    0.0
                } else {
                    1.0 - (1.0 + b2) * a as f64 / den
                }
            }
            TableLoss::ErrorRate => {
                let total = p + n;
                if total == 0 {
                    0.0
                } else {
                    (b + (p - a)) as f64 / total as f64
                }
            }
        }
    }

    /// loss(a, b + 1) − loss(a, b) in closed form, non-increasing in b also in floating point.
    fn increment_b(&self, a: usize, b: usize, p: usize, n: usize) -> f64 {
        match *self {
            TableLoss::FBeta { beta } => {
                let b2 = beta * beta;
                let k = a as f64 + b2 * p as f64 + b as f64;
                if k == 0.0 {
                    // From "nothing to find, nothing predicted" (F = 1) to one false positive.
                    1.0
                } else {
                    (1.0 + b2) * a as f64 / (k * (k + 1.0))
                }
            }
            TableLoss::ErrorRate => 1.0 / (p + n) as f64,
        }
    }

    /// The loss's own value of the classifier's score-sign table, for traces.
    pub fn describe(&self) -> String {
        match *self {
            TableLoss::FBeta { beta: 1.0 } => "1 - F1".to_owned(),
            TableLoss::FBeta { beta } => format!("1 - F_{beta}"),
            TableLoss::ErrorRate => "error rate".to_owned(),
        }
    }
}

/// Sorted scores and prefix sums of one argmax problem.
#[derive(Debug, Clone)]
pub struct Tables {
    /// Positives' scores, descending.
    pub pos: Vec<f64>,
    /// Negatives' scores, descending.
    pub neg: Vec<f64>,
    /// `pos_prefix[a]` = sum of the a highest positive scores.
    pub pos_prefix: Vec<f64>,
    /// `neg_prefix[b]` = sum of the b highest negative scores.
    pub neg_prefix: Vec<f64>,
    /// Negatives in all (≥ `neg.len()` when only the top negatives are kept).
    pub n_neg: usize,
    /// Σ of every negative score.
    pub neg_total: f64,
    /// The factor on Σ y′ s (1/n in the trainer's normalised Ψ).
    pub scale: f64,
}

fn prefix(v: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len() + 1);
    let mut s = 0.0;
    out.push(0.0);
    for x in v {
        s += x;
        out.push(s);
    }
    out
}

impl Tables {
    /// From already sorted (descending) scores.
    pub fn from_sorted(pos: Vec<f64>, neg: Vec<f64>, scale: f64) -> Self {
        let pos_prefix = prefix(&pos);
        let neg_prefix = prefix(&neg);
        let n_neg = neg.len();
        let neg_total = neg_prefix[n_neg];
        Self {
            pos,
            neg,
            pos_prefix,
            neg_prefix,
            n_neg,
            neg_total,
            scale,
        }
    }

    /// With only the negatives that can be labelled positive: `top` (sorted descending) are
    /// the highest negatives, enough that no lower one can be in the best labelling (see
    /// [`Tables::negative_cut`]), `n_neg` the negatives in all and `neg_total` the sum of all
    /// their scores. The argmax is then the same as with all negatives sorted.
    pub fn from_top_negatives(
        pos: Vec<f64>,
        top: Vec<f64>,
        n_neg: usize,
        neg_total: f64,
        scale: f64,
    ) -> Self {
        let mut t = Self::from_sorted(pos, top, scale);
        t.n_neg = n_neg;
        t.neg_total = neg_total;
        t
    }

    /// A score cut for the negatives from rank `from_b` on: if the negative at rank `from_b`
    /// (0-based, in descending order) scores at or below −max_a Δ-increment(a, from_b) / (2·scale),
    /// no negative from that rank on is labelled positive by the argmax, since the increments
    /// only fall with b. With `from_b = 0` it bounds every negative.
    pub fn negative_cut(loss: &TableLoss, p: usize, n: usize, scale: f64, from_b: usize) -> f64 {
        let max_inc = (0..=p)
            .map(|a| loss.increment_b(a, from_b, p, n))
            .fold(0.0, f64::max);
        -max_inc / (2.0 * scale)
    }

    /// From unsorted scores (sorts them; NaN-free input is the caller's business, NaNs sort
    /// last).
    pub fn new(mut pos: Vec<f64>, mut neg: Vec<f64>, scale: f64) -> Self {
        pos.sort_unstable_by(|x, y| y.total_cmp(x));
        neg.sort_unstable_by(|x, y| y.total_cmp(x));
        Self::from_sorted(pos, neg, scale)
    }

    /// The loss-augmented objective of table (a, b).
    pub fn objective(&self, loss: &TableLoss, a: usize, b: usize) -> f64 {
        let (p, n) = (self.pos.len(), self.n_neg);
        let sp = 2.0 * self.pos_prefix[a] - self.pos_prefix[p];
        let sn = 2.0 * self.neg_prefix[b] - self.neg_total;
        loss.loss(a, b, p, n) + self.scale * (sp + sn)
    }
}

/// The most violated constraint: the table and its objective.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Violator {
    /// True positives: the `a` highest-scoring positives are labelled positive.
    pub a: usize,
    /// False positives: the `b` highest-scoring negatives are labelled positive.
    pub b: usize,
    /// Δ(a, b).
    pub loss: f64,
    /// The loss-augmented objective.
    pub objective: f64,
}

/// The exact argmax in O(n log n): a binary search over b for every a.
pub fn argmax(t: &Tables, loss: &TableLoss) -> Violator {
    let (p, n) = (t.pos.len(), t.n_neg);
    let kept = t.neg.len();
    let mut best: Option<Violator> = None;
    for a in 0..=p {
        // The first b whose increment obj(a, b+1) − obj(a, b) is <= 0; increments are
        // non-increasing in b, so that b maximises obj(a, ·) (the smallest such b on ties).
        let inc = |b: usize| loss.increment_b(a, b, p, n) + 2.0 * t.scale * t.neg[b];
        let (mut lo, mut hi) = (0usize, kept);
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            if inc(mid) > 0.0 {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        let b = lo;
        let obj = t.objective(loss, a, b);
        if best.is_none_or(|v| obj > v.objective) {
            best = Some(Violator {
                a,
                b,
                loss: loss.loss(a, b, p, n),
                objective: obj,
            });
        }
    }
    best.unwrap_or(Violator {
        a: 0,
        b: 0,
        loss: 0.0,
        objective: 0.0,
    })
}

/// The obvious O(p · n) enumeration of every table (the reference implementation's method):
/// the test oracle and the benchmark's baseline.
pub fn argmax_oracle(t: &Tables, loss: &TableLoss) -> Violator {
    let (p, n) = (t.pos.len(), t.n_neg);
    let mut best = Violator {
        a: 0,
        b: 0,
        loss: loss.loss(0, 0, p, n),
        objective: t.objective(loss, 0, 0),
    };
    for a in 0..=p {
        for b in 0..=t.neg.len() {
            let obj = t.objective(loss, a, b);
            if obj > best.objective {
                best = Violator {
                    a,
                    b,
                    loss: loss.loss(a, b, p, n),
                    objective: obj,
                };
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    fn losses() -> Vec<TableLoss> {
        vec![
            TableLoss::F1,
            TableLoss::FBeta { beta: 0.5 },
            TableLoss::FBeta { beta: 2.0 },
            TableLoss::ErrorRate,
        ]
    }

    /// The fast argmax reaches the oracle's maximum (to 1e-12, relative) and, where that
    /// maximum is not tied within 1e-9 by another table, picks the very same table. Exact
    /// plateaus (tied scores whose increment is exactly 0) are ties in exact arithmetic that
    /// floating-point prefix sums split by an ulp either way.
    fn check(t: &Tables, what: &str) -> bool {
        let mut same = true;
        for loss in losses() {
            let fast = argmax(t, &loss);
            let slow = argmax_oracle(t, &loss);
            let tol = 1e-12 * slow.objective.abs().max(1.0);
            assert!(
                fast.objective >= slow.objective - tol,
                "{what} {loss:?}: fast {fast:?} oracle {slow:?}"
            );
            assert_eq!(fast.objective, t.objective(&loss, fast.a, fast.b));
            assert_eq!(
                fast.loss,
                loss.loss(fast.a, fast.b, t.pos.len(), t.neg.len())
            );
            let (p, n) = (t.pos.len(), t.neg.len());
            let runner_up = (0..=p)
                .flat_map(|a| (0..=n).map(move |b| (a, b)))
                .filter(|&(a, b)| (a, b) != (slow.a, slow.b))
                .map(|(a, b)| t.objective(&loss, a, b))
                .fold(f64::NEG_INFINITY, f64::max);
            if runner_up < slow.objective - 1e-9 {
                assert_eq!(
                    (fast.a, fast.b),
                    (slow.a, slow.b),
                    "{what} {loss:?}: unique maximum"
                );
            } else {
                same &= (fast.a, fast.b) == (slow.a, slow.b);
            }
        }
        same
    }

    #[test]
    fn matches_the_oracle_on_random_instances() {
        let mut rng = Rng::new(11);
        let mut tied = 0;
        for case in 0..400 {
            let p = rng.below(12) as usize;
            let n = rng.below(60) as usize;
            let scale = [1.0, 0.1, 1.0 / (p + n).max(1) as f64, 10.0][case % 4];
            let draw = |rng: &mut Rng| {
                if case % 3 == 0 {
                    // Heavy ties: a handful of levels.
                    (rng.below(5) as f64 - 2.0) * 0.5
                } else {
                    rng.normal() * 2.0
                }
            };
            let pos: Vec<f64> = (0..p).map(|_| draw(&mut rng)).collect();
            let neg: Vec<f64> = (0..n).map(|_| draw(&mut rng)).collect();
            if !check(&Tables::new(pos, neg, scale), &format!("case {case}")) {
                tied += 1;
            }
        }
        // Ties in exact arithmetic are a minority even with five score levels.
        assert!(tied < 100, "{tied} of 400 instances tied");
    }

    #[test]
    fn keeping_only_the_negatives_above_the_cut_changes_nothing() {
        let mut rng = Rng::new(8);
        for case in 0..100 {
            let pos: Vec<f64> = (0..1 + case % 9).map(|_| rng.normal()).collect();
            let neg: Vec<f64> = (0..200).map(|_| rng.normal() - 1.0).collect();
            let scale = 1.0 / pos.len() as f64;
            for loss in losses() {
                let full = Tables::new(pos.clone(), neg.clone(), scale);
                let cut = Tables::negative_cut(&loss, pos.len(), neg.len(), scale, 0);
                let top: Vec<f64> = full.neg.iter().copied().filter(|s| *s > cut).collect();
                let part = Tables::from_top_negatives(
                    full.pos.clone(),
                    top,
                    neg.len(),
                    full.neg_total,
                    scale,
                );
                let (a, b) = (argmax(&full, &loss), argmax(&part, &loss));
                assert_eq!(
                    (a.a, a.b, a.objective),
                    (b.a, b.b, b.objective),
                    "case {case} {loss:?}"
                );
            }
        }
    }

    #[test]
    fn degenerate_instances() {
        // All negative, all positive, empty, all scores equal, zero scores (w = 0).
        check(
            &Tables::new(vec![], vec![0.5, -1.0, 2.0], 1.0),
            "all negative",
        );
        check(
            &Tables::new(vec![0.5, -1.0, 2.0], vec![], 1.0),
            "all positive",
        );
        check(&Tables::new(vec![], vec![], 1.0), "empty");
        check(&Tables::new(vec![1.0; 7], vec![1.0; 30], 0.1), "all equal");
        check(&Tables::new(vec![0.0; 4], vec![0.0; 40], 1.0), "w = 0");
        // With w = 0 the most violated labelling marks nothing positive: Δ = 1.
        let v = argmax(
            &Tables::new(vec![0.0; 4], vec![0.0; 40], 1.0),
            &TableLoss::F1,
        );
        assert_eq!((v.a, v.b, v.loss), (0, 0, 1.0));
    }

    #[test]
    fn matches_on_a_larger_imbalanced_instance() {
        let mut rng = Rng::new(5);
        let pos: Vec<f64> = (0..40).map(|_| rng.normal() + 1.0).collect();
        let neg: Vec<f64> = (0..4000).map(|_| rng.normal() - 1.0).collect();
        check(&Tables::new(pos, neg, 1.0 / 4040.0), "1:100");
    }

    #[test]
    fn losses_at_known_tables() {
        // a = 3, b = 1, c = 2 (p = 5): F1 = 6 / 9.
        assert!((TableLoss::F1.loss(3, 1, 5, 10) - (1.0 - 6.0 / 9.0)).abs() < 1e-15);
        // F2 = 5·3 / (5·3 + 4·2 + 1) = 15 / 24.
        let f2 = TableLoss::FBeta { beta: 2.0 };
        assert!((f2.loss(3, 1, 5, 10) - (1.0 - 15.0 / 24.0)).abs() < 1e-15);
        assert!((TableLoss::ErrorRate.loss(3, 1, 5, 10) - 3.0 / 15.0).abs() < 1e-15);
        assert_eq!(TableLoss::F1.loss(0, 0, 0, 10), 0.0);
        assert_eq!(TableLoss::F1.loss(0, 2, 0, 10), 1.0);
    }
}
