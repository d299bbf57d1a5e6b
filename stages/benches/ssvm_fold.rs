//! The S-SVM on one real fold of a pipeline, at every C of a grid, each solved cold to its
//! certified gap ε — and the same fold exported in SVM-light format, so another solver (e.g.
//! SVM-perf, built by you outside this repository) can be run on exactly the same numbers and
//! compared at equal results.
//!
//! The fold's examples are loaded as the pipeline's train stage loads them (its feature groups
//! and hat expansion), standardised on the fold's training scenes (the split's training and
//! validation parts; hat columns keep their scale, as in training) and written as f32 text.
//! The S-SVM is then trained on the values read back from that text, so both solvers see the
//! same bits.
//!
//! Settings (environment):
//! - `AFFMAP_FOLD_PIPELINE` (default `configs/demo.toml`), `AFFMAP_FOLD_STORE` (default: the
//!   file's store), `AFFMAP_FOLD_STAGE` (a train stage, default `ssvm_hat`),
//!   `AFFMAP_FOLD_AFFORDANCE` (default `sitting_working`), `AFFMAP_FOLD` (default 1),
//! - `AFFMAP_FOLD_CS` (default `0.01,0.1,1,10,100,1000`), `AFFMAP_BENCH_EPS` (ε in loss units,
//!   default 0.001 = SVM-perf's `-e 0.1`), `AFFMAP_FOLD_MAX_ITER` (default 100 000),
//! - `AFFMAP_FOLD_OUT` (default `target/ssvm-fold/<stage>-<affordance>-<fold>`).
//!
//! The pipeline's featurise and split artefacts must exist (run the pipeline first).
//!
//! Writes `train.svm`, `test.svm`, `meta.json` (rows, positives, each C with SVM-perf's `-c`
//! for the same problem, the scale between the two primals) and `results.json` (per C: wall and
//! CPU seconds, iterations, status, gap, primal in both scalings, ξ against P(0) = C, test F1 at
//! score > 0), and prints them as a Markdown table.
//!
//! Scaling: affmap's Ψ = (1/n₊) Σ yᵢ zᵢ with Δ in [0, 1]; SVM-perf's is Σ yᵢ xᵢ·50/N with Δ in
//! percent. The same problem then has C_perf = C·(2N/n₊)²/100, primal_perf = primal·(2N/n₊)²
//! and ξ_perf = 100·ξ (N training rows, n₊ training positives).
//!
//! `cargo bench -p affmap-stages --bench ssvm_fold` (`RAYON_NUM_THREADS=1` for one core).
#![allow(clippy::unwrap_used, clippy::print_stdout, missing_docs)]

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{BufRead as _, Write as _};
use std::path::{Path, PathBuf};
use std::time::Instant;

use pipeline::cache::store::LocalStore;
use pipeline::config::InputRef;
use pipeline::runner::Engine;
use stages::core::formats::split::{SplitFile, read_positives};
use stages::learn::data::{Matrix, RawLinear, Standardiser, load_examples};
use stages::learn::methods::MethodParams;
use stages::learn::metrics::prf_at;
use stages::learn::ssvm::{self, SsvmSettings, Stop};

