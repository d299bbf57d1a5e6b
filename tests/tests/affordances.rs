//! Affordances are data (#17 item 2): a fourth affordance — its own skeleton file and its own
//! label rows — runs end to end (featurise, split, train, evaluate, map, report) from the
//! pipeline file and data alone; an undeclared affordance in a label file and an affordance
//! without a skeleton are clear errors; editing the skeleton file reruns featurise.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, AsArray, Float64Array, StringArray};
use common::{affmap, ran, text};
use stages::core::formats::features::shard_skeleton;
use stages::core::formats::split::SplitFile;
use stages::learn::evaluation::Evaluation;

const PIPELINE: &str = r#"version = 1
name = "fourth"

[dataset]
scenes = { glob = "scans/*.mcap" }
labels = { files = ["labels.parquet", "leaning.parquet"] }

[stages.clouds]
kind = "ingest_mcap"
inputs = { scan = "dataset.scenes" }

[stages.voxels]
kind = "voxelise"
inputs = { cloud = "clouds.cloud" }
params = { voxel_size_m = 0.1 }

[stages.features]
kind = "featurise"
inputs = { grid = "voxels.grid", skeletons = { dir = "skeletons" } }
params = { affordances = AFFORDANCES, theta_steps = 8, theta_step_rad = 0.785398, xy_stride = 2, normal_cube = { size_m = 0.6, cell_m = 0.3, components = [2] } }

[stages.split]
kind = "split"
inputs = { features = "features.features", grid = "voxels.grid", labels = "dataset.labels" }
params = { k = 2, seed = 3, affordances = AFFORDANCES }

[stages.gaussian]
kind = "train"
inputs = { features = "features.features", split = "split.split" }
params = { method = "gaussian", rotations = 2 }

[stages.evaluate]
kind = "evaluate"
inputs = { features = "features.features", split = "split.split", models = ["gaussian.models"] }

[stages.maps]
kind = "affordance_map"
inputs = { features = "features.features", grid = "voxels.grid", cloud = "clouds.cloud", models = "gaussian.models", split = "split.split" }

[stages.report]
kind = "report"
inputs = { evaluation = "evaluate.evaluation", split = "split.split", grid = "voxels.grid", cloud = "clouds.cloud", maps = "maps.map" }
"#;

const TWO: &str = r#"["sitting_working", "standing_leaning"]"#;

/// A person leaning on a counter: the shipped standing skeleton, bent forward at the hips, its
/// torso lower.
fn leaning_skeleton() -> String {
    let shipped = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/skeletons/standing_working.json"),
    )
    .unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&shipped).unwrap();
    v["affordance"] = "standing_leaning".into();
    v["torso_height_m"] = 1.05.into();
    v["provenance"] = "test: the standing skeleton leaning forward".into();
    for j in v["joints"].as_array_mut().unwrap() {
        let z = j["z_m"].as_f64().unwrap();
        if z > 0.0 {
            // Above the torso: forward by a third of the height.
            j["y_m"] = (j["y_m"].as_f64().unwrap() + z / 3.0).into();
        } else {
            // Legs: the torso is 0.15 m lower, so is every joint below it relative to it.
            j["z_m"] = (z + 0.15).into();
        }
    }
    serde_json::to_string_pretty(&v).unwrap()
}

/// `labels.parquet`'s standing-working boxes as `affordance`'s, their z ranges at the leaning
/// torso's height.
fn relabel(dir: &Path, affordance: &str, out: &str) {
    let batches = stages::core::table::read_batches(&dir.join("labels.parquet")).unwrap();
    let b = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
    let aff = b.column_by_name("affordance").unwrap().as_string::<i32>();
    let keep: arrow::array::BooleanArray = (0..b.num_rows())
        .map(|i| Some(aff.value(i) == "standing_working"))
        .collect();
    let b = arrow::compute::filter_record_batch(&b, &keep).unwrap();
    assert!(
        b.num_rows() >= 4,
        "the rooms have {} standing boxes",
        b.num_rows()
    );
    let n = b.num_rows();
    let cols: Vec<ArrayRef> = b
        .schema()
        .fields()
        .iter()
        .zip(b.columns())
        .map(|(f, c)| -> ArrayRef {
            match f.name().as_str() {
                "affordance" => Arc::new(StringArray::from(vec![affordance; n])),
                "z_min_m" => Arc::new(Float64Array::from(vec![0.9; n])),
                "z_max_m" => Arc::new(Float64Array::from(vec![1.2; n])),
                _ => c.clone(),
            }
        })
        .collect();
    stages::core::table::write_parquet(&dir.join(out), b.schema(), cols).unwrap();
}

