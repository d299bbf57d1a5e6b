//! The raw pipeline-file schema: serde types that map the TOML one to one. Every table denies
//! unknown keys. The rest of the engine only sees the validated [`super::PipelineSpec`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The whole file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineToml {
    /// Schema version of the file; this engine reads version 1.
    pub version: u32,
    /// Pipeline name (reports go to `reports/<name>/`); defaults to the file stem.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Free text; not part of any key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Where scenes and labels come from.
    pub dataset: DatasetToml,
    /// Where artefacts go.
    #[serde(default)]
    pub store: StoreToml,
    /// How the pipeline is cut into tasks for a cluster.
    #[serde(default)]
    pub tasks: TasksToml,
    /// What a run may use of the machine.
    #[serde(default)]
    pub resources: ResourcesToml,
    /// The stages, by instance name.
    pub stages: BTreeMap<String, StageToml>,
}

/// `[dataset]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetToml {
    /// The scene source, or named scene sources ([`ScenesToml::from_value`]). Per-scene
    /// stages fan out over their scenes.
    pub scenes: toml::Value,
    /// The label source, if any (one unnamed scene source only: named sources carry their own).
    /// Only stages that wire `dataset.labels` depend on it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<SourceToml>,
}

/// `[dataset] scenes`: one source (`scenes = { glob = "…" }`, scene ids are the file names) or
/// named sources (`[dataset.scenes.<name>]`, scene ids `<name>.<file name>`), each with its
/// own labels or none.
#[derive(Debug, Clone)]
pub enum ScenesToml {
    /// One unnamed source.
    One(SourceToml),
    /// Named sources, by name.
    Named(BTreeMap<String, NamedSourceToml>),
}

/// The keys that make a `scenes` table one source rather than a table of named sources.
const SOURCE_KEYS: [&str; 3] = ["glob", "files", "stage"];

impl ScenesToml {
    /// Read `[dataset] scenes` (kept as a TOML value by the file's schema, so that errors
    /// inside a named source keep their path): one source when the table has a source key,
    /// else a table of named sources.
    ///
    /// # Errors
    /// (path below `dataset.scenes`, message) for the first problem.
    pub fn from_value(v: &toml::Value) -> Result<Self, (String, String)> {
        let Some(t) = v.as_table() else {
            return Err((
                String::new(),
                "expected a table: one source { glob = \"…\" | files = [\"…\"] | stage = \
                 \"<stage>.<slot>\" } or named sources [dataset.scenes.<name>]"
                    .into(),
            ));
        };
        let inner = |e: serde_path_to_error::Error<toml::de::Error>| {
            (e.path().to_string(), e.into_inner().message().to_owned())
        };
        if t.keys().any(|k| SOURCE_KEYS.contains(&k.as_str())) || t.is_empty() {
            return serde_path_to_error::deserialize(v.clone())
                .map(ScenesToml::One)
                .map_err(inner);
        }
        if let Some((k, _)) = t.iter().find(|(_, x)| !x.is_table()) {
            return Err((
                String::new(),
                format!(
                    "{k:?} is neither a source key (glob, files, stage) nor a named source (a \
                     table [dataset.scenes.{k}] with glob, files or stage, and labels if it has \
                     any)"
                ),
            ));
        }
        serde_path_to_error::deserialize(v.clone())
            .map(ScenesToml::Named)
            .map_err(inner)
    }
}

/// `[dataset.scenes.<name>]`: a scene source (exactly one of `glob`, `files` or `stage`) and
/// its labels, if its scenes are labelled.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NamedSourceToml {
    /// As [`SourceToml::glob`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glob: Option<String>,
    /// As [`SourceToml::files`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<Vec<String>>,
    /// As [`SourceToml::stage`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    /// This source's label boxes, naming its scenes by file name (without the source's prefix).
    /// A source without labels is mapped but never trained on or scored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<SourceToml>,
}

impl NamedSourceToml {
    /// The scene source part.
    pub fn source(&self) -> SourceToml {
        SourceToml {
            glob: self.glob.clone(),
            files: self.files.clone(),
            stage: self.stage.clone(),
        }
    }
}

/// A source of files: exactly one of `glob`, `files` or `stage`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceToml {
    /// A glob relative to the pipeline file's directory, e.g. `"../data/scans/*.mcap"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glob: Option<String>,
    /// Explicit files relative to the pipeline file's directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<Vec<String>>,
    /// A generating stage's output, `"<stage>.<slot>"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
}

/// One wiring: a target, or a list of them.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(untagged)]
pub enum InputToml {
    /// `"<stage>.<slot>"`, `"dataset.scenes"`, `"dataset.labels"`.
    One(String),
    /// `["<stage>.<slot>", …]`.
    Many(Vec<String>),
    /// `{ bundle = "<dir>" }`: an exported artefact directory (a model bundle), relative to the
    /// pipeline file's directory, keyed by its content.
    Bundle {
        /// The directory.
        bundle: String,
    },
    /// `{ dir = "<dir>" }`: a directory of input files (skeletons, say), relative to the
    /// pipeline file's directory, keyed by its content.
    Dir {
        /// The directory.
        dir: String,
    },
}

