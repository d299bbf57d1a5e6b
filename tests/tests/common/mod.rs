//! Helpers shared by the end-to-end tests: temp workspaces and running the binaries.
#![allow(dead_code, missing_docs, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub struct Workspace {
    pub dir: tempfile::TempDir,
}

impl Workspace {
    pub fn new() -> Self {
        Self {
            dir: tempfile::tempdir().expect("temp dir"),
        }
    }
    pub fn path(&self) -> &Path {
        self.dir.path()
    }
    pub fn write(&self, rel: &str, text: &str) -> PathBuf {
        let p = self.path().join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, text).unwrap();
        p
    }
    /// Run the test-kit binary in this workspace.
    pub fn testkit(&self, args: &[&str]) -> Output {
        self.cmd(env!("CARGO_BIN_EXE_affmap-testkit"), args)
    }
    pub fn cmd(&self, bin: &str, args: &[&str]) -> Output {
        Command::new(bin)
            .args(args)
            .current_dir(self.path())
            .env_remove("RUST_LOG")
            .output()
            .expect("run binary")
    }
    /// `run FILE --json` and the parsed summary.
    pub fn run_json(&self, file: &str, extra: &[&str]) -> (i32, serde_json::Value) {
        let mut args = vec!["run", file, "--json", "-q"];
        args.extend_from_slice(extra);
        let out = self.testkit(&args);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
            panic!(
                "bad json ({e}): {}\n{}",
                text(&out.stdout),
                text(&out.stderr)
            )
        });
        (out.status.code().unwrap_or(-1), v)
    }
}

pub fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// (stage, scene or "", cache status) for every job of a JSON run summary.
pub fn jobs(v: &serde_json::Value) -> Vec<(String, String, String)> {
    let mut out = Vec::new();
    for s in v["stages"].as_array().unwrap() {
        for j in s["jobs"].as_array().unwrap() {
            out.push((
                s["name"].as_str().unwrap().to_owned(),
                j["scene"].as_str().unwrap_or("").to_owned(),
                j["cache"].as_str().unwrap().to_owned(),
            ));
        }
    }
    out
}

/// A stage's record in a JSON run summary.
pub fn stage_json<'a>(v: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no stage {name:?} in the summary"))
}

/// The jobs that ran, as "stage" or "stage[scene]", sorted.
pub fn ran(v: &serde_json::Value) -> Vec<String> {
    let mut r: Vec<String> = jobs(v)
        .into_iter()
        .filter(|(_, _, c)| c == "ran")
        .map(|(s, sc, _)| {
            if sc.is_empty() {
                s
            } else {
                format!("{s}[{sc}]")
            }
        })
        .collect();
    r.sort();
    r
}

/// Relative path → bytes of every file under every artefact's `out/` in a store, keyed by
/// kind/key/path: what "byte-identical artefacts" compares.
pub fn store_outputs(store: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    fn walk(root: &Path, dir: &Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                if rel.contains("/out/") {
                    out.insert(rel, std::fs::read(&p).unwrap());
                }
            }
        }
    }
    let objects = store.join("objects");
    if objects.exists() {
        walk(&objects, &objects, &mut out);
    }
    out
}

pub const PIPELINE: &str = r#"version = 1
[dataset]
scenes = { stage = "gen.scenes" }
labels = { glob = "labels/*.csv" }

[stages.gen]
kind = "gen_scenes"
params = { count = 4, seed = 7 }

[stages.stats]
kind = "scene_stats"
inputs = { scene = "dataset.scenes" }

[stages.total]
kind = "aggregate"
inputs = { stats = "stats.stats" }

[stages.join]
kind = "label_join"
inputs = { stats = "stats.stats", labels = "dataset.labels" }

[stages.summary]
kind = "summarise"
inputs = { table = "join.table" }
"#;

/// A workspace with [`PIPELINE`] as `p.toml` and one label file.
pub fn standard() -> Workspace {
    let ws = Workspace::new();
    ws.write("p.toml", PIPELINE);
    ws.write("labels/a.csv", "scene_000,chair\nscene_001,sofa\n");
    ws
}

/// The learning tests' rooms in `dir`: `affmap synth` of 8 small rooms (seed 3, 4–5 m,
/// clouds downsampled 16×), scans and labels as files.
pub fn synth_learning_rooms(dir: &Path) {
    synth_rooms(dir, ".", 8, 3);
}

