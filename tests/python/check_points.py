"""A voxel grid's points.arrow in pyarrow: rows in voxel order, inside the grid, unit or zero
normals, and the metadata's point count equal to the sum of the `points` column."""
import json
import sys

import pyarrow.ipc as ipc

t = ipc.open_file(sys.argv[1]).read_all()
meta = json.loads(t.schema.metadata[b"affmap.points"])
voxel = t.column("voxel").to_pylist()
nx, ny, nz = meta["dims"]
assert len(voxel) > 1000, len(voxel)
assert voxel == sorted(voxel) and voxel[-1] < nx * ny * nz, "voxels out of order or range"
assert meta["points_kept"] == sum(t.column("points").to_pylist()), meta
for i in range(0, len(voxel), 97):
    n = [t.column(c)[i].as_py() for c in ("normal_x", "normal_y", "normal_z")]
    norm = sum(x * x for x in n) ** 0.5
    assert norm < 1e-6 or abs(norm - 1) < 1e-4, (i, n)
    # The point lies in the voxel its row names.
    k, v, o = voxel[i], meta["voxel_size_m"], meta["origin_m"]
    idx = (k // (ny * nz), (k // nz) % ny, k % nz)
    for a, c in enumerate(("x_m", "y_m", "z_m")):
        x = t.column(c)[i].as_py()
        lo = o[a] + idx[a] * v
        assert lo - 1e-4 <= x <= lo + v + 1e-4, (i, c, x, lo)
print("points.arrow ok:", len(voxel), "entries")
