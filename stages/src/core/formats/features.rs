//! The feature shards `featurise` writes, one scene's per affordance under `<affordance>/`: the
//! files ([`shard_files`]), their `affmap.features` metadata ([`features_meta`],
//! [`shard_spec`]) and their pose columns ([`read_poses`]). The feature columns themselves are
//! read by the learning library ([`crate::learn::data`]).

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::AsArray;
use arrow::datatypes::{DataType, Field, Float32Type, Int8Type, UInt16Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use pipeline::StageError;

/// The pose columns every per-pose table carries (feature shards, a map's scores, the
/// evaluation's detections), in this order: the pose's grid cell, level and heading indices,
/// then the pose in metres and radians in the grid's floor-aligned frame.
pub fn pose_fields() -> [Field; 8] {
    let f = |n: &str, t: DataType| Field::new(n, t, false);
    [
        f("ix", DataType::UInt32),
        f("iy", DataType::UInt32),
        f("iz", DataType::Int8),
        f("itheta", DataType::UInt16),
        f("x_m", DataType::Float32),
        f("y_m", DataType::Float32),
        f("z_m", DataType::Float32),
        f("theta_rad", DataType::Float32),
    ]
}

fn bad(path: &Path, msg: impl Into<String>) -> StageError {
    StageError::invalid_input(path, msg)
}

/// The feature-shard files of one scene and affordance, sorted.
///
/// # Errors
/// When the directory cannot be listed or holds no shard.
pub fn shard_files(scene_dir: &Path, affordance: &str) -> Result<Vec<PathBuf>, StageError> {
    let dir = scene_dir.join(affordance);
    let rd = std::fs::read_dir(&dir).map_err(|e| {
        StageError::invalid_input(
            &dir,
            format!(
                "no feature shards for affordance {affordance:?} ({e}); featurise must list it \
                 in its `affordances` param"
            ),
        )
    })?;
    let mut out = Vec::new();
    for e in rd {
        let e = e.map_err(|e| StageError::io("list directory", &dir, e))?;
        let p = e.path();
        if p.extension().is_some_and(|x| x == "parquet") {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(StageError::invalid_input(&dir, "holds no .parquet shard"));
    }
    Ok(out)
}

/// Pose columns read with the features (for maps and label joins).
#[derive(Debug, Clone, Default)]
pub struct Poses {
    /// Grid cell and level/heading indices.
    pub ix: Vec<u32>,
    /// Grid cell y index.
    pub iy: Vec<u32>,
    /// z level.
    pub iz: Vec<i8>,
    /// Heading index.
    pub itheta: Vec<u16>,
    /// Pose in the grid's aligned frame: x, y, z (m), θ (rad).
    pub pose: Vec<[f32; 4]>,
}

/// A feature shard opened for reading (its footer read), with errors that name it.
pub fn open_shard(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>, StageError> {
    let f = File::open(path).map_err(|e| StageError::io("open", path, e))?;
    ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| bad(path, format!("not a readable Parquet feature shard: {e}")))
}

/// A shard's `affmap.features` metadata, if it has it.
pub fn features_meta(meta: &parquet::file::metadata::ParquetMetaData) -> Option<serde_json::Value> {
    meta.file_metadata()
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == "affmap.features"))
        .and_then(|k| k.value.as_deref())
        .and_then(|v| serde_json::from_str::<serde_json::Value>(v).ok())
}

/// What decides the features of a shard's poses, from its `affmap.features` metadata: every
/// entry but the scene (torso height, joints, distance lookup, normal cube and encoding,
/// headings, levels, frame).
///
/// # Errors
/// When the shard is unreadable or has no such metadata.
pub fn shard_spec(path: &Path) -> Result<serde_json::Value, StageError> {
    let builder = open_shard(path)?;
    let mut v = features_meta(builder.metadata()).ok_or_else(|| {
        bad(
            path,
            "has no affmap.features metadata: it was not written by affmap featurise (rerun it)",
        )
    })?;
    if let Some(m) = v.as_object_mut() {
        m.remove("scene");
    }
    Ok(v)
}

