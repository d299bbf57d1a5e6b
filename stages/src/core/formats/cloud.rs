//! The scene cloud: one registered point cloud per scene, in the scene's map frame, as a
//! Parquet file that pandas, polars and DuckDB read directly.
//!
//! Columns: `x`, `y`, `z` (float64, metres, map frame), `frame` (uint32, index of the source
//! message), and whichever attributes the source carried: `r`, `g`, `b` (uint8),
//! `intensity` (float32), `normal_x`, `normal_y`, `normal_z` (float32, map frame), then any
//! per-point properties the scan carried (a PLY `label`, a LAS `classification`, an NPZ
//! `instance`), each under its source name in the type it was stored in. File
//! key-value metadata holds `affmap.*` entries (source file, frames used, point counts), the
//! JSON in `affmap.cloud`; the Arrow schema's metadata holds the same entries (pyarrow's
//! `read_table(...).schema.metadata`, polars). [`CloudWriter`] writes a cloud piece by piece.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, Float32Array, Float64Array, RecordBatch, UInt8Array, UInt32Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::arrow_writer::ArrowWriterOptions;
use parquet::arrow::{ARROW_SCHEMA_META_KEY, ArrowWriter, encode_arrow_schema};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use pipeline::StageError;

pub use super::values::{Extra, Kind, Values};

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
    /// The source's other per-point properties, in its order.
    pub extra: Vec<Extra>,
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
        for e in &mut self.extra {
            e.values.retain_mask(keep);
        }
    }
    /// Append `other`'s points (its columns must be these; others are left out).
    pub fn append(&mut self, other: &SceneCloud) {
        self.x.extend_from_slice(&other.x);
        self.y.extend_from_slice(&other.y);
        self.z.extend_from_slice(&other.z);
        self.frame.extend_from_slice(&other.frame);
        if let (Some(a), Some(b)) = (&mut self.rgb, &other.rgb) {
            a.extend_from_slice(b);
        }
        if let (Some(a), Some(b)) = (&mut self.intensity, &other.intensity) {
            a.extend_from_slice(b);
        }
        if let (Some(a), Some(b)) = (&mut self.normals, &other.normals) {
            a.extend_from_slice(b);
        }
        for (a, b) in self.extra.iter_mut().zip(&other.extra) {
            a.values.extend(&b.values);
        }
    }
    /// The names and kinds of the extra columns.
    pub fn extra_kinds(&self) -> Vec<(String, Kind)> {
        self.extra
            .iter()
            .map(|e| (e.name.clone(), e.values.kind()))
            .collect()
    }
}

/// The column names a scene cloud gives its own columns; an extra property may not take one.
pub const RESERVED_COLUMNS: &[&str] = &[
    "x",
    "y",
    "z",
    "frame",
    "r",
    "g",
    "b",
    "intensity",
    "normal_x",
    "normal_y",
    "normal_z",
];

fn pq_err(path: &Path, e: impl std::fmt::Display) -> StageError {
    StageError::invalid_input(path, format!("parquet: {e}"))
}

/// Rows per Parquet row group.
pub const ROW_GROUP: usize = 1 << 20;

/// Which attribute columns a scene cloud carries beside x, y, z and frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Columns {
    /// `r`, `g`, `b`.
    pub rgb: bool,
    /// `intensity`.
    pub intensity: bool,
    /// `normal_x`, `normal_y`, `normal_z`.
    pub normals: bool,
}

impl Columns {
    /// The columns `cloud` carries.
    pub fn of(cloud: &SceneCloud) -> Self {
        Self {
            rgb: cloud.rgb.is_some(),
            intensity: cloud.intensity.is_some(),
            normals: cloud.normals.is_some(),
        }
    }
}

/// Writes a scene cloud to Parquet a piece at a time (row groups of [`ROW_GROUP`] rows), so a
/// cloud never has to be held whole; the metadata, known only at the end, goes in at
/// [`Self::finish`] — as `affmap.*` file key-value entries and in the Arrow schema's metadata
/// (what pyarrow's `read_table(...).schema.metadata` and polars show).
pub struct CloudWriter {
    path: std::path::PathBuf,
    schema: Arc<Schema>,
    columns: Columns,
    extra: Vec<(String, Kind)>,
    w: ArrowWriter<File>,
    rows: u64,
}

