//! Quadratic programs solved with clarabel: the cutting-plane dual of the 1-slack structural
//! SVM (every S-SVM iteration), and the direct primal QPs the tests use as oracles (the
//! structural SVM with all 2^n labellings, the soft-margin SVM with per-example costs).
//!
//! clarabel is an interior-point solver, so it cannot be warm-started from the previous
//! iteration's α; what carries over between iterations is the Gram matrix of the planes (one new
//! row per iteration), and planes inactive for a while are dropped, which keeps each solve small.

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

/// The structural SVM primal with explicit constraints: min ½‖w‖² + C·ξ s.t.
/// w·g_k ≥ Δ_k − ξ for every (g_k, Δ_k), ξ ≥ 0. Returns x = (w, ξ).
///
/// # Errors
/// When clarabel fails.
pub fn structural_primal(planes: &[(Vec<f64>, f64)], c: f64) -> Result<QpSolution, QpError> {
    let dim = planes.first().map_or(0, |p| p.0.len());
    let nv = dim + 1;
    let mut p = vec![vec![0.0; nv]; nv];
    for (j, row) in p.iter_mut().enumerate().take(dim) {
        row[j] = 1.0;
    }
    let mut q = vec![0.0; nv];
    q[dim] = c;
    let mut a = Vec::with_capacity(planes.len() + 1);
    let mut b = Vec::with_capacity(planes.len() + 1);
    for (g, d) in planes {
        let mut row: Vec<f64> = g.iter().map(|v| -v).collect();
        row.push(-1.0);
        a.push(row);
        b.push(-d);
    }
    let mut row = vec![0.0; nv];
    row[dim] = -1.0;
    a.push(row);
    b.push(0.0);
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
    fn separable_svm() {
        // Points ±1 on a line: w = 1, no slack.
        let z = vec![vec![1.0], vec![-1.0]];
        let s = svm_primal(&z, &[true, false], &[1.0, 1.0]).unwrap();
        assert!((s.x[0] - 1.0).abs() < 1e-6, "{:?}", s.x);
        assert!((s.objective - 0.5).abs() < 1e-6);
    }
}
