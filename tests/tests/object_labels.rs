//! Labels from object annotations (issue 47, items 2 and 3): a small hand-made room with
//! per-point classes and instances gets the boxes a person would draw, through the API and
//! through a pipeline from a PLY scan to a split.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::io::Write;

use common::{affmap, job_outputs, run_json, text};
use stages::core::formats::cloud::{Extra, SceneCloud, Values};
use stages::core::formats::labels::{LabelRecord, read_label_file};
use stages::core::geom::{angle_in_range, facing};
use stages::object_labels::rules::ClassNames;
use stages::object_labels::{ObjectLabelsParams, Unknown, label_scene};

/// NYU40 ids.
const WALL: i64 = 1;
const FLOOR: i64 = 2;
const CHAIR: i64 = 5;
const SOFA: i64 = 6;
const COUNTER: i64 = 12;
const DESK: i64 = 14;

/// A gently sloping floor (12 cm over 6 m, 0.15 m up at x = 0): labels must follow it.
fn floor_z(x: f64) -> f64 {
    0.15 + 0.02 * x
}

#[derive(Default)]
struct Room {
    pts: Vec<[f64; 3]>,
    class: Vec<i64>,
    inst: Vec<i64>,
}

impl Room {
    fn add(&mut self, p: [f64; 3], c: i64, i: i64) {
        self.pts.push(p);
        self.class.push(c);
        self.inst.push(i);
    }
    /// Points on a box in the frame of (centre, yaw): local x ∈ ±hx, y ∈ ±hy, heights above
    /// the floor h0..h1; its top and its four sides, 2 cm apart.
    #[allow(clippy::too_many_arguments)]
    fn cuboid(
        &mut self,
        c: [f64; 2],
        yaw: f64,
        lx: [f64; 2],
        ly: [f64; 2],
        h: [f64; 2],
        class: i64,
        inst: i64,
    ) {
        let (s, co) = yaw.sin_cos();
        let step = 0.02;
        let n = |a: f64, b: f64| ((b - a) / step).round().max(1.0) as usize;
        let put = |x: f64, y: f64, hh: f64, room: &mut Room| {
            let wx = c[0] + co * x - s * y;
            let wy = c[1] + s * x + co * y;
            room.add([wx, wy, floor_z(wx) + hh], class, inst);
        };
        for i in 0..=n(lx[0], lx[1]) {
            for j in 0..=n(ly[0], ly[1]) {
                let x = lx[0] + (lx[1] - lx[0]) * i as f64 / n(lx[0], lx[1]) as f64;
                let y = ly[0] + (ly[1] - ly[0]) * j as f64 / n(ly[0], ly[1]) as f64;
                put(x, y, h[1], self);
            }
        }
        for k in 0..=n(h[0], h[1]) {
            let hh = h[0] + (h[1] - h[0]) * k as f64 / n(h[0], h[1]) as f64;
            for i in 0..=n(lx[0], lx[1]) {
                let x = lx[0] + (lx[1] - lx[0]) * i as f64 / n(lx[0], lx[1]) as f64;
                put(x, ly[0], hh, self);
                put(x, ly[1], hh, self);
            }
            for j in 0..=n(ly[0], ly[1]) {
                let y = ly[0] + (ly[1] - ly[0]) * j as f64 / n(ly[0], ly[1]) as f64;
                put(lx[0], y, hh, self);
                put(lx[1], y, hh, self);
            }
        }
    }
    /// A sofa or armchair centred at `c`, its backrest on the local −y side.
    fn sofa(&mut self, c: [f64; 2], yaw: f64, w: f64, inst: i64) {
        self.cuboid(
            c,
            yaw,
            [-w / 2.0, w / 2.0],
            [-0.25, 0.45],
            [0.1, 0.43],
            SOFA,
            inst,
        );
        self.cuboid(
            c,
            yaw,
            [-w / 2.0, w / 2.0],
            [-0.45, -0.25],
            [0.1, 0.85],
            SOFA,
            inst,
        );
    }
    /// A chair with its seat centred at `c`, its back on the side `back` points to.
    fn chair(&mut self, c: [f64; 2], yaw: f64, inst: i64) {
        self.cuboid(
            c,
            yaw,
            [-0.22, 0.22],
            [-0.22, 0.22],
            [0.40, 0.47],
            CHAIR,
            inst,
        );
        self.cuboid(
            c,
            yaw,
            [-0.22, 0.22],
            [-0.26, -0.22],
            [0.47, 0.9],
            CHAIR,
            inst,
        );
        for (x, y) in [(-0.2, -0.2), (0.2, -0.2), (-0.2, 0.2), (0.2, 0.2)] {
            self.cuboid(
                [c[0] + x, c[1] + y],
                0.0,
                [-0.01, 0.01],
                [-0.01, 0.01],
                [0.0, 0.4],
                CHAIR,
                inst,
            );
        }
    }
    fn build() -> Self {
        let mut r = Room::default();
        // Floor 6 × 5 m, 4 cm apart.
        for i in 0..=150 {
            for j in 0..=125 {
                let (x, y) = (i as f64 * 0.04, j as f64 * 0.04);
                r.add([x, y, floor_z(x)], FLOOR, 0);
            }
        }
        // The wall along y = 5.
        for i in 0..=300 {
            for k in 0..=125 {
                let x = i as f64 * 0.02;
                r.add([x, 5.0, floor_z(x) + k as f64 * 0.02], WALL, 1);
            }
        }
        r.sofa([1.5, 1.0], 0.0, 1.8, 2);
        // A desk, and a chair at it facing it (+y); a chair alone.
        r.cuboid(
            [4.1, 4.25],
            0.0,
            [-0.6, 0.6],
            [-0.35, 0.35],
            [0.70, 0.74],
            DESK,
            3,
        );
        r.chair([4.1, 3.45], 0.0, 4);
        r.chair([5.4, 0.8], 0.0, 5);
        // A counter against the wall.
        r.cuboid(
            [1.5, 4.7],
            0.0,
            [-1.0, 1.0],
            [-0.3, 0.3],
            [0.0, 0.9],
            COUNTER,
            6,
        );
        // An armchair turned 30°.
        r.sofa([4.0, 1.6], 30f64.to_radians(), 0.9, 7);
        r
    }
    fn cloud(&self) -> SceneCloud {
        SceneCloud {
            x: self.pts.iter().map(|p| p[0]).collect(),
            y: self.pts.iter().map(|p| p[1]).collect(),
            z: self.pts.iter().map(|p| p[2]).collect(),
            frame: vec![0; self.pts.len()],
            extra: vec![
                Extra {
                    name: "class".into(),
                    values: Values::U8(self.class.iter().map(|&c| c as u8).collect()),
                },
                Extra {
                    name: "instance".into(),
                    values: Values::I32(self.inst.iter().map(|&c| c as i32).collect()),
                },
            ],
            ..SceneCloud::default()
        }
    }
}