fn run(dir: &Path) -> serde_json::Value {
    let out = affmap(dir, &["run", "fourth.toml", "--json", "-q"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The learning rooms, the leaning skeleton file, `leaning.parquet` with the rooms' standing
/// boxes relabelled as `label_affordance`, and `fourth.toml` featurising and splitting
/// sitting-working and standing-leaning.
fn workspace(label_affordance: &str) -> tempfile::TempDir {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    common::synth_learning_rooms(dir);
    std::fs::create_dir(dir.join("skeletons")).unwrap();
    std::fs::write(
        dir.join("skeletons/standing_leaning.json"),
        leaning_skeleton(),
    )
    .unwrap();
    relabel(dir, label_affordance, "leaning.parquet");
    std::fs::write(
        dir.join("fourth.toml"),
        PIPELINE.replace("AFFORDANCES", TWO),
    )
    .unwrap();
    ws
}

fn single(dir: &Path, v: &serde_json::Value, stage: &str, slot: &str) -> std::path::PathBuf {
    common::job_outputs(dir, v, stage, slot)[""].clone()
}

#[test]
fn a_fourth_affordance_runs_end_to_end_from_its_skeleton_file_and_labels() {
    let ws = workspace("standing_leaning");
    let dir = ws.path();
    let v = run(dir);

    // Featurise placed the file's skeleton and recorded it in every shard.
    let features = common::job_outputs(dir, &v, "features", "features");
    assert_eq!(features.len(), 8);
    for d in features.values() {
        let shards = stages::core::formats::features::shard_files(d, "standing_leaning").unwrap();
        let (s, blake3) = shard_skeleton(&shards[0]).unwrap();
        assert_eq!(s.affordance.name(), "standing_leaning");
        assert_eq!(s.torso_height_m, 1.05);
        let placed = stages::core::skeleton::Placed::from_text(leaning_skeleton()).unwrap();
        assert_eq!(blake3, placed.blake3());
        let (w, _) = shard_skeleton(
            &stages::core::formats::features::shard_files(d, "sitting_working").unwrap()[0],
        )
        .unwrap();
        assert_eq!(w.torso_height_m, 0.82, "the built-in sitting skeleton");
        assert!(!d.join("standing_working").exists());
    }

    // The split counts its positives (Table 1) and folds it like the others.
    let split = SplitFile::read(&single(dir, &v, "split", "split")).unwrap();
    let names: Vec<&str> = split
        .imbalance
        .iter()
        .map(|i| i.affordance.name())
        .collect();
    assert_eq!(names, ["sitting_working", "standing_leaning"]);
    let leaning = &split.imbalance[1];
    assert!(
        leaning.positives > 0 && leaning.scenes_with_positives >= 2,
        "{leaning:?}"
    );

    // Trained per fold and finally, evaluated, mapped, reported.
    let models = single(dir, &v, "gaussian", "models");
    for f in ["fold-0.json", "fold-1.json", "final.json"] {
        assert!(models.join("standing_leaning").join(f).is_file(), "{f}");
    }
    let ev = Evaluation::read(&single(dir, &v, "evaluate", "evaluation")).unwrap();
    assert_eq!(
        ev.affordances.iter().map(|a| a.name()).collect::<Vec<_>>(),
        names
    );
    let s = ev
        .summary
        .iter()
        .find(|s| s.affordance.name() == "standing_leaning")
        .unwrap();
    assert!(s.f1.mean > 0.0, "{s:?}");
    let recorded = &ev.skeletons[&s.affordance];
    assert_eq!(
        *recorded,
        serde_json::from_str::<serde_json::Value>(&leaning_skeleton()).unwrap()
    );
    let maps = common::job_outputs(dir, &v, "maps", "map");
    assert_eq!(maps.len(), 8);
    for m in maps.values() {
        for f in [
            "scores.parquet",
            "detections.parquet",
            "heatmap.svg",
            "model.json",
        ] {
            assert!(m.join("standing_leaning").join(f).is_file(), "{f}");
        }
    }
    let report = single(dir, &v, "report", "report");
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("standing_leaning"), "{md}");
    assert!(
        md.contains(
            "From the pipeline's skeleton files (featurise's `skeletons` input): standing_leaning."
        ),
        "{md}"
    );
    let html = std::fs::read_to_string(report.join("index.html")).unwrap();
    assert!(html.contains("standing_leaning"));

    // An unchanged run reruns nothing; an edited skeleton reruns featurise and what follows.
    assert!(ran(&run(dir)).is_empty());
    std::fs::write(
        dir.join("skeletons/standing_leaning.json"),
        leaning_skeleton().replace("1.05", "1.1"),
    )
    .unwrap();
    let again = ran(&run(dir));
    assert!(again.iter().any(|j| j.starts_with("features")), "{again:?}");
    assert!(
        !again
            .iter()
            .any(|j| j.starts_with("clouds") || j.starts_with("voxels"))
    );
}

#[test]
fn undeclared_affordances_and_missing_skeletons_are_clear_errors() {
    // Label rows of an affordance the split does not declare.
    let ws = workspace("lying_down");
    let dir = ws.path();
    let out = affmap(dir, &["run", "fourth.toml", "-q"]);
    assert_ne!(out.status.code(), Some(0));
    let e = text(&out.stderr);
    assert!(e.contains("leaning.parquet"), "{e}");
    assert!(
        e.contains(
            "unknown affordance \"lying_down\" (known: sitting_relaxing, sitting_working, \
             standing_working, standing_leaning): declare it in the split's `affordances` (with \
             a skeleton for featurise)"
        ),
        "{e}"
    );

    // An affordance with neither a built-in skeleton nor a file.
    std::fs::write(
        dir.join("fourth.toml"),
        PIPELINE.replace("AFFORDANCES", r#"["lying_down"]"#),
    )
    .unwrap();
    let out = affmap(dir, &["run", "fourth.toml", "-q"]);
    assert_ne!(out.status.code(), Some(0));
    let e = text(&out.stderr);
    assert!(
        e.contains(
            "affordance lying_down has no skeleton: affmap ships skeletons for \
             sitting_relaxing, sitting_working, standing_working only; give featurise a \
             skeleton file for it"
        ),
        "{e}"
    );

    // A malformed name is refused when the pipeline is read.
    std::fs::write(
        dir.join("fourth.toml"),
        PIPELINE.replace("AFFORDANCES", r#"["Lying Down"]"#),
    )
    .unwrap();
    let out = affmap(dir, &["plan", "fourth.toml"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    let e = text(&out.stderr);
    assert!(
        e.contains("\"Lying Down\" is not an affordance name"),
        "{e}"
    );

    // Two files for one affordance.
    std::fs::write(dir.join("skeletons/copy.json"), leaning_skeleton()).unwrap();
    std::fs::write(
        dir.join("fourth.toml"),
        PIPELINE.replace("AFFORDANCES", TWO),
    )
    .unwrap();
    let out = affmap(dir, &["run", "fourth.toml", "-q"]);
    assert_ne!(out.status.code(), Some(0));
    let e = text(&out.stderr);
    assert!(
        e.contains("are both skeletons of affordance standing_leaning: keep one"),
        "{e}"
    );
}
