//! The voxel-grid artefact: a dense C-order grid (index = (ix·ny + iy)·nz + iz) stored as an
//! Arrow IPC file, `grid.arrow`, one row per voxel, so Python loads it with
//! `pyarrow.ipc.open_file(...).read_all()` (or `polars.read_ipc`) and reshapes each column to
//! `(nx, ny, nz)`.
//!
//! Columns: `count` (uint32, points in the voxel), `occupied` (bool, OC), `horizontal` and
//! `vertical` (bool, OC_h and OC_v), `dt_m` (float32, DT of the configured occupancy, metres),
//! `dt_h_m` (float32, DT of OC_h alone), `normal_x/y/z` (float32, mean oriented point normal,
//! 0 where empty). Schema metadata `affmap.grid` is JSON: format version, voxel size, origin
//! (the min corner of voxel (0,0,0), aligned frame), dims, the index order, the frame, and
//! `aligned_from_map` (4×4, row-major) that maps the scene's map frame into the grid's
//! floor-aligned frame.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, BooleanArray, Float32Array, RecordBatch, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::ipc::reader::FileReader;
use arrow::ipc::writer::FileWriter;
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

use pipeline::StageError;

/// Format version of `grid.arrow`.
pub const GRID_FORMAT: u32 = 1;

/// Self-description stored with the grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridMeta {
    /// [`GRID_FORMAT`].
    pub format_version: u32,
    /// Voxel edge, metres.
    pub voxel_size_m: f64,
    /// Min corner of voxel (0, 0, 0), metres, aligned frame.
    pub origin_m: [f64; 3],
    /// (nx, ny, nz).
    pub dims: [usize; 3],
    /// Always `"C: index = (ix*ny + iy)*nz + iz"`.
    pub order: String,
    /// Map frame name of the source cloud.
    pub frame: String,
    /// Map → aligned frame, 4×4 row-major.
    pub aligned_from_map: [[f64; 4]; 4],
    /// Minimum points for a voxel to be occupied.
    pub min_points_per_voxel: u32,
    /// Which occupancy `dt_m` is computed from: `occupied` or `horizontal`.
    pub dt_source: String,
    /// Free-form facts: floor fit, counts, room extent.
    pub info: serde_json::Value,
}

/// The room's recorded extent (aligned frame, metres: the cloud's points after cropping), as
/// `voxelise` records it in [`GridMeta::info`]; poses stand on the voxel columns inside it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridExtent {
    /// Minimum corner.
    pub extent_min_m: [f64; 3],
    /// Maximum corner.
    pub extent_max_m: [f64; 3],
}

/// [`GridMeta::info`] as `voxelise` writes it (keys in the file's, alphabetical, order once
/// serialised through a JSON value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridInfo {
    /// The recorded extent.
    #[serde(flatten)]
    pub extent: GridExtent,
    /// The floor fit (null when floor alignment is off).
    pub floor: serde_json::Value,
    /// `sensor` or `inward`.
    pub normal_orientation: String,
    /// Occupied voxels.
    pub occupied_voxels: usize,
    /// Cloud points voxelised.
    pub points: usize,
    /// Of those, points with a normal.
    pub points_with_normals: usize,
}

impl GridMeta {
    /// The recorded extent; `None` for a grid made without a cloud ([`Grid::from_occupancy`]
    /// with a null `info`), where every column counts.
    ///
    /// # Errors
    /// When `info` is present but holds no well-formed extent (a grid from another writer).
    pub fn extent(&self) -> Result<Option<GridExtent>, String> {
        if self.info.is_null() {
            return Ok(None);
        }
        serde_json::from_value(self.info.clone())
            .map(Some)
            .map_err(|e| {
                format!("the grid's info has no well-formed room extent ({e}); rerun voxelise")
            })
    }
}

