//! Stage kind `bundle` (dataset-wide): a train stage's final models as a self-describing model
//! bundle, for another pipeline to map its rooms with (`inputs = { models = { bundle = "…" } }`
//! on its `affordance_map` stage).
//!
//! Output `bundle/`: `<affordance>/final.json` (each the train stage's final model byte for byte:
//! method, weights or trees, the standardisation, the feature names, the threshold and its rule,
//! the Platt calibration, the chosen hyper-parameters) and `bundle.json`: what the models need of
//! the features they score — per affordance the feature shards' `affmap.features` metadata
//! (torso height, joints, distance lookup, normal cube, headings, levels; the scene left out) and
//! the voxel size of the grids — the skeletons the features were computed with (their shipped
//! JSON and its BLAKE3), and what they were trained on (the labelled scenes). Exported
//! (`export = { bundle = "../models/{name}" }`) it gains `provenance.json` (the pipeline file and
//! every stage's key). A mapping pipeline keys its maps on the bundle's content, and its
//! `affordance_map` refuses a bundle whose feature spec differs from its own features'.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use super::data::{shard_files, shard_spec};
use super::split::SplitFile;
use super::train::Model;
use crate::synth::room::Affordance;
use crate::voxelise::grid::Grid;

/// `bundle.json`'s format.
pub const BUNDLE_FORMAT: u32 = 1;

/// `bundle` params: none yet.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleParams {}

/// One affordance's model in a bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundledModel {
    /// The model file, relative to the bundle.
    pub file: String,
    /// The method.
    pub method: String,
    /// Its decision threshold and the rule that chose it.
    pub threshold: f64,
    /// The rule, as the model file writes it.
    pub threshold_rule: serde_json::Value,
    /// The chosen hyper-parameters.
    pub hyper: BTreeMap<String, f64>,
    /// Feature columns it reads.
    pub features: usize,
    /// What the features must be: the shards' `affmap.features` metadata without the scene.
    pub feature_spec: serde_json::Value,
    /// The skeleton the features place: its shipped JSON's BLAKE3 and the JSON itself.
    pub skeleton_blake3: String,
    /// The skeleton.
    pub skeleton: serde_json::Value,
}

/// `bundle.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleFile {
    /// [`BUNDLE_FORMAT`].
    pub format: u32,
    /// What this is.
    pub kind: String,
    /// The grids' voxel size, metres (distances and collisions depend on it).
    pub voxel_size_m: f64,
    /// Per affordance.
    pub models: BTreeMap<String, BundledModel>,
    /// The labelled scenes the final models were trained on (from the split, when wired).
    pub trained_on: Vec<String>,
}

impl BundleFile {
    /// Read `bundle.json` from a bundle directory.
    ///
    /// # Errors
    /// When missing, malformed or of another format.
    pub fn read(dir: &Path) -> Result<Self, StageError> {
        let p = dir.join("bundle.json");
        let text = std::fs::read_to_string(&p).map_err(|e| StageError::io("read", &p, e))?;
        let b: Self = serde_json::from_str(&text)
            .map_err(|e| StageError::invalid_input(&p, format!("not a model bundle: {e}")))?;
        if b.format != BUNDLE_FORMAT {
            return Err(StageError::invalid_input(
                &p,
                format!(
                    "bundle format {} (this affmap reads format {BUNDLE_FORMAT}): export the \
                     bundle again with this affmap",
                    b.format
                ),
            ));
        }
        Ok(b)
    }

