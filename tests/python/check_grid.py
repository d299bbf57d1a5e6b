"""Load an affmap grid.arrow with pyarrow and polars and check it independently.

Usage: check_grid.py GRID.arrow OCCUPIED_COUNT
Reshapes each column to (nx, ny, nz) from the affmap.grid metadata, checks the occupied count,
and recomputes the distance transform with scipy.ndimage.distance_transform_edt.
"""
import json
import sys

import numpy as np
import polars as pl
import pyarrow as pa
from scipy import ndimage


def main() -> int:
    path, want = sys.argv[1], int(sys.argv[2])
    table = pa.ipc.open_file(path).read_all()
    meta = json.loads(table.schema.metadata[b"affmap.grid"])
    nx, ny, nz = meta["dims"]
    occ = table.column("occupied").to_numpy(zero_copy_only=False).reshape(nx, ny, nz)
    dt = table.column("dt_m").to_numpy().reshape(nx, ny, nz)
    if pl.read_ipc(path).height != nx * ny * nz:
        print("polars reads a different row count")
        return 1
    if int(occ.sum()) != want:
        print(f"occupied voxels: {occ.sum()} != {want}")
        return 1
    ref = ndimage.distance_transform_edt(~occ, sampling=meta["voxel_size_m"])
    err = float(np.abs(ref - dt).max())
    if err > 1e-5:
        print(f"dt_m differs from scipy by up to {err} m")
        return 1
    print(f"grid {nx}x{ny}x{nz}, {want} occupied, DT matches scipy (max error {err:.2e} m)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
