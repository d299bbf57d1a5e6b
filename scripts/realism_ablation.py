#!/usr/bin/env python3
"""The realism ablation (issue 48, item 3): what each of synth_scenes' realism knobs does to
k-fold F1 on the generated rooms and to F1 on the real office held out.

Runs configs/realism.toml (the demo's data, two learners) once per variant, each under its
own pipeline name (so each keeps its own refs and report, reports/realism_<variant>/), with
`-P` overrides:

- `tidy_placement`: the tidy preset labelled where the generator put things (the generator as
  it was before the preset);
- `tidy_rules`: the tidy preset labelled by the object rules;
- `realistic`: the realistic preset (the demo's), by the rules;
- `no_<knob>`: the realistic preset with one knob at its tidy value.

Then writes one Markdown table (stdout, and --out if given): per variant, method and
affordance, the pooled k-fold test F1 at the method's primary operating point with its
room-bootstrap 95 % interval, the positives, and the office's sitting-working F1 (the only
affordance the office has positives for).

    python3 scripts/realism_ablation.py [--only v1,v2] [--out FILE]

About 2–4 minutes per variant on a 2-core machine (artefacts a variant shares with another
run are cache hits: the `realistic` variant is the demo's own).
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "configs" / "realism.toml"

TIDY = {
    "free_yaw": "false",
    "wall_yaw_jitter_deg": "0.0",
    "spare_chairs": "[0, 0]",
    "surface_clutter": "0.0",
    "distractors": "[0, 0]",
    "notched_rooms": "0.0",
    "viewpoints": "0",
}

VARIANTS = {
    "tidy_placement": [
        'stages.rooms.params.realism={ preset = "tidy" }',
        'dataset.scenes.synthetic.labels.stage="rooms.labels"',
    ],
    "tidy_rules": ['stages.rooms.params.realism={ preset = "tidy" }'],
    "realistic": [],
}
for knob, value in TIDY.items():
    VARIANTS[f"no_{knob}"] = [f"stages.rooms.params.realism.{knob}={value}"]


def affmap() -> list:
    exe = os.environ.get("AFFMAP") or str(REPO / "target" / "release" / "affmap")
    if Path(exe).exists():
        return [exe]
    return ["cargo", "run", "--release", "-q", "--bin", "affmap", "--"]


def primary_rules(r: dict) -> dict:
    """(train stage, affordance) -> its models' primary threshold rule (results.json's
    per_fold `rule`; a stage's final model has its folds' rule)."""
    return {(f["name"], f["affordance"]): f["rule"] for f in r["per_fold"]}


def point(s: dict, rule: str) -> dict:
    return next(p for p in s["points"] if p["rule"] == rule)


def rows(variant: str) -> list:
    r = json.loads((REPO / "reports" / f"realism_{variant}" / "results.json").read_text())
    rules = primary_rules(r)
    positives = {i["affordance"]: i["positives"] for i in r["imbalance"]}
    office = {}
    for h in r.get("held_out", []):
        for s in h["summary"]:
            office[(s["name"], s["affordance"])] = point(s, rules[(s["name"], s["affordance"])])
    out = []
    for s in r["summary"]:
        p = point(s, rules[(s["name"], s["affordance"])])
        o = office.get((s["name"], s["affordance"]))
        out.append(
            (
                variant,
                s["name"],
                s["affordance"],
                p["pooled_f1"],
                p["pooled_f1_ci"],
                positives.get(s["affordance"]),
                o,
            )
        )
    return out


def fmt(f, ci) -> str:
    return f"{f:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="comma-separated variants (default: all)")
    ap.add_argument("--out", help="also write the table here")
    a = ap.parse_args()
    names = a.only.split(",") if a.only else list(VARIANTS)
    for n in names:
        if n not in VARIANTS:
            sys.exit(f"no variant {n!r}; the variants: {', '.join(VARIANTS)}")
    for n in names:
        cmd = affmap() + ["run", str(CONFIG), "-q", "-P", f'name="realism_{n}"']
        for o in VARIANTS[n]:
            cmd += ["-P", o]
        print(f"== {n}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True, cwd=REPO)
    lines = [
        "| variant | method | affordance | k-fold F1 [95 % CI] | positives | office F1 [95 % CI] |",
        "|---|---|---|---:|---:|---:|",
    ]
    for n in names:
        for v, m, aff, f, ci, pos, o in rows(n):
            office = fmt(o["pooled_f1"], o["pooled_f1_ci"]) if o and aff == "sitting_working" else "—"
            lines.append(f"| {v} | {m} | {aff} | {fmt(f, ci)} | {pos} | {office} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