/// `affmap synth` of `rooms` small rooms (4–5 m, clouds downsampled 16×) from `seed` into
/// `out` (relative to `dir`), which must succeed.
pub fn synth_rooms(dir: &Path, out: &str, rooms: u32, seed: u64) {
    let (rooms, seed) = (rooms.to_string(), seed.to_string());
    let synth = affmap(
        dir,
        &[
            "synth",
            "-q",
            "--rooms",
            &rooms,
            "--seed",
            &seed,
            "--min-size",
            "4",
            "--max-size",
            "5",
            "--downsample",
            "16",
            "--out",
            out,
        ],
    );
    assert!(synth.status.success(), "{}", text(&synth.stderr));
}

/// Run the real `affmap` CLI (the `affmap-e2e` binary) in `dir`.
pub fn affmap(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_affmap-e2e"))
        .args(args)
        .current_dir(dir)
        .env_remove("RUST_LOG")
        .output()
        .unwrap()
}

/// Run `tests/python/<script> <arg>` and fail the test with its output unless it succeeds.
pub fn python_check(script: &str, arg: &Path) {
    python_run(script, &[arg.as_os_str()]);
}

/// Run `tests/python/<script> <args…>` and fail the test with its output unless it succeeds;
/// its standard output.
pub fn python_run(script: &str, args: &[&std::ffi::OsStr]) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join(script);
    let py = Command::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .expect(
            "python3 is needed for the interop checks; run `bash scripts/test.sh`, which installs \
         tests/python/requirements.txt",
        );
    assert!(
        py.status.success(),
        "{script} failed (install tests/python/requirements.txt):\n{}{}",
        text(&py.stdout),
        text(&py.stderr)
    );
    text(&py.stdout)
}

/// The S3-compatible server of `scripts/s3-up.sh` (SeaweedFS on 127.0.0.1), started on first
/// use; the environment affmap needs to reach it.
pub fn s3_env() -> &'static Vec<(String, String)> {
    static ENV: std::sync::OnceLock<Vec<(String, String)>> = std::sync::OnceLock::new();
    ENV.get_or_init(|| script_env("s3-up.sh"))
}

/// The Azure emulator of `scripts/azurite-up.sh` (Azurite on 127.0.0.1), started on first use;
/// the environment affmap needs to reach it.
pub fn az_env() -> &'static Vec<(String, String)> {
    static ENV: std::sync::OnceLock<Vec<(String, String)>> = std::sync::OnceLock::new();
    ENV.get_or_init(|| script_env("azurite-up.sh"))
}

/// A fresh `az://container/<prefix>` URL on the emulator.
pub fn az_url(what: &str) -> String {
    let container = az_env()
        .iter()
        .find(|(k, _)| k == "AFFMAP_TEST_AZ_CONTAINER")
        .map(|(_, v)| v.clone())
        .unwrap();
    unique_url("az", &container, what)
}

/// Run one of the server scripts in `scripts/` and read the `export K=V` lines it prints.
fn script_env(script: &str) -> Vec<(String, String)> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scripts")
        .join(script);
    let out = Command::new("bash")
        .arg(&path)
        .output()
        .unwrap_or_else(|e| panic!("run scripts/{script}: {e}"));
    assert!(
        out.status.success(),
        "scripts/{script} could not start its server: {}",
        text(&out.stderr)
    );
    text(&out.stdout)
        .lines()
        .filter_map(|l| l.strip_prefix("export "))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect()
}

fn unique_url(scheme: &str, bucket: &str, what: &str) -> String {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    format!("{scheme}://{bucket}/{what}-{}-{t}-{n}", std::process::id())
}

/// A fresh `s3://bucket/<prefix>` URL on the test server.
pub fn s3_url(what: &str) -> String {
    let bucket = s3_env()
        .iter()
        .find(|(k, _)| k == "AFFMAP_TEST_S3_BUCKET")
        .map(|(_, v)| v.clone())
        .unwrap();
    unique_url("s3", &bucket, what)
}

/// Run `bin` in `dir` with the S3 environment and `extra` variables.
pub fn run_s3(bin: &str, dir: &Path, args: &[&str], extra: &[(&str, &str)]) -> Output {
    let mut c = Command::new(bin);
    c.args(args).current_dir(dir).env_remove("RUST_LOG");
    for var in [
        "SLURM_ARRAY_TASK_ID",
        "JOB_COMPLETION_INDEX",
        "AWS_BATCH_JOB_ARRAY_INDEX",
    ] {
        c.env_remove(var);
    }
    for (k, v) in s3_env() {
        c.env(k, v);
    }
    for (k, v) in extra {
        c.env(k, v);
    }
    c.output().expect("run binary")
}

