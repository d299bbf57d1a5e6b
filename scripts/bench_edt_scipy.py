"""Time scipy.ndimage.distance_transform_edt on the grids `cargo bench --bench edt` wrote,
the reference figure affmap's exact EDT is measured against.

Usage: python3 scripts/bench_edt_scipy.py   (after cargo bench -p affmap-stages --bench edt)
"""
import json
import pathlib
import time

import numpy as np
from scipy import ndimage

root = pathlib.Path(__file__).resolve().parent.parent / "target"
for voxel in ("0.1", "0.05"):
    meta = json.loads((root / f"edt_bench_{voxel}.json").read_text())
    occ = np.fromfile(root / f"edt_bench_{voxel}.u8", dtype=np.uint8).reshape(meta["dims"]).astype(bool)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        ndimage.distance_transform_edt(~occ, sampling=meta["voxel"])
        best = min(best, time.perf_counter() - t0)
    n = occ.size
    print(f"scipy edt {voxel} m {meta['dims']}: {best * 1e3:.1f} ms, {n / best / 1e6:.1f} M voxels/s")
