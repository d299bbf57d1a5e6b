#!/usr/bin/env bash
# Fails when a crate that the README's first command (`cargo run --release --bin affmap`)
# compiles would be compiled again, with other features, by the test command
# (`cargo test --workspace --release`): Cargo unifies features per build, so a dev-dependency
# that turns on a feature of a shared crate rebuilds it and everything above it. The fix is to
# turn that feature on in the workspace Cargo.toml as well (see the note above `bitflags`).
set -euo pipefail
cd "$(dirname "$0")/.."
features() {
    # "name version<TAB>[features]" per crate of the build.
    cargo tree --locked "$@" --prefix none --no-dedupe --format '{p}	[{f}]' \
        | sed 's/ (.*)\t/\t/' | sort -u
}
run=$(features -p affmap-stages -e normal,build)
test=$(features --workspace -e normal,build,dev)
# A crate can be built twice in one build (for the host, as a build dependency, and for the
# target), so each side is a set of feature lists per crate; the sets must be equal.
differ=$(awk -F'\t' 'NR == FNR { a[$1] = a[$1] " " $2; next } { b[$1] = b[$1] " " $2 }
    END { for (k in a) if ((k in b) && a[k] != b[k])
        print "  " k ":" a[k] " in the binary," b[k] " in the test build" }' \
    <(printf '%s\n' "$run") <(printf '%s\n' "$test"))
if [ -n "$differ" ]; then
    echo "check-feature-unification: the test command would recompile these crates (and" >&2
    echo "everything above them) with other features than the README's first command:" >&2
    printf '%s\n' "$differ" >&2
    exit 1
fi
echo "feature unification: the test build reuses all $(printf '%s\n' "$run" | wc -l) crates of the release binary"
