#!/usr/bin/env bash
# Nightly reprocessing, for cron: run a pipeline, keep its JSON summary and log, and exit
# with affmap's code so cron mail / monitoring sees failures.
#
#   scripts/nightly.sh PIPELINE.toml [affmap run options...]
#
# Only what changed since the last run is rebuilt (a label edit reruns the label-dependent
# stages only; nothing changed: every job is a cache hit). A run still going when the next
# one starts is not waited for: the newcomer exits 3 at once (--no-wait) and is logged as
# skipped. Summaries go to $AFFMAP_NIGHTLY_DIR (default: .affmap/nightly beside the
# pipeline file) as <UTC time>.json and .log, with latest.json pointing at the newest.
# $AFFMAP is the binary to run (default: affmap on PATH).
set -uo pipefail
if [ $# -lt 1 ]; then
    echo "usage: $0 PIPELINE.toml [affmap run options...]" >&2
    exit 2
fi
file=$1
shift
affmap=${AFFMAP:-affmap}
dir=${AFFMAP_NIGHTLY_DIR:-$(dirname "$file")/.affmap/nightly}
mkdir -p "$dir" || exit 2
stamp=$(date -u +%Y%m%dT%H%M%SZ)
"$affmap" run "$file" --no-wait --json -q "$@" >"$dir/$stamp.json" 2>"$dir/$stamp.log"
code=$?
case $code in
    0) ln -sfn "$stamp.json" "$dir/latest.json" ;;
    3) echo "$(date -u +%FT%TZ) skipped: another affmap run holds the store lock" >>"$dir/skipped.log"
       rm -f "$dir/$stamp.json" ;;
    *) ln -sfn "$stamp.json" "$dir/latest.json"
       echo "affmap run $file failed (exit $code): see $dir/$stamp.log" >&2 ;;
esac
exit $code