impl CloudWriter {
    /// Create `path` for a cloud with `columns`.
    ///
    /// # Errors
    /// If the file cannot be created.
    pub fn create(path: &Path, columns: Columns) -> Result<Self, StageError> {
        Self::create_with_extra(path, columns, Vec::new())
    }
    /// Create `path` for a cloud with `columns` and the extra columns `extra` (names not in
    /// [`RESERVED_COLUMNS`], each once).
    ///
    /// # Errors
    /// If the file cannot be created, or an extra column's name is reserved or repeated.
    pub fn create_with_extra(
        path: &Path,
        columns: Columns,
        extra: Vec<(String, Kind)>,
    ) -> Result<Self, StageError> {
        for (i, (n, _)) in extra.iter().enumerate() {
            if RESERVED_COLUMNS.contains(&n.as_str()) || extra[..i].iter().any(|(m, _)| m == n) {
                return Err(StageError::invalid_input(
                    path,
                    format!(
                        "the extra column {n:?} is {} a column of the scene cloud",
                        if RESERVED_COLUMNS.contains(&n.as_str()) {
                            "already"
                        } else {
                            "twice"
                        }
                    ),
                ));
            }
        }
        let mut fields = vec![
            Field::new("x", DataType::Float64, false),
            Field::new("y", DataType::Float64, false),
            Field::new("z", DataType::Float64, false),
            Field::new("frame", DataType::UInt32, false),
        ];
        if columns.rgb {
            for n in ["r", "g", "b"] {
                fields.push(Field::new(n, DataType::UInt8, false));
            }
        }
        if columns.intensity {
            fields.push(Field::new("intensity", DataType::Float32, false));
        }
        if columns.normals {
            for n in ["normal_x", "normal_y", "normal_z"] {
                fields.push(Field::new(n, DataType::Float32, false));
            }
        }
        for (n, k) in &extra {
            fields.push(Field::new(n, k.data_type(), false));
        }
        let schema = Arc::new(Schema::new(fields));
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
            props =
                props.set_column_encoding(c.into(), parquet::basic::Encoding::BYTE_STREAM_SPLIT);
        }
        // The Arrow schema (with the metadata) is encoded at the end, by `finish`.
        let options = ArrowWriterOptions::new()
            .with_properties(props.build())
            .with_skip_arrow_metadata(true);
        let file = File::create(path).map_err(|e| StageError::io("create", path, e))?;
        let w = ArrowWriter::try_new_with_options(file, schema.clone(), options)
            .map_err(|e| pq_err(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            schema,
            columns,
            extra,
            w,
            rows: 0,
        })
    }
    /// Append the points of `part` (its metadata is not read; its columns must be the
    /// writer's).
    ///
    /// # Errors
    /// If `part` carries other columns than the writer's, or on I/O failure.
    pub fn write(&mut self, part: &SceneCloud) -> Result<(), StageError> {
        let path = &self.path;
        if Columns::of(part) != self.columns {
            return Err(StageError::invalid_input(
                path,
                format!(
                    "a piece of the cloud carries columns {:?}, the file {:?}",
                    Columns::of(part),
                    self.columns
                ),
            ));
        }
        if part.extra_kinds() != self.extra {
            return Err(StageError::invalid_input(
                path,
                format!(
                    "a piece of the cloud carries extra columns {:?}, the file {:?}",
                    part.extra_kinds(),
                    self.extra
                ),
            ));
        }
        let n = part.len();
        let mut start = 0;
        while start < n {
            let len = (n - start).min(ROW_GROUP);
            let r = start..start + len;
            let mut cols: Vec<ArrayRef> = vec![
                Arc::new(Float64Array::from(part.x[r.clone()].to_vec())),
                Arc::new(Float64Array::from(part.y[r.clone()].to_vec())),
                Arc::new(Float64Array::from(part.z[r.clone()].to_vec())),
                Arc::new(UInt32Array::from(part.frame[r.clone()].to_vec())),
            ];
            if let Some(rgb) = &part.rgb {
                for i in 0..3 {
                    cols.push(Arc::new(UInt8Array::from(
                        rgb[r.clone()].iter().map(|c| c[i]).collect::<Vec<_>>(),
                    )));
                }
            }
            if let Some(v) = &part.intensity {
                cols.push(Arc::new(Float32Array::from(v[r.clone()].to_vec())));
            }
            if let Some(nv) = &part.normals {
                for i in 0..3 {
                    cols.push(Arc::new(Float32Array::from(
                        nv[r.clone()].iter().map(|c| c[i]).collect::<Vec<_>>(),
                    )));
                }
            }
            for e in &part.extra {
                cols.push(e.values.array(r.clone()));
            }
            let batch =
                RecordBatch::try_new(self.schema.clone(), cols).map_err(|e| pq_err(path, e))?;
            self.w.write(&batch).map_err(|e| pq_err(path, e))?;
            start += len;
        }
        self.rows += n as u64;
        Ok(())
    }
    /// Close the file with `metadata` (keys without the `affmap.` prefix); returns the rows
    /// written.
    ///
    /// # Errors
    /// On I/O failure.
    pub fn finish(mut self, metadata: &BTreeMap<String, String>) -> Result<u64, StageError> {
        let prefixed: std::collections::HashMap<String, String> = metadata
            .iter()
            .map(|(k, v)| (format!("affmap.{k}"), v.clone()))
            .collect();
        let mut sorted: Vec<(&String, &String)> = prefixed.iter().collect();
        sorted.sort();
        for (k, v) in sorted {
            self.w
                .append_key_value_metadata(KeyValue::new(k.clone(), v.clone()));
        }
        let schema = self.schema.as_ref().clone().with_metadata(prefixed);
        self.w.append_key_value_metadata(KeyValue::new(
            ARROW_SCHEMA_META_KEY.to_owned(),
            encode_arrow_schema(&schema),
        ));
        self.w.close().map_err(|e| pq_err(&self.path, e))?;
        Ok(self.rows)
    }
}

