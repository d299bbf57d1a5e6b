//! Beyond one machine: the artefact store on a real S3-compatible server (SeaweedFS, started
//! by `scripts/s3-up.sh`), task plans, `run-task` and its exit codes.
#![allow(missing_docs, clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::sync::{Arc, Barrier};

use common::{
    PIPELINE, run_s3, s3_env, s3_url, standard, store_outputs, store_outputs_except_timings, text,
};
use pipeline::cache::key::{ArtefactKey, KeyInputs};
use pipeline::cache::remote::RemoteStore;
use pipeline::cache::store::{ArtefactId, Lookup, Manifest, Store, Verify};

const TESTKIT: &str = env!("CARGO_BIN_EXE_affmap-testkit");

/// The client options (environment variables, lower-cased) for a store URL's service.
fn client_options(url: &str) -> Vec<(String, String)> {
    let (env, prefix) = if url.starts_with("az://") {
        (common::az_env(), "AZURE_")
    } else {
        (s3_env(), "AWS_")
    };
    env.iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k.to_ascii_lowercase(), v.clone()))
        .collect()
}

fn manifest(id: &ArtefactId) -> Manifest {
    Manifest::new(id, KeyInputs::bare(&id.kind))
}

fn publish(store: &RemoteStore, id: &ArtefactId, body: &[u8]) -> Vec<u8> {
    let st = store.begin(id).unwrap();
    std::fs::create_dir_all(st.out_dir().join("slot")).unwrap();
    std::fs::write(st.out_dir().join("slot/data.bin"), body).unwrap();
    std::fs::write(st.out_dir().join("slot/other.txt"), b"same in both").unwrap();
    let e = store.publish(st, manifest(id)).unwrap();
    std::fs::read(e.slot_dir("slot").join("data.bin")).unwrap()
}

/// A raw client on the test bucket, to inspect and damage what affmap wrote.
fn raw_bucket(url: &str) -> (Arc<dyn object_store::ObjectStore>, object_store::path::Path) {
    let (store, prefix) =
        object_store::parse_url_opts(&url.parse().unwrap(), client_options(url)).unwrap();
    (Arc::from(store), prefix)
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(f)
}

fn list(
    store: &Arc<dyn object_store::ObjectStore>,
    prefix: &object_store::path::Path,
) -> Vec<String> {
    use futures::TryStreamExt as _;
    let mut v: Vec<String> = block_on(store.list(Some(prefix)).try_collect::<Vec<_>>())
        .unwrap()
        .into_iter()
        .map(|m| m.location.to_string())
        .collect();
    v.sort();
    v
}

#[test]
fn publishing_is_create_if_absent_and_reads_verify_the_manifest() {
    store_semantics(&s3_url("race"));
}

