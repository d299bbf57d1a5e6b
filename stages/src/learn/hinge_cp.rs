//! The linear SVM of [`super::dcd`] — min P(w) = ½‖w‖² + Σ_i C_i max(0, 1 − y_i w·z_i), the
//! same z (standardised features and a bias feature 1), the same per-class or per-example
//! costs — solved in the primal by cutting planes with a line search (OCAS, Franc &
//! Sonnenburg, JMLR 2009), the S-SVM's solver ([`super::ssvm`]) with the hinge loss as its
//! risk, stopped by a certified relative duality gap.
//!
//! With S = Σ_i C_i and the risk R(w) = (1/S)·Σ_i C_i max(0, 1 − y_i w·z_i), P = ½‖w‖² + S·R.
//! At a point with margin violators V the plane R(w′) ≥ Δ − w′·g, Δ = (1/S)Σ_V C_i,
//! g = (1/S)Σ_V C_i y_i z_i, is exact there. The working-set model's dual value D is a lower
//! bound of min P, so the run stops when P(w_b) − D ≤ `tolerance`·P(w_b): w_b's objective is
//! then within that fraction of the optimum — a guarantee the dual coordinate descent's
//! projected-gradient test does not give (measured in docs/learning.md: at liblinear's ε = 0.1 and
//! the class costs of the different-cost SVM its fits were 0.1–79 % from the optimum).
//!
//! Each iteration scores the training rows once (at the working-set solution) and sums the
//! violators' rows once (the plane). Every sum over rows is a fold, in scene order, of
//! per-scene partial sums, each over fixed chunks from its scene's first row, so the bits
//! depend neither on the thread count nor on how the scenes are dealt over ranks
//! ([`super::ranks`]): over ranks each holds whole scenes, scores and sums its own rows, and
//! the partial sums are gathered; the working-set QP and the line search's steps are
//! replicated, the same numbers on every rank.

use std::time::Instant;

use rayon::prelude::*;

use super::data::{CHUNK, Matrix, RawLinear, Standardiser};
use super::dcd::DcdSettings;
use super::qp::WorkingSetDual;
use super::ranks::Net;
use super::ssvm::{MU, combine, dot, lerp};

/// A cutting-plane fit.
#[derive(Debug, Clone)]
pub struct CpFit {
    /// Weights in the standardised space, bias last.
    pub w: Vec<f64>,
    /// The positive examples' part of w: w is a mix of the planes, each a sum over its
    /// violators, and this is the same mix of the sums over their positives (what Z-SVM
    /// shifts, as it shifts Σ_{y_i = +1} α_i z_i of the dual solution).
    pub positive_part: Vec<f64>,
    /// Iterations (one scoring pass and one plane each).
    pub iterations: u32,
    /// Whether the relative gap reached the tolerance before the cap.
    pub converged: bool,
    /// P(w) and the bound D at the end.
    pub primal: f64,
    /// The lower bound of min P at the end.
    pub dual: f64,
    /// Seconds this fit took (on a path, its own multiplier's iterations).
    pub seconds: f64,
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpSettings {
    /// The relative duality gap: stop when P(w) − D ≤ this × P(w).
    pub gap: f64,
    /// The iteration cap.
    pub max_iterations: u32,
    /// A plane whose α has been 0 for this many iterations leaves the working set.
    pub drop_after: u32,
}

/// One plane: Δ, g and g's positive part.
struct Plane {
    delta: f64,
    g: Vec<f64>,
    g_pos: Vec<f64>,
    /// How many rows violated the margin where it was taken.
    violators: usize,
}

/// Train on `rows` (one process, one scene) with the costs of `s` (its ε, sweep cap, seed and
/// shrinking are the dual solver's and unused), as `cp` says when to stop.
pub fn train(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &DcdSettings,
    cp: CpSettings,
) -> CpFit {
    train_path(m, y, rows, st, s, &[1.0], cp).remove(0)
}

/// Train at every cost multiplier of `scales` — example k's cost `scales[i] · s.cost(k)` — each
/// to the certified gap of `cp`, returned in the order given.
///
/// The multipliers are solved in increasing order, each warm-started from the previous one:
/// with every cost scaled alike the normalised risk R = Σ C_k·hinge_k / Σ C_k is the same
/// function, so every plane found so far is still a lower bound of it. The working set
/// carries over (its α rescaled to the new box, a feasible start, so its bound is valid from
/// the first step) and the previous solution is the starting point.
///
/// One process, `rows` one scene: [`train_path_on`] says how scenes and ranks enter.
pub fn train_path(
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    st: &Standardiser,
    s: &DcdSettings,
    scales: &[f64],
    cp: CpSettings,
) -> Vec<CpFit> {
    let all = 0..rows.len();
    let scenes = std::slice::from_ref(&all);
    train_path_on(Net::solo(m.n), m, y, rows, scenes, st, s, scales, cp)
}

/// [`train_path`] over ranks: `rows` are this rank's (ascending), `scenes` their scenes'
/// position ranges in `rows` (in order, whole: a scene is on one rank), `st` fitted on every
/// rank's rows. Every rank gets the same fits, and they are the bits one process holding all
/// the scenes gets ([`Net::solo`]). Per-example costs (`s.example_costs`) are by position in
/// `rows`, this rank's.
#[allow(clippy::too_many_arguments)]
pub fn train_path_on(
    net: Net<'_>,
    m: &Matrix,
    y: &[bool],
    rows: &[u32],
    scenes: &[std::ops::Range<usize>],
    st: &Standardiser,
    s: &DcdSettings,
    scales: &[f64],
    cp: CpSettings,
) -> Vec<CpFit> {
    debug_assert_eq!(
        scenes.iter().map(ExactSizeIterator::len).sum::<usize>(),
        rows.len()
    );
    let mut path = CpPath::new(net, m, y, rows, scenes, st, s, scales, cp);
    while let Some(raw) = path.advance() {
        let t = Instant::now();
        let s_t = raw.scores(m, rows);
        path.resume(s_t, t.elapsed().as_secs_f64());
    }
    path.finish()
}

/// One training of [`train_paths_lockstep`]: its rows (ascending), their standardisation and
/// its costs (the multipliers scale them).
pub struct CpProblem<'a> {
    /// Training rows, ascending.
    pub rows: &'a [u32],
    /// Their scenes' position ranges in `rows`, in order (see [`train_path_on`]).
    pub scenes: Vec<std::ops::Range<usize>>,
    /// The standardisation fitted on `rows`.
    pub st: &'a Standardiser,
    /// The base costs (class costs or per-example costs) the multipliers scale.
    pub s: DcdSettings,
}

