//! The `report` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float32Type, Float64Type, UInt32Type};
use serde::{Deserialize, Serialize};

use pipeline::stage::{ParamBound, closed};
use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::affordance::Affordance;
use crate::core::formats::grid::Grid;
use crate::core::formats::map::MapModel;
use crate::core::formats::split::SplitFile;
use crate::core::skeleton::Skeleton;
use crate::core::svg::{Plan, Series, plan, unit_line_chart};

use super::document::{Block, Document, Section};
use crate::learn::evaluation::{Evaluation, MeanStd, SceneCounts, paired_f1};
use crate::learn::methods::{Method, ThresholdRule};

/// `report` params.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReportParams {
    /// Title (default: [`DEFAULT_TITLE`]).
    pub title: Option<String>,
    /// The method drawn in the room plans (default `ssvm_f1`, else the first).
    pub qualitative_method: Option<Method>,
    /// Detections drawn per plan (the highest-scoring).
    pub figure_detections: u32,
}

impl Default for ReportParams {
    fn default() -> Self {
        Self {
            title: Default::default(),
            qualitative_method: Default::default(),
            figure_detections: 60,
        }
    }
}

/// The S-SVM paper's Table 3: (affordance, method, P, R, F1).
pub const PAPER_TABLE3: [(Affordance, Method, f64, f64, f64); 15] = {
    use Method::*;
    const SITTING_RELAXING: Affordance = Affordance::SITTING_RELAXING;
    const SITTING_WORKING: Affordance = Affordance::SITTING_WORKING;
    const STANDING_WORKING: Affordance = Affordance::STANDING_WORKING;
    [
        (SITTING_RELAXING, RandomUndersampling, 0.36, 0.33, 0.35),
        (SITTING_RELAXING, FocusedResampling, 0.32, 0.37, 0.35),
        (SITTING_RELAXING, ZSvm, 0.51, 0.35, 0.35),
        (SITTING_RELAXING, DifferentCost, 0.28, 0.44, 0.34),
        (SITTING_RELAXING, SsvmF1, 0.65, 0.80, 0.72),
        (STANDING_WORKING, RandomUndersampling, 0.09, 0.49, 0.13),
        (STANDING_WORKING, FocusedResampling, 0.17, 0.30, 0.22),
        (STANDING_WORKING, ZSvm, 0.12, 0.31, 0.15),
        (STANDING_WORKING, DifferentCost, 0.10, 0.42, 0.14),
        (STANDING_WORKING, SsvmF1, 0.28, 0.81, 0.42),
        (SITTING_WORKING, RandomUndersampling, 0.55, 0.52, 0.50),
        (SITTING_WORKING, FocusedResampling, 0.34, 0.51, 0.38),
        (SITTING_WORKING, ZSvm, 0.27, 0.84, 0.37),
        (SITTING_WORKING, DifferentCost, 0.50, 0.55, 0.52),
        (SITTING_WORKING, SsvmF1, 0.40, 0.77, 0.48),
    ]
};

/// The S-SVM paper's Table 1: (affordance, positives, negatives, "1:ratio").
pub const PAPER_TABLE1: [(Affordance, u64, u64, u64); 3] = [
    (Affordance::SITTING_RELAXING, 2457, 1_285_326, 523),
    (Affordance::SITTING_WORKING, 213, 2_570_439, 12_067),
    (Affordance::STANDING_WORKING, 391, 1_284_935, 3286),
];

/// The stage.
#[derive(Debug, Clone)]
pub struct Report {
    p: ReportParams,
}

/// One detection row read back.
#[derive(Debug, Clone)]
struct Det {
    method: String,
    affordance: String,
    fold: u32,
    scene: String,
    pose: [f64; 4],
    score: f64,
    label: bool,
}

fn read_detections(path: &Path) -> Result<Vec<Det>, StageError> {
    let mut out = Vec::new();
    for b in crate::core::table::read_batches(path)? {
        let bad =
            |c: &str| StageError::invalid_input(path, format!("column {c} missing or mistyped"));
        let st = |c: &str| {
            b.column_by_name(c)
                .and_then(|a| a.as_string_opt::<i32>().cloned())
                .ok_or_else(|| bad(c))
        };
        let f32c = |c: &str| {
            b.column_by_name(c)
                .and_then(|a| a.as_primitive_opt::<Float32Type>().cloned())
                .ok_or_else(|| bad(c))
        };
        // The train stage's name (files of evaluate 1 have only the method).
        let m = st("name").or_else(|_| st("method"))?;
        let (a, s) = (st("affordance")?, st("scene")?);
        let fold = b
            .column_by_name("fold")
            .and_then(|a| a.as_primitive_opt::<UInt32Type>().cloned())
            .ok_or_else(|| bad("fold"))?;
        let score = b
            .column_by_name("score")
            .and_then(|a| a.as_primitive_opt::<Float64Type>().cloned())
            .ok_or_else(|| bad("score"))?;
        let label = b
            .column_by_name("label")
            .and_then(|a| a.as_boolean_opt().cloned())
            .ok_or_else(|| bad("label"))?;
        let (x, y, z, t) = (f32c("x_m")?, f32c("y_m")?, f32c("z_m")?, f32c("theta_rad")?);
        for i in 0..b.num_rows() {
            out.push(Det {
                method: m.value(i).to_owned(),
                affordance: a.value(i).to_owned(),
                fold: fold.value(i),
                scene: s.value(i).to_owned(),
                pose: [x.value(i), y.value(i), z.value(i), t.value(i)].map(f64::from),
                score: score.value(i),
                label: label.value(i),
            });
        }
    }
    Ok(out)
}

fn ms(v: &MeanStd) -> String {
    format!("{:.2} ± {:.2}", v.mean, v.std)
}

/// Interpolated precision at `levels` recall points (max precision at recall ≥ r).
fn interpolated(curve: &[crate::learn::metrics::PrPoint], levels: usize) -> Vec<f64> {
    (0..levels)
        .map(|k| {
            let r = k as f64 / (levels - 1) as f64;
            curve
                .iter()
                .filter(|p| p.recall >= r - 1e-12)
                .map(|p| p.precision)
                .fold(0.0, f64::max)
        })
        .collect()
}

impl Stage for Report {
    const KIND: &'static str = "report";
    /// 8: both pages rendered from one document by templates (the HTML gains the folds table,
    /// the legend paragraphs and links; sections in one order).
    /// 10: the linear SVM baselines' certified duality gaps in the protocol table.
    /// 11: the held-out sources' section, Table 1 rows and maps.
    /// 12: the skeletons' provenance stated as it is (hand-built, not derived from CAD-60).
    /// 13: degenerate models noted in Table 3 and the held-out tables.
    /// 21: results.json's `per_fold` names each model's primary threshold `rule` (which of
    /// `points` the summary's figures are).
    const VERSION: u32 = 21;
    const MODE: Mode = Mode::DatasetWide;
    type Params = ReportParams;
    const BOUNDS: &'static [ParamBound] =
        &[closed("figure_detections", 1.0, 100_000.0).note(" (drawn per plan)")];

    fn from_params(p: ReportParams) -> Result<Self, ParamError> {
        ParamError::check_at_least("figure_detections", p.figure_detections, 1, "")?;
        Ok(Self { p })
    }
    /// The params with the default title filled in, so the key holds the title written.
    fn checked_params(&self) -> Option<ReportParams> {
        Some(ReportParams {
            title: Some(self.title()),
            ..self.p.clone()
        })
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::single("evaluation", "the evaluation (evaluate)"),
            Slot::single("split", "the split (split)"),
            Slot::per_scene("grid", "voxel grids (voxelise), for the room plans"),
            Slot::per_scene("cloud", "scene clouds (ingest_mcap), for the 3-D views").optional(),
            Slot::per_scene(
                "search",
                "object searches (object_search), for their Table I and figures",
            )
            .optional(),
            Slot::per_scene(
                "search_beside",
                "object searches on another map (object_search), shown beside Table I",
            )
            .format("search")
            .optional(),
            Slot::per_scene(
                "maps",
                "affordance maps (affordance_map), for the rooms without labels",
            )
            .format("map")
            .optional(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single(
            "report",
            "index.html, report.md, results.json, figures/, timings.md",
        )];
        O
    }
    fn describe(&self) -> String {
        "report: tables, PR curves, room plans".into()
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let ev_dir = ctx.input("evaluation")?.path()?.to_path_buf();
        let ev = Evaluation::read(&ev_dir)?;
        let split_dir = ctx.input("split")?.path()?.to_path_buf();
        let split = SplitFile::read(&split_dir)?;
        let grids = ctx.input("grid")?.per_scene()?.clone();
        let clouds = match ctx.input_opt("cloud") {
            Some(c) => Some(c.per_scene()?.clone()),
            None => None,
        };
        let dets = read_detections(&ev_dir.join("detections.parquet"))?;
        let out = ctx.output_dir("report")?;
        let figdir = out.join("figures");
        std::fs::create_dir_all(&figdir)
            .map_err(|e| StageError::io("create directory", &figdir, e))?;
        let title = self.title();
        let qm = self
            .p
            .qualitative_method
            .filter(|m| ev.methods.contains(m))
            .or_else(|| ev.methods.iter().copied().find(|m| *m == Method::SsvmF1))
            .or_else(|| ev.methods.first().copied())
            .ok_or_else(|| StageError::Failed("the evaluation holds no method".into()))?;
        // The first train stage of that method.
        let qm_name = ev
            .runs
            .iter()
            .find(|r| r.1 == qm)
            .map_or_else(|| qm.name().to_owned(), |r| r.0.clone());

        let inp = Inputs {
            ev,
            split,
            split_dir,
            grids,
            clouds,
            dets,
        };
        let maps = match ctx.input_opt("maps") {
            Some(m) => Some(m.per_scene()?.clone()),
            None => None,
        };
        let search = match ctx.input_opt("search") {
            Some(s) => Some(s.per_scene()?.clone()),
            None => None,
        };
        let search_beside = match ctx.input_opt("search_beside") {
            Some(s) => Some(s.per_scene()?.clone()),
            None => None,
        };
        let synthetic = search.is_some();
        // Each search set's search.json, read once for Table I and the departures.
        let searched = search.as_ref().map(SearchSet::read).transpose()?;
        let searched_beside = search_beside.as_ref().map(SearchSet::read).transpose()?;
        let sections = [
            Some(dataset_section(&inp)),
            Some(imbalance_table(&inp)),
            Some(comparison_table(&inp.ev)),
            held_out_section(&inp.ev, &inp.split),
            detection_section(&inp.ev),
            paired_section(&inp.ev),
            convergence_section(&inp.ev),
            iterate_section(&inp.ev),
            Some(protocol_section(
                &inp.ev,
                &inp.split,
                synthetic,
                &run_settings(&inp, synthetic, searched.as_ref())?,
            )),
            Some(pr_curves(&inp.ev)),
            Some(self.room_plans(&inp, qm, &qm_name)?),
            self.unlabelled_maps(&inp, maps.as_ref())?,
            search_section(searched.as_ref(), searched_beside.as_ref())?,
            Some(hyper_parameter_table(&inp)),
            Some(provenance_section()),
        ];
        let mut sections: Vec<Section> = sections.into_iter().flatten().collect();
        // The first screen answers the question: the headline, with one map from the sections
        // below (a test room's with its labelled boxes and detections, else a held-out
        // room's).
        let map = ["Detections in test rooms", "Maps of held-out rooms"]
            .iter()
            .find_map(|h| {
                sections
                    .iter()
                    .filter(|s| s.heading.starts_with(h))
                    .flat_map(|s| &s.blocks)
                    .find_map(|b| match b {
                        Block::Figure {
                            file,
                            alt,
                            caption,
                            svg,
                        } => Some(Block::Figure {
                            file: format!("headline_{file}"),
                            alt: alt.clone(),
                            caption: caption.clone(),
                            svg: svg.clone(),
                        }),
                        _ => None,
                    })
            });
        sections.insert(0, headline_section(&inp.ev, map));
        let doc = Document {
            title: title.clone(),
            sections,
        };
        let mut figures = 0;
        for (name, svg) in doc.figures() {
            let p = figdir.join(name);
            std::fs::write(&p, svg).map_err(|e| StageError::io("write", &p, e))?;
            figures += 1;
        }
        let (md, html) = doc.render()?;
        let write = |name: &str, text: &str| -> Result<(), StageError> {
            let p = out.join(name);
            std::fs::write(&p, text).map_err(|e| StageError::io("write", &p, e))
        };
        write("index.html", &html)?;
        write("report.md", &md)?;
        write("results.json", &results_json(&title, &inp)?)?;
        write("timings.md", &timings_md(&ev_dir)?)?;
        Ok(RunSummary::default().with_metric("figures", figures))
    }
}

