//! `affmap label PIPELINE [--scene S]`: a label editor in the browser. It serves a page on
//! 127.0.0.1 (the port it prints; `--port`) from the binary — plain HTML, CSS and JavaScript,
//! nothing from the network — for the pipeline's labelled scenes:
//!
//! - **the room**: the top-down plan of the scene's voxel grid (occupied cells, horizontal
//!   surfaces by height), switchable height slices, the cloud's points as a faint background,
//!   the label boxes of the chosen affordance (listed by name: their `source` and file row),
//!   the other affordances' boxes dashed in their own colours (a legend names them; hidden with
//!   a checkbox) and, when an `affordance_map` stage has mapped the room, its detections as
//!   suggestions (the skeleton's footprint, its facing, the score on hover); zoom about the
//!   pointer (the wheel, `+`/`-`, buttons), pan (Shift-drag, or the middle or right button),
//!   `Fit` (`0`) for the whole room;
//! - **edits**: draw a box (drag), set its z range and facing range (a dial with two handles,
//!   or typed: either end, in either order, moves only that end of the arc from θ min
//!   counter-clockwise to θ max; the defaults come from the affordance's skeleton: its torso
//!   height ± one voxel, facing ± 0.3 rad), move, resize, delete, accept or reject a suggestion
//!   (an accepted one becomes a box around the model's pose, ± one voxel and ± 0.3 rad), undo
//!   and redo (Ctrl+Z, Ctrl+Shift+Z / Ctrl+Y). A box stays within the room: drawn, moved or
//!   resized past a wall it is clipped to the room (and the message says so); a typed bound
//!   more than 0.1 m past a wall is refused, naming the wall. An edit the split stage would
//!   refuse (an inverted range, an unknown affordance) is refused in the page with the split's
//!   own message ([`crate::split::check_label_row`], [`crate::split::check_box_in_room`]); a
//!   refused value does not stay in its field;
//! - **saving**: the label files of the pipeline (`[dataset] labels = { files = … }` or a
//!   glob; a source whose labels a stage writes cannot be edited, and the error says how to
//!   label by file) are rewritten atomically — a temporary file beside it, synced, renamed over
//!   it — with the previous version kept as `<file>.bak`, after every row passes the split's
//!   checks, and only when the file on disk is still the one the page loaded (its BLAKE3):
//!   a file changed on disk since is refused with a message, and nothing is written. Files the
//!   edits left as they were are not rewritten, so the next `affmap run` reruns exactly the
//!   stages that read the edited files (split and what follows).
//!
//! The grids (and clouds and maps, when built) are the artefacts of the pipeline as it is now:
//! a grid that is not built is an error that says to run the pipeline first.

mod server;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::core::affordance::Affordance;
use crate::core::formats::grid::{Grid, grid_file};
use crate::core::formats::labels::{LabelRecord, read_label_file, write_label_file};
use crate::core::skeleton::{Skeleton, place};
use crate::split::{
    RawLabel, check_box_in_room, check_label_row, room_bounds, unknown_scene_message,
};

pub use server::serve;

/// The `label` subcommand.
pub fn extension() -> pipeline::cli::Extension {
    use clap::{Arg, value_parser};
    let command = clap::Command::new("label")
        .about("Edit a pipeline's label boxes in the browser: serves a page on 127.0.0.1 showing each labelled room's plan, its labels and a map's detections as suggestions; saves the label files atomically after the split stage's checks")
        .arg(Arg::new("pipeline").required(true).value_parser(value_parser!(PathBuf)).help("the pipeline file"))
        .arg(Arg::new("scene").long("scene").help("the scene to open first (an id, e.g. room_003)"))
        .arg(Arg::new("port").long("port").value_parser(value_parser!(u16)).default_value("0").help("the port on 127.0.0.1 (0: a free one, printed)"))
        .arg(Arg::new("map").long("map").value_name("STAGE").help("the affordance_map stage whose detections are the suggestions (default: the first one built)"))
        .arg(Arg::new("set").short('P').value_name("PATH=VALUE").action(clap::ArgAction::Append).help("override a value of the pipeline file, as for `affmap run`"))
        .arg(Arg::new("store").long("store").value_name("DIR|URL").help("the artefact store instead of the file's [store]"));
    pipeline::cli::Extension {
        command,
        handler: run,
    }
}