fn of<'a>(rows: &'a [LabelRecord], source: &str) -> Vec<&'a LabelRecord> {
    rows.iter().filter(|r| r.source.ends_with(source)).collect()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn a_hand_made_room_gets_the_boxes_a_person_would_draw() {
    let room = Room::build();
    let p = ObjectLabelsParams::default();
    let classes = p.class_names.table().unwrap();
    let out = label_scene(&p, &classes, "room", &room.cloud()).unwrap();
    let rows = &out.rows;
    assert!(out.warnings.is_empty(), "{:?}", out.warnings);

    // The sofa: in front of its backrest (which ends at y = 0.75), over its 1.8 m seat less
    // 0.2 m at each end, facing +y (θ = 0), 0.22–0.40 m above its seat on the local floor.
    let sofa = of(rows, "sofa#2");
    assert_eq!(sofa.len(), 1, "{rows:#?}");
    let b = sofa[0].bounds;
    assert_eq!(sofa[0].affordance, "sitting_relaxing");
    assert!(close(b[0], 0.8, 0.05) && close(b[1], 2.2, 0.05), "x {b:?}");
    assert!(close(b[2], 0.9, 0.05) && close(b[3], 1.1, 0.05), "y {b:?}");
    let f = floor_z(1.5);
    assert!(
        close(b[4], f + 0.43 + 0.22, 0.02) && close(b[5], f + 0.43 + 0.40, 0.02),
        "z {b:?}"
    );
    assert!(
        angle_in_range(0.0, b[6], b[7], 0.0) && close(b[7] - b[6], 0.6, 1e-9),
        "θ {b:?}"
    );

    // The chair at the desk: over its seat, facing the desk (+y); the lone chair: nothing.
    let chair = of(rows, "chair#4");
    assert_eq!(chair.len(), 1);
    let b = chair[0].bounds;
    assert_eq!(chair[0].affordance, "sitting_working");
    assert!(
        close((b[0] + b[1]) / 2.0, 4.1, 0.03) && close((b[2] + b[3]) / 2.0, 3.48, 0.03),
        "{b:?}"
    );
    assert!(angle_in_range(0.0, b[6], b[7], 0.0));
    let f = floor_z(4.1);
    assert!(close(b[4], f + 0.47 + 0.25, 0.02), "z {b:?}");
    assert!(of(rows, "chair#5").is_empty());

    // The counter: standing in front of it (y 3.98–4.22), never behind the wall or at its
    // short ends, facing it (+y), torso 1.08–1.32 m above the floor.
    let counter = of(rows, "counter#6");
    assert_eq!(counter.len(), 1, "{:#?}", out.objects);
    let b = counter[0].bounds;
    assert_eq!(counter[0].affordance, "standing_working");
    assert!(
        close(b[0], 0.75, 0.05) && close(b[1], 2.25, 0.05),
        "x {b:?}"
    );
    assert!(
        close(b[2], 3.98, 0.05) && close(b[3], 4.22, 0.05),
        "y {b:?}"
    );
    assert!(angle_in_range(0.0, b[6], b[7], 0.0));

    // The armchair turned 30°: facing out of its back, turned with it, and every box inside
    // the region the rule defines (0.15–0.35 m in front of the back, ±0.25 m across).
    let arm = of(rows, "sofa#7");
    assert!(!arm.is_empty());
    let yaw = 30f64.to_radians();
    let (fx, fy) = facing((arm[0].bounds[6] + arm[0].bounds[7]) / 2.0);
    assert!(
        close(fx, -yaw.sin(), 0.05) && close(fy, yaw.cos(), 0.05),
        "facing ({fx}, {fy})"
    );
    for r in &arm {
        let b = r.bounds;
        for (x, y) in [(b[0], b[2]), (b[0], b[3]), (b[1], b[2]), (b[1], b[3])] {
            let (dx, dy) = (x - 4.0, y - 1.6);
            let (lx, ly) = (
                dx * yaw.cos() + dy * yaw.sin(),
                -dx * yaw.sin() + dy * yaw.cos(),
            );
            assert!(lx.abs() <= 0.25 + 0.04, "{r:?}: across {lx}");
            assert!(
                (-0.25 + 0.15 - 0.04..=-0.25 + 0.35 + 0.04).contains(&ly),
                "{r:?}: depth {ly}"
            );
        }
    }
    // objects.json says why the lone chair got nothing.
    let lone = out.objects.iter().find(|o| o["instance"] == 5).unwrap();
    assert!(
        lone["rules"][0]["why"]
            .as_str()
            .unwrap()
            .contains("within_m"),
        "{lone}"
    );
    let _ = PI;
}

