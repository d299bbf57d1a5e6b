//! Gradient-boosted trees (the `forust-ml` crate: XGBoost-style histogram boosting, logistic
//! loss): the nonlinear reference learner of issue 15. Not in the papers; it shows how far the
//! linear methods are from what the same features allow.
//!
//! The model's score is the ensemble's log-odds, so the paper's rule (score > 0) is
//! P(positive) > ½ and the tuned rule thresholds the same score. Trees need no
//! standardisation: they see the raw shard features (no expansion).

use std::sync::{Arc, OnceLock};

use forust_ml::{GradientBooster, Matrix as FMatrix};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::data::Matrix;

/// Rows converted to the crate's column-major f64 layout at a time (bounds the copy's memory
/// when scoring: 16 384 rows × 111 features × 8 B = 14.5 MB).
const SCORE_CHUNK: usize = 16_384;

/// The boosting settings (`gbt` in the train stage's params).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoostingParams {
    /// Trees in the ensemble.
    pub trees: u32,
    /// Each tree's leaf values are scaled by this step.
    pub learning_rate: f64,
    /// The deepest a tree may grow.
    pub max_depth: u32,
    /// L2 penalty on the leaf values.
    pub l2: f64,
    /// Smallest hessian sum a leaf may hold (the logistic loss's hessian is p(1 − p) per row).
    pub min_leaf_weight: f64,
}

impl Default for BoostingParams {
    fn default() -> Self {
        Self {
            trees: 100,
            learning_rate: 0.3,
            max_depth: 6,
            l2: 1.0,
            min_leaf_weight: 1.0,
        }
    }
}

impl BoostingParams {
    /// Check every value.
    ///
    /// # Errors
    /// A [`pipeline::ParamError`] naming the key.
    pub fn validate(&self) -> Result<(), pipeline::ParamError> {
        use pipeline::ParamError;
        ParamError::check_range(
            "gbt.trees",
            self.trees,
            1,
            10_000,
            " (each tree is kept in the model file)",
        )?;
        ParamError::check_range("gbt.max_depth", self.max_depth, 1, 16, "")?;
        ParamError::check_within(
            "gbt.learning_rate",
            self.learning_rate,
            pipeline::Bound::Open(0.0),
            pipeline::Bound::Closed(1.0),
            "",
        )?;
        ParamError::check_non_negative("gbt.l2", self.l2, "")?;
        ParamError::check_non_negative("gbt.min_leaf_weight", self.min_leaf_weight, "")?;
        Ok(())
    }

    /// The candidate's hyper-parameters, as a model records them.
    pub fn hyper(&self) -> std::collections::BTreeMap<String, f64> {
        [
            ("trees", f64::from(self.trees)),
            ("learning_rate", self.learning_rate),
            ("max_depth", f64::from(self.max_depth)),
            ("l2", self.l2),
            ("min_leaf_weight", self.min_leaf_weight),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect()
    }
}

/// A trained ensemble: the crate's own compact JSON model, one string in the model file (a
/// nested, pretty-printed tree would be 2.5× larger); parsed once, on first use, for scoring.
#[derive(Clone, Serialize, Deserialize)]
pub struct Boosted {
    /// The crate's model, as it writes it (`GradientBooster::json_dump`).
    pub model: String,
    #[serde(skip)]
    parsed: OnceLock<Arc<GradientBooster>>,
}

impl std::fmt::Debug for Boosted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Boosted {{ {} bytes of model }}", self.model.len())
    }
}

impl PartialEq for Boosted {
    fn eq(&self, other: &Self) -> bool {
        self.model == other.model
    }
}

/// `rows` of `m` in the crate's column-major f64 layout.
fn column_major(m: &Matrix, rows: &[u32]) -> Vec<f64> {
    let n = rows.len();
    let mut out = vec![0.0; n * m.d];
    for (i, &r) in rows.iter().enumerate() {
        m.with_row(r as usize, |row| {
            for (j, v) in row.iter().enumerate() {
                out[j * n + i] = f64::from(*v);
            }
        });
    }
    out
}

impl Boosted {
    /// Fit on `rows` of `m` with labels `y` (indexed by row).
    ///
    /// # Errors
    /// When the crate fails (its message).
    pub fn fit(
        m: &Matrix,
        y: &[bool],
        rows: &[u32],
        p: &BoostingParams,
        seed: u64,
    ) -> Result<Self, String> {
        let x = column_major(m, rows);
        let labels: Vec<f64> = rows
            .iter()
            .map(|&r| f64::from(u8::from(y[r as usize])))
            .collect();
        let mut b = GradientBooster::default()
            .set_iterations(p.trees as usize)
            .set_learning_rate(p.learning_rate as f32)
            .set_max_depth(p.max_depth as usize)
            .set_l2(p.l2 as f32)
            .set_min_leaf_weight(p.min_leaf_weight as f32)
            .set_seed(seed);
        b.fit_unweighted(&FMatrix::new(&x, rows.len(), m.d), &labels, None)
            .map_err(|e| format!("gradient boosting failed: {e}"))?;
        let model = b
            .json_dump()
            .map_err(|e| format!("gradient boosting model not serialisable: {e}"))?;
        let parsed = OnceLock::new();
        let _ = parsed.set(Arc::new(b));
        Ok(Self { model, parsed })
    }

