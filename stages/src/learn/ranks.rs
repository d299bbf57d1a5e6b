//! The ranks of one training (issue 20): a learner whose examples are split by scene over
//! several processes exchanges only what its exact single-process arithmetic needs, so that
//! every rank makes the same steps on the same numbers and the model comes out the same bytes
//! whatever the number of ranks.
//!
//! - **Scene order.** The scenes are dealt to the ranks in order (rank 0 the first ones), so
//!   the ranks' rows concatenated in rank order are the single process's rows, and a row's
//!   *global* id is its rank's offset plus its local id. Exchanged rows carry global ids, so
//!   ties break the same way everywhere.
//! - **Sums** are folds of per-scene partial sums in scene order ([`Net::fold`]): each scene's
//!   partial is computed whole on the rank that holds it (fixed chunks within the scene), and
//!   every rank adds all the partials in the same order. One process does the same, so the
//!   bits do not depend on how the scenes are dealt.
//! - **Selections** (the loss-augmented argmax's top negatives) gather each rank's candidates:
//!   the union of every rank's top K holds the global top K.
//! - **Sequential passes** (the zero plane's coordinate descent) run rank after rank, the
//!   vector they move passed along ([`Net::pass`]): the same steps in the same order as one
//!   process.
//!
//! [`Comm`] is the transport (the engine's, [`pipeline::ranks`]): [`Solo`] for one process,
//! [`Group`] for ranks that are threads of one process (tests, and checking that the bits
//! agree), and MPI where it is built in.

pub use pipeline::ranks::{Comm, Group, Member, Solo};

static SOLO: Solo = Solo;

/// A rank's place in one training: its transport and which global rows it holds.
#[derive(Clone, Copy)]
pub struct Net<'c> {
    comm: &'c dyn Comm,
    /// The global id of local row 0.
    offset: u32,
    /// Local rows.
    rows: u32,
}

impl std::fmt::Debug for Net<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Net")
            .field("rank", &self.comm.rank())
            .field("size", &self.comm.size())
            .field("offset", &self.offset)
            .field("rows", &self.rows)
            .finish()
    }
}