#[test]
fn annotations_that_do_not_fit_get_clear_errors() {
    let room = Room::build();
    let p = ObjectLabelsParams::default();
    let classes = p.class_names.table().unwrap();
    let mut c = room.cloud();
    c.extra[1].name = "objectId".into();
    let e = label_scene(&p, &classes, "room", &c).unwrap_err();
    assert!(
        e.contains("no \"instance\" column") && e.contains("objectId"),
        "{e}"
    );
    // An id the table does not name.
    let own = ObjectLabelsParams {
        class_names: ClassNames::Table(BTreeMap::from([
            ("2".into(), "floor".into()),
            ("6".into(), "Sofa".into()),
        ])),
        ..ObjectLabelsParams::default()
    };
    let t = own.class_names.table().unwrap();
    let e = label_scene(&own, &t, "room", &room.cloud()).unwrap_err();
    assert!(
        e.contains("class ids the class table does not name: 1 (") && e.contains("unknown_classes"),
        "{e}"
    );
    let ignore = ObjectLabelsParams {
        unknown_classes: Unknown::Ignore,
        ..own
    };
    let out = label_scene(&ignore, &t, "room", &room.cloud()).unwrap();
    assert!(out.warnings[0].contains("left out as unannotated"));
    // Only the two sofas are named: only sitting_relaxing boxes.
    assert!(out.rows.iter().all(|r| r.affordance == "sitting_relaxing") && !out.rows.is_empty());
    assert!(ClassNames::Builtin("nyu41".into()).table().is_err());
}