/// A voxel grid with its layers.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Description.
    pub meta: GridMeta,
    /// Points per voxel.
    pub count: Vec<u32>,
    /// OC.
    pub occupied: Vec<bool>,
    /// OC_h.
    pub horizontal: Vec<bool>,
    /// OC_v.
    pub vertical: Vec<bool>,
    /// DT of the configured occupancy, metres.
    pub dt: Vec<f32>,
    /// DT of OC_h, metres.
    pub dt_h: Vec<f32>,
    /// Mean oriented normal per voxel.
    pub normal: Vec<[f32; 3]>,
}

/// The index order, as written in [`GridMeta::order`].
pub const ORDER: &str = "C: index = (ix*ny + iy)*nz + iz";

/// The identity transform, row-major.
pub const IDENTITY: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

impl Grid {
    /// A grid from an occupancy and per-voxel normals alone (tests, benchmarks, tools): one
    /// point per occupied voxel, DT of that occupancy, no surface maps (so `dt_h_m` is +∞),
    /// the map frame already floor-aligned.
    pub fn from_occupancy(
        voxel_size_m: f64,
        origin_m: [f64; 3],
        dims: [usize; 3],
        occupied: Vec<bool>,
        normal: Vec<[f32; 3]>,
        info: serde_json::Value,
    ) -> Self {
        let n = occupied.len();
        let dt = crate::core::edt::edt(&occupied, dims, [voxel_size_m; 3])
            .into_iter()
            .map(|d| d as f32)
            .collect();
        Self {
            meta: GridMeta {
                format_version: GRID_FORMAT,
                voxel_size_m,
                origin_m,
                dims,
                order: ORDER.into(),
                frame: "map".into(),
                aligned_from_map: IDENTITY,
                min_points_per_voxel: 1,
                dt_source: "occupied".into(),
                info,
            },
            count: occupied.iter().map(|o| u32::from(*o)).collect(),
            horizontal: vec![false; n],
            vertical: vec![false; n],
            dt_h: vec![f32::INFINITY; n],
            occupied,
            dt,
            normal,
        }
    }
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.count.len()
    }
    /// Whether the grid has no voxels.
    pub fn is_empty(&self) -> bool {
        self.count.is_empty()
    }
    /// Flat index of voxel (ix, iy, iz).
    pub fn index(&self, ix: usize, iy: usize, iz: usize) -> usize {
        let [_, ny, nz] = self.meta.dims;
        (ix * ny + iy) * nz + iz
    }
    /// The voxel containing aligned-frame point `p`, if inside the grid.
    pub fn voxel_of(&self, p: [f64; 3]) -> Option<[usize; 3]> {
        let mut v = [0usize; 3];
        for a in 0..3 {
            let f = ((p[a] - self.meta.origin_m[a]) / self.meta.voxel_size_m).floor();
            if f < 0.0 || f >= self.meta.dims[a] as f64 {
                return None;
            }
            v[a] = f as usize;
        }
        Some(v)
    }
    /// DT at `p` (nearest voxel). Outside the grid: the DT of the nearest border voxel plus
    /// the distance from `p` to that voxel's centre — an upper bound on the true distance
    /// that grows as `p` leaves the grid, so skeletons outside the room look free, not
    /// obstructed. +∞ if the grid has no occupied voxel.
    pub fn dt_at(&self, p: [f64; 3]) -> f64 {
        let v = self.meta.voxel_size_m;
        let mut idx = [0usize; 3];
        let mut extra = 0.0;
        for a in 0..3 {
            let f = ((p[a] - self.meta.origin_m[a]) / v).floor();
            let i = f.clamp(0.0, self.meta.dims[a] as f64 - 1.0);
            idx[a] = i as usize;
            if f != i {
                let c = self.meta.origin_m[a] + (i + 0.5) * v;
                extra += (p[a] - c).powi(2);
            }
        }
        f64::from(self.dt[self.index(idx[0], idx[1], idx[2])]) + extra.sqrt()
    }
    /// Write `grid.arrow`.
    ///
    /// # Errors
    /// On I/O failure.
    pub fn write(&self, path: &Path) -> Result<(), StageError> {
        let meta =
            serde_json::to_string(&self.meta).map_err(|e| StageError::Failed(e.to_string()))?;
        let fields = vec![
            Field::new("count", DataType::UInt32, false),
            Field::new("occupied", DataType::Boolean, false),
            Field::new("horizontal", DataType::Boolean, false),
            Field::new("vertical", DataType::Boolean, false),
            Field::new("dt_m", DataType::Float32, false),
            Field::new("dt_h_m", DataType::Float32, false),
            Field::new("normal_x", DataType::Float32, false),
            Field::new("normal_y", DataType::Float32, false),
            Field::new("normal_z", DataType::Float32, false),
        ];
        let schema = Arc::new(
            Schema::new(fields).with_metadata(std::collections::HashMap::from([(
                "affmap.grid".to_owned(),
                meta,
            )])),
        );
        let cols: Vec<ArrayRef> = vec![
            Arc::new(UInt32Array::from(self.count.clone())),
            Arc::new(BooleanArray::from(self.occupied.clone())),
            Arc::new(BooleanArray::from(self.horizontal.clone())),
            Arc::new(BooleanArray::from(self.vertical.clone())),
            Arc::new(Float32Array::from(self.dt.clone())),
            Arc::new(Float32Array::from(self.dt_h.clone())),
            Arc::new(Float32Array::from(
                self.normal.iter().map(|n| n[0]).collect::<Vec<_>>(),
            )),
            Arc::new(Float32Array::from(
                self.normal.iter().map(|n| n[1]).collect::<Vec<_>>(),
            )),
            Arc::new(Float32Array::from(
                self.normal.iter().map(|n| n[2]).collect::<Vec<_>>(),
            )),
        ];
        let batch = RecordBatch::try_new(schema.clone(), cols)
            .map_err(|e| StageError::Failed(e.to_string()))?;
        write_ipc(path, &schema, &batch)
    }
    /// Read `grid.arrow`.
    ///
    /// # Errors
    /// If the file is missing or not a grid of this format.
    pub fn read(path: &Path) -> Result<Self, StageError> {
        let bad = |m: String| StageError::invalid_input(path, m);
        let (r, meta) = open_grid(path)?;
        let mut g = Grid {
            meta,
            count: vec![],
            occupied: vec![],
            horizontal: vec![],
            vertical: vec![],
            dt: vec![],
            dt_h: vec![],
            normal: vec![],
        };
        let mut nx = vec![];
        let mut ny = vec![];
        let mut nz = vec![];
        for b in r {
            let b = b.map_err(|e| bad(e.to_string()))?;
            let u = |n: &str| typed::<UInt32Array>(&b, n, path).map(|a| a.values().to_vec());
            let fl = |n: &str| typed::<Float32Array>(&b, n, path).map(|a| a.values().to_vec());
            let bo = |n: &str| {
                typed::<BooleanArray>(&b, n, path)
                    .map(|a| (0..a.len()).map(|i| a.value(i)).collect::<Vec<_>>())
            };
            g.count.extend(u("count")?);
            g.occupied.extend(bo("occupied")?);
            g.horizontal.extend(bo("horizontal")?);
            g.vertical.extend(bo("vertical")?);
            g.dt.extend(fl("dt_m")?);
            g.dt_h.extend(fl("dt_h_m")?);
            nx.extend(fl("normal_x")?);
            ny.extend(fl("normal_y")?);
            nz.extend(fl("normal_z")?);
        }
        g.normal = (0..nx.len()).map(|i| [nx[i], ny[i], nz[i]]).collect();
        let n: usize = g.meta.dims.iter().product();
        if g.count.len() != n {
            return Err(bad(format!(
                "{} voxels stored, dims {:?} need {n}",
                g.count.len(),
                g.meta.dims
            )));
        }
        Ok(g)
    }
    /// `aligned_from_map` as a matrix.
    pub fn aligned_from_map(&self) -> Matrix4<f64> {
        let m = &self.meta.aligned_from_map;
        Matrix4::from_fn(|r, c| m[r][c])
    }
}

