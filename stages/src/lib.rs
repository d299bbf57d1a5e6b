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
pub mod ros;
pub mod synth;
pub mod voxelise;

use pipeline::Registry;

/// The `affmap` command line: the engine's CLI with every stage kind and the stages' own
/// subcommands (`affmap synth`).
pub fn cli_main() -> std::process::ExitCode {
    pipeline::cli::main(
        registry(),
        vec![synth::cli_extension(), synth::skeletons_extension()],
    )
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
}
