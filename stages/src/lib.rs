//! affmap's stage kinds. Each stage kind has a folder named after its `kind`, the stage in its
//! `stage.rs`; [`registry`] lists them all. Depends on the `pipeline` engine, never the reverse.
//!
//! Layers: [`core`] is the shared vocabulary (affordances, skeletons, geometry, figures, tables,
//! the typed files stages hand each other) and imports no stage; [`learn`] is the learning
//! library (solvers, methods, model files, metrics) the learning stages share; a stage reads
//! another stage's output only through `core`'s formats or `learn`'s model and evaluation
//! files, never through the other stage's module.

// Unused dependencies are kept out: a dependency the library no longer uses warns (and
// fails CI, which denies warnings). Test builds are exempt: they also link dev-dependencies.
#![cfg_attr(not(test), warn(unused_crate_dependencies))]

pub mod core;
pub mod learn;

pub mod affordance_map;
pub mod bundle;
pub mod evaluate;
pub mod featurise;
pub mod ingest_mcap;
pub mod ingest_scan;
pub mod label;
pub mod object_labels;
pub mod object_search;
pub mod report;
pub mod show;
pub mod split;
pub mod synth_scenes;
pub mod train;
pub mod voxelise;

use pipeline::Registry;

/// The `affmap` command line: the engine's CLI with every stage kind and the stages' own
/// subcommands (`affmap synth`, `affmap skeletons`, `affmap diff`).
pub fn cli_main() -> std::process::ExitCode {
    pipeline::cli::main(
        registry(),
        vec![
            synth_scenes::cli_extension(),
            featurise::prototypes::skeletons_extension(),
            report::diff::extension(),
            show::extension(),
            label::extension(),
        ],
    )
}

/// This process's peak resident memory (VmHWM) in MiB, 0 where /proc is unavailable. For
/// benchmarks and run summaries.
pub fn peak_rss_mb() -> f64 {
    status_mb("VmHWM:")
}

/// This process's resident memory now (VmRSS) in MiB, 0 where /proc is unavailable.
pub fn rss_mb() -> f64 {
    status_mb("VmRSS:")
}

/// A kB field of `/proc/self/status`, in MiB.
fn status_mb(field: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .unwrap_or(0.0)
        / 1024.0
}

/// Every stage kind the `affmap` binary knows.
pub fn registry() -> Registry {
    Registry::new()
        .with::<synth_scenes::SynthScenes>()
        .with::<ingest_mcap::IngestMcap>()
        .with::<ingest_scan::IngestScan>()
        .with::<voxelise::Voxelise>()
        .with::<featurise::stage::Featurise>()
        .with::<split::Split>()
        .with::<train::Train>()
        .with::<evaluate::Evaluate>()
        .with::<report::Report>()
        .with::<affordance_map::AffordanceMap>()
        .with::<bundle::Bundle>()
        .with::<object_labels::ObjectLabels>()
        .with::<object_search::ObjectSearch>()
}