impl<'c> Net<'c> {
    /// One process holding every row (`rows` of them).
    pub fn solo(rows: usize) -> Net<'static> {
        Net {
            comm: &SOLO,
            offset: 0,
            rows: rows as u32,
        }
    }
    /// Rank `comm.rank()` holding global rows `offset .. offset + rows`.
    pub fn new(comm: &'c dyn Comm, offset: u32, rows: usize) -> Self {
        Self {
            comm,
            offset,
            rows: rows as u32,
        }
    }
    /// The same rows, exchanging with nobody: for a problem wholly on this rank.
    pub fn local(&self) -> Net<'static> {
        Net {
            comm: &SOLO,
            offset: self.offset,
            rows: self.rows,
        }
    }
    /// This rank.
    pub fn rank(&self) -> usize {
        self.comm.rank()
    }
    /// The number of ranks.
    pub fn size(&self) -> usize {
        self.comm.size()
    }
    /// Bytes this rank has sent so far.
    pub fn sent(&self) -> u64 {
        self.comm.sent()
    }
    /// The global id of local row `i`.
    #[inline]
    pub fn global(&self, i: u32) -> u32 {
        self.offset + i
    }
    /// The local id of global row `g`, if this rank holds it.
    #[inline]
    pub fn mine(&self, g: u32) -> Option<u32> {
        g.checked_sub(self.offset).filter(|&i| i < self.rows)
    }

    fn gather(&self, mine: Vec<u8>) -> Vec<Vec<u8>> {
        if self.size() == 1 {
            vec![mine]
        } else {
            self.comm.all_gather(&mine)
        }
    }

    /// Every rank's values, in rank order.
    pub fn f64s(&self, mine: &[f64]) -> Vec<Vec<f64>> {
        self.gather(f64_bytes(mine))
            .iter()
            .map(|b| bytes_f64(b))
            .collect()
    }

    /// Every rank's values, concatenated in rank order (this rank's alone, not copied, in one
    /// process).
    pub fn concat(&self, mine: Vec<f64>) -> Vec<f64> {
        if self.size() == 1 {
            mine
        } else {
            self.f64s(&mine).concat()
        }
    }

    /// [`Self::concat`] of flags.
    pub fn concat_bools(&self, mine: Vec<bool>) -> Vec<bool> {
        if self.size() == 1 {
            return mine;
        }
        let bytes: Vec<u8> = mine.iter().map(|b| u8::from(*b)).collect();
        self.gather(bytes)
            .iter()
            .flat_map(|b| b.iter().map(|x| *x == 1))
            .collect()
    }

    /// Σ of every rank's counts, elementwise.
    pub fn sum_counts(&self, mine: &[u64]) -> Vec<u64> {
        let bytes: Vec<u8> = mine.iter().flat_map(|c| c.to_le_bytes()).collect();
        let mut total = vec![0u64; mine.len()];
        for b in self.gather(bytes) {
            for (t, c) in total.iter_mut().zip(b.chunks_exact(8)) {
                *t += u64::from_le_bytes(c.try_into().expect("8 bytes"));
            }
        }
        total
    }

    /// The fold, from zeros, of every rank's partial sums (each `d` long, this rank's in
    /// `partials`) in rank order, then each rank's in the order given: with the scenes dealt in
    /// order and one partial per scene, the same sum whatever the number of ranks.
    pub fn fold(&self, partials: &[Vec<f64>], d: usize) -> Vec<f64> {
        let mut total = vec![0.0; d];
        let mut add = |p: &[f64]| {
            for (t, v) in total.iter_mut().zip(p) {
                *t += v;
            }
        };
        if self.size() == 1 {
            partials.iter().for_each(|p| add(p));
        } else {
            let flat: Vec<f64> = partials.iter().flatten().copied().collect();
            for theirs in self.f64s(&flat) {
                theirs.chunks_exact(d.max(1)).for_each(&mut add);
            }
        }
        total
    }

    /// [`Self::fold`] of scalars.
    pub fn fold1(&self, partials: &[f64]) -> f64 {
        let mut total = 0.0;
        for v in self.concat(partials.to_vec()) {
            total += v;
        }
        total
    }

    /// Every rank's `(score, local row)` candidates with global rows, in rank order; a rank
    /// with more than `keep` sends only its `keep` highest (score descending, then row). The
    /// flag says whether any rank left some out: then the list holds the global `keep` highest
    /// but not every candidate.
    pub fn top(&self, mut mine: Vec<(f64, u32)>, keep: usize) -> (Vec<(f64, u32)>, bool) {
        for c in &mut mine {
            c.1 = self.global(c.1);
        }
        if self.size() == 1 {
            return (mine, false);
        }
        let cut = mine.len() > keep;
        if cut {
            mine.select_nth_unstable_by(keep, desc);
            mine.truncate(keep);
        }
        let mut bytes = vec![u8::from(cut)];
        for (s, g) in &mine {
            bytes.extend(s.to_le_bytes());
            bytes.extend(g.to_le_bytes());
        }
        let mut any_cut = false;
        let mut out = Vec::new();
        for b in self.gather(bytes) {
            any_cut |= b[0] == 1;
            out.extend(b[1..].chunks_exact(12).map(|c| {
                (
                    f64::from_le_bytes(c[..8].try_into().expect("8 bytes")),
                    u32::from_le_bytes(c[8..].try_into().expect("4 bytes")),
                )
            }));
        }
        (out, any_cut)
    }

    /// Every rank's `(a, b, local row)` triples with global rows, in rank order.
    pub fn pairs(&self, mut mine: Vec<(f64, f64, u32)>) -> Vec<(f64, f64, u32)> {
        for c in &mut mine {
            c.2 = self.global(c.2);
        }
        if self.size() == 1 {
            return mine;
        }
        let mut bytes = Vec::with_capacity(20 * mine.len());
        for (a, b, g) in &mine {
            bytes.extend(a.to_le_bytes());
            bytes.extend(b.to_le_bytes());
            bytes.extend(g.to_le_bytes());
        }
        self.gather(bytes)
            .iter()
            .flat_map(|b| {
                b.chunks_exact(20).map(|c| {
                    (
                        f64::from_le_bytes(c[..8].try_into().expect("8 bytes")),
                        f64::from_le_bytes(c[8..16].try_into().expect("8 bytes")),
                        u32::from_le_bytes(c[16..].try_into().expect("4 bytes")),
                    )
                })
            })
            .collect()
    }

    /// Rank `from`'s `value` on every rank (the others' are ignored).
    pub fn pass(&self, value: &[f64], from: usize) -> Vec<f64> {
        if self.size() == 1 {
            return value.to_vec();
        }
        let mine = if self.rank() == from {
            f64_bytes(value)
        } else {
            Vec::new()
        };
        bytes_f64(&self.gather(mine)[from])
    }
}

