//! Quadratic programs solved with clarabel: the cutting-plane dual of the 1-slack structural
//! SVM (every S-SVM iteration), and the direct primal QPs the tests use as oracles (the
//! structural SVM with all 2^n labellings, the soft-margin SVM with per-example costs).
//!
//! The S-SVM's working-set dual is solved by [`WorkingSetDual`], a warm-started SMO solver
//! (pairwise steps with second-order pair selection, as LIBSVM's): the previous iteration's α
//! is the start, a new plane enters with α = 0, and α of an inactive plane is exactly 0, so
//! idle planes can be recognised and dropped. clarabel (interior point, no warm start, α of an
//! inactive plane small but never 0) remains the oracle the tests compare it with.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// A QP that clarabel could not solve.
#[derive(Debug, Clone, thiserror::Error)]
#[error("the QP solver stopped with status {status} after {iterations} iterations ({what})")]
pub struct QpError {
    /// clarabel's status.
    pub status: String,
    /// Its iterations.
    pub iterations: u32,
    /// Which QP.
    pub what: &'static str,
}

/// A solved QP: primal x and objective.
#[derive(Debug, Clone)]
pub struct QpSolution {
    /// The primal solution.
    pub x: Vec<f64>,
    /// The objective value.
    pub objective: f64,
    /// clarabel iterations.
    pub iterations: u32,
}

/// min ½ xᵀPx + qᵀx  s.t.  A x ≤ b (all rows inequalities), dense inputs.
fn solve_dense(
    p: &[Vec<f64>],
    q: &[f64],
    a: &[Vec<f64>],
    b: &[f64],
    tight: bool,
    what: &'static str,
) -> Result<QpSolution, QpError> {
    let pm = CscMatrix::from(p);
    let am = CscMatrix::from(a);
    let cones = [SupportedConeT::NonnegativeConeT(b.len())];
    let tol = if tight { 1e-10 } else { 1e-8 };
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(400)
        .tol_gap_abs(tol)
        .tol_gap_rel(tol)
        .tol_feas(tol)
        .max_threads(1)
        .build()
        .map_err(|_| QpError {
            status: "invalid settings".into(),
            iterations: 0,
            what,
        })?;
    let mut solver = DefaultSolver::new(&pm, q, &am, b, &cones, settings).map_err(|e| QpError {
        status: format!("setup failed: {e}"),
        iterations: 0,
        what,
    })?;
    solver.solve();
    let s = &solver.solution;
    match s.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(QpSolution {
            x: s.x.clone(),
            objective: s.obj_val,
            iterations: s.iterations,
        }),
        other => Err(QpError {
            status: format!("{other:?}"),
            iterations: s.iterations,
            what,
        }),
    }
}

/// The dual of the 1-slack QP over the working set: max Σ α_k Δ_k − ½ αᵀHα over α ≥ 0,
/// Σ α ≤ C, where H is the Gram matrix of the planes. Returns α and the dual objective (which
/// equals the primal ½‖w‖² + C·ξ at the optimum, w = Σ α_k g_k).
///
/// # Errors
/// When clarabel fails.
pub fn cutting_plane_dual(gram: &[Vec<f64>], delta: &[f64], c: f64) -> Result<QpSolution, QpError> {
    let m = delta.len();
    let q: Vec<f64> = delta.iter().map(|d| -d).collect();
    let mut a = Vec::with_capacity(m + 1);
    for k in 0..m {
        let mut row = vec![0.0; m];
        row[k] = -1.0;
        a.push(row);
    }
    a.push(vec![1.0; m]);
    let mut b = vec![0.0; m];
    b.push(c);
    let mut sol = solve_dense(gram, &q, &a, &b, false, "cutting-plane dual")?;
    for v in &mut sol.x {
        *v = v.max(0.0);
    }
    sol.objective = -sol.objective;
    Ok(sol)
}

