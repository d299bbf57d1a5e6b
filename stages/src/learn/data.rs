//! The training data: one [`Matrix`] per affordance (every scene's poses of that skeleton,
//! scenes in id order; distances and collisions dense, normal values sparse as the shards
//! store them; in memory up to a stage's budget, the rest in a spill file — see [`SpillTo`],
//! [`spill_for`]), label vectors, fold row sets, standardisation, and the deterministic
//! parallel kernels the learners share (scoring, row sums).
//!
//! Kernels split rows into fixed chunks of [`CHUNK`] rows and reduce the per-chunk partial sums
//! in chunk order, so every result is bit-identical whatever the thread count. The linear
//! kernels (scores, row sums) read a sparse row's stored values only and still give the dense
//! row's bits (see [`RawLinear::score_parts`]); the ones in the standardised space read rows
//! dense.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, AsArray, FixedSizeListArray};
use arrow::datatypes::{DataType, Float32Type, Int8Type, UInt8Type, UInt16Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pipeline::StageError;

use crate::core::formats::features::{features_meta, open_shard, shard_files};

/// Rows per chunk of the parallel kernels.
pub const CHUNK: usize = 4096;

/// Σ over positions 0..n in fixed chunks of [`CHUNK`], the chunks' sums added in order, so the
/// bits do not depend on the thread count.
pub fn chunked_total(n: usize, f: impl Fn(std::ops::Range<usize>) -> f64 + Sync) -> f64 {
    let starts: Vec<usize> = (0..n).step_by(CHUNK).collect();
    let parts: Vec<f64> = starts
        .par_iter()
        .map(|&a| f(a..(a + CHUNK).min(n)))
        .collect();
    parts.iter().sum()
}

/// A feature matrix: each row's leading columns dense (f32, row-major) and, for the feature
/// shards' normal values, the trailing columns sparse (the non-zero int8 values, each read as
/// v / 127, with their column offsets) — the layout the shards store, so memory per row is
/// what the pose's non-zero values take, not 4 bytes per column. Rows are read whole and dense
/// through [`Matrix::with_row`], or as stored through [`Matrix::with_parts`]: every value
/// equals the dense f32 the shards decode to, so models come out the same bytes whichever
/// layout holds them.
///
/// **Out of core.** A matrix built with a [`SpillTo`] keeps its first rows in memory up to the
/// limit and writes the rest to a file in the scratch directory (the same values, each row's
/// dense f32 then its sparse columns and values, rows back to back), read back with
/// positioned reads — a block of rows at a time when a thread reads forward, one row when it
/// jumps — into a per-thread buffer; of the rows on disk only their offsets (8 B per row) stay
/// in memory. The values read are the same bits, so every model, score and metric is the same
/// bytes in or out of core; the operating system's page cache holds what fits of the file.
#[derive(Debug, Clone, Default)]
pub struct Matrix {
    /// Rows.
    pub n: usize,
    /// Columns.
    pub d: usize,
    /// Dense leading columns per row.
    dd: usize,
    /// Rows `0..mem` are in memory (`dense`, `index`, `value`).
    mem: usize,
    /// Rows `mem..disk_end` are in `disk`; rows `disk_end..n` wait in `pending` to go there.
    disk_end: usize,
    /// The dense values of rows `0..mem`, row-major.
    dense: Vec<f32>,
    /// Sparse entry offsets of every row (n + 1 of them; empty when no column is sparse).
    start: Vec<u64>,
    /// Column of each stored value of rows `0..mem`, counted from `dd`.
    index: Vec<u16>,
    /// The stored values of rows `0..mem`, × 127.
    value: Vec<i8>,
    /// The file holding rows `mem..disk_end`.
    disk: Option<Arc<Disk>>,
    /// Rows built past the memory limit, not yet written.
    pending: Pending,
    /// While building: where rows go past the limit.
    spill: Option<SpillTo>,
    /// While building: the limit was reached, new rows go to disk.
    spilling: bool,
}

/// Rows waiting to be appended to the spill file.
#[derive(Debug, Clone, Default)]
struct Pending {
    dense: Vec<f32>,
    index: Vec<u16>,
    value: Vec<i8>,
}

/// Where a matrix being built keeps its rows once they take more memory than `limit` bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpillTo {
    /// Directory of the spill file (a stage's [`pipeline::StageCtx::scratch_dir`]).
    pub dir: PathBuf,
    /// Bytes of row values held in memory; the rows after go to disk.
    pub limit: usize,
}

/// A matrix's rows on disk; the file is removed when the last handle drops.
#[derive(Debug)]
struct Disk {
    file: File,
    path: PathBuf,
    /// Identifies the file in the per-thread read buffers.
    id: u64,
    /// Bytes written.
    len: u64,
}

