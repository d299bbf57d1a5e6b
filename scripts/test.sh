#!/usr/bin/env bash
# The test suite, exactly as CI runs it (.ci/run calls this script).
# Installs what the tests need beyond Rust (Python readers for the Parquet interop check,
# Pillow for the report screenshot check, PyYAML for the Kubernetes manifest check, Debian's
# Chromium to render the report, SeaweedFS, Azurite and Slurm for the object-store and cluster
# tests, OpenMPI and libclang for the training shared over MPI ranks),
# then runs every crate's tests. Large-data tests and benchmarks are opt-in (see docs/benchmarks.md).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
# Headless Chromium renders the benchmark report in the end-to-end test (Debian's package).
if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        apt-get install -y -qq chromium >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }
    else
        echo "chromium is missing and cannot be installed here (needs root and apt-get)" >&2
        exit 1
    fi
fi
# The object-store tests run against a real S3-compatible server on 127.0.0.1 (SeaweedFS from
# PyPI) and Azure's emulator (Azurite from npm), the cluster test against a real single-node Slurm (Debian's slurmctld, slurmd, munge;
# root only). The tests start both themselves if needed; starting them here fails early.
eval "$(bash scripts/s3-up.sh)"
eval "$(bash scripts/azurite-up.sh)"
if [ "$(id -u)" = 0 ]; then
    bash scripts/slurm-up.sh >/dev/null
fi
# MPI: the tests build with the `mpi` feature (trainings shared over ranks, run under mpirun
# and as Slurm MPI jobs), which needs an MPI library and libclang for the mpi crate's bindings
# (Debian's OpenMPI, as root). Without them (not root) the suite runs without the feature and
# says so.
FEATURES=()
mpi_ok() { command -v mpirun >/dev/null 2>&1 && command -v mpicc >/dev/null 2>&1 && ls /usr/lib/llvm-*/lib/libclang*.so >/dev/null 2>&1; }
if ! mpi_ok && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get install -y -qq libopenmpi-dev openmpi-bin libclang-dev >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq libopenmpi-dev openmpi-bin libclang-dev >/dev/null; }
fi
if mpi_ok; then
    FEATURES=(--features affmap-tests/mpi)
else
    echo "warning: no MPI (OpenMPI and libclang; installing them needs root and apt-get): testing without the mpi feature" >&2
fi
# The release profile, as the README's first command builds: the dependencies it compiled are
# reused, so on a fresh machine this compiles only affmap's own test targets and the test-only
# dependencies — as long as the two builds unify features alike, which this checks first.
bash scripts/check-feature-unification.sh "${FEATURES[@]}"
# Formatting first: it takes a second and fails fast.
cargo fmt --all --check
cargo test --workspace --locked --release "${FEATURES[@]}"
# Built with MPI above, so once more without it, where it matters: an MPI launch of a task that
# shares its training over ranks is refused with what to do (tests/tests/train_tasks.rs checks
# that message only in a build without the feature).
if [ ${#FEATURES[@]} -gt 0 ]; then
    cargo test --locked --release -p affmap-tests --test train_tasks
fi
# Lints and API docs as gates: warnings fail CI (release profile, so the check reuses the
# build scripts compiled above).
cargo clippy --workspace --all-targets --locked --release "${FEATURES[@]}" -- -D warnings
# And the default build, without MPI (what the README's first command builds).
cargo clippy --workspace --all-targets --locked --release -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --locked --release "${FEATURES[@]}"
