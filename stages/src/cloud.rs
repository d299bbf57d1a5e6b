//! The scene cloud: one registered point cloud per scene, in the scene's map frame, as a
//! Parquet file that pandas, polars and DuckDB read directly.
//!
//! Columns: `x`, `y`, `z` (float64, metres, map frame), `frame` (uint32, index of the source
//! message), and whichever attributes the source carried: `r`, `g`, `b` (uint8),
//! `intensity` (float32), `normal_x`, `normal_y`, `normal_z` (float32, map frame). File
//! key-value metadata holds `affmap.*` entries (source file, frames used, point counts), the
//! JSON in `affmap.cloud`.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, Float32Array, Float64Array, RecordBatch, UInt8Array, UInt32Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use pipeline::StageError;

/// A registered point cloud.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneCloud {
    /// X, metres.
    pub x: Vec<f64>,
    /// Y, metres.
    pub y: Vec<f64>,
    /// Z, metres.
    pub z: Vec<f64>,
    /// Source message index of each point.
    pub frame: Vec<u32>,
    /// Colour, if the source had `rgb` or `rgba`.
    pub rgb: Option<Vec<[u8; 3]>>,
    /// Intensity, if the source had it.
    pub intensity: Option<Vec<f32>>,
    /// Normals in the map frame, if the source had them.
    pub normals: Option<Vec<[f32; 3]>>,
    /// `affmap.*` metadata (key without the prefix).
    pub metadata: BTreeMap<String, String>,
}

impl SceneCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.x.len()
    }
    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    /// Keep the points where `keep` is true.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        fn filt<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                let k = keep.get(i).copied().unwrap_or(false);
                i += 1;
                k
            });
        }
        filt(&mut self.x, keep);
        filt(&mut self.y, keep);
        filt(&mut self.z, keep);
        filt(&mut self.frame, keep);
        if let Some(v) = &mut self.rgb {
            filt(v, keep);
        }
        if let Some(v) = &mut self.intensity {
            filt(v, keep);
        }
        if let Some(v) = &mut self.normals {
            filt(v, keep);
        }
    }
}

fn pq_err(path: &Path, e: impl std::fmt::Display) -> StageError {
    StageError::invalid_input(path, format!("parquet: {e}"))
}

/// Rows per Parquet row group.
pub const ROW_GROUP: usize = 1 << 20;

/// Write `cloud` to `path`.
///
/// # Errors
/// On I/O failure.
pub fn write_parquet(path: &Path, cloud: &SceneCloud) -> Result<u64, StageError> {
    let mut fields = vec![
        Field::new("x", DataType::Float64, false),
        Field::new("y", DataType::Float64, false),
        Field::new("z", DataType::Float64, false),
        Field::new("frame", DataType::UInt32, false),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(Float64Array::from(cloud.x.clone())),
        Arc::new(Float64Array::from(cloud.y.clone())),
        Arc::new(Float64Array::from(cloud.z.clone())),
        Arc::new(UInt32Array::from(cloud.frame.clone())),
    ];
    if let Some(rgb) = &cloud.rgb {
        for (i, n) in ["r", "g", "b"].iter().enumerate() {
            fields.push(Field::new(*n, DataType::UInt8, false));
            cols.push(Arc::new(UInt8Array::from(
                rgb.iter().map(|c| c[i]).collect::<Vec<_>>(),
            )));
        }
    }
    if let Some(v) = &cloud.intensity {
        fields.push(Field::new("intensity", DataType::Float32, false));
        cols.push(Arc::new(Float32Array::from(v.clone())));
    }
    if let Some(nv) = &cloud.normals {
        for (i, n) in ["normal_x", "normal_y", "normal_z"].iter().enumerate() {
            fields.push(Field::new(*n, DataType::Float32, false));
            cols.push(Arc::new(Float32Array::from(
                nv.iter().map(|c| c[i]).collect::<Vec<_>>(),
            )));
        }
    }
    let schema = Arc::new(Schema::new(fields));
    let kv: Vec<KeyValue> = cloud
        .metadata
        .iter()
        .map(|(k, v)| KeyValue::new(format!("affmap.{k}"), v.clone()))
        .collect();
    // Coordinates are nearly all distinct: dictionary encoding only costs time before the
    // writer falls back, so it is off; byte-stream-split makes the floats compress well.
    let mut props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).unwrap_or_default()))
        .set_dictionary_enabled(false)
        .set_max_row_group_row_count(Some(ROW_GROUP));
    for c in [
        "x",
        "y",
        "z",
        "intensity",
        "normal_x",
        "normal_y",
        "normal_z",
    ] {
        props = props.set_column_encoding(c.into(), parquet::basic::Encoding::BYTE_STREAM_SPLIT);
    }
    let props = props.set_key_value_metadata(Some(kv)).build();
    let file = File::create(path).map_err(|e| StageError::io("create", path, e))?;
    let mut w =
        ArrowWriter::try_new(file, schema.clone(), Some(props)).map_err(|e| pq_err(path, e))?;
    let n = cloud.len();
    let mut start = 0;
    while start < n || (n == 0 && start == 0) {
        let len = (n - start).min(ROW_GROUP);
        let batch = RecordBatch::try_new(
            schema.clone(),
            cols.iter().map(|c| c.slice(start, len)).collect(),
        )
        .map_err(|e| pq_err(path, e))?;
        w.write(&batch).map_err(|e| pq_err(path, e))?;
        start += len;
        if n == 0 {
            break;
        }
    }
    w.close().map_err(|e| pq_err(path, e))?;
    Ok(n as u64)
}