impl Drop for Disk {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Rows buffered before they are appended to the spill file.
const FLUSH_BYTES: usize = 8 << 20;
/// Bytes a forward read fetches at once.
const READ_BYTES: u64 = 1 << 20;

static DISK_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

/// One thread's last read from a spill file.
#[derive(Default)]
struct Block {
    id: u64,
    rows: std::ops::Range<usize>,
    /// File offset of `rows.start`.
    base: u64,
    bytes: Vec<u8>,
    /// The last row read.
    last: usize,
}

thread_local! {
    /// Scratch row for [`Matrix::with_row`] on a sparse matrix, one per thread.
    static ROW: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// Rows read from a spill file, one block per thread.
    static BLOCK: std::cell::RefCell<Block> = std::cell::RefCell::new(Block::default());
    /// A spilled row's parts for [`Matrix::with_parts`], one per thread.
    static PARTS: std::cell::RefCell<(Vec<f32>, Vec<u16>, Vec<i8>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
}

/// Where row `i` of a matrix is.
enum At {
    /// In memory, at dense row `k` with sparse entries `e`.
    Memory(usize, std::ops::Range<usize>),
    /// In the spill file.
    Disk,
    /// Pending, at dense row `k` with entries `e` of the pending buffers.
    Pending(usize, std::ops::Range<usize>),
}

impl Matrix {
    /// A dense matrix of `n` rows of `d` values, row-major.
    pub fn dense(n: usize, d: usize, x: Vec<f32>) -> Self {
        assert_eq!(x.len(), n * d, "dense matrix of {n} × {d} needs n·d values");
        Self {
            n,
            d,
            dd: d,
            mem: n,
            disk_end: n,
            dense: x,
            ..Self::default()
        }
    }
    /// An empty matrix of `dd` dense then `sd` sparse (int8 / 127) columns, to fill with
    /// `push_row` (the shard reader does), the rows past `spill`'s limit going to disk.
    pub(crate) fn with_sparse_tail(dd: usize, sd: usize, spill: Option<SpillTo>) -> Self {
        Self {
            n: 0,
            d: dd + sd,
            dd,
            start: if sd > 0 { vec![0] } else { vec![] },
            spill,
            ..Self::default()
        }
    }
    /// Append a row: `dense` (the dense columns) and the sparse columns' (offset, value × 127)
    /// pairs.
    ///
    /// # Errors
    /// When the rows go to disk and the spill file cannot be written.
    pub(crate) fn push_row(
        &mut self,
        dense: impl IntoIterator<Item = f32>,
        sparse: impl IntoIterator<Item = (u16, i8)>,
    ) -> Result<(), StageError> {
        let sparse_tail = !self.start.is_empty();
        let entries = self.start.last().copied().unwrap_or(0);
        let (d, j, v) = if self.spilling {
            let p = &mut self.pending;
            (&mut p.dense, &mut p.index, &mut p.value)
        } else {
            (&mut self.dense, &mut self.index, &mut self.value)
        };
        let before = d.len();
        d.extend(dense);
        debug_assert_eq!(d.len() - before, self.dd);
        if sparse_tail {
            let k = j.len();
            for (c, x) in sparse {
                j.push(c);
                v.push(x);
            }
            self.start.push(entries + (j.len() - k) as u64);
        }
        self.n += 1;
        if self.spilling {
            let p = &self.pending;
            if p.dense.len() * 4 + p.index.len() * 3 > FLUSH_BYTES {
                self.flush()?;
            }
        } else {
            self.mem = self.n;
            self.disk_end = self.n;
            if let Some(sp) = &self.spill
                && self.dense.len() * 4 + self.index.len() * 3 > sp.limit
            {
                self.spilling = true;
            }
        }
        Ok(())
    }
    /// Finish building: rows still pending are written to the spill file.
    ///
    /// # Errors
    /// When the spill file cannot be written.
    pub(crate) fn finish(&mut self) -> Result<(), StageError> {
        if self.disk_end < self.n {
            self.flush()?;
        }
        self.pending = Pending::default();
        self.spill = None;
        self.spilling = false;
        Ok(())
    }
    /// File offset of row `r` (of `mem..=disk_end`).
    fn offset(&self, r: usize) -> u64 {
        let sparse = match (self.start.get(r), self.start.get(self.mem)) {
            (Some(a), Some(b)) => a - b,
            _ => 0,
        };
        ((r - self.mem) * self.dd * 4) as u64 + sparse * 3
    }
    /// Append the pending rows to the spill file (made on the first call).
    fn flush(&mut self) -> Result<(), StageError> {
        use std::os::unix::fs::FileExt;
        let Some(sp) = &self.spill else {
            return Ok(());
        };
        if self.disk.is_none() {
            std::fs::create_dir_all(&sp.dir)
                .map_err(|e| StageError::io("create directory", &sp.dir, e))?;
            let id = DISK_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let path = sp
                .dir
                .join(format!("matrix-{}-{id}.rows", std::process::id()));
            let file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create_new(true)
                .open(&path)
                .map_err(|e| StageError::io("create", &path, e))?;
            self.disk = Some(Arc::new(Disk {
                file,
                path,
                id,
                len: 0,
            }));
        }
        let p = &self.pending;
        let mut bytes = Vec::with_capacity(p.dense.len() * 4 + p.index.len() * 3);
        let base = self.start.get(self.disk_end).copied().unwrap_or(0);
        for r in self.disk_end..self.n {
            let k = r - self.disk_end;
            for v in &p.dense[k * self.dd..(k + 1) * self.dd] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            if !self.start.is_empty() {
                let e = (self.start[r] - base) as usize..(self.start[r + 1] - base) as usize;
                for j in &p.index[e.clone()] {
                    bytes.extend_from_slice(&j.to_le_bytes());
                }
                bytes.extend(p.value[e].iter().map(|v| v.to_le_bytes()[0]));
            }
        }
        let disk = Arc::get_mut(self.disk.as_mut().expect("made above"))
            .expect("a matrix being built is not shared");
        disk.file
            .write_all_at(&bytes, disk.len)
            .map_err(|e| StageError::io("write", &disk.path, e))?;
        disk.len += bytes.len() as u64;
        self.disk_end = self.n;
        self.pending.dense.clear();
        self.pending.index.clear();
        self.pending.value.clear();
        Ok(())
    }
    /// Where row `i` is.
    #[inline]
    fn at(&self, i: usize) -> At {
        let entries = |k0: usize| {
            if self.start.is_empty() {
                0..0
            } else {
                let b = self.start[k0];
                (self.start[i] - b) as usize..(self.start[i + 1] - b) as usize
            }
        };
        if i < self.mem {
            At::Memory(i, entries(0))
        } else if i < self.disk_end {
            At::Disk
        } else {
            At::Pending(i - self.disk_end, entries(self.disk_end))
        }
    }
    /// Whether some columns are held sparse.
    pub fn is_sparse(&self) -> bool {
        !self.start.is_empty()
    }
    /// Whether some rows are on disk.
    pub fn is_on_disk(&self) -> bool {
        self.disk.is_some()
    }
    /// Bytes the values take in memory (the row offsets included).
    pub fn bytes(&self) -> usize {
        let p = &self.pending;
        (self.dense.len() + p.dense.len()) * 4
            + (self.index.len() + p.index.len()) * 3
            + self.start.len() * 8
    }
    /// Bytes of the spill file (0 in memory).
    pub fn disk_bytes(&self) -> u64 {
        self.disk.as_ref().map_or(0, |d| d.len)
    }
    /// Run `f` on row `i`, dense (`d` values).
    #[inline]
    pub fn with_row<R>(&self, i: usize, f: impl FnOnce(&[f32]) -> R) -> R {
        if self.start.is_empty() && i < self.mem {
            return f(&self.dense[i * self.dd..(i + 1) * self.dd]);
        }
        ROW.with(|cell| match cell.try_borrow_mut() {
            Ok(mut buf) => {
                self.fill_row(i, &mut buf);
                f(&buf)
            }
            // A row read while another is held on this thread: a buffer of its own.
            Err(_) => {
                let mut buf = Vec::new();
                self.fill_row(i, &mut buf);
                f(&buf)
            }
        })
    }
    /// Run `f` on row `i` as stored: its dense leading values, and its sparse columns'
    /// offsets (from the first sparse column, ascending) and values × 127 — every column the
    /// dense row has non-zero is in one or the other. Kernels that are sums over the columns
    /// skip the zeros this way and get the dense row's bits (see [`RawLinear::score_parts`]).
    #[inline]
    pub fn with_parts<R>(&self, i: usize, f: impl FnOnce(&[f32], &[u16], &[i8]) -> R) -> R {
        let dd = self.dd;
        match self.at(i) {
            At::Memory(k, e) => f(
                &self.dense[k * dd..(k + 1) * dd],
                &self.index[e.clone()],
                &self.value[e],
            ),
            At::Pending(k, e) => {
                let p = &self.pending;
                f(
                    &p.dense[k * dd..(k + 1) * dd],
                    &p.index[e.clone()],
                    &p.value[e],
                )
            }
            At::Disk => PARTS.with(|cell| match cell.try_borrow_mut() {
                Ok(mut p) => {
                    let (h, j, v) = &mut *p;
                    self.parts_from_disk(i, h, j, v);
                    f(h, j, v)
                }
                Err(_) => {
                    let (mut h, mut j, mut v) = (Vec::new(), Vec::new(), Vec::new());
                    self.parts_from_disk(i, &mut h, &mut j, &mut v);
                    f(&h, &j, &v)
                }
            }),
        }
    }
    /// Row `i`'s parts from the spill file.
    fn parts_from_disk(
        &self,
        i: usize,
        head: &mut Vec<f32>,
        idx: &mut Vec<u16>,
        val: &mut Vec<i8>,
    ) {
        head.clear();
        idx.clear();
        val.clear();
        self.read_disk_row(i, |dense, sidx, sval| {
            head.extend(
                dense
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
            idx.extend(
                sidx.chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]])),
            );
            val.extend(sval.iter().map(|v| i8::from_le_bytes([*v])));
        });
    }
    /// Row `i`, dense, into `buf`.
    fn fill_row(&self, i: usize, buf: &mut Vec<f32>) {
        buf.clear();
        self.with_parts(i, |head, idx, val| {
            buf.extend_from_slice(head);
            buf.resize(self.d, 0.0);
            let tail = &mut buf[self.dd..];
            for (j, v) in idx.iter().zip(val) {
                tail[usize::from(*j)] = f32::from(*v) / 127.0;
            }
        });
    }
    /// `f` on row `i`'s bytes in the spill file (dense values, sparse columns, sparse values),
    /// from this thread's block, else after a read — of the rows from `i` on (about
    /// [`READ_BYTES`]) when the thread reads forward, of row `i` alone when it jumps.
    fn read_disk_row(&self, i: usize, f: impl FnOnce(&[u8], &[u8], &[u8])) {
        use std::os::unix::fs::FileExt;
        let disk = self.disk.as_ref().expect("rows on disk have a file");
        BLOCK.with(|cell| {
            let mut b = cell.borrow_mut();
            if b.id != disk.id || !b.rows.contains(&i) {
                let forward = b.id == disk.id && i > b.last && i - b.last <= 64;
                let end = if forward {
                    let on_disk = (self.disk_end - self.mem).max(1) as u64;
                    let per_row = (disk.len / on_disk).max(1);
                    (i + (READ_BYTES / per_row).max(1) as usize).min(self.disk_end)
                } else {
                    i + 1
                };
                let (from, to) = (self.offset(i), self.offset(end));
                // Nothing cached until the read succeeds.
                b.rows = 0..0;
                b.bytes.resize((to - from) as usize, 0);
                if let Err(e) = disk.file.read_exact_at(&mut b.bytes, from) {
                    drop(b);
                    pipeline::IoAbort::raise(format!(
                        "reading rows {i}..{end} back from the spill file {} failed: {e} (the \
                         job's scratch directory is under the store's staging directory: check \
                         that disk, or give the run more memory with --memory-mb / [resources] \
                         memory_mb so fewer rows are spilled)",
                        disk.path.display()
                    ));
                }
                b.id = disk.id;
                b.rows = i..end;
                b.base = from;
            }
            b.last = i;
            let at = (self.offset(i) - b.base) as usize;
            let nnz = if self.start.is_empty() {
                0
            } else {
                (self.start[i + 1] - self.start[i]) as usize
            };
            let bytes = &b.bytes[at..at + self.dd * 4 + nnz * 3];
            let (dense, rest) = bytes.split_at(self.dd * 4);
            let (idx, val) = rest.split_at(nnz * 2);
            f(dense, idx, val);
        });
    }
    /// A matrix from rows (tests, small problems).
    pub fn from_rows(rows: &[Vec<f32>]) -> Self {
        let d = rows.first().map_or(0, Vec::len);
        let mut x = Vec::with_capacity(rows.len() * d);
        for r in rows {
            assert_eq!(r.len(), d, "ragged rows");
            x.extend_from_slice(r);
        }
        Self::dense(rows.len(), d, x)
    }
}

/// One affordance's examples: features, labels and the scene each row came from.
#[derive(Debug, Clone, Default)]
pub struct Examples {
    /// Feature names, one per column.
    pub names: Vec<String>,
    /// The features.
    pub m: Matrix,
    /// Labels, one per row.
    pub y: Vec<bool>,
    /// Scene id → row range, in scene-id order.
    pub scenes: BTreeMap<String, std::ops::Range<usize>>,
}

impl Examples {
    /// Rows of the given scenes, ascending.
    pub fn rows_of(&self, scenes: &[String]) -> Vec<u32> {
        let mut out = Vec::new();
        for s in scenes {
            if let Some(r) = self.scenes.get(s) {
                out.extend(r.clone().map(|i| i as u32));
            }
        }
        out.sort_unstable();
        out
    }
    /// The positions in `rows` (ascending) of `scene`'s rows, one range since a scene's rows
    /// are one range of the matrix (empty for a scene it lacks).
    pub fn positions_of(&self, scene: &str, rows: &[u32]) -> std::ops::Range<usize> {
        let r = self.scenes.get(scene).cloned().unwrap_or(0..0);
        let at = |x: usize| rows.partition_point(|&i| (i as usize) < x);
        at(r.start)..at(r.end)
    }
    /// (positives, negatives) among `rows`.
    pub fn counts(&self, rows: &[u32]) -> (usize, usize) {
        let p = rows.iter().filter(|&&i| self.y[i as usize]).count();
        (p, rows.len() - p)
    }
    /// [`Self::counts`] over every rank (`rows` this rank's; see [`super::ranks`]).
    pub fn counts_over(&self, net: super::ranks::Net<'_>, rows: &[u32]) -> (usize, usize) {
        let (p, n) = self.counts(rows);
        let c = net.sum_counts(&[p as u64, n as u64]);
        (c[0] as usize, c[1] as usize)
    }
}

/// `rows` split into (positives, negatives) by the labels `y`, each in the order given.
pub fn split_by_label(y: &[bool], rows: &[u32]) -> (Vec<u32>, Vec<u32>) {
    rows.iter().copied().partition(|&i| y[i as usize])
}