    /// Check that features in `shard` (of `affordance`, from a grid of `voxel_size_m`) are what
    /// this bundle's model of `affordance` reads. `dir` names the bundle in the message.
    ///
    /// # Errors
    /// Naming the first setting that differs, both values, and what to do.
    pub fn check_features(
        &self,
        dir: &Path,
        affordance: Affordance,
        shard: &Path,
        voxel_size_m: f64,
    ) -> Result<(), StageError> {
        let bp = dir.join("bundle.json");
        let fix = "set the featurise and voxelise params to the bundle's (its bundle.json lists \
                   them), or map with a bundle trained on features like these";
        if (voxel_size_m - self.voxel_size_m).abs() > 1e-12 {
            return Err(StageError::invalid_input(
                &bp,
                format!(
                    "the bundle's models were trained on grids of voxel_size_m = {}, but this \
                     pipeline's grid has {voxel_size_m}: {fix}",
                    self.voxel_size_m
                ),
            ));
        }
        let Some(m) = self.models.get(affordance.name()) else {
            return Ok(());
        };
        let ours = shard_spec(shard)?;
        if let Some((key, theirs, mine)) = first_difference(&m.feature_spec, &ours) {
            return Err(StageError::invalid_input(
                &bp,
                format!(
                    "the bundle's {} model was trained on features with {key} = {theirs}, but \
                     this pipeline's features ({}) have {key} = {mine}: {fix}",
                    affordance.name(),
                    shard.display()
                ),
            ));
        }
        let shipped = crate::featurise::skeleton::key_data(&[affordance]);
        let here = shipped["skeletons"][affordance.name()]
            .as_str()
            .unwrap_or_default();
        if here != m.skeleton_blake3 {
            return Err(StageError::invalid_input(
                &bp,
                format!(
                    "the bundle's {} model was trained with another {} skeleton (BLAKE3 {}) than \
                     this affmap's (BLAKE3 {here}): its features would not match; map with a \
                     bundle trained by this affmap",
                    affordance.name(),
                    affordance.name(),
                    m.skeleton_blake3
                ),
            ));
        }
        Ok(())
    }
}

/// The first key (dotted, sorted) whose values differ between two JSON objects, with both.
fn first_difference(
    a: &serde_json::Value,
    b: &serde_json::Value,
) -> Option<(String, String, String)> {
    let (Some(ma), Some(mb)) = (a.as_object(), b.as_object()) else {
        return (a != b).then(|| (String::new(), a.to_string(), b.to_string()));
    };
    let keys: std::collections::BTreeSet<&String> = ma.keys().chain(mb.keys()).collect();
    for k in keys {
        let (x, y) = (
            ma.get(k).unwrap_or(&serde_json::Value::Null),
            mb.get(k).unwrap_or(&serde_json::Value::Null),
        );
        if x != y {
            return Some((k.clone(), x.to_string(), y.to_string()));
        }
    }
    None
}

/// The stage.
pub struct Bundle;

impl Stage for Bundle {
    const KIND: &'static str = "bundle";
    const VERSION: u32 = 1;
    const MODE: Mode = Mode::DatasetWide;
    type Params = BundleParams;