fn run(m: &clap::ArgMatches) -> std::process::ExitCode {
    let result = (|| -> Result<(), String> {
        let file = m
            .get_one::<PathBuf>("pipeline")
            .ok_or("a pipeline file is required")?;
        let overrides = crate::show::overrides(m)?;
        let opts = Options {
            overrides,
            store: m.get_one::<String>("store").cloned(),
            scene: m.get_one::<String>("scene").cloned(),
            map: m.get_one::<String>("map").cloned(),
        };
        let session = Session::open(file, &opts)?;
        serve(session, m.get_one::<u16>("port").copied().unwrap_or(0))
    })();
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: affmap label: {e}");
            std::process::ExitCode::from(pipeline::cli::EXIT_USAGE)
        }
    }
}

/// How to open a session.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// `-P` overrides of the pipeline file.
    pub overrides: Vec<pipeline::config::Override>,
    /// The store instead of the file's.
    pub store: Option<String>,
    /// The scene to open first.
    pub scene: Option<String>,
    /// The `affordance_map` stage for suggestions.
    pub map: Option<String>,
}

/// One label file of the session.
#[derive(Debug, Clone)]
struct LabelFile {
    /// Its path.
    path: PathBuf,
    /// The prefix its source puts before scene names (`""` or `<source>.`).
    prefix: String,
}

/// One labelled scene.
#[derive(Debug, Clone)]
struct SceneRef {
    /// Its id in the pipeline.
    id: String,
    /// Its name in its source's label files.
    name: String,
    /// Its grid artefact.
    grid: PathBuf,
    /// Its cloud artefact, when built.
    cloud: Option<PathBuf>,
    /// Its map artefact, when built.
    map: Option<PathBuf>,
}

/// An editing session: what the page shows and the files it saves.
pub struct Session {
    /// The pipeline file.
    file: PathBuf,
    /// The split stage's affordances.
    affordances: Vec<Affordance>,
    /// The skeleton of each affordance.
    skeletons: BTreeMap<Affordance, Skeleton>,
    /// The label files.
    files: Vec<LabelFile>,
    /// The labelled scenes, by id.
    scenes: Vec<SceneRef>,
    /// The scene to open first.
    first: Option<String>,
    /// The map stage giving suggestions, or why there are none.
    map: Result<String, String>,
    /// Each scene's room bounds (map frame), read when first needed.
    rooms: BTreeMap<String, ([f64; 3], [f64; 3])>,
}

