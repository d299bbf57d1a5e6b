//! Standardised rows without densifying them, for the solvers that move a vector along rows
//! (the SVMs' dual coordinate descent, the S-SVM's zero plane).
//!
//! A standardised row is z(x) = u + a ⊙ x: a_j = inv_std_j on the d feature columns (the bias
//! coordinate has none), u = z(0) = −mean ⊙ inv_std with the bias value last. A vector of the
//! standardised space is kept as w = w̃ + γ·u ([`AffineVec`]), so that
//!
//! - w·z(x) = w̃·u + γ‖u‖² + Σ_j w̃_j a_j x_j + γ·p(x), with p(x) = u·(a ⊙ x) = Σ_j u_j a_j x_j,
//! - w += s·z(x) is w̃ += s·a ⊙ x, γ += s (and w̃·u += s·p(x)),
//! - ‖z(x)‖² = ‖u‖² + 2 p(x) + ‖a ⊙ x‖²,
//!
//! each a sum over the row's stored values ([`Matrix::with_parts`]): at the paper's 3 030
//! features a pose stores ≈ 150, so a step costs that instead of three dense passes of d.
//! The arithmetic is the dense arithmetic reassociated: results agree with the dense loops to
//! rounding (≈ 1e-15 relative per step; the tests check 1e-9 on whole solves), not bit for
//! bit. w̃·u is carried along and recomputed from w̃ whenever a solver starts a sweep
//! ([`AffineVec::refresh`]), so its rounding does not build up over sweeps.

use super::data::{Matrix, Standardiser};
use super::ssvm::dot;

/// The affine map x ↦ z(x) of one standardisation and bias value.
#[derive(Debug, Clone)]
pub struct Affine {
    /// inv_std (d values).
    a: Vec<f64>,
    /// z(0) (d + 1 values, the bias last).
    u: Vec<f64>,
    /// u_j · a_j (d values).
    b: Vec<f64>,
    /// ‖u‖².
    uu: f64,
}

/// Per row: p = u·(a ⊙ x) and ‖a ⊙ x‖².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowConsts {
    /// u·(a ⊙ x).
    pub p: f64,
    /// ‖a ⊙ x‖².
    pub ax2: f64,
}

/// Call `f(column, value)` for each stored value of a row given as [`Matrix::with_parts`]
/// gives it, each value as the dense row decodes it (f32, sparse ones v / 127).
#[inline]
fn each(head: &[f32], idx: &[u16], val: &[i8], mut f: impl FnMut(usize, f64)) {
    for (j, x) in head.iter().enumerate() {
        f(j, f64::from(*x));
    }
    let dd = head.len();
    for (o, v) in idx.iter().zip(val) {
        f(dd + usize::from(*o), f64::from(f32::from(*v) / 127.0));
    }
}

impl Affine {
    /// The map of `st` with the bias coordinate `bias`.
    pub fn new(st: &Standardiser, bias: f64) -> Self {
        let a = st.inv_std.clone();
        let mut u: Vec<f64> = st
            .mean
            .iter()
            .zip(&st.inv_std)
            .map(|(m, s)| (0.0 - m) * s)
            .collect();
        u.push(bias);
        let b = u.iter().zip(&a).map(|(u, a)| u * a).collect();
        let uu = dot(&u, &u);
        Self { a, u, b, uu }
    }
    /// Dimension of the standardised space (d + 1).
    pub fn dim(&self) -> usize {
        self.u.len()
    }
    /// ‖u‖².
    pub fn uu(&self) -> f64 {
        self.uu
    }
    /// p and ‖a ⊙ x‖² of a row in parts.
    #[inline]
    pub fn consts_parts(&self, head: &[f32], idx: &[u16], val: &[i8]) -> RowConsts {
        let (mut p, mut ax2) = (0.0, 0.0);
        each(head, idx, val, |j, x| {
            p += self.b[j] * x;
            let ax = self.a[j] * x;
            ax2 += ax * ax;
        });
        RowConsts { p, ax2 }
    }
    /// [`Self::consts_parts`] of row `i` of `m`.
    pub fn consts(&self, m: &Matrix, i: usize) -> RowConsts {
        m.with_parts(i, |h, ix, v| self.consts_parts(h, ix, v))
    }
    /// ‖z(x)‖² from a row's constants.
    #[inline]
    pub fn z_norm2(&self, c: RowConsts) -> f64 {
        self.uu + 2.0 * c.p + c.ax2
    }
}

/// A vector w = w̃ + γ·u of the standardised space (d + 1 values, bias last), moved along rows
/// at the cost of their stored values (see the module docs).
#[derive(Debug, Clone)]
pub struct AffineVec {
    wt: Vec<f64>,
    gamma: f64,
    /// w̃·u.
    wu: f64,
}

