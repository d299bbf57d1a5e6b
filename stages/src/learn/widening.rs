//! Grids that hold the optimum (issue 49, item 4): when a fold's selected hyper-parameter (at
//! its primary operating point) sits
//! at the lowest or highest value of its grid, the grid may be too narrow there, and a
//! comparison of methods each held at the edge of its grid is not a comparison of their best.
//! The train stage widens such a grid itself: one more value past that edge, at the grid's own
//! ratio there (a geometric step: the grids are logarithmic), and trains every fold again —
//! until every fold's choice is interior, the new value does no better on validation than the
//! old edge did (the validation F1 is flat beyond the edge: widening further cannot move the
//! choice for the better), the value would leave the parameter's bounds, or the stage's
//! `widen_grids` limit of widenings per edge is reached. What happened is written into every
//! model file of the affordance ([`GridWidening`]) and the report's notes.
//!
//! Only the grids searched by validation are widened (`c_grid`, `ratio_grid`, `z_grid`); a
//! grid of one value has no edge. Decisions read the folds' selection results only (the
//! candidates' validation F1, summed over ranks by the selection), so every rank of a launch
//! decides alike.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use super::methods::{Candidate, MethodParams, OperatingPoint, ThresholdRule};

/// How a model's grids were widened, in its model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridWidening {
    /// The grids as the stage's params gave them (only those that were widened or examined),
    /// by hyper-parameter name (`c`, `ratio`, `z`).
    pub from: BTreeMap<String, Vec<f64>>,
    /// The grids the models were trained with.
    pub to: BTreeMap<String, Vec<f64>>,
    /// Rounds of training the folds took (1: the params' grids were kept).
    pub rounds: u32,
    /// Per edge where a choice still sits: why widening stopped there.
    pub stopped: Vec<String>,
}

impl GridWidening {
    /// One line for the report: what was widened to where, and where it stopped.
    pub fn summary(&self) -> String {
        let mut parts: Vec<String> = self
            .to
            .iter()
            .filter(|(k, v)| self.from.get(*k) != Some(*v))
            .map(|(k, v)| {
                format!(
                    "{k} grid widened from {} to {}",
                    list(&self.from[k]),
                    list(v)
                )
            })
            .collect();
        parts.extend(self.stopped.iter().cloned());
        parts.join("; ")
    }
}

fn list(v: &[f64]) -> String {
    format!(
        "[{}]",
        v.iter()
            .map(|x| format!("{x}"))
            .collect::<Vec<_>>()
            .join(", ")
    )
}

/// The edge of a grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Side {
    Lowest,
    Highest,
}

impl Side {
    fn name(self) -> &'static str {
        match self {
            Side::Lowest => "lowest",
            Side::Highest => "highest",
        }
    }
}

/// The grids a method searches: (hyper-parameter name, its upper bound as the train stage's
/// bounds give it).
const GRIDS: [(&str, f64); 3] = [("c", 1e12), ("ratio", 1e6), ("z", 1e6)];

fn grid(p: &MethodParams, name: &str) -> Option<Vec<f64>> {
    match name {
        "c" => p.c_grid.clone(),
        "ratio" => p.ratio_grid.clone(),
        "z" => p.z_grid.clone(),
        _ => None,
    }
}

fn set_grid(p: &mut MethodParams, name: &str, v: Vec<f64>) {
    match name {
        "c" => p.c_grid = Some(v),
        "ratio" => p.ratio_grid = Some(v),
        "z" => p.z_grid = Some(v),
        _ => {}
    }
}

/// (lowest, highest) of a grid, and the value next to each (`None` for a grid of one value).
fn ends(v: &[f64]) -> Option<((f64, f64), (f64, f64))> {
    let mut s: Vec<f64> = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.dedup();
    (s.len() >= 2).then(|| ((s[0], s[1]), (s[s.len() - 1], s[s.len() - 2])))
}

/// `x` to 12 significant digits (0.01 · (0.01 / 0.1) is 0.001, not 0.000999…98).
fn nice(x: f64) -> f64 {
    format!("{x:.11e}").parse().unwrap_or(x)
}