/// The BLAKE3 of a file's bytes, or `"absent"`: the version the page loaded.
fn version_of(path: &Path) -> Result<String, String> {
    match std::fs::read(path) {
        Ok(b) => Ok(blake3::hash(&b).to_hex().to_string()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok("absent".to_owned()),
        Err(e) => Err(format!("cannot read {}: {e}", path.display())),
    }
}

/// The stage output an input slot of `st` is wired to.
fn wired(st: &pipeline::config::StageSpec, slot: &str) -> Option<(String, String)> {
    match st.inputs.get(slot)? {
        pipeline::config::InputRef::Stage { stage, slot } => Some((stage.clone(), slot.clone())),
        _ => None,
    }
}

impl Session {
    /// Resolve the pipeline's label files, labelled scenes and their artefacts.
    ///
    /// # Errors
    /// A config error, labels a stage writes, no split stage, an unbuilt grid, an unknown
    /// `--scene` or `--map`, or an unreadable label file — each saying what to do.
    pub fn open(file: &Path, opts: &Options) -> Result<Self, String> {
        let registry = crate::registry();
        let store = opts.store.as_deref();
        let spec = pipeline::cli::load_spec(&registry, file, &opts.overrides, store)?;
        let sources = pipeline::cli::label_files(&spec)?;
        let split = spec
            .stages
            .iter()
            .find(|s| s.kind == "split")
            .ok_or_else(|| {
                format!(
                    "{}: no split stage: the editor checks labels with the split's rules, so the \
                 pipeline needs one (kind = \"split\")",
                    file.display()
                )
            })?;
        let params: crate::core::formats::split::SplitParams =
            serde_json::from_value(split.params.clone())
                .map_err(|e| format!("stage {}: params: {e}", split.name))?;
        let (grid_stage, grid_slot) = wired(split, "grid").ok_or_else(|| {
            format!(
                "stage {}: its grid input is not a stage's output",
                split.name
            )
        })?;
        let dirs = |stage: &str, slot: Option<&str>| {
            pipeline::cli::artefact_dirs(&registry, file, &opts.overrides, store, stage, slot, None)
                .map(|v| {
                    v.into_iter()
                        .filter_map(|d| Some((d.scene?, d.dir)))
                        .collect::<BTreeMap<_, _>>()
                })
        };
        let grids = dirs(&grid_stage, Some(&grid_slot))?;
        let clouds = spec
            .stage(&grid_stage)
            .and_then(|g| wired(g, "cloud"))
            .and_then(|(s, o)| dirs(&s, Some(&o)).ok())
            .unwrap_or_default();
        let map_stages: Vec<&str> = spec
            .stages
            .iter()
            .filter(|s| s.kind == "affordance_map")
            .map(|s| s.name.as_str())
            .collect();
        let (map, maps) = match &opts.map {
            Some(m) if !map_stages.contains(&m.as_str()) => {
                return Err(format!(
                    "--map {m:?}: no affordance_map stage of that name (affordance_map stages: {})",
                    if map_stages.is_empty() {
                        "none".to_owned()
                    } else {
                        map_stages.join(", ")
                    }
                ));
            }
            Some(m) => (Ok(m.clone()), dirs(m, None)?),
            None => {
                let mut why = "the pipeline has no affordance_map stage".to_owned();
                let mut found = None;
                for m in &map_stages {
                    match dirs(m, None) {
                        Ok(d) => {
                            found = Some(((*m).to_owned(), d));
                            break;
                        }
                        Err(e) => why = e,
                    }
                }
                match found {
                    Some((m, d)) => (Ok(m), d),
                    None => (Err(why), BTreeMap::new()),
                }
            }
        };
        let mut files = Vec::new();
        let mut scenes = Vec::new();
        for src in &sources {
            for f in &src.files {
                if f.exists() {
                    read_label_file(f).map_err(|e| e.to_string())?;
                }
                files.push(LabelFile {
                    path: f.clone(),
                    prefix: src.prefix.clone(),
                });
            }
            for (id, g) in &grids {
                let Some(name) = id.strip_prefix(&src.prefix) else {
                    continue;
                };
                scenes.push(SceneRef {
                    id: id.clone(),
                    name: name.to_owned(),
                    grid: g.clone(),
                    cloud: clouds.get(id).cloned(),
                    map: maps.get(id).cloned(),
                });
            }
        }
        if let Some(s) = &opts.scene
            && !scenes.iter().any(|x| &x.id == s || &x.name == s)
        {
            let ids: Vec<&str> = scenes.iter().map(|x| x.id.as_str()).collect();
            let hint = pipeline::hint::DidYouMean::new(s, ids.iter().copied());
            return Err(format!(
                "--scene {s:?}: no labelled scene of that name{hint} (scenes: {})",
                ids.join(", ")
            ));
        }
        let features = wired(split, "features").and_then(|(s, o)| dirs(&s, Some(&o)).ok());
        let skeletons = skeletons_of(&params.affordances, features.as_ref())?;
        Ok(Self {
            file: file.to_path_buf(),
            affordances: params.affordances,
            skeletons,
            files,
            scenes,
            first: opts.scene.clone(),
            map,
            rooms: BTreeMap::new(),
        })
    }

    /// What the page loads first: affordances, scenes, label files with their rows and
    /// versions, the suggestions' source.
    ///
    /// # Errors
    /// An unreadable label file.
    pub fn overview(&self) -> Result<serde_json::Value, String> {
        let mut files = Vec::new();
        for (key, f) in self.files.iter().enumerate() {
            let rows = if f.path.exists() {
                read_label_file(&f.path).map_err(|e| e.to_string())?
            } else {
                Vec::new()
            };
            files.push(serde_json::json!({
                "key": key,
                "path": self.shown(&f.path),
                "prefix": f.prefix,
                "exists": f.path.exists(),
                "version": version_of(&f.path)?,
                "rows": rows,
            }));
        }
        let first = self
            .first
            .as_ref()
            .and_then(|s| self.scenes.iter().position(|x| &x.id == s || &x.name == s))
            .unwrap_or(0);
        Ok(serde_json::json!({
            "pipeline": self.file.display().to_string(),
            "affordances": self.affordances.iter().map(|a| a.name()).collect::<Vec<_>>(),
            "scenes": self.scenes.iter().map(|s| serde_json::json!({
                "id": s.id, "name": s.name, "has_map": s.map.is_some(),
            })).collect::<Vec<_>>(),
            "first": first,
            "files": files,
            "map": match &self.map {
                Ok(m) => serde_json::json!({ "stage": m }),
                Err(e) => serde_json::json!({ "none": e }),
            },
        }))
    }

    /// A path as the page shows it: relative to the pipeline file's folder when inside it.
    fn shown(&self, p: &Path) -> String {
        let base = self.file.parent().unwrap_or(Path::new(""));
        p.strip_prefix(base).unwrap_or(p).display().to_string()
    }

    /// The room bounds of scene `id` (map frame).
    fn room(&mut self, id: &str) -> Result<([f64; 3], [f64; 3]), String> {
        if let Some(r) = self.rooms.get(id) {
            return Ok(*r);
        }
        let s = self
            .scenes
            .iter()
            .find(|s| s.id == id)
            .ok_or_else(|| format!("no labelled scene {id:?}"))?;
        let g = Grid::read(&grid_file(&s.grid)).map_err(|e| e.to_string())?;
        let r = room_bounds(&g.meta);
        self.rooms.insert(id.to_owned(), r);
        Ok(r)
    }

    /// Everything the page draws of scene number `index`.
    ///
    /// # Errors
    /// An unknown scene or an unreadable artefact.
    pub fn scene(&mut self, index: usize) -> Result<serde_json::Value, String> {
        let s = self
            .scenes
            .get(index)
            .cloned()
            .ok_or_else(|| format!("no scene number {index}"))?;
        let view = scene_view(&s, &self.affordances, &self.skeletons)?;
        self.rooms.insert(s.id.clone(), view.room);
        serde_json::to_value(view).map_err(|e| e.to_string())
    }

    /// The split's checks of one row (`row`: its 1-based place in file `key`).
    ///
    /// # Errors
    /// The check's message.
    pub fn check(&mut self, key: usize, row: usize, rec: &EditedRow) -> Result<(), String> {
        let f = self
            .files
            .get(key)
            .cloned()
            .ok_or_else(|| format!("no label file number {key}"))?;
        let shown = self.shown(&f.path);
        let raw = RawLabel {
            scene: Some(&rec.scene),
            affordance: Some(&rec.affordance),
            bounds: rec.bounds,
        };
        let fail = |m: String| format!("{shown}: {m}");
        let (_, b) = check_label_row(row, &raw, &self.affordances).map_err(fail)?;
        let id = format!("{}{}", f.prefix, rec.scene);
        let ids: Vec<String> = self.scenes.iter().map(|s| s.id.clone()).collect();
        if !ids.contains(&id) {
            return Err(fail(unknown_scene_message(&id, row, &ids)));
        }
        let room = self.room(&id)?;
        check_box_in_room(row, &id, [b[0], b[2], b[4]], [b[1], b[3], b[5]], &room).map_err(fail)
    }

    /// Save `edits`: every row checked, every file still as loaded, then each written
    /// atomically with its previous version as `<file>.bak`.
    ///
    /// # Errors
    /// A refused save: what and where (`Refusal`); nothing is written then.
    pub fn save(&mut self, edits: &[FileEdit]) -> Result<Vec<Saved>, Refusal> {
        for e in edits {
            let f = self.files.get(e.key).ok_or_else(|| Refusal {
                conflict: false,
                key: e.key,
                row: None,
                message: format!("no label file number {}", e.key),
            })?;
            let now = version_of(&f.path).map_err(|m| Refusal::of(e.key, None, m))?;
            if now != e.version {
                return Err(Refusal {
                    conflict: true,
                    key: e.key,
                    row: None,
                    message: format!(
                        "{} changed on disk since the page loaded it (another editor or a \
                         script wrote it): nothing was saved; reload the page to see the file \
                         as it is now, then make your edits again",
                        self.shown(&f.path)
                    ),
                });
            }
            for (i, r) in e.rows.iter().enumerate() {
                self.check(e.key, i + 1, &EditedRow::of(r))
                    .map_err(|m| Refusal::of(e.key, Some(i + 1), m))?;
            }
        }
        let mut out = Vec::new();
        for e in edits {
            let f = &self.files[e.key];
            let same = f.path.exists() && read_label_file(&f.path).is_ok_and(|rows| rows == e.rows);
            if same {
                out.push(Saved {
                    key: e.key,
                    version: e.version.clone(),
                    backup: None,
                    written: false,
                });
                continue;
            }
            let backup =
                write_atomically(&f.path, &e.rows).map_err(|m| Refusal::of(e.key, None, m))?;
            out.push(Saved {
                key: e.key,
                version: version_of(&f.path).map_err(|m| Refusal::of(e.key, None, m))?,
                backup: backup.map(|b| self.shown(&b)),
                written: true,
            });
        }
        Ok(out)
    }
}

/// A row as the page checks it: a bound the person cleared is `None` (the split's "holds a
/// null value").
#[derive(Debug, Clone, Deserialize)]
pub struct EditedRow {
    /// `scene`, as the file names it.
    pub scene: String,
    /// `affordance`.
    pub affordance: String,
    /// The eight bounds.
    pub bounds: [Option<f64>; 8],
}

impl EditedRow {
    /// A record's row.
    pub fn of(r: &LabelRecord) -> Self {
        Self {
            scene: r.scene.clone(),
            affordance: r.affordance.clone(),
            bounds: r.bounds.map(Some),
        }
    }
}

/// One file's rows as the page saves them.
#[derive(Debug, Clone, Deserialize)]
pub struct FileEdit {
    /// The file's number in the overview.
    pub key: usize,
    /// The version the page loaded.
    pub version: String,
    /// Every row of the file, in order.
    pub rows: Vec<LabelRecord>,
}

/// A saved file.
#[derive(Debug, Clone, Serialize)]
pub struct Saved {
    /// The file's number.
    pub key: usize,
    /// Its version now.
    pub version: String,
    /// Where its previous version is kept.
    pub backup: Option<String>,
    /// Whether it was written (a file whose rows did not change is left as it is).
    pub written: bool,
}

/// Why a save was refused.
#[derive(Debug, Clone, Serialize)]
pub struct Refusal {
    /// The file changed on disk since it was loaded.
    pub conflict: bool,
    /// The file's number.
    pub key: usize,
    /// The refused row (1-based), if one.
    pub row: Option<usize>,
    /// The message.
    pub message: String,
}

impl Refusal {
    fn of(key: usize, row: Option<usize>, message: String) -> Self {
        Self {
            conflict: false,
            key,
            row,
            message,
        }
    }
}

/// Write `rows` to `path` through a temporary file in its folder (synced, then renamed over
/// it), the previous file first copied to `<file>.bak` (through a temporary file too), so
/// `path` and the backup always name whole files. Returns the backup's path when there was a
/// previous file.
///
/// # Errors
/// On I/O failure (the temporary file is removed; `path` is untouched).
pub fn write_atomically(path: &Path, rows: &[LabelRecord]) -> Result<Option<PathBuf>, String> {
    // A label file that is a symbolic link (one shared file, linked into several projects) is
    // written through: its target is replaced, the link stays a link.
    let resolved;
    let path = if std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) {
        resolved = std::fs::canonicalize(path).map_err(|e| {
            format!(
                "{} is a symbolic link whose target cannot be resolved ({e}); fix the link or \
                 save to the file itself",
                path.display()
            )
        })?;
        resolved.as_path()
    } else {
        path
    };
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| format!("{} is not a file path", path.display()))?
        .to_string_lossy()
        .into_owned();
    let tmp = path.with_file_name(format!(".{name}.affmap-label-{}.tmp", std::process::id()));
    let cleanup = |e: String| {
        let _ = std::fs::remove_file(&tmp);
        e
    };
    write_label_file(&tmp, rows).map_err(|e| cleanup(e.to_string()))?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(|e| cleanup(format!("cannot sync {}: {e}", tmp.display())))?;
    let backup = if path.exists() {
        let bak = path.with_file_name(format!("{name}.bak"));
        let btmp = path.with_file_name(format!(
            ".{name}.bak.affmap-label-{}.tmp",
            std::process::id()
        ));
        std::fs::copy(path, &btmp)
            .and_then(|_| std::fs::File::open(&btmp)?.sync_all())
            .and_then(|()| std::fs::rename(&btmp, &bak))
            .map_err(|e| {
                let _ = std::fs::remove_file(&btmp);
                cleanup(format!(
                    "cannot keep the previous version as {}: {e}",
                    bak.display()
                ))
            })?;
        Some(bak)
    } else {
        None
    };
    std::fs::rename(&tmp, path)
        .map_err(|e| cleanup(format!("cannot replace {}: {e}", path.display())))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(backup)
}

