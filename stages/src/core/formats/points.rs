//! The optional point-normal artefact, `points.arrow`, written beside `grid.arrow` when the
//! `voxelise` stage has `point_normals` set: the cloud's points in the grid's floor-aligned
//! frame with their oriented normals, sorted by the voxel that holds them, so featurise can
//! average the normals of the points inside each cell of the normal cube (first paper,
//! section III.C.2: "the surface normal values of points within each grid cell are
//! averaged") instead of sampling the voxel at the cell's centre.
//!
//! Only points in voxels with at least `min_points_per_voxel` points are kept (the same
//! noise rule as OC). With `merge_m` > 0, the points of each `merge_m` cube (aligned to the
//! grid origin, never straddling a voxel) are merged into one entry: their centroid, their
//! mean normal and their count, so dense scans stay small; a cube-cell mean then weights each
//! entry by its count, and the only difference from the per-point mean comes from merged
//! entries whose points lie on both sides of a cell boundary.
//!
//! An Arrow IPC file, one row per entry, in voxel order (index = (ix·ny + iy)·nz + iz, as the
//! grid): `voxel` (uint32), `x_m`, `y_m`, `z_m` (float32, aligned frame), `normal_x/y/z`
//! (float32, mean oriented unit normal of the entry's points; a point whose neighbourhood has
//! no plane counts with normal 0, as in the grid's voxel means), `points` (uint32). Schema
//! metadata `affmap.points` is JSON: format version, voxel size, origin, dims, `merge_m`,
//! the points kept and dropped.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, RecordBatch, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use pipeline::StageError;

use super::grid::{open_ipc, typed, write_ipc};

/// Format version of `points.arrow`.
pub const POINTS_FORMAT: u32 = 1;

/// The point-normal file inside a `voxelise` output slot directory.
pub fn points_file(slot_dir: &Path) -> PathBuf {
    slot_dir.join("points.arrow")
}

/// Self-description stored with the points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointsMeta {
    /// [`POINTS_FORMAT`].
    pub format_version: u32,
    /// The grid's voxel edge, metres.
    pub voxel_size_m: f64,
    /// The grid's origin (min corner of voxel (0, 0, 0)), aligned frame.
    pub origin_m: [f64; 3],
    /// The grid's (nx, ny, nz).
    pub dims: [usize; 3],
    /// Merge cube edge, metres (0: one entry per point).
    pub merge_m: f64,
    /// Points kept (the sum of `points`).
    pub points_kept: u64,
    /// Points left out: in voxels with fewer than `min_points_per_voxel` points.
    pub points_dropped: u64,
}

/// Point entries indexed by voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct CellPoints {
    /// Description.
    pub meta: PointsMeta,
    /// The entries of voxel k are `start[k] .. start[k + 1]` (length voxels + 1).
    pub start: Vec<u32>,
    /// Entry positions, aligned frame.
    pub pos: Vec<[f32; 3]>,
    /// Mean oriented normal of each entry's points.
    pub normal: Vec<[f32; 3]>,
    /// Points in each entry.
    pub weight: Vec<u32>,
}