/// One scoring pass over every row (what each S-SVM iteration, evaluation and map does) on
/// the loaded sparse-tailed matrix — from its stored values, and from each row decoded to
/// dense first (the way before the sparse kernels) — and on a dense copy; prints the best of 5
/// of each and checks the three give the same bits.
fn score_passes(m: &Matrix) {
    let rows: Vec<u32> = (0..m.n as u32).collect();
    let mut rng = 1u64;
    let v: Vec<f64> = (0..m.d)
        .map(|_| {
            rng = rng.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect();
    let lin = RawLinear { v, c: 0.1 };
    let dense = Matrix::from_rows(
        &rows
            .iter()
            .map(|&i| m.with_row(i as usize, <[f32]>::to_vec))
            .collect::<Vec<_>>(),
    );
    let best = |f: &dyn Fn() -> Vec<f64>| {
        let mut t = f64::MAX;
        let mut out = vec![];
        for _ in 0..5 {
            let s = Instant::now();
            out = f();
            t = t.min(s.elapsed().as_secs_f64());
        }
        (t, out)
    };
    let (ts, a) = best(&|| lin.scores(m, &rows));
    let (td, b) = best(&|| {
        use rayon::prelude::*;
        rows.par_chunks(4096)
            .flat_map_iter(|c| {
                c.iter()
                    .map(|&i| m.with_row(i as usize, |r| lin.score(r)))
                    .collect::<Vec<_>>()
            })
            .collect()
    });
    let (tf, c) = best(&|| lin.scores(&dense, &rows));
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert!(
        bits(&a) == bits(&b) && bits(&b) == bits(&c),
        "scores differ"
    );
    println!(
        "one scoring pass over {} rows × {} (best of 5, {} threads): sparse kernel {:.1} ms, \
         rows decoded to dense {:.1} ms, a dense matrix {:.1} ms (same bits)",
        m.n,
        m.d,
        rayon::current_num_threads(),
        ts * 1e3,
        td * 1e3,
        tf * 1e3
    );
}

fn env(k: &str, d: &str) -> String {
    std::env::var(k).unwrap_or_else(|_| d.to_owned())
}

/// Process CPU seconds (user + system, all threads) from /proc/self/stat, 0 elsewhere.
fn cpu_s() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = s.rsplit_once(')').map_or("", |r| r.1);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime are fields 14 and 15 of stat(5): 12 and 13 after the name.
    (ticks(11) + ticks(12)) / 100.0
}

fn write_svmlight(path: &Path, m: &Matrix, y: &[bool]) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = std::io::BufWriter::new(f);
    let mut line = String::new();
    for (i, yi) in y.iter().enumerate().take(m.n) {
        line.clear();
        line.push_str(if *yi { "1" } else { "-1" });
        m.with_row(i, |r| {
            for (j, v) in r.iter().enumerate() {
                if *v != 0.0 {
                    write!(line, " {}:{v}", j + 1).unwrap();
                }
            }
        });
        line.push('\n');
        w.write_all(line.as_bytes()).unwrap();
    }
    w.flush().unwrap();
}

fn read_svmlight(path: &Path, d: usize) -> (Matrix, Vec<bool>) {
    let f = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut x = Vec::new();
    let mut y = Vec::new();
    for line in f.lines() {
        let line = line.unwrap();
        let mut it = line.split_whitespace();
        y.push(it.next().unwrap() == "1");
        let start = x.len();
        x.resize(start + d, 0.0f32);
        for t in it {
            let (j, v) = t.split_once(':').unwrap();
            let j: usize = j.parse().unwrap();
            x[start + j - 1] = v.parse().unwrap();
        }
    }
    (Matrix::dense(y.len(), d, x), y)
}

