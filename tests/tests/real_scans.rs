//! Real scans in a learning pipeline (#18): generated rooms with labels and real office
//! recordings from `../shared/external/` without, in one pipeline. The labelled rooms are split,
//! trained on and scored; the office is featurised and mapped by the final model, and the
//! report shows its maps without scores. A new recording retrains nothing.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{affmap, ran, text};
use stages::core::formats::split::SplitFile;
use stages::learn::data::load_examples;
use stages::learn::model::Model;

fn office(name: &str) -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/external/mcap/derived")
        .join(name);
    std::fs::canonicalize(&p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .display()
        .to_string()
}

/// Ingest, voxels and features, the same in both pipelines (so the maps can be compared).
const PER_SCENE: &str = r#"[stages.clouds]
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
"#;

fn pipeline(office_files: &[&str]) -> String {
    let files: Vec<String> = office_files
        .iter()
        .map(|f| format!("{:?}", office(f)))
        .collect();
    format!(
        r#"version = 1
name = "real"

[dataset.scenes.synthetic]
stage = "rooms.scans"
labels = {{ stage = "rooms.labels" }}

[dataset.scenes.office]
files = [{}]

[stages.rooms]
kind = "synth_scenes"
params = {{ rooms = 8, seed = 3, room_size_m = [4.0, 5.0], camera = {{ downsample = 16 }} }}

{per_scene}
[stages.split]
kind = "split"
inputs = {{ features = "features.features", grid = "voxels.grid", labels = "dataset.labels" }}
params = {{ k = 2, seed = 3 }}

[stages.gaussian]
kind = "train"
inputs = {{ features = "features.features", split = "split.split" }}
params = {{ method = "gaussian", rotations = 2 }}

[stages.gaussian_folds]
kind = "train"
inputs = {{ features = "features.features", split = "split.split" }}
params = {{ method = "gaussian", rotations = 2, final_model = false }}

[stages.evaluate]
kind = "evaluate"
inputs = {{ features = "features.features", split = "split.split", models = ["gaussian.models"] }}

[stages.maps]
kind = "affordance_map"
inputs = {{ features = "features.features", grid = "voxels.grid", cloud = "clouds.cloud", models = "gaussian.models", split = "split.split" }}

[stages.maps_folds]
kind = "affordance_map"
inputs = {{ features = "features.features", grid = "voxels.grid", cloud = "clouds.cloud", models = "gaussian_folds.models", split = "split.split" }}

[stages.search]
kind = "object_search"
inputs = {{ map = "maps.map", grid = "voxels.grid", rooms = "rooms.rooms" }}

[stages.bundle]
kind = "bundle"
inputs = {{ models = "gaussian.models", features = "features.features", grid = "voxels.grid", split = "split.split" }}
export = {{ bundle = "models/{{name}}" }}

[stages.report]
kind = "report"
inputs = {{ evaluation = "evaluate.evaluation", split = "split.split", grid = "voxels.grid", cloud = "clouds.cloud", search = "search.search", maps = "maps.map" }}
"#,
        files.join(", "),
        per_scene = PER_SCENE
    )
}