/// The room as a binary PLY with `class` (uchar) and `instance` (int) vertex properties.
fn write_ply(room: &Room, path: &std::path::Path) {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty double x\n\
         property double y\nproperty double z\nproperty uchar class\nproperty int instance\n\
         end_header\n",
        room.pts.len()
    )
    .unwrap();
    for ((p, c), i) in room.pts.iter().zip(&room.class).zip(&room.inst) {
        for v in p {
            f.write_all(&v.to_le_bytes()).unwrap();
        }
        f.write_all(&[*c as u8]).unwrap();
        f.write_all(&(*i as i32).to_le_bytes()).unwrap();
    }
}

#[test]
fn a_ply_scan_with_objects_is_labelled_and_split_in_a_pipeline() {
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir(d.path().join("scans")).unwrap();
    let room = Room::build();
    for n in ["a", "b", "c", "d"] {
        write_ply(&room, &d.path().join(format!("scans/room_{n}.ply")));
    }
    std::fs::write(
        d.path().join("p.toml"),
        r#"version = 1
name = "objects"
[dataset.scenes.real]
glob = "scans/*.ply"
labels = { stage = "objects.labels" }
[stages.clouds]
kind = "ingest_scan"
inputs = { scan = "dataset.scenes" }
[stages.objects]
kind = "object_labels"
inputs = { cloud = "clouds.cloud" }
params = { source = "real" }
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
params = { k = 2 }
"#,
    )
    .unwrap();
    let out = affmap(d.path(), &["run", "p.toml", "--quiet", "--json"]);
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let slot = |stage: &str, name: &str| job_outputs(d.path(), &v, stage, name)[""].clone();
    let labels = slot("objects", "labels").join("labels.parquet");
    let rows = read_label_file(&labels).unwrap();
    assert_eq!(
        rows.iter().filter(|r| r.scene == "room_a").count() * 4,
        rows.len()
    );
    let by: BTreeMap<&str, usize> = rows.iter().fold(BTreeMap::new(), |mut m, r| {
        if r.scene == "room_a" {
            *m.entry(r.affordance.as_str()).or_default() += 1;
        }
        m
    });
    assert_eq!(by.get("sitting_working"), Some(&1), "{by:?}");
    assert_eq!(by.get("standing_working"), Some(&1), "{by:?}");
    assert!(
        by.get("sitting_relaxing").is_some_and(|n| *n >= 2),
        "{by:?}"
    );
    // The labels are the split's: the room's poses joined to them, positives of every
    // affordance found.
    let pos = slot("split", "split").join("positives.parquet");
    let n = parquet::file::reader::SerializedFileReader::new(std::fs::File::open(&pos).unwrap())
        .map(|r| {
            parquet::file::reader::FileReader::metadata(&r)
                .file_metadata()
                .num_rows()
        })
        .unwrap();
    assert!(n > 0, "no pose joined to the object labels");
    let json = slot("objects", "labels").join("objects.json");
    assert!(
        std::fs::read_to_string(json)
            .unwrap()
            .contains("\"counter\"")
    );
}

/// Whether two boxes of one scene and affordance share poses: their xy overlap is at least a
/// quarter of the smaller one (a pose grid step, 10 cm, of disagreement on a 20 cm seat), and
/// their z and heading ranges overlap.
fn same_place(a: &LabelRecord, b: &LabelRecord) -> bool {
    let (p, q) = (a.bounds, b.bounds);
    let ox = (p[1].min(q[1]) - p[0].max(q[0])).max(0.0);
    let oy = (p[3].min(q[3]) - p[2].max(q[2])).max(0.0);
    let area = |r: [f64; 8]| (r[1] - r[0]) * (r[3] - r[2]);
    let z = p[5].min(q[5]) > p[4].max(q[4]);
    let full = |r: [f64; 8]| r[7] - r[6] >= std::f64::consts::TAU - 1e-9;
    let mid = |r: [f64; 8]| (r[6] + r[7]) / 2.0;
    let half = |r: [f64; 8]| (r[7] - r[6]) / 2.0;
    let th =
        full(p) || full(q) || stages::core::geom::wrap(mid(p) - mid(q)).abs() < half(p) + half(q);
    a.scene == b.scene
        && a.affordance == b.affordance
        && ox * oy >= 0.25 * area(p).min(area(q))
        && z
        && th
}

