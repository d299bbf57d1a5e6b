//! Why a stage re-runs: the difference between the key inputs it last ran with (from the
//! pipeline's refs) and the ones it has now, in the style of cargo's `DirtyReason`.

use std::collections::BTreeSet;
use std::fmt;

use super::key::{KeyInput, KeyInputs};

/// One reason an artefact is stale.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DirtyReason {
    /// No earlier run of this stage instance is recorded.
    NeverRun,
    /// The cache format changed.
    CacheFormat {
        /// Before.
        old: u32,
        /// Now.
        new: u32,
    },
    /// The kind changed.
    Kind {
        /// Before.
        old: String,
        /// Now.
        new: String,
    },
    /// The stage kind's VERSION changed.
    StageVersion {
        /// Before.
        old: u32,
        /// Now.
        new: u32,
    },
    /// A param changed (dotted path inside `params`).
    Param {
        /// `params.<path>`.
        path: String,
        /// Before (JSON), or `None` if absent.
        old: Option<String>,
        /// Now (JSON), or `None` if absent.
        new: Option<String>,
    },
    /// An input slot was added or removed.
    InputWiring {
        /// The slot.
        slot: String,
        /// Whether it is now present.
        added: bool,
    },
    /// An upstream artefact or source changed.
    InputChanged {
        /// The slot.
        slot: String,
        /// Scenes whose part changed, for gathered inputs (empty otherwise).
        scenes: Vec<String>,
        /// Scenes added to a gather.
        added: Vec<String>,
        /// Scenes removed from a gather.
        removed: Vec<String>,
        /// Source files changed, for label globs.
        files: Vec<String>,
    },
    /// The artefact was recorded as built but is gone from the store (gc, or damaged).
    Missing,
}

impl fmt::Display for DirtyReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NeverRun => write!(f, "never run"),
            Self::CacheFormat { old, new } => write!(f, "cache format changed ({old} → {new})"),
            Self::Kind { old, new } => write!(f, "kind changed ({old:?} → {new:?})"),
            Self::StageVersion { old, new } => {
                write!(f, "stage kind version changed ({old} → {new})")
            }
            Self::Param { path, old, new } => write!(
                f,
                "{path} changed ({} → {})",
                old.as_deref().unwrap_or("unset"),
                new.as_deref().unwrap_or("unset")
            ),
            Self::InputWiring { slot, added: true } => write!(f, "input {slot:?} was added"),
            Self::InputWiring { slot, added: false } => write!(f, "input {slot:?} was removed"),
            Self::InputChanged {
                slot,
                scenes,
                added,
                removed,
                files,
            } => {
                write!(f, "input {slot:?} changed")?;
                let mut parts = Vec::new();
                if !scenes.is_empty() {
                    parts.push(format!("scenes {}", list(scenes)));
                }
                if !added.is_empty() {
                    parts.push(format!("scenes added {}", list(added)));
                }
                if !removed.is_empty() {
                    parts.push(format!("scenes removed {}", list(removed)));
                }
                if !files.is_empty() {
                    parts.push(format!("files {}", list(files)));
                }
                if !parts.is_empty() {
                    write!(f, " ({})", parts.join("; "))?;
                }
                Ok(())
            }
            Self::Missing => write!(f, "artefact missing from the store (removed or damaged)"),
        }
    }
}

fn list(v: &[String]) -> String {
    const MAX: usize = 5;
    let shown: Vec<&str> = v.iter().take(MAX).map(String::as_str).collect();
    if v.len() > MAX {
        format!("{} and {} more", shown.join(", "), v.len() - MAX)
    } else {
        shown.join(", ")
    }
}

/// Every difference between `old` and `new`, in a fixed order.
pub fn diff(old: &KeyInputs, new: &KeyInputs) -> Vec<DirtyReason> {
    let mut out = Vec::new();
    if old.cache_format != new.cache_format {
        out.push(DirtyReason::CacheFormat {
            old: old.cache_format,
            new: new.cache_format,
        });
    }
    if old.kind != new.kind {
        out.push(DirtyReason::Kind {
            old: old.kind.clone(),
            new: new.kind.clone(),
        });
    }
    if old.stage_version != new.stage_version {
        out.push(DirtyReason::StageVersion {
            old: old.stage_version,
            new: new.stage_version,
        });
    }
    diff_json("params", Some(&old.params), Some(&new.params), &mut out);
    diff_json(
        "embedded",
        old.embedded.as_ref(),
        new.embedded.as_ref(),
        &mut out,
    );
    let slots: BTreeSet<&String> = old.inputs.keys().chain(new.inputs.keys()).collect();
    for slot in slots {
        match (old.inputs.get(slot), new.inputs.get(slot)) {
            (None, Some(_)) => out.push(DirtyReason::InputWiring {
                slot: slot.clone(),
                added: true,
            }),
            (Some(_), None) => {
                out.push(DirtyReason::InputWiring {
                    slot: slot.clone(),
                    added: false,
                });
            }
            (Some(a), Some(b)) if a != b => out.push(input_changed(slot, a, b)),
            _ => {}
        }
    }
    out
}