/// The report's title when the params give none.
pub const DEFAULT_TITLE: &str = "affmap benchmark report";

impl Report {
    /// The title the report is written with.
    fn title(&self) -> String {
        self.p
            .title
            .clone()
            .unwrap_or_else(|| DEFAULT_TITLE.to_owned())
    }
    /// The room plans: per affordance, the test room of fold 0 with the most labelled
    /// cells, with the qualitative method's top detections (and the 3-D view on its cloud).
    fn room_plans(&self, inp: &Inputs, qm: Method, qm_name: &str) -> Result<Section, StageError> {
        let (ev, split, split_dir, grids, clouds, dets) = (
            &inp.ev,
            &inp.split,
            &inp.split_dir,
            &inp.grids,
            &inp.clouds,
            &inp.dets,
        );
        let mut s = Section::new(format!("Detections in test rooms ({})", qm.name()));
        s.text(
            "Circles: detected torso positions; lines: the direction the skeleton faces; green \
             squares: labelled torso positions.",
        );
        for a in &ev.affordances {
            let f0 = &split.folds[0];
            let Some(room) = f0.test.iter().max_by_key(|s| {
                (
                    split.scenes[*s].get(a.name()).map_or(0, |v| v[1]),
                    std::cmp::Reverse((*s).clone()),
                )
            }) else {
                continue;
            };
            let gp = grids
                .get(room)
                .ok_or_else(|| StageError::Failed(format!("no grid for scene {room:?}")))?;
            let g = Grid::read(&crate::core::formats::grid::grid_file(gp))?;
            let [nx, ny, nz] = g.meta.dims;
            let v = g.meta.voxel_size_m;
            let oz = g.meta.origin_m[2];
            let mut cells = vec![0u8; nx * ny];
            for ix in 0..nx {
                for iy in 0..ny {
                    let mut c = 0u8;
                    for iz in 0..nz {
                        let z = oz + (iz as f64 + 0.5) * v;
                        let k = g.index(ix, iy, iz);
                        if z > 0.15 && z < 2.0 && g.occupied[k] {
                            c = c.max(1);
                            if g.horizontal[k] && z > 0.3 && z < 1.2 {
                                c = 2;
                            }
                        }
                    }
                    cells[ix * ny + iy] = c;
                }
            }
            let mut d: Vec<&Det> = dets
                .iter()
                .filter(|d| {
                    d.method == qm_name
                        && d.affordance == a.name()
                        && d.fold == f0.fold
                        && d.scene == *room
                })
                .collect();
            d.sort_by(|x, y| y.score.total_cmp(&x.score));
            d.truncate(self.p.figure_detections as usize);
            let truth: Vec<[f64; 2]> = positive_cells(split_dir, a.name(), room)?
                .into_iter()
                .map(|(ix, iy)| {
                    [
                        g.meta.origin_m[0] + (f64::from(ix) + 0.5) * v,
                        g.meta.origin_m[1] + (f64::from(iy) + 0.5) * v,
                    ]
                })
                .collect();
            let pl = Plan {
                title: format!(
                    "{} — {room} (fold {}), {}: {} of its detections",
                    a.name(),
                    f0.fold,
                    qm.name(),
                    d.len()
                ),
                cell_m: v,
                origin: [g.meta.origin_m[0], g.meta.origin_m[1]],
                dims: [nx, ny],
                cells,
                heat: vec![],
                heat_stride: 1,
                truth,
                detections: d
                    .iter()
                    .map(|d| ([d.pose[0], d.pose[1], d.pose[3]], d.label))
                    .collect(),
                path: vec![],
                marker_label: String::new(),
            };
            s.figure(
                format!("plan_{}.svg", a.name()),
                format!("{} detections in {room}", a.name()),
                plan(&pl),
            );
            // The 3-D view: the room's cloud (map frame) with the top detections' skeletons.
            if let Some(cdir) = clouds.as_ref().and_then(|c| c.get(room)) {
                let poses: Vec<([f64; 4], bool)> =
                    d.iter().take(12).map(|d| (d.pose, d.label)).collect();
                let cloud = crate::core::formats::cloud::read_parquet(
                    &crate::core::formats::cloud::cloud_file(cdir),
                )?;
                let svg3 = cloud_view(
                    &cloud,
                    &g,
                    gp,
                    &skeleton_of(ev, *a)?,
                    &poses,
                    format!(
                        "{} — {room}: {}'s top detections on the point cloud",
                        a.name(),
                        qm.name()
                    ),
                )?;
                s.figure(
                    format!("view3d_{}.svg", a.name()),
                    format!("{} skeletons in 3-D, {room}", a.name()),
                    svg3,
                );
            }
        }
        Ok(s)
    }
    /// Rooms of sources without labels: their maps, no scores.
    fn unlabelled_maps(
        &self,
        inp: &Inputs,
        maps: Option<&BTreeMap<String, std::path::PathBuf>>,
    ) -> Result<Option<Section>, StageError> {
        let (ev, split, grids, clouds) = (&inp.ev, &inp.split, &inp.grids, &inp.clouds);
        let Some(maps) = maps else { return Ok(None) };
        let held: Vec<&String> = split.held_out.iter().flat_map(|h| &h.scenes).collect();
        let rooms: Vec<(&String, &std::path::PathBuf)> = maps
            .iter()
            .filter(|(s, _)| !split.scenes.contains_key(*s) || held.contains(s))
            .collect();
        if rooms.is_empty() {
            return Ok(None);
        }
        let intro = "These rooms come from scene sources without labels, or from a source the \
                     split held out as a test set (its scores are under \"Held-out sources\"): \
                     nothing was trained or selected on them. Each is mapped by the model named \
                     under its figures (the final model: trained on every room of the folds \
                     with the folds' choice of hyper-parameters and threshold). Heat: the best \
                     score per cell; circles: detections after non-maximum suppression \
                     (above the model's threshold); the 3-D views show the top \
                     detections' skeletons on the room's point cloud.";
        let heading = if held.is_empty() {
            "Maps of rooms without labels"
        } else {
            "Maps of held-out rooms and rooms without labels"
        };
        let mut s = Section::new(heading);
        s.text(intro);
        for (room, mdir) in rooms {
            // The room's grid and cloud, read once for its 3-D views.
            let mut loaded: Option<(Grid, crate::core::formats::cloud::SceneCloud)> = None;
            for a in &ev.affordances {
                let adir = mdir.join(a.name());
                if !MapModel::file(&adir).exists() {
                    continue;
                }
                let meta = MapModel::read(&adir)?;
                let which = match meta.fold {
                    Some(f) => format!("fold {f}'s model"),
                    None => format!("{} model", meta.model),
                };
                let n_det = meta.detections;
                let caption = format!(
                    "{room}, {}: {} ({which}), {n_det} detection{} of {} poses, \
                     threshold {:.4}",
                    a.name(),
                    meta.method,
                    if n_det == 1 { "" } else { "s" },
                    meta.poses,
                    meta.threshold
                );
                let hp = adir.join("heatmap.svg");
                let heat =
                    std::fs::read_to_string(&hp).map_err(|e| StageError::io("read", &hp, e))?;
                s.blocks.push(Block::Figure {
                    file: format!("map_{room}_{}.svg", a.name()),
                    alt: caption.clone(),
                    caption: Some(caption),
                    svg: heat,
                });
                if let (Some(cdir), Some(gp), true) = (
                    clouds.as_ref().and_then(|c| c.get(room)),
                    grids.get(room),
                    n_det > 0,
                ) {
                    if loaded.is_none() {
                        loaded = Some((
                            Grid::read(&crate::core::formats::grid::grid_file(gp))?,
                            crate::core::formats::cloud::read_parquet(
                                &crate::core::formats::cloud::cloud_file(cdir),
                            )?,
                        ));
                    }
                    let Some((g, cloud)) = &loaded else { continue };
                    let dets = crate::core::formats::map::read_map_poses(
                        &adir.join("detections.parquet"),
                    )?;
                    let poses: Vec<([f64; 4], bool)> = dets
                        .iter()
                        .take(self.p.figure_detections.min(12) as usize)
                        .map(|(p, _)| (*p, true))
                        .collect();
                    let svg3 = cloud_view(
                        cloud,
                        g,
                        gp,
                        &skeleton_of(ev, *a)?,
                        &poses,
                        format!(
                            "{} — {room}: the top {} detections on the point cloud",
                            a.name(),
                            poses.len()
                        ),
                    )?;
                    s.figure(
                        format!("view3d_{room}_{}.svg", a.name()),
                        format!("{} skeletons in 3-D, {room}", a.name()),
                        svg3,
                    );
                }
            }
        }
        Ok(Some(s))
    }
}

/// `results.json`: the tables' numbers for scripts.
fn results_json(title: &str, inp: &Inputs) -> Result<String, StageError> {
    let (ev, split) = (&inp.ev, &inp.split);
    let results = serde_json::json!({
        "title": title, "imbalance": split.imbalance, "folds": split.folds,
        "summary": ev.summary, "per_fold": ev.folds.iter().map(|f| serde_json::json!({
            "name": f.name, "method": f.method, "affordance": f.affordance, "fold": f.fold,
            "test": f.test, "average_precision": f.average_precision, "hyper": f.hyper,
            "points": f.points, "converged": f.converged, "rule": f.rule,
        })).collect::<Vec<_>>(),
    });
    let mut results = results;
    if !ev.held_out.is_empty()
        && let serde_json::Value::Object(m) = &mut results
    {
        m.insert(
            "held_out".into(),
            serde_json::json!(
                ev.held_out
                    .iter()
                    .map(|h| serde_json::json!({
                        "source": h.source, "scenes": h.scenes, "summary": h.summary,
                        "imbalance": split.held_out.iter().find(|x| x.source == h.source)
                            .map(|x| &x.imbalance),
                    }))
                    .collect::<Vec<_>>()
            ),
        );
    }
    serde_json::to_string_pretty(&results).map_err(|e| StageError::Failed(e.to_string()))
}

