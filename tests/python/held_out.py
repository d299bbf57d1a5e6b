"""Checks of a split that holds a source out, read with pyarrow (tests/tests/held_out.rs).

  held_out.py assignment SPLIT_DIR SCENE...   the held-out scenes have role held_out, no fold
  held_out.py table EVALUATION_DIR            held_out.parquet agrees with evaluation.json
  held_out.py drop-first-row LABELS.parquet   rewrite a label file without its first row
"""
import json
import math
import sys

import pyarrow.parquet as pq


def assignment(split_dir, scenes):
    rows = pq.read_table(f"{split_dir}/assignment.parquet").to_pylist()
    held = [r for r in rows if r["role"] == "held_out"]
    assert sorted(r["scene"] for r in held) == sorted(scenes), held
    assert all(r["fold"] is None for r in held), held
    assert all(r["fold"] is not None for r in rows if r["role"] != "held_out"), rows


def table(ev_dir):
    rows = pq.read_table(f"{ev_dir}/held_out.parquet").to_pylist()
    with open(f"{ev_dir}/evaluation.json") as f:
        ev = json.load(f)
    results = [r for h in ev["held_out"] for r in h["results"]]
    assert len(rows) == sum(len(r["points"]) for r in results), len(rows)
    primary = [x for x in rows if x["primary"]]
    assert len(primary) == len(results), (len(primary), len(results))
    # F1 is NaN in the table where the source holds no positive (evaluation.json keeps the
    # counts' convention, 1 for an empty table).
    def f1(r):
        t = r["test"]
        return t["f1"] if t["tp"] + t["fn_"] > 0 else "undefined"
    want = sorted((r["name"], r["affordance"], f1(r)) for r in results)
    got = sorted((x["name"], x["affordance"], "undefined" if math.isnan(x["f1"]) else x["f1"])
                 for x in primary)
    assert got == want, (got, want)
    for x in rows:
        assert x["source"] == "other" and x["scenes"] == 3, x
        if not math.isnan(x["f1"]):
            assert x["f1_ci_low"] <= x["f1"] + 1e-12 and x["f1"] <= x["f1_ci_high"] + 1e-12, x


def drop_first_row(path):
    t = pq.read_table(path)
    pq.write_table(t.slice(1), path)


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    if cmd == "assignment":
        assignment(args[0], args[1:])
    elif cmd == "table":
        table(args[0])
    elif cmd == "drop-first-row":
        drop_first_row(args[0])
    else:
        sys.exit(f"unknown command {cmd!r}")
