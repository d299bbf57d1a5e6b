//! Small, real stage kinds for exercising the engine end to end through a binary
//! (`affmap-testkit`), independent of the point-cloud stages.
//!
//! - `gen_scenes` (dataset-wide) writes N scene files of seeded pseudo-random integers as a
//!   scene set; listed scenes can be written corrupt to test failure containment.
//! - `scene_stats` (per-scene) parses a scene and writes its count, sum and scaled mean, summing
//!   in parallel in fixed chunks (so the bytes do not depend on the thread count).
//! - `aggregate` (dataset-wide) gathers every scene's stats into one total.
//! - `label_join` (dataset-wide) joins the stats with `scene,label` CSV label files.
//! - `summarise` (dataset-wide) reduces the joined table.

// Unused dependencies are kept out: a dependency the library no longer uses warns (and
// fails CI, which denies warnings). Test builds are exempt: they also link dev-dependencies.
#![cfg_attr(not(test), warn(unused_crate_dependencies))]

// The `affmap-e2e` binary's stage kinds; the library itself does not call them.
use stages as _;

use std::collections::BTreeMap;
use std::path::Path;

use pipeline::{Input, Mode, ParamError, Registry, RunSummary, Slot, Stage, StageCtx, StageError};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Every test kind.
pub fn registry() -> Registry {
    Registry::new()
        .with::<GenScenes>()
        .with::<SceneStats>()
        .with::<Aggregate>()
        .with::<LabelJoin>()
        .with::<Summarise>()
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), StageError> {
    std::fs::write(path, bytes).map_err(|e| StageError::io("write", path, e))
}

fn read(path: &Path) -> Result<String, StageError> {
    std::fs::read_to_string(path).map_err(|e| StageError::io("read", path, e))
}

/// `gen_scenes` params.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenScenesParams {
    /// Number of scenes, 1..=1000.
    pub count: u32,
    /// Seed.
    #[serde(default)]
    pub seed: u64,
    /// Values per scene.
    #[serde(default = "default_values")]
    pub values_per_scene: u32,
    /// Scene indices to write with a bad line.
    #[serde(default)]
    pub corrupt: Vec<u32>,
}
fn default_values() -> u32 {
    1000
}

/// Generates scenes.
pub struct GenScenes(GenScenesParams);

/// SplitMix64: a tiny seeded generator, enough for test data.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Stage for GenScenes {
    const KIND: &'static str = "gen_scenes";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::DatasetWide;
    type Params = GenScenesParams;
    fn from_params(p: GenScenesParams) -> Result<Self, ParamError> {
        ParamError::check_range("count", p.count, 1, 1000, "")?;
        Ok(Self(p))
    }
    fn inputs(&self) -> &'static [Slot] {
        &[]
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::scene_set("scenes", "one text file per scene")];
        O
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let dir = ctx.output_dir("scenes")?;
        ctx.progress().set_length(u64::from(self.0.count), "scenes");
        for i in 0..self.0.count {
            let mut st = self.0.seed ^ u64::from(i).wrapping_mul(0x1234_5678_9ABC_DEF1);
            let mut text = String::new();
            for _ in 0..self.0.values_per_scene {
                text.push_str(&(splitmix(&mut st) % 1000).to_string());
                text.push('\n');
            }
            if self.0.corrupt.contains(&i) {
                text.push_str("not-a-number\n");
            }
            write(&dir.join(format!("scene_{i:03}.txt")), text.as_bytes())?;
            ctx.progress().inc(1);
        }
        Ok(RunSummary::default().with_metric("scenes", self.0.count))
    }
}

/// `scene_stats` params.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneStatsParams {
    /// Multiplies the mean; must be > 0.
    #[serde(default = "one")]
    pub scale: f64,
    /// Sleep this long per scene (to test interruption).
    #[serde(default)]
    pub delay_ms: u64,
    /// Sleep this long in each of 8 parallel tasks: a job whose own work is parallel, to test
    /// how many jobs the engine runs at once (the manifest's `most_jobs_in_flight`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub nested_sleep_ms: u64,
    /// Fail the scene with this id from inside a parallel loop the way a stage does when the
    /// machine fails it ([`pipeline::IoAbort`]), to test how the engine reports it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub io_abort_scene: Option<String>,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// `scene_stats` jobs running in this process now, and the most seen at once.
