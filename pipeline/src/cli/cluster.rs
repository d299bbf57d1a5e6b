//! `affmap export slurm|k8s`: a cluster job definition that runs the pipeline task by task.

use super::*;

pub(super) fn cmd_export(registry: &Registry, a: &ExportArgs) -> Result<ExitCode, Fail> {
    let spec = load(registry, &a.common)?;
    let file = std::fs::canonicalize(&a.common.file)
        .map_err(|e| Fail::Usage(format!("{}: {e}", a.common.file.display())))?;
    // What every task must be given to see the same pipeline as this command.
    let mut args: Vec<String> = Vec::new();
    for o in &a.common.set {
        args.push("-P".into());
        args.push(o.to_string());
    }
    if let Some(url) = &spec.store_url {
        args.push("--store".into());
        args.push(url.clone());
    }
    let text = match a.target {
        ExportTarget::Slurm => {
            let affmap = match &a.affmap {
                Some(p) => p.clone(),
                None => std::env::current_exe()
                    .and_then(std::fs::canonicalize)
                    .map_err(|e| Fail::Other(format!("cannot find the affmap binary: {e}")))?
                    .display()
                    .to_string(),
            };
            let store_dir = std::path::absolute(&spec.store_path)
                .unwrap_or_else(|_| spec.store_path.clone())
                .display()
                .to_string();
            if spec.store_url.is_none() {
                // A directory store works when every node mounts it at the same path.
                args.extend(["--store".into(), store_dir]);
            } else if a.common.cache_dir.is_some() {
                args.extend(["--cache-dir".into(), store_dir]);
            }
            let log_dir = a
                .log_dir
                .clone()
                .unwrap_or_else(|| spec.base_dir.join(".affmap/slurm"));
            crate::cluster::slurm_script(
                &spec,
                &crate::cluster::SlurmOptions {
                    affmap,
                    file,
                    args,
                    sbatch_args: a.sbatch_arg.clone(),
                    log_dir: std::path::absolute(&log_dir).unwrap_or(log_dir),
                },
            )
            .map_err(|e| Fail::Other(format!("the Slurm script template: {e:#}")))?
        }
        ExportTarget::K8s => {
            let text = std::fs::read_to_string(&file)
                .map_err(|e| Fail::Usage(format!("{}: {e}", file.display())))?;
            let rel = file
                .strip_prefix(std::env::current_dir().unwrap_or_default())
                .map(Path::to_path_buf)
                .unwrap_or_else(|_| PathBuf::from(file.file_name().unwrap_or_default()));
            crate::cluster::k8s_manifest(
                &spec,
                &crate::cluster::K8sOptions {
                    affmap: a.affmap.clone().unwrap_or_else(|| "affmap".into()),
                    image: a.image.clone(),
                    workdir: a.workdir.clone(),
                    pipeline_rel: rel.display().to_string(),
                    pipeline_text: text,
                    args,
                    env_secret: a.env_secret.clone(),
                },
            )
        }
    };
    match &a.output {
        Some(p) => {
            crate::cache::store::write_atomic(p, text.as_bytes())
                .map_err(|e| Fail::Other(e.to_string()))?;
            #[cfg(unix)]
            if matches!(a.target, ExportTarget::Slurm) {
                use std::os::unix::fs::PermissionsExt as _;
                let _ = std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755));
            }
        }
        None => {
            let mut o = out();
            o.write_all(text.as_bytes())?;
        }
    }
    Ok(ExitCode::SUCCESS)
}