/// [`train_path`] for several trainings over one matrix at once (the folds and rotations of
/// one affordance), in lockstep: each round, every path not yet finished runs to the point
/// where its working-set solution must be scored on its rows, and one pass over the union of
/// their rows ([`RawLinear::scores_many`]) scores them all, each row read once; the paths'
/// own steps between passes (the working-set QP, the line search, the violators' sums) run
/// side by side. Every path makes the same steps on the same numbers as alone (each score is
/// one row's dot product either way; the violators' sums are each path's own pass), so the
/// fits are the same bits; each fit's `seconds` counts its own steps and the shared pass's
/// time times its share of the rows scored.
pub fn train_paths_lockstep(
    m: &Matrix,
    y: &[bool],
    problems: &[CpProblem<'_>],
    scales: &[f64],
    cp: CpSettings,
) -> Vec<Vec<CpFit>> {
    train_paths_lockstep_on(Net::solo(m.n), m, y, problems, scales, cp)
}

/// [`train_paths_lockstep`] over ranks (as [`train_path_on`]: each problem's rows and scenes
/// this rank's). Over several ranks the paths step in turn rather than side by side: each
/// step's sums are collectives, which must come in the same order on every rank.
pub fn train_paths_lockstep_on(
    net: Net<'_>,
    m: &Matrix,
    y: &[bool],
    problems: &[CpProblem<'_>],
    scales: &[f64],
    cp: CpSettings,
) -> Vec<Vec<CpFit>> {
    let mut paths: Vec<CpPath<'_>> = problems
        .iter()
        .map(|p| CpPath::new(net, m, y, p.rows, &p.scenes, p.st, &p.s, scales, cp))
        .collect();
    let alone = net.size() == 1;
    loop {
        // The paths' own steps (working-set QP, line search, plane) side by side: each is
        // one path's arithmetic, so running them at once changes no bit.
        let advanced: Vec<Option<RawLinear>> = if alone {
            paths.par_iter_mut().map(CpPath::advance).collect()
        } else {
            paths.iter_mut().map(CpPath::advance).collect()
        };
        let asks: Vec<(usize, RawLinear)> = advanced
            .into_iter()
            .enumerate()
            .filter_map(|(k, raw)| raw.map(|raw| (k, raw)))
            .collect();
        if asks.is_empty() {
            break;
        }
        let mut given: Vec<Option<(Vec<f64>, f64)>> = paths.iter().map(|_| None).collect();
        for ((k, _), scored) in asks
            .iter()
            .zip(RawLinear::score_round(m, &asks, |k| problems[k].rows))
        {
            given[*k] = Some(scored);
        }
        let resume = |(p, g): (&mut CpPath<'_>, Option<(Vec<f64>, f64)>)| {
            if let Some((s_t, share)) = g {
                p.resume(s_t, share);
            }
        };
        if alone {
            paths.par_iter_mut().zip(given).for_each(resume);
        } else {
            paths.iter_mut().zip(given).for_each(resume);
        }
    }
    paths.into_iter().map(CpPath::finish).collect()
}

/// The solver of one warm-started multiplier path, a step at a time: [`Self::advance`] runs to
/// where the next working-set solution must be scored on the training rows (or to the end of
/// the path), [`Self::resume`] takes those scores and carries on.
struct CpPath<'a> {
    net: Net<'a>,
    m: &'a Matrix,
    y: &'a [bool],
    rows: &'a [u32],
    /// The scenes' position ranges in `rows`.
    scenes: Vec<std::ops::Range<usize>>,
    st: &'a Standardiser,
    c_neg: f64,
    cp: CpSettings,
    scales: Vec<f64>,
    /// Indices of `scales`, increasing; `next` is the next to start.
    order: Vec<usize>,
    next: usize,
    dim: usize,
    /// Each row's base cost and ±1 label.
    cost: Vec<f64>,
    sgn: Vec<f64>,
    /// R and the planes are in units of the base costs' total; P at multiplier μ is
    /// ½‖w‖² + μ·norm·R.
    norm: f64,
    /// w_b and its positives' part wp_b (every point is a mix of the planes, so its part is
    /// the same mix of theirs), its scores and R there.
    w_b: Vec<f64>,
    wp_b: Vec<f64>,
    s_b: Vec<f64>,
    r_b: f64,
    ws: WorkingSetDual,
    planes: Vec<Plane>,
    idle: Vec<u32>,
    /// The plane to add at the next iteration (none at the first step of a warm start: the
    /// working set's own solution at the new box comes first).
    pending: Option<Plane>,
    /// The working-set solution waiting for its scores, and its positives' part.
    w_t: Vec<f64>,
    wp_t: Vec<f64>,
    at: Option<AtScale>,
    fits: Vec<Option<CpFit>>,
    trace: bool,
}

/// A [`CpPath`]'s state within one multiplier.
struct AtScale {
    ci: usize,
    /// norm × the multiplier: P = ½‖w‖² + scale·R.
    scale: f64,
    p_b: f64,
    iterations: u32,
    dual: f64,
    /// This path's own seconds so far (its steps and its share of shared passes).
    seconds: f64,
    started: Instant,
}

impl<'a> CpPath<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        net: Net<'a>,
        m: &'a Matrix,
        y: &'a [bool],
        rows: &'a [u32],
        scenes: &[std::ops::Range<usize>],
        st: &'a Standardiser,
        s: &DcdSettings,
        scales: &[f64],
        cp: CpSettings,
    ) -> Self {
        let n = rows.len();
        let cost: Vec<f64> = (0..n).map(|k| s.cost(k, y[rows[k] as usize])).collect();
        let sgn: Vec<f64> = rows
            .iter()
            .map(|&i| if y[i as usize] { 1.0 } else { -1.0 })
            .collect();
        let per_scene: Vec<f64> = scenes
            .iter()
            .map(|r| cost[r.clone()].iter().sum())
            .collect();
        let total = net.fold1(&per_scene);
        let norm = if total > 0.0 { total } else { 1.0 };
        let mut order: Vec<usize> = (0..scales.len()).collect();
        order.sort_by(|&a, &b| scales[a].total_cmp(&scales[b]).then(a.cmp(&b)));
        let dim = m.d + 1;
        let first = norm * order.first().map_or(1.0, |&i| scales[i]);
        let mut path = CpPath {
            net,
            m,
            y,
            rows,
            scenes: scenes.to_vec(),
            st,
            c_neg: s.c_neg,
            cp,
            scales: scales.to_vec(),
            order,
            next: 0,
            dim,
            cost,
            sgn,
            norm,
            w_b: vec![0.0; dim],
            wp_b: vec![0.0; dim],
            s_b: vec![0.0; n],
            r_b: 0.0,
            ws: WorkingSetDual::new(first),
            planes: Vec::new(),
            idle: Vec::new(),
            pending: None,
            w_t: Vec::new(),
            wp_t: Vec::new(),
            at: None,
            fits: vec![None; scales.len()],
            trace: std::env::var_os("AFFMAP_CP_TRACE").is_some(),
        };
        path.r_b = path.risk(&path.s_b);
        path.pending = Some(path.plane_at(&path.s_b));
        path
    }

    /// R at scores `sc`.
    fn risk(&self, sc: &[f64]) -> f64 {
        let (cost, sgn) = (&self.cost, &self.sgn);
        scene_total(self.net, &self.scenes, |ks| {
            ks.map(|k| cost[k] * (1.0 - sgn[k] * sc[k]).max(0.0))
                .sum::<f64>()
        }) / self.norm
    }

    /// The plane at scores `sc`: one pass over the margin violators' rows.
    fn plane_at(&self, sc: &[f64]) -> Plane {
        let (m, st, norm) = (self.m, self.st, self.norm);
        let v = violator_sums(self, sc);
        let to_z = |raw: &[f64], w: f64| -> Vec<f64> {
            let mut g: Vec<f64> = (0..m.d)
                .map(|j| (raw[j] - w * st.mean[j]) * st.inv_std[j] / norm)
                .collect();
            g.push(w / norm);
            g
        };
        Plane {
            delta: v.cost / norm,
            g: to_z(&v.all, v.weight),
            g_pos: to_z(&v.pos, v.weight_pos),
            violators: v.count,
        }
    }

    /// The multiplier being solved has ended (converged or at the cap): keep its fit.
    fn end_scale(&mut self, converged: bool) {
        if let Some(a) = self.at.take() {
            self.fits[a.ci] = Some(CpFit {
                positive_part: self.wp_b.clone(),
                w: self.w_b.clone(),
                iterations: a.iterations,
                converged,
                primal: a.p_b,
                dual: a.dual,
                seconds: a.seconds + a.started.elapsed().as_secs_f64(),
            });
        }
    }

    /// Run to the next working-set solution to be scored and return it (raw space), or
    /// `None` when every multiplier is solved.
    fn advance(&mut self) -> Option<RawLinear> {
        if let Some(a) = self.at.as_mut() {
            // Other paths' steps since this path's last ran are not its time.
            a.started = Instant::now();
        }
        loop {
            if self.at.is_none() {
                let &ci = self.order.get(self.next)?;
                self.next += 1;
                let scale = self.norm * self.scales[ci];
                if self.ws.c() != scale {
                    self.ws.set_c(scale);
                }
                self.at = Some(AtScale {
                    ci,
                    scale,
                    p_b: 0.5 * dot(&self.w_b, &self.w_b) + scale * self.r_b,
                    iterations: 0,
                    dual: 0.0,
                    seconds: 0.0,
                    started: Instant::now(),
                });
            }
            let a = self.at.as_mut()?;
            if a.iterations >= self.cp.max_iterations {
                self.end_scale(false);
                continue;
            }
            a.iterations += 1;
            if let Some(pl) = self.pending.take() {
                let mut row: Vec<f64> = self.planes.iter().map(|p| dot(&p.g, &pl.g)).collect();
                row.push(dot(&pl.g, &pl.g));
                self.ws.push(pl.delta, &row);
                self.planes.push(pl);
                self.idle.push(0);
            }
            // The working set solved to a tenth of the gap asked for (in risk units).
            let tolerance = self.cp.gap;
            self.ws.solve(
                0.1 * tolerance * a.p_b.abs() / a.scale,
                1000.max(20 * self.planes.len()),
            );
            a.dual = self.ws.objective();
            let (p_b, dual) = (a.p_b, a.dual);
            let done = p_b - dual <= tolerance * p_b.abs();
            if self.trace && (a.iterations % 10 == 1 || done) {
                eprintln!(
                    "hinge_cp n={} c_neg={} it={} planes={} P={p_b:.6e} D={dual:.6e} \
                     gap={:.3e} violators={} t={:.1}s",
                    self.rows.len(),
                    self.scales[a.ci] * self.c_neg,
                    a.iterations,
                    self.planes.len(),
                    (p_b - dual) / p_b.abs().max(f64::MIN_POSITIVE),
                    self.planes.last().map_or(0, |p| p.violators),
                    a.seconds + a.started.elapsed().as_secs_f64()
                );
            }
            if done {
                self.end_scale(true);
                continue;
            }
            let alpha = self.ws.alpha();
            self.w_t = combine(alpha, self.planes.iter().map(|p| p.g.as_slice()), self.dim);
            self.wp_t = combine(
                alpha,
                self.planes.iter().map(|p| p.g_pos.as_slice()),
                self.dim,
            );
            let raw = RawLinear::from_standardised(&self.w_t, self.st);
            a.seconds += a.started.elapsed().as_secs_f64();
            return Some(raw);
        }
    }

    /// Carry on from the scores `s_t` of the solution [`Self::advance`] returned (`secs`: this
    /// path's share of the pass that scored them).
    fn resume(&mut self, s_t: Vec<f64>, secs: f64) {
        let Some(a) = self.at.as_mut() else {
            return;
        };
        a.started = Instant::now();
        a.seconds += secs;
        let (scale, n) = (a.scale, s_t.len());
        let (w_t, wp_t) = (
            std::mem::take(&mut self.w_t),
            std::mem::take(&mut self.wp_t),
        );
        // The best point on the segment [w_b, w_t]: ½‖w(t)‖² is a quadratic in t and the risk
        // a sum over the two score vectors, so no point of the line is built until the best
        // is known.
        let (bb, bd, dd) = {
            let d: Vec<f64> = w_t.iter().zip(&self.w_b).map(|(t, b)| t - b).collect();
            (dot(&self.w_b, &self.w_b), dot(&self.w_b, &d), dot(&d, &d))
        };
        let (cost, sgn, s_b, norm) = (&self.cost, &self.sgn, &self.s_b, self.norm);
        let (net, scenes) = (self.net, &self.scenes);
        debug_assert_eq!(n, s_b.len());
        let line_risk = |t: f64| -> f64 {
            scene_total(net, scenes, |ks| {
                ks.map(|k| {
                    let sc = s_b[k] + t * (s_t[k] - s_b[k]);
                    cost[k] * (1.0 - sgn[k] * sc).max(0.0)
                })
                .sum::<f64>()
            }) / norm
        };
        let f = |t: f64| 0.5 * (bb + 2.0 * t * bd + t * t * dd) + scale * line_risk(t);
        let (t, p_t) = super::ssvm::golden_min(f, a.p_b);
        if t > 0.0 {
            lerp_into(&mut self.w_b, &w_t, t);
            lerp_into(&mut self.s_b, &s_t, t);
            lerp_into(&mut self.wp_b, &wp_t, t);
            a.p_b = p_t;
            self.r_b = self.risk(&self.s_b);
        }
        // The next plane at w_c = w_b + μ·(w_t − w_b).
        let w_c = lerp(&self.w_b, &w_t, MU);
        let s_c = lerp(&self.s_b, &s_t, MU);
        let r_c = self.risk(&s_c);
        let p_c = 0.5 * dot(&w_c, &w_c) + scale * r_c;
        self.pending = Some(self.plane_at(&s_c));
        let Some(a) = self.at.as_mut() else {
            return;
        };
        if p_c < a.p_b {
            (self.w_b, self.s_b, a.p_b, self.r_b) = (w_c, s_c, p_c, r_c);
            lerp_into(&mut self.wp_b, &wp_t, MU);
        }
        // Idle planes (α exactly 0 for `drop_after` iterations) leave the working set.
        let drop_after = self.cp.drop_after;
        let keep: Vec<bool> = self
            .ws
            .alpha()
            .iter()
            .zip(self.idle.iter_mut())
            .map(|(a, i)| {
                *i = if *a > 0.0 { 0 } else { *i + 1 };
                *i <= drop_after
            })
            .collect();
        if keep.iter().any(|k| !k) {
            self.ws.retain(&keep);
            let mut k = 0;
            self.planes.retain(|_| {
                k += 1;
                keep[k - 1]
            });
            self.idle.retain(|i| *i <= drop_after);
        }
        a.seconds += a.started.elapsed().as_secs_f64();
    }

    /// The fits, in the order of the multipliers given.
    fn finish(self) -> Vec<CpFit> {
        self.fits.into_iter().flatten().collect()
    }
}