/// Runs, in `dir`, generated rooms (`synth_scenes` with `synth_params`) scanned and ingested,
/// and `object_labels` (stage `objects`) annotated by the generator's objects; the synthetic
/// source is labelled by the `labels` stage's labels (`rooms` or `objects`).
fn run_rooms_and_rules(
    dir: &std::path::Path,
    synth_params: &str,
    labels: &str,
) -> serde_json::Value {
    std::fs::write(
        dir.join("p.toml"),
        format!(
            r#"version = 1
name = "synthetic-objects"
[dataset.scenes.synthetic]
stage = "rooms.scans"
labels = {{ stage = "{labels}.labels" }}
[stages.rooms]
kind = "synth_scenes"
params = {{ {synth_params} }}
[stages.clouds]
kind = "ingest_mcap"
inputs = {{ scan = "dataset.scenes" }}
[stages.objects]
kind = "object_labels"
inputs = {{ cloud = "clouds.cloud", objects = "rooms.objects" }}
params = {{ source = "synthetic" }}
"#
        ),
    )
    .unwrap();
    run_json(dir, "p.toml", ".affmap/store")
}

#[test]
fn on_generated_rooms_the_rules_give_the_generators_boxes() {
    let d = tempfile::tempdir().unwrap();
    let v = run_rooms_and_rules(
        d.path(),
        "rooms = 6, seed = 2024, room_size_m = [4.0, 7.0], camera = { downsample = 8 }",
        "rooms",
    );
    let labels =
        |stage: &str| job_outputs(d.path(), &v, stage, "labels")[""].join("labels.parquet");
    let truth = read_label_file(&labels("rooms")).unwrap();
    let ours = read_label_file(&labels("objects")).unwrap();
    let mut report = BTreeMap::new();
    for a in ["sitting_relaxing", "sitting_working", "standing_working"] {
        let t: Vec<_> = truth.iter().filter(|r| r.affordance == a).collect();
        let o: Vec<_> = ours.iter().filter(|r| r.affordance == a).collect();
        let found = t
            .iter()
            .filter(|g| o.iter().any(|x| same_place(g, x)))
            .count();
        // The generator labels one side of a work top, the rules every side with clear floor:
        // a rule box on another side of a top the generator labelled is not a wrong one.
        let matched: Vec<&str> = o
            .iter()
            .filter(|x| t.iter().any(|g| same_place(g, x)))
            .map(|x| x.source.as_str())
            .collect();
        let right = o
            .iter()
            .filter(|x| {
                t.iter().any(|g| same_place(g, x))
                    || (a == "standing_working" && matched.contains(&x.source.as_str()))
            })
            .count();
        report.insert(a, (t.len(), found, o.len(), right));
    }
    eprintln!(
        "affordance: (generator boxes, found by the rules, rule boxes, matching one) {report:?}"
    );
    for (a, (t, found, o, right)) in &report {
        assert!(*t > 0, "{a}: the generator made none");
        assert!(
            *found as f64 >= 0.8 * *t as f64,
            "{a}: the rules found {found} of the generator's {t} boxes"
        );
        assert!(
            *right as f64 >= 0.8 * *o as f64,
            "{a}: {right} of the rules' {o} boxes are the generator's"
        );
    }
}