/// The skeleton of each affordance: the one the feature shards record, else the built-in one.
fn skeletons_of(
    affordances: &[Affordance],
    features: Option<&BTreeMap<String, PathBuf>>,
) -> Result<BTreeMap<Affordance, Skeleton>, String> {
    let mut out = BTreeMap::new();
    for a in affordances {
        let recorded = features.and_then(|f| {
            f.values().find_map(|d| {
                let shard = crate::core::formats::features::shard_files(d, a.name())
                    .ok()?
                    .into_iter()
                    .next()?;
                let (_, _, file) = crate::core::formats::features::split_spec(&shard).ok()?;
                crate::core::skeleton::parse(&serde_json::to_string(&file).ok()?).ok()
            })
        });
        match recorded.or_else(|| crate::core::skeleton::builtin(*a)) {
            Some(s) => {
                out.insert(*a, s);
            }
            None => {
                return Err(format!(
                    "affordance {:?} has no built-in skeleton and no feature shards record one: \
                     run the pipeline's featurise stage first",
                    a.name()
                ));
            }
        }
    }
    Ok(out)
}

/// What the page draws of one scene. Map frame throughout, bar the grid's cells, which are in
/// its aligned frame with `map_from_grid` taking a cell's (x, y) there to the map frame.
#[derive(Debug, Serialize)]
struct SceneView {
    id: String,
    name: String,
    /// Voxel size, metres.
    voxel: f64,
    /// Grid dims (x, y, z).
    dims: [usize; 3],
    /// Grid origin (aligned frame).
    origin: [f64; 3],
    /// Map xy of aligned (x, y) at the grid's mid height: [a, b, c, d, e, f] with
    /// map x = a·x + b·y + c, map y = d·x + e·y + f.
    map_from_grid: [f64; 6],
    /// Map-frame height of each z level's centre (at the grid's centre).
    level_z: Vec<f64>,
    /// Per z level, `nx·ny` characters, index `iy·nx + ix`: '0' free, '1' occupied,
    /// '2' occupied with a horizontal surface.
    levels: Vec<String>,
    /// Up to 20 000 of the cloud's points (map frame), evenly taken.
    points: Vec<[f32; 3]>,
    /// The room's bounds (map frame).
    room: ([f64; 3], [f64; 3]),
    /// Per affordance: the default z range of a new box and its facing half-width.
    defaults: BTreeMap<String, Defaults>,
    /// Per affordance: the map's detections.
    suggestions: BTreeMap<String, Suggestions>,
    /// The skeleton's bones (pairs of joint indices), to draw a detection's joints as a figure.
    bones: Vec<(usize, usize)>,
}

