//! Cluster job definitions for a pipeline's task plan ([`crate::tasks`]): a Slurm submit
//! script and Kubernetes Indexed Jobs. affmap schedules nothing itself: each scheduler runs
//! `affmap run-task`, one task per array element, and the store's create-if-absent publishing
//! makes reruns, retries and duplicate workers harmless.

use std::path::PathBuf;

use crate::config::PipelineSpec;
use crate::stage::Mode;

/// What the Slurm script needs beyond the pipeline.
#[derive(Debug, Clone)]
pub struct SlurmOptions {
    /// The affmap binary every job runs (an absolute path on the compute nodes).
    pub affmap: String,
    /// The pipeline file (absolute).
    pub file: PathBuf,
    /// Arguments every `run-task` gets (store, `-P` overrides).
    pub args: Vec<String>,
    /// Extra sbatch options for every job.
    pub sbatch_args: Vec<String>,
    /// Where job logs go.
    pub log_dir: PathBuf,
}

/// Quote `s` for a POSIX shell.
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c))
    {
        return s.to_owned();
    }
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn shell_var(stage: &str) -> String {
    // A part `<stage>@<part>` (`[tasks] split_parts`) keeps its `@` visible.
    let clean: String = stage
        .replace('@', "_at_")
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    format!("jid_{clean}")
}

/// The Slurm submit script's template ([`slurm_script`] fills it in).
const SLURM_TEMPLATE: &str = include_str!("../templates/slurm.sh.j2");

/// One `sbatch` submission in the script.
#[derive(serde::Serialize)]
struct SlurmJob {
    /// The shell variable that holds its job id.
    var: String,
    /// `<pipeline>.<stage>`, the job's name.
    name: String,
    stage: String,
    /// `${var}` of each job it waits for.
    deps: Vec<String>,
    /// The array range of a per-scene stage (one element per scene batch).
    array: Option<String>,
    /// MPI ranks (`--ntasks`) of a stage that shares its work over ranks, with `[tasks]
    /// ranks` above 1.
    ranks: Option<usize>,
    /// Their nodes (`--nodes`), when `[tasks] nodes` is set.
    nodes: Option<usize>,
}

/// A bash script that submits the pipeline with `sbatch`: one job per dataset-wide stage, one
/// job array (one element per scene batch) per per-scene stage, each depending on the jobs
/// of the stages it reads with `afterok`. It prints the job ids and, last, the id of the final
/// job (so a caller can wait on it). Rendered from `pipeline/templates/slurm.sh.j2`; every
/// value that reaches the shell passes through its `sh` filter ([`shell_quote`]).
///
/// # Errors
/// A template error: a bug in the template, caught by the tests.
pub fn slurm_script(spec: &PipelineSpec, o: &SlurmOptions) -> Result<String, minijinja::Error> {
    let chdir = std::path::absolute(&spec.base_dir).unwrap_or_else(|_| spec.base_dir.clone());
    // A job asks for its budget and a quarter more: the budget bounds what a stage holds, the
    // process's own code and buffers come on top.
    let (mem, mem_text) = match spec.memory_budget {
        Some(b) => {
            let mb = (b >> 20) + (b >> 22);
            (
                format!("{mb}M"),
                format!(
                    "every job asks for --mem={mb}M ([resources] memory_mb = {} and a quarter \
                     more for the process itself).",
                    b >> 20
                ),
            )
        }
        None => (
            String::new(),
            "no --mem ([resources] memory_mb is not set); each task takes half of what its \
             job may use."
                .to_owned(),
        ),
    };
    let jobs: Vec<SlurmJob> = spec
        .stages
        .iter()
        .map(|st| SlurmJob {
            var: shell_var(&st.name),
            name: format!("{}.{}", spec.name, st.name),
            stage: st.name.clone(),
            deps: st
                .deps
                .iter()
                .map(|d| format!("${{{}}}", shell_var(d)))
                .collect(),
            array: match st.mode {
                Mode::PerScene => Some(format!("0-{}", spec.scene_batches.saturating_sub(1))),
                Mode::DatasetWide => None,
            },
            ranks: (spec.ranks > 1 && st.mode == Mode::DatasetWide && st.stage.ranks())
                .then_some(spec.ranks),
            nodes: spec.nodes,
        })
        .collect();
    let mut env = minijinja::Environment::new();
    env.set_trim_blocks(true);
    env.set_keep_trailing_newline(true);
    env.set_undefined_behavior(minijinja::UndefinedBehavior::Strict);
    env.add_filter("sh", |s: String| shell_quote(&s));
    env.add_template("slurm.sh", SLURM_TEMPLATE)?;
    env.get_template("slurm.sh")?.render(minijinja::context! {
        pipeline_name => format!("{:?}", spec.name),
        file => o.file.display().to_string(),
        tasks => crate::tasks::shapes(spec).len(),
        batches => spec.scene_batches,
        affmap => o.affmap,
        log_dir => o.log_dir.display().to_string(),
        args => o.args,
        sbatch_args => o.sbatch_args,
        mem,
        mem_text,
        chdir => chdir.display().to_string(),
        any_mpi => jobs.iter().any(|j| j.ranks.is_some()),
        jobs,
    })
}