/// Feature standardisation fitted on training rows: z_j = (x_j − mean_j) · inv_std_j; constant
/// features (std < 1e-9) get inv_std = 0 and so drop out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Standardiser {
    /// Column means.
    pub mean: Vec<f64>,
    /// 1 / column standard deviations (0 for constant columns).
    pub inv_std: Vec<f64>,
}

impl Standardiser {
    /// Fit on `rows` of `m` (two deterministic passes in f64), the rows as one scene.
    pub fn fit(m: &Matrix, rows: &[u32]) -> Self {
        Self::fit_on(
            super::ranks::Net::solo(m.n),
            m,
            rows,
            std::slice::from_ref(&(0..rows.len())),
        )
    }
    /// [`Self::fit`] with every sum taken per scene and the scenes' partial sums folded in
    /// scene order over every rank ([`super::ranks`]): the same bits however the scenes are
    /// dealt. `rows` are this rank's, `scenes` their scenes' position ranges in `rows` (in
    /// order, covering it).
    pub fn fit_on(
        net: super::ranks::Net<'_>,
        m: &Matrix,
        rows: &[u32],
        scenes: &[std::ops::Range<usize>],
    ) -> Self {
        let d = m.d;
        let n = net.sum_counts(&[rows.len() as u64])[0].max(1) as f64;
        let segs: Vec<&[u32]> = scenes
            .iter()
            .filter(|r| !r.is_empty())
            .map(|r| &rows[r.clone()])
            .collect();
        let sums: Vec<Vec<f64>> = segs.iter().map(|r| row_sum(m, r)).collect();
        let mean: Vec<f64> = net.fold(&sums, d).iter().map(|s| s / n).collect();
        let sq: Vec<Vec<f64>> = segs
            .iter()
            .map(|r| {
                chunked_sum(r, d, |i, acc| {
                    m.with_row(i, |r| {
                        for ((a, v), mu) in acc.iter_mut().zip(r).zip(&mean) {
                            let e = f64::from(*v) - mu;
                            *a += e * e;
                        }
                    });
                })
            })
            .collect();
        let inv_std = net
            .fold(&sq, d)
            .iter()
            .map(|s| {
                let sd = (s / n).sqrt();
                if sd < 1e-9 { 0.0 } else { 1.0 / sd }
            })
            .collect();
        Self { mean, inv_std }
    }
    /// The identity (no scaling).
    pub fn identity(d: usize) -> Self {
        Self {
            mean: vec![0.0; d],
            inv_std: vec![1.0; d],
        }
    }
    /// Standardise one row into `out` (d values) and append the bias feature 1.
    #[inline]
    pub fn z_into(&self, row: &[f32], out: &mut [f64]) {
        let d = row.len();
        for j in 0..d {
            out[j] = (f64::from(row[j]) - self.mean[j]) * self.inv_std[j];
        }
        out[d] = 1.0;
    }
}

/// A linear scorer on raw features: s(x) = c + Σ v_j x_j, equivalent to w·z(x) in the
/// standardised space with the bias feature last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RawLinear {
    /// Raw-space weights.
    pub v: Vec<f64>,
    /// Raw-space offset.
    pub c: f64,
}

impl RawLinear {
    /// From standardised-space weights `w` (d + 1 values, bias last).
    pub fn from_standardised(w: &[f64], st: &Standardiser) -> Self {
        let d = st.mean.len();
        let v: Vec<f64> = (0..d).map(|j| w[j] * st.inv_std[j]).collect();
        let c = w[d] - v.iter().zip(&st.mean).map(|(a, b)| a * b).sum::<f64>();
        Self { v, c }
    }
    /// The same model in `st`'s standardised space (d + 1 values, bias last); the inverse of
    /// [`Self::from_standardised`] (a feature constant under `st` gets weight 0, its part of the
    /// score being constant too).
    pub fn to_standardised(&self, st: &Standardiser) -> Vec<f64> {
        let mut w: Vec<f64> = self
            .v
            .iter()
            .zip(&st.inv_std)
            .map(|(v, s)| if *s > 0.0 { v / s } else { 0.0 })
            .collect();
        w.push(self.c + self.v.iter().zip(&st.mean).map(|(a, b)| a * b).sum::<f64>());
        w
    }
    /// The score of one row.
    #[inline]
    pub fn score(&self, row: &[f32]) -> f64 {
        let mut s = [0.0f64; 4];
        let mut chunks = row.chunks_exact(4);
        let mut vs = self.v.chunks_exact(4);
        for (r, v) in (&mut chunks).zip(&mut vs) {
            s[0] += f64::from(r[0]) * v[0];
            s[1] += f64::from(r[1]) * v[1];
            s[2] += f64::from(r[2]) * v[2];
            s[3] += f64::from(r[3]) * v[3];
        }
        let mut t = (s[0] + s[1]) + (s[2] + s[3]);
        for (r, v) in chunks.remainder().iter().zip(vs.remainder()) {
            t += f64::from(*r) * v;
        }
        self.c + t
    }
    /// The score of a row given as [`Matrix::with_parts`] gives it: the same bits as
    /// [`Self::score`] on the dense row. Each column's product goes to the accumulator and in
    /// the order the dense loop gives it (lane j mod 4 below the last multiple of 4, then the
    /// remainder in column order); the columns left out are exact zeros, whose products (±0)
    /// leave a sum unchanged, since a sum that starts at +0 never becomes −0.
    #[inline]
    pub fn score_parts(&self, head: &[f32], idx: &[u16], val: &[i8]) -> f64 {
        let d = self.v.len();
        let q = d - d % 4;
        let dd = head.len();
        let mut s = [0.0f64; 4];
        let mut rest = [(0usize, 0.0f32); 3];
        let mut nrest = 0;
        for (j, x) in head.iter().enumerate() {
            if j < q {
                s[j % 4] += f64::from(*x) * self.v[j];
            } else {
                rest[nrest] = (j, *x);
                nrest += 1;
            }
        }
        for (o, v) in idx.iter().zip(val) {
            let j = dd + usize::from(*o);
            let x = f32::from(*v) / 127.0;
            if j < q {
                s[j % 4] += f64::from(x) * self.v[j];
            } else {
                rest[nrest] = (j, x);
                nrest += 1;
            }
        }
        let mut t = (s[0] + s[1]) + (s[2] + s[3]);
        for &(j, x) in &rest[..nrest] {
            t += f64::from(x) * self.v[j];
        }
        self.c + t
    }
    /// Scores of `rows` of a raw matrix, each row expanded by `plan` first.
    pub fn scores_expanded(&self, plan: &HatPlan, m: &Matrix, rows: &[u32]) -> Vec<f64> {
        let mut out = vec![0.0; rows.len()];
        out.par_chunks_mut(CHUNK)
            .zip(rows.par_chunks(CHUNK))
            .for_each(|(o, r)| {
                let mut buf = vec![0.0f32; plan.width()];
                for (s, &i) in o.iter_mut().zip(r) {
                    m.with_row(i as usize, |r| plan.expand_into(r, &mut buf));
                    *s = self.score(&buf);
                }
            });
        out
    }
    /// The scores of several models, each on its own rows (ascending), in one pass over the
    /// union of those rows: each row is read once — from memory or the spill file — and scored
    /// by every model whose rows hold it. Each model's scores are the bits [`Self::scores`]
    /// gives (every score is one row's own sum).
    pub fn scores_many(m: &Matrix, models: &[(&RawLinear, &[u32])]) -> Vec<Vec<f64>> {
        debug_assert!(
            models
                .iter()
                .all(|(_, r)| r.windows(2).all(|w| w[0] < w[1])),
            "rows ascend"
        );
        let mut out: Vec<Vec<f64>> = models.iter().map(|(_, r)| vec![0.0; r.len()]).collect();
        // Blocks of CHUNK row numbers; each model's positions in a block by binary search.
        let blocks = m.n.div_ceil(CHUNK);
        let at = |rows: &[u32], b: usize| rows.partition_point(|&i| (i as usize) < b * CHUNK);
        let mut pieces: Vec<Vec<&mut [f64]>> = (0..blocks).map(|_| Vec::new()).collect();
        let mut starts: Vec<Vec<usize>> = vec![Vec::with_capacity(models.len()); blocks];
        for (o, (_, rows)) in out.iter_mut().zip(models) {
            let mut rest: &mut [f64] = o;
            for (b, piece) in pieces.iter_mut().enumerate() {
                let (from, to) = (at(rows, b), at(rows, b + 1));
                let (head, tail) = std::mem::take(&mut rest).split_at_mut(to - from);
                piece.push(head);
                starts[b].push(from);
                rest = tail;
            }
        }
        pieces
            .into_par_iter()
            .zip(starts)
            .for_each(|(mut piece, start)| {
                // Per model, how many of its rows in this block are scored.
                let mut k = vec![0usize; models.len()];
                let row_of = |j: usize, k: usize| models[j].1[start[j] + k];
                // The lowest row a model has left in this block, until none has any.
                while let Some(row) = (0..models.len())
                    .filter(|&j| k[j] < piece[j].len())
                    .map(|j| row_of(j, k[j]))
                    .min()
                {
                    let mut each = |f: &dyn Fn(&RawLinear) -> f64| {
                        for (j, p) in piece.iter_mut().enumerate() {
                            if k[j] < p.len() && row_of(j, k[j]) == row {
                                p[k[j]] = f(models[j].0);
                                k[j] += 1;
                            }
                        }
                    };
                    if m.is_sparse() {
                        m.with_parts(row as usize, |h, ix, v| {
                            each(&|w: &RawLinear| w.score_parts(h, ix, v));
                        });
                    } else {
                        m.with_row(row as usize, |r| each(&|w: &RawLinear| w.score(r)));
                    }
                }
            });
        out
    }
    /// One lockstep round's shared pass ([`Self::scores_many`]): the models `asks` (each with
    /// its path's index) scored on their paths' rows (`rows_of(path)`), each with its share
    /// of the pass's seconds (its rows over all rows scored), in the order of `asks`.
    pub fn score_round<'r>(
        m: &Matrix,
        asks: &[(usize, RawLinear)],
        rows_of: impl Fn(usize) -> &'r [u32],
    ) -> Vec<(Vec<f64>, f64)> {
        let t = std::time::Instant::now();
        let models: Vec<(&RawLinear, &[u32])> =
            asks.iter().map(|(k, r)| (r, rows_of(*k))).collect();
        let scores = Self::scores_many(m, &models);
        let secs = t.elapsed().as_secs_f64();
        let total = models.iter().map(|x| x.1.len()).sum::<usize>().max(1) as f64;
        scores
            .into_iter()
            .zip(&models)
            .map(|(s, (_, rows))| (s, secs * rows.len() as f64 / total))
            .collect()
    }
    /// Scores of `rows`, in parallel (each score is computed by one thread, so the result does
    /// not depend on the thread count).
    pub fn scores(&self, m: &Matrix, rows: &[u32]) -> Vec<f64> {
        let mut out = vec![0.0; rows.len()];
        out.par_chunks_mut(CHUNK)
            .zip(rows.par_chunks(CHUNK))
            .for_each(|(o, r)| {
                for (s, &i) in o.iter_mut().zip(r) {
                    *s = if m.is_sparse() {
                        m.with_parts(i as usize, |h, j, v| self.score_parts(h, j, v))
                    } else {
                        m.with_row(i as usize, |r| self.score(r))
                    };
                }
            });
        out
    }
}