static IN_FLIGHT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static MOST_IN_FLIGHT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Counts a running job for as long as it lives.
struct InFlight;

impl InFlight {
    fn enter() -> Self {
        use std::sync::atomic::Ordering::SeqCst;
        let now = IN_FLIGHT.fetch_add(1, SeqCst) + 1;
        MOST_IN_FLIGHT.fetch_max(now, SeqCst);
        Self
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        IN_FLIGHT.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    }
}
fn one() -> f64 {
    1.0
}

/// Per-scene statistics.
pub struct SceneStats(SceneStatsParams);

/// Output of `scene_stats`.
#[derive(Debug, Serialize, Deserialize)]
pub struct Stats {
    /// Scene id.
    pub scene: String,
    /// Number of values.
    pub count: u64,
    /// Their sum.
    pub sum: f64,
    /// `scale * sum / count`.
    pub scaled_mean: f64,
    /// The named source the scene comes from and its name there (none for the unnamed source).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<[String; 2]>,
}

impl Stage for SceneStats {
    const KIND: &'static str = "scene_stats";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::PerScene;
    type Params = SceneStatsParams;
    fn from_params(p: SceneStatsParams) -> Result<Self, ParamError> {
        ParamError::check_positive("scale", p.scale, "")?;
        Ok(Self(p))
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::per_scene("scene", "the scene's text file")];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::per_scene("stats", "stats.json")];
        O
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let _counted = InFlight::enter();
        let path = ctx.input("scene")?.path()?.to_path_buf();
        let text = read(&path)?;
        let lines: Vec<&str> = text.lines().collect();
        ctx.progress().set_length(lines.len() as u64, "values");
        let values: Vec<f64> = lines
            .iter()
            .enumerate()
            .map(|(i, l)| {
                l.trim().parse::<f64>().map_err(|_| {
                    StageError::invalid_input(
                        &path,
                        format!("line {}: {l:?} is not a number", i + 1),
                    )
                })
            })
            .collect::<Result<_, _>>()?;
        if self.0.delay_ms > 0 {
            std::thread::sleep(std::time::Duration::from_millis(self.0.delay_ms));
        }
        if self.0.io_abort_scene.as_deref() == Some(ctx.scene_id()?) {
            (0..8).into_par_iter().for_each(|i| {
                if i == 5 {
                    pipeline::IoAbort::raise("reading scratch.bin failed: disk gone".into());
                }
            });
        }
        if self.0.nested_sleep_ms > 0 {
            (0..8).into_par_iter().for_each(|_| {
                std::thread::sleep(std::time::Duration::from_millis(self.0.nested_sleep_ms));
            });
        }
        // Fixed chunks reduced in index order: the same bytes whatever the thread count.
        let partial: Vec<f64> = values.par_chunks(64).map(|c| c.iter().sum()).collect();
        let sum: f64 = partial.iter().sum();
        ctx.progress().inc(lines.len() as u64);
        let count = values.len() as u64;
        let stats = Stats {
            scene: ctx.scene_id()?.to_owned(),
            count,
            sum,
            scaled_mean: if count > 0 {
                self.0.scale * sum / count as f64
            } else {
                0.0
            },
            source: match ctx.scene_source()? {
                Some(src) => Some([src.to_owned(), ctx.scene_name()?.to_owned()]),
                None => None,
            },
        };
        let out = ctx.output_dir("stats")?.join("stats.json");
        let json =
            serde_json::to_vec_pretty(&stats).map_err(|e| StageError::Failed(e.to_string()))?;
        write(&out, &json)?;
        Ok(RunSummary::default()
            .with_rows("stats/stats.json", 1)
            .with_metric(
                "most_jobs_in_flight",
                MOST_IN_FLIGHT.load(std::sync::atomic::Ordering::SeqCst),
            ))
    }
}