impl AffineVec {
    /// w = 0.
    pub fn zeros(aff: &Affine) -> Self {
        Self {
            wt: vec![0.0; aff.dim()],
            gamma: 0.0,
            wu: 0.0,
        }
    }
    /// w given densely (d + 1 values).
    pub fn from_dense(aff: &Affine, w: Vec<f64>) -> Self {
        debug_assert_eq!(w.len(), aff.dim());
        let wu = dot(&w, &aff.u);
        Self {
            wt: w,
            gamma: 0.0,
            wu,
        }
    }
    /// w·z(x) of a row in parts whose p is `p`.
    #[inline]
    pub fn dot_parts(&self, aff: &Affine, head: &[f32], idx: &[u16], val: &[i8], p: f64) -> f64 {
        let mut s = 0.0;
        each(head, idx, val, |j, x| s += self.wt[j] * (aff.a[j] * x));
        self.wu + self.gamma * (aff.uu + p) + s
    }
    /// w·z(x_i) for row `i` of `m` (its p worked out on the way).
    pub fn dot_row(&self, aff: &Affine, m: &Matrix, i: usize) -> f64 {
        m.with_parts(i, |h, ix, v| {
            let (mut s, mut p) = (0.0, 0.0);
            each(h, ix, v, |j, x| {
                s += self.wt[j] * (aff.a[j] * x);
                p += aff.b[j] * x;
            });
            self.wu + self.gamma * (aff.uu + p) + s
        })
    }
    /// w += `step`·z(x) for a row in parts whose p is `p`.
    #[inline]
    pub fn add_parts(
        &mut self,
        aff: &Affine,
        head: &[f32],
        idx: &[u16],
        val: &[i8],
        step: f64,
        p: f64,
    ) {
        let wt = &mut self.wt;
        each(head, idx, val, |j, x| wt[j] += step * (aff.a[j] * x));
        self.gamma += step;
        self.wu += step * p;
    }
    /// w += `step`·z(x_i) for row `i` of `m`.
    pub fn add_row(&mut self, aff: &Affine, m: &Matrix, i: usize, step: f64) {
        m.with_parts(i, |h, ix, v| {
            let p = aff.consts_parts(h, ix, v).p;
            self.add_parts(aff, h, ix, v, step, p);
        });
    }
    /// Recompute w̃·u from w̃ (the running value carries each step's rounding).
    pub fn refresh(&mut self, aff: &Affine) {
        self.wu = dot(&self.wt, &aff.u);
    }
    /// The state as values (w̃, then γ and w̃·u), to pass to another rank.
    pub fn to_flat(&self) -> Vec<f64> {
        let mut v = self.wt.clone();
        v.push(self.gamma);
        v.push(self.wu);
        v
    }
    /// The vector [`Self::to_flat`] gave.
    pub fn from_flat(mut v: Vec<f64>) -> Self {
        let wu = v.pop().expect("w̃·u");
        let gamma = v.pop().expect("γ");
        Self { wt: v, gamma, wu }
    }
    /// w, densely (d + 1 values, bias last).
    pub fn to_dense(&self, aff: &Affine) -> Vec<f64> {
        self.wt
            .iter()
            .zip(&aff.u)
            .map(|(w, u)| w + self.gamma * u)
            .collect()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// A sparse matrix with dense leading columns and mostly-zero trailing ones.
    pub(crate) fn sparse_problem(n: usize, dd: usize, sd: usize, seed: u64) -> Matrix {
        let mut rng = Rng::new(seed);
        let mut m = Matrix::with_sparse_tail(dd, sd, None);
        for i in 0..n {
            let head: Vec<f32> = (0..dd).map(|_| rng.normal() as f32).collect();
            let mut tail = vec![];
            for j in 0..sd {
                if i % 11 != 0 && rng.chance(0.1) {
                    let q = rng.int(1, 254) as i32 - 127;
                    if q != 0 {
                        tail.push((j as u16, q as i8));
                    }
                }
            }
            m.push_row(head, tail).unwrap();
        }
        m.finish().unwrap();
        m
    }

    /// Rows `r` of `m` (`dd` dense, `sd` sparse columns) as a matrix of their own: one
    /// rank's share of the scenes in the tests of training over ranks.
    pub(crate) fn share(m: &Matrix, r: std::ops::Range<usize>, dd: usize, sd: usize) -> Matrix {
        let mut out = Matrix::with_sparse_tail(dd, sd, None);
        for i in r {
            m.with_parts(i, |h, ix, v| {
                out.push_row(h.iter().copied(), ix.iter().copied().zip(v.iter().copied()))
                    .unwrap()
            });
        }
        out.finish().unwrap();
        out
    }

    #[test]
    fn kernels_agree_with_the_dense_standardised_rows() {
        let m = sparse_problem(200, 4, 40, 3);
        let rows: Vec<u32> = (0..m.n as u32).collect();
        let st = Standardiser::fit(&m, &rows);
        for bias in [1.0, 0.5] {
            let aff = Affine::new(&st, bias);
            let z = |i: usize| {
                let mut z = vec![0.0; m.d + 1];
                m.with_row(i, |r| st.z_into(r, &mut z));
                z[m.d] = bias;
                z
            };
            let mut rng = Rng::new(9);
            let mut dense: Vec<f64> = (0..=m.d).map(|_| rng.normal()).collect();
            let mut w = AffineVec::from_dense(&aff, dense.clone());
            for i in 0..m.n {
                let zi = z(i);
                let c = aff.consts(&m, i);
                assert!((aff.z_norm2(c) - dot(&zi, &zi)).abs() < 1e-9 * dot(&zi, &zi));
                let want = dot(&dense, &zi);
                assert!((w.dot_row(&aff, &m, i) - want).abs() < 1e-9 * want.abs().max(1.0));
                let step = rng.normal();
                w.add_row(&aff, &m, i, step);
                for (a, b) in dense.iter_mut().zip(&zi) {
                    *a += step * b;
                }
                if i % 50 == 0 {
                    w.refresh(&aff);
                }
            }
            for (a, b) in w.to_dense(&aff).iter().zip(&dense) {
                assert!((a - b).abs() < 1e-9 * b.abs().max(1.0), "{a} vs {b}");
            }
        }
    }
}