/// Issue 48, items 1 and 2: rooms of the realistic preset — chairs where nobody works,
/// furniture turned off the lattice, clutter on work tops — are labelled by the rules from
/// their object annotations: a chair with no work top near gets no sitting-working box (and
/// `objects.json` says why), a turned sofa gets its sitting-relaxing boxes, a chair at a
/// cluttered top gets one facing it. The demo labels its generated rooms this way.
#[test]
fn realistic_rooms_are_labelled_by_the_rules_not_by_placement() {
    let d = tempfile::tempdir().unwrap();
    let v = run_rooms_and_rules(
        d.path(),
        "rooms = 8, seed = 2024, room_size_m = [4.0, 7.0], camera = { downsample = 8 }, \
         realism = { preset = \"realistic\" }",
        "objects",
    );
    let rooms = stages::core::formats::rooms::read_rooms(
        &job_outputs(d.path(), &v, "rooms", "rooms")[""].join("rooms.json"),
    )
    .unwrap();
    let out = &job_outputs(d.path(), &v, "objects", "labels")[""];
    let labels = read_label_file(&out.join("labels.parquet")).unwrap();
    let notes: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("objects.json")).unwrap()).unwrap();
    // The rules' boxes for object k (1-based, the annotation's order) of a scene.
    let boxes_of = |scene: &str, aff: &str, k: usize| -> Vec<&LabelRecord> {
        let tag = format!("object_labels:{aff}:");
        labels
            .iter()
            .filter(|r| {
                r.scene == scene
                    && r.affordance == aff
                    && r.source.starts_with(&tag)
                    && r.source.ends_with(&format!("#{k}"))
            })
            .collect()
    };
    let note_of = |scene: &str, k: usize| -> Option<&serde_json::Value> {
        notes[scene]
            .as_array()?
            .iter()
            .find(|o| o["instance"].as_u64() == Some(k as u64))
    };
    let (mut lone, mut turned, mut cluttered) = (0, 0, 0);
    for r in &rooms {
        let tops: Vec<(usize, &stages::core::formats::rooms::Object)> = r
            .objects
            .iter()
            .enumerate()
            .filter(|(_, o)| ["desk", "dining_table"].contains(&o.class.as_str()))
            .map(|(i, o)| (i + 1, o))
            .collect();
        for (i, o) in r.objects.iter().enumerate() {
            let k = i + 1;
            let Some(note) = note_of(&r.id, k) else {
                continue; // not seen by the scan
            };
            if note.get("left_out").is_some() {
                continue;
            }
            let off = {
                let q = o.yaw / (PI / 2.0);
                (q - q.round()).abs() * PI / 2.0
            };
            match o.class.as_str() {
                "chair" => {
                    let near = tops.iter().any(|(_, t)| {
                        (t.center[0] - o.center[0]).hypot(t.center[1] - o.center[1])
                            < 1.5 + t.size[0].max(t.size[1]) / 2.0
                    });
                    let mine = boxes_of(&r.id, "sitting_working", k);
                    if !near {
                        assert!(
                            mine.is_empty(),
                            "{} {}: a lone chair got {mine:?}",
                            r.id,
                            o.id
                        );
                        // Why: no top within reach (or its seat was not seen well enough).
                        let why = note["rules"][0]["why"].as_str().unwrap_or_default();
                        assert!(
                            why.contains("work surface") || why.contains("no seat surface"),
                            "{} {}: {why}",
                            r.id,
                            o.id
                        );
                        lone += usize::from(why.contains("work surface"));
                    } else if !mine.is_empty() {
                        // At a top with clutter on it: the box faces that top.
                        let why = note["rules"][0]["why"].as_str().unwrap_or_default();
                        let top = tops.iter().find(|(tk, t)| {
                            why.contains(&format!("{}#{tk} ", t.class))
                                && r.objects.iter().any(|c| {
                                    c.on == t.id
                                        && ["books", "cup", "lamp", "plant"]
                                            .contains(&c.class.as_str())
                                })
                        });
                        if let Some((_, t)) = top {
                            let b = mine[0].bounds;
                            let c = [(b[0] + b[1]) / 2.0, (b[2] + b[3]) / 2.0];
                            let th = (b[6] + b[7]) / 2.0;
                            let (fx, fy) = facing(th);
                            let (dx, dy) = (t.center[0] - c[0], t.center[1] - c[1]);
                            assert!(
                                fx * dx + fy * dy > 0.0,
                                "{} {}: the box faces away from {}",
                                r.id,
                                o.id,
                                t.id
                            );
                            cluttered += 1;
                        }
                    }
                }
                "sofa" | "armchair" if off > 10f64.to_radians() => {
                    turned += usize::from(!boxes_of(&r.id, "sitting_relaxing", k).is_empty());
                }
                _ => {}
            }
        }
    }
    eprintln!(
        "lone chairs {lone}, turned seats labelled {turned}, chairs at cluttered tops {cluttered}"
    );
    assert!(lone >= 2, "{lone} lone chairs seen");
    assert!(turned >= 1, "{turned} turned sofas labelled");
    assert!(
        cluttered >= 1,
        "{cluttered} chairs at cluttered tops labelled"
    );

    // The demo's generated rooms are labelled so: their source's labels are an object_labels
    // stage annotated by the generator's objects.
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let demo: toml::Value =
        toml::from_str(&std::fs::read_to_string(repo.join("configs/demo.toml")).unwrap()).unwrap();
    let synth = &demo["dataset"]["scenes"]["synthetic"];
    let label_stage = synth["labels"]["stage"].as_str().unwrap();
    let (stage, slot) = label_stage.split_once('.').unwrap();
    let st = &demo["stages"][stage];
    assert_eq!(slot, "labels");
    assert_eq!(st["kind"].as_str(), Some("object_labels"));
    let scans = synth["stage"].as_str().unwrap().split('.').next().unwrap();
    assert_eq!(
        st["inputs"]["objects"].as_str(),
        Some(format!("{scans}.objects").as_str())
    );
    assert_eq!(demo["stages"][scans]["kind"].as_str(), Some("synth_scenes"));
}
