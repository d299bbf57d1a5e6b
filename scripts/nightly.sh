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
# pipeline file) as <UTC time>-<random>.json and .log, with latest.json pointing at the newest.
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
# One id per start: the UTC second and a random suffix from mktemp, which creates the log
# exclusively (O_EXCL), so two starts in the same second never share a file — not even in a
# container, where every start may have the same pid.
stamp=$(date -u +%Y%m%dT%H%M%SZ)
log=$(mktemp "$dir/$stamp-XXXXXXXX.log") || exit 2
id=$(basename "$log" .log)
json=$dir/$id.json
# The summary is written under a temporary name and renamed when affmap has finished, so a
# summary file is always complete (a killed run leaves only its .partial).
"$affmap" run "$file" --no-wait --json -q "$@" >"$json.partial" 2>"$log"
code=$?
mv -f "$json.partial" "$json"
# latest.json: a symbolic link replaced in one rename, only ever pointing at a complete,
# non-empty summary.
point_latest() {
    if [ -s "$json" ]; then
        ln -sfn "$id.json" "$dir/.latest.$id" && mv -Tf "$dir/.latest.$id" "$dir/latest.json"
    fi
}
case $code in
    0) point_latest ;;
    3) # Skipped: only this start's own files were written (its log stays, as the record);
       # its empty summary goes.
       echo "$(date -u +%FT%TZ) $id skipped: another affmap run holds the store lock" >>"$dir/skipped.log"
       rm -f "$json" ;;
    *) point_latest
       echo "affmap run $file failed (exit $code): see $log" >&2 ;;
esac
exit $code