fn lerp_into(a: &mut [f64], b: &[f64], t: f64) {
    for (x, y) in a.iter_mut().zip(b) {
        *x += t * (y - *x);
    }
}

/// Sums over the margin violators at some scores.
struct Violators {
    /// Σ_V c_k y_k x_k (raw features).
    all: Vec<f64>,
    /// The same over the positive violators.
    pos: Vec<f64>,
    /// Σ_V c_k y_k.
    weight: f64,
    /// The same over the positive violators.
    weight_pos: f64,
    /// Σ_V c_k (the plane's Δ times S).
    cost: f64,
    /// |V|.
    count: usize,
}

impl Violators {
    fn zero(d: usize) -> Self {
        Self {
            all: vec![0.0; d],
            pos: vec![0.0; d],
            weight: 0.0,
            weight_pos: 0.0,
            cost: 0.0,
            count: 0,
        }
    }
    /// Add `p` to these sums.
    fn add(&mut self, p: &Self) {
        for (t, x) in self.all.iter_mut().zip(&p.all) {
            *t += x;
        }
        for (t, x) in self.pos.iter_mut().zip(&p.pos) {
            *t += x;
        }
        self.weight += p.weight;
        self.weight_pos += p.weight_pos;
        self.cost += p.cost;
        self.count += p.count;
    }
    /// The sums as one vector (the count exactly, as an f64), for [`Net::fold`].
    fn to_flat(&self) -> Vec<f64> {
        let mut v = Vec::with_capacity(2 * self.all.len() + 4);
        v.extend(&self.all);
        v.extend(&self.pos);
        v.extend([self.weight, self.weight_pos, self.cost, self.count as f64]);
        v
    }
    fn from_flat(v: &[f64], d: usize) -> Self {
        Self {
            all: v[..d].to_vec(),
            pos: v[d..2 * d].to_vec(),
            weight: v[2 * d],
            weight_pos: v[2 * d + 1],
            cost: v[2 * d + 2],
            count: v[2 * d + 3] as usize,
        }
    }
}