/// `timings.md`: training and inference time of every fold (the report's one
/// non-deterministic file).
fn timings_md(ev_dir: &Path) -> Result<String, StageError> {
    let p = ev_dir.join("timings.json");
    let tj = std::fs::read_to_string(&p).map_err(|e| StageError::io("read", &p, e))?;
    let tv: Vec<serde_json::Value> = serde_json::from_str(&tj)
        .map_err(|e| StageError::invalid_input(&p, format!("not a list of timings: {e}")))?;
    let mut tm = String::from(
        "# Timings\n\n| stage | method | affordance | fold | training (s) | inference (s) | test poses |\n|---|---|---|---|---:|---:|---:|\n",
    );
    for t in &tv {
        let _ = writeln!(
            tm,
            "| {} | {} | {} | {} | {:.2} | {:.3} | {} |",
            t["name"].as_str().unwrap_or(""),
            t["method"].as_str().unwrap_or(""),
            t["affordance"].as_str().unwrap_or(""),
            t["held_out"]
                .as_str()
                .map_or_else(|| t["fold"].to_string(), |s| format!("final, on {s}")),
            t["train_time_s"].as_f64().unwrap_or(0.0),
            t["inference_time_s"].as_f64().unwrap_or(0.0),
            t["test_poses"]
        );
    }
    Ok(tm)
}

/// What the report's sections read.
struct Inputs {
    ev: Evaluation,
    split: SplitFile,
    split_dir: std::path::PathBuf,
    grids: BTreeMap<String, std::path::PathBuf>,
    clouds: Option<BTreeMap<String, std::path::PathBuf>>,
    dets: Vec<Det>,
}

/// The dataset: scenes, folds, features per pose, and each fold's scenes.
fn dataset_section(inp: &Inputs) -> Section {
    let (ev, split) = (&inp.ev, &inp.split);
    let mut s = Section::new("Dataset");
    s.text(format!(
        "{} scenes, {} folds (grouped by scene, stratified), {} features per pose.",
        split.scenes.len(),
        split.folds.len(),
        ev.features
    ));
    for h in &split.held_out {
        s.text(format!(
            "Held out of the folds as a test set (see \"Held-out sources\"): source {}, {} \
             scene(s): {}.",
            h.source,
            h.scenes.len(),
            h.scenes.join(", ")
        ));
    }
    s.table(
        &["fold", "train scenes", "validation scenes", "test scenes"],
        split
            .folds
            .iter()
            .map(|f| {
                vec![
                    f.fold.to_string(),
                    f.train.join(", "),
                    f.validation.join(", "),
                    f.test.join(", "),
                ]
            })
            .collect(),
    );
    s
}

/// Table 1: class imbalance per affordance, beside the paper's.
fn imbalance_table(inp: &Inputs) -> Section {
    let (ev, split) = (&inp.ev, &inp.split);
    let poses_of = |scenes: &[String]| -> BTreeMap<&str, u64> {
        ev.affordances
            .iter()
            .map(|a| {
                (
                    a.name(),
                    scenes
                        .iter()
                        .filter_map(|s| split.scenes.get(s))
                        .map(|m| m.get(a.name()).map_or(0, |v| v[0]))
                        .sum(),
                )
            })
            .collect()
    };
    let poses = poses_of(&split.fold_scenes());
    let mut rows: Vec<Vec<String>> = split
        .imbalance
        .iter()
        .map(|r| {
            let paper = PAPER_TABLE1.iter().find(|p| p.0 == r.affordance);
            let (pp, pn, pr) = paper.map_or(("—".into(), "—".into(), "—".into()), |p| {
                (p.1.to_string(), p.2.to_string(), format!("1:{}", p.3))
            });
            vec![
                r.affordance.name().to_owned(),
                poses
                    .get(r.affordance.name())
                    .copied()
                    .unwrap_or(0)
                    .to_string(),
                r.positives.to_string(),
                r.negatives.to_string(),
                format!("1:{:.0}", r.ratio),
                format!("{} of {}", r.scenes_with_positives, r.scenes),
                pp,
                pn,
                pr,
            ]
        })
        .collect();
    for h in &split.held_out {
        let poses = poses_of(&h.scenes);
        rows.extend(h.imbalance.iter().map(|r| {
            vec![
                format!("{} (held-out {})", r.affordance.name(), h.source),
                poses
                    .get(r.affordance.name())
                    .copied()
                    .unwrap_or(0)
                    .to_string(),
                r.positives.to_string(),
                r.negatives.to_string(),
                if r.positives == 0 {
                    "—".to_owned()
                } else {
                    format!("1:{:.0}", r.ratio)
                },
                format!("{} of {}", r.scenes_with_positives, r.scenes),
                "—".into(),
                "—".into(),
                "—".into(),
            ]
        }));
    }
    let mut s = Section::new("Class imbalance (Table 1)");
    s.table_aligned(
        &[
            "affordance",
            "poses",
            "positives",
            "negatives",
            "ratio",
            "scenes with positives",
            "paper: positives",
            "paper: negatives",
            "paper: ratio",
        ],
        &[false, true, true, true, true, true, true, true, true],
        rows,
    );
    s
}

/// Table 3: every method on the test folds, with the intro that says how to read it.
fn comparison_table(ev: &Evaluation) -> Section {
    let mut s = Section::new("Comparison on the test folds (Table 3)");
    s.text(
        "P, R, F1: mean ± sample standard deviation over folds at each model's \
         primary operating point (its `threshold` rule, marked); AP: average precision. Every \
         method is also shown at both operating points under the same rules: \"F1 @ s > 0\" \
         is the paper's decision rule (eq. 11) with the hyper-parameters best at it on \
         validation, \"F1 @ tuned\" the validation-F1-best threshold with the hyper-parameters \
         best at theirs. \"pooled F1 [95 % CI]\": F1 of the test counts pooled over every test \
         room at the primary point, with a percentile bootstrap interval resampling rooms \
         (2 000 resamples). The best mean of each column per affordance in bold. The paper's \
         figures were measured on its own real scans (see the protocol section), for \
         reference only.",
    );
    let header = [
        "affordance",
        "method",
        "point",
        "precision",
        "recall",
        "F1",
        "AP",
        "F1 @ s > 0",
        "F1 @ tuned",
        "pooled F1 [95 % CI]",
        "paper P",
        "paper R",
        "paper F1",
        "notes",
    ];
    let mut t3_rows: Vec<Vec<String>> = Vec::new();
    for a in &ev.affordances {
        let rows: Vec<_> = ev.summary.iter().filter(|s| s.affordance == *a).collect();
        let best = |g: &dyn Fn(&crate::learn::evaluation::Summary) -> f64| {
            rows.iter().map(|s| g(s)).fold(f64::NEG_INFINITY, f64::max)
        };
        let pt = |s: &crate::learn::evaluation::Summary, r: ThresholdRule| {
            s.points.iter().find(|p| p.rule == r).cloned()
        };
        let f1_at = |s: &crate::learn::evaluation::Summary, r: ThresholdRule| {
            pt(s, r).map_or(f64::NEG_INFINITY, |p| p.f1.mean)
        };
        let (bp, br, bf, ba, bz, bt) = (
            best(&|s| s.precision.mean),
            best(&|s| s.recall.mean),
            best(&|s| s.f1.mean),
            best(&|s| s.average_precision.mean),
            best(&|s| f1_at(s, ThresholdRule::Zero)),
            best(&|s| f1_at(s, ThresholdRule::ValidationF1)),
        );
        for s in &rows {
            let bold = |v: &MeanStd, b: f64| {
                if v.mean == b {
                    format!("**{}**", ms(v))
                } else {
                    ms(v)
                }
            };
            let at =
                |r: ThresholdRule, b: f64| pt(s, r).map_or("—".to_owned(), |p| bold(&p.f1, b));
            let primary_rule = ev
                .folds
                .iter()
                .find(|f| f.name == s.name && f.affordance == *a)
                .map_or(ThresholdRule::ValidationF1, |f| f.rule);
            let pooled = pt(s, primary_rule).map_or("—".to_owned(), |p| {
                format!(
                    "{:.2} [{:.2}, {:.2}]",
                    p.pooled_f1, p.pooled_f1_ci[0], p.pooled_f1_ci[1]
                )
            });
            let paper = PAPER_TABLE3.iter().find(|p| p.0 == *a && p.1 == s.method);
            let pc = paper.map_or(["—".to_owned(), "—".into(), "—".into()], |p| {
                [
                    format!("{:.2}", p.2),
                    format!("{:.2}", p.3),
                    format!("{:.2}", p.4),
                ]
            });
            let mut notes = Vec::new();
            for p in &s.points {
                if let Some(d) = &p.degenerate {
                    notes.push(format!("{}: {d}", rule_label(p.rule)));
                }
            }
            if s.not_converged > 0 {
                notes.push(format!(
                    "solver stopped at its cap in {} of {} folds",
                    s.not_converged, s.folds
                ));
            }
            let edges: std::collections::BTreeSet<String> = ev
                .folds
                .iter()
                .filter(|f| f.name == s.name && f.affordance == *a)
                .flat_map(|f| {
                    f.points
                        .iter()
                        .flat_map(|p| p.at_grid_edge.iter().map(|e| e.replace(" = ", " at ")))
                })
                .collect();
            if !edges.is_empty() {
                notes.push(format!(
                    "selected at a grid edge: {}",
                    edges.into_iter().collect::<Vec<_>>().join(", ")
                ));
            }
            // How the train stage widened the grids (the same record in every fold's model).
            let widened: std::collections::BTreeSet<String> = ev
                .folds
                .iter()
                .filter(|f| f.name == s.name && f.affordance == *a)
                .filter_map(|f| f.grid_widening.as_ref().map(|w| w.summary()))
                .collect();
            notes.extend(widened);
            let flagged: Vec<&crate::learn::evaluation::FoldResult> = ev
                .folds
                .iter()
                .filter(|f| f.name == s.name && f.affordance == *a && !f.flags.is_empty())
                .collect();
            if let Some(first) = flagged.first() {
                notes.push(format!(
                    "degenerate model in {} of {} folds (fold {}: {})",
                    flagged.len(),
                    s.folds,
                    first.fold,
                    first.flags.join("; ")
                ));
            }
            let label = if s.name == s.method.name() {
                s.method.name().to_owned()
            } else {
                format!("{} ({})", s.name, s.method.name())
            };
            let mut row = vec![
                a.name().to_owned(),
                label,
                rule_label(primary_rule).to_owned(),
                bold(&s.precision, bp),
                bold(&s.recall, br),
                bold(&s.f1, bf),
                bold(&s.average_precision, ba),
                at(ThresholdRule::Zero, bz),
                at(ThresholdRule::ValidationF1, bt),
                pooled,
            ];
            row.extend(pc);
            row.push(if notes.is_empty() {
                String::new()
            } else {
                notes.join("; ")
            });
            t3_rows.push(row);
        }
    }
    s.table(&header, t3_rows);
    s
}

/// The sources a list of scene ids comes from (`synthetic` of `synthetic.room_000`), sorted;
/// scenes of an unnamed source are not named.
fn sources_of(scenes: &[String]) -> Vec<String> {
    let mut v: Vec<String> = scenes
        .iter()
        .filter_map(|s| s.split_once('.').map(|(a, _)| a.to_owned()))
        .collect();
    v.sort();
    v.dedup();
    v
}

