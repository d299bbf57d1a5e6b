#!/usr/bin/env bash
# The test suite, exactly as CI runs it (.ci/run calls this script).
# Installs what the tests need beyond Rust (Python readers for the Parquet interop check),
# then runs every crate's tests. Large-data tests and benchmarks are opt-in (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
cargo test --workspace --locked