/// Like [`store_outputs`] without the files that hold wall-clock measurements (named
/// `timings.*`: stages keep every time they measure there and nowhere else, so every other
/// file must be byte-identical whenever the same inputs are rebuilt).
pub fn store_outputs_except_timings(store: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    store_outputs(store)
        .into_iter()
        .filter(|(k, _)| {
            !k.rsplit('/')
                .next()
                .is_some_and(|f| f.starts_with("timings."))
        })
        .collect()
}

/// `run FILE --json -q --store URL --cache-dir CACHE [extra…]` with `bin` and the S3
/// environment: the parsed summary (the run must succeed).
pub fn run_from_store(
    bin: &str,
    dir: &Path,
    file: &str,
    url: &str,
    cache: &str,
    extra: &[&str],
) -> serde_json::Value {
    let mut args = vec![
        "run",
        file,
        "--json",
        "-q",
        "--store",
        url,
        "--cache-dir",
        cache,
    ];
    args.extend_from_slice(extra);
    let out = run_s3(bin, dir, &args, &[]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every file under `dir` (relative path → bytes; an unreadable file as no bytes).
pub fn snapshot(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap_or_default());
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Per job of `stage` in a run's JSON report: its scene ("" for a dataset-wide stage) → its
/// `slot` directory under `dir`.
pub fn job_outputs(
    dir: &Path,
    v: &serde_json::Value,
    stage: &str,
    slot: &str,
) -> std::collections::BTreeMap<String, PathBuf> {
    stage_json(v, stage)["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| {
            (
                j["scene"].as_str().unwrap_or("").to_owned(),
                dir.join(j["outputs"][slot].as_str().unwrap()),
            )
        })
        .collect()
}

/// Relative path → bytes of every file under `dir` but `timings.json` (an artefact's files
/// that must be byte-identical whenever its inputs are rebuilt).
pub fn tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, d: &Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else if p.file_name().is_some_and(|f| f != "timings.json") {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// `affmap run FILE --json -q --store STORE` in `dir`, which must succeed: its report.
pub fn run_json(dir: &Path, file: &str, store: &str) -> serde_json::Value {
    let out = affmap(dir, &["run", file, "--json", "-q", "--store", store]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// [`LEARNING_UPSTREAM`]'s dataset: the scans and labels of [`synth_learning_rooms`].
pub const LEARNING_DATASET: &str =
    "[dataset]\nscenes = { glob = \"scans/*.mcap\" }\nlabels = { files = [\"labels.parquet\"] }\n";

/// [`LEARNING_UPSTREAM`] named `name`, its dataset replaced by `dataset` and `split_extra`
/// added to the split's params (each replacement checked).
pub fn learning_upstream(name: &str, dataset: &str, split_extra: &str) -> String {
    let split = "params = { k = 2, seed = 3 }";
    assert!(LEARNING_UPSTREAM.contains(LEARNING_DATASET) && LEARNING_UPSTREAM.contains(split));
    LEARNING_UPSTREAM
        .replacen("name = \"learning\"", &format!("name = {name:?}"), 1)
        .replacen(LEARNING_DATASET, dataset, 1)
        .replacen(
            split,
            &format!("params = {{ k = 2, seed = 3{split_extra} }}"),
            1,
        )
}

/// A small learning pipeline up to its split, over the rooms of [`synth_learning_rooms`]
/// (`scans/*.mcap`, `labels.parquet`): 8 headings, every second column, a 2 × 2 × 2 normal cube
/// of one component, 2 folds. Tests add their train stages after it.
pub const LEARNING_UPSTREAM: &str = r#"version = 1
name = "learning"

[dataset]
scenes = { glob = "scans/*.mcap" }
labels = { files = ["labels.parquet"] }

[stages.clouds]
kind = "ingest_mcap"
inputs = { scan = "dataset.scenes" }

[stages.voxels]
kind = "voxelise"
inputs = { cloud = "clouds.cloud" }
params = { voxel_size_m = 0.1 }

[stages.features]
kind = "featurise"
inputs = { grid = "voxels.grid" }
params = { theta_steps = 8, theta_step_rad = 0.785398, xy_stride = 2, normal_cube = { size_m = 0.6, cell_m = 0.3, components = [2] } }

[stages.split]
kind = "split"
inputs = { features = "features.features", grid = "voxels.grid", labels = "dataset.labels" }
params = { k = 2, seed = 3 }
"#;