/// Score descending, then row ascending: the argmax's order.
pub fn desc(a: &(f64, u32), b: &(f64, u32)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.1.cmp(&b.1))
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn bytes_f64(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect()
}

/// Scenes dealt to `ranks` ranks in order, each rank a run of whole scenes with about the
/// same number of rows: the first scene of each rank after the first (`rows[k]`: scene k's
/// rows). Every rank gets at least one scene when there are as many scenes as ranks.
pub fn deal(rows: &[usize], ranks: usize) -> Vec<std::ops::Range<usize>> {
    let ranks = ranks.max(1);
    let total: usize = rows.iter().sum();
    let mut out = Vec::with_capacity(ranks);
    let mut start = 0;
    let mut seen = 0usize;
    for r in 0..ranks {
        let left_ranks = ranks - r;
        let mut end = start;
        if r + 1 == ranks {
            end = rows.len();
        } else {
            // Up to this rank's share of the rows, leaving a scene for each later rank.
            let target = total * (r + 1) / ranks;
            while end < rows.len().saturating_sub(left_ranks - 1)
                && (end == start || seen + rows[end] / 2 < target)
            {
                seen += rows[end];
                end += 1;
            }
        }
        out.push(start..end);
        start = end;
    }
    out
}

/// Test fixtures shared by the solvers' rank tests.
#[cfg(test)]
pub(crate) mod fixture {
    use crate::learn::data::Matrix;

    /// Scenes of the given sizes over one sparse problem (4 dense, 30 sparse columns), labels
    /// from its first columns and noise above `cut` (none in the fourth scene), and two
    /// trainings: every scene but the third (every 5th row left out), every scene but the
    /// sixth.
    pub struct Scenes {
        /// Row bounds of the scenes (their sizes' running sums, from 0).
        pub bounds: Vec<usize>,
        pub m: Matrix,
        pub y: Vec<bool>,
        pub train_a: Vec<u32>,
        pub train_b: Vec<u32>,
    }