impl CellPoints {
    /// Entries from points (aligned frame), their normals, the voxel index of each point
    /// (`None`: outside every kept voxel, dropped) and the grid's geometry.
    ///
    /// # Panics
    /// Never for inputs of equal length; the voxel indices must be below the grid's voxels.
    pub fn build(
        pts: &[[f64; 3]],
        normals: &[[f64; 3]],
        voxel_of: &dyn Fn(usize) -> Option<usize>,
        voxel_size_m: f64,
        origin_m: [f64; 3],
        dims: [usize; 3],
        merge_m: f64,
    ) -> Self {
        let total: usize = dims.iter().product();
        // (voxel, merge cube, point index): sorted, so entries come in voxel order and the
        // points of one merge cube are adjacent, in input order.
        let sub = |p: &[f64; 3]| -> [i64; 3] {
            if merge_m > 0.0 {
                [0, 1, 2].map(|a| ((p[a] - origin_m[a]) / merge_m).floor() as i64)
            } else {
                [0; 3]
            }
        };
        let mut keys: Vec<(usize, [i64; 3], usize)> = (0..pts.len())
            .filter_map(|i| voxel_of(i).map(|k| (k, sub(&pts[i]), i)))
            .collect();
        let dropped = (pts.len() - keys.len()) as u64;
        keys.sort_unstable();
        let mut start = vec![0u32; total + 1];
        let (mut pos, mut normal, mut weight) = (Vec::new(), Vec::new(), Vec::new());
        let mut g = 0;
        while g < keys.len() {
            let mut e = g + 1;
            if merge_m > 0.0 {
                while e < keys.len() && keys[e].0 == keys[g].0 && keys[e].1 == keys[g].1 {
                    e += 1;
                }
            }
            let (mut ps, mut ns) = ([0.0f64; 3], [0.0f64; 3]);
            for key in &keys[g..e] {
                for a in 0..3 {
                    ps[a] += pts[key.2][a];
                    ns[a] += normals[key.2][a];
                }
            }
            let c = (e - g) as f64;
            pos.push(ps.map(|s| (s / c) as f32));
            normal.push(ns.map(|s| (s / c) as f32));
            weight.push((e - g) as u32);
            start[keys[g].0 + 1] += 1;
            g = e;
        }
        for k in 0..total {
            start[k + 1] += start[k];
        }
        Self {
            meta: PointsMeta {
                format_version: POINTS_FORMAT,
                voxel_size_m,
                origin_m,
                dims,
                merge_m,
                points_kept: keys.len() as u64,
                points_dropped: dropped,
            },
            start,
            pos,
            normal,
            weight,
        }
    }

    /// Entries.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// Whether there are no entries.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// The voxel of each entry, in order.
    fn voxels(&self) -> Vec<u32> {
        let mut v = Vec::with_capacity(self.len());
        for k in 0..self.start.len() - 1 {
            v.extend(std::iter::repeat_n(
                k as u32,
                (self.start[k + 1] - self.start[k]) as usize,
            ));
        }
        v
    }

    /// Write `points.arrow`.
    ///
    /// # Errors
    /// On I/O failure, naming the file.
    pub fn write(&self, path: &Path) -> Result<(), StageError> {
        let meta =
            serde_json::to_string(&self.meta).map_err(|e| StageError::Failed(e.to_string()))?;
        let mut fields = vec![Field::new("voxel", DataType::UInt32, false)];
        for n in ["x_m", "y_m", "z_m", "normal_x", "normal_y", "normal_z"] {
            fields.push(Field::new(n, DataType::Float32, false));
        }
        fields.push(Field::new("points", DataType::UInt32, false));
        let schema = Arc::new(
            Schema::new(fields).with_metadata(std::collections::HashMap::from([(
                "affmap.points".to_owned(),
                meta,
            )])),
        );
        let mut cols: Vec<ArrayRef> = vec![Arc::new(UInt32Array::from(self.voxels()))];
        for a in 0..3 {
            cols.push(Arc::new(Float32Array::from(
                self.pos.iter().map(|p| p[a]).collect::<Vec<_>>(),
            )));
        }
        for a in 0..3 {
            cols.push(Arc::new(Float32Array::from(
                self.normal.iter().map(|n| n[a]).collect::<Vec<_>>(),
            )));
        }
        cols.push(Arc::new(UInt32Array::from(self.weight.clone())));
        let batch = RecordBatch::try_new(schema.clone(), cols)
            .map_err(|e| StageError::Failed(e.to_string()))?;
        write_ipc(path, &schema, &batch)
    }