fn col<'a, T: 'static>(
    batch: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<Option<&'a T>, StageError> {
    match batch.column_by_name(name) {
        None => Ok(None),
        Some(c) => c.as_any().downcast_ref::<T>().map(Some).ok_or_else(|| {
            StageError::invalid_input(
                path,
                format!(
                    "column {name:?} has type {}, not the scene-cloud type",
                    c.data_type()
                ),
            )
        }),
    }
}

/// Read a scene cloud written by [`write_parquet`].
///
/// # Errors
/// If the file is missing, not Parquet, or lacks the x/y/z columns.
pub fn read_parquet(path: &Path) -> Result<SceneCloud, StageError> {
    let file = File::open(path).map_err(|e| StageError::io("open", path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| pq_err(path, e))?;
    let mut cloud = SceneCloud::default();
    if let Some(kv) = builder.metadata().file_metadata().key_value_metadata() {
        for e in kv {
            if let (Some(k), Some(v)) = (e.key.strip_prefix("affmap."), &e.value) {
                cloud.metadata.insert(k.to_owned(), v.clone());
            }
        }
    }
    let reader = builder
        .with_batch_size(ROW_GROUP)
        .build()
        .map_err(|e| pq_err(path, e))?;
    for batch in reader {
        let batch = batch.map_err(|e| pq_err(path, e))?;
        let need = |n: &str| -> Result<&Float64Array, StageError> {
            col::<Float64Array>(&batch, n, path)?.ok_or_else(|| {
                StageError::invalid_input(path, format!("scene cloud has no column {n:?}"))
            })
        };
        cloud.x.extend(need("x")?.values().iter());
        cloud.y.extend(need("y")?.values().iter());
        cloud.z.extend(need("z")?.values().iter());
        match col::<UInt32Array>(&batch, "frame", path)? {
            Some(f) => cloud.frame.extend(f.values().iter()),
            None => cloud.frame.extend(std::iter::repeat_n(0, batch.num_rows())),
        }
        if let (Some(r), Some(g), Some(b)) = (
            col::<UInt8Array>(&batch, "r", path)?,
            col::<UInt8Array>(&batch, "g", path)?,
            col::<UInt8Array>(&batch, "b", path)?,
        ) {
            let v = cloud.rgb.get_or_insert_with(Vec::new);
            v.extend((0..r.len()).map(|i| [r.value(i), g.value(i), b.value(i)]));
        }
        if let Some(i) = col::<Float32Array>(&batch, "intensity", path)? {
            cloud
                .intensity
                .get_or_insert_with(Vec::new)
                .extend(i.values().iter());
        }
        if let (Some(x), Some(y), Some(z)) = (
            col::<Float32Array>(&batch, "normal_x", path)?,
            col::<Float32Array>(&batch, "normal_y", path)?,
            col::<Float32Array>(&batch, "normal_z", path)?,
        ) {
            let v = cloud.normals.get_or_insert_with(Vec::new);
            v.extend((0..x.len()).map(|i| [x.value(i), y.value(i), z.value(i)]));
        }
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("c.parquet");
        let cloud = SceneCloud {
            x: vec![1.0, 2.0],
            y: vec![3.0, 4.0],
            z: vec![5.0, 6.0],
            frame: vec![0, 1],
            rgb: Some(vec![[1, 2, 3], [4, 5, 6]]),
            intensity: None,
            normals: Some(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
            metadata: BTreeMap::from([("source".to_owned(), "x.mcap".to_owned())]),
        };
        write_parquet(&p, &cloud).unwrap();
        assert_eq!(read_parquet(&p).unwrap(), cloud);
        let empty = SceneCloud::default();
        write_parquet(&p, &empty).unwrap();
        assert_eq!(read_parquet(&p).unwrap(), empty);
    }
}