    /// One rank's share of [`Scenes`]: its rows `lo .. hi`, their matrix and labels, and the
    /// two trainings' rows there (local ids).
    pub struct Share<'a> {
        pub lo: usize,
        pub hi: usize,
        pub m: Matrix,
        pub y: &'a [bool],
        pub train_a: Vec<u32>,
        pub train_b: Vec<u32>,
    }

    impl Scenes {
        pub fn new(sizes: &[usize], seed: u64, cut: f64) -> Self {
            let n: usize = sizes.iter().sum();
            let m = crate::learn::affine::tests::sparse_problem(n, 4, 30, 5);
            let mut rng = crate::core::rng::Rng::new(seed);
            let bounds: Vec<usize> = std::iter::once(0)
                .chain(sizes.iter().scan(0, |a, s| {
                    *a += s;
                    Some(*a)
                }))
                .collect();
            let y: Vec<bool> = (0..n)
                .map(|i| {
                    let h = m.with_row(i, |r| r[0] + r[1] + 0.3 * r[5]);
                    !(bounds[3]..bounds[4]).contains(&i) && f64::from(h) + 0.7 * rng.normal() > cut
                })
                .collect();
            let train_a: Vec<u32> = (0..n as u32)
                .filter(|&i| !(bounds[2]..bounds[3]).contains(&(i as usize)) && i % 5 != 1)
                .collect();
            let train_b: Vec<u32> = (0..n as u32)
                .filter(|&i| !(bounds[5]..bounds[6]).contains(&(i as usize)))
                .collect();
            Self {
                bounds,
                m,
                y,
                train_a,
                train_b,
            }
        }

        /// The position ranges in `rows` (ids offset by `offset`) of scenes `scenes`.
        pub fn positions(
            &self,
            rows: &[u32],
            scenes: std::ops::Range<usize>,
            offset: usize,
        ) -> Vec<std::ops::Range<usize>> {
            scenes
                .map(|k| {
                    let at = |x: usize| rows.partition_point(|&i| (i as usize + offset) < x);
                    at(self.bounds[k])..at(self.bounds[k + 1])
                })
                .collect()
        }

        /// The share of a rank holding scenes `scenes`.
        pub fn share(&self, scenes: std::ops::Range<usize>) -> Share<'_> {
            let (lo, hi) = (self.bounds[scenes.start], self.bounds[scenes.end]);
            let local = |rows: &[u32]| -> Vec<u32> {
                rows.iter()
                    .filter(|&&i| (lo..hi).contains(&(i as usize)))
                    .map(|&i| i - lo as u32)
                    .collect()
            };
            Share {
                lo,
                hi,
                m: crate::learn::affine::tests::share(&self.m, lo..hi, 4, 30),
                y: &self.y[lo..hi],
                train_a: local(&self.train_a),
                train_b: local(&self.train_b),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn on_ranks<T: Send>(n: usize, f: impl Fn(&dyn Comm) -> T + Sync) -> Vec<T> {
        let members = Group::members(n);
        std::thread::scope(|s| {
            let hs: Vec<_> = members
                .iter()
                .map(|m| {
                    let f = &f;
                    s.spawn(move || f(m))
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        })
    }

    #[test]
    fn folds_counts_candidates_and_passes_agree_on_every_rank() {
        let out = on_ranks(3, |c| {
            let r = c.rank();
            let net = Net::new(c, 10 * r as u32, 10);
            let fold = net.fold(&[vec![r as f64, 1.0], vec![0.5, r as f64]], 2);
            let counts = net.sum_counts(&[r as u64, 1]);
            let (top, cut) = net.top(vec![(1.0, 0), (3.0, 1), (2.0, 2)], 2);
            let passed = net.pass(&[r as f64 + 0.25], 2);
            (fold, counts, top, cut, passed, net.mine(15), net.sent() > 0)
        });
        // What is gathered is the same on every rank (`mine` is each rank's own).
        for o in &out {
            assert_eq!(
                (&o.0, &o.1, &o.2, o.3, &o.4, o.6),
                (
                    &out[0].0, &out[0].1, &out[0].2, out[0].3, &out[0].4, out[0].6
                )
            );
        }
        let (fold, counts, top, cut, passed, _, sent) = &out[0];
        assert_eq!(
            fold,
            &vec![
                0.0 + 0.5 + 1.0 + 0.5 + 2.0 + 0.5,
                1.0 + 0.0 + 1.0 + 1.0 + 1.0 + 2.0
            ]
        );
        assert_eq!(counts, &vec![3, 3]);
        assert!(cut);
        let mut top = top.clone();
        top.sort_by(desc);
        assert_eq!(
            top,
            vec![
                (3.0, 1),
                (3.0, 11),
                (3.0, 21),
                (2.0, 2),
                (2.0, 12),
                (2.0, 22)
            ]
        );
        assert_eq!(passed, &vec![2.25]);
        assert!(sent);
        assert_eq!(out[1].5, Some(5));
        assert_eq!(out[0].5, None);
    }

    #[test]
    fn scenes_are_dealt_in_order_whole_and_balanced() {
        assert_eq!(deal(&[5, 5, 5, 5], 2), vec![0..2, 2..4]);
        assert_eq!(deal(&[5, 5, 5], 3), vec![0..1, 1..2, 2..3]);
        assert_eq!(deal(&[100, 1, 1, 1], 2), vec![0..1, 1..4]);
        assert_eq!(deal(&[1, 1, 1, 100], 2), vec![0..3, 3..4]);
        assert_eq!(deal(&[3, 3], 1), vec![0..2]);
        for (rows, n) in [(vec![7, 1, 9, 4, 4, 2, 8], 3), (vec![1; 12], 5)] {
            let d = deal(&rows, n);
            assert_eq!(d.len(), n);
            assert_eq!(d[0].start, 0);
            assert_eq!(d[n - 1].end, rows.len());
            assert!(
                d.windows(2)
                    .all(|w| w[0].end == w[1].start && !w[0].is_empty())
            );
        }
    }
}