/// An expansion of the distance features into a piecewise-linear (hat) basis at fixed knots,
/// applied in learning only (the shards are untouched): for each `dist_<joint>` column d and
/// knots c₀ < … < c_{K−1}, K columns `hat_<joint>_<k>` with hat_k(d) the linear interpolation
/// weight of knot k (1 at c_k, falling linearly to 0 at its neighbours; hat₀ = 1 below c₀ and
/// hat_{K−1} = 1 above c_{K−1}). A linear model on them is any continuous piecewise-linear
/// function of each distance — "hip a few centimetres above a seat" is not monotone in the
/// distance, which a linear score on the raw distance cannot express — and the model stays
/// linear, so the S-SVM's argmax stays exact. The raw columns are kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HatExpansion {
    /// The knots, metres, strictly increasing.
    pub distance_knots_m: Vec<f64>,
}

/// A [`HatExpansion`] resolved against a feature layout: which raw columns it expands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HatPlan {
    /// The knots.
    pub knots: Vec<f64>,
    /// Raw columns expanded (the `dist_*` columns), in order.
    pub columns: Vec<usize>,
    /// Raw column count.
    pub raw_d: usize,
}

impl HatExpansion {
    /// Check the knots.
    ///
    /// # Errors
    /// A message naming the problem.
    pub fn validate(&self) -> Result<(), String> {
        let k = &self.distance_knots_m;
        if k.len() < 2 || k.len() > 64 {
            return Err(format!("needs 2 to 64 knots, has {}", k.len()));
        }
        if k.iter().any(|v| !v.is_finite()) || k.windows(2).any(|w| w[1] <= w[0]) {
            return Err("knots must be finite and strictly increasing".into());
        }
        Ok(())
    }
    /// The plan for feature columns `names`, and the expanded column names.
    pub fn plan(&self, names: &[String]) -> (HatPlan, Vec<String>) {
        let columns: Vec<usize> = (0..names.len())
            .filter(|&j| names[j].starts_with("dist_"))
            .collect();
        let mut out = names.to_vec();
        for &j in &columns {
            let joint = &names[j]["dist_".len()..];
            for k in 0..self.distance_knots_m.len() {
                out.push(format!("hat_{joint}_{k}"));
            }
        }
        (
            HatPlan {
                knots: self.distance_knots_m.clone(),
                columns,
                raw_d: names.len(),
            },
            out,
        )
    }
}

impl HatPlan {
    /// Expanded width.
    pub fn width(&self) -> usize {
        self.raw_d + self.columns.len() * self.knots.len()
    }
    /// Write the expanded row of `raw` into `out` (`width()` values).
    pub fn expand_into(&self, raw: &[f32], out: &mut [f32]) {
        out[..self.raw_d].copy_from_slice(raw);
        let k = self.knots.len();
        let tail = &mut out[self.raw_d..];
        tail.fill(0.0);
        for (c, &j) in self.columns.iter().enumerate() {
            let d = f64::from(raw[j]);
            let h = &mut tail[c * k..(c + 1) * k];
            let kn = &self.knots;
            if d <= kn[0] {
                h[0] = 1.0;
            } else if d >= kn[k - 1] {
                h[k - 1] = 1.0;
            } else {
                // The interval [c_i, c_{i+1}) holding d.
                let i = kn.partition_point(|c| *c <= d) - 1;
                let t = (d - kn[i]) / (kn[i + 1] - kn[i]);
                h[i] = (1.0 - t) as f32;
                h[i + 1] = t as f32;
            }
        }
    }
    /// The expanded matrix (dense), moved to disk past `spill`'s limit.
    ///
    /// # Errors
    /// When the spill file cannot be written.
    pub fn expand(&self, m: &Matrix, spill: Option<SpillTo>) -> Result<Matrix, StageError> {
        let w = self.width();
        // Rows `first..first + len` expanded, chunks in parallel.
        let rows = |first: usize, len: usize| {
            let mut x = vec![0.0f32; len * w];
            x.par_chunks_mut(w * CHUNK)
                .enumerate()
                .for_each(|(c, block)| {
                    for (r, o) in block.chunks_mut(w).enumerate() {
                        m.with_row(first + c * CHUNK + r, |row| self.expand_into(row, o));
                    }
                });
            x
        };
        if spill.as_ref().is_none_or(|s| m.n * w * 4 <= s.limit) {
            return Ok(Matrix::dense(m.n, w, rows(0, m.n)));
        }
        // Out of core: a few chunks at a time, appended in order.
        let mut out = Matrix::with_sparse_tail(w, 0, spill);
        let step = CHUNK * rayon::current_num_threads().max(1);
        for first in (0..m.n).step_by(step) {
            for r in rows(first, step.min(m.n - first)).chunks_exact(w) {
                out.push_row(r.iter().copied(), std::iter::empty())?;
            }
        }
        out.finish()?;
        Ok(out)
    }
}

/// Σ over `rows` of `add(row, acc)`, d accumulators, deterministic (fixed chunks, ordered
/// reduction).
pub fn chunked_sum(
    rows: &[u32],
    d: usize,
    add: impl Fn(usize, &mut [f64]) + Sync + Send,
) -> Vec<f64> {
    let parts: Vec<Vec<f64>> = rows
        .par_chunks(CHUNK)
        .map(|r| {
            let mut acc = vec![0.0; d];
            for &i in r {
                add(i as usize, &mut acc);
            }
            acc
        })
        .collect();
    let mut total = vec![0.0; d];
    for p in parts {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

/// Σ of the raw rows listed (f64). A sparse matrix's rows are summed from their stored
/// values only: the zeros left out would add +0, which changes no sum, so the bits are the
/// dense sum's.
pub fn row_sum(m: &Matrix, rows: &[u32]) -> Vec<f64> {
    chunked_sum(rows, m.d, |i, acc| {
        m.with_parts(i, |head, idx, val| {
            for (a, v) in acc.iter_mut().zip(head) {
                *a += f64::from(*v);
            }
            let tail = &mut acc[head.len()..];
            for (j, v) in idx.iter().zip(val) {
                tail[usize::from(*j)] += f64::from(f32::from(*v) / 127.0);
            }
        });
    })
}

fn bad(path: &Path, msg: impl Into<String>) -> StageError {
    StageError::invalid_input(path, msg)
}

/// Which columns of a shard become features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureGroups {
    /// `dist_*` columns.
    pub distance: bool,
    /// `coll_*` columns.
    pub collision: bool,
    /// The `normals` list (int8 ÷ 127).
    pub normals: bool,
}

impl Default for FeatureGroups {
    fn default() -> Self {
        Self::ALL
    }
}

impl FeatureGroups {
    /// Everything.
    pub const ALL: FeatureGroups = FeatureGroups {
        distance: true,
        collision: true,
        normals: true,
    };
}

/// One record batch's normal values.
enum NormalRows<'a> {
    /// Not read.
    None,
    /// The dense layout of featurise version 1: `width` int8 values per row.
    Dense(&'a [i8]),
    /// The sparse layout: row offsets, positions, values.
    Sparse(&'a [i32], &'a [u16], &'a [i8]),
}

/// The normal values of `batch` in whichever layout the shard has, checked.
fn normal_rows<'a>(
    path: &Path,
    batch: &'a arrow::array::RecordBatch,
    dense: Option<usize>,
    sparse: Option<(usize, usize)>,
    width: usize,
    first_row: usize,
) -> Result<NormalRows<'a>, StageError> {
    if let Some(k) = dense {
        let l: &FixedSizeListArray = batch
            .column(k)
            .as_fixed_size_list_opt()
            .ok_or_else(|| bad(path, "column normals is not a fixed-size list"))?;
        let vals = l
            .values()
            .as_primitive_opt::<Int8Type>()
            .ok_or_else(|| bad(path, "normals values are not int8"))?;
        let start = l.offset() * width;
        return Ok(NormalRows::Dense(
            &vals.values()[start..start + l.len() * width],
        ));
    }
    let Some((ki, kv)) = sparse else {
        return Ok(NormalRows::None);
    };
    let (Some(idx), Some(val)) = (
        batch.column(ki).as_list_opt::<i32>(),
        batch.column(kv).as_list_opt::<i32>(),
    ) else {
        return Err(bad(path, "normal_index and normal_value are not lists"));
    };
    if idx.offsets() != val.offsets() {
        return Err(bad(
            path,
            "normal_index and normal_value differ in length in some row; they are written \
             in pairs",
        ));
    }
    let (Some(iv), Some(vv)) = (
        idx.values().as_primitive_opt::<UInt16Type>(),
        val.values().as_primitive_opt::<Int8Type>(),
    ) else {
        return Err(bad(
            path,
            "normal_index is not uint16 or normal_value not int8",
        ));
    };
    let offs: &[i32] = idx.offsets();
    let (o0, o1) = (offs[0] as usize, offs[offs.len() - 1] as usize);
    if let Some(e) = iv.values()[o0..o1]
        .iter()
        .position(|j| usize::from(*j) >= width)
    {
        let row = offs.partition_point(|o| *o as usize <= o0 + e) - 1;
        return Err(bad(
            path,
            format!(
                "normal_index {} at row {} is beyond the cube's {width} values",
                iv.value(o0 + e),
                first_row + row
            ),
        ));
    }
    // Each row's positions strictly ascending, as featurise writes them (the kernels that
    // skip the zeros rely on it).
    let ivs = iv.values();
    for (r, w) in offs.windows(2).enumerate() {
        let row = &ivs[w[0] as usize..w[1] as usize];
        if let Some(k) = row.windows(2).position(|p| p[1] <= p[0]) {
            return Err(bad(
                path,
                format!(
                    "normal_index at row {} is not strictly ascending ({} then {}); featurise \
                     writes each row's positions in ascending order (rerun it)",
                    first_row + r,
                    row[k],
                    row[k + 1]
                ),
            ));
        }
    }
    Ok(NormalRows::Sparse(offs, iv.values(), vv.values()))
}

