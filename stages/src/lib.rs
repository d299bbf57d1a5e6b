//! affmap's stage kinds. Each module implements one `kind`; [`registry`] lists them all.
//! Depends on the `pipeline` engine, never the reverse.
//!
//! Shared pieces: [`ros`] (CDR, PointCloud2/TF messages, the TF buffer), [`mcapio`] (reading
//! and writing MCAP), [`cloud`] (the scene-cloud Parquet format), [`geom`] (frame and heading
//! conventions).

pub mod cloud;
pub mod featurise;
pub mod geom;
pub mod ingest_mcap;
pub mod learn;
pub mod mcapio;
pub mod report;
pub mod ros;
pub mod search;
pub mod synth;
pub mod voxelise;

use pipeline::Registry;

/// The `affmap` command line: the engine's CLI with every stage kind and the stages' own
/// subcommands (`affmap synth`).
pub fn cli_main() -> std::process::ExitCode {
    pipeline::cli::main(
        registry(),
        vec![
            synth::cli_extension(),
            synth::skeletons_extension(),
            report::diff::extension(),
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
        .with::<synth::SynthScenes>()
        .with::<ingest_mcap::IngestMcap>()
        .with::<voxelise::Voxelise>()
        .with::<featurise::stage::Featurise>()
        .with::<learn::split::Split>()
        .with::<learn::train::Train>()
        .with::<learn::evaluate::Evaluate>()
        .with::<report::Report>()
        .with::<learn::affordance_map::AffordanceMap>()
        .with::<learn::bundle::Bundle>()
        .with::<search::ObjectSearch>()
}