/// What the Kubernetes manifest needs beyond the pipeline.
#[derive(Debug, Clone)]
pub struct K8sOptions {
    /// The affmap command in the image.
    pub affmap: String,
    /// The container image.
    pub image: String,
    /// Directory in the image the pipeline's relative paths resolve against.
    pub workdir: String,
    /// The pipeline file's path relative to `workdir` (where the ConfigMap is mounted).
    pub pipeline_rel: String,
    /// The pipeline file's text (shipped in a ConfigMap).
    pub pipeline_text: String,
    /// Arguments every `run-task` gets (store, `-P` overrides).
    pub args: Vec<String>,
    /// A Secret to load as environment variables (store credentials).
    pub env_secret: Option<String>,
}

fn k8s_name(s: &str) -> String {
    let mut out: String = s
        .to_ascii_lowercase()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    out.truncate(52);
    out.trim_matches('-').to_owned()
}

/// The Kubernetes objects `affmap export k8s` writes, as serde values: each is serialised as
/// one JSON document (JSON is YAML, and `kubectl apply -f` reads a `---`-separated stream
/// of them), fields in the order declared here.
mod k8s {
    use std::collections::BTreeMap;

    use serde::Serialize;

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct Meta {
        pub name: String,
        pub labels: BTreeMap<&'static str, String>,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct ConfigMap {
        pub api_version: &'static str,
        pub kind: &'static str,
        pub metadata: Meta,
        pub data: BTreeMap<String, String>,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct Job {
        pub api_version: &'static str,
        pub kind: &'static str,
        pub metadata: Meta,
        pub spec: JobSpec,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct JobSpec {
        pub completion_mode: &'static str,
        pub completions: usize,
        pub parallelism: usize,
        pub backoff_limit_per_index: u32,
        pub max_failed_indexes: u32,
        pub pod_failure_policy: PodFailurePolicy,
        pub template: PodTemplate,
    }

    #[derive(Serialize)]
    pub struct PodFailurePolicy {
        pub rules: Vec<PodFailureRule>,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct PodFailureRule {
        pub action: &'static str,
        pub on_exit_codes: OnExitCodes,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct OnExitCodes {
        pub container_name: &'static str,
        pub operator: &'static str,
        pub values: Vec<i32>,
    }

    #[derive(Serialize)]
    pub struct PodTemplate {
        pub spec: PodSpec,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct PodSpec {
        pub restart_policy: &'static str,
        pub containers: Vec<Container>,
        pub volumes: Vec<Volume>,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct Container {
        pub name: &'static str,
        pub image: String,
        pub working_dir: String,
        pub command: Vec<String>,
        #[serde(skip_serializing_if = "Vec::is_empty")]
        pub env_from: Vec<EnvFrom>,
        pub volume_mounts: Vec<VolumeMount>,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct EnvFrom {
        pub secret_ref: NameRef,
    }

    #[derive(Serialize)]
    pub struct NameRef {
        pub name: String,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct VolumeMount {
        pub name: &'static str,
        pub mount_path: String,
        pub sub_path: String,
        pub read_only: bool,
    }

    #[derive(Serialize)]
    #[serde(rename_all = "camelCase")]
    pub struct Volume {
        pub name: &'static str,
        pub config_map: NameRef,
    }
}

/// One object as a pretty-printed JSON document. Serialising these structs cannot fail
/// (every map key is a string).
fn json_doc<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string_pretty(v).unwrap_or_default()
}

/// A YAML stream: a ConfigMap with the pipeline file, and one Indexed Job per stage
/// (`completions` = its number of tasks), each document a JSON object built from serde
/// values (the private `k8s` module). Kubernetes has no dependencies between Jobs, so every
/// task polls for its inputs (`run-task --wait-for-inputs`); exit codes 2 and 65 fail the
/// index at once instead of retrying it (`podFailurePolicy`).
pub fn k8s_manifest(spec: &PipelineSpec, o: &K8sOptions) -> String {
    use std::collections::BTreeMap;

    let base = k8s_name(&format!("affmap-{}", spec.name));
    let cm = format!("{base}-pipeline");
    let file_name = std::path::Path::new(&o.pipeline_rel)
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_else(|| "pipeline.toml".into());
    let rel_dir = std::path::Path::new(&o.pipeline_rel)
        .parent()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    let mount_dir = if rel_dir.is_empty() {
        format!("{}/.affmap-pipeline", o.workdir.trim_end_matches('/'))
    } else {
        format!("{}/{rel_dir}", o.workdir.trim_end_matches('/'))
    };
    let pipeline_path = format!("{mount_dir}/{file_name}");
    let labels = |stage: Option<(&str, String)>| {
        let mut l = BTreeMap::from([
            ("app.kubernetes.io/name", "affmap".to_owned()),
            ("affmap/pipeline", spec.name.clone()),
        ]);
        if let Some((name, level)) = stage {
            l.insert("affmap/stage", name.to_owned());
            l.insert("affmap/level", level);
        }
        l
    };
    let mut docs: Vec<String> = Vec::with_capacity(spec.stages.len() + 1);
    docs.push(json_doc(&k8s::ConfigMap {
        api_version: "v1",
        kind: "ConfigMap",
        metadata: k8s::Meta {
            name: cm.clone(),
            labels: labels(None),
        },
        data: BTreeMap::from([(file_name.clone(), o.pipeline_text.clone())]),
    }));
    for st in &spec.stages {
        let completions = match st.mode {
            Mode::PerScene => spec.scene_batches,
            Mode::DatasetWide => 1,
        };
        let mut command = vec![
            o.affmap.clone(),
            "run-task".into(),
            pipeline_path.clone(),
            "--stage".into(),
            st.name.clone(),
            "--wait-for-inputs".into(),
            "86400".into(),
        ];
        command.extend(o.args.iter().cloned());
        docs.push(json_doc(&k8s::Job {
            api_version: "batch/v1",
            kind: "Job",
            metadata: k8s::Meta {
                name: k8s_name(&format!("{base}-{}", st.name)),
                labels: labels(Some((&st.name, st.level.to_string()))),
            },
            spec: k8s::JobSpec {
                completion_mode: "Indexed",
                completions,
                parallelism: completions,
                backoff_limit_per_index: 3,
                max_failed_indexes: 0,
                pod_failure_policy: k8s::PodFailurePolicy {
                    rules: vec![k8s::PodFailureRule {
                        action: "FailIndex",
                        on_exit_codes: k8s::OnExitCodes {
                            container_name: "affmap",
                            operator: "In",
                            values: vec![2, 65],
                        },
                    }],
                },
                template: k8s::PodTemplate {
                    spec: k8s::PodSpec {
                        restart_policy: "Never",
                        containers: vec![k8s::Container {
                            name: "affmap",
                            image: o.image.clone(),
                            working_dir: o.workdir.clone(),
                            command,
                            env_from: o
                                .env_secret
                                .iter()
                                .map(|s| k8s::EnvFrom {
                                    secret_ref: k8s::NameRef { name: s.clone() },
                                })
                                .collect(),
                            volume_mounts: vec![k8s::VolumeMount {
                                name: "pipeline",
                                mount_path: pipeline_path.clone(),
                                sub_path: file_name.clone(),
                                read_only: true,
                            }],
                        }],
                        volumes: vec![k8s::Volume {
                            name: "pipeline",
                            config_map: k8s::NameRef { name: cm.clone() },
                        }],
                    },
                },
            },
        }));
    }
    format!(
        "# Generated by `affmap export k8s` for pipeline {:?}: {} Indexed Jobs, one per stage.\n\
         # Apply all at once; each task waits for its inputs in the store. Store credentials come\n\
         # from the Secret named in envFrom (if any).\n{}\n",
        spec.name,
        spec.stages.len(),
        docs.join("\n---\n")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoting() {
        assert_eq!(shell_quote("abc/d.toml"), "abc/d.toml");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote(""), "''");
        assert_eq!(k8s_name("affmap-Demo_x.y"), "affmap-demo-x-y");
    }
}