/// A fold's selection results, as the widening reads them.
pub struct FoldChoice<'a> {
    /// Its operating points (each with its selected hyper-parameters): the primary one's
    /// choice is what the widening moves (the model maps and searches use; the other point is
    /// reported, flagged where it sits at an edge).
    pub points: &'a [OperatingPoint],
    /// The primary point's rule.
    pub primary: ThresholdRule,
    /// Every candidate it tried.
    pub candidates: &'a [Candidate],
}

/// The widening's state over one affordance's rounds.
pub struct Widener {
    limit: u32,
    from: BTreeMap<String, Vec<f64>>,
    /// Widenings per edge so far.
    count: BTreeMap<(String, Side), u32>,
    /// The value the last widening of an edge added, and the edge it replaced.
    last: BTreeMap<(String, Side), (f64, f64)>,
    /// Edges no longer widened, with why.
    stopped: BTreeMap<(String, Side), String>,
    rounds: u32,
}

impl Widener {
    /// The state before the first round: `p`'s grids as given, at most `p.widen_grids`
    /// widenings per edge.
    pub fn new(p: &MethodParams) -> Self {
        let from = GRIDS
            .iter()
            .filter_map(|(k, _)| grid(p, k).map(|v| ((*k).to_owned(), v)))
            .collect();
        Self {
            limit: p.widen_grids,
            from,
            count: BTreeMap::new(),
            last: BTreeMap::new(),
            stopped: BTreeMap::new(),
            rounds: 0,
        }
    }