/// The same on Azure Blob Storage (Azurite, the Azure emulator, on 127.0.0.1).
#[test]
fn publishing_on_azure_blob_storage_too() {
    store_semantics(&common::az_url("race"));
    // And a pipeline through az://: read back into an empty cache, the same bytes as a run on
    // a local store.
    let ws = standard();
    let url = common::az_url("pipeline");
    let run = |args: &[&str]| {
        let mut c = std::process::Command::new(TESTKIT);
        c.args(args).current_dir(ws.path()).env_remove("RUST_LOG");
        for (k, v) in common::az_env() {
            c.env(k, v);
        }
        let out = c.output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    run(&[
        "run",
        "p.toml",
        "--json",
        "-q",
        "--store",
        &url,
        "--cache-dir",
        "c1",
    ]);
    let v = run(&[
        "run",
        "p.toml",
        "--json",
        "-q",
        "--store",
        &url,
        "--cache-dir",
        "c2",
    ]);
    assert!(common::jobs(&v).iter().all(|(_, _, c)| c == "hit"), "{v}");
    let (code, _) = ws.run_json("p.toml", &["--store", "local"]);
    assert_eq!(code, 0);
    let local = store_outputs(&ws.path().join("local"));
    assert!(local.len() >= 8);
    assert_eq!(local, store_outputs(&ws.path().join("c2")));
}

fn store_semantics(url: &str) {
    use object_store::ObjectStoreExt as _;
    let url = url.to_owned();
    let opts = client_options(&url);
    let id = ArtefactId {
        kind: "k".into(),
        key: ArtefactKey("cd".repeat(32)),
    };
    // Two workers, two caches, the same key, different bytes (as two runs of a stage whose
    // output holds a timing would give), published at the same moment: both succeed, and
    // both end up holding the one artefact the store kept.
    let caches: Vec<tempfile::TempDir> = (0..4).map(|_| tempfile::tempdir().unwrap()).collect();
    let barrier = Arc::new(Barrier::new(2));
    let results: Vec<Vec<u8>> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..2)
            .map(|i| {
                let (url, opts, id, barrier) = (&url, &opts, &id, barrier.clone());
                let cache = caches[i].path().to_path_buf();
                sc.spawn(move || {
                    let store = RemoteStore::open_with_options(url, cache, opts).unwrap();
                    let body = vec![b'a' + i as u8; 300_000];
                    barrier.wait();
                    publish(&store, id, &body)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(
        results[0], results[1],
        "both workers must hold the same artefact"
    );
    let (raw, prefix) = raw_bucket(&url);
    let objects = list(&raw, &prefix);
    let manifests: Vec<&String> = objects
        .iter()
        .filter(|p| p.ends_with("/manifest.json"))
        .collect();
    assert_eq!(manifests.len(), 1, "{objects:#?}");
    let uploads: std::collections::BTreeSet<&str> = objects
        .iter()
        .filter_map(|p| p.split("/uploads/").nth(1))
        .filter_map(|r| r.split('/').next())
        .collect();
    assert_eq!(
        uploads.len(),
        1,
        "the loser's upload is removed: {objects:#?}"
    );

    // A third machine reads it back, verified.
    let reader = RemoteStore::open_with_options(&url, caches[2].path(), &opts).unwrap();
    let Lookup::Hit(e) = reader.lookup(&id, Verify::Sizes).unwrap() else {
        panic!("not found")
    };
    assert_eq!(
        std::fs::read(e.slot_dir("slot").join("data.bin")).unwrap(),
        results[0]
    );
    // Publishing again (a retried task) keeps what is there.
    let again = RemoteStore::open_with_options(&url, caches[3].path(), &opts).unwrap();
    assert_eq!(publish(&again, &id, &vec![b'z'; 300_000]), results[0]);

    // Damage the stored file (same size, other bytes): a fresh reader refuses it.
    let data = objects
        .iter()
        .find(|p| p.ends_with("/out/slot/data.bin"))
        .unwrap();
    let data = object_store::path::Path::from(data.as_str());
    block_on(raw.put(&data, vec![b'q'; 300_000].into())).unwrap();
    let fresh = tempfile::tempdir().unwrap();
    let reader = RemoteStore::open_with_options(&url, fresh.path(), &opts).unwrap();
    let Lookup::Corrupt(why) = reader.lookup(&id, Verify::Sizes).unwrap() else {
        panic!("damage not noticed")
    };
    assert!(why.contains("does not match its content hash"), "{why}");
    // Missing: also refused, and nothing half-written is left in the cache.
    block_on(raw.delete(&data)).unwrap();
    let fresh = tempfile::tempdir().unwrap();
    let reader = RemoteStore::open_with_options(&url, fresh.path(), &opts).unwrap();
    let Lookup::Corrupt(why) = reader.lookup(&id, Verify::Sizes).unwrap() else {
        panic!("missing file not noticed")
    };
    assert!(why.contains("missing"), "{why}");
    assert!(reader.cache().list().unwrap().is_empty());
    // gc-style removal takes the manifest and every upload.
    assert!(reader.remove(&id).unwrap() > 0);
    assert!(list(&raw, &prefix).is_empty());
}

fn tasks_json(dir: &Path, file: &str, store: &str) -> serde_json::Value {
    let out = run_s3(
        TESTKIT,
        dir,
        &[
            "plan", file, "--tasks", "--format", "json", "--store", store,
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn tasks_one_by_one_into_s3_equal_a_single_process_run() {
    let ws = standard();
    let url = s3_url("tasks");
    // Before anything ran: the plan is already complete (fixed batches), per-scene tasks
    // are pending on the generator.
    let plan = tasks_json(ws.path(), "p.toml", &url);
    let tasks = plan["tasks"].as_array().unwrap();
    let shape: Vec<(String, Option<u64>, String)> = tasks
        .iter()
        .map(|t| {
            (
                t["stage"].as_str().unwrap().to_owned(),
                t["batch"].as_u64(),
                t["state"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    assert_eq!(plan["scene_batches"], 4);
    assert_eq!(shape.len(), 8, "{shape:?}");
    assert_eq!(shape[0], ("gen".into(), None, "todo".into()));
    assert_eq!(shape[1], ("stats".into(), Some(0), "pending".into()));
    assert_eq!(shape[4].1, Some(3));
    // Dependencies: stats batch b after gen; total after every stats batch.
    assert_eq!(tasks[2]["deps"], serde_json::json!([0]));
    let total = tasks.iter().find(|t| t["stage"] == "total").unwrap();
    assert_eq!(total["deps"], serde_json::json!([1, 2, 3, 4]));
    let summary = tasks.iter().find(|t| t["stage"] == "summary").unwrap();
    let join_index = tasks.iter().position(|t| t["stage"] == "join").unwrap();
    assert_eq!(summary["deps"], serde_json::json!([join_index]));

    // Run them in plan order, the index coming each of the ways a scheduler gives it.
    for (i, t) in tasks.iter().enumerate() {
        let stage = t["stage"].as_str().unwrap();
        // A dataset-wide stage ignores an array index inherited from the environment.
        let batch = t["batch"].as_u64().unwrap_or(3).to_string();
        let i_s = i.to_string();
        let out = match i % 4 {
            0 => run_s3(
                TESTKIT,
                ws.path(),
                &["run-task", "p.toml", "--index", &i_s, "--store", &url, "-q"],
                &[],
            ),
            1 => run_s3(
                TESTKIT,
                ws.path(),
                &[
                    "run-task", "p.toml", "--stage", stage, "--store", &url, "-q",
                ],
                &[("SLURM_ARRAY_TASK_ID", &batch)],
            ),
            2 => run_s3(
                TESTKIT,
                ws.path(),
                &[
                    "run-task", "p.toml", "--stage", stage, "--store", &url, "-q",
                ],
                &[("JOB_COMPLETION_INDEX", &batch)],
            ),
            _ => run_s3(
                TESTKIT,
                ws.path(),
                &["run-task", "p.toml", "--store", &url, "-q"],
                &[("AWS_BATCH_JOB_ARRAY_INDEX", &i_s)],
            ),
        };
        assert_eq!(
            out.status.code(),
            Some(0),
            "task {i} ({stage}): {}",
            text(&out.stderr)
        );
    }
    let plan = tasks_json(ws.path(), "p.toml", &url);
    let states: Vec<&str> = plan["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["state"].as_str().unwrap())
        .collect();
    assert!(states.iter().all(|s| *s == "done"), "{states:?}");
    // Each scene is in exactly one batch: 4 scenes over 4 batches.
    let scenes: Vec<String> = plan["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["stage"] == "stats")
        .flat_map(|t| t["scenes"].as_array().unwrap().clone())
        .map(|s| s.as_str().unwrap().to_owned())
        .collect();
    assert_eq!(scenes, ["scene_000", "scene_001", "scene_002", "scene_003"]);

    // Planning against the object store checks for artefacts without downloading them:
    // only the generator's scene set (the scene list) reaches a fresh cache.
    let out = run_s3(
        TESTKIT,
        ws.path(),
        &[
            "plan",
            "p.toml",
            "--tasks",
            "--store",
            &url,
            "--cache-dir",
            "plan-cache",
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(
        text(&out.stdout).contains(": done"),
        "{}",
        text(&out.stdout)
    );
    let kinds: Vec<String> = std::fs::read_dir(ws.path().join("plan-cache/objects"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(kinds, ["gen_scenes"]);

    // Every task again: all exit 0 at once.
    for i in 0..8 {
        let out = run_s3(
            TESTKIT,
            ws.path(),
            &[
                "run-task",
                "p.toml",
                "--index",
                &i.to_string(),
                "--store",
                &url,
            ],
            &[],
        );
        assert_eq!(out.status.code(), Some(0));
        assert!(
            text(&out.stderr).contains("every output is in the store already"),
            "{}",
            text(&out.stderr)
        );
    }

    // The same pipeline in one process on a local store: the same bytes.
    let (code, _) = ws.run_json("p.toml", &["--store", "local-store"]);
    assert_eq!(code, 0);
    // Read everything back from S3 into an empty cache: all hits, identical.
    let v = common::run_from_store(TESTKIT, ws.path(), "p.toml", &url, "fresh-cache", &[]);
    assert!(common::jobs(&v).iter().all(|(_, _, c)| c == "hit"), "{v}");
    let local = store_outputs(&ws.path().join("local-store"));
    assert!(local.len() >= 8);
    assert_eq!(local, store_outputs(&ws.path().join("fresh-cache")));
    assert_eq!(
        store_outputs_except_timings(&ws.path().join("local-store")).len(),
        local.len()
    );
}

#[test]
fn a_gather_task_with_missing_inputs_fails_clearly_and_waits_if_asked() {
    let ws = standard();
    let url = s3_url("gather");
    // Only the generator and one batch of the per-scene stage.
    for args in [
        &["--index", "0"][..],
        &["--stage", "stats", "--index", "1"][..],
    ] {
        let mut a = vec!["run-task", "p.toml", "--store", url.as_str(), "-q"];
        a.extend_from_slice(args);
        let out = run_s3(TESTKIT, ws.path(), &a, &[]);
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    let out = run_s3(
        TESTKIT,
        ws.path(),
        &["run-task", "p.toml", "--stage", "total", "--store", &url],
        &[],
    );
    assert_eq!(out.status.code(), Some(4), "{}", text(&out.stderr));
    let err = text(&out.stderr);
    assert!(
        err.contains("3 input artefact(s) are not in the store"),
        "{err}"
    );
    for sc in ["scene_000", "scene_002", "scene_003"] {
        assert!(
            err.contains(&format!("stage \"stats\", scene \"{sc}\"")),
            "{err}"
        );
    }
    assert!(!err.contains("scene_001"), "{err}");
    // Nothing was published for it.
    let plan = tasks_json(ws.path(), "p.toml", &url);
    let total = plan["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["stage"] == "total")
        .unwrap()
        .clone();
    assert_eq!(total["state"], "todo");

    // With --wait-for-inputs it picks them up once another worker has made them.
    let dir = ws.path().to_path_buf();
    let url2 = url.clone();
    let waiter = std::thread::spawn(move || {
        run_s3(
            TESTKIT,
            &dir,
            &[
                "run-task",
                "p.toml",
                "--stage",
                "total",
                "--store",
                &url2,
                "--wait-for-inputs",
                "120",
            ],
            &[],
        )
    });
    std::thread::sleep(std::time::Duration::from_secs(2));
    for b in ["0", "2", "3"] {
        let out = run_s3(
            TESTKIT,
            ws.path(),
            &[
                "run-task", "p.toml", "--stage", "stats", "--index", b, "--store", &url, "-q",
            ],
            &[],
        );
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    let out = waiter.join().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));

    // Usage errors: an index past the end, a stage that does not exist, no index at all, an
    // index variable that is not a number.
    type Case<'a> = (&'a [&'a str], &'a [(&'a str, &'a str)], &'a str);
    let cases: [Case<'_>; 4] = [
        (
            &["--index", "8"],
            &[],
            "task index 8 is out of range: pipeline \"p\" has 8 tasks",
        ),
        (&["--stage", "totl"], &[], "did you mean \"total\""),
        (&[], &[], "SLURM_ARRAY_TASK_ID"),
        (
            &[],
            &[("SLURM_ARRAY_TASK_ID", "x1")],
            "$SLURM_ARRAY_TASK_ID is \"x1\"",
        ),
    ];
    for (args, env, message) in cases {
        let mut a = vec!["run-task", "p.toml", "--store", url.as_str()];
        a.extend_from_slice(args);
        let out = run_s3(TESTKIT, ws.path(), &a, env);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(
            text(&out.stderr).contains(message),
            "{args:?}: {}",
            text(&out.stderr)
        );
    }
}

#[test]
fn a_permanent_data_error_has_its_own_exit_code() {
    let ws = common::Workspace::new();
    ws.write(
        "p.toml",
        &PIPELINE.replace(
            "scenes = { stage = \"gen.scenes\" }",
            "scenes = { glob = \"scenes/*.txt\" }",
        ),
    );
    ws.write("labels/a.csv", "scene_000,chair\n");
    ws.write("scenes/good.txt", "1\n2\n");
    ws.write("scenes/bad.txt", "1\nnot a number\n");
    let url = s3_url("permanent");
    // Batch 0 holds "bad" (sorted first), batch 1 "good".
    let out = run_s3(
        TESTKIT,
        ws.path(),
        &[
            "run-task", "p.toml", "--stage", "stats", "--index", "0", "--store", &url,
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(65), "{}", text(&out.stderr));
    let err = text(&out.stderr);
    assert!(err.contains("scene \"bad\" (permanent)"), "{err}");
    assert!(
        err.contains("line 2: \"not a number\" is not a number"),
        "{err}"
    );
    let out = run_s3(
        TESTKIT,
        ws.path(),
        &[
            "run-task", "p.toml", "--stage", "stats", "--index", "1", "--store", &url,
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
}

/// `export slurm p.toml --store URL EXTRA… -o OUT` in `ws`: the script, checked to parse.
fn export_slurm(ws: &Path, url: &str, extra: &[&str], out_file: &str) -> String {
    let mut args = vec!["export", "slurm", "p.toml", "--store", url];
    args.extend_from_slice(extra);
    args.extend(["-o", out_file]);
    let out = run_s3(TESTKIT, ws, &args, &[]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let script = std::fs::read_to_string(ws.join(out_file)).unwrap();
    // bash can parse it.
    let check = std::process::Command::new("bash")
        .args(["-n", out_file])
        .current_dir(ws)
        .output()
        .unwrap();
    assert!(check.status.success(), "{}", text(&check.stderr));
    script
}

#[test]
fn export_writes_a_slurm_script_and_indexed_jobs() {
    let ws = standard();
    let url = s3_url("export");
    let script = export_slurm(
        ws.path(),
        &url,
        &[
            "-P",
            "stages.stats.params.scale=3",
            "--sbatch-arg=--partition=debug",
        ],
        "submit.sh",
    );
    assert!(
        script.contains("jid_stats=$(submit p.stats stats \"${jid_gen}\" 0-3)"),
        "{script}"
    );
    assert!(
        script.contains("jid_total=$(submit p.total total \"${jid_stats}\")"),
        "{script}"
    );
    assert!(
        script.contains("jid_join=$(submit p.join join \"${jid_stats}\")"),
        "{script}"
    );
    assert!(
        script.contains(&format!(
            "ARGS=(-P stages.stats.params.scale=3 --store {url})"
        )),
        "{script}"
    );
    assert!(
        script.contains("SBATCH_ARGS=(--partition=debug)"),
        "{script}"
    );
    assert!(script.contains("afterok:$3"), "{script}");
    assert!(
        script.contains("MEM=''"),
        "no --mem without a budget: {script}"
    );
    // With a memory budget every job asks for it and a quarter more.
    let with_mem = export_slurm(
        ws.path(),
        &url,
        &["-P", "resources.memory_mb=2048"],
        "submit-mem.sh",
    );
    assert!(with_mem.contains("MEM=2560M"), "{with_mem}");
    assert!(with_mem.contains(r#"opts+=(--mem="$MEM")"#), "{with_mem}");

    let out = run_s3(
        TESTKIT,
        ws.path(),
        &[
            "export",
            "k8s",
            "p.toml",
            "--store",
            &url,
            "--image",
            "registry.example/affmap:1",
            "--env-secret",
            "affmap-s3",
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let yaml = text(&out.stdout);
    // Parsed by a real YAML reader: a ConfigMap and one Indexed Job per stage.
    common::python_check("check_k8s.py", &ws.write("jobs.yaml", &yaml));
    // Each document is a JSON object (JSON is YAML): read them back as serde values.
    let body: String = yaml
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| format!("{l}\n"))
        .collect();
    let docs: Vec<serde_json::Value> = body
        .split("\n---\n")
        .map(|d| serde_json::from_str(d).unwrap_or_else(|e| panic!("{e}: {d}")))
        .collect();
    assert_eq!(docs.len(), 6, "{yaml}");
    assert_eq!(docs[0]["kind"], "ConfigMap");
    let jobs = &docs[1..];
    assert!(jobs.iter().all(|j| j["kind"] == "Job"), "{yaml}");
    let stats_job = jobs
        .iter()
        .find(|j| j["metadata"]["name"] == "affmap-p-stats")
        .unwrap();
    assert_eq!(stats_job["spec"]["completionMode"], "Indexed");
    assert_eq!(stats_job["spec"]["completions"], 4);
    let container = &stats_job["spec"]["template"]["spec"]["containers"][0];
    let cmd: Vec<&str> = container["command"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    assert!(
        cmd.ends_with(&["--wait-for-inputs", "86400", "--store", url.as_str()]),
        "{cmd:?}"
    );
    assert_eq!(container["image"], "registry.example/affmap:1");
    assert_eq!(container["envFrom"][0]["secretRef"]["name"], "affmap-s3");
    assert_eq!(
        stats_job["spec"]["podFailurePolicy"]["rules"][0]["onExitCodes"]["values"],
        serde_json::json!([2, 65])
    );
}

#[test]
fn the_store_url_can_be_given_in_the_pipeline_file() {
    let ws = standard();
    let url = s3_url("from-file");
    let text_with_url = format!("{PIPELINE}\n[store]\nurl = \"{url}\"\npath = \"cache\"\n");
    ws.write("q.toml", &text_with_url);
    let out = run_s3(TESTKIT, ws.path(), &["run", "q.toml", "-q"], &[]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let plan = tasks_json(ws.path(), "q.toml", &url);
    assert_eq!(plan["store"], url.as_str());
    assert!(ws.path().join("cache/objects").is_dir());
    // Not a URL: a config error naming the key.
    ws.write(
        "r.toml",
        &format!("{PIPELINE}\n[store]\nurl = \"bucket/prefix\"\n"),
    );
    let out = run_s3(TESTKIT, ws.path(), &["plan", "r.toml"], &[]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.contains("store.url") && err.contains("is not a URL"),
        "{err}"
    );
    // Credentials wrong: a clear error naming the store, not a panic.
    let out = run_s3(
        TESTKIT,
        ws.path(),
        &["run", "q.toml", "-q", "--cache-dir", "other"],
        &[("AWS_SECRET_ACCESS_KEY", "wrong")],
    );
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    let err = text(&out.stderr);
    assert!(err.contains(&url) && err.contains("failed"), "{err}");
}

#[test]
fn gc_on_the_object_store_keeps_what_the_pipeline_references() {
    let ws = standard();
    let url = s3_url("gc");
    for extra in [&["-P", "stages.stats.params.scale=3"][..], &[][..]] {
        let mut a = vec!["run", "p.toml", "-q", "--store", url.as_str()];
        a.extend_from_slice(extra);
        let out = run_s3(TESTKIT, ws.path(), &a, &[]);
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    let out = run_s3(TESTKIT, ws.path(), &["gc", "p.toml", "--store", &url], &[]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let removed = text(&out.stdout)
        .lines()
        .filter(|l| l.starts_with("removed "))
        .count();
    assert_eq!(removed, 7, "{}", text(&out.stdout));
    // What the file references is still in the bucket (a fresh cache gets it all as hits);
    // the overridden run's artefacts are gone from it.
    let v = common::run_from_store(TESTKIT, ws.path(), "p.toml", &url, "c2", &[]);
    assert!(common::jobs(&v).iter().all(|(_, _, c)| c == "hit"), "{v}");
    let v = common::run_from_store(
        TESTKIT,
        ws.path(),
        "p.toml",
        &url,
        "c3",
        &["-P", "stages.stats.params.scale=3"],
    );
    assert_eq!(common::ran(&v).len(), 7, "{v}");
}