/// Scores across sources: per held-out source a Table 3 of every method's final model, with a
/// headline line (the best method per affordance on it, beside its k-fold F1) before it.
fn held_out_section(ev: &Evaluation, split: &SplitFile) -> Option<Section> {
    if ev.held_out.is_empty() {
        return None;
    }
    let folds_scenes = split.fold_scenes();
    let trained_on = sources_of(&folds_scenes);
    let trained_on = if trained_on.is_empty() {
        "the folds' sources".to_owned()
    } else {
        trained_on.join(", ")
    };
    let mut s = Section::new("Held-out sources: scores across sources");
    s.text(format!(
        "Every method's final model, trained and selected on the folds' {} rooms ({trained_on}) \
         only, on the rooms of each source the split held out (`test_sources`): no room of a \
         held-out source was seen in training, selection or thresholding. P, R, F1 pooled over \
         the source's rooms at each model's primary operating point (marked); [95 % CI]: \
         percentile bootstrap over the source's rooms (2 000 resamples; with one room it has \
         no spread and is not shown). \"k-fold F1\": the same train stage's pooled F1 on the \
         folds' test rooms (Table 3), the score the synthetic benchmark gives. The best F1 per \
         affordance in bold.",
        folds_scenes.len()
    ));
    fn pt(
        f: &crate::learn::evaluation::FoldResult,
        r: ThresholdRule,
    ) -> Option<&crate::learn::evaluation::PointResult> {
        f.points.iter().find(|p| p.rule == r)
    }
    // A train stage × affordance's point of a summary (the folds', or a source's).
    let point = |summary: &'_ [crate::learn::evaluation::Summary],
                 f: &crate::learn::evaluation::FoldResult|
     -> Option<crate::learn::evaluation::PointSummary> {
        summary
            .iter()
            .find(|x| x.name == f.name && x.affordance == f.affordance)
            .and_then(|x| x.points.iter().find(|p| p.rule == f.rule))
            .cloned()
    };
    let kfold = |f: &crate::learn::evaluation::FoldResult| {
        point(&ev.summary, f).map_or("—".to_owned(), |p| format!("{:.2}", p.pooled_f1))
    };
    let paper = |a: Affordance| {
        PAPER_TABLE3
            .iter()
            .find(|p| p.0 == a && p.1 == Method::SsvmF1)
            .map_or("—".to_owned(), |p| format!("{:.2}", p.4))
    };
    for h in &ev.held_out {
        // The source's room-bootstrap interval of a result (its summary holds it), shown only
        // with rooms to resample and positives to score.
        let ci = |f: &crate::learn::evaluation::FoldResult| {
            point(&h.summary, f)
                .filter(|_| h.scenes.len() > 1 && f.test_positives > 0)
                .map_or(String::new(), |p| {
                    format!(" [{:.2}, {:.2}]", p.pooled_f1_ci[0], p.pooled_f1_ci[1])
                })
        };
        // The headline: the best method per affordance on this source.
        let mut head = Vec::new();
        for a in &ev.affordances {
            let rows: Vec<_> = h.results.iter().filter(|f| f.affordance == *a).collect();
            // Without positives F1 is undefined: the fewest false positives instead.
            if rows.iter().all(|f| f.test_positives == 0) {
                if let Some(least) = rows
                    .iter()
                    .copied()
                    .reduce(|x, y| if y.test.fp < x.test.fp { y } else { x })
                {
                    head.push(vec![
                        a.name().to_owned(),
                        least.name.clone(),
                        format!(
                            "— (no positives here; fewest false positives: {} of {} poses)",
                            least.test.fp, least.test_poses
                        ),
                        kfold(least),
                        paper(*a),
                    ]);
                }
                continue;
            }
            // The first of the best (in the order wired).
            let Some(best) = rows
                .iter()
                .copied()
                .reduce(|x, y| if y.test.f1 > x.test.f1 { y } else { x })
            else {
                continue;
            };
            head.push(vec![
                a.name().to_owned(),
                best.name.clone(),
                format!("**{:.2}**{}", best.test.f1, ci(best)),
                kfold(best),
                paper(*a),
            ]);
        }
        s.text(format!(
            "**Trained on {trained_on}, tested on {}** ({} room(s); positives: {}). The best \
             method per affordance on it, beside its own k-fold F1 and the paper's S-SVM on the \
             paper's real scans (a reference, not the same data):",
            h.source,
            h.scenes.len(),
            split
                .held_out
                .iter()
                .find(|x| x.source == h.source)
                .map_or(String::new(), |x| {
                    x.imbalance
                        .iter()
                        .map(|i| format!("{} {}", i.affordance.name(), i.positives))
                        .collect::<Vec<_>>()
                        .join(", ")
                }),
        ));
        s.table(
            &[
                "affordance",
                &format!("best on {}", h.source),
                "F1 [95 % CI]",
                &format!("its k-fold F1 ({trained_on})"),
                "paper S-SVM F1",
            ],
            head,
        );
        let header = [
            "affordance",
            "method",
            "point",
            "precision",
            "recall",
            "F1 [95 % CI]",
            "AP",
            "F1 @ s > 0",
            "F1 @ tuned",
            "k-fold F1",
            "predicted / true",
            "notes",
        ];
        let mut rows_out = Vec::new();
        for a in &ev.affordances {
            let rows: Vec<_> = h.results.iter().filter(|f| f.affordance == *a).collect();
            let best = rows
                .iter()
                .filter(|f| f.test_positives > 0)
                .map(|f| f.test.f1)
                .fold(f64::NEG_INFINITY, f64::max);
            for f in rows {
                let undefined = f.test_positives == 0;
                let f1 = format!("{:.2}", f.test.f1);
                let f1 = if undefined {
                    "—".to_owned()
                } else if f.test.f1 == best {
                    format!("**{f1}**")
                } else {
                    f1
                };
                let ci = ci(f);
                let at = |r: ThresholdRule| match pt(f, r) {
                    Some(p) if !undefined => format!("{:.2}", p.test.f1),
                    _ => "—".to_owned(),
                };
                let dash = |v: f64| {
                    if undefined {
                        "—".to_owned()
                    } else {
                        format!("{v:.2}")
                    }
                };
                let label = if f.name == f.method.name() {
                    f.method.name().to_owned()
                } else {
                    format!("{} ({})", f.name, f.method.name())
                };
                let mut notes = Vec::new();
                if f.predicted_positives == 0 {
                    notes.push("predicts nothing".to_owned());
                } else if f.predicted_positives as f64 >= 0.5 * f.test_poses as f64 {
                    notes.push(format!(
                        "predicts {:.0} % of all poses positive",
                        100.0 * f.predicted_positives as f64 / f.test_poses.max(1) as f64
                    ));
                }
                if f.test_positives == 0 {
                    notes.push(format!(
                        "no positives in this source: F1 undefined; {} false positives",
                        f.test.fp
                    ));
                }
                if !f.flags.is_empty() {
                    notes.push(format!("degenerate model: {}", f.flags.join("; ")));
                }
                rows_out.push(vec![
                    a.name().to_owned(),
                    label,
                    rule_label(f.rule).to_owned(),
                    if f.predicted_positives == 0 {
                        "—".to_owned()
                    } else {
                        format!("{:.2}", f.test.precision)
                    },
                    dash(f.test.recall),
                    format!("{f1}{ci}"),
                    dash(f.average_precision),
                    at(ThresholdRule::Zero),
                    at(ThresholdRule::ValidationF1),
                    kfold(f),
                    format!("{} / {}", f.predicted_positives, f.test_positives),
                    notes.join("; "),
                ]);
            }
        }
        s.text(format!("Table 3 on {}: {}.", h.source, h.scenes.join(", ")));
        s.table(&header, rows_out);
    }
    Some(s)
}

/// The precision–recall curves, one figure per affordance (mean over test folds).
fn pr_curves(ev: &Evaluation) -> Section {
    let mut s = Section::new("Precision–recall curves");
    for a in &ev.affordances {
        let mut series = Vec::new();
        for (name, _) in &ev.runs {
            let curves: Vec<Vec<f64>> = ev
                .folds
                .iter()
                .filter(|f| f.affordance == *a && f.name == *name)
                .map(|f| interpolated(&f.pr_curve, 50))
                .collect();
            if curves.is_empty() {
                continue;
            }
            let pts = (0..50)
                .map(|k| {
                    (
                        k as f64 / 49.0,
                        curves.iter().map(|c| c[k]).sum::<f64>() / curves.len() as f64,
                    )
                })
                .collect();
            series.push(Series {
                label: name.clone(),
                points: pts,
            });
        }
        let svg = unit_line_chart(
            &format!("{}: precision–recall (test folds, mean)", a.name()),
            "recall",
            "precision",
            &series,
        );
        s.figure(
            format!("pr_{}.svg", a.name()),
            format!("PR curves, {}", a.name()),
            svg,
        );
    }
    s
}

/// The selected hyper-parameters of every fold and operating point, and the split's
/// settings.
fn hyper_parameter_table(inp: &Inputs) -> Section {
    let (ev, split) = (&inp.ev, &inp.split);
    let hp_rows: Vec<Vec<String>> = ev
        .folds
        .iter()
        .flat_map(|f| {
            f.points.iter().map(move |p| {
                let h: Vec<String> = p.hyper.iter().map(|(k, v)| format!("{k} = {v}")).collect();
                vec![
                    f.name.clone(),
                    f.affordance.name().to_owned(),
                    f.fold.to_string(),
                    rule_label(p.rule).to_owned(),
                    format!("{:.4}", p.threshold),
                    h.join(", "),
                    p.at_grid_edge.join(", "),
                ]
            })
        })
        .collect();
    let mut s = Section::new("Selected hyper-parameters");
    s.table(
        &[
            "stage",
            "affordance",
            "fold",
            "point",
            "threshold",
            "hyper-parameters",
            "at a grid edge",
        ],
        hp_rows,
    );
    s.text(format!(
        "Split: k = {}, seed {}, validation fraction {}, position tolerance {} m.",
        split.params.k,
        split.params.seed,
        split.params.validation_fraction,
        split.params.position_tol_m
    ));
    s
}

/// Where the rest of the run's record is.
fn provenance_section() -> Section {
    let mut s = Section::new("Provenance");
    s.text(
        "Timings: [timings.md](timings.md); stage keys, versions and the pipeline file: \
         [provenance.json](provenance.json) (written where the report is exported).",
    );
    s
}

/// One object_search stage's rooms: each room's output directory and its `search.json`.
struct SearchSet<'a> {
    dirs: &'a BTreeMap<String, std::path::PathBuf>,
    json: BTreeMap<String, serde_json::Value>,
}

impl<'a> SearchSet<'a> {
    /// Read every room's `search.json` under `dirs`.
    fn read(dirs: &'a BTreeMap<String, std::path::PathBuf>) -> Result<Self, StageError> {
        let mut json = BTreeMap::new();
        for (room, dir) in dirs {
            let jp = dir.join("search.json");
            let text = std::fs::read_to_string(&jp).map_err(|e| StageError::io("read", &jp, e))?;
            let v: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| StageError::invalid_input(&jp, e.to_string()))?;
            json.insert(room.clone(), v);
        }
        Ok(Self { dirs, json })
    }
}

