//! The one Parquet table writer and reader of affmap's small tables (labels, objects, splits,
//! scores, detections, summaries), and the compression every Parquet file affmap writes uses:
//! zstd at [`ZSTD_LEVEL`]. The feature shards and scene clouds stream through their own
//! writers (row groups as they are made, their own metadata) with the same compression; the
//! shards' two sparse normal-cube list columns alone use [`ZSTD_LEVEL_LISTS`] (measured: a
//! fifth smaller than level 1 for a tenth more write time on a paper room).

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch};
use arrow::datatypes::Schema;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::{WriterProperties, WriterPropertiesBuilder};

use pipeline::StageError;

/// The zstd level of every Parquet column affmap writes, bar [`ZSTD_LEVEL_LISTS`].
pub const ZSTD_LEVEL: i32 = 1;

/// The zstd level of the feature shards' sparse normal-cube list columns.
pub const ZSTD_LEVEL_LISTS: i32 = 3;

/// zstd at `level` (a valid level: 1..=22).
pub fn zstd(level: i32) -> Compression {
    Compression::ZSTD(ZstdLevel::try_new(level).unwrap_or_default())
}

/// Writer properties with affmap's compression ([`ZSTD_LEVEL`]), for writers that add their
/// own settings (row groups, metadata).
pub fn writer_properties() -> WriterPropertiesBuilder {
    WriterProperties::builder().set_compression(zstd(ZSTD_LEVEL))
}

/// Write one record batch as a Parquet file.
///
/// # Errors
/// When the columns do not match the schema, or on write failure; the message names the file.
pub fn write_parquet(
    path: &Path,
    schema: Arc<Schema>,
    cols: Vec<ArrayRef>,
) -> Result<(), StageError> {
    let fail = |e: &dyn std::fmt::Display| {
        StageError::Failed(format!("cannot write {}: {e}", path.display()))
    };
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| fail(&e))?;
    let f = File::create(path).map_err(|e| StageError::io("create", path, e))?;
    let props = writer_properties().build();
    let mut w = ArrowWriter::try_new(f, schema, Some(props)).map_err(|e| fail(&e))?;
    w.write(&batch).map_err(|e| fail(&e))?;
    w.close().map_err(|e| fail(&e))?;
    Ok(())
}

/// Every record batch of a Parquet file.
///
/// # Errors
/// When the file cannot be opened or is not readable Parquet (the message names the file).
pub fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, StageError> {
    let bad = |msg: String| StageError::invalid_input(path, msg);
    let f = File::open(path).map_err(|e| StageError::io("open", path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .and_then(|b| b.build())
        .map_err(|e| bad(format!("not readable Parquet: {e}")))?;
    reader
        .map(|b| b.map_err(|e| bad(format!("unreadable row group: {e}"))))
        .collect()
}
