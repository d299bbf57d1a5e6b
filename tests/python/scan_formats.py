"""Exactness check for affmap's scan readers (the ingest_scan stage), against independent
writers and readers: plyfile (PLY), pypcd4 and a hand-written writer (PCD), laspy with lazrs
(LAS/LAZ) and numpy (NPY/NPZ).

    scan_formats.py write DIR   write the scans into DIR
    scan_formats.py check DIR   compare each DIR/<name>.parquet (affmap's scene cloud of
                                DIR/<name>.<ext>) with what the independent library reads back

Every value must be equal: positions as float64 of the stored numbers, colours as 8 bits,
normals as float32, every other property in its stored type under its own name.
"""
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

N = 1000


def rng():
    return np.random.default_rng(7)


def points(r, n=N):
    xyz = r.uniform(-5.0, 5.0, (n, 3))
    rgb = r.integers(0, 256, (n, 3), dtype=np.uint8)
    nrm = r.normal(size=(n, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    label = r.integers(0, 41, n).astype(np.uint16)
    inst = r.integers(-1, 200, n).astype(np.int32)
    quality = r.normal(size=n)
    return xyz, rgb, nrm, label, inst, quality


def write_ply(d):
    from plyfile import PlyData, PlyElement

    r = rng()
    xyz, rgb, nrm, label, inst, quality = points(r)
    dt = [("x", "f4"), ("y", "f4"), ("z", "f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
          ("nx", "f4"), ("ny", "f4"), ("nz", "f4"), ("label", "u2"), ("instance", "i4"),
          ("quality", "f8")]
    v = np.empty(N, dtype=dt)
    v["x"], v["y"], v["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    v["red"], v["green"], v["blue"] = rgb.T
    v["nx"], v["ny"], v["nz"] = nrm.T
    v["label"], v["instance"], v["quality"] = label, inst, quality
    el = PlyElement.describe(v, "vertex")
    PlyData([el], text=True, comments=["affmap test"]).write(str(d / "ply_ascii.ply"))
    PlyData([el], byte_order="<").write(str(d / "ply_le.ply"))
    PlyData([el], byte_order=">").write(str(d / "ply_be.ply"))
    # A mesh without normals: a grid of quads (4-gons) and triangles, an extra element
    # between the vertices and the faces, and a face property before the index list.
    g = 12
    gx, gy = np.meshgrid(np.arange(g, dtype=np.float64), np.arange(g, dtype=np.float64))
    mv = np.empty(g * g, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("scalar_curv", "f4")])
    mv["x"], mv["y"] = gx.ravel() * 0.1, gy.ravel() * 0.1
    mv["z"] = np.sin(gx.ravel()) * 0.05 + gy.ravel() * 0.02
    mv["scalar_curv"] = np.arange(g * g, dtype=np.float32)
    faces = []
    for i in range(g - 1):
        for j in range(g - 1):
            a, b, c, e = i * g + j, i * g + j + 1, (i + 1) * g + j + 1, (i + 1) * g + j
            faces.append([a, b, c, e] if (i + j) % 2 else [a, b, c])
            if not (i + j) % 2:
                faces.append([a, c, e])
    fa = np.empty(len(faces), dtype=[("flags", "u1"), ("vertex_indices", "O")])
    fa["flags"] = 1
    fa["vertex_indices"] = [np.array(f, dtype=np.int32) for f in faces]
    other = np.zeros(2, dtype=[("w", "f4")])
    PlyData([PlyElement.describe(mv, "vertex"), PlyElement.describe(other, "camera"),
             PlyElement.describe(fa, "face", len_types={"vertex_indices": "u1"},
                                 val_types={"vertex_indices": "i4"})],
            byte_order="<").write(str(d / "mesh.ply"))


def pcd_header(fields, sizes, types, counts, n, data, viewpoint="0 0 0 1 0 0 0"):
    return ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
            f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT {viewpoint}\nPOINTS {n}\nDATA {data}\n")


def write_pcd(d):
    from pypcd4 import Encoding, PointCloud

    r = rng()
    xyz, rgb, nrm, label, inst, quality = points(r)
    xyz = xyz.astype(np.float32)
    xyz[3] = np.nan  # a no-return
    packed = PointCloud.encode_rgb(rgb)
    arr = np.empty(N, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("rgb", "f4"), ("normal_x", "f4"),
                             ("normal_y", "f4"), ("normal_z", "f4"), ("label", "u4"), ("curvature", "f4")])
    arr["x"], arr["y"], arr["z"] = xyz.T
    arr["rgb"] = packed
    arr["normal_x"], arr["normal_y"], arr["normal_z"] = nrm.T
    arr["label"] = label
    arr["curvature"] = quality.astype(np.float32)
    pc = PointCloud.from_points([arr[n] for n in arr.dtype.names], arr.dtype.names,
                                [arr.dtype[n].type for n in arr.dtype.names])
    for enc in [Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED]:
        pc.save(str(d / f"pcd_{enc.value}.pcd"), encoding=enc)
    # By hand: an ascii file with a uint32 rgba, an int16, a COUNT 3 field, padding and
    # Windows line endings, and a binary one with int8 / float64 fields.
    rgba = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    h = pcd_header(["x", "y", "z", "rgba", "ring", "hist", "_"], [8, 8, 8, 4, 2, 4, 1],
                   ["F", "F", "F", "U", "I", "F", "U"], [1, 1, 1, 1, 1, 3, 1], N, "ascii")
    lines = [h.replace("\n", "\r\n")]
    x64 = r.uniform(-3, 3, (N, 3))
    ring = r.integers(-300, 300, N).astype(np.int16)
    hist = r.normal(size=(N, 3)).astype(np.float32)
    for i in range(N):
        lines.append(" ".join([repr(float(v)) for v in x64[i]] + [str(rgba[i]), str(ring[i])]
                              + [repr(float(v)) for v in hist[i]] + ["0"]) + "\r\n")
    (d / "pcd_hand_ascii.pcd").write_text("".join(lines))
    h = pcd_header(["x", "y", "z", "code", "t"], [4, 4, 4, 1, 8], ["F", "F", "F", "I", "F"],
                   [1, 1, 1, 1, 1], N, "binary")
    rec = np.empty(N, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("code", "i1"), ("t", "<f8")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["code"] = r.integers(-128, 128, N)
    rec["t"] = r.uniform(0, 1e9, N)
    (d / "pcd_hand_binary.pcd").write_bytes(h.encode() + rec.tobytes())
    np.save(d / "pcd_hand_binary.truth.npy", rec)


def write_las(d):
    import laspy

    r = rng()
    for fmt, name in [(2, "las_fmt2.las"), (3, "las_fmt3.las"), (3, "laz_fmt3.laz"), (7, "laz_fmt7.laz")]:
        h = laspy.LasHeader(point_format=fmt, version="1.4" if fmt >= 6 else "1.2")
        h.offsets = np.array([1000.0, 2000.0, 10.0])
        h.scales = np.array([0.001, 0.001, 0.001])
        las = laspy.LasData(h)
        n = N
        las.x = 1000.0 + r.uniform(0, 20, n)
        las.y = 2000.0 + r.uniform(0, 20, n)
        las.z = 10.0 + r.uniform(0, 3, n)
        las.intensity = r.integers(0, 65536, n, dtype=np.uint16)
        las.classification = r.integers(0, 32 if fmt < 6 else 256, n, dtype=np.uint8)
        las.return_number = r.integers(1, 5, n, dtype=np.uint8)
        las.number_of_returns = np.full(n, 5, dtype=np.uint8)
        las.point_source_id = r.integers(0, 65536, n, dtype=np.uint16)
        las.user_data = r.integers(0, 256, n, dtype=np.uint8)
        rgb8 = r.integers(0, 256, (n, 3), dtype=np.uint16)
        las.red, las.green, las.blue = rgb8[:, 0] * 257, rgb8[:, 1] * 256, rgb8[:, 2] * 257
        if fmt in (3, 7):
            las.gps_time = r.uniform(0, 1e6, n)
        las.write(str(d / name))


def write_npy(d):
    r = rng()
    xyz, rgb, nrm, label, inst, quality = points(r)
    np.save(d / "npy_xyz.npy", xyz)
    six = np.hstack([xyz, rgb / 255.0]).astype(np.float32)
    np.save(d / "npy_six.npy", six)  # read with columns = [x, y, z, red, green, blue]
    np.save(d / "npy_fortran.npy", np.asfortranarray(xyz.astype(">f8")))
    st = np.empty(N, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("normal", "<f4", (3,)),
                            ("seg", "<i8")])
    st["x"], st["y"], st["z"] = xyz.T
    st["normal"] = nrm
    st["seg"] = inst
    np.save(d / "npy_struct.npy", st)
    arrays = dict(points=xyz.astype(np.float32), colors=rgb, normals=nrm, labels=label.astype(np.int32),
                  instance=inst.astype(np.int64), feat=r.normal(size=(N, 2)), scene_id=np.array(7))
    np.savez(d / "npz_stored.npz", **arrays)
    np.savez_compressed(d / "npz_deflated.npz", **arrays)


def table(p):
    t = pq.read_table(p)
    return {n: t.column(n).to_numpy() for n in t.column_names}, t.schema


def eq(name, col, got, want):
    want = np.asarray(want)
    want = want.astype(want.dtype.newbyteorder("="))  # big-endian files: the values, not the order
    got = np.asarray(got)
    if got.shape != want.shape:
        raise AssertionError(f"{name}: column {col!r} has {got.shape}, expected {want.shape}")
    if got.dtype != want.dtype:
        raise AssertionError(f"{name}: column {col!r} is {got.dtype}, expected {want.dtype}")
    if not np.array_equal(got, want, equal_nan=want.dtype.kind == "f"):
        bad = np.flatnonzero(~((got == want) | (np.isnan(got) & np.isnan(want)) if want.dtype.kind == "f" else got == want))
        raise AssertionError(f"{name}: column {col!r} differs at {bad[:5]}: {got[bad[:5]]} vs {want[bad[:5]]}")


def expect(name, cols, want):
    """`want`: column -> values (in the expected dtype). Every column must be there and equal,
    and no unexpected column."""
    extra = set(cols) - set(want) - {"frame"}
    if extra:
        raise AssertionError(f"{name}: unexpected columns {sorted(extra)}")
    for c, v in want.items():
        if c not in cols:
            raise AssertionError(f"{name}: no column {c!r} (has {sorted(cols)})")
        eq(name, c, cols[c], v)
    eq(name, "frame", cols["frame"], np.zeros(len(cols["x"]), dtype=np.uint32))


def check_ply(d, name):
    from plyfile import PlyData

    v = PlyData.read(str(d / name))["vertex"].data
    cols, _ = table(d / (Path(name).stem + ".parquet"))
    want = {"x": v["x"].astype(np.float64), "y": v["y"].astype(np.float64), "z": v["z"].astype(np.float64)}
    if "red" in v.dtype.names:
        want.update(r=v["red"], g=v["green"], b=v["blue"], normal_x=v["nx"], normal_y=v["ny"], normal_z=v["nz"],
                    label=v["label"], instance=v["instance"], quality=v["quality"])
    else:
        want["scalar_curv"] = v["scalar_curv"]
        # Area-weighted face normals, computed here independently.
        ply = PlyData.read(str(d / name))
        pos = np.stack([v["x"], v["y"], v["z"]], axis=1)
        acc = np.zeros_like(pos)
        for f in ply["face"].data["vertex_indices"]:
            for t in range(1, len(f) - 1):
                a, b, c = pos[f[0]], pos[f[t]], pos[f[t + 1]]
                n = np.cross(b - a, c - a)
                for k in (f[0], f[t], f[t + 1]):
                    acc[k] += n
        unit = acc / np.linalg.norm(acc, axis=1, keepdims=True)
        for i, c in enumerate(["normal_x", "normal_y", "normal_z"]):
            got = cols.pop(c)
            if got.dtype != np.float32 or np.abs(got - unit[:, i]).max() > 1e-6:
                raise AssertionError(f"{name}: {c} off by {np.abs(got - unit[:, i]).max()}")
    expect(name, cols, want)


def check_pcd(d, name):
    cols, _ = table(d / (Path(name).stem + ".parquet"))
    if name.startswith("pcd_hand_binary"):
        rec = np.load(d / "pcd_hand_binary.truth.npy")
        ok = ~np.isnan(rec["x"])
        rec = rec[ok]
        expect(name, cols, {"x": rec["x"].astype(np.float64), "y": rec["y"].astype(np.float64),
                            "z": rec["z"].astype(np.float64), "code": rec["code"], "t": rec["t"]})
        return
    from pypcd4 import PointCloud

    pc = PointCloud.from_path(str(d / name))
    a = pc.pc_data
    ok = ~(np.isnan(a["x"]) | np.isnan(a["y"]) | np.isnan(a["z"]))
    a = a[ok]
    want = {"x": a["x"].astype(np.float64), "y": a["y"].astype(np.float64), "z": a["z"].astype(np.float64)}
    names = a.dtype.names
    packed = "rgb" if "rgb" in names else "rgba"
    bits = a[packed].view(np.uint32) if a[packed].dtype == np.float32 else a[packed].astype(np.uint32)
    want.update(r=((bits >> 16) & 255).astype(np.uint8), g=((bits >> 8) & 255).astype(np.uint8),
                b=(bits & 255).astype(np.uint8))
    for n in names:
        if n in ("x", "y", "z", "rgb", "rgba", "_") or n.startswith("_"):
            continue
        want[n] = a[n]
    if "hist" in pc.fields:
        raise AssertionError("pypcd4 splits COUNT fields itself")
    expect(name, cols, want)


def check_pcd_hand_ascii(d, name):
    # Independent of pypcd4 (which does not read COUNT > 1 fields or CRLF): parsed here.
    text = (d / name).read_text().replace("\r\n", "\n").split("DATA ascii\n", 1)[1]
    rows = [l.split() for l in text.strip().split("\n")]
    cols, _ = table(d / (Path(name).stem + ".parquet"))
    rgba = np.array([int(r[3]) for r in rows], dtype=np.uint32)
    want = {"x": np.array([float(r[0]) for r in rows]), "y": np.array([float(r[1]) for r in rows]),
            "z": np.array([float(r[2]) for r in rows]),
            "r": ((rgba >> 16) & 255).astype(np.uint8), "g": ((rgba >> 8) & 255).astype(np.uint8),
            "b": (rgba & 255).astype(np.uint8), "ring": np.array([int(r[4]) for r in rows], dtype=np.int16)}
    for j in range(3):
        want[f"hist_{j}"] = np.array([float(r[5 + j]) for r in rows], dtype=np.float32)
    expect(name, cols, want)


def check_las(d, name):
    import laspy

    las = laspy.read(str(d / name))
    cols, _ = table(d / (Path(name).stem + ".parquet"))
    want = {"x": np.asarray(las.x, dtype=np.float64), "y": np.asarray(las.y, dtype=np.float64),
            "z": np.asarray(las.z, dtype=np.float64),
            "intensity": np.asarray(las.intensity).astype(np.float32),
            "classification": np.asarray(las.classification).astype(np.uint8),
            "return_number": np.asarray(las.return_number).astype(np.uint8),
            "number_of_returns": np.asarray(las.number_of_returns).astype(np.uint8),
            "user_data": np.asarray(las.user_data).astype(np.uint8),
            "point_source_id": np.asarray(las.point_source_id).astype(np.uint16),
            "r": (np.asarray(las.red) >> 8).astype(np.uint8), "g": (np.asarray(las.green) >> 8).astype(np.uint8),
            "b": (np.asarray(las.blue) >> 8).astype(np.uint8)}
    fmt = las.header.point_format.id
    sa = np.asarray(las.scan_angle if fmt >= 6 else las.scan_angle_rank, dtype=np.float64)
    want["scan_angle"] = (sa * 0.006 if fmt >= 6 else sa).astype(np.float32)
    if "gps_time" in las.point_format.dimension_names:
        want["gps_time"] = np.asarray(las.gps_time, dtype=np.float64)
    # las-rs computes x = raw * scale + offset as laspy does; allow the last bit only.
    for c in ["x", "y", "z"]:
        got = cols.pop(c)
        if np.abs(got - want.pop(c)).max() > 1e-9:
            raise AssertionError(f"{name}: {c} differs")
        cols[c] = got
        want[c] = got
    expect(name, cols, want)


def check_npy(d, name):
    cols, _ = table(d / (Path(name).stem + ".parquet"))
    p = d / name
    if name == "npy_xyz.npy" or name == "npy_fortran.npy":
        a = np.load(p).astype(np.float64)
        expect(name, cols, {"x": a[:, 0], "y": a[:, 1], "z": a[:, 2]})
    elif name == "npy_six.npy":
        a = np.load(p)
        rgb = np.round(np.clip(a[:, 3:].astype(np.float64), 0, 1) * 255).astype(np.uint8)
        expect(name, cols, {"x": a[:, 0].astype(np.float64), "y": a[:, 1].astype(np.float64),
                            "z": a[:, 2].astype(np.float64), "r": rgb[:, 0], "g": rgb[:, 1], "b": rgb[:, 2]})
    elif name == "npy_struct.npy":
        a = np.load(p)
        expect(name, cols, {"x": a["x"].astype(np.float64), "y": a["y"].astype(np.float64),
                            "z": a["z"].astype(np.float64), "normal_0": a["normal"][:, 0],
                            "normal_1": a["normal"][:, 1], "normal_2": a["normal"][:, 2], "seg": a["seg"]})
    else:
        z = np.load(p)
        pts = z["points"].astype(np.float64)
        want = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "r": z["colors"][:, 0], "g": z["colors"][:, 1],
                "b": z["colors"][:, 2], "normal_x": z["normals"][:, 0], "normal_y": z["normals"][:, 1],
                "normal_z": z["normals"][:, 2], "labels": z["labels"], "instance": z["instance"],
                "feat_0": z["feat"][:, 0], "feat_1": z["feat"][:, 1]}
        expect(name, cols, want)


def main():
    cmd, d = sys.argv[1], Path(sys.argv[2])
    if cmd == "write":
        d.mkdir(parents=True, exist_ok=True)
        write_ply(d)
        write_pcd(d)
        write_las(d)
        write_npy(d)
        return
    checked = []
    for p in sorted(d.iterdir()):
        if p.suffix == ".parquet" or p.name.endswith(".truth.npy"):
            continue
        if not (d / (p.stem + ".parquet")).exists():
            raise AssertionError(f"{p.name}: no parquet beside it")
        if p.suffix == ".ply":
            check_ply(d, p.name)
        elif p.name == "pcd_hand_ascii.pcd":
            check_pcd_hand_ascii(d, p.name)
        elif p.suffix == ".pcd":
            check_pcd(d, p.name)
        elif p.suffix in (".las", ".laz"):
            check_las(d, p.name)
        else:
            check_npy(d, p.name)
        checked.append(p.name)
    print(json.dumps({"checked": checked}))


if __name__ == "__main__":
    main()