/// The second paper's object search: Table I over the rooms, the figures of the room with
/// the most monitors.
fn search_section(
    search: Option<&SearchSet<'_>>,
    beside: Option<&SearchSet<'_>>,
) -> Result<Option<Section>, StageError> {
    let Some(first) = search else {
        return Ok(None);
    };
    let mut s = Section::new("Affordance-driven object search (second paper, Table I)");
    // Each search set with what drove it (its maps' method and how scores became
    // likelihoods).
    let sets: Vec<(String, &BTreeMap<String, serde_json::Value>)> = std::iter::once(first)
        .chain(beside)
        .map(|set| {
            let drivers: std::collections::BTreeSet<String> =
                set.json.values().map(search_driver).collect();
            (
                drivers.into_iter().collect::<Vec<_>>().join(", "),
                &set.json,
            )
        })
        .collect();
    let primary = sets[0].0.clone();
    let mut intro = format!(
        "Per room: monitors in the room, snaps, snaps holding a monitor, monitors found by the \
         simulated detector, its precision and recall, and the tour length — for the \
         affordance-driven plan and a lawn-mower sweep with the same number of snaps. The plan \
         is driven by the {primary}."
    );
    if let Some((other, _)) = sets.get(1) {
        let _ = write!(
            intro,
            " Beside it, the same search driven by the {other} (and its own sweep, with that \
             plan's number of snaps)."
        );
    }
    intro.push_str(" The figures show the room with the most monitors, for the first.");
    s.text(intro);
    let mut rows = Vec::new();
    let mut totals: Vec<(String, [f64; 5])> = Vec::new();
    let mut best_room: Option<(u64, String)> = None;
    for (set, (_, by_room)) in sets.iter().enumerate() {
        for (room, v) in *by_room {
            for (key, label) in [
                ("affordance_search", "affordance"),
                ("baseline_sweep", "sweep"),
            ] {
                let t = &v[key]["table"];
                if t.is_null() {
                    continue;
                }
                let label = if sets.len() > 1 {
                    format!("{label}, {}", short_driver(v))
                } else {
                    label.to_owned()
                };
                let g = |k: &str| t[k].as_f64().unwrap_or(0.0);
                let precision = t["precision"]
                    .as_f64()
                    .map_or("—".to_owned(), |p| format!("{p:.2}"));
                rows.push(vec![
                    room.clone(),
                    g("monitors_in_room").to_string(),
                    label.clone(),
                    g("snaps").to_string(),
                    g("snaps_with_monitor").to_string(),
                    g("monitors_found").to_string(),
                    precision,
                    format!("{:.2}", g("recall")),
                    format!("{:.1}", g("path_m")),
                ]);
                let k = match totals.iter().position(|(l, _)| *l == label) {
                    Some(k) => k,
                    None => {
                        totals.push((label.clone(), [0.0; 5]));
                        totals.len() - 1
                    }
                };
                for (i, k2) in [
                    "monitors_in_room",
                    "snaps",
                    "snaps_with_monitor",
                    "monitors_found",
                    "path_m",
                ]
                .iter()
                .enumerate()
                {
                    totals[k].1[i] += g(k2);
                }
                let m = g("monitors_in_room") as u64;
                if set == 0
                    && key == "affordance_search"
                    && best_room.as_ref().is_none_or(|b| m > b.0)
                {
                    best_room = Some((m, room.clone()));
                }
            }
        }
    }
    for (label, t) in &totals {
        let recall = if t[0] > 0.0 { t[3] / t[0] } else { 0.0 };
        rows.push(vec![
            "**all rooms**".to_owned(),
            t[0].to_string(),
            label.clone(),
            t[1].to_string(),
            t[2].to_string(),
            t[3].to_string(),
            "—".to_owned(),
            format!("{recall:.2}"),
            format!("{:.1}", t[4]),
        ]);
    }
    s.table_aligned(
        &[
            "room",
            "monitors",
            "plan",
            "snaps",
            "snaps with a monitor",
            "monitors found",
            "precision",
            "recall",
            "path (m)",
        ],
        &[false, true, false, true, true, true, true, true, true],
        rows,
    );
    if let Some((_, room)) = best_room {
        for (f, what) in [
            ("likelihood.svg", "affordance probability (Fig. 4)"),
            (
                "plan.svg",
                "viewpoints, view directions and tour (Figs. 5–7)",
            ),
            ("baseline.svg", "the lawn-mower baseline"),
        ] {
            let fp = first.dirs[&room].join(f);
            let svg = std::fs::read_to_string(&fp).map_err(|e| StageError::io("read", &fp, e))?;
            s.figure(format!("search_{f}"), format!("{room}: {what}"), svg);
        }
    }
    Ok(Some(s))
}

/// What drove a search (its `search.json`): the map's method and how its scores became
/// likelihoods — for the Gaussian model read as a log-likelihood, the second paper's eq. 7.
fn search_driver(v: &serde_json::Value) -> String {
    let method = v["method"].as_str().unwrap_or("?");
    match (method, v["likelihood"].as_str()) {
        _ if is_eq7(v) => "Gaussian model's likelihood map (the second paper's eq. 7, exp of its \
             log-likelihood over the room's best)"
            .to_owned(),
        (m, Some("calibrated")) => format!("{m} model's Platt-calibrated probability map"),
        (m, Some("sigmoid")) => format!("{m} model's scores through a logistic"),
        (m, Some("exp")) => format!("{m} model's scores read as log-likelihoods"),
        (m, _) => format!("{m} model's map"),
    }
}

/// Whether a search read the Gaussian model's log-likelihood as a likelihood: eq. 7.
fn is_eq7(v: &serde_json::Value) -> bool {
    v["method"].as_str() == Some("gaussian") && v["likelihood"].as_str() == Some("exp")
}

/// A search's driver in a few words, for the plan column.
fn short_driver(v: &serde_json::Value) -> String {
    let method = v["method"].as_str().unwrap_or("?");
    if is_eq7(v) {
        "eq. 7 (gaussian)".to_owned()
    } else {
        method.to_owned()
    }
}

/// The 3-D view of skeletons at `poses` ((x, y, z, θ) in the grid's aligned frame, and whether
/// each detection is right) on the room's cloud: its points below 2.2 m (no ceiling), evenly
/// subsampled to about 12 k, in the map frame.
fn cloud_view(
    cloud: &crate::core::formats::cloud::SceneCloud,
    g: &Grid,
    gp: &Path,
    skel: &Skeleton,
    poses: &[([f64; 4], bool)],
    title: String,
) -> Result<String, StageError> {
    let map_from_grid = g
        .aligned_from_map()
        .try_inverse()
        .ok_or_else(|| StageError::invalid_input(gp, "the grid's aligned_from_map is singular"))?;
    let to_map = |p: [f64; 3]| {
        let q = map_from_grid * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
        [q[0], q[1], q[2]]
    };
    let keep: Vec<usize> = (0..cloud.len()).filter(|&i| cloud.z[i] < 2.2).collect();
    let step = (keep.len() / 12_000).max(1);
    let points = keep
        .iter()
        .step_by(step)
        .map(|&i| [cloud.x[i], cloud.y[i], cloud.z[i]])
        .collect();
    let skeletons = poses
        .iter()
        .map(|(p, ok)| (crate::core::skeleton::place(skel, *p).map(to_map), *ok))
        .collect();
    Ok(crate::core::svg::view3d(&crate::core::svg::View3d {
        title,
        points,
        skeletons,
        bones: crate::core::skeleton::BONES.to_vec(),
    }))
}

/// The skeleton `a`'s features placed, as the evaluation recorded it (the built-in one for an
/// evaluation that records none).
///
/// # Errors
/// When it has neither.
fn skeleton_of(ev: &Evaluation, a: Affordance) -> Result<Skeleton, StageError> {
    match ev.skeletons.get(&a) {
        Some(v) => crate::core::skeleton::parse(&v.to_string())
            .map_err(|e| StageError::Failed(format!("the evaluation's {a} skeleton: {e}"))),
        None => crate::core::skeleton::builtin(a).ok_or_else(|| {
            StageError::Failed(format!(
                "the evaluation records no skeleton for {a}, which is not built in: rerun evaluate"
            ))
        }),
    }
}

/// The protocol's skeleton line: the built-in prototypes, and the affordances whose skeleton
/// came from the pipeline's skeleton files.
/// The affordances whose skeleton is not affmap's built-in prototype (the pipeline's skeleton
/// files).
fn given_skeletons(ev: &Evaluation) -> Vec<&'static str> {
    ev.affordances
        .iter()
        .filter(|a| {
            let shipped = crate::core::skeleton::shipped_text(**a)
                .and_then(|t| serde_json::from_str::<serde_json::Value>(t).ok());
            match (ev.skeletons.get(a), shipped) {
                (Some(v), Some(s)) => *v != s,
                (Some(_), None) => true,
                (None, _) => false,
            }
        })
        .map(|a| a.name())
        .collect()
}

fn skeletons_item(ev: &Evaluation) -> String {
    let given = given_skeletons(ev);
    let builtin = "**Skeletons**: affmap's built-in 15-joint prototypes (`data/skeletons/*.json`), one per affordance, in CAD-60's joint order — **a departure**: the paper derives its prototypes from CAD-60 recordings; these are hand-built from adult anthropometry (about 1.75 m stature) and posed like the paper's Fig. 3, because the recordings could not be obtained (`data/skeletons/README.md`). `affmap skeletons` derives prototypes from CAD-60 recordings where a user has them.";
    if given.is_empty() {
        builtin.to_owned()
    } else {
        format!(
            "{builtin} From the pipeline's skeleton files (featurise's `skeletons` input): {}.",
            given.join(", ")
        )
    }
}

/// What the run did, setting by setting, for the departures table: the evaluation's record of
/// the features and models, the grids' metadata, the split's scenes and what drove the
/// searches.
fn run_settings(
    inp: &Inputs,
    synthetic: bool,
    search: Option<&SearchSet<'_>>,
) -> Result<super::departures::RunSettings, StageError> {
    let mut s = super::departures::RunSettings::from_evaluation(&inp.ev);
    s.synthetic = synthetic;
    s.fold_scenes = inp.split.fold_scenes().len();
    s.held_out = inp
        .split
        .held_out
        .iter()
        .map(|h| (h.source.clone(), h.scenes.len()))
        .collect();
    s.builtin_skeletons = !inp.ev.skeletons.is_empty() && given_skeletons(&inp.ev).is_empty();
    for gp in inp.grids.values() {
        let m = Grid::read_meta(&crate::core::formats::grid::grid_file(gp))?;
        if !s.voxel_m.contains(&m.voxel_size_m) {
            s.voxel_m.push(m.voxel_size_m);
        }
        if !s.min_points.contains(&m.min_points_per_voxel) {
            s.min_points.push(m.min_points_per_voxel);
        }
        if !s.dt_source.contains(&m.dt_source) {
            s.dt_source.push(m.dt_source);
        }
    }
    for v in search.into_iter().flat_map(|set| set.json.values()) {
        let driver = (v["method"].as_str().unwrap_or("?").to_owned(), is_eq7(v));
        if !s.search.contains(&driver) {
            s.search.push(driver);
        }
    }
    Ok(s)
}