/// The feature columns of a shard, as its schema (footer) has them.
struct ShardColumns {
    /// The feature names, in matrix column order.
    names: Vec<String>,
    /// Distance columns.
    dist: Vec<usize>,
    /// Collision columns.
    coll: Vec<usize>,
    /// The dense normal list column (shards before the sparse layout).
    normals: Option<usize>,
    /// The sparse normal columns (index, value).
    sparse: Option<(usize, usize)>,
    /// Normal features.
    width_normals: usize,
}

fn shard_columns(
    path: &Path,
    builder: &ParquetRecordBatchReaderBuilder<File>,
    groups: FeatureGroups,
) -> Result<ShardColumns, StageError> {
    let schema = builder.schema().clone();
    let mut dist = Vec::new();
    let mut coll = Vec::new();
    let mut normals = None;
    let mut my_names = Vec::new();
    for (k, field) in schema.fields().iter().enumerate() {
        let n = field.name();
        if groups.distance && n.starts_with("dist_") {
            dist.push(k);
            my_names.push(n.clone());
        }
    }
    for (k, field) in schema.fields().iter().enumerate() {
        if groups.collision && field.name().starts_with("coll_") {
            coll.push(k);
            my_names.push(field.name().clone());
        }
    }
    let mut width_normals = 0usize;
    let mut sparse = None;
    if groups.normals {
        if let Ok(k) = schema.index_of("normals")
            && let DataType::FixedSizeList(_, len) = schema.field(k).data_type()
        {
            // Shards written before the sparse layout (featurise version 1).
            width_normals = *len as usize;
            normals = Some(k);
        } else if let (Ok(ki), Ok(kv)) = (
            schema.index_of("normal_index"),
            schema.index_of("normal_value"),
        ) {
            width_normals = sparse_width(path, builder.metadata())?;
            sparse = Some((ki, kv));
        }
        for j in 0..width_normals {
            my_names.push(format!("normal_{j}"));
        }
    }
    Ok(ShardColumns {
        names: my_names,
        dist,
        coll,
        normals,
        sparse,
        width_normals,
    })
}

/// The feature shards and the split a learning stage's `inputs` name, before it runs (for
/// [`pipeline::Stage::memory_want`]); `None` when either is missing or unreadable.
pub fn features_and_split<'a>(
    inputs: &'a BTreeMap<&'static str, pipeline::Input>,
) -> Option<(
    &'a BTreeMap<String, PathBuf>,
    crate::core::formats::split::SplitFile,
)> {
    let features = inputs.get("features")?.per_scene().ok()?;
    let split =
        crate::core::formats::split::SplitFile::read(inputs.get("split")?.path().ok()?).ok()?;
    Some((features, split))
}

/// The feature names of `affordance`'s examples with `groups`, from the first shard's footer
/// (every shard has the same; [`load_examples`] checks that).
///
/// # Errors
/// When a shard is unreadable.
pub fn feature_names(
    features: &BTreeMap<String, PathBuf>,
    affordance: &str,
    groups: FeatureGroups,
) -> Result<Vec<String>, StageError> {
    for dir in features.values() {
        if let Some(f) = shard_files(dir, affordance)?.first() {
            return Ok(shard_columns(f, &open_shard(f)?, groups)?.names);
        }
    }
    Ok(Vec::new())
}

/// Read one shard: appends its rows to `m` (made on the first shard: the distance and
/// collision columns dense, the normal values sparse); returns its rows.
///
/// # Errors
/// A clear error naming the file when it is unreadable or lacks a column.
pub fn read_shard(
    path: &Path,
    groups: FeatureGroups,
    m: &mut Option<Matrix>,
    names: &mut Option<Vec<String>>,
    spill: Option<&SpillTo>,
) -> Result<usize, StageError> {
    let builder = open_shard(path)?;
    let schema = builder.schema().clone();
    let ShardColumns {
        names: my_names,
        dist,
        coll,
        normals,
        sparse,
        width_normals,
    } = shard_columns(path, &builder, groups)?;
    if my_names.is_empty() {
        return Err(bad(
            path,
            "has none of the selected feature columns (dist_*, coll_*, normals)",
        ));
    }
    match names {
        Some(prev) if *prev != my_names => {
            return Err(bad(
                path,
                format!(
                    "its feature columns differ from the other shards' ({} vs {} columns): \
                     every scene must be featurised with the same params",
                    my_names.len(),
                    prev.len()
                ),
            ));
        }
        Some(_) => {}
        None => *names = Some(my_names.clone()),
    }
    let dd = dist.len() + coll.len();
    let m = m.get_or_insert_with(|| Matrix::with_sparse_tail(dd, width_normals, spill.cloned()));
    let reader = builder
        .with_batch_size(8192)
        .build()
        .map_err(|e| bad(path, e.to_string()))?;
    let mut rows = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, format!("unreadable row group: {e}")))?;
        if batch.columns().iter().any(|c| c.null_count() > 0) {
            return Err(bad(
                path,
                "holds null values; feature shards are written without nulls",
            ));
        }
        let n = batch.num_rows();
        let mut dists = Vec::with_capacity(dist.len());
        for &k in &dist {
            let a = batch
                .column(k)
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(|| {
                    bad(
                        path,
                        format!("column {} is not float32", schema.field(k).name()),
                    )
                })?;
            if let Some(i) = a.values().iter().position(|v| !v.is_finite()) {
                return Err(bad(
                    path,
                    format!("non-finite {} at row {}", schema.field(k).name(), rows + i),
                ));
            }
            dists.push(a.values());
        }
        let mut colls = Vec::with_capacity(coll.len());
        for &k in &coll {
            let a = batch
                .column(k)
                .as_primitive_opt::<UInt8Type>()
                .ok_or_else(|| {
                    bad(
                        path,
                        format!("column {} is not uint8", schema.field(k).name()),
                    )
                })?;
            colls.push(a.values());
        }
        // The normal values of each row as (offset, value × 127), from either layout.
        let normal_rows = normal_rows(path, &batch, normals, sparse, width_normals, rows)?;
        for i in 0..n {
            let dense = dists
                .iter()
                .map(|a| a[i])
                .chain(colls.iter().map(|a| f32::from(a[i])));
            match &normal_rows {
                NormalRows::None => m.push_row(dense, std::iter::empty())?,
                NormalRows::Dense(vals) => m.push_row(
                    dense,
                    vals[i * width_normals..(i + 1) * width_normals]
                        .iter()
                        .enumerate()
                        .filter(|(_, v)| **v != 0)
                        .map(|(j, v)| (j as u16, *v)),
                )?,
                NormalRows::Sparse(offs, idx, val) => {
                    let r = offs[i] as usize..offs[i + 1] as usize;
                    m.push_row(
                        dense,
                        idx[r.clone()].iter().copied().zip(val[r].iter().copied()),
                    )?;
                }
            }
        }
        rows += n;
    }
    Ok(rows)
}

/// Normal values per pose of a sparse shard, from its `affmap.features` metadata.
fn sparse_width(
    path: &Path,
    meta: &parquet::file::metadata::ParquetMetaData,
) -> Result<usize, StageError> {
    let v = features_meta(meta);
    v.as_ref()
        .and_then(|v| v["normal_values_per_pose"].as_u64())
        .map(|w| w as usize)
        .ok_or_else(|| {
            bad(
                path,
                "has sparse normal columns but no affmap.features metadata giving \
                 normal_values_per_pose; it was not written by affmap featurise (rerun it)",
            )
        })
}