/// `f` over fixed chunks of each scene's positions (from the scene's first), every scene's
/// chunks in one parallel loop; each scene's results, in chunk order.
fn scene_chunks<T: Send>(
    scenes: &[std::ops::Range<usize>],
    f: impl Fn(std::ops::Range<usize>) -> T + Sync,
) -> Vec<Vec<T>> {
    let chunks: Vec<(usize, std::ops::Range<usize>)> = scenes
        .iter()
        .enumerate()
        .flat_map(|(k, r)| {
            r.clone()
                .step_by(CHUNK)
                .map(move |a| (k, a..(a + CHUNK).min(r.end)))
        })
        .collect();
    let done: Vec<T> = chunks.par_iter().map(|(_, ks)| f(ks.clone())).collect();
    let mut out: Vec<Vec<T>> = scenes.iter().map(|_| Vec::new()).collect();
    for ((k, _), t) in chunks.iter().zip(done) {
        out[*k].push(t);
    }
    out
}

/// Σ of `f` over each scene's chunks ([`scene_chunks`]), the scenes' totals folded in scene
/// order over every rank.
fn scene_total(
    net: Net<'_>,
    scenes: &[std::ops::Range<usize>],
    f: impl Fn(std::ops::Range<usize>) -> f64 + Sync,
) -> f64 {
    let partials: Vec<f64> = scene_chunks(scenes, f)
        .iter()
        .map(|c| c.iter().sum())
        .collect();
    net.fold1(&partials)
}