    fn booster(&self) -> &GradientBooster {
        self.parsed.get_or_init(|| {
            // The model came from `fit` (or a model file written from it): it parses.
            Arc::new(
                GradientBooster::from_json(&self.model).unwrap_or_else(|e| {
                    panic!("a gradient boosting model that does not parse: {e}")
                }),
            )
        })
    }

    /// Check that the stored model parses (model files are read before scoring).
    ///
    /// # Errors
    /// The parser's message.
    pub fn check(&self) -> Result<(), String> {
        if self.parsed.get().is_some() {
            return Ok(());
        }
        let b = GradientBooster::from_json(&self.model)
            .map_err(|e| format!("not a gradient boosting model: {e}"))?;
        let _ = self.parsed.set(Arc::new(b));
        Ok(())
    }

    /// Log-odds of `rows` of `m` (chunks in parallel, each chunk's trees in order: the same
    /// scores whatever the thread count).
    pub fn scores(&self, m: &Matrix, rows: &[u32]) -> Vec<f64> {
        let b = self.booster();
        rows.par_chunks(SCORE_CHUNK)
            .flat_map_iter(|chunk| {
                let x = column_major(m, chunk);
                b.predict(&FMatrix::new(&x, chunk.len(), m.d), false)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;
    use crate::learn::metrics::{best_f1_threshold, prf_at};

    /// x uniform in [0, 1], positive in a band 0.45 < x < 0.55 (not monotone in x), plus a
    /// noise column.
    fn band(n: usize, seed: u64) -> (Matrix, Vec<bool>) {
        let mut rng = Rng::new(seed);
        let mut rows = Vec::new();
        let mut y = Vec::new();
        for _ in 0..n {
            let x = rng.range(0.0, 1.0);
            rows.push(vec![x as f32, rng.normal() as f32]);
            y.push(x > 0.45 && x < 0.55);
        }
        (Matrix::from_rows(&rows), y)
    }

    #[test]
    fn learns_a_band_no_monotone_score_can() {
        let (m, y) = band(4000, 3);
        let (mt, yt) = band(4000, 4);
        let rows: Vec<u32> = (0..m.n as u32).collect();
        let test: Vec<u32> = (0..mt.n as u32).collect();
        let p = BoostingParams {
            trees: 30,
            ..BoostingParams::default()
        };
        let b = Boosted::fit(&m, &y, &rows, &p, 1).unwrap();
        let s = b.scores(&mt, &test);
        // Log-odds > 0 is P > ½: the band, nearly exactly.
        let at_zero = prf_at(&s, &yt, 0.0);
        assert!(at_zero.f1 > 0.9, "{at_zero:?}");
        // Any score monotone in x (every linear one) is at best a one-sided cut.
        let x: Vec<f64> = (0..mt.n)
            .map(|i| mt.with_row(i, |r| f64::from(r[0])))
            .collect();
        let neg: Vec<f64> = x.iter().map(|v| -v).collect();
        let monotone = best_f1_threshold(&x, &yt)
            .1
            .f1
            .max(best_f1_threshold(&neg, &yt).1.f1);
        assert!(monotone < 0.35, "{monotone}");
    }

    #[test]
    fn thread_count_independent_and_round_trips_through_its_file() {
        let (m, y) = band(3 * SCORE_CHUNK / 2, 5);
        let rows: Vec<u32> = (0..m.n as u32).collect();
        let p = BoostingParams {
            trees: 10,
            ..BoostingParams::default()
        };
        let fit = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let b = Boosted::fit(&m, &y, &rows, &p, 1).unwrap();
                    let s = b.scores(&m, &rows);
                    (b, s)
                })
        };
        let (one, s1) = fit(1);
        let (two, s2) = fit(2);
        assert_eq!(one, two);
        assert_eq!(s1, s2);
        // Written and read back (the model file), it parses and scores the same.
        let text = serde_json::to_string(&one).unwrap();
        let back: Boosted = serde_json::from_str(&text).unwrap();
        back.check().unwrap();
        assert_eq!(back.scores(&m, &rows), s1);
        let bad: Boosted = serde_json::from_str(r#"{"model": "{\"trees\": 3}"}"#).unwrap();
        assert!(bad.check().is_err());
    }
}
