//! The `affmap` binary: the engine's CLI with every stage kind registered.

fn main() -> std::process::ExitCode {
    stages::cli_main()
}
