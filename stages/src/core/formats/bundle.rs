//! A model bundle as the `bundle` stage writes it (`bundle.json` beside `<affordance>/final.json`)
//! and `affordance_map` reads it through `inputs = { models = { bundle = "<dir>" } }`: per
//! affordance the final model's file, method, threshold and hyper-parameters, what its
//! features must be (the shards' feature spec, the voxel size, the skeleton's BLAKE3), and the
//! rooms it was trained on.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use pipeline::StageError;

use crate::core::affordance::Affordance;
use crate::core::formats::features::split_spec;

/// `bundle.json`'s format.
pub const BUNDLE_FORMAT: u32 = 1;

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
    /// The settings that decide the features, of every stage upstream of the models
    /// ([`pipeline::Stage::MODEL_SETTINGS`]: voxelise's, featurise's, an ingest's): a pipeline
    /// mapping with this bundle must set its own the same, checked when it is loaded.
    #[serde(default)]
    pub settings: Vec<pipeline::stage::UpstreamSettings>,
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
        let (ours, here, _) = split_spec(shard)?;
        if here != m.skeleton_blake3 {
            return Err(StageError::invalid_input(
                &bp,
                format!(
                    "the bundle's {a} model was trained with another {a} skeleton (BLAKE3 {}) \
                     than this pipeline's features ({}, BLAKE3 {here}): its features would not \
                     match; featurise with the bundle's skeleton (its bundle.json holds it) or \
                     map with a bundle trained on this one",
                    m.skeleton_blake3,
                    shard.display(),
                    a = affordance.name(),
                ),
            ));
        }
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