fn input_changed(slot: &str, a: &KeyInput, b: &KeyInput) -> DirtyReason {
    let mut scenes = Vec::new();
    let mut added = Vec::new();
    let mut removed = Vec::new();
    let mut files = Vec::new();
    match (a, b) {
        (KeyInput::Scenes(x), KeyInput::Scenes(y)) => {
            for (s, k) in y {
                match x.get(s) {
                    None => added.push(s.clone()),
                    Some(k0) if k0 != k => scenes.push(s.clone()),
                    _ => {}
                }
            }
            removed = x.keys().filter(|s| !y.contains_key(*s)).cloned().collect();
        }
        (KeyInput::Sources(x), KeyInput::Sources(y)) => {
            let names: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            files = names
                .into_iter()
                .filter(|n| x.get(*n) != y.get(*n))
                .cloned()
                .collect();
        }
        _ => {}
    }
    DirtyReason::InputChanged {
        slot: slot.to_owned(),
        scenes,
        added,
        removed,
        files,
    }
}

fn diff_json(
    path: &str,
    a: Option<&serde_json::Value>,
    b: Option<&serde_json::Value>,
    out: &mut Vec<DirtyReason>,
) {
    use serde_json::Value;
    match (a, b) {
        (Some(Value::Object(x)), Some(Value::Object(y))) => {
            let keys: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                diff_json(&format!("{path}.{k}"), x.get(k), y.get(k), out);
            }
        }
        (a, b) if a != b => out.push(DirtyReason::Param {
            path: path.to_owned(),
            old: a.map(Value::to_string),
            new: b.map(Value::to_string),
        }),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::cache::key::ArtefactKey;

    #[test]
    fn explains_param_and_scene_changes() {
        let old = KeyInputs {
            cache_format: 1,
            kind: "k".into(),
            stage_version: 1,
            params: serde_json::json!({"voxel_size_m": 0.1, "nested": {"a": 1}}),
            scene: None,
            inputs: BTreeMap::from([(
                "voxels".into(),
                KeyInput::Scenes(BTreeMap::from([
                    ("a".into(), "1".into()),
                    ("b".into(), "2".into()),
                ])),
            )]),
            embedded: None,
        };
        let mut new = old.clone();
        new.params = serde_json::json!({"voxel_size_m": 0.05, "nested": {"a": 1, "b": true}});
        new.inputs.insert(
            "voxels".into(),
            KeyInput::Scenes(BTreeMap::from([
                ("a".into(), "9".into()),
                ("c".into(), "3".into()),
            ])),
        );
        new.inputs
            .insert("model".into(), KeyInput::Artefact(ArtefactKey("x".into())));
        let text: Vec<String> = diff(&old, &new).iter().map(ToString::to_string).collect();
        assert_eq!(
            text,
            [
                "params.nested.b changed (unset → true)",
                "params.voxel_size_m changed (0.1 → 0.05)",
                "input \"model\" was added",
                "input \"voxels\" changed (scenes a; scenes added c; scenes removed b)",
            ]
        );
    }

    #[test]
    fn explains_embedded_data_changes() {
        let old = KeyInputs {
            embedded: Some(serde_json::json!({"skeletons": {"sitting": "aa", "standing": "bb"}})),
            ..KeyInputs::bare("featurise")
        };
        let mut new = old.clone();
        new.embedded = Some(serde_json::json!({"skeletons": {"sitting": "cc", "standing": "bb"}}));
        let text: Vec<String> = diff(&old, &new).iter().map(ToString::to_string).collect();
        assert_eq!(
            text,
            ["embedded.skeletons.sitting changed (\"aa\" → \"cc\")"]
        );
        assert_ne!(old.key(), new.key());
        // A stage without embedded data keeps the key it had before the field existed.
        let bare = KeyInputs::bare("featurise");
        let json = serde_json::to_string(&bare).unwrap();
        assert!(!json.contains("embedded"), "{json}");
    }
}