/// [`Violators`] of path `p` at scores `sc` in one pass: per scene over its chunks
/// ([`scene_chunks`]), the scenes' sums folded in scene order over every rank.
fn violator_sums(p: &CpPath<'_>, sc: &[f64]) -> Violators {
    let (m, rows, cost, sgn, y) = (p.m, p.rows, &p.cost, &p.sgn, p.y);
    let d = m.d;
    let chunk = |ks: std::ops::Range<usize>| {
        let mut v = Violators::zero(d);
        for k in ks {
            if sgn[k] * sc[k] >= 1.0 {
                continue;
            }
            let i = rows[k] as usize;
            let wk = cost[k] * sgn[k];
            let is_pos = y[i];
            let (all, pos) = (&mut v.all, &mut v.pos);
            m.with_parts(i, |head, idx, val| {
                for (j, x) in head.iter().enumerate() {
                    let x = wk * f64::from(*x);
                    all[j] += x;
                    if is_pos {
                        pos[j] += x;
                    }
                }
                let off = head.len();
                for (j, x) in idx.iter().zip(val) {
                    let x = wk * f64::from(f32::from(*x) / 127.0);
                    all[off + usize::from(*j)] += x;
                    if is_pos {
                        pos[off + usize::from(*j)] += x;
                    }
                }
            });
            v.weight += wk;
            v.cost += cost[k];
            v.count += 1;
            if is_pos {
                v.weight_pos += wk;
            }
        }
        v
    };
    let partials: Vec<Vec<f64>> = scene_chunks(&p.scenes, chunk)
        .iter()
        .map(|parts| {
            let mut total = Violators::zero(d);
            parts.iter().for_each(|x| total.add(x));
            total.to_flat()
        })
        .collect();
    Violators::from_flat(&p.net.fold(&partials, 2 * d + 4), d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;
    use crate::learn::dcd;

    /// The same optimum as the dual coordinate descent run to a tight ε, within the relative
    /// gap asked for, with class costs and with per-example costs, dense and sparse rows.
    #[test]
    fn reaches_the_dual_solvers_optimum_within_its_certified_gap() {
        let mut rng = Rng::new(11);
        for case in 0..6 {
            let (n, d) = (400 + 50 * case, 5);
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
                .collect();
            let y: Vec<bool> = rows
                .iter()
                .map(|r| f64::from(r[0]) - 0.5 * f64::from(r[3]) + 0.9 * rng.normal() > 1.6)
                .collect();
            let m = Matrix::from_rows(&rows);
            let all: Vec<u32> = (0..n as u32).collect();
            let st = Standardiser::fit(&m, &all);
            let s = DcdSettings {
                c_pos: [1.0, 20.0, 80.0][case % 3],
                c_neg: [1.0, 0.5, 0.1][case % 3],
                epsilon: 1e-7,
                max_epochs: 1_000_000,
                example_costs: (case >= 4).then(|| (0..n).map(|_| rng.range(0.1, 5.0)).collect()),
                ..DcdSettings::default()
            };
            let exact = dcd::train(&m, &y, &all, &st, &s);
            let p_star = dcd::primal_objective(&m, &y, &all, &st, &s, &exact.w);
            let d_star = dcd::dual_objective(&exact.alpha, &exact.w);
            assert!(
                (p_star - d_star) / p_star < 1e-6,
                "case {case}: the reference is not tight"
            );
            let cp = CpSettings {
                gap: 1e-4,
                max_iterations: 10_000,
                drop_after: 20,
            };
            let fit = train(&m, &y, &all, &st, &s, cp);
            assert!(fit.converged, "case {case}");
            let p = dcd::primal_objective(&m, &y, &all, &st, &s, &fit.w);
            assert!(
                (p - fit.primal).abs() <= 1e-9 * p,
                "case {case}: {p} vs {}",
                fit.primal
            );
            assert!(
                fit.dual <= p_star * (1.0 + 1e-9),
                "case {case}: the bound is not a bound"
            );
            assert!(
                p <= p_star * (1.0 + 1e-4) && p >= p_star * (1.0 - 1e-9),
                "case {case}: {p} vs {p_star}"
            );
        }
    }

    /// A warm-started path over cost multipliers reaches every multiplier's optimum within the
    /// certified gap (each against the dual solver run tight at those costs), in the order
    /// asked for, in fewer iterations in all than cold fits.
    #[test]
    fn a_path_over_cost_multipliers_reaches_each_optimum() {
        let mut rng = Rng::new(23);
        let (n, d) = (600, 5);
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
            .collect();
        let y: Vec<bool> = rows
            .iter()
            .map(|r| f64::from(r[1]) + 0.4 * f64::from(r[2]) + 0.8 * rng.normal() > 1.4)
            .collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..n as u32).collect();
        let st = Standardiser::fit(&m, &all);
        let base = DcdSettings {
            c_pos: 6.0,
            c_neg: 1.0,
            ..DcdSettings::default()
        };
        let cp = CpSettings {
            gap: 1e-4,
            max_iterations: 10_000,
            drop_after: 20,
        };
        let scales = [0.1, 0.01, 1.0];
        let path = train_path(&m, &y, &all, &st, &base, &scales, cp);
        assert_eq!(path.len(), 3);
        let mut cold_iterations = 0;
        for (fit, &c) in path.iter().zip(&scales) {
            let s = DcdSettings {
                c_pos: c * base.c_pos,
                c_neg: c * base.c_neg,
                epsilon: 1e-7,
                max_epochs: 1_000_000,
                ..DcdSettings::default()
            };
            let exact = dcd::train(&m, &y, &all, &st, &s);
            let p_star = dcd::primal_objective(&m, &y, &all, &st, &s, &exact.w);
            let p = dcd::primal_objective(&m, &y, &all, &st, &s, &fit.w);
            assert!(fit.converged, "C×{c}");
            assert!(
                (p - fit.primal).abs() <= 1e-9 * p,
                "C×{c}: {p} vs {}",
                fit.primal
            );
            assert!(fit.dual <= p_star * (1.0 + 1e-9), "C×{c}: not a bound");
            assert!(p <= p_star * (1.0 + 1e-4), "C×{c}: {p} vs {p_star}");
            let cold = train(&m, &y, &all, &st, &s, cp);
            cold_iterations += cold.iterations;
        }
        let warm: u32 = path.iter().map(|f| f.iterations).sum();
        assert!(warm < cold_iterations, "{warm} vs {cold_iterations}");
    }

    /// Paths trained in lockstep (overlapping rows, their own standardisation and costs,
    /// class and per-example) are the bits each path trains to alone, dense and sparse rows.
    #[test]
    fn paths_in_lockstep_are_the_paths_alone() {
        let mut rng = Rng::new(31);
        let n = 900;
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..6).map(|_| rng.normal() as f32).collect())
            .collect();
        let dense = Matrix::from_rows(&rows);
        let sparse = crate::learn::affine::tests::sparse_problem(n, 3, 20, 7);
        for m in [&dense, &sparse] {
            let y: Vec<bool> = (0..n)
                .map(|i| {
                    let mut v = 0.8 * rng.normal();
                    m.with_parts(i, |h, ix, val| {
                        v += f64::from(h[0]);
                        for (j, x) in ix.iter().zip(val) {
                            if *j < 4 {
                                v += f64::from(*x) / 127.0;
                            }
                        }
                    });
                    v > 1.2
                })
                .collect();
            lockstep_case(m, &y);
        }
    }

    /// Bits a fit is compared by (its seconds apart).
    fn fit_bits(f: &CpFit) -> Vec<u64> {
        let mut v: Vec<u64> =
            f.w.iter()
                .chain(&f.positive_part)
                .map(|x| x.to_bits())
                .collect();
        v.extend([
            u64::from(f.iterations),
            u64::from(f.converged),
            f.primal.to_bits(),
            f.dual.to_bits(),
        ]);
        v
    }

    #[test]
    fn ranks_holding_shares_of_the_scenes_train_the_single_process_bits() {
        use crate::learn::ranks::{Group, deal};
        // Seven scenes of unequal sizes, sparse trailing columns, few positives (none in the
        // fourth scene).
        let sizes = [700usize, 950, 500, 800, 900, 600, 750];
        let n: usize = sizes.iter().sum();
        let fx = crate::learn::ranks::fixture::Scenes::new(&sizes, 23, 2.0);
        let (m, y, train_a, train_b) = (&fx.m, &fx.y, &fx.train_a, &fx.train_b);
        let p = y.iter().filter(|v| **v).count();
        assert!(p > 50 && p < n / 5, "{p} positives");
        // The different-cost SVM's class costs; scenes with no rows of a training left out,
        // as the train stage leaves them.
        let positions = |rows: &[u32], scenes, offset| {
            let mut v = fx.positions(rows, scenes, offset);
            v.retain(|r| !r.is_empty());
            v
        };
        let (st_a, st_b) = (Standardiser::fit(m, train_a), Standardiser::fit(m, train_b));
        let costs = |rows: &[u32]| DcdSettings {
            c_pos: (rows.len() - rows.iter().filter(|&&i| y[i as usize]).count()) as f64
                / rows.iter().filter(|&&i| y[i as usize]).count() as f64,
            c_neg: 1.0,
            ..DcdSettings::default()
        };
        let (s_a, s_b) = (costs(train_a), costs(train_b));
        let cp = CpSettings {
            gap: 1e-4,
            max_iterations: 10_000,
            drop_after: 20,
        };
        let scales = [0.01, 0.1, 1.0];
        let one = train_path_on(
            Net::solo(n),
            m,
            y,
            train_a,
            &positions(train_a, 0..7, 0),
            &st_a,
            &s_a,
            &scales,
            cp,
        );
        assert!(one.iter().all(|f| f.converged && f.iterations >= 3));
        let problems = [
            CpProblem {
                rows: train_a,
                scenes: positions(train_a, 0..7, 0),
                st: &st_a,
                s: s_a.clone(),
            },
            CpProblem {
                rows: train_b,
                scenes: positions(train_b, 0..7, 0),
                st: &st_b,
                s: s_b.clone(),
            },
        ];
        let together = train_paths_lockstep(m, y, &problems, &scales, cp);
        assert_eq!(
            together[0].iter().map(fit_bits).collect::<Vec<_>>(),
            one.iter().map(fit_bits).collect::<Vec<_>>()
        );
        // Scenes dealt over 1, 2 and 3 ranks: each rank its share of the matrix and rows.
        for ranks in [1, 2, 3] {
            let shares = deal(&sizes, ranks);
            let members = Group::members(ranks);
            let out: Vec<(Vec<CpFit>, Vec<Vec<CpFit>>)> = std::thread::scope(|sc| {
                let handles: Vec<_> = shares
                    .iter()
                    .enumerate()
                    .map(|(r, share)| {
                        let (members, fx, positions) = (&members, &fx, &positions);
                        let (st_a, st_b, s_a, s_b) = (&st_a, &st_b, &s_a, &s_b);
                        let share = share.clone();
                        sc.spawn(move || {
                            let sh = fx.share(share.clone());
                            let (mm, yy, ra, rb) = (&sh.m, sh.y, &sh.train_a, &sh.train_b);
                            let net = Net::new(&members[r], sh.lo as u32, sh.hi - sh.lo);
                            let (sa, sb) = (
                                positions(ra, share.clone(), sh.lo),
                                positions(rb, share.clone(), sh.lo),
                            );
                            let alone = train_path_on(net, mm, yy, ra, &sa, st_a, s_a, &scales, cp);
                            let problems = [
                                CpProblem {
                                    rows: ra,
                                    scenes: sa,
                                    st: st_a,
                                    s: s_a.clone(),
                                },
                                CpProblem {
                                    rows: rb,
                                    scenes: sb,
                                    st: st_b,
                                    s: s_b.clone(),
                                },
                            ];
                            let lockstep =
                                train_paths_lockstep_on(net, mm, yy, &problems, &scales, cp);
                            (alone, lockstep)
                        })
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().unwrap()).collect()
            });
            for (r, (alone, lockstep)) in out.iter().enumerate() {
                let what = format!("{ranks} ranks, rank {r}");
                assert_eq!(
                    alone.iter().map(fit_bits).collect::<Vec<_>>(),
                    one.iter().map(fit_bits).collect::<Vec<_>>(),
                    "{what}"
                );
                for (k, fits) in lockstep.iter().enumerate() {
                    assert_eq!(
                        fits.iter().map(fit_bits).collect::<Vec<_>>(),
                        together[k].iter().map(fit_bits).collect::<Vec<_>>(),
                        "{what}, lockstep path {k}"
                    );
                }
            }
        }
        // Per-scene sums are not the one-scene path's chunks: the scenes are what make the
        // bits rank-independent (a different order of the same sums, within the gap).
        let flat = train_path(m, y, train_a, &st_a, &s_a, &scales, cp);
        for (a, b) in flat.iter().zip(&one) {
            assert!((a.primal - b.primal).abs() <= 1e-3 * a.primal.abs());
        }
    }

    fn lockstep_case(m: &Matrix, y: &[bool]) {
        let n = m.n;
        let subsets: Vec<Vec<u32>> = vec![
            (0..n as u32).filter(|i| i % 3 != 0).collect(),
            (0..n as u32).filter(|i| i % 3 != 1).collect(),
            (200..n as u32).collect(),
        ];
        let sts: Vec<Standardiser> = subsets.iter().map(|r| Standardiser::fit(m, r)).collect();
        let settings: Vec<DcdSettings> = subsets
            .iter()
            .enumerate()
            .map(|(k, r)| DcdSettings {
                c_pos: [4.0, 9.0, 1.0][k],
                c_neg: 1.0,
                example_costs: (k == 2)
                    .then(|| (0..r.len()).map(|i| 0.5 + (i % 5) as f64).collect()),
                ..DcdSettings::default()
            })
            .collect();
        let cp = CpSettings {
            gap: 1e-4,
            max_iterations: 10_000,
            drop_after: 20,
        };
        let scales = [0.3, 0.03, 3.0];
        let problems: Vec<CpProblem<'_>> = subsets
            .iter()
            .zip(&sts)
            .zip(&settings)
            .map(|((rows, st), s)| CpProblem {
                rows,
                scenes: std::iter::once(0..rows.len()).collect(),
                st,
                s: s.clone(),
            })
            .collect();
        let together = train_paths_lockstep(m, y, &problems, &scales, cp);
        assert_eq!(together.len(), 3);
        for (k, pr) in problems.iter().enumerate() {
            let alone = train_path(m, y, pr.rows, pr.st, &pr.s, &scales, cp);
            assert_eq!(alone.len(), scales.len());
            for (a, b) in alone.iter().zip(&together[k]) {
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a.w), bits(&b.w), "path {k}");
                assert_eq!(bits(&a.positive_part), bits(&b.positive_part), "path {k}");
                assert_eq!(
                    (
                        a.iterations,
                        a.converged,
                        a.primal.to_bits(),
                        a.dual.to_bits()
                    ),
                    (
                        b.iterations,
                        b.converged,
                        b.primal.to_bits(),
                        b.dual.to_bits()
                    ),
                    "path {k}"
                );
                assert!(a.converged && a.iterations > 1, "path {k}");
            }
        }
    }
}
