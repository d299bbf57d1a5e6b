//! The real `affmap` command line, built inside the end-to-end test crate so its tests can run
//! it (cargo only exposes binaries of the same package to integration tests).

fn main() -> std::process::ExitCode {
    stages::cli_main()
}