fn run(dir: &Path) -> serde_json::Value {
    let out = affmap(dir, &["run", "real.toml", "--json", "-q"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn warnings(v: &serde_json::Value, stage: &str, scene: &str) -> Vec<String> {
    common::stage_json(v, stage)["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["scene"] == scene)
        .unwrap()["warnings"]
        .as_array()
        .map(|w| {
            w.iter()
                .map(|x| x.as_str().unwrap_or_default().to_owned())
                .collect()
        })
        .unwrap_or_default()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

const MAP: &str = "office.office1_map_ps16_rgb_zstd";
const FRAMES: &str = "office.office1_frames6_tfchain_ps32_zstd";
const KINECT: &str = "office.office1_kinect_organized_ps32_lz4";

#[test]
fn generated_rooms_train_and_real_recordings_are_mapped_by_the_final_model() {
    let ws = tempfile::tempdir().unwrap();
    let dir = ws.path();
    std::fs::write(
        dir.join("real.toml"),
        pipeline(&["office1_map_ps16_rgb_zstd.mcap"]),
    )
    .unwrap();
    let v = run(dir);

    // Only the labelled rooms are split (and so trained on and scored).
    let split = SplitFile::read(&common::job_outputs(dir, &v, "split", "split")[""]).unwrap();
    let labelled: Vec<String> = (0..8).map(|i| format!("synthetic.room_{i:03}")).collect();
    assert_eq!(split.scenes.keys().cloned().collect::<Vec<_>>(), labelled);
    // Every per-scene stage ran for the office too, under an id that says its source.
    let features = common::job_outputs(dir, &v, "features", "features");
    assert_eq!(features.len(), 9);
    assert!(features.contains_key(MAP), "{:?}", features.keys());

    // The office is mapped by the final model (trained on every labelled room), and its
    // scores are that model's on the office's features.
    let models = &common::job_outputs(dir, &v, "gaussian", "models")[""];
    let maps = common::job_outputs(dir, &v, "maps", "map");
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let meta = json(&maps[MAP].join(a).join("model.json"));
        assert_eq!(meta["model"], "final", "{meta}");
        assert!(meta["fold"].is_null(), "{meta}");
        let model = Model::read(&models.join(a).join("final.json")).unwrap();
        assert!(model.final_model);
        let one = BTreeMap::from([(MAP.to_owned(), features[MAP].clone())]);
        let ex = load_examples(&one, a, model.params.features, &BTreeMap::new(), None).unwrap();
        let rows: Vec<u32> = (0..ex.m.n as u32).collect();
        let want = model.scorer.scores(&ex.m, &rows);
        let got: Vec<f64> =
            stages::core::formats::map::read_map_poses(&maps[MAP].join(a).join("scores.parquet"))
                .unwrap()
                .into_iter()
                .map(|(_, s)| s)
                .collect();
        assert_eq!(got, want, "{a}");
        assert_eq!(meta["poses"].as_u64().unwrap() as usize, want.len());
        // A labelled room is mapped by the fold that did not train on it.
        let room = &split.folds[1].test[0];
        assert_eq!(json(&maps[room].join(a).join("model.json"))["fold"], 1);
    }
    assert!(
        warnings(&v, "maps", MAP).is_empty(),
        "{:?}",
        warnings(&v, "maps", MAP)
    );
    // A train stage without a final model: the office falls back to fold 0's, and says so.
    let w = warnings(&v, "maps_folds", MAP);
    assert!(
        w.iter().any(|m| m
            == &format!(
                "{MAP} is in no fold and sitting_working has no final model (its train stage has \
                 final_model = false): mapped with fold 0's model, trained on part of the \
                 labelled scenes"
            )),
        "{w:?}"
    );
    let fm = common::job_outputs(dir, &v, "maps_folds", "map");
    assert_eq!(json(&fm[MAP].join("sitting_working/model.json"))["fold"], 0);

    // The search finds the generated rooms' monitors in rooms.json by the rooms' own names;
    // the office has none, so no simulated evaluation.
    let search = common::job_outputs(dir, &v, "search", "search");
    let room = json(&search["synthetic.room_000"].join("search.json"));
    assert!(!room["affordance_search"]["table"].is_null(), "{room}");
    let off = json(&search[MAP].join("search.json"));
    assert!(off["affordance_search"]["table"].is_null(), "{off}");
    assert!(
        warnings(&v, "search", MAP)
            .iter()
            .any(|m| m.starts_with("rooms.json has no room \"office1_map_ps16_rgb_zstd\"")),
        "{:?}",
        warnings(&v, "search", MAP)
    );

    // The report: the test rooms' scores as before, and the office's maps without scores.
    let rep = &common::job_outputs(dir, &v, "report", "report")[""];
    let md = std::fs::read_to_string(rep.join("report.md")).unwrap();
    let html = std::fs::read_to_string(rep.join("index.html")).unwrap();
    assert!(md.contains("## Maps of rooms without labels"), "{md}");
    assert!(html.contains("<h2>Maps of rooms without labels</h2>"));
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let f = format!("map_{MAP}_{a}.svg");
        assert_eq!(
            std::fs::read_to_string(rep.join("figures").join(&f)).unwrap(),
            std::fs::read_to_string(maps[MAP].join(a).join("heatmap.svg")).unwrap(),
            "{f}"
        );
        let n = json(&maps[MAP].join(a).join("model.json"))["detections"]
            .as_u64()
            .unwrap();
        assert!(md.contains(&format!(
            "{MAP}, {a}: gaussian (final model), {n} detection{} of",
            if n == 1 { "" } else { "s" }
        )));
        assert_eq!(
            rep.join("figures")
                .join(format!("view3d_{MAP}_{a}.svg"))
                .is_file(),
            n > 0,
            "{a}: a 3-D view exactly when there are detections"
        );
    }
    // No score anywhere names the office.
    let results = std::fs::read_to_string(rep.join("results.json")).unwrap();
    assert!(!results.contains("office"), "the office has no scores");

    // A second recording of the office: its own per-scene jobs and the report run; nothing
    // that reads the labelled rooms does (the split, the models, the evaluation, their maps).
    std::fs::write(
        dir.join("real.toml"),
        pipeline(&[
            "office1_map_ps16_rgb_zstd.mcap",
            "office1_frames6_tfchain_ps32_zstd.mcap",
        ]),
    )
    .unwrap();
    let v2 = run(dir);
    assert_eq!(
        ran(&v2),
        [
            format!("clouds[{FRAMES}]"),
            format!("features[{FRAMES}]"),
            format!("maps[{FRAMES}]"),
            format!("maps_folds[{FRAMES}]"),
            "report".to_owned(),
            format!("search[{FRAMES}]"),
            format!("voxels[{FRAMES}]"),
        ]
    );
    let rep2 = &common::job_outputs(dir, &v2, "report", "report")[""];
    assert!(
        rep2.join("figures")
            .join(format!("map_{FRAMES}_sitting_working.svg"))
            .is_file()
    );
    // The same room from two recordings: mapped by the same model, to the same extent.
    let maps2 = common::job_outputs(dir, &v2, "maps", "map");
    assert_eq!(maps2[MAP], maps[MAP], "the first recording's map is reused");
    let m2 = json(&maps2[FRAMES].join("sitting_working/model.json"));
    assert_eq!(m2["model"], "final");
    assert_eq!(
        m2["threshold"],
        json(&maps[MAP].join("sitting_working/model.json"))["threshold"]
    );

    // The final model is retrained only when what it is trained on or with changes: a map
    // setting reruns the maps and what reads them; a training setting reruns that train stage
    // (its folds and final model), its bundle and what reads them, not the split.
    let with = |kv: &str| -> serde_json::Value {
        let out = affmap(dir, &["run", "real.toml", "--json", "-q", "-P", kv]);
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let r = ran(&with("stages.maps.params.nms_radius_m=0.4"));
    assert!(
        r.iter()
            .all(|j| j.starts_with("maps[") || j.starts_with("search[") || j == "report"),
        "{r:?}"
    );
    let r = ran(&with("stages.gaussian.params.min_sigma_m=0.02"));
    for j in ["gaussian", "bundle", "evaluate", "report"] {
        assert!(r.contains(&j.to_owned()), "{j} did not rerun: {r:?}");
    }
    assert!(
        !r.iter()
            .any(|j| j == "split" || j == "gaussian_folds" || j.starts_with("features[")),
        "{r:?}"
    );

    // Back to the file's settings: every artefact cached, the bundle exported from them again.
    let r = ran(&run(dir));
    assert!(r.is_empty(), "{r:?}");

    // The bundle: the final models byte for byte, with what their features must be.
    let bundle = dir.join("models/real");
    let b = stages::core::formats::bundle::BundleFile::read(&bundle).unwrap();
    assert_eq!(b.trained_on, labelled);
    assert_eq!(b.voxel_size_m, 0.1);
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        assert!(
            std::fs::read(bundle.join(a).join("final.json")).unwrap()
                == std::fs::read(models.join(a).join("final.json")).unwrap(),
            "{a}: the bundle's final.json is not the train stage's"
        );
        let m = &b.models[a];
        assert_eq!(m.method, "gaussian");
        assert_eq!(m.feature_spec["theta_step_rad"].to_string(), "0.785398");
        assert!(m.feature_spec.get("scene").is_none());
        assert_eq!(m.skeleton["affordance"], a, "{}", m.skeleton);
    }
    assert!(bundle.join("provenance.json").is_file());

    // A second pipeline with no labels and no training maps another recording of the office,
    // and the first one again, from the bundle alone: the same map bytes for the same room.
    std::fs::write(dir.join("mapper.toml"), mapper(&bundle)).unwrap();
    let out = affmap(
        dir,
        &["run", "mapper.toml", "--store", "mapstore", "--json", "-q"],
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let mv: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mmaps = common::job_outputs(dir, &mv, "maps", "map");
    assert_eq!(
        mmaps.keys().collect::<Vec<_>>(),
        [KINECT, MAP],
        "{:?}",
        mmaps.keys()
    );
    let first = common::snapshot(&maps2[MAP]);
    assert!(first.len() >= 16, "{first:?}");
    assert!(
        common::snapshot(&mmaps[MAP]) == first,
        "the bundle's maps of {MAP} differ from the training pipeline's"
    );
    assert_eq!(
        json(&mmaps[KINECT].join("standing_working/model.json"))["model"],
        "final"
    );
    // The bundle re-exported unchanged (a new provenance.json, the same models): nothing reruns.
    let _ = run(dir);
    let out = affmap(
        dir,
        &["run", "mapper.toml", "--store", "mapstore", "--json", "-q"],
    );
    let mv2: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(ran(&mv2).is_empty(), "{:?}", ran(&mv2));
    // Features unlike the bundle's are refused when the pipeline is loaded, before anything is
    // featurised: a featurise setting and the voxelise settings that decide the features,
    // each naming the setting, both values and the fix.
    for (set, key, want) in [
        (
            "stages.features.params.theta_step_rad=0.5",
            "stages.features.params.theta_step_rad: is 0.5",
            "had theta_step_rad = 0.785398",
        ),
        (
            "stages.voxels.params.dt_source=\"horizontal\"",
            "stages.voxels.params.dt_source: is \"horizontal\"",
            "had dt_source = \"occupied\"",
        ),
        (
            "stages.voxels.params.min_points_per_voxel=5",
            "stages.voxels.params.min_points_per_voxel: is 5",
            "had min_points_per_voxel = ",
        ),
        (
            "stages.voxels.params.normal_cell_m=0.5",
            "stages.voxels.params.normal_cell_m: is 0.5",
            "had normal_cell_m = ",
        ),
        (
            "stages.voxels.params.floor_alignment=false",
            "stages.voxels.params.floor_alignment: is false",
            "had floor_alignment = true",
        ),
    ] {
        let out = affmap(
            dir,
            &[
                "run",
                "mapper.toml",
                "--store",
                "mapstore",
                "-q",
                "--json",
                "-P",
                set,
            ],
        );
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{set}: {err}");
        assert!(
            err.contains(key)
                && err.contains(want)
                && err.contains("models/real")
                && err.contains("(stages.maps.inputs.models) was trained on features whose")
                && err.contains("here, or map with a bundle trained with this setting"),
            "{set}: {err}"
        );
        assert!(out.stdout.is_empty(), "{set}: something ran");
    }
    // A bundle that is not there is a config error before anything runs.
    let out = affmap(
        dir,
        &[
            "run",
            "mapper.toml",
            "--store",
            "mapstore",
            "-q",
            "-P",
            "stages.maps.inputs.models={ bundle = \"models/nope\" }",
        ],
    );
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr)
            .contains("stages.maps.inputs.models: the bundle directory \"models/nope\" ("),
        "{}",
        text(&out.stderr)
    );
}

/// A mapping pipeline: the office's map and Kinect recordings, the same ingest, voxel and
/// feature settings, the maps from `bundle`.
fn mapper(bundle: &Path) -> String {
    format!(
        r#"version = 1
name = "mapper"

[dataset.scenes.office]
files = [{:?}, {:?}]

{per_scene}
[stages.maps]
kind = "affordance_map"
inputs = {{ features = "features.features", grid = "voxels.grid", cloud = "clouds.cloud", models = {{ bundle = {:?} }} }}
"#,
        office("office1_map_ps16_rgb_zstd.mcap"),
        office("office1_kinect_organized_ps32_lz4.mcap"),
        bundle.display().to_string(),
        per_scene = PER_SCENE
    )
}