/// Standardised rows of `rows` (as the train stage standardises; hat columns keep their scale).
fn standardised(m: &Matrix, rows: &[u32], st: &Standardiser) -> Matrix {
    let mut x = Vec::with_capacity(rows.len() * m.d);
    let mut z = vec![0.0f64; m.d + 1];
    for &r in rows {
        m.with_row(r as usize, |r| st.z_into(r, &mut z));
        x.extend(z[..m.d].iter().map(|v| *v as f32));
    }
    Matrix::dense(rows.len(), m.d, x)
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let file = root.join(env("AFFMAP_FOLD_PIPELINE", "configs/demo.toml"));
    let stage = env("AFFMAP_FOLD_STAGE", "ssvm_hat");
    let affordance = env("AFFMAP_FOLD_AFFORDANCE", "sitting_working");
    let fold: u32 = env("AFFMAP_FOLD", "1").parse().unwrap();
    let cs: Vec<f64> = env("AFFMAP_FOLD_CS", "0.01,0.1,1,10,100,1000")
        .split(',')
        .map(|v| v.trim().parse().unwrap())
        .collect();
    let epsilon: f64 = env("AFFMAP_BENCH_EPS", "0.001").parse().unwrap();
    let max_iter: u32 = env("AFFMAP_FOLD_MAX_ITER", "100000").parse().unwrap();
    let out = PathBuf::from(env(
        "AFFMAP_FOLD_OUT",
        &root
            .join(format!("target/ssvm-fold/{stage}-{affordance}-{fold}"))
            .to_string_lossy(),
    ));
    // Only an empty folder or one this bench wrote before (its meta.json) is written into.
    if let Ok(mut entries) = std::fs::read_dir(&out)
        && entries.next().is_some()
        && !out.join("meta.json").is_file()
    {
        eprintln!(
            "error: AFFMAP_FOLD_OUT={} holds files this bench did not write; name an empty or new folder",
            out.display()
        );
        std::process::exit(2);
    }
    std::fs::create_dir_all(&out).unwrap();

    // The pipeline's artefacts: the train stage's feature shards and split.
    let registry = stages::registry();
    let mut spec = pipeline::config::load(&file, &[], &registry).unwrap();
    if let Ok(s) = std::env::var("AFFMAP_FOLD_STORE") {
        spec.store_path = PathBuf::from(s);
    }
    let store = LocalStore::new(&spec.store_path);
    let report = Engine::new(&spec, &store).inspect().unwrap();
    let train = spec
        .stage(&stage)
        .unwrap_or_else(|| panic!("no stage {stage:?} in {}", file.display()));
    assert_eq!(train.kind, "train", "{stage} is not a train stage");
    let params: MethodParams = serde_json::from_value(train.params.clone()).unwrap();
    let source = |slot: &str| match &train.inputs[slot] {
        InputRef::Stage { stage, slot } => (stage.clone(), slot.clone()),
        other => panic!("input {slot} is {other}, not a stage output"),
    };
    let outputs = |(name, slot): (String, String)| -> Vec<(Option<String>, PathBuf)> {
        let sr = report.stages.iter().find(|s| s.name == name).unwrap();
        sr.jobs
            .iter()
            .map(|j| {
                let dir = j.outputs.get(&slot).unwrap_or_else(|| {
                    panic!("stage {name} has no artefact yet: run the pipeline first")
                });
                (j.scene.clone(), PathBuf::from(dir))
            })
            .collect()
    };
    let features: BTreeMap<String, PathBuf> = outputs(source("features"))
        .into_iter()
        .map(|(s, d)| (s.unwrap(), d))
        .collect();
    let split_dir = outputs(source("split")).remove(0).1;
    let split = SplitFile::read(&split_dir).unwrap();
    let positives = read_positives(&split_dir).unwrap();
    let empty = BTreeMap::new();
    let t = Instant::now();
    let mut ex = load_examples(
        &features,
        &affordance,
        params.features,
        positives.get(&affordance).unwrap_or(&empty),
        None,
    )
    .unwrap();
    let raw_d = ex.m.d;
    println!(
        "loaded {} rows × {} features of {affordance} in {:.1} s: {:.1} MB in memory ({} B/row; \
         dense f32 would take {:.1} MB)",
        ex.m.n,
        ex.m.d,
        t.elapsed().as_secs_f64(),
        ex.m.bytes() as f64 / 1e6,
        ex.m.bytes() / ex.m.n.max(1),
        (ex.m.n * ex.m.d * 4) as f64 / 1e6
    );
    if ex.m.is_sparse() {
        score_passes(&ex.m);
    }
    if let Some(e) = &params.expand {
        let (plan, names) = e.plan(&ex.names);
        ex.m = plan.expand(&ex.m, None).unwrap();
        ex.names = names;
    }
    let fs = split.folds.iter().find(|f| f.fold == fold).unwrap();
    let train_scenes: Vec<String> = fs.train.iter().chain(&fs.validation).cloned().collect();
    let train_rows = ex.rows_of(&train_scenes);
    let test_rows = ex.rows_of(&fs.test);
    let mut st = Standardiser::fit(&ex.m, &train_rows);
    if params.expand.is_some() {
        for j in raw_d..ex.m.d {
            st.mean[j] = 0.0;
            st.inv_std[j] = 1.0;
        }
    }
    let pick = |rows: &[u32]| rows.iter().map(|r| ex.y[*r as usize]).collect::<Vec<_>>();
    write_svmlight(
        &out.join("train.svm"),
        &standardised(&ex.m, &train_rows, &st),
        &pick(&train_rows),
    );
    write_svmlight(
        &out.join("test.svm"),
        &standardised(&ex.m, &test_rows, &st),
        &pick(&test_rows),
    );
    let d = ex.m.d;
    drop(ex);
    let (m, y) = read_svmlight(&out.join("train.svm"), d);
    let (mt, yt) = read_svmlight(&out.join("test.svm"), d);
    let n = m.n;
    let np = y.iter().filter(|v| **v).count();
    let scale = (2.0 * n as f64 / np as f64).powi(2);
    println!(
        "{}: stage {stage}, {affordance}, fold {fold}: {n} training rows ({np} positive), {} test rows ({} positive), {d} features (+ bias); exported in {:.1} s to {}",
        file.display(),
        mt.n,
        yt.iter().filter(|v| **v).count(),
        t.elapsed().as_secs_f64(),
        out.display()
    );
    let meta = serde_json::json!({
        "pipeline": file.display().to_string(), "stage": stage, "affordance": affordance,
        "fold": fold, "train_scenes": train_scenes, "test_scenes": fs.test,
        "train_rows": n, "train_positives": np, "test_rows": mt.n,
        "features": d, "epsilon": epsilon, "svm_perf_e": 100.0 * epsilon,
        "primal_scale_to_svm_perf": scale,
        "c": cs.iter().map(|c| serde_json::json!({"c": c, "svm_perf_c": c * scale / 100.0})).collect::<Vec<_>>(),
    });
    std::fs::write(
        out.join("meta.json"),
        serde_json::to_string_pretty(&meta).unwrap(),
    )
    .unwrap();

    let rows: Vec<u32> = (0..n as u32).collect();
    let test_all: Vec<u32> = (0..mt.n as u32).collect();
    let id = Standardiser::identity(d);
    println!("S-SVM solved cold at each C (ε = {epsilon}):");
    let mut results = Vec::new();
    let mut table = String::from(
        "| C | SVM-perf -c | status | iterations | wall s | CPU s | primal | primal (SVM-perf scale) | gap | ξ | P(0) = C | test F1 (s > 0) |\n|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for &c in &cs {
        let s = SsvmSettings {
            c,
            loss: params.loss,
            epsilon,
            max_iterations: max_iter,
            drop_after: params.drop_after,
            ..SsvmSettings::default()
        };
        let (t, c0) = (Instant::now(), cpu_s());
        let fit = ssvm::train(&m, &y, &rows, &id, &s);
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_s() - c0);
        let sol = fit.solution();
        let f1 = prf_at(
            &RawLinear::from_standardised(&sol.w, &id).scores(&mt, &test_all),
            &yt,
            0.0,
        )
        .f1;
        let status = match fit.stop {
            Stop::Converged => "converged",
            Stop::StoppedAtCap => "stopped_at_cap",
        };
        writeln!(
            table,
            "| {c} | {:.4e} | {status} | {} | {wall:.2} | {cpu:.2} | {:.6} | {:.4} | {:.2e} | {:.4} | {:.4} | {f1:.3} |",
            c * scale / 100.0,
            sol.iteration,
            sol.primal,
            sol.primal * scale,
            sol.gap,
            sol.slack,
            fit.primal_at_zero,
        )
        .unwrap();
        // Each C's row as soon as it is solved (large C can take minutes).
        println!("{}", table.lines().last().unwrap_or(""));
        results.push(serde_json::json!({
            "c": c, "svm_perf_c": c * scale / 100.0, "status": status,
            "iterations": sol.iteration, "wall_s": wall, "cpu_s": cpu,
            "primal": sol.primal, "primal_svm_perf_scale": sol.primal * scale,
            "gap": sol.gap, "slack": sol.slack, "primal_at_zero": fit.primal_at_zero,
            "test_f1_at_zero": f1, "w": sol.w,
        }));
    }
    // The C path as the train stage solves it (increasing C, warm-started).
    let s = SsvmSettings {
        c: cs[0],
        loss: params.loss,
        epsilon,
        max_iterations: max_iter,
        drop_after: params.drop_after,
        ..SsvmSettings::default()
    };
    let (t, c0) = (Instant::now(), cpu_s());
    let path = ssvm::train_path(&m, &y, &rows, &id, &s, &cs);
    let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_s() - c0);
    let its: u32 = path.iter().map(|f| f.solution().iteration).sum();
    println!("\n{table}");
    println!(
        "warm-started path over the {} C values: {its} iterations, {wall:.2} s wall, {cpu:.2} CPU s; {} threads; peak RSS {:.0} MB",
        cs.len(),
        rayon::current_num_threads(),
        stages::peak_rss_mb()
    );
    std::fs::write(
        out.join("results.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "cold": results,
            "path": {"iterations": its, "wall_s": wall, "cpu_s": cpu},
            "threads": rayon::current_num_threads(),
        }))
        .unwrap(),
    )
    .unwrap();
}