#[derive(Debug, Serialize)]
struct Defaults {
    z: [f64; 2],
    theta_half: f64,
    position_half: f64,
}

#[derive(Debug, Serialize)]
struct Suggestions {
    method: String,
    model: String,
    threshold: f64,
    detections: Vec<Detection>,
}

#[derive(Debug, Serialize)]
struct Detection {
    x: f64,
    y: f64,
    z: f64,
    theta: f64,
    score: f64,
    /// The skeleton's joints, map-frame (x, y).
    joints: Vec<[f64; 2]>,
}

/// The facing half-width of a new or accepted box (the synthetic labels' ± 0.3 rad).
const THETA_HALF: f64 = 0.3;

fn scene_view(
    s: &SceneRef,
    affordances: &[Affordance],
    skeletons: &BTreeMap<Affordance, Skeleton>,
) -> Result<SceneView, String> {
    use nalgebra::Vector4;
    let g = Grid::read(&grid_file(&s.grid)).map_err(|e| e.to_string())?;
    let meta = &g.meta;
    let m = g.aligned_from_map().try_inverse().ok_or_else(|| {
        format!(
            "{}: the grid's aligned_from_map is singular",
            s.grid.display()
        )
    })?;
    let [nx, ny, nz] = meta.dims;
    let v = meta.voxel_size_m;
    let mid_z = meta.origin_m[2] + nz as f64 * v / 2.0;
    let map_from_grid = [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)] * mid_z + m[(0, 3)],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)] * mid_z + m[(1, 3)],
    ];
    let cx = meta.origin_m[0] + nx as f64 * v / 2.0;
    let cy = meta.origin_m[1] + ny as f64 * v / 2.0;
    let to_map = |p: [f64; 3]| {
        let q = m * Vector4::new(p[0], p[1], p[2], 1.0);
        [q[0], q[1], q[2]]
    };
    let level_z: Vec<f64> = (0..nz)
        .map(|iz| to_map([cx, cy, meta.origin_m[2] + (iz as f64 + 0.5) * v])[2])
        .collect();
    let levels: Vec<String> = (0..nz)
        .map(|iz| {
            let mut t = String::with_capacity(nx * ny);
            for iy in 0..ny {
                for ix in 0..nx {
                    let i = g.index(ix, iy, iz);
                    t.push(match (g.occupied[i], g.horizontal[i]) {
                        (false, _) => '0',
                        (true, false) => '1',
                        (true, true) => '2',
                    });
                }
            }
            t
        })
        .collect();
    let points = match &s.cloud {
        Some(c) => {
            let cloud = crate::core::formats::cloud::read_parquet(
                &crate::core::formats::cloud::cloud_file(c),
            )
            .map_err(|e| e.to_string())?;
            let step = cloud.len().div_ceil(20_000).max(1);
            (0..cloud.len())
                .step_by(step)
                .map(|i| [cloud.x[i] as f32, cloud.y[i] as f32, cloud.z[i] as f32])
                .collect()
        }
        None => Vec::new(),
    };
    let mut defaults = BTreeMap::new();
    let mut suggestions = BTreeMap::new();
    for a in affordances {
        let sk = skeletons.get(a);
        let torso = sk.map_or(1.0, |k| k.torso_height_m);
        let lo = to_map([cx, cy, torso - v])[2];
        let hi = to_map([cx, cy, torso + v])[2];
        defaults.insert(
            a.name().to_owned(),
            Defaults {
                z: [lo.min(hi), lo.max(hi)],
                theta_half: THETA_HALF,
                position_half: v,
            },
        );
        let Some(dir) = &s.map else { continue };
        let adir = dir.join(a.name());
        let det = adir.join("detections.parquet");
        if !det.exists() {
            continue;
        }
        let model = crate::core::formats::map::MapModel::read(&adir).map_err(|e| e.to_string())?;
        let poses = crate::core::formats::map::read_map_poses(&det).map_err(|e| e.to_string())?;
        let detections = poses
            .iter()
            .map(|(p, score)| {
                let q = to_map([p[0], p[1], p[2]]);
                let h = m * Vector4::new(-p[3].sin(), p[3].cos(), 0.0, 0.0);
                let joints = sk.map_or_else(Vec::new, |k| {
                    place(k, *p)
                        .iter()
                        .map(|j| {
                            let w = to_map(*j);
                            [w[0], w[1]]
                        })
                        .collect()
                });
                Detection {
                    x: q[0],
                    y: q[1],
                    z: q[2],
                    theta: crate::core::geom::theta_facing(h[0], h[1]),
                    score: *score,
                    joints,
                }
            })
            .collect();
        suggestions.insert(
            a.name().to_owned(),
            Suggestions {
                method: model.method,
                model: model.model,
                threshold: model.threshold,
                detections,
            },
        );
    }
    Ok(SceneView {
        id: s.id.clone(),
        name: s.name.clone(),
        voxel: v,
        dims: meta.dims,
        origin: meta.origin_m,
        map_from_grid,
        level_z,
        levels,
        points,
        room: room_bounds(meta),
        defaults,
        suggestions,
        bones: crate::core::skeleton::BONES.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(scene: &str, x: [f64; 2], theta: [f64; 2]) -> LabelRecord {
        LabelRecord {
            scene: scene.into(),
            affordance: "sitting_working".into(),
            bounds: [x[0], x[1], 1.0, 1.2, 0.7, 0.9, theta[0], theta[1]],
            source: "test".into(),
        }
    }

    /// A session over `files` with one scene, `room_a`, whose room spans 0–4 m.
    fn session(dir: &Path, files: &[&str]) -> Session {
        Session {
            file: dir.join("p.toml"),
            affordances: Affordance::BUILTIN.to_vec(),
            skeletons: BTreeMap::new(),
            files: files
                .iter()
                .map(|f| LabelFile {
                    path: dir.join(f),
                    prefix: String::new(),
                })
                .collect(),
            scenes: vec![SceneRef {
                id: "room_a".into(),
                name: "room_a".into(),
                grid: dir.join("no-grid"),
                cloud: None,
                map: None,
            }],
            first: None,
            map: Err("none".into()),
            rooms: BTreeMap::from([("room_a".to_owned(), ([0.0; 3], [4.0, 4.0, 2.5]))]),
        }
    }

    fn leftovers(dir: &Path) -> Vec<String> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect()
    }

    #[test]
    fn a_linked_label_file_is_written_through_its_link() {
        let d = tempfile::tempdir().unwrap();
        let shared = d.path().join("shared");
        std::fs::create_dir(&shared).unwrap();
        let target = shared.join("labels.parquet");
        write_label_file(&target, &[rec("room_a", [1.0, 1.2], [0.0, 0.5])]).unwrap();
        let link = d.path().join("labels.parquet");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let rows = vec![rec("room_a", [2.0, 2.4], [0.0, 0.5])];
        let bak = write_atomically(&link, &rows).unwrap().unwrap();
        assert!(
            std::fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(read_label_file(&target).unwrap(), rows);
        assert_eq!(
            bak,
            std::fs::canonicalize(&shared)
                .unwrap()
                .join("labels.parquet.bak")
        );
        // A dangling link: refused, with what to do.
        std::fs::remove_file(&target).unwrap();
        let e = write_atomically(&link, &rows).unwrap_err();
        assert!(
            e.contains("is a symbolic link whose target cannot be resolved"),
            "{e}"
        );
    }

    #[test]
    fn saves_are_atomic_keep_a_backup_and_refuse_stale_or_bad_rows() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("labels.parquet");
        let old = vec![
            rec("room_a", [1.0, 1.2], [0.0, 0.5]),
            rec("room_a", [2.0, 2.2], [0.0, 0.5]),
        ];
        write_label_file(&path, &old).unwrap();
        let old_bytes = std::fs::read(&path).unwrap();
        let mut s = session(d.path(), &["labels.parquet"]);
        let v0 = version_of(&path).unwrap();

        // A file whose rows did not change is not rewritten.
        let same = s
            .save(&[FileEdit {
                key: 0,
                version: v0.clone(),
                rows: old.clone(),
            }])
            .unwrap();
        assert!(!same[0].written);
        assert_eq!(std::fs::read(&path).unwrap(), old_bytes);

        // A bad row is refused with the split's message, naming its row; nothing is written.
        for (bad, part) in [
            (
                rec("room_a", [1.2, 1.0], [0.5, 0.1]),
                "row 2: x range [1.2, 1] is inverted",
            ),
            (
                rec("room_a", [9.0, 9.2], [0.0, 0.5]),
                "row 2: the box x [9, 9.2]",
            ),
            (
                rec("room_b", [1.0, 1.2], [0.0, 0.5]),
                "row 2: labels name scene \"room_b\"",
            ),
        ] {
            let r = s
                .save(&[FileEdit {
                    key: 0,
                    version: v0.clone(),
                    rows: vec![old[0].clone(), bad],
                }])
                .unwrap_err();
            assert!(!r.conflict);
            assert_eq!(r.row, Some(2));
            assert!(r.message.contains(part), "{}", r.message);
            assert_eq!(std::fs::read(&path).unwrap(), old_bytes);
        }
        let mut unknown = old[0].clone();
        unknown.affordance = "sitting_on_air".into();
        let r = s
            .save(&[FileEdit {
                key: 0,
                version: v0.clone(),
                rows: vec![unknown],
            }])
            .unwrap_err();
        assert!(
            r.message
                .contains("row 1: unknown affordance \"sitting_on_air\""),
            "{}",
            r.message
        );

        // A good edit: written whole, the previous file kept as labels.parquet.bak.
        let new = vec![old[1].clone(), rec("room_a", [3.0, 3.3], [1.0, 1.5])];
        let saved = s
            .save(&[FileEdit {
                key: 0,
                version: v0.clone(),
                rows: new.clone(),
            }])
            .unwrap();
        assert!(saved[0].written);
        assert_ne!(saved[0].version, v0);
        assert_eq!(read_label_file(&path).unwrap(), new);
        assert_eq!(
            std::fs::read(d.path().join("labels.parquet.bak")).unwrap(),
            old_bytes
        );
        assert!(leftovers(d.path()).is_empty());

        // The page's old version is stale now: refused as a conflict, nothing written.
        let now = std::fs::read(&path).unwrap();
        let r = s
            .save(&[FileEdit {
                key: 0,
                version: v0,
                rows: old.clone(),
            }])
            .unwrap_err();
        assert!(r.conflict);
        assert!(
            r.message
                .contains("changed on disk since the page loaded it"),
            "{}",
            r.message
        );
        assert_eq!(std::fs::read(&path).unwrap(), now);
    }

    #[test]
    fn a_listed_label_file_that_does_not_exist_is_created() {
        let d = tempfile::tempdir().unwrap();
        let mut s = session(d.path(), &["new.parquet"]);
        let rows = vec![rec("room_a", [1.0, 1.2], [0.0, 0.5])];
        let saved = s
            .save(&[FileEdit {
                key: 0,
                version: "absent".into(),
                rows: rows.clone(),
            }])
            .unwrap();
        assert!(saved[0].written && saved[0].backup.is_none());
        assert_eq!(
            read_label_file(&d.path().join("new.parquet")).unwrap(),
            rows
        );
    }

    /// The editor's message for a bad row is the split's, word for word.
    #[test]
    fn the_editor_refuses_with_the_split_stages_words() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("labels.parquet");
        let bad = rec("room_a", [1.2, 1.0], [2.0, 1.0]);
        write_label_file(&path, std::slice::from_ref(&bad)).unwrap();
        let split = crate::split::read_labels(std::slice::from_ref(&path))
            .unwrap_err()
            .to_string();
        let mut s = session(d.path(), &["labels.parquet"]);
        let page = s.check(0, 1, &EditedRow::of(&bad)).unwrap_err();
        let core = "row 1: x range [1.2, 1] is inverted";
        assert!(
            split.starts_with(core) && page.ends_with(core),
            "{split} / {page}"
        );
        let mut cleared = EditedRow::of(&bad);
        cleared.bounds[0] = None;
        assert!(
            s.check(0, 1, &cleared)
                .unwrap_err()
                .ends_with("row 1 holds a null value")
        );
    }
}