/// The dual of the 1-slack QP over a growing working set, solved by warm-started SMO.
///
/// max D(α) = Σ_k α_k Δ_k − ½ αᵀHα  over α ≥ 0, Σ α ≤ C, with H_kl = g_k·g_l. The inequality
/// is made an equality by the plane "no violation" (g = 0, Δ = 0), index 0, whose α is C − Σ α
/// (the weight on ξ = 0). Every feasible α gives a lower bound D(α) on the optimum of the full
/// problem (weak duality), so an inexact solve never makes a stopping test wrong.
#[derive(Debug, Clone)]
pub struct WorkingSetDual {
    c: f64,
    /// H, including row and column 0 (zeros).
    h: Vec<Vec<f64>>,
    delta: Vec<f64>,
    alpha: Vec<f64>,
    /// (Hα)_k.
    h_alpha: Vec<f64>,
}

impl WorkingSetDual {
    /// An empty working set: all weight on "no violation", w = 0, D = 0.
    pub fn new(c: f64) -> Self {
        Self {
            c,
            h: vec![vec![0.0]],
            delta: vec![0.0],
            alpha: vec![c],
            h_alpha: vec![0.0],
        }
    }
    /// Planes in the working set (not counting "no violation").
    pub fn planes(&self) -> usize {
        self.delta.len() - 1
    }
    /// Add a plane with loss `delta` and inner products `row[k] = g·g_k` with the planes in
    /// order, then `g·g` last. It enters with α = 0.
    pub fn push(&mut self, delta: f64, row: &[f64]) {
        let m = self.planes();
        debug_assert_eq!(row.len(), m + 1);
        let mut own = Vec::with_capacity(m + 2);
        own.push(0.0);
        own.extend_from_slice(row);
        for (k, r) in self.h.iter_mut().enumerate() {
            r.push(own[k]);
        }
        // (Hα) for the new index: Σ_k H_new,k α_k.
        let ha: f64 = own.iter().zip(&self.alpha).map(|(h, a)| h * a).sum();
        self.h.push(own);
        self.delta.push(delta);
        self.alpha.push(0.0);
        self.h_alpha.push(ha);
    }
    /// α of the planes (not of "no violation"), in order.
    pub fn alpha(&self) -> &[f64] {
        &self.alpha[1..]
    }
    /// The dual objective at the current α.
    pub fn objective(&self) -> f64 {
        self.alpha
            .iter()
            .zip(&self.delta)
            .zip(&self.h_alpha)
            .map(|((a, d), ha)| a * (d - 0.5 * ha))
            .sum()
    }
    /// Remove the planes whose `keep` is false (their α must be 0).
    pub fn retain(&mut self, keep: &[bool]) {
        debug_assert_eq!(keep.len(), self.planes());
        let k: Vec<bool> = std::iter::once(true).chain(keep.iter().copied()).collect();
        let pick = |v: &mut Vec<f64>| {
            let mut i = 0;
            v.retain(|_| {
                i += 1;
                k[i - 1]
            });
        };
        self.h = std::mem::take(&mut self.h)
            .into_iter()
            .zip(&k)
            .filter(|(_, keep)| **keep)
            .map(|(mut r, _)| {
                pick(&mut r);
                r
            })
            .collect();
        pick(&mut self.delta);
        pick(&mut self.alpha);
        pick(&mut self.h_alpha);
    }
    /// Improve α until no pair violates the optimality conditions by more than `tol` (in loss
    /// units: max gradient over all minus min gradient over α > 0) or `max_steps` pair steps.
    /// Returns the steps taken and whether `tol` was reached.
    pub fn solve(&mut self, tol: f64, max_steps: usize) -> (usize, bool) {
        let m = self.delta.len();
        for step in 0..max_steps {
            let grad = |k: usize| self.delta[k] - self.h_alpha[k];
            // i: the steepest ascent direction (any index may grow).
            let mut i = 0;
            let mut gi = f64::NEG_INFINITY;
            for k in 0..m {
                let g = grad(k);
                if g > gi {
                    gi = g;
                    i = k;
                }
            }
            // j: among α_j > 0 with a lower gradient, the best second-order gain.
            let mut j = usize::MAX;
            let mut gmin = f64::INFINITY;
            let mut best_gain = 0.0;
            for k in 0..m {
                if self.alpha[k] <= 0.0 {
                    continue;
                }
                let g = grad(k);
                gmin = gmin.min(g);
                let b = gi - g;
                if b <= 0.0 {
                    continue;
                }
                let eta = (self.h[i][i] + self.h[k][k] - 2.0 * self.h[i][k]).max(1e-12);
                let gain = b * b / eta;
                if gain > best_gain {
                    best_gain = gain;
                    j = k;
                }
            }
            if gi - gmin <= tol || j == usize::MAX {
                return (step, true);
            }
            let eta = self.h[i][i] + self.h[j][j] - 2.0 * self.h[i][j];
            let b = gi - grad(j);
            let mut d = if eta > 1e-12 { b / eta } else { f64::INFINITY };
            let bound = d >= self.alpha[j];
            if bound {
                d = self.alpha[j];
            }
            self.alpha[i] += d;
            if bound {
                self.alpha[j] = 0.0;
            } else {
                self.alpha[j] -= d;
            }
            for k in 0..m {
                self.h_alpha[k] += d * (self.h[k][i] - self.h[k][j]);
            }
            // Refresh Hα exactly now and then, against drift.
            if step % 1000 == 999 {
                self.refresh();
            }
        }
        (max_steps, false)
    }
    fn refresh(&mut self) {
        for (k, ha) in self.h_alpha.iter_mut().enumerate() {
            *ha = self.h[k].iter().zip(&self.alpha).map(|(h, a)| h * a).sum();
        }
    }
    /// The box C.
    pub fn c(&self) -> f64 {
        self.c
    }
    /// Change the box to `c`, scaling α (and Hα) so the start stays feasible.
    pub fn set_c(&mut self, c: f64) {
        let r = c / self.c;
        for a in &mut self.alpha {
            *a *= r;
        }
        for h in &mut self.h_alpha {
            *h *= r;
        }
        self.c = c;
    }
}