/// Load one affordance's examples from every scene's feature directory (scene id → the
/// featurise output directory), with labels from `positives` (scene → sorted positive rows).
///
/// # Errors
/// When a shard is unreadable, scenes disagree on the feature columns, or a positive row lies
/// beyond its scene's rows (labels computed from other features).
pub fn load_examples(
    features: &BTreeMap<String, PathBuf>,
    affordance: &str,
    groups: FeatureGroups,
    positives: &BTreeMap<String, Vec<u32>>,
    spill: Option<&SpillTo>,
) -> Result<Examples, StageError> {
    let mut m = None;
    let mut names = None;
    let mut scenes = BTreeMap::new();
    let mut n = 0usize;
    for (scene, dir) in features {
        let start = n;
        for f in shard_files(dir, affordance)? {
            n += read_shard(&f, groups, &mut m, &mut names, spill)?;
        }
        scenes.insert(scene.clone(), start..n);
    }
    let names = names.unwrap_or_default();
    let mut m = m.unwrap_or_else(|| Matrix::dense(0, names.len(), vec![]));
    m.finish()?;
    let mut y = vec![false; n];
    for (scene, rows) in positives {
        let Some(r) = scenes.get(scene) else { continue };
        for &i in rows {
            let i = i as usize;
            if r.start + i >= r.end {
                return Err(StageError::Failed(format!(
                    "label row {i} of scene {scene:?} is beyond its {} feature rows: the split \
                     was computed from other features (rerun the split stage)",
                    r.len()
                )));
            }
            y[r.start + i] = true;
        }
    }
    Ok(Examples {
        names,
        m,
        y,
        scenes,
    })
}

/// What an affordance's examples take, from the shards' footers: rows, stored normal values
/// (Parquet's count of the value column, which holds a slot for each empty list too, and every
/// value of a dense normal column: an upper bound) and dense feature columns.
///
/// # Errors
/// When a shard is missing or its footer unreadable.
pub fn footprint(
    features: &BTreeMap<String, PathBuf>,
    affordance: &str,
) -> Result<Footprint, StageError> {
    let mut fp = Footprint::default();
    for dir in features.values() {
        for f in shard_files(dir, affordance)? {
            let file = File::open(&f).map_err(|e| StageError::io("open", &f, e))?;
            let meta = parquet::file::reader::SerializedFileReader::new(file)
                .map_err(|e| bad(&f, format!("not a readable Parquet feature shard: {e}")))?;
            let meta = parquet::file::reader::FileReader::metadata(&meta);
            fp.rows += meta.file_metadata().num_rows().max(0) as u64;
            let top = |c: &parquet::schema::types::ColumnDescriptor| {
                c.path().parts().first().cloned().unwrap_or_default()
            };
            let dense = meta
                .file_metadata()
                .schema_descr()
                .columns()
                .iter()
                .filter(|c| {
                    let t = top(c);
                    t.starts_with("dist_") || t.starts_with("coll_")
                })
                .count() as u64;
            fp.dense_columns = fp.dense_columns.max(dense);
            for c in meta.row_groups().iter().flat_map(|rg| rg.columns()) {
                if matches!(top(c.column_descr()).as_str(), "normal_value" | "normals") {
                    fp.values += c.num_values().max(0) as u64;
                }
            }
        }
    }
    Ok(fp)
}

/// See [`footprint`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Footprint {
    /// Example rows.
    pub rows: u64,
    /// Stored normal values (an upper bound: see [`footprint`]).
    pub values: u64,
    /// Distance and collision columns.
    pub dense_columns: u64,
}

impl Footprint {
    /// Bytes a [`Matrix`] of these examples takes in memory (its layout: dense f32, 3 B per
    /// stored value, an 8 B offset per row).
    pub fn matrix_bytes(&self) -> u64 {
        self.rows
            .saturating_mul(4 * self.dense_columns + 8)
            .saturating_add(self.values.saturating_mul(3))
    }
}

/// Memory a learning stage keeps for itself besides the feature matrix and its per-row
/// vectors (model state, Parquet read buffers, the allocator's slack).
pub const BASE_BYTES: u64 = 256 << 20;

/// Bytes a learning stage holds per example row besides its features (labels, row lists of
/// the folds and rotations, scores and sort buffers of the solvers, validation scores).
/// Measured: one S-SVM run on a paper-scale room's 1.97 M rows added 89 B per row besides its
/// matrix (the featurise bench's `learn` section); rotations and candidates' validation
/// scores add to that.
pub const ROW_BYTES: u64 = 128;

/// Where a stage keeps the examples of one affordance, and the memory it claimed for them.
#[derive(Debug)]
pub struct Spill {
    /// Past `limit` bytes the matrix goes to this scratch directory; `None`: no limit.
    pub to: Option<SpillTo>,
    /// The run's memory this job holds for them until dropped (keep it while the matrix
    /// lives; grow it for data built from the matrix).
    pub claim: pipeline::MemoryClaim,
}

/// Where a stage keeps the examples of one affordance (`features` as [`load_examples`] takes
/// them): it claims of the run's memory ([`pipeline::StageCtx::claim_memory`]) what they take
/// (the matrix as the shards' footers size it, [`ROW_BYTES`] + `extra_row_bytes` per row and
/// [`BASE_BYTES`]), keeps the matrix in memory up to what it was granted less the rest, and
/// the rows past that in its scratch directory. No limit without a budget.
///
/// # Errors
/// When a shard's footer is unreadable or the scratch directory cannot be made.
pub fn spill_for(
    ctx: &pipeline::StageCtx<'_>,
    features: &BTreeMap<String, PathBuf>,
    affordance: &str,
    extra_row_bytes: u64,
) -> Result<Spill, StageError> {
    if ctx.memory_budget() == u64::MAX {
        // No budget: nothing to size, nothing to spill.
        return Ok(Spill {
            to: None,
            claim: ctx.claim_memory(0),
        });
    }
    let (reserve, matrix) = claim_of(&footprint(features, affordance)?, extra_row_bytes);
    let claim = ctx.claim_memory(reserve.saturating_add(matrix));
    let to = Some(SpillTo {
        dir: ctx.scratch_dir()?,
        limit: usize::try_from(claim.bytes().saturating_sub(reserve)).unwrap_or(usize::MAX),
    });
    Ok(Spill { to, claim })
}

/// What [`spill_for`] claims for examples of this footprint: the bytes besides the matrix,
/// and the matrix's.
fn claim_of(fp: &Footprint, extra_row_bytes: u64) -> (u64, u64) {
    let per_row = ROW_BYTES.saturating_add(extra_row_bytes);
    let reserve = BASE_BYTES.saturating_add(fp.rows.saturating_mul(per_row));
    (reserve, fp.matrix_bytes())
}

/// Bytes per example row of the dense copies a learning job makes, from the feature names.
pub type DenseCopies<'a> = dyn Fn(&[String]) -> u64 + 'a;

/// The most a learning job claims for any one of `affordances` (it holds one affordance's
/// examples at a time): what [`spill_for`] claims, and with `dense_copies` (the feature
/// groups it loads and the bytes per row of the dense copies it makes of the examples, from
/// their feature names: the hat expansion's matrix, the booster's copy) those on top — what its
/// stage tells the engine beforehand ([`pipeline::Stage::memory_want`]). 0 when a footer
/// cannot be read: the job then fails on it with the proper error.
pub fn memory_wanted<'a>(
    features: &BTreeMap<String, PathBuf>,
    affordances: impl IntoIterator<Item = &'a str>,
    extra_row_bytes: u64,
    dense_copies: Option<(FeatureGroups, &DenseCopies<'_>)>,
) -> u64 {
    affordances
        .into_iter()
        .filter_map(|a| {
            let fp = footprint(features, a).ok()?;
            let (reserve, matrix) = claim_of(&fp, extra_row_bytes);
            let copies = match dense_copies {
                None => 0,
                Some((groups, per_row)) => {
                    let names = feature_names(features, a, groups).ok()?;
                    fp.rows.saturating_mul(per_row(&names))
                }
            };
            Some(reserve.saturating_add(matrix).saturating_add(copies))
        })
        .max()
        .unwrap_or(0)
}

#[cfg(test)]
mod expansion_tests {
    use super::*;

    /// hat_k(d) from its definition, one basis function at a time.
    fn hat_naive(knots: &[f64], k: usize, d: f64) -> f64 {
        let n = knots.len();
        if (k == 0 && d <= knots[0]) || (k == n - 1 && d >= knots[n - 1]) {
            return 1.0;
        }
        if k > 0 && d >= knots[k - 1] && d <= knots[k] {
            return (d - knots[k - 1]) / (knots[k] - knots[k - 1]);
        }
        if k + 1 < n && d >= knots[k] && d <= knots[k + 1] {
            return (knots[k + 1] - d) / (knots[k + 1] - knots[k]);
        }
        0.0
    }

    #[test]
    fn hat_expansion_matches_the_naive_definition() {
        let names: Vec<String> = ["dist_head", "coll_head", "dist_hip", "normal_0_0_0_x"]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        let e = HatExpansion {
            distance_knots_m: vec![0.0, 0.05, 0.2, 0.25, 0.7],
        };
        e.validate().unwrap();
        let (plan, out_names) = e.plan(&names);
        assert_eq!(plan.columns, [0, 2]);
        assert_eq!(out_names.len(), 4 + 2 * 5);
        assert_eq!(out_names[4], "hat_head_0");
        assert_eq!(out_names[13], "hat_hip_4");
        let mut rng = crate::core::rng::Rng::new(7);
        let rows: Vec<Vec<f32>> = (0..500)
            .map(|i| {
                // Knots themselves, points outside the range and random ones.
                let d = match i % 5 {
                    0 => e.distance_knots_m[i / 5 % 5],
                    1 => -0.1,
                    2 => 1.5,
                    _ => rng.range(-0.05, 0.9),
                };
                vec![d as f32, 1.0, rng.range(0.0, 0.8) as f32, 0.5]
            })
            .collect();
        let m = Matrix::from_rows(&rows);
        let x = plan.expand(&m, None).unwrap();
        assert_eq!(x.d, plan.width());
        // Out of core (the rows past a 1 kB limit on disk): the same values.
        let dir = tempfile::tempdir().unwrap();
        let spill = SpillTo {
            dir: dir.path().to_path_buf(),
            limit: 1000,
        };
        let y = plan.expand(&m, Some(spill)).unwrap();
        assert!(y.is_on_disk() && !x.is_on_disk());
        for i in 0..x.n {
            assert_eq!(
                x.with_row(i, <[f32]>::to_vec),
                y.with_row(i, <[f32]>::to_vec)
            );
        }
        for (i, r) in rows.iter().enumerate() {
            let got = x.with_row(i, <[f32]>::to_vec);
            assert_eq!(&got[..4], &r[..]);
            for (c, &j) in plan.columns.iter().enumerate() {
                let d = f64::from(r[j]);
                let mut sum = 0.0;
                for k in 0..5 {
                    let want = hat_naive(&e.distance_knots_m, k, d);
                    let v = f64::from(got[4 + c * 5 + k]);
                    assert!(
                        (v - want).abs() < 1e-6,
                        "row {i} col {j} knot {k}: {v} vs {want}"
                    );
                    sum += v;
                }
                assert!((sum - 1.0).abs() < 1e-6);
            }
        }
        // Scoring a raw row through the plan equals scoring the expanded row.
        let v: Vec<f64> = (0..plan.width()).map(|j| 0.1 * j as f64 - 0.3).collect();
        let lin = RawLinear { v, c: 0.25 };
        let all: Vec<u32> = (0..rows.len() as u32).collect();
        assert_eq!(lin.scores_expanded(&plan, &m, &all), lin.scores(&x, &all));
        assert!(
            HatExpansion {
                distance_knots_m: vec![0.1, 0.1]
            }
            .validate()
            .is_err()
        );
    }
}