/// What each method optimises, as the report's protocol section states it.
fn formulation(m: Method, fm: crate::learn::methods::Formulation, by_iterate: bool) -> String {
    let s = match m {
        Method::SsvmF1 => {
            return format!(
                "{}, margin rescaling, F1 loss, Ψ normalised by n₊, {} features {}; solved to \
                 its cutting-plane gap ε at each C (OCAS-style line search, warm-started over \
                 the C grid); {}. The paper: the same loss and Ψ (eq. 5, without 1/n₊), one \
                 slack per scene (eq. 6), SVM-perf's solver, the iterate best on validation \
                 (section IV).",
                match fm.slack {
                    crate::learn::ssvm::Slack::Pooled => {
                        "1-slack structural SVM (one slack, the F1 loss of all training poses pooled)"
                    }
                    crate::learn::ssvm::Slack::PerScene => {
                        "structural SVM with one slack per training scene as in the paper's eq. 6 \
                         (the mean of the scenes' F1 losses; solved in its equivalent 1-slack form)"
                    }
                },
                if fm.standardise {
                    "standardised"
                } else {
                    "raw"
                },
                if fm.bias {
                    "with a bias feature"
                } else {
                    "without a bias feature"
                },
                if by_iterate {
                    "the model is the iterate best on validation F1 among every cutting-plane \
                     iterate of every C (`iterate = \"validation_best\"`, the paper's section \
                     IV; its C and iteration in the hyper-parameter table, the converged \
                     optimum beside it in \"S-SVM: selected iterate and converged optimum\")"
                } else {
                    "the model is the solution at the selected C, the converged optimum (the \
                     paper keeps the iterate best on validation: `iterate = \"validation_best\"`)"
                },
            );
        }
        Method::LinearSvmTuned => "L2-regularised hinge-loss SVM, one cost C",
        Method::RandomUndersampling => "SVM on all positives and r·n₊ random negatives",
        Method::FocusedResampling => {
            "SVM on all positives and the r·n₊ negatives an initial SVM scores highest"
        }
        Method::ZSvm => "SVM, then the positive support vectors' weight scaled by z",
        Method::DifferentCost => "SVM with C₊ / C₋ = n₋ / n₊",
        Method::Gaussian => {
            "per-joint Gaussian likelihood of distances on positives × collision probability \
             (the object-search paper's eqs. 6–7); no training beyond the fit"
        }
        Method::LogisticRegression => {
            "L2-regularised logistic regression (truncated Newton), one cost C: the plug-in \
             route to F1 (a probability estimate, thresholded where validation F1 is best; \
             Koyejo et al. 2014, Narasimhan et al. 2014). Not in the papers"
        }
        Method::GradientBoosting => {
            "gradient-boosted trees (forust-ml: histogram boosting, logistic loss; raw \
             features), the score its log-odds: a nonlinear reference for what the same \
             features allow a learner. Rotated selection keeps the mean log-odds of the \
             rotation ensembles. Not in the papers"
        }
    };
    s.to_owned()
}

/// "Protocol and deviations from the papers": what the numbers above were measured on and how
/// that differs from the papers' own settings.
fn protocol_section(
    ev: &Evaluation,
    split: &crate::core::formats::split::SplitFile,
    synthetic: bool,
    run: &super::departures::RunSettings,
) -> Section {
    let poses: u64 = split
        .scenes
        .values()
        .flat_map(|m| m.values().map(|v| v[0]))
        .sum();
    // The folds' scenes; a held-out source's are named after them.
    let in_folds = split.fold_scenes().len();
    let mut data = if synthetic {
        format!(
            "{in_folds} synthetic rooms from affmap's generator (`synth_scenes`: furniture placed \
             by rule, scanned by a simulated depth camera into MCAP, labels from the furniture's \
             known seats and work surfaces), not real scans, in the folds"
        )
    } else {
        format!(
            "{in_folds} scenes from the pipeline's `[dataset] scenes` in the folds, labels from \
             its label files"
        )
    };
    for h in &split.held_out {
        let _ = write!(
            data,
            "; source `{}` ({} scenes, labels from its own label files) held out as a test set, \
             never trained or selected on",
            h.source,
            h.scenes.len()
        );
    }
    let items = [
        format!("**Data**: {data}. The paper: real 3-D scans of indoor rooms, every conceivable location labelled by hand."),
        skeletons_item(ev),
        format!(
            "**Pose grid and features**: {poses} poses over all affordances, {} features per pose. \
             The paper: 63 headings × 0.1 rad, every voxel column, z ± 1 level, distance, collision \
             and the 1 m normal cube of 10 cm cells — 3 030 features, 1.89 M poses per 10 m room.",
            ev.features
        ),
        format!(
            "**Labels**: a pose is positive if its torso lies in a labelled box widened by {} m \
             on each side and its heading in the box's own θ range{}. Folds: k = {} grouped by \
             scene and stratified.",
            split.params.position_tol_m,
            if split.params.theta_tol_rad > 0.0 {
                format!(" widened by {:.3} rad", split.params.theta_tol_rad)
            } else {
                String::new()
            },
            split.params.k
        ),
        selection_item(ev),
        "**Thresholds**: every method is reported at both operating points (the paper's score > 0, and the validation-tuned threshold), each with its own validation-selected hyper-parameters; the primary point is the method's `threshold` rule.".to_owned(),
        "**Statistics**: sample standard deviation over folds (n − 1); 95 % bootstrap intervals over test rooms of the pooled F1.".to_owned(),
        "**Paper figures** (Table 3 columns \"paper\"): measured on the paper's own dataset and protocol, not on these data; they are a reference, not a comparison under the same conditions.".to_owned(),
    ];
    let mut s = Section::new("Protocol and deviations from the papers");
    s.text("Every setting that decides the numbers, as this run's artefacts record it (the voxel grids, the feature shards, the models, the searches), against the papers' own; **departs** where it differs, \"—\" where the papers do not say.");
    let rows = super::departures::departures(run)
        .into_iter()
        .map(|d| {
            vec![
                d.setting.to_owned(),
                d.paper.to_owned(),
                d.here,
                match d.departs {
                    Some(true) => "**departs**".to_owned(),
                    Some(false) => "as the paper".to_owned(),
                    None => "—".to_owned(),
                },
            ]
        })
        .collect();
    s.table(&["setting", "the papers", "this run", ""], rows);
    s.blocks.push(Block::List {
        items: Vec::from(items),
    });
    let rows: Vec<Vec<String>> = ev
        .runs
        .iter()
        .map(|(name, m)| {
            let fr: Vec<_> = ev.folds.iter().filter(|f| f.name == *name).collect();
            let bad = fr.iter().filter(|f| !f.converged).count();
            let rule = fr.first().map_or("—", |f| rule_label(f.rule));
            let fm = fr.first().and_then(|f| f.formulation).unwrap_or_default();
            let by_iterate = fr.first().is_some_and(|f| f.iterate.is_some());
            let mut form = formulation(*m, fm, by_iterate);
            if !form.ends_with('.') {
                form.push('.');
            }
            if let Some(f) = fr.first() {
                let svm = matches!(
                    m,
                    Method::LinearSvmTuned
                        | Method::RandomUndersampling
                        | Method::FocusedResampling
                        | Method::ZSvm
                        | Method::DifferentCost
                );
                match &f.svm_solver {
                    Some(sv) => {
                        let _ = write!(
                            form,
                            " Solved by cutting planes in the primal to a certified relative \
                             duality gap of {}.",
                            sv.cutting_plane_gap
                        );
                    }
                    None if svm => {
                        let _ = write!(
                            form,
                            " Solved by dual coordinate descent (liblinear's algorithm) to its \
                             projected-gradient test or sweep cap, which do not bound the \
                             distance to the optimum."
                        );
                    }
                    None => {}
                }
                match &f.expand {
                    Some(e) => {
                        let _ = write!(
                            form,
                            " Features: each distance expanded into {} hat functions at knots \
                             {:?} m (learning-side), {} in all.",
                            e.distance_knots_m.len(),
                            e.distance_knots_m,
                            f.model_features
                        );
                    }
                    None if f.model_features > 0 => {
                        let _ = write!(form, " Features: the shards' {}.", f.model_features);
                    }
                    None => {}
                }
            }
            let mut solver = if bad == 0 {
                format!("all {} models converged", fr.len())
            } else {
                format!("**{bad} of {} models stopped at a cap**", fr.len())
            };
            if let Some(g) = gap_summary(&fr) {
                let _ = write!(solver, "; {g}");
            }
            vec![
                name.clone(),
                m.name().to_owned(),
                form,
                rule.to_owned(),
                solver,
            ]
        })
        .collect();
    s.table(
        &["stage", "method", "formulation", "primary point", "solver"],
        rows,
    );
    s
}

/// The certified relative duality gaps of a linear SVM baseline's fits, as a table cell: the
/// largest among the fits behind each fold's primary model, and the median and largest over
/// every fit of the grid. `None` for methods without one (the S-SVM reports its own gap).
fn gap_summary(fr: &[&crate::learn::evaluation::FoldResult]) -> Option<String> {
    use crate::learn::methods::{Candidate, grid_key};
    let fits = |c: &Candidate| -> Vec<f64> {
        if c.rotations.is_empty() {
            c.duality_gap.into_iter().collect()
        } else {
            c.rotations.iter().filter_map(|r| r.duality_gap).collect()
        }
    };
    // A fit is named by its hyper-parameters less the Z-SVM's z, which shifts one fit after
    // training (its candidates at one C share that fit).
    let fit_key = |h: &BTreeMap<String, f64>| {
        let mut k = grid_key(h);
        k.remove("z");
        k
    };
    let mut all: Vec<f64> = Vec::new();
    let mut chosen: Vec<f64> = Vec::new();
    for f in fr {
        let key = fit_key(&f.hyper);
        let mut seen = Vec::new();
        for c in &f.candidates {
            let k = fit_key(&c.hyper);
            if seen.contains(&k) {
                continue;
            }
            let g = fits(c);
            if k == key {
                chosen.extend(&g);
            }
            all.extend(g);
            seen.push(k);
        }
        chosen.extend(f.refits.iter().filter_map(|r| r.duality_gap));
        all.extend(f.refits.iter().filter_map(|r| r.duality_gap));
    }
    if all.is_empty() {
        return None;
    }
    all.sort_by(f64::total_cmp);
    let pct = |g: f64| {
        if g < 1e-4 {
            format!("{:.1e} %", 100.0 * g)
        } else {
            format!("{:.2} %", 100.0 * g)
        }
    };
    let median = all[all.len() / 2];
    let worst = all[all.len() - 1];
    let sel = chosen.iter().copied().fold(0.0, f64::max);
    Some(format!(
        "certified within {} of the optimum (largest relative duality gap of the fits behind \
         the selected models; median {}, largest {} over all {} fits)",
        pct(sel),
        pct(median),
        pct(worst),
        all.len()
    ))
}

/// The label of a threshold rule in tables.
fn rule_label(r: ThresholdRule) -> &'static str {
    match r {
        ThresholdRule::Zero => "s > 0",
        ThresholdRule::ValidationF1 => "tuned",
    }
}