/// Write one record batch as an Arrow IPC file, synced to disk; a full disk or a file-size
/// limit is an error naming the file.
///
/// # Errors
/// On I/O failure.
pub(crate) fn write_ipc(
    path: &Path,
    schema: &Arc<Schema>,
    batch: &RecordBatch,
) -> Result<(), StageError> {
    let f = File::create(path).map_err(|e| StageError::io("create", path, e))?;
    let failed = |e: arrow::error::ArrowError| match e {
        arrow::error::ArrowError::IoError(_, io) => StageError::io("write", path, io),
        other => StageError::Failed(format!("writing {}: {other}", path.display())),
    };
    let mut w = FileWriter::try_new(f, schema).map_err(failed)?;
    w.write(batch).map_err(failed)?;
    w.finish().map_err(failed)?;
    w.into_inner()
        .map_err(failed)?
        .sync_all()
        .map_err(|e| StageError::io("write", path, e))
}

/// Column `name` of a batch read from `path`, as Arrow array type `A`; a missing column or
/// another type is an error naming the file and the column.
///
/// # Errors
/// As above.
pub(crate) fn typed<'b, A: Array + 'static>(
    b: &'b RecordBatch,
    name: &str,
    path: &Path,
) -> Result<&'b A, StageError> {
    b.column_by_name(name)
        .ok_or_else(|| StageError::invalid_input(path, format!("no column {name:?}")))?
        .as_any()
        .downcast_ref::<A>()
        .ok_or_else(|| StageError::invalid_input(path, format!("{name}: wrong type")))
}