#[cfg(test)]
mod linear_tests {
    use super::*;

    #[test]
    fn standardisation_over_ranks_is_the_single_process_bits() {
        use crate::learn::ranks::{Group, Net, deal};
        let sizes = [700usize, 1300, 400, 900, 1100];
        let n: usize = sizes.iter().sum();
        let m = crate::learn::affine::tests::sparse_problem(n, 3, 20, 8);
        let bounds: Vec<usize> = std::iter::once(0)
            .chain(sizes.iter().scan(0, |a, s| {
                *a += s;
                Some(*a)
            }))
            .collect();
        // Every third row of scene 1 left out, scene 3 not trained on.
        let rows: Vec<u32> = (0..n as u32)
            .filter(|&i| {
                let i = i as usize;
                let left_out = (bounds[3]..bounds[4]).contains(&i)
                    || ((bounds[1]..bounds[2]).contains(&i) && i.is_multiple_of(3));
                !left_out
            })
            .collect();
        let positions = |rows: &[u32], ks: std::ops::Range<usize>, offset: usize| {
            ks.map(|k| {
                let at = |x: usize| rows.partition_point(|&i| (i as usize + offset) < x);
                at(bounds[k])..at(bounds[k + 1])
            })
            .collect::<Vec<_>>()
        };
        let one = Standardiser::fit_on(Net::solo(n), &m, &rows, &positions(&rows, 0..5, 0));
        // Close to the pooled fit (the same sums, reassociated), and non-trivial.
        let pooled = Standardiser::fit(&m, &rows);
        for (a, b) in one.inv_std.iter().zip(&pooled.inv_std) {
            assert!((a - b).abs() <= 1e-12 * b.abs(), "{a} vs {b}");
        }
        assert!(one.inv_std.iter().all(|s| *s > 0.0));
        for ranks in [2, 3] {
            let shares = deal(&sizes, ranks);
            let members = Group::members(ranks);
            let got: Vec<Standardiser> = std::thread::scope(|sc| {
                let hs: Vec<_> = shares
                    .iter()
                    .enumerate()
                    .map(|(r, share)| {
                        let (members, m, rows, bounds) = (&members, &m, &rows, &bounds);
                        let share = share.clone();
                        sc.spawn(move || {
                            let (lo, hi) = (bounds[share.start], bounds[share.end]);
                            let mm = crate::learn::affine::tests::share(m, lo..hi, 3, 20);
                            let local: Vec<u32> = rows
                                .iter()
                                .filter(|&&i| (lo..hi).contains(&(i as usize)))
                                .map(|&i| i - lo as u32)
                                .collect();
                            let member = &members[r];
                            let net = Net::new(member, lo as u32, hi - lo);
                            Standardiser::fit_on(net, &mm, &local, &positions(&local, share, lo))
                        })
                    })
                    .collect();
                hs.into_iter().map(|h| h.join().unwrap()).collect()
            });
            for st in got {
                let bits = |s: &Standardiser| {
                    s.mean
                        .iter()
                        .chain(&s.inv_std)
                        .map(|x| x.to_bits())
                        .collect::<Vec<u64>>()
                };
                assert_eq!(bits(&st), bits(&one), "{ranks} ranks");
            }
        }
    }

    #[test]
    fn to_standardised_inverts_from_standardised() {
        // Three features, the second constant (inv_std = 0, so its weight drops out).
        let rows: Vec<Vec<f32>> = (0..50)
            .map(|i| vec![i as f32 * 0.3, 2.0, ((i * 7) % 11) as f32 - 4.0])
            .collect();
        let m = Matrix::from_rows(&rows);
        let all: Vec<u32> = (0..50).collect();
        let st = Standardiser::fit(&m, &all);
        assert_eq!(st.inv_std[1], 0.0);
        let w = [0.7, 5.0, -1.3, 0.2];
        let raw = RawLinear::from_standardised(&w, &st);
        let back = raw.to_standardised(&st);
        for (j, (a, b)) in back.iter().zip([0.7, 0.0, -1.3, 0.2]).enumerate() {
            assert!((a - b).abs() < 1e-12, "{j}: {a} vs {b}");
        }
        let again = RawLinear::from_standardised(&back, &st);
        let (x, y) = (raw.scores(&m, &all), again.scores(&m, &all));
        assert!(x.iter().zip(&y).all(|(a, b)| (a - b).abs() < 1e-12));
    }
}