    /// Read `points.arrow`.
    ///
    /// # Errors
    /// If the file is missing, of another format, or its voxels are out of order or range.
    pub fn read(path: &Path) -> Result<Self, StageError> {
        let bad = |m: String| StageError::invalid_input(path, m);
        let (r, meta) = open_ipc(path, "affmap.points")?;
        let meta: PointsMeta = serde_json::from_str(&meta)
            .map_err(|e| bad(format!("bad affmap.points metadata: {e}")))?;
        if meta.format_version != POINTS_FORMAT {
            return Err(bad(format!(
                "points format {} (this affmap reads {POINTS_FORMAT}); rerun voxelise",
                meta.format_version
            )));
        }
        let total: usize = meta.dims.iter().product();
        let (mut vox, mut cols, mut weight) = (Vec::new(), vec![Vec::new(); 6], Vec::new());
        for b in r {
            let b = b.map_err(|e| bad(e.to_string()))?;
            let u = |n: &str| typed::<UInt32Array>(&b, n, path).map(|a| a.values().to_vec());
            vox.extend(u("voxel")?);
            weight.extend(u("points")?);
            for (c, n) in cols
                .iter_mut()
                .zip(["x_m", "y_m", "z_m", "normal_x", "normal_y", "normal_z"])
            {
                c.extend(typed::<Float32Array>(&b, n, path)?.values().iter().copied());
            }
        }
        let mut start = vec![0u32; total + 1];
        for (i, v) in vox.iter().enumerate() {
            let v = *v as usize;
            if v >= total || (i > 0 && (vox[i - 1] as usize) > v) {
                return Err(bad(format!(
                    "row {i}: voxel {v} is out of order or outside the {total} voxels of dims {:?}",
                    meta.dims
                )));
            }
            start[v + 1] += 1;
        }
        for k in 0..total {
            start[k + 1] += start[k];
        }
        let n = vox.len();
        Ok(Self {
            meta,
            start,
            pos: (0..n)
                .map(|i| [cols[0][i], cols[1][i], cols[2][i]])
                .collect(),
            normal: (0..n)
                .map(|i| [cols[3][i], cols[4][i], cols[5][i]])
                .collect(),
            weight,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_come_in_voxel_order_merge_within_voxels_and_read_back() {
        // A 2 × 1 × 1 grid of 0.1 m voxels; merge cubes of 0.05 m.
        let pts = vec![
            [0.16, 0.01, 0.01], // voxel 1, cube (3, 0, 0)
            [0.01, 0.01, 0.01], // voxel 0, cube (0, 0, 0)
            [0.02, 0.02, 0.02], // voxel 0, cube (0, 0, 0)
            [0.07, 0.01, 0.01], // voxel 0, cube (1, 0, 0)
            [0.17, 0.03, 0.01], // voxel 1, cube (3, 0, 0)
            [0.5, 0.5, 0.5],    // dropped
        ];
        let normals = vec![
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, -1.0],
            [0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0],
        ];
        let voxel_of = |i: usize| match i {
            0 | 4 => Some(1),
            5 => None,
            _ => Some(0),
        };
        let each = CellPoints::build(&pts, &normals, &voxel_of, 0.1, [0.0; 3], [2, 1, 1], 0.0);
        assert_eq!(each.start, vec![0, 3, 5]);
        assert_eq!(each.weight, vec![1; 5]);
        // Voxel 0's points in input order, then voxel 1's.
        assert_eq!(each.pos[0], [0.01, 0.01, 0.01]);
        assert_eq!(each.pos[3], [0.16, 0.01, 0.01]);
        assert_eq!((each.meta.points_kept, each.meta.points_dropped), (5, 1));
        let merged = CellPoints::build(&pts, &normals, &voxel_of, 0.1, [0.0; 3], [2, 1, 1], 0.05);
        assert_eq!(merged.start, vec![0, 2, 3]);
        assert_eq!(merged.weight, vec![2, 1, 2]);
        assert_eq!(merged.pos[0], [0.015, 0.015, 0.015]);
        assert_eq!(merged.normal[0], [0.0, 0.5, 0.5]);
        assert_eq!(merged.normal[2], [0.5, 0.0, 0.0]);
        let d = tempfile::tempdir().unwrap();
        for c in [each, merged] {
            let p = points_file(d.path());
            c.write(&p).unwrap();
            assert_eq!(CellPoints::read(&p).unwrap(), c);
        }
    }
}