/// Read only the pose columns of one shard (for label joins and maps).
///
/// # Errors
/// When the file is unreadable or lacks a pose column.
pub fn read_poses(path: &Path, out: &mut Poses) -> Result<usize, StageError> {
    use arrow::datatypes::UInt32Type;
    use parquet::arrow::ProjectionMask;
    const COLS: [&str; 8] = ["ix", "iy", "iz", "itheta", "x_m", "y_m", "z_m", "theta_rad"];
    let f = File::open(path).map_err(|e| StageError::io("open", path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| bad(path, format!("not a readable Parquet feature shard: {e}")))?;
    for c in COLS {
        if builder.schema().index_of(c).is_err() {
            return Err(bad(path, format!("lacks the pose column {c:?}")));
        }
    }
    let mask = ProjectionMask::columns(builder.parquet_schema(), COLS);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(65536)
        .build()
        .map_err(|e| bad(path, e.to_string()))?;
    let mut rows = 0;
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, format!("unreadable row group: {e}")))?;
        let col = |c: &str| {
            batch
                .column_by_name(c)
                .ok_or_else(|| bad(path, format!("lacks {c}")))
        };
        let err = |c: &str| bad(path, format!("pose column {c} has the wrong type"));
        let ix = col("ix")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| err("ix"))?
            .clone();
        let iy = col("iy")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| err("iy"))?
            .clone();
        let iz = col("iz")?
            .as_primitive_opt::<Int8Type>()
            .ok_or_else(|| err("iz"))?
            .clone();
        let it = col("itheta")?
            .as_primitive_opt::<UInt16Type>()
            .ok_or_else(|| err("itheta"))?
            .clone();
        let mut f32s = Vec::new();
        for c in ["x_m", "y_m", "z_m", "theta_rad"] {
            f32s.push(
                col(c)?
                    .as_primitive_opt::<Float32Type>()
                    .ok_or_else(|| err(c))?
                    .clone(),
            );
        }
        out.ix.extend_from_slice(ix.values());
        out.iy.extend_from_slice(iy.values());
        out.iz.extend_from_slice(iz.values());
        out.itheta.extend_from_slice(it.values());
        for i in 0..batch.num_rows() {
            let p = [
                f32s[0].value(i),
                f32s[1].value(i),
                f32s[2].value(i),
                f32s[3].value(i),
            ];
            if p.iter().any(|v| !v.is_finite()) {
                return Err(bad(path, format!("non-finite pose at row {}", rows + i)));
            }
            out.pose.push(p);
        }
        rows += batch.num_rows();
    }
    Ok(rows)
}

/// The skeleton a shard's poses place, from its `affmap.features` metadata (`skeleton`, as
/// [`crate::core::skeleton::Placed::to_meta`] records it): the skeleton and its file's BLAKE3.
///
/// # Errors
/// When the shard is unreadable or records no skeleton (written by featurise before version
/// 3: rerun it).
pub fn shard_skeleton(
    path: &Path,
) -> Result<(crate::core::skeleton::Skeleton, String), StageError> {
    let builder = open_shard(path)?;
    let meta = features_meta(builder.metadata())
        .ok_or_else(|| bad(path, "has no affmap.features metadata: rerun featurise"))?;
    if meta["skeleton"].is_null() {
        return Err(bad(
            path,
            "records no skeleton (written by an older featurise): rerun featurise",
        ));
    }
    crate::core::skeleton::Placed::from_meta(&meta["skeleton"])
        .map_err(|e| bad(path, format!("its skeleton record is malformed: {e}")))
}

/// A shard's feature spec ([`shard_spec`]) split into the spec without the skeleton, the skeleton file's BLAKE3, and the skeleton file's JSON.
///
/// # Errors
/// When the shard is unreadable or records no well-formed skeleton.
pub fn split_spec(
    shard: &Path,
) -> Result<(serde_json::Value, String, serde_json::Value), StageError> {
    let mut spec = shard_spec(shard)?;
    let rec = spec
        .as_object_mut()
        .and_then(|m| m.remove("skeleton"))
        .unwrap_or(serde_json::Value::Null);
    let (Some(blake3), Some(file)) = (rec["blake3"].as_str(), rec.get("file")) else {
        return Err(StageError::invalid_input(
            shard,
            "records no skeleton (written by an older featurise): rerun featurise",
        ));
    };
    Ok((spec, blake3.to_owned(), file.clone()))
}
