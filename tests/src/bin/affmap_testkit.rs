//! The affmap CLI with the engine's test stage kinds registered (see the crate docs).

fn main() -> std::process::ExitCode {
    pipeline::cli::main(affmap_tests::registry(), vec![])
}