/// The structural SVM primal with explicit constraints: min ½‖w‖² + C·ξ s.t.
/// w·g_k ≥ Δ_k − ξ for every (g_k, Δ_k), ξ ≥ 0. Returns x = (w, ξ).
///
/// # Errors
/// When clarabel fails.
pub fn structural_primal(planes: &[(Vec<f64>, f64)], c: f64) -> Result<QpSolution, QpError> {
    let tagged: Vec<(usize, Vec<f64>, f64)> =
        planes.iter().map(|(g, d)| (0, g.clone(), *d)).collect();
    n_slack_primal(&tagged, 1, c)
}

/// The n-slack structural SVM primal (one slack per example, e.g. per scene as in eq. 6 of
/// the S-SVM paper): min ½‖w‖² + C·Σ_s ξ_s s.t. w·g_k ≥ Δ_k − ξ_{s_k} for every
/// (s_k, g_k, Δ_k), ξ ≥ 0, with `slacks` slacks. Returns x = (w, ξ_0, …).
///
/// # Errors
/// When clarabel fails.
pub fn n_slack_primal(
    planes: &[(usize, Vec<f64>, f64)],
    slacks: usize,
    c: f64,
) -> Result<QpSolution, QpError> {
    let dim = planes.first().map_or(0, |p| p.1.len());
    let nv = dim + slacks;
    let mut p = vec![vec![0.0; nv]; nv];
    for (j, row) in p.iter_mut().enumerate().take(dim) {
        row[j] = 1.0;
    }
    let mut q = vec![0.0; nv];
    for v in &mut q[dim..] {
        *v = c;
    }
    let mut a = Vec::with_capacity(planes.len() + slacks);
    let mut b = Vec::with_capacity(planes.len() + slacks);
    for (k, g, d) in planes {
        let mut row: Vec<f64> = g.iter().map(|v| -v).collect();
        row.resize(nv, 0.0);
        row[dim + k] = -1.0;
        a.push(row);
        b.push(-d);
    }
    for k in 0..slacks {
        let mut row = vec![0.0; nv];
        row[dim + k] = -1.0;
        a.push(row);
        b.push(0.0);
    }
    solve_dense(&p, &q, &a, &b, true, "structural primal")
}

