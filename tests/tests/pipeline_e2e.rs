//! The real affmap pipeline through the CLI on `configs/ci_tiny.toml`: it runs end to end,
//! a second run is all cache hits, and its Parquet outputs load in pandas, polars and DuckDB;
//! every self-contained pipeline file shipped in `configs/` resolves.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use common::{affmap, jobs, text};

#[test]
fn ci_tiny_runs_caches_and_its_parquet_is_readable() {
    let ws = tempfile::tempdir().unwrap();
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ci_tiny.toml");
    std::fs::copy(&cfg, ws.path().join("ci_tiny.toml")).unwrap();
    let out = affmap(ws.path(), &["run", "ci_tiny.toml", "--json", "-q"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["counts"]["ran"], 10, "{v}");
    let out = affmap(ws.path(), &["run", "ci_tiny.toml", "--json", "-q"]);
    let v2: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(jobs(&v2).iter().all(|(_, _, c)| c == "hit"), "{v2}");
    // The compiled-in skeletons are in featurise's key: one content hash per skeleton placed.
    let refs = ws.path().join(".affmap/store/refs/ci_tiny/features");
    let r = std::fs::read_dir(&refs)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(r).unwrap()).unwrap();
    let skeletons = r["key_inputs"]["embedded"]["skeletons"]
        .as_object()
        .unwrap();
    assert_eq!(skeletons.len(), 3, "{r}");
    assert!(skeletons.values().all(|h| h.as_str().unwrap().len() == 64));

    // `affmap show`: a stage's output as the file resolves it, its table's first rows.
    let feature_dirs: Vec<&str> = v["stages"][3]["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["outputs"]["features"].as_str().unwrap())
        .collect();
    let show = |args: &[&str]| {
        let o = affmap(ws.path(), &[&["show", "ci_tiny.toml"], args].concat());
        (o.status.code(), text(&o.stdout), text(&o.stderr))
    };
    let (code, out, err) = show(&["features", "-n", "2", "-c", "scene,itheta,dist_head"]);
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("(the first; --scene picks another)"), "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert!(lines[0].ends_with(feature_dirs[0]), "{out}");
    assert!(
        out.contains("  metadata: affmap.features (") && out.contains("\n  dist_head: Float32\n"),
        "{out}"
    );
    let head = lines.iter().position(|l| l.starts_with("scene ")).unwrap();
    assert!(
        lines[head]
            .split_whitespace()
            .eq(["scene", "itheta", "dist_head"])
    );
    assert_eq!(
        lines[head + 1..].len(),
        3,
        "two rows and the count line: {out}"
    );
    let (code, csv, _) = show(&[
        "features",
        "--file",
        "sitting_working/part-00000.parquet",
        "--csv",
        "-n",
        "3",
        "-c",
        "ix,iy",
    ]);
    assert_eq!(code, Some(0));
    assert_eq!(csv.lines().next(), Some("ix,iy"));
    assert_eq!(csv.lines().count(), 4, "{csv}");
    let (code, _, err) = show(&["featurs"]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("no stage \"featurs\" (did you mean \"features\"?"),
        "{err}"
    );
    let (code, _, err) = show(&["features", "--scene", "nope"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("has no scene \"nope\""), "{err}");
    let (code, _, err) = show(&["features", "-P", "stages.features.params.xy_stride=2"]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("is not built for ci_tiny.toml as it is now"),
        "{err}"
    );

    // Interop: pandas, polars and DuckDB read the labels, objects and a scene cloud.
    let rooms = &v["stages"][0]["jobs"][0]["outputs"];
    let cloud_dir = v["stages"][1]["jobs"][0]["outputs"]["cloud"]
        .as_str()
        .unwrap();
    let labels = ws
        .path()
        .join(rooms["labels"].as_str().unwrap())
        .join("labels.parquet");
    let objects = ws
        .path()
        .join(rooms["objects"].as_str().unwrap())
        .join("objects.parquet");
    let cloud = ws.path().join(cloud_dir).join("cloud.parquet");
    let rows = |p: &Path| {
        let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(p).unwrap(),
        )
        .unwrap();
        let cols: Vec<String> = b
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect();
        serde_json::json!({"rows": b.metadata().file_metadata().num_rows(), "columns": cols})
    };
    let shard = ws
        .path()
        .join(
            v["stages"][3]["jobs"][0]["outputs"]["features"]
                .as_str()
                .unwrap(),
        )
        .join("sitting_working/part-00000.parquet");
    // The shard's sparse normals: the readers must see as many list elements as arrow does.
    let mut shard_expect = rows(&shard);
    let mut elements = 0usize;
    for batch in parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(&shard).unwrap(),
    )
    .unwrap()
    .build()
    .unwrap()
    {
        use arrow::array::AsArray;
        let batch = batch.unwrap();
        elements += batch
            .column_by_name("normal_index")
            .unwrap()
            .as_list::<i32>()
            .values()
            .len();
    }
    assert!(elements > 0);
    shard_expect["list_elements"] =
        serde_json::json!({"normal_index": elements, "normal_value": elements});
    // The cloud's metadata is in the Arrow schema, where pyarrow and pandas look.
    let mut cloud_expect = rows(&cloud);
    cloud_expect["schema_metadata"] =
        serde_json::json!(["affmap.cloud", "affmap.source", "affmap.frame"]);
    let expect = serde_json::json!({
        labels.to_str().unwrap(): rows(&labels),
        objects.to_str().unwrap(): rows(&objects),
        cloud.to_str().unwrap(): cloud_expect,
        shard.to_str().unwrap(): shard_expect,
    });
    assert_eq!(
        expect[cloud.to_str().unwrap()]["columns"],
        serde_json::json!(["x", "y", "z", "frame", "r", "g", "b"])
    );
    let ef = ws.path().join("expect.json");
    std::fs::write(&ef, expect.to_string()).unwrap();
    common::python_check("check_parquet.py", &ef);
}