/// Detection-level scores: per stage and affordance at both operating points, and per test
/// room for each affordance's best stage at the tuned point. Empty for evaluations without
/// them.
fn detection_section(ev: &Evaluation) -> Option<Section> {
    let dm = ev.detection.as_ref()?;
    let intro = format!(
        "What a map user sees: in each test room, the poses scoring above the threshold after \
         greedy non-maximum suppression ({} m, at most {} per room, as the maps), matched \
         one-to-one to the room's labelled regions (each label box, as the poses it holds), best \
         score first, each to the nearest free region it is at: some pose of the region within \
         {} m and, at that pose, {} rad of heading. A second detection on a region already taken \
         is a false positive. Precision = matched / detections, recall = matched / regions; mean \
         ± sample std over folds, and F1 pooled over the test rooms with a 95 % bootstrap \
         interval over rooms. The last column is the pose-level pooled F1 of Table 3 at the same \
         point, for comparison. The paper reports pose-level scores only.",
        dm.nms_radius_m, dm.max_per_room, dm.position_tol_m, dm.heading_tol_rad
    );
    let header = [
        "affordance",
        "method",
        "regions",
        "detections @ tuned",
        "precision @ tuned",
        "recall @ tuned",
        "F1 @ tuned",
        "pooled F1 @ tuned [95 % CI]",
        "F1 @ s > 0",
        "pose-level pooled F1 @ tuned",
    ];
    let mut rows = Vec::new();
    let mut unreached = 0;
    for a in &ev.affordances {
        let sums: Vec<_> = ev.summary.iter().filter(|s| s.affordance == *a).collect();
        let at = |s: &crate::learn::evaluation::Summary, r: ThresholdRule| {
            s.points.iter().find(|p| p.rule == r).cloned()
        };
        let best = sums
            .iter()
            .filter_map(|s| {
                at(s, ThresholdRule::ValidationF1)?
                    .detection
                    .map(|d| d.f1.mean)
            })
            .fold(f64::NEG_INFINITY, f64::max);
        let mut aff_unreached = 0;
        for s in &sums {
            let Some(t) = at(s, ThresholdRule::ValidationF1) else {
                continue;
            };
            let Some(d) = &t.detection else {
                continue;
            };
            aff_unreached = aff_unreached.max(d.unreached_regions);
            let z = at(s, ThresholdRule::Zero)
                .and_then(|p| p.detection)
                .map_or("—".to_owned(), |d| ms(&d.f1));
            let label = if s.name == s.method.name() {
                s.method.name().to_owned()
            } else {
                format!("{} ({})", s.name, s.method.name())
            };
            let f1 = if d.f1.mean == best {
                format!("**{}**", ms(&d.f1))
            } else {
                ms(&d.f1)
            };
            rows.push(vec![
                a.name().to_owned(),
                label,
                d.regions.to_string(),
                d.detections.to_string(),
                ms(&d.precision),
                ms(&d.recall),
                f1,
                format!(
                    "{:.2} [{:.2}, {:.2}]",
                    d.pooled_f1, d.pooled_f1_ci[0], d.pooled_f1_ci[1]
                ),
                z,
                format!("{:.2}", t.pooled_f1),
            ]);
        }
        unreached += aff_unreached;
    }
    if rows.is_empty() {
        return None;
    }
    let mut s = Section::new("Detection-level scores");
    s.text(intro);
    s.table(&header, rows);
    if unreached > 0 {
        s.text(format!(
            "{unreached} label box(es) of the test rooms hold no pose of the grid (the grid is \
             coarser than the box); no detection can reach them, so they are left out of the \
             regions."
        ));
    }
    // Per room, for each affordance the stage with the best pooled detection F1 at the tuned
    // point (ties: the first wired).
    let mut rooms: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut heads: Vec<String> = Vec::new();
    let ratio = |a: u64, b: u64| {
        if b == 0 {
            "—".to_owned()
        } else {
            format!("{:.2}", a as f64 / b as f64)
        }
    };
    for (k, a) in ev.affordances.iter().enumerate() {
        let pooled = |name: &str| {
            ev.summary
                .iter()
                .find(|s| s.name == name && s.affordance == *a)
                .and_then(|s| {
                    s.points
                        .iter()
                        .find(|p| p.rule == ThresholdRule::ValidationF1)
                })
                .and_then(|p| p.detection.as_ref())
                .map(|d| d.pooled_f1)
        };
        let mut best: Option<(&str, f64)> = None;
        for (name, _) in &ev.runs {
            if let Some(f) = pooled(name)
                && best.is_none_or(|b| f > b.1)
            {
                best = Some((name, f));
            }
        }
        let Some((stage, _)) = best else {
            heads.push(a.name().to_owned());
            continue;
        };
        heads.push(format!("{} ({stage})", a.name()));
        for f in ev
            .folds
            .iter()
            .filter(|f| f.name == stage && f.affordance == *a)
        {
            let Some(d) = f
                .points
                .iter()
                .find(|p| p.rule == ThresholdRule::ValidationF1)
                .and_then(|p| p.detection.as_ref())
            else {
                continue;
            };
            for c in &d.scenes {
                let cells = rooms
                    .entry(c.scene.clone())
                    .or_insert_with(|| vec!["—".to_owned(); ev.affordances.len()]);
                cells[k] = if c.tp + c.fn_ == 0 && c.tp + c.fp == 0 {
                    "no region, no detection".to_owned()
                } else {
                    format!(
                        "{}/{} regions, {} detections: P {}, R {}, F1 {}",
                        c.tp,
                        c.tp + c.fn_,
                        c.tp + c.fp,
                        ratio(c.tp, c.tp + c.fp),
                        ratio(c.tp, c.tp + c.fn_),
                        ratio(2 * c.tp, 2 * c.tp + c.fp + c.fn_)
                    )
                };
            }
        }
    }
    if !rooms.is_empty() {
        s.text(
            "Per test room, for each affordance the stage with the highest pooled detection F1 \
             at the tuned point (named in the column): matched / regions, detections, and the \
             room's detection-level P, R, F1 (— where undefined).",
        );
        let mut h = vec!["room"];
        h.extend(heads.iter().map(String::as_str));
        let rows: Vec<Vec<String>> = rooms
            .into_iter()
            .map(|(r, mut c)| {
                c.insert(0, r);
                c
            })
            .collect();
        s.table(&h, rows);
    }
    Some(s)
}

/// Every S-SVM stage against every other stage, per affordance, at the validation-tuned
/// point (the one rule every method has): the pooled-F1 difference on the same test rooms with
/// a paired bootstrap interval, and the folds the S-SVM wins.
fn paired_section(ev: &Evaluation) -> Option<Section> {
    let tuned = |name: &str, a: Affordance| -> Vec<(u32, f64, Vec<SceneCounts>)> {
        ev.folds
            .iter()
            .filter(|f| f.name == name && f.affordance == a)
            .filter_map(|f| {
                let p = f
                    .points
                    .iter()
                    .find(|p| p.rule == ThresholdRule::ValidationF1)?;
                Some((f.fold, p.test.f1, p.scenes.clone()))
            })
            .collect()
    };
    let mut rows = Vec::new();
    for (s, _) in ev.runs.iter().filter(|(_, m)| *m == Method::SsvmF1) {
        for (o, _) in ev.runs.iter().filter(|(o, _)| o != s) {
            let mut row = vec![s.clone(), o.clone()];
            for a in &ev.affordances {
                let (fs, fo) = (tuned(s, *a), tuned(o, *a));
                let scenes = |v: &[(u32, f64, Vec<SceneCounts>)]| -> Vec<SceneCounts> {
                    v.iter().flat_map(|x| x.2.iter().cloned()).collect()
                };
                let wins = fs
                    .iter()
                    .filter(|(k, f1, _)| fo.iter().any(|(ko, g, _)| ko == k && f1 > g))
                    .count();
                row.push(match paired_f1(&scenes(&fs), &scenes(&fo)) {
                    Some(p) => {
                        let cell = format!(
                            "{:+.2} [{:+.2}, {:+.2}], {wins}/{} folds",
                            p.delta,
                            p.ci[0],
                            p.ci[1],
                            fs.len()
                        );
                        if p.ci[0] > 0.0 || p.ci[1] < 0.0 {
                            format!("**{cell}**")
                        } else {
                            cell
                        }
                    }
                    None => "—".to_owned(),
                });
            }
            rows.push(row);
        }
    }
    if rows.is_empty() {
        return None;
    }
    let mut s = Section::new("Paired comparison with the S-SVM");
    s.text(
        "Each S-SVM stage against every other stage at the validation-tuned operating point \
         (both with their own validation-selected hyper-parameters): the pooled test F1 of the \
         S-SVM minus the other's, on the same test rooms, with a 95 % paired bootstrap interval \
         (both models resampled with the same rooms, 2 000 resamples), and the folds in which \
         the S-SVM's test F1 is higher. In bold where the interval excludes 0. With few rooms \
         per fold the interval is wide; it is not corrected for the many comparisons.",
    );
    let mut header = vec!["S-SVM stage", "against"];
    header.extend(ev.affordances.iter().map(|a| a.name()));
    s.table(&header, rows);
    Some(s)
}

/// The protocol's line on how every choice (C, ratios, z, thresholds) was made, per train stage.
fn selection_item(ev: &Evaluation) -> String {
    use crate::learn::methods::Selection;
    let mut rotated = Vec::new();
    let mut holdout = Vec::new();
    for (name, _) in &ev.runs {
        let Some(f) = ev.folds.iter().find(|f| f.name == *name) else {
            continue;
        };
        match f.selection {
            Selection::Rotated => {
                rotated.push(format!("{name} ({} rotations)", f.rotation_groups.len()))
            }
            Selection::Holdout => holdout.push(name.clone()),
        }
    }
    let mut parts = Vec::new();
    if !rotated.is_empty() {
        parts.push(format!(
            "rotated validation for {}: each fold's training scenes dealt into groups stratified \
             by positives, each group scored by the candidates trained on the others, every \
             choice made on the scores pooled over all groups; the model of a linear method is the \
             mean of the selected candidate's rotation models (one linear model, which keeps the \
             pooled threshold), the Gaussian model is refitted on all of the fold's training \
             scenes",
            rotated.join(", ")
        ));
    }
    if !holdout.is_empty() {
        parts.push(format!(
            "the split's validation scenes held out of each fold's training scenes for {}",
            holdout.join(", ")
        ));
    }
    format!(
        "**Selection** of C, ratios, z and thresholds, on validation F1: {}.",
        parts.join("; ")
    )
}

/// The report's first screen: per affordance the best method on the folds' test rooms with
/// its pooled F1 and interval, the best of the papers' S-SVM stages beside it and the paper's
/// own figure, and the best method on each held-out source; then `map`, one map figure.
fn headline_section(ev: &Evaluation, map: Option<Block>) -> Section {
    let mut s = Section::new("Headline");
    // A stage's primary point over its folds.
    let primary = |x: &crate::learn::evaluation::Summary| {
        let rule = ev
            .folds
            .iter()
            .find(|f| f.name == x.name && f.affordance == x.affordance)
            .map(|f| f.rule)?;
        x.points.iter().find(|p| p.rule == rule).cloned()
    };
    let cell = |x: &crate::learn::evaluation::Summary| {
        primary(x).map_or("—".to_owned(), |p| {
            format!(
                "{:.2} [{:.2}, {:.2}]",
                p.pooled_f1, p.pooled_f1_ci[0], p.pooled_f1_ci[1]
            )
        })
    };
    let f1 = |x: &crate::learn::evaluation::Summary| primary(x).map_or(-1.0, |p| p.pooled_f1);
    // The first of the best, in the order wired.
    fn best_of<'a>(
        rows: Vec<&'a crate::learn::evaluation::Summary>,
        f1: &dyn Fn(&crate::learn::evaluation::Summary) -> f64,
    ) -> Option<&'a crate::learn::evaluation::Summary> {
        rows.into_iter()
            .reduce(|a, b| if f1(b) > f1(a) { b } else { a })
    }
    let mut header = vec![
        "affordance".to_owned(),
        "best method".to_owned(),
        "its F1 [95 % CI]".to_owned(),
        "best S-SVM stage".to_owned(),
        "its F1 [95 % CI]".to_owned(),
        "the paper's S-SVM".to_owned(),
    ];
    for h in &ev.held_out {
        header.push(format!("best on {}", h.source));
    }
    let mut rows = Vec::new();
    for a in &ev.affordances {
        let of_a: Vec<_> = ev.summary.iter().filter(|x| x.affordance == *a).collect();
        let Some(best) = best_of(of_a.clone(), &f1) else {
            continue;
        };
        let ssvm = best_of(
            of_a.into_iter()
                .filter(|x| x.method == Method::SsvmF1)
                .collect(),
            &f1,
        );
        let paper = PAPER_TABLE3
            .iter()
            .find(|p| p.0 == *a && p.1 == Method::SsvmF1)
            .map_or("—".to_owned(), |p| format!("{:.2}", p.4));
        let mut row = vec![
            a.name().to_owned(),
            format!("{} ({})", best.name, best.method.name()),
            format!("**{}**", cell(best)),
            ssvm.map_or("—".to_owned(), |x| x.name.clone()),
            ssvm.map_or("—".to_owned(), cell),
            paper,
        ];
        for h in &ev.held_out {
            let results: Vec<_> = h
                .results
                .iter()
                .filter(|f| f.affordance == *a && f.test_positives > 0)
                .collect();
            row.push(
                results
                    .into_iter()
                    .reduce(|x, y| if y.test.f1 > x.test.f1 { y } else { x })
                    .map_or("— (no positives)".to_owned(), |f| {
                        format!("{} {:.2}", f.name, f.test.f1)
                    }),
            );
        }
        rows.push(row);
    }
    s.text(
        "Pooled test F1 at each method's primary operating point over the folds' test rooms, \
         with its 95 % room-bootstrap interval (Table 3 has every method, both operating points \
         and the per-fold figures); the paper's S-SVM figure is on its own real scans, a \
         reference, not the same data. A held-out source's column is the final models' F1 on \
         it (the section \"Held-out sources\").",
    );
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    s.table(&header, rows);
    if let Some(m) = map {
        s.blocks.push(m);
    }
    s
}

