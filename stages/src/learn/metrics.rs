//! Classification metrics from scores: precision/recall/F1 at a threshold (positive where
//! score > threshold), the F1-best threshold, the precision–recall curve and average precision.

use serde::{Deserialize, Serialize};

/// Precision, recall and F1 with the table they come from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Prf {
    /// True positives.
    pub tp: u64,
    /// False positives.
    pub fp: u64,
    /// False negatives.
    pub fn_: u64,
    /// TP / (TP + FP), 0 when nothing is predicted.
    pub precision: f64,
    /// TP / (TP + FN), 0 when there is nothing to find.
    pub recall: f64,
    /// 2TP / (2TP + FP + FN), 1 when both are empty.
    pub f1: f64,
}

impl Prf {
    /// From a table.
    pub fn from_table(tp: u64, fp: u64, fn_: u64) -> Self {
        let div = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let f1 = if 2 * tp + fp + fn_ == 0 {
            1.0
        } else {
            2.0 * tp as f64 / (2 * tp + fp + fn_) as f64
        };
        Self {
            tp,
            fp,
            fn_,
            precision: div(tp, tp + fp),
            recall: div(tp, tp + fn_),
            f1,
        }
    }
}

/// P/R/F1 of predicting positive where score > threshold.
pub fn prf_at(scores: &[f64], y: &[bool], threshold: f64) -> Prf {
    let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
    for (s, &l) in scores.iter().zip(y) {
        match (*s > threshold, l) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fn_ += 1,
            _ => {}
        }
    }
    Prf::from_table(tp, fp, fn_)
}

fn sorted_desc(scores: &[f64], y: &[bool]) -> Vec<(f64, bool)> {
    let mut v: Vec<(f64, bool)> = scores.iter().copied().zip(y.iter().copied()).collect();
    v.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    v
}

/// The threshold with the best F1 on (scores, y), and that F1's table. Cuts are only placed
/// between distinct scores, at their midpoint, so `>` and `≥` agree on these data; ties in F1
/// go to the higher threshold (fewer predicted positives).
pub fn best_f1_threshold(scores: &[f64], y: &[bool]) -> (f64, Prf) {
    let v = sorted_desc(scores, y);
    let p = v.iter().filter(|x| x.1).count() as u64;
    let top = v.first().map_or(0.0, |x| x.0);
    let mut best_thr = if top.is_finite() { top + 1.0 } else { f64::MAX };
    let mut best = Prf::from_table(0, 0, p);
    let (mut tp, mut fp) = (0u64, 0u64);
    for k in 0..v.len() {
        if v[k].1 {
            tp += 1;
        } else {
            fp += 1;
        }
        let boundary = k + 1 == v.len() || v[k + 1].0 < v[k].0;
        if !boundary {
            continue;
        }
        let prf = Prf::from_table(tp, fp, p - tp);
        if prf.f1 > best.f1 {
            best = prf;
            best_thr = if k + 1 == v.len() {
                v[k].0 - 1.0
            } else {
                midpoint(v[k].0, v[k + 1].0)
            };
        }
    }
    (best_thr, best)
}

fn midpoint(a: f64, b: f64) -> f64 {
    if a.is_finite() && b.is_finite() {
        let m = a / 2.0 + b / 2.0;
        if m < a && m > b { m } else { b }
    } else if a.is_finite() {
        a - 1.0
    } else {
        b
    }
}

/// One point of a precision–recall curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrPoint {
    /// Threshold: positive where score ≥ this.
    pub threshold: f64,
    /// Precision.
    pub precision: f64,
    /// Recall.
    pub recall: f64,
}