/// Write `cloud` to `path`.
///
/// # Errors
/// On I/O failure.
pub fn write_parquet(path: &Path, cloud: &SceneCloud) -> Result<u64, StageError> {
    let mut w = CloudWriter::create_with_extra(path, Columns::of(cloud), cloud.extra_kinds())?;
    w.write(cloud)?;
    w.finish(&cloud.metadata)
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
        let schema = batch.schema();
        for (f, c) in schema.fields().iter().zip(batch.columns()) {
            if RESERVED_COLUMNS.contains(&f.name().as_str()) {
                continue;
            }
            let Some(v) = Values::from_array(c.as_ref()) else {
                continue;
            };
            match cloud.extra.iter_mut().find(|e| e.name == *f.name()) {
                Some(e) => e.values.extend(&v),
                None => cloud.extra.push(Extra {
                    name: f.name().clone(),
                    values: v,
                }),
            }
        }
    }
    Ok(cloud)
}

/// One source message of a cloud, as `ingest_mcap` records it in the `affmap.cloud`
/// metadata's `frames` list (the `frame` column indexes this list).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CloudFrame {
    /// The message header's frame id (without a leading '/').
    pub frame_id: String,
    /// Its rows (1 for an unorganised cloud).
    pub height: u32,
    /// Its index in the file.
    pub message_index: u64,
    /// Points in the message, valid or not.
    pub points: u64,
    /// Header stamp, nanoseconds since the epoch.
    pub stamp_ns: i64,
    /// Target (map) frame ← cloud frame, 4×4 row-major: where the sensor was.
    pub target_from_cloud: [[f64; 4]; 4],
    /// Topic.
    pub topic: String,
    /// Its index among the topic's messages.
    pub topic_message: u64,
    /// Points with finite coordinates.
    pub valid_points: usize,
}

/// The source messages recorded in a cloud's `affmap.cloud` metadata; `None` when the cloud
/// records none (it was not ingested from a recording).
///
/// # Errors
/// When the metadata is present but is not what `ingest_mcap` writes.
pub fn cloud_frames(cloud: &SceneCloud) -> Result<Option<Vec<CloudFrame>>, String> {
    #[derive(serde::Deserialize)]
    struct Frames {
        frames: Option<Vec<CloudFrame>>,
    }
    let Some(text) = cloud.metadata.get("cloud") else {
        return Ok(None);
    };
    let f: Frames = serde_json::from_str(text).map_err(|e| {
        format!("the cloud's affmap.cloud metadata is malformed ({e}); rerun ingest_mcap")
    })?;
    Ok(f.frames)
}

/// The path of the scene cloud inside an `ingest_mcap` artefact's `cloud` slot.
pub fn cloud_file(slot_dir: &Path) -> std::path::PathBuf {
    slot_dir.join("cloud.parquet")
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
            extra: vec![Extra {
                name: "label".into(),
                values: Values::U16(vec![3, 65535]),
            }],
            metadata: BTreeMap::from([("source".to_owned(), "x.mcap".to_owned())]),
        };
        write_parquet(&p, &cloud).unwrap();
        assert_eq!(read_parquet(&p).unwrap(), cloud);
        // The metadata is in the Arrow schema too (what pyarrow and polars show).
        let b = ParquetRecordBatchReaderBuilder::try_new(File::open(&p).unwrap()).unwrap();
        assert_eq!(
            b.schema()
                .metadata()
                .get("affmap.source")
                .map(String::as_str),
            Some("x.mcap")
        );
        // Written a piece at a time, the file reads back as the whole.
        let mut w =
            CloudWriter::create_with_extra(&p, Columns::of(&cloud), cloud.extra_kinds()).unwrap();
        assert!(
            CloudWriter::create_with_extra(&p, Columns::of(&cloud), vec![("z".into(), Kind::F32)])
                .is_err()
        );
        for i in 0..2 {
            let mut one = cloud.clone();
            one.retain_mask(&[i == 0, i == 1]);
            w.write(&one).unwrap();
        }
        assert!(w.write(&SceneCloud::default()).is_err(), "other columns");
        assert_eq!(w.finish(&cloud.metadata).unwrap(), 2);
        assert_eq!(read_parquet(&p).unwrap(), cloud);
        let empty = SceneCloud::default();
        write_parquet(&p, &empty).unwrap();
        assert_eq!(read_parquet(&p).unwrap(), empty);
    }
}