impl<'de> Deserialize<'de> for InputToml {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = InputToml;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("\"<stage>.<slot>\" (or \"dataset.scenes\", \"dataset.labels\"), a list of \"<stage>.<slot>\", { bundle = \"<dir>\" } or { dir = \"<dir>\" }")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> Result<InputToml, A::Error> {
                use serde::de::Error;
                let mut found: Option<(String, String)> = None;
                while let Some(k) = map.next_key::<String>()? {
                    if (k == "bundle" || k == "dir") && found.is_none() {
                        found = Some((k, map.next_value::<String>()?));
                    } else {
                        return Err(A::Error::unknown_field(&k, &["bundle", "dir"]));
                    }
                }
                match found {
                    Some((k, bundle)) if k == "bundle" => Ok(InputToml::Bundle { bundle }),
                    Some((_, dir)) => Ok(InputToml::Dir { dir }),
                    None => Err(A::Error::missing_field("bundle")),
                }
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<InputToml, E> {
                Ok(InputToml::One(v.to_owned()))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<InputToml, A::Error> {
                let mut out = Vec::new();
                while let Some(s) = seq.next_element::<String>()? {
                    out.push(s);
                }
                Ok(InputToml::Many(out))
            }
        }
        d.deserialize_any(V)
    }
}

impl InputToml {
    /// The targets, in order.
    pub fn targets(&self) -> Vec<&str> {
        match self {
            InputToml::One(s) => vec![s.as_str()],
            InputToml::Many(v) => v.iter().map(String::as_str).collect(),
            InputToml::Bundle { .. } | InputToml::Dir { .. } => vec![],
        }
    }
}

/// `[store]`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreToml {
    /// Store directory relative to the pipeline file (default `.affmap/store`); with `url`,
    /// the local cache of the object store.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
    /// An object-store URL (`s3://bucket/prefix`, `gs://…`, `az://…`, `file:///dir`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub url: Option<String>,
}

/// `[tasks]`: how `plan --tasks`, `run-task` and `export` cut the pipeline into tasks.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TasksToml {
    /// Tasks per per-scene stage; scene i (in sorted order) goes to batch i mod n
    /// (default 4). Fixed by the file, not by the scene count, so a plan made before a
    /// generator has run indexes the same tasks as one made after.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_batches: Option<u32>,
    /// Cut every dataset-wide stage whose kind has independent parts into one task per part
    /// and a gather task (`train`: one per affordance), default false. The outputs are the
    /// same bytes either way; the parts' keys are their own, so turning it on reruns those
    /// stages once.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split_parts: Option<bool>,
    /// Processes (MPI ranks) that share each task whose stage can share its work over ranks —
    /// the S-SVM's train stage — in `affmap export slurm` (`--ntasks`); default 1: one
    /// process, no MPI. Never changes an output byte.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ranks: Option<u32>,
    /// Nodes those ranks are spread over (`--nodes`); default: as Slurm places them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nodes: Option<u32>,
}

/// `[resources]`: what a run may use. Not part of any key: no output byte depends on it.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResourcesToml {
    /// Memory budget of one `affmap run` / `run-task` process, MiB (default: half the
    /// machine's memory). Shared out among the jobs that run at once; a stage that would
    /// hold more keeps the rest on disk (training: the feature matrix).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_mb: Option<u64>,
}

/// `[stages.<name>]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageToml {
    /// The stage kind.
    pub kind: String,
    /// Input slot → `"<stage>.<slot>"`, `"dataset.scenes"` or `"dataset.labels"`, or a list of
    /// `"<stage>.<slot>"` for list slots.
    #[serde(default)]
    pub inputs: BTreeMap<String, InputToml>,
    /// The kind's params.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub params: Option<toml::Value>,
    /// Free text; not part of any key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Output slot → directory (relative to the pipeline file; `{name}` is the pipeline's
    /// name) to copy the artefact to after each successful run, with a `provenance.json`.
    /// Not part of any key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub export: Option<BTreeMap<String, ExportToml>>,
}

/// One `export` destination: a path, or `{ path = "…", outside_project = true }` to allow a
/// directory outside the project (the git work tree holding the pipeline file).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(
    untagged,
    expecting = "a directory path, or { path = \"<dir>\", outside_project = true }"
)]
pub enum ExportToml {
    /// A directory relative to the pipeline file.
    Path(String),
    /// A directory with options.
    Table(ExportTable),
}

/// `{ path = "…", outside_project = true }`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportTable {
    /// The directory, relative to the pipeline file.
    pub path: String,
    /// Allow a destination outside the project.
    #[serde(default)]
    pub outside_project: bool,
}

impl ExportToml {
    /// The destination as written.
    pub fn path(&self) -> &str {
        match self {
            Self::Path(p) | Self::Table(ExportTable { path: p, .. }) => p,
        }
    }
    /// Whether a destination outside the project is allowed.
    pub fn outside_project(&self) -> bool {
        matches!(self, Self::Table(t) if t.outside_project)
    }
}
