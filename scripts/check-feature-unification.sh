#!/usr/bin/env bash
# Fails when a crate that the README's first command (`cargo run --release --bin affmap`)
# compiles would be compiled again, with other features, by the test command
# (`cargo test --workspace --release`): Cargo unifies features per build, so a dev-dependency
# that turns on a feature of a shared crate rebuilds it and everything above it. The fix is to
# turn that feature on in the workspace Cargo.toml as well (see the note above `bitflags`).
# Arguments: the test command's feature flags (scripts/test.sh passes `--features
# affmap-tests/mpi` where MPI is installed): affmap's own crates are then rebuilt with `mpi`
# on by design, so they are left out of the comparison; every dependency must still match.
set -euo pipefail
cd "$(dirname "$0")/.."
features() {
    # "name version<TAB>[features]" per crate of the build.
    cargo tree --locked "$@" --prefix none --no-dedupe --format '{p}	[{f}]' \
        | sed 's/ (.*)\t/\t/' | sort -u
}
run=$(features -p affmap-stages -e normal,build | grep -v '^affmap-')
test=$(features --workspace "$@" -e normal,build,dev | grep -v '^affmap-')
# A crate can be built twice in one build (for the host, as a build dependency, and for the
# target), so each side is a set of feature lists per crate; every list of the binary's must be
# among the test build's (a list only the test build has is one more compilation beside them,
# e.g. the MPI bindings' code generator's own regex, not a rebuild of the binary's).
differ=$(awk -F'\t' 'NR == FNR { a[$1] = a[$1] " " $2; next } { b[$1] = b[$1] " " $2 }
    END { for (k in a) if (k in b) {
        n = split(a[k], l, " "); miss = 0
        for (i = 1; i <= n; i++) if (index(b[k] " ", " " l[i] " ") == 0) miss = 1
        if (miss) print "  " k ":" a[k] " in the binary," b[k] " in the test build" } }' \
    <(printf '%s\n' "$run") <(printf '%s\n' "$test"))
if [ -n "$differ" ]; then
    echo "check-feature-unification: the test command would recompile these crates (and" >&2
    echo "everything above them) with other features than the README's first command:" >&2
    printf '%s\n' "$differ" >&2
    exit 1
fi
echo "feature unification: the test build reuses all $(printf '%s\n' "$run" | wc -l) crates of the release binary"
