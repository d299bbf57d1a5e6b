//! The `affmap` binary: the engine's CLI with every stage kind registered.

fn main() -> std::process::ExitCode {
    pipeline::cli::main(stages::registry(), vec![stages::synth::cli_extension()])
}