#[test]
fn real_stages_are_byte_identical_with_one_or_two_threads() {
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ci_tiny.toml");
    let mut outs = Vec::new();
    for j in ["1", "2"] {
        let ws = tempfile::tempdir().unwrap();
        std::fs::copy(&cfg, ws.path().join("ci_tiny.toml")).unwrap();
        let out = affmap(ws.path(), &["run", "ci_tiny.toml", "-q", "-j", j]);
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
        outs.push(common::store_outputs(&ws.path().join(".affmap/store")));
    }
    assert!(outs[0].len() >= 10);
    for (k, v) in &outs[0] {
        assert!(
            outs[1].get(k) == Some(v),
            "{k} differs between -j 1 and -j 2"
        );
    }
    assert_eq!(outs[0].len(), outs[1].len());
}

/// Every self-contained pipeline file shipped in `configs/` (scenes from a generator stage)
/// resolves: its params parse, its inputs wire, its defaults fill in — a typo in an opt-in
/// config such as the benchmark fails CI, not its user. (`ci_learn.toml` reads files its own
/// test writes beside it, and runs there.)
#[test]
fn every_shipped_config_resolves() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.ends_with(".toml"))
        .collect();
    names.sort();
    let standalone = [
        "benchmark.toml",
        "ci_tiny.toml",
        "demo.toml",
        "paper.toml",
        "realism.toml",
    ];
    let others: Vec<&String> = names
        .iter()
        .filter(|n| !standalone.contains(&n.as_str()) && n.as_str() != "ci_learn.toml")
        .collect();
    assert!(
        others.is_empty(),
        "new pipeline files {others:?}: add them to this test"
    );
    let ws = tempfile::tempdir().unwrap();
    for n in standalone {
        let f = dir.join(n);
        let out = affmap(ws.path(), &["config", "show", f.to_str().unwrap()]);
        assert!(out.status.success(), "{n}: {}", text(&out.stderr));
        // Every param is shown: the ones with no default value are listed as unset.
        let shown = text(&out.stdout);
        assert!(
            shown.contains("#   clouds: crop, outliers"),
            "{n}: the ingest stage's optional params are not listed:\n{shown}"
        );
        assert!(shown.contains("on_missing_tf = \"fail\""), "{n}:\n{shown}");
    }
}

/// The paper's normal features through the CLI: `source = "cell_points"` without points in
/// the grid fails at featurise with an error that names the file and the voxelise setting;
/// with `point_normals` the grid slot holds `points.arrow` (read by pyarrow, rows in voxel
/// order) and the run completes.
#[test]
fn cell_point_normals_need_and_use_the_grids_points() {
    let ws = tempfile::tempdir().unwrap();
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ci_tiny.toml");
    std::fs::copy(&cfg, ws.path().join("ci_tiny.toml")).unwrap();
    let source = "stages.features.params.normal_cube.source=\"cell_points\"";
    let out = affmap(
        ws.path(),
        &["run", "ci_tiny.toml", "-q", "-P", source, "--json"],
    );
    assert_ne!(out.status.code(), Some(0));
    let err = text(&out.stderr);
    assert!(
        err.contains("points.arrow")
            && err.contains("add `point_normals = {}` to the voxelise stage's params"),
        "{err}"
    );
    let out = affmap(
        ws.path(),
        &[
            "run",
            "ci_tiny.toml",
            "-q",
            "-P",
            source,
            "-P",
            "stages.voxels.params.point_normals.merge_m=0.0",
            "--json",
        ],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let grid = ws.path().join(
        v["stages"][2]["jobs"][0]["outputs"]["grid"]
            .as_str()
            .unwrap(),
    );
    common::python_check("check_points.py", &grid.join("points.arrow"));
}