/// Open an Arrow IPC file: its reader and the schema metadata under `key` (affmap's JSON
/// self-description).
///
/// # Errors
/// If the file is missing, not Arrow IPC, or has no `key` metadata, naming the file.
/// Open `grid.arrow` and read its metadata (the format checked); the columns are not read.
fn open_grid(path: &Path) -> Result<(FileReader<File>, GridMeta), StageError> {
    let bad = |m: String| StageError::invalid_input(path, m);
    let (r, meta_s) = open_ipc(path, "affmap.grid")?;
    let meta: GridMeta =
        serde_json::from_str(&meta_s).map_err(|e| bad(format!("bad affmap.grid metadata: {e}")))?;
    if meta.format_version != GRID_FORMAT {
        return Err(bad(format!(
            "grid format {} (this affmap reads {GRID_FORMAT}); rerun voxelise",
            meta.format_version
        )));
    }
    Ok((r, meta))
}

impl Grid {
    /// The metadata of `grid.arrow` (dimensions, voxel size, frames) without its columns.
    ///
    /// # Errors
    /// As [`Grid::read`].
    pub fn read_meta(path: &Path) -> Result<GridMeta, StageError> {
        open_grid(path).map(|(_, m)| m)
    }
}

pub(crate) fn open_ipc(path: &Path, key: &str) -> Result<(FileReader<File>, String), StageError> {
    let bad = |m: String| StageError::invalid_input(path, m);
    let f = File::open(path).map_err(|e| StageError::io("open", path, e))?;
    let r = FileReader::try_new(f, None).map_err(|e| bad(format!("not an Arrow IPC file: {e}")))?;
    let meta = r
        .schema()
        .metadata()
        .get(key)
        .cloned()
        .ok_or_else(|| bad(format!("no {key} metadata")))?;
    Ok((r, meta))
}

/// The grid file inside a `voxelise` output slot directory.
pub fn grid_file(slot_dir: &std::path::Path) -> std::path::PathBuf {
    slot_dir.join("grid.arrow")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_names_the_file() {
        let g = Grid::from_occupancy(
            0.1,
            [0.0; 3],
            [40, 40, 20],
            vec![false; 40 * 40 * 20],
            vec![[0.0; 3]; 40 * 40 * 20],
            serde_json::json!({}),
        );
        // /dev/full takes the open and fails every write, as a full disk does.
        let e = g.write(Path::new("/dev/full")).unwrap_err().to_string();
        assert!(
            e.starts_with("write failed: No space left on device") && e.ends_with(": /dev/full"),
            "{e}"
        );
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("grid.arrow");
        g.write(&p).unwrap();
        assert_eq!(Grid::read(&p).unwrap(), g);
    }
}
