//! The `bundle` stage kind (see the module docs of [`super`]).

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use pipeline::{Mode, ParamError, RunSummary, Slot, Stage, StageCtx, StageError};

use crate::core::affordance::Affordance;
use crate::core::formats::bundle::{BUNDLE_FORMAT, BundleFile, BundledModel};
use crate::core::formats::features::{shard_files, split_spec};
use crate::core::formats::grid::Grid;
use crate::core::formats::split::SplitFile;
use crate::learn::model::Model;

/// `bundle` params: none yet.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleParams {}

/// The stage.
pub struct Bundle;

impl Stage for Bundle {
    const KIND: &'static str = "bundle";
    /// 2: bundle.json records the upstream stages' settings (`settings`).
    const VERSION: u32 = 2;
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
    fn describe(&self) -> String {
        "model bundle: the final models with their feature spec".into()
    }

    fn run(&self, ctx: &mut StageCtx<'_>) -> Result<RunSummary, StageError> {
        let mdir = ctx.input("models")?.path()?.to_path_buf();
        let features = ctx.input("features")?.per_scene()?.clone();
        let grids = ctx.input("grid")?.per_scene()?.clone();
        let mut voxel: Option<(f64, PathBuf)> = None;
        for gdir in grids.values() {
            let v = Grid::read_meta(&crate::core::formats::grid::grid_file(gdir))?.voxel_size_m;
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
        let mut models = BTreeMap::new();
        for a in Affordance::folders_in(&mdir)? {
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
            let (feature_spec, skeleton_blake3, skeleton) = split_spec(&shard)?;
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
                    feature_spec,
                    skeleton_blake3,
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
            settings: ctx.upstream_settings().to_vec(),
        };
        let p = out.join("bundle.json");
        let text =
            serde_json::to_string_pretty(&b).map_err(|e| StageError::Failed(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| StageError::io("write", &p, e))?;
        Ok(RunSummary::default().with_metric("models", b.models.len() as u64))
    }
}