fn load_stats(input: &Input) -> Result<BTreeMap<String, Stats>, StageError> {
    let mut out = BTreeMap::new();
    for (scene, dir) in input.per_scene()? {
        let p = dir.join("stats.json");
        let s: Stats = serde_json::from_str(&read(&p)?)
            .map_err(|e| StageError::invalid_input(&p, e.to_string()))?;
        out.insert(scene.clone(), s);
    }
    Ok(out)
}

/// No params.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

/// Gathers stats.
pub struct Aggregate;

impl Stage for Aggregate {
    const KIND: &'static str = "aggregate";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::DatasetWide;
    type Params = NoParams;
    fn from_params(_: NoParams) -> Result<Self, ParamError> {
        Ok(Self)
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::per_scene("stats", "every scene's stats")];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single("total", "total.json")];
        O
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let stats = load_stats(ctx.input("stats")?)?;
        let total = serde_json::json!({
            "scenes": stats.len(),
            "count": stats.values().map(|s| s.count).sum::<u64>(),
            "sum": stats.values().map(|s| s.sum).sum::<f64>(),
        });
        write(
            &ctx.output_dir("total")?.join("total.json"),
            total.to_string().as_bytes(),
        )?;
        Ok(RunSummary::default())
    }
}

/// Joins stats with labels.
pub struct LabelJoin;

impl Stage for LabelJoin {
    const KIND: &'static str = "label_join";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::DatasetWide;
    type Params = NoParams;
    fn from_params(_: NoParams) -> Result<Self, ParamError> {
        Ok(Self)
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::per_scene("stats", "every labelled scene's stats").labelled(),
            // Any CSV artefact will do (the engine tests wire tables here too).
            Slot::single("labels", "scene,label CSV files").format(""),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single("table", "table.csv")];
        O
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let stats = load_stats(ctx.input("stats")?)?;
        let mut labels: BTreeMap<String, String> = BTreeMap::new();
        // Named sources' labels name their scenes by file name: the id adds the source.
        for (prefix, files) in ctx.input("labels")?.label_files()? {
            for f in files {
                for (i, line) in read(&f)?.lines().enumerate() {
                    let Some((scene, label)) = line.split_once(',') else {
                        return Err(StageError::invalid_input(
                            &f,
                            format!("line {}: expected scene,label", i + 1),
                        ));
                    };
                    labels.insert(format!("{prefix}{}", scene.trim()), label.trim().to_owned());
                }
            }
        }
        let mut csv = String::from("scene,scaled_mean,label\n");
        for (scene, s) in &stats {
            let label = labels.get(scene).map_or("", String::as_str);
            csv.push_str(&format!("{scene},{},{label}\n", s.scaled_mean));
        }
        write(&ctx.output_dir("table")?.join("table.csv"), csv.as_bytes())?;
        Ok(RunSummary::default().with_rows("table/table.csv", stats.len() as u64))
    }
}

/// Summarises the joined table, or several (a list input).
pub struct Summarise;

impl Stage for Summarise {
    const KIND: &'static str = "summarise";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::DatasetWide;
    type Params = NoParams;
    fn from_params(_: NoParams) -> Result<Self, ParamError> {
        Ok(Self)
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[Slot::single("table", "the joined table(s)").many()];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single("summary", "summary.txt")];
        O
    }
    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let mut out = String::new();
        for (name, dir) in ctx.input("table")?.many()? {
            let text = read(&dir.join("table.csv"))?;
            let labelled = text.lines().skip(1).filter(|l| !l.ends_with(',')).count();
            if name.is_empty() {
                out.push_str(&format!("labelled scenes: {labelled}\n"));
            } else {
                out.push_str(&format!("{name}: labelled scenes: {labelled}\n"));
            }
        }
        write(
            &ctx.output_dir("summary")?.join("summary.txt"),
            out.as_bytes(),
        )?;
        Ok(RunSummary::default())
    }
}