    /// After a round trained with `p`: the params of the next round (the grids widened past
    /// every edge some fold's choice sits at), or `None` when the round's models stand.
    pub fn advance(&mut self, p: &MethodParams, folds: &[FoldChoice<'_>]) -> Option<MethodParams> {
        self.rounds += 1;
        let mut next = p.clone();
        let mut widened = false;
        for (name, upper) in GRIDS {
            let Some(values) = grid(p, name) else {
                continue;
            };
            let Some(((lo, lo_next), (hi, hi_next))) = ends(&values) else {
                continue;
            };
            let mut hit = BTreeSet::new();
            for f in folds {
                for pt in f.points.iter().filter(|pt| pt.rule == f.primary) {
                    match pt.hyper.get(name) {
                        Some(v) if *v == lo => hit.insert(Side::Lowest),
                        Some(v) if *v == hi => hit.insert(Side::Highest),
                        _ => false,
                    };
                }
            }
            let mut grid_now = values.clone();
            for side in hit {
                let key = (name.to_owned(), side);
                if self.stopped.contains_key(&key) {
                    continue;
                }
                let edge = if side == Side::Lowest { lo } else { hi };
                // The last widening of this edge added `edge`: did it do better there?
                if let Some(&(added, old)) = self.last.get(&key)
                    && added == edge
                    && !improved(folds, name, added, old)
                {
                    self.stopped.insert(
                        key,
                        format!(
                            "{name} {}: validation F1 no better at {added} than at {old}",
                            side.name()
                        ),
                    );
                    continue;
                }
                let n = self.count.get(&key).copied().unwrap_or(0);
                if n >= self.limit {
                    self.stopped.insert(
                        key,
                        format!(
                            "{name} {}: chosen at {edge} after {n} widening{} (widen_grids = {})",
                            side.name(),
                            if n == 1 { "" } else { "s" },
                            self.limit
                        ),
                    );
                    continue;
                }
                let new = nice(match side {
                    Side::Lowest => edge * (edge / lo_next),
                    Side::Highest => edge * (edge / hi_next),
                });
                if !(new.is_finite() && new > 0.0 && new <= upper) {
                    self.stopped.insert(
                        key,
                        format!(
                            "{name} {}: chosen at {edge}; the next value would leave (0, {upper}]",
                            side.name()
                        ),
                    );
                    continue;
                }
                // Next to its edge, so the grid's order (and with it ties, which go to the
                // first) is kept.
                let at = grid_now
                    .iter()
                    .position(|v| *v == edge)
                    .unwrap_or(grid_now.len());
                match side {
                    Side::Lowest => grid_now.insert(at, new),
                    Side::Highest => grid_now.insert(at + 1, new),
                }
                self.count.insert(key.clone(), n + 1);
                self.last.insert(key, (new, edge));
                widened = true;
            }
            set_grid(&mut next, name, grid_now);
        }
        widened.then_some(next)
    }

    /// What the final round's models record: `None` when no grid was widened and no choice sat
    /// at an edge widening could not move.
    pub fn record(&self, p: &MethodParams) -> Option<GridWidening> {
        if self.rounds <= 1 && self.stopped.is_empty() {
            return None;
        }
        let to = self
            .from
            .keys()
            .filter_map(|k| grid(p, k).map(|v| (k.clone(), v)))
            .collect();
        Some(GridWidening {
            from: self.from.clone(),
            to,
            rounds: self.rounds,
            stopped: self.stopped.values().cloned().collect(),
        })
    }
}

/// Whether some fold that chose `added` (for `name`) does strictly better there than at the
/// old edge `old` with its other hyper-parameters equal, under its point's rule.
fn improved(folds: &[FoldChoice<'_>], name: &str, added: f64, old: f64) -> bool {
    folds.iter().any(|f| {
        f.points.iter().any(|pt| {
            if pt.rule != f.primary || pt.hyper.get(name) != Some(&added) {
                return false;
            }
            let same_but = |c: &Candidate, v: f64| {
                c.hyper.get(name) == Some(&v)
                    && c.hyper
                        .iter()
                        .filter(|(k, _)| k.as_str() != name && k.as_str() != "c_pos")
                        .all(|(k, x)| k == "iteration" || pt.hyper.get(k) == Some(x))
            };
            let at = |v: f64| {
                f.candidates
                    .iter()
                    .filter(|c| same_but(c, v))
                    .map(|c| c.selected_f1(pt.rule))
                    .fold(f64::NEG_INFINITY, f64::max)
            };
            at(added) > at(old) + 1e-12
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::methods::{Method, Scorer};
    use crate::learn::metrics::Prf;

    fn prf(f1: f64) -> Prf {
        Prf {
            f1,
            ..Prf::default()
        }
    }

    fn cand(c: f64, f1: f64) -> Candidate {
        Candidate {
            hyper: BTreeMap::from([("c".to_owned(), c)]),
            validation_zero: prf(f1),
            validation_tuned: prf(f1),
            tuned_threshold: 0.0,
            train_time_s: 0.0,
            solver_iterations: 1,
            converged: true,
            duality_gap: None,
            ssvm: None,
            rotations: vec![],
            iterates: None,
        }
    }

    fn point(c: f64) -> OperatingPoint {
        OperatingPoint {
            rule: ThresholdRule::ValidationF1,
            hyper: BTreeMap::from([("c".to_owned(), c)]),
            threshold: 0.0,
            validation: prf(0.0),
            at_grid_edge: vec![],
            scorer: Scorer::Linear {
                raw: crate::learn::data::RawLinear { v: vec![], c: 0.0 },
                w_standardised: vec![],
                expand: None,
            },
        }
    }

    /// Select like the train stage does: the candidate with the best F1, ties to the first.
    fn choose(grid: &[f64], f1: impl Fn(f64) -> f64) -> (Vec<Candidate>, Vec<OperatingPoint>) {
        let cands: Vec<Candidate> = grid.iter().map(|&c| cand(c, f1(c))).collect();
        let mut best = 0;
        for (i, c) in cands.iter().enumerate() {
            if c.validation_tuned.f1 > cands[best].validation_tuned.f1 {
                best = i;
            }
        }
        let c = cands[best].hyper["c"];
        (cands, vec![point(c)])
    }

    /// Runs the stage's loop over `f1` (one fold): the grids of every round.
    fn rounds(p: &MethodParams, f1: impl Fn(f64) -> f64) -> (Vec<Vec<f64>>, Widener) {
        let mut w = Widener::new(p);
        let mut p = p.clone();
        let mut out = vec![];
        loop {
            let g = p.c_grid.clone().unwrap();
            out.push(g.clone());
            let (cands, points) = choose(&g, &f1);
            let folds = [FoldChoice {
                points: &points,
                primary: ThresholdRule::ValidationF1,
                candidates: &cands,
            }];
            match w.advance(&p, &folds) {
                Some(n) => p = n,
                None => return (out, w),
            }
        }
    }

    fn params(grid: &[f64], limit: u32) -> MethodParams {
        let mut p = MethodParams::new(Method::LinearSvmTuned);
        p.c_grid = Some(grid.to_vec());
        p.widen_grids = limit;
        p
    }

    #[test]
    fn an_edge_choice_widens_until_the_optimum_is_inside() {
        // Validation F1 peaks at C = 10: the grid [0.01, 0.1] grows upward to 1, 10, 100.
        let f1 = |c: f64| 1.0 - (c.log10() - 1.0).abs() / 10.0;
        let (grids, w) = rounds(&params(&[0.01, 0.1], 5), f1);
        assert_eq!(grids.last().unwrap(), &vec![0.01, 0.1, 1.0, 10.0, 100.0]);
        assert_eq!(grids.len(), 4);
        let rec = w
            .record(&params(&[0.01, 0.1, 1.0, 10.0, 100.0], 5))
            .unwrap();
        assert_eq!(rec.from["c"], vec![0.01, 0.1]);
        assert_eq!(rec.to["c"], vec![0.01, 0.1, 1.0, 10.0, 100.0]);
        assert_eq!(rec.rounds, 4);
        assert!(rec.stopped.is_empty(), "{rec:?}");
        assert!(rec.summary().contains("widened from [0.01, 0.1] to"));
        // Downward just as well, at the grid's own ratio.
        let f1 = |c: f64| 1.0 - (c.log10() + 4.0).abs() / 10.0;
        let (grids, _) = rounds(&params(&[0.01, 1.0], 5), f1);
        assert_eq!(grids.last().unwrap(), &vec![1e-6, 1e-4, 0.01, 1.0]);
    }

    #[test]
    fn an_interior_choice_trains_once_and_records_nothing() {
        let f1 = |c: f64| 1.0 - (c.log10() + 1.0).abs() / 10.0;
        let (grids, w) = rounds(&params(&[0.01, 0.1, 1.0], 2), f1);
        assert_eq!(grids.len(), 1);
        assert!(w.record(&params(&[0.01, 0.1, 1.0], 2)).is_none());
        // A grid of one value has no edge.
        let (grids, w) = rounds(&params(&[0.1], 2), |_| 0.5);
        assert_eq!(grids.len(), 1);
        assert!(w.record(&params(&[0.1], 2)).is_none());
    }

    #[test]
    fn a_flat_edge_or_the_limit_stops_it_and_says_so() {
        // Flat: every C scores alike, ties go to the first (the lowest). One widening, no
        // gain, stop.
        let (grids, w) = rounds(&params(&[0.01, 0.1], 3), |_| 0.3);
        assert_eq!(grids, vec![vec![0.01, 0.1], vec![0.001, 0.01, 0.1]]);
        let rec = w.record(&params(&[0.001, 0.01, 0.1], 3)).unwrap();
        assert_eq!(
            rec.stopped,
            vec!["c lowest: validation F1 no better at 0.001 than at 0.01"]
        );
        // Rising without end: the limit.
        let (grids, w) = rounds(&params(&[1.0, 10.0], 2), f64::ln);
        assert_eq!(grids.len(), 3);
        let rec = w.record(&params(&[1.0, 10.0, 100.0, 1000.0], 2)).unwrap();
        assert_eq!(
            rec.stopped,
            vec!["c highest: chosen at 1000 after 2 widenings (widen_grids = 2)"]
        );
        // widen_grids = 0: the choice stays where it is, and the record says so.
        let (grids, w) = rounds(&params(&[1.0, 10.0], 0), f64::ln);
        assert_eq!(grids.len(), 1);
        assert_eq!(
            w.record(&params(&[1.0, 10.0], 0)).unwrap().stopped,
            vec!["c highest: chosen at 10 after 0 widenings (widen_grids = 0)"]
        );
        // The parameter's bound.
        let (grids, w) = rounds(&params(&[1e10, 1e11], 4), f64::ln);
        assert_eq!(grids.last().unwrap(), &vec![1e10, 1e11, 1e12]);
        assert!(
            w.record(&params(&[1e10, 1e11, 1e12], 4)).unwrap().stopped[0]
                .contains("would leave (0, 1000000000000]")
        );
    }
}