    fn from_params(_: BundleParams) -> Result<Self, ParamError> {
        Ok(Self)
    }
    fn inputs(&self) -> &'static [Slot] {
        const I: &[Slot] = &[
            Slot::single("models", "one train stage's models (its final models)"),
            Slot::per_scene(
                "features",
                "the feature shards it was trained on (featurise)",
            )
            .labelled(),
            Slot::per_scene("grid", "the voxel grids (voxelise), for their voxel size").labelled(),
            Slot::single("split", "the split, to list the rooms trained on").optional(),
        ];
        I
    }
    fn outputs(&self) -> &'static [Slot] {
        const O: &[Slot] = &[Slot::single(
            "bundle",
            "bundle.json (feature spec, skeletons, what was trained on) and \
             <affordance>/final.json",
        )
        .format("models")];
        O
    }
    /// The compiled-in skeletons it records.
    fn embedded(&self) -> Option<serde_json::Value> {
        Some(crate::featurise::skeleton::key_data(&Affordance::ALL))
    }
    fn describe(&self) -> String {
        "model bundle: the final models with their feature spec".into()
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let mdir = ctx.input("models")?.path()?.to_path_buf();
        let features = ctx.input("features")?.per_scene()?.clone();
        let grids = ctx.input("grid")?.per_scene()?.clone();
        let mut voxel: Option<(f64, PathBuf)> = None;
        for gdir in grids.values() {
            let v = Grid::read_meta(&crate::voxelise::grid_file(gdir))?.voxel_size_m;
            match &voxel {
                None => voxel = Some((v, gdir.clone())),
                Some((v0, g0)) if (v - v0).abs() > 1e-12 => {
                    return Err(StageError::invalid_input(
                        gdir,
                        format!(
                            "its voxel size {v} m differs from {}'s {v0} m: a bundle's models \
                             score features of one voxel size",
                            g0.display()
                        ),
                    ));
                }
                Some(_) => {}
            }
        }
        let (voxel_size_m, _) = voxel.ok_or_else(|| {
            StageError::Failed("the bundle's models were trained on no labelled scene".into())
        })?;
        let out = ctx.output_dir("bundle")?;
        let skeletons = crate::featurise::skeleton::key_data(&Affordance::ALL);
        let mut models = BTreeMap::new();
        for a in Affordance::ALL {
            let src = mdir.join(a.name()).join("final.json");
            if !src.is_file() {
                continue;
            }
            let model = Model::read(&src)?;
            let mut shard = None;
            for d in features.values() {
                if let Some(f) = shard_files(d, a.name())?.into_iter().next() {
                    shard = Some(f);
                    break;
                }
            }
            let shard = shard.ok_or_else(|| {
                StageError::Failed(format!("no feature shard of {} to describe", a.name()))
            })?;
            let adir = out.join(a.name());
            std::fs::create_dir_all(&adir)
                .map_err(|e| StageError::io("create directory", &adir, e))?;
            let dst = adir.join("final.json");
            std::fs::copy(&src, &dst).map_err(|e| StageError::io("copy", &src, e))?;
            let skeleton: serde_json::Value =
                serde_json::from_str(crate::featurise::skeleton::shipped_text(a))
                    .map_err(|e| StageError::Failed(format!("shipped skeleton: {e}")))?;
            models.insert(
                a.name().to_owned(),
                BundledModel {
                    file: format!("{}/final.json", a.name()),
                    method: model.method.name().to_owned(),
                    threshold: model.threshold,
                    threshold_rule: serde_json::to_value(model.threshold_rule)
                        .map_err(|e| StageError::Failed(e.to_string()))?,
                    hyper: model.hyper.clone(),
                    features: model.feature_names.len(),
                    feature_spec: shard_spec(&shard)?,
                    skeleton_blake3: skeletons["skeletons"][a.name()]
                        .as_str()
                        .unwrap_or_default()
                        .to_owned(),
                    skeleton,
                },
            );
        }
        if models.is_empty() {
            return Err(StageError::invalid_input(
                &mdir,
                "the train stage wrote no final model (<affordance>/final.json): set \
                 final_model = true in its params to bundle it",
            ));
        }
        let trained_on = match ctx.input_opt("split") {
            Some(s) => SplitFile::read(s.path()?)?.scenes.keys().cloned().collect(),
            None => features.keys().cloned().collect(),
        };
        let b = BundleFile {
            format: BUNDLE_FORMAT,
            kind: "affmap model bundle".into(),
            voxel_size_m,
            models,
            trained_on,
        };
        let p = out.join("bundle.json");
        let text =
            serde_json::to_string_pretty(&b).map_err(|e| StageError::Failed(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| StageError::io("write", &p, e))?;
        Ok(RunSummary::default().with_metric("models", b.models.len() as u64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_difference_names_the_key_and_both_values() {
        let a =
            serde_json::json!({"theta_step_rad": 0.1, "lookup": "nearest", "z_levels": [-1, 0]});
        let b = serde_json::json!({"theta_step_rad": 0.1, "lookup": "nearest", "z_levels": [0]});
        assert_eq!(
            first_difference(&a, &b),
            Some(("z_levels".into(), "[-1,0]".into(), "[0]".into()))
        );
        assert_eq!(first_difference(&a, &a), None);
        let c = serde_json::json!({"theta_step_rad": 0.1, "lookup": "nearest"});
        assert_eq!(
            first_difference(&a, &c),
            Some(("z_levels".into(), "[-1,0]".into(), "null".into()))
        );
    }
}