/// The soft-margin SVM primal with per-example costs: min ½‖w‖² + Σ C_i ξ_i s.t.
/// y_i w·z_i ≥ 1 − ξ_i, ξ ≥ 0. Returns x = (w, ξ).
///
/// # Errors
/// When clarabel fails.
pub fn svm_primal(z: &[Vec<f64>], y: &[bool], cost: &[f64]) -> Result<QpSolution, QpError> {
    let n = z.len();
    let dim = z.first().map_or(0, Vec::len);
    let nv = dim + n;
    let mut p = vec![vec![0.0; nv]; nv];
    for (j, row) in p.iter_mut().enumerate().take(dim) {
        row[j] = 1.0;
    }
    let mut q = vec![0.0; nv];
    q[dim..].copy_from_slice(cost);
    let mut a = Vec::with_capacity(2 * n);
    let mut b = Vec::with_capacity(2 * n);
    for i in 0..n {
        let s = if y[i] { 1.0 } else { -1.0 };
        let mut row = vec![0.0; nv];
        for j in 0..dim {
            row[j] = -s * z[i][j];
        }
        row[dim + i] = -1.0;
        a.push(row);
        b.push(-1.0);
        let mut row = vec![0.0; nv];
        row[dim + i] = -1.0;
        a.push(row);
        b.push(0.0);
    }
    solve_dense(&p, &q, &a, &b, true, "SVM primal")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dual_of_one_plane() {
        // One plane g = (2, 0), Δ = 1, C = 10: w = αg, max α − ½·4α² → α = 1/4, w = (0.5, 0).
        let s = cutting_plane_dual(&[vec![4.0]], &[1.0], 10.0).unwrap();
        assert!((s.x[0] - 0.25).abs() < 1e-7, "{:?}", s.x);
        assert!((s.objective - 0.125).abs() < 1e-7);
        // With C = 0.1 the box binds: α = 0.1.
        let s = cutting_plane_dual(&[vec![4.0]], &[1.0], 0.1).unwrap();
        assert!((s.x[0] - 0.1).abs() < 1e-7);
        let p = structural_primal(&[(vec![2.0, 0.0], 1.0)], 10.0).unwrap();
        assert!(
            (p.x[0] - 0.5).abs() < 1e-7 && p.x[2].abs() < 1e-7,
            "{:?}",
            p.x
        );
        assert!((p.objective - 0.125).abs() < 1e-7);
    }

    #[test]
    fn smo_matches_clarabel_on_random_working_sets() {
        let mut rng = crate::core::rng::Rng::new(5);
        for case in 0..30 {
            let m = 1 + case % 12;
            let dim = 2 + case % 5;
            let g: Vec<Vec<f64>> = (0..m)
                .map(|_| (0..dim).map(|_| rng.normal()).collect())
                .collect();
            let delta: Vec<f64> = (0..m).map(|_| rng.unit()).collect();
            let c = [0.01, 1.0, 100.0][case % 3];
            let gram: Vec<Vec<f64>> = g
                .iter()
                .map(|a| {
                    g.iter()
                        .map(|b| a.iter().zip(b).map(|(x, y)| x * y).sum())
                        .collect()
                })
                .collect();
            let oracle = cutting_plane_dual(&gram, &delta, c).unwrap();
            let mut ws = WorkingSetDual::new(c);
            for k in 0..m {
                ws.push(delta[k], &gram[k][..=k]);
                // Warm-started after every plane, as in training.
                let (_, ok) = ws.solve(1e-12, 100_000);
                assert!(ok, "case {case}");
            }
            let d = ws.objective();
            assert!(
                (d - oracle.objective).abs() <= 1e-7 * (1.0 + oracle.objective.abs()),
                "case {case}: SMO {d} vs clarabel {}",
                oracle.objective
            );
            let sum: f64 = ws.alpha().iter().sum();
            assert!(sum <= c * (1.0 + 1e-12) && ws.alpha().iter().all(|a| *a >= 0.0));
        }
    }

    #[test]
    fn separable_svm() {
        // Points ±1 on a line: w = 1, no slack.
        let z = vec![vec![1.0], vec![-1.0]];
        let s = svm_primal(&z, &[true, false], &[1.0, 1.0]).unwrap();
        assert!((s.x[0] - 1.0).abs() < 1e-6, "{:?}", s.x);
        assert!((s.objective - 0.5).abs() < 1e-6);
    }
}
