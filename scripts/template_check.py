#!/usr/bin/env python3
"""The template-matcher check (issue 48): how well a nearest-prototype matcher with no
learning scores on a pipeline's folds, beside the learned models.

Every training room's positive poses are templates. A pose's score is minus its distance
(features standardised on the training rooms) to the nearest template from another room.
The threshold is the one with the best F1 over the training rooms' poses, each scored
against the other training rooms' templates (leave one room out); the test rooms are then
scored against every training room's templates. F1 is pooled over the folds' test rooms, at
the same operating point the report's Table 3 calls "tuned" (the threshold best on data
that is not the test rooms).

Reads a finished run's store (after `affmap run <pipeline>`):

    python3 scripts/template_check.py configs/.affmap/store demo [split] [features]

and prints one line per affordance: test poses, positives, predicted, P, R, F1.
Needs pyarrow and numpy (tests/python/requirements.txt).
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

POSE = {"scene", "ix", "iy", "iz", "itheta", "x_m", "y_m", "z_m", "theta_rad"}


def out_dir(store: Path, ref: Path) -> Path:
    r = json.loads(ref.read_text())
    k = r["key"]
    return store / "objects" / r["kind"] / k[:2] / k / "out"


def best_threshold(scores: np.ndarray, y: np.ndarray) -> float:
    order = np.argsort(-scores, kind="stable")
    s, t = scores[order], y[order]
    tp = np.cumsum(t)
    k = np.arange(1, len(s) + 1)
    f1 = 2 * tp / (k + t.sum())
    # Cut only between distinct scores.
    last = np.r_[s[1:] != s[:-1], True]
    f1 = np.where(last, f1, -1)
    i = int(np.argmax(f1))
    return float(s[i])


def nearest(q: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """Each row of q's squared distance to its nearest template (chunked)."""
    if len(templates) == 0:
        return np.full(len(q), np.inf)
    out = np.empty(len(q))
    tt = (templates**2).sum(1)
    for a in range(0, len(q), 4096):
        b = q[a : a + 4096]
        d = (b**2).sum(1)[:, None] - 2 * b @ templates.T + tt[None, :]
        out[a : a + 4096] = d.min(1)
    return out


def main() -> None:
    store = Path(sys.argv[1])
    name = sys.argv[2]
    split_stage = sys.argv[3] if len(sys.argv) > 3 else "split"
    feat_stage = sys.argv[4] if len(sys.argv) > 4 else "features"
    refs = store / "refs" / name
    split = out_dir(store, refs / f"{split_stage}.json") / "split"
    assign = pq.read_table(split / "assignment.parquet").to_pylist()
    pos = pq.read_table(split / "positives.parquet").to_pylist()
    positives = defaultdict(set)
    for p in pos:
        positives[(p["affordance"], p["scene"])].add(p["row"])
    folds = defaultdict(lambda: defaultdict(list))
    for a in assign:
        if a["fold"] is not None:
            folds[a["fold"]][a["role"]].append(a["scene"])
    affs = sorted({p["affordance"] for p in pos})
    for aff in affs:
        cache = {}

        def room(scene: str):
            if scene not in cache:
                d = out_dir(store, refs / feat_stage / f"{scene}.json")
                f = d / "features" / aff / "part-00000.parquet"
                meta = json.loads(pq.ParquetFile(f).metadata.metadata[b"affmap.features"])
                t = pq.read_table(f)
                cols = [
                    c
                    for c in t.column_names
                    if c not in POSE and c not in ("normal_index", "normal_value")
                ]
                dense = np.column_stack([t[c].to_numpy().astype(np.float64) for c in cols])
                # The sparse normal cube, densified: component = value / 127.
                normals = np.zeros((t.num_rows, len(meta["normal_names"])))
                idx = t["normal_index"].combine_chunks()
                val = t["normal_value"].combine_chunks()
                rows = np.repeat(np.arange(t.num_rows), np.diff(idx.offsets.to_numpy()))
                normals[rows, idx.values.to_numpy().astype(np.int64)] = (
                    val.values.to_numpy().astype(np.float64) / 127.0
                )
                x = np.hstack([dense, normals])
                y = np.zeros(len(x), bool)
                y[list(positives[(aff, scene)])] = True
                cache[scene] = (x, y)
            return cache[scene]

        tp = fp = fn = 0
        n = 0
        for f in sorted(folds):
            train = folds[f]["train"] + folds[f].get("validation", [])
            test = folds[f]["test"]
            xs = np.vstack([room(s)[0] for s in train])
            mu, sd = xs.mean(0), xs.std(0)
            sd[sd == 0] = 1.0
            z = {s: (room(s)[0] - mu) / sd for s in train + test}
            tmpl = {s: z[s][room(s)[1]] for s in train}
            sc, ys = [], []
            for s in train:
                others = np.vstack([tmpl[o] for o in train if o != s] or [np.empty((0, xs.shape[1]))])
                sc.append(-nearest(z[s], others))
                ys.append(room(s)[1])
            thr = best_threshold(np.concatenate(sc), np.concatenate(ys))
            every = np.vstack([tmpl[s] for s in train])
            for s in test:
                pred = -nearest(z[s], every) >= thr
                y = room(s)[1]
                tp += int((pred & y).sum())
                fp += int((pred & ~y).sum())
                fn += int((~pred & y).sum())
                n += len(y)
        p = tp / (tp + fp) if tp + fp else float("nan")
        r = tp / (tp + fn) if tp + fn else float("nan")
        f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan")
        print(
            f"{aff}: {n} test poses, {tp + fn} positives, {tp + fp} predicted, "
            f"P {p:.3f} R {r:.3f} F1 {f1:.3f}"
        )


if __name__ == "__main__":
    main()