/// The S-SVM selecting its iterate on validation (`iterate = "validation_best"`): per stage,
/// affordance, fold and operating point the (C, iteration) chosen and its validation F1
/// beside the converged optimum's (the best C's solution), and the chosen model's test F1.
fn iterate_section(ev: &Evaluation) -> Option<Section> {
    let mut rows: Vec<Vec<String>> = Vec::new();
    for f in ev.folds.iter().filter(|f| f.iterate.is_some()) {
        for p in &f.points {
            let pick = |c: &crate::learn::methods::Candidate| match p.rule {
                ThresholdRule::Zero => c.validation_zero.f1,
                ThresholdRule::ValidationF1 => c.validation_tuned.f1,
            };
            let c_sel = p.hyper.get("c").copied();
            let sel = f
                .candidates
                .iter()
                .find(|c| c.hyper.get("c").copied() == c_sel);
            let Some(best) = sel.and_then(|c| c.iterates.as_ref()) else {
                continue;
            };
            let at = match p.rule {
                ThresholdRule::Zero => &best.zero,
                ThresholdRule::ValidationF1 => &best.tuned,
            };
            // The converged optimum: the C whose solution is best (ties: the first).
            let mut conv: Option<&crate::learn::methods::Candidate> = None;
            for c in &f.candidates {
                if conv.is_none_or(|b| pick(c) > pick(b)) {
                    conv = Some(c);
                }
            }
            let Some(conv) = conv else { continue };
            let last = best.scored.saturating_sub(1);
            rows.push(vec![
                f.name.clone(),
                f.affordance.name().to_owned(),
                f.fold.to_string(),
                rule_label(p.rule).to_owned(),
                format!("{}", c_sel.unwrap_or(f64::NAN)),
                if at.iteration == last {
                    format!("{} of {} (the solution)", at.iteration, last)
                } else {
                    format!("{} of {}", at.iteration, last)
                },
                format!("{:.2}", at.validation.f1),
                format!("{}", conv.hyper.get("c").copied().unwrap_or(f64::NAN)),
                format!("{:.2}", pick(conv)),
                format!("{:.2}", p.test.f1),
            ]);
        }
    }
    if rows.is_empty() {
        return None;
    }
    let mut s = Section::new("S-SVM: selected iterate and converged optimum");
    s.text("Stages with `iterate = \"validation_best\"` keep, as the S-SVM paper does (section IV), the cutting-plane iterate whose validation F1 is best: every iterate of every C is scored on validation, per operating point. \"iteration\" is the chosen one of the C's path (0: its start, the last: its solution; under rotated selection each rotation's iterate, a rotation that converged sooner staying at its solution, the model their mean). Beside it, the converged optimum this stage would have chosen without iterate selection: the C whose solution scores best on the same validation, and that F1. Test F1 is the selected model's (Table 3).");
    s.table(
        &[
            "stage",
            "affordance",
            "fold",
            "point",
            "C",
            "iteration",
            "val. F1",
            "converged: C",
            "converged: val. F1",
            "test F1",
        ],
        rows,
    );
    Some(s)
}

/// The S-SVM's solution per affordance, fold and C: whether it converged, its gap, ξ against
/// P(0) = C·R(0), and validation F1 at both operating points.
fn convergence_section(ev: &Evaluation) -> Option<Section> {
    let row = |f: &crate::learn::evaluation::FoldResult,
               fit: String,
               c: Option<f64>,
               st: &crate::learn::methods::SsvmStatus,
               val: [f64; 2]| {
        vec![
            f.name.clone(),
            f.affordance.name().to_owned(),
            f.fold.to_string(),
            fit,
            format!("{}", c.unwrap_or(f64::NAN)),
            match st.status {
                crate::learn::ssvm::Stop::Converged => "converged".to_owned(),
                crate::learn::ssvm::Stop::StoppedAtCap => "**stopped at cap**".to_owned(),
            },
            st.iterations.to_string(),
            format!("{:.1e}", st.gap),
            format!("{:.4}", st.slack),
            format!("{:.4}", st.primal),
            format!("{:.4}", st.primal_at_zero),
            format!("{:.3}", st.w_norm),
            format!("{:.2}", val[0]),
            format!("{:.2}", val[1]),
        ]
    };
    let mut rows: Vec<Vec<String>> = Vec::new();
    for f in &ev.folds {
        for c in &f.candidates {
            let cv = c.hyper.get("c").copied();
            if let Some(st) = &c.ssvm {
                rows.push(row(
                    f,
                    "holdout".into(),
                    cv,
                    st,
                    [c.validation_zero.f1, c.validation_tuned.f1],
                ));
            }
            let n = c.rotations.len();
            for (g, r) in c.rotations.iter().enumerate() {
                if let Some(st) = &r.ssvm {
                    rows.push(row(
                        f,
                        format!("rotation {}/{n}", g + 1),
                        cv,
                        st,
                        [r.validation_zero.f1, r.validation_tuned.f1],
                    ));
                }
            }
        }
    }
    if rows.is_empty() {
        return None;
    }
    let mut s = Section::new("S-SVM solutions");
    s.text("Each S-SVM model is the solution of its QP at each C of its grid, certified by the cutting-plane gap (P(w) − lower bound) / C ≤ ε in loss units, or marked \"stopped at cap\" with its gap. \"fit\": holdout (trained on the fold's training scenes less its validation scenes) or rotation g/R (rotated selection: trained without validation group g, validation F1 on that group; the model is the mean of the rotations' solutions at the selected C; a stage with `iterate = \"validation_best\"` keeps the validation-best iterate instead, in the next section). ξ = R(w) is the structural slack at the solution: an upper bound on the training F1 loss of the loss-augmented prediction; ξ ≥ 1 means the bound is vacuous (no better than w = 0, whose objective is P(0) = C). The selected C per fold and operating point is in the hyper-parameter table.");
    s.table(
        &[
            "stage",
            "affordance",
            "fold",
            "fit",
            "C",
            "status",
            "iterations",
            "gap",
            "ξ",
            "P(w)",
            "P(0)",
            "‖w‖",
            "val. F1 @ s > 0",
            "val. F1 @ tuned",
        ],
        rows,
    );
    Some(s)
}

/// (ix, iy) of a scene's positive poses from the split's `positives.parquet`.
fn positive_cells(
    split_dir: &Path,
    affordance: &str,
    scene: &str,
) -> Result<Vec<(u32, u32)>, StageError> {
    let p = split_dir.join("positives.parquet");
    let mut out = Vec::new();
    for b in crate::core::table::read_batches(&p)? {
        let bad = || StageError::invalid_input(&p, "unexpected column types");
        let a = b.column(0).as_string_opt::<i32>().ok_or_else(bad)?;
        let s = b.column(1).as_string_opt::<i32>().ok_or_else(bad)?;
        let ix = b
            .column(3)
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(bad)?;
        let iy = b
            .column(4)
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(bad)?;
        for i in 0..b.num_rows() {
            if a.value(i) == affordance && s.value(i) == scene && !a.is_null(i) {
                out.push((ix.value(i), iy.value(i)));
            }
        }
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::document::Block;

    /// One room's search.json (and its figures) under `dir`, driven by `method`'s map read
    /// through `likelihood`, its affordance plan finding `found` of 2 monitors.
    fn search_dir(dir: &Path, method: &str, likelihood: &str, found: u64) -> std::path::PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        let table = |found: u64| {
            serde_json::json!({ "monitors_in_room": 2, "snaps": 3, "snaps_with_monitor": found,
                "monitors_found": found, "precision": 1.0, "recall": found as f64 / 2.0,
                "path_m": 4.5 })
        };
        let v = serde_json::json!({ "method": method, "likelihood": likelihood,
            "affordance_search": { "table": table(found) },
            "baseline_sweep": { "table": table(0) } });
        std::fs::write(dir.join("search.json"), v.to_string()).unwrap();
        for f in ["likelihood.svg", "plan.svg", "baseline.svg"] {
            std::fs::write(dir.join(f), "<svg/>").unwrap();
        }
        dir.to_path_buf()
    }

    fn tables(s: &Section) -> Vec<&Vec<Vec<String>>> {
        s.blocks
            .iter()
            .filter_map(|b| match b {
                Block::Table { rows, .. } => Some(rows),
                _ => None,
            })
            .collect()
    }

    /// Table I says what drove each search: the Gaussian model's eq. 7 first, the learnt
    /// model's map beside it, each with its own rows and totals.
    #[test]
    fn table_i_names_the_map_that_drove_each_search() {
        let ws = tempfile::tempdir().unwrap();
        let primary = BTreeMap::from([(
            "room_000".to_owned(),
            search_dir(&ws.path().join("g"), "gaussian", "exp", 1),
        )]);
        let beside = BTreeMap::from([(
            "room_000".to_owned(),
            search_dir(&ws.path().join("b"), "gradient_boosting", "calibrated", 2),
        )]);
        let (primary, beside) = (
            SearchSet::read(&primary).unwrap(),
            SearchSet::read(&beside).unwrap(),
        );
        let s = search_section(Some(&primary), Some(&beside))
            .unwrap()
            .unwrap();
        let Some(Block::Text { text }) = s.blocks.first() else {
            panic!("an introduction")
        };
        assert!(
            text.contains(
                "driven by the Gaussian model's likelihood map (the second paper's eq. 7"
            ),
            "{text}"
        );
        assert!(text.contains("Beside it, the same search driven by the gradient_boosting model's Platt-calibrated probability map"), "{text}");
        let rows = tables(&s)[0];
        let plans: Vec<&str> = rows.iter().map(|r| r[2].as_str()).collect();
        assert_eq!(
            plans,
            [
                "affordance, eq. 7 (gaussian)",
                "sweep, eq. 7 (gaussian)",
                "affordance, gradient_boosting",
                "sweep, gradient_boosting",
                "affordance, eq. 7 (gaussian)",
                "sweep, eq. 7 (gaussian)",
                "affordance, gradient_boosting",
                "sweep, gradient_boosting",
            ]
        );
        // Totals per plan: monitors found 1 and 2, recall 0.50 and 1.00.
        assert_eq!((rows[4][5].as_str(), rows[4][7].as_str()), ("1", "0.50"));
        assert_eq!((rows[6][5].as_str(), rows[6][7].as_str()), ("2", "1.00"));
        // One search alone: plain plan names.
        let s = search_section(Some(&primary), None).unwrap().unwrap();
        let rows = tables(&s)[0];
        assert_eq!(rows[0][2], "affordance");
        assert_eq!(rows.len(), 4);
    }
}
