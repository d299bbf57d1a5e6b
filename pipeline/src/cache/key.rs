//! Artefact keys and what goes into them. See the [module docs](super) for the rules.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// Bump to invalidate every entry of every store (a change to how keys or entries are made).
pub const CACHE_FORMAT: u32 = 1;

/// A stage run's identity: 64 hex digits of BLAKE3.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ArtefactKey(pub String);

impl ArtefactKey {
    /// The first 12 digits, for display.
    pub fn short(&self) -> &str {
        self.0.get(..12).unwrap_or(&self.0)
    }
}

impl fmt::Display for ArtefactKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A content hash of source data (a file, or a directory tree): 64 hex digits of BLAKE3.
pub type ContentHash = String;

/// How one input slot enters the key.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyInput {
    /// An upstream stage's artefact (for per-scene stages: this scene's).
    Artefact(ArtefactKey),
    /// Source data, by content.
    Source(ContentHash),
    /// Source files by path relative to the pipeline file's directory (label globs).
    Sources(BTreeMap<String, ContentHash>),
    /// A gathered per-scene input: scene id → that scene's artefact key or content hash.
    Scenes(BTreeMap<String, String>),
    /// A list input: (`"<stage>.<slot>"`, artefact key) in the order written.
    List(Vec<(String, String)>),
}

/// Everything that decides a stage run's output bytes. Field order is part of the format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyInputs {
    /// [`CACHE_FORMAT`].
    pub cache_format: u32,
    /// The stage kind.
    pub kind: String,
    /// The stage kind's `VERSION`.
    pub stage_version: u32,
    /// Typed params, re-serialised with sorted keys and defaults filled in.
    pub params: serde_json::Value,
    /// The scene id for a per-scene run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// Input slot → how it enters the key.
    pub inputs: BTreeMap<String, KeyInput>,
    /// Data compiled into the stage that decides its bytes ([`crate::Stage::embedded`]);
    /// absent for stages without any, so their keys are what they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embedded: Option<serde_json::Value>,
}

impl KeyInputs {
    /// The key inputs of a version-1 stage of `kind` with no params, scene or inputs (for
    /// tests and tools that make entries by hand).
    pub fn bare(kind: &str) -> Self {
        Self {
            cache_format: CACHE_FORMAT,
            kind: kind.to_owned(),
            stage_version: 1,
            params: serde_json::json!({}),
            scene: None,
            inputs: BTreeMap::new(),
            embedded: None,
        }
    }
    /// The key: BLAKE3 of the canonical JSON.
    pub fn key(&self) -> ArtefactKey {
        let bytes = canonical_bytes(self);
        ArtefactKey(blake3::hash(&bytes).to_hex().to_string())
    }
}

/// Canonical bytes of a serialisable value: JSON with every object's keys sorted.
pub fn canonical_bytes<T: Serialize>(value: &T) -> Vec<u8> {
    let v = serde_json::to_value(value)
        .map(canonical_json)
        .unwrap_or(serde_json::Value::Null);
    // A Value with sorted maps always serialises.
    serde_json::to_vec(&v).unwrap_or_default()
}

/// Rebuild `v` with every object's keys sorted, whatever map type serde_json was built with
/// (a dependency can switch on `preserve_order` through feature unification).
pub fn canonical_json(v: serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match v {
        Value::Object(map) => {
            let mut entries: Vec<(String, Value)> = map.into_iter().collect();
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            Value::Object(
                entries
                    .into_iter()
                    .map(|(k, v)| (k, canonical_json(v)))
                    .collect(),
            )
        }
        Value::Array(a) => Value::Array(a.into_iter().map(canonical_json).collect()),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(params: serde_json::Value) -> KeyInputs {
        KeyInputs {
            cache_format: CACHE_FORMAT,
            kind: "voxelise".into(),
            stage_version: 1,
            params: canonical_json(params),
            scene: Some("room_000".into()),
            inputs: BTreeMap::from([(
                "cloud".to_owned(),
                KeyInput::Artefact(ArtefactKey("ab".repeat(32))),
            )]),
            embedded: None,
        }
    }

    #[test]
    fn key_ignores_map_key_order_and_number_spelling() {
        let a: serde_json::Value = serde_json::from_str(r#"{"b": 1, "a": 0.050}"#).unwrap();
        let b: serde_json::Value = serde_json::from_str(r#"{"a": 5e-2, "b": 1}"#).unwrap();
        assert_eq!(sample(a).key(), sample(b).key());
    }

    #[test]
    fn key_changes_with_each_part() {
        let base = sample(serde_json::json!({"a": 1}));
        let mut other = base.clone();
        other.stage_version = 2;
        assert_ne!(base.key(), other.key());
        let mut other = base.clone();
        other.scene = Some("room_001".into());
        assert_ne!(base.key(), other.key());
        let mut other = base.clone();
        other.params = serde_json::json!({"a": 2});
        assert_ne!(base.key(), other.key());
    }

    /// Snapshot: an accidental change to the key format shows up here in review.
    #[test]
    fn key_snapshot() {
        let k = sample(serde_json::json!({"voxel_size_m": 0.1, "min_points_per_voxel": 2}));
        assert_eq!(
            String::from_utf8(canonical_bytes(&k)).unwrap(),
            r#"{"cache_format":1,"inputs":{"cloud":{"artefact":"abababababababababababababababababababababababababababababababab"}},"kind":"voxelise","params":{"min_points_per_voxel":2,"voxel_size_m":0.1},"scene":"room_000","stage_version":1}"#
        );
        assert_eq!(
            k.key().0,
            "80dd2dce3e717684be164cbebce9b98a5c2ef09702cd0aa797ea46c72b67f6af"
        );
    }
}