#[cfg(test)]
mod layout_tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Rows shaped like feature rows: 4 dense columns, then 40 normal-like columns mostly
    /// zero, each a multiple of 1/127 as the shards store them; every third row positive-ish.
    /// A row's dense head and sparse (column, value × 127) tail.
    type Parts = (Vec<f32>, Vec<(u16, i8)>);

    fn rows(n: usize) -> (Vec<Vec<f32>>, Vec<Parts>, Vec<bool>) {
        let mut rng = Rng::new(11);
        let (mut dense, mut parts, mut y) = (vec![], vec![], vec![]);
        for i in 0..n {
            let head: Vec<f32> = (0..4).map(|_| rng.range(0.0, 2.0) as f32).collect();
            let mut tail = vec![0.0f32; 40];
            let mut sparse = vec![];
            for (j, t) in tail.iter_mut().enumerate() {
                if rng.chance(0.15) {
                    let q = rng.int(0, 254) as i32 - 127;
                    if q != 0 {
                        *t = f32::from(q as i8) / 127.0;
                        sparse.push((j as u16, q as i8));
                    }
                }
            }
            let score = f64::from(head[0]) - f64::from(head[1]) + f64::from(tail[3]);
            y.push(score + rng.normal() * 0.3 > 0.8 || i % 37 == 0);
            let mut full = head.clone();
            full.extend_from_slice(&tail);
            dense.push(full);
            parts.push((head, sparse));
        }
        (dense, parts, y)
    }

    /// A matrix of `parts`, sparse-tailed, moved to disk past `spill`.
    fn sparse(parts: &[Parts], spill: Option<SpillTo>) -> Matrix {
        let mut b = Matrix::with_sparse_tail(4, 40, spill);
        for (head, sparse) in parts {
            b.push_row(head.iter().copied(), sparse.iter().copied())
                .unwrap();
        }
        b.finish().unwrap();
        b
    }

    /// The sparse layout reads back every row as the dense one holds it (also a row read inside
    /// another's), and the learners fitted on either give bit-identical weights.
    #[test]
    fn sparse_tail_rows_and_fits_equal_the_dense_matrix() {
        let (dense, parts, y) = rows(600);
        let a = Matrix::from_rows(&dense);
        let b = sparse(&parts, None);
        assert!(b.is_sparse() && !a.is_sparse());
        assert_eq!((b.n, b.d), (a.n, a.d));
        assert!(b.bytes() < a.bytes() / 2, "{} vs {}", b.bytes(), a.bytes());
        same_rows_and_fits(&a, &b, &y);
    }

    /// A spill file that cannot be read back (here: cut short behind the matrix's back)
    /// unwinds with an [`pipeline::IoAbort`] naming the file — the engine's clean I/O failure,
    /// not a panic reported as a bug — and the thread's read block stays usable.
    #[test]
    fn a_spill_file_that_cannot_be_read_back_aborts_with_its_name() {
        let (dense, parts, _) = rows(2_000);
        let dir = tempfile::tempdir().unwrap();
        let b = sparse(
            &parts,
            Some(SpillTo {
                dir: dir.path().join("scratch"),
                limit: 0,
            }),
        );
        assert!(b.is_on_disk());
        let path = b.disk.as_ref().unwrap().path.clone();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(0)
            .unwrap();
        let last = b.n - 1;
        let err = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            b.with_row(last, |r| r.len())
        }))
        .unwrap_err();
        let abort = err.downcast_ref::<pipeline::IoAbort>().expect("an IoAbort");
        assert!(
            abort.0.contains(&path.display().to_string()) && abort.0.contains("--memory-mb"),
            "{}",
            abort.0
        );
        // Rows in memory still read.
        let a = Matrix::from_rows(&dense);
        b.with_row(0, |r| a.with_row(0, |s| assert_eq!(r, s)));
    }

    /// Out of core: matrices whose rows went to disk past a limit — sparse-tailed after a few
    /// rows, or dense after the first — read back every row as the in-memory one holds it, forward, in
    /// a random order, nested and from many threads, fit the same bits, and remove their file
    /// when dropped.
    #[test]
    fn rows_moved_to_disk_read_back_and_fit_the_same_bits() {
        let (dense, parts, y) = rows(20_000);
        let a = Matrix::from_rows(&dense);
        let dir = tempfile::tempdir().unwrap();
        let spill = |limit| {
            Some(SpillTo {
                dir: dir.path().join("scratch"),
                limit,
            })
        };
        let b = sparse(&parts, spill(10_000));
        assert!(b.is_on_disk() && b.disk_bytes() > 0);
        // The first rows up to the limit stay in memory, then only the row offsets.
        assert!(b.mem > 100 && b.mem < 1000 && b.mem < b.n, "{}", b.mem);
        assert!(b.bytes() <= b.n * 8 + 16 + 10_000 + 100, "{}", b.bytes());
        let mut c = Matrix::with_sparse_tail(44, 0, spill(0));
        for r in &dense {
            c.push_row(r.iter().copied(), std::iter::empty()).unwrap();
        }
        c.finish().unwrap();
        // A limit of 0: the first row in memory, the others on disk.
        assert!(c.is_on_disk() && c.disk_bytes() == ((dense.len() - 1) * 44 * 4) as u64);
        // A limit the rows fit under: nothing written.
        let m = sparse(&parts, spill(usize::MAX));
        assert!(!m.is_on_disk());
        for m in [&b, &c] {
            let mut rng = Rng::new(5);
            for _ in 0..3000 {
                let i = rng.int(0, a.n as u32 - 1) as usize;
                assert_eq!(
                    m.with_row(i, <[f32]>::to_vec),
                    a.with_row(i, <[f32]>::to_vec)
                );
            }
            same_rows_and_fits(&a, m, &y);
        }
        let files = || {
            std::fs::read_dir(dir.path().join("scratch"))
                .unwrap()
                .count()
        };
        assert_eq!(files(), 2);
        drop((b, c));
        assert_eq!(files(), 0, "spill files are removed with their matrix");
    }

    /// One pass scoring several models on their own rows gives each model's own scores, and
    /// S-SVM paths trained in lockstep over it — from a spill file — are the bits of each path
    /// trained alone on the matrix in memory.
    #[test]
    fn lockstep_paths_and_shared_scores_are_each_models_own_bits() {
        use crate::learn::ssvm::{PathProblem, Slack, SsvmSettings, train_path_scenes};
        let (dense, parts, y) = rows(9_000);
        let a = Matrix::from_rows(&dense);
        let dir = tempfile::tempdir().unwrap();
        let spill = SpillTo {
            dir: dir.path().join("scratch"),
            limit: 20_000,
        };
        let b = sparse(&parts, Some(spill));
        assert!(b.is_on_disk());
        let n = a.n as u32;
        let sets: Vec<Vec<u32>> = vec![
            (0..n).filter(|i| i % 3 != 0).collect(),
            (0..n).filter(|i| i % 3 != 1).collect(),
            (0..n / 2).collect(),
            (n - 10..n).collect(),
            vec![],
        ];
        let mut rng = Rng::new(2);
        let models: Vec<RawLinear> = sets
            .iter()
            .map(|_| RawLinear {
                v: (0..a.d).map(|_| rng.normal()).collect(),
                c: rng.normal(),
            })
            .collect();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let asks: Vec<(&RawLinear, &[u32])> = models
            .iter()
            .zip(&sets)
            .map(|(w, r)| (w, r.as_slice()))
            .collect();
        for m in [&a, &b] {
            let many = RawLinear::scores_many(m, &asks);
            for ((w, r), got) in asks.iter().zip(&many) {
                assert_eq!(bits(got), bits(&w.scores(&a, r)));
            }
        }
        let s = SsvmSettings {
            epsilon: 1e-2,
            slack: Slack::PerScene,
            ..SsvmSettings::default()
        };
        let sts: Vec<Standardiser> = sets[..3].iter().map(|r| Standardiser::fit(&a, r)).collect();
        let scenes = |r: &[u32]| {
            let cut = r.partition_point(|&i| i < n / 3);
            vec![0..cut, cut..r.len()]
        };
        // The second path keeps only each C's solution.
        let problems: Vec<PathProblem<'_>> = sets[..3]
            .iter()
            .zip(&sts)
            .enumerate()
            .map(|(k, (r, st))| PathProblem {
                rows: r,
                scenes: scenes(r),
                st,
                keep_iterates: k != 1,
            })
            .collect();
        let cs = [10.0, 1.0];
        let together = crate::learn::ssvm::train_paths_lockstep(&b, &y, &problems, &s, &cs);
        assert_eq!(together.len(), 3);
        for (p, fits) in problems.iter().zip(&together) {
            let alone = train_path_scenes(&a, &y, p.rows, &p.scenes, p.st, &s, &cs);
            assert_eq!(fits.len(), alone.len());
            for (x, z) in fits.iter().zip(&alone) {
                assert_eq!(x.stop, z.stop);
                assert_eq!(x.iterates.len(), z.iterates.len());
                assert!(x.iterates.len() > 2, "{} iterates", x.iterates.len());
                let last = x.iterates.len() - 1;
                for (t, (i, j)) in x.iterates.iter().zip(&z.iterates).enumerate() {
                    if p.keep_iterates || t == last {
                        assert_eq!(bits(&i.w), bits(&j.w));
                    } else {
                        assert!(i.w.is_empty());
                    }
                    assert_eq!(i.primal.to_bits(), j.primal.to_bits());
                    assert_eq!(i.dual_bound.to_bits(), j.dual_bound.to_bits());
                }
            }
            assert!(alone[0].solution().w.iter().any(|v| *v != 0.0));
        }
    }

    /// The sparse kernels (scores, row sums) give the dense ones' bits at every shape: the
    /// remainder columns past the last multiple of 4 dense, sparse or both, rows with no
    /// stored value, weights of both signs.
    #[test]
    fn sparse_kernels_give_the_dense_bits() {
        let mut rng = Rng::new(3);
        for (dd, sd) in [(4, 40), (3, 38), (2, 1), (5, 0), (0, 7), (30, 3000)] {
            let mut b = Matrix::with_sparse_tail(dd, sd, None);
            let mut rows = vec![];
            for i in 0..300 {
                let head: Vec<f32> = (0..dd).map(|_| rng.range(-1.0, 2.0) as f32).collect();
                let mut full = head.clone();
                full.resize(dd + sd, 0.0);
                let mut tail = vec![];
                for j in 0..sd {
                    if i % 7 != 0 && rng.chance(0.2) {
                        let q = rng.int(1, 254) as i32 - 127;
                        if q != 0 {
                            tail.push((j as u16, q as i8));
                            full[dd + j] = f32::from(q as i8) / 127.0;
                        }
                    }
                }
                b.push_row(head, tail).unwrap();
                rows.push(full);
            }
            b.finish().unwrap();
            let a = Matrix::from_rows(&rows);
            let lin = RawLinear {
                v: (0..dd + sd).map(|_| rng.range(-3.0, 3.0)).collect(),
                c: 0.25,
            };
            let all: Vec<u32> = (0..rows.len() as u32).collect();
            let bits = |v: Vec<f64>| v.into_iter().map(f64::to_bits).collect::<Vec<_>>();
            assert_eq!(
                bits(lin.scores(&a, &all)),
                bits(lin.scores(&b, &all)),
                "{dd}+{sd}"
            );
            assert_eq!(
                bits(row_sum(&a, &all)),
                bits(row_sum(&b, &all)),
                "{dd}+{sd}"
            );
            // Several models in one pass over overlapping rows: each its own bits.
            let other = RawLinear {
                v: (0..dd + sd).map(|_| rng.range(-3.0, 3.0)).collect(),
                c: -1.5,
            };
            let (odd, low): (Vec<u32>, Vec<u32>) = (
                all.iter().copied().filter(|i| i % 2 == 1).collect(),
                all[..150].to_vec(),
            );
            let many = RawLinear::scores_many(&b, &[(&lin, &all), (&other, &odd), (&lin, &low)]);
            assert_eq!(
                bits(many[0].clone()),
                bits(lin.scores(&a, &all)),
                "{dd}+{sd}"
            );
            assert_eq!(
                bits(many[1].clone()),
                bits(other.scores(&a, &odd)),
                "{dd}+{sd}"
            );
            assert_eq!(
                bits(many[2].clone()),
                bits(lin.scores(&a, &low)),
                "{dd}+{sd}"
            );
        }
    }

    fn same_rows_and_fits(a: &Matrix, b: &Matrix, y: &[bool]) {
        for i in 0..a.n {
            let (ra, rb) = (
                a.with_row(i, <[f32]>::to_vec),
                b.with_row(i, <[f32]>::to_vec),
            );
            assert_eq!(ra, rb, "row {i}");
            let j = (i * 7) % a.n;
            let nested = b.with_row(i, |r| b.with_row(j, |s| (r.to_vec(), s.to_vec())));
            assert_eq!(nested, (ra, a.with_row(j, <[f32]>::to_vec)));
        }
        let all: Vec<u32> = (0..a.n as u32).collect();
        let (sa, sb) = (Standardiser::fit(a, &all), Standardiser::fit(b, &all));
        assert_eq!(sa, sb);
        let s = crate::learn::ssvm::SsvmSettings {
            c: 10.0,
            epsilon: 1e-3,
            ..crate::learn::ssvm::SsvmSettings::default()
        };
        let (fa, fb) = (
            crate::learn::ssvm::train(a, y, &all, &sa, &s),
            crate::learn::ssvm::train(b, y, &all, &sb, &s),
        );
        let bits = |w: &[f64]| w.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let (wa, wb) = (
            &fa.iterates.last().unwrap().w,
            &fb.iterates.last().unwrap().w,
        );
        assert!(wa.iter().any(|v| *v != 0.0));
        assert_eq!(bits(wa), bits(wb));
        let d = crate::learn::dcd::DcdSettings::default();
        let (da, db) = (
            crate::learn::dcd::train(a, y, &all, &sa, &d),
            crate::learn::dcd::train(b, y, &all, &sb, &d),
        );
        assert_eq!(bits(&da.w), bits(&db.w));
        let raw = RawLinear::from_standardised(wa, &sa);
        assert_eq!(raw.scores(a, &all), raw.scores(b, &all));
    }
}