/// The precision–recall curve (one point per distinct score, descending) and the average
/// precision Σ (R_k − R_{k−1}) P_k (the step-wise area, as scikit-learn computes it).
pub fn pr_curve(scores: &[f64], y: &[bool]) -> (Vec<PrPoint>, f64) {
    let v = sorted_desc(scores, y);
    let p = v.iter().filter(|x| x.1).count() as f64;
    let mut out = Vec::new();
    let (mut tp, mut fp) = (0f64, 0f64);
    let mut ap = 0.0;
    let mut last_r = 0.0;
    for k in 0..v.len() {
        if v[k].1 {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        if k + 1 < v.len() && v[k + 1].0 == v[k].0 {
            continue;
        }
        let precision = tp / (tp + fp);
        let recall = if p > 0.0 { tp / p } else { 0.0 };
        ap += (recall - last_r) * precision;
        last_r = recall;
        out.push(PrPoint {
            threshold: v[k].0,
            precision,
            recall,
        });
    }
    (out, ap)
}

/// Platt scaling: (a, b) such that P(y = 1 | s) = 1 / (1 + exp(−(a·s + b))), fitted by Newton's
/// method on the regularised targets of Platt (1999) — (n₊ + 1) / (n₊ + 2) for positives,
/// 1 / (n₋ + 2) for negatives — which keeps the fit finite on separable data. Non-finite scores
/// are ignored.
pub fn platt(scores: &[f64], y: &[bool]) -> [f64; 2] {
    let pairs: Vec<(f64, bool)> = scores
        .iter()
        .copied()
        .zip(y.iter().copied())
        .filter(|p| p.0.is_finite() && p.0 > -1e29)
        .collect();
    let np = pairs.iter().filter(|p| p.1).count() as f64;
    let nn = pairs.len() as f64 - np;
    if pairs.is_empty() {
        return [1.0, 0.0];
    }
    let (tp, tn) = ((np + 1.0) / (np + 2.0), 1.0 / (nn + 2.0));
    let mut ab = [0.0, ((np + 1.0) / (nn + 1.0)).ln()];
    let nll = |ab: [f64; 2]| -> f64 {
        pairs
            .iter()
            .map(|&(s, l)| {
                let t = if l { tp } else { tn };
                let z = ab[0] * s + ab[1];
                // log(1 + e^z) − t·z, computed stably.
                let softplus = if z > 0.0 {
                    z + (-z).exp().ln_1p()
                } else {
                    z.exp().ln_1p()
                };
                softplus - t * z
            })
            .sum()
    };
    let mut f = nll(ab);
    for _ in 0..100 {
        let (mut g0, mut g1, mut h00, mut h01, mut h11) = (0.0, 0.0, 1e-12, 0.0, 1e-12);
        for &(s, l) in &pairs {
            let t = if l { tp } else { tn };
            let p = 1.0 / (1.0 + (-(ab[0] * s + ab[1])).exp());
            let d = p - t;
            let w = (p * (1.0 - p)).max(1e-12);
            g0 += d * s;
            g1 += d;
            h00 += w * s * s;
            h01 += w * s;
            h11 += w;
        }
        let det = h00 * h11 - h01 * h01;
        if det.abs() < 1e-300 {
            break;
        }
        let step = [(h11 * g0 - h01 * g1) / det, (h00 * g1 - h01 * g0) / det];
        // Backtracking line search.
        let mut k = 1.0;
        let mut improved = false;
        while k > 1e-8 {
            let cand = [ab[0] - k * step[0], ab[1] - k * step[1]];
            let fc = nll(cand);
            if fc < f - 1e-12 * f.abs() {
                ab = cand;
                f = fc;
                improved = true;
                break;
            }
            k /= 2.0;
        }
        if !improved || (step[0].abs() + step[1].abs()) < 1e-10 {
            break;
        }
    }
    ab
}

/// Thin a PR curve to at most `max` points (keeping the first and last), for reports.
pub fn thin(curve: &[PrPoint], max: usize) -> Vec<PrPoint> {
    if curve.len() <= max || max < 2 {
        return curve.to_vec();
    }
    let step = (curve.len() - 1) as f64 / (max - 1) as f64;
    (0..max)
        .map(|k| curve[((k as f64 * step).round() as usize).min(curve.len() - 1)])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn platt_recovers_a_logistic() {
        let mut rng = crate::core::rng::Rng::new(4);
        let (a, b) = (2.0, -3.0);
        let s: Vec<f64> = (0..20000).map(|_| rng.range(-2.0, 5.0)).collect();
        let y: Vec<bool> = s
            .iter()
            .map(|v| rng.chance(1.0 / (1.0 + (-(a * v + b)).exp())))
            .collect();
        let ab = platt(&s, &y);
        assert!(
            (ab[0] - a).abs() < 0.15 && (ab[1] - b).abs() < 0.3,
            "{ab:?}"
        );
        // Separable data stays finite.
        let ab = platt(&[0.0, 1.0, 2.0, 3.0], &[false, false, true, true]);
        assert!(ab.iter().all(|v| v.is_finite()) && ab[0] > 0.0);
    }

    #[test]
    fn best_threshold_and_ap() {
        let s = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4];
        let y = [true, false, true, false, false, false];
        let (thr, prf) = best_f1_threshold(&s, &y);
        // Top 3: tp 2, fp 1 → F1 = 4/5.
        assert!((prf.f1 - 0.8).abs() < 1e-12, "{prf:?}");
        assert!(thr < 0.7 && thr > 0.6);
        assert_eq!(prf_at(&s, &y, thr), prf);
        let (curve, ap) = pr_curve(&s, &y);
        assert_eq!(curve.len(), 6);
        // AP = 0.5·1 + 0.5·(2/3).
        assert!((ap - (0.5 + 1.0 / 3.0)).abs() < 1e-12);
        // Ties: both tied scores change together.
        let (thr, prf) = best_f1_threshold(&[1.0, 1.0, 0.0], &[true, false, false]);
        assert!(thr > 0.0 && thr < 1.0);
        assert_eq!((prf.tp, prf.fp), (1, 1));
        assert_eq!(thin(&curve, 3).len(), 3);
    }
}
