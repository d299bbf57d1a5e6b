"""Ingest speed and memory of each scan format against the MCAP path (opt-in; not a test).

    python3 scripts/bench_scan_ingest.py [--repeat N] [--out DIR]

Takes the real office scan as ingest_mcap reads it from
../shared/external/mcap/derived/office1_map_ps16_rgb_zstd.mcap (181 560 points, xyz + rgb),
tiles it N times side by side (default 20: 3.6 M points), writes that cloud as PLY (binary),
PCD (binary, binary_compressed), LAS, LAZ, NPY and NPZ (stored, deflated) with independent
writers (plyfile, pypcd4, laspy + lazrs, numpy), then times `affmap run` of a pipeline with
the one ingest stage on each (wall time and peak RSS from /usr/bin/time, the median of 3
runs, the store emptied before each), and the MCAP file itself through ingest_mcap (not tiled:
the figure is per point). Prints a Markdown table.
"""
import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent
MCAP = ROOT / "../shared/external/mcap/derived/office1_map_ps16_rgb_zstd.mcap"
AFFMAP = ROOT / "target/release/affmap"


def run(work, kind, scan, runs=3):
    (work / "scans").mkdir(exist_ok=True)
    for p in (work / "scans").iterdir():
        p.unlink()
    shutil.copy(scan, work / "scans" / scan.name)
    (work / "p.toml").write_text(
        f'version = 1\nname = "bench"\n[dataset.scenes.s]\nglob = "scans/*{scan.suffix}"\n'
        f'[stages.clouds]\nkind = "{kind}"\ninputs = {{ scan = "dataset.scenes" }}\n')
    walls, rss = [], []
    for _ in range(runs):
        shutil.rmtree(work / ".affmap", ignore_errors=True)
        r = subprocess.run(["/usr/bin/time", "-f", "%e %M", str(AFFMAP), "run", "p.toml", "--quiet"],
                           cwd=work, capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{scan.name}: {r.stdout}{r.stderr}")
        w, m = r.stderr.strip().splitlines()[-1].split()
        walls.append(float(w))
        rss.append(int(m) / 1024)
    return statistics.median(walls), statistics.median(rss)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--out", type=Path, help="a new or empty folder to keep the files in")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="affmap-bench-scan-"))
    out = a.out or work / "files"
    # The files are written under fixed names (office.ply, …): never into a folder that holds
    # anything, so a mistyped --out cannot overwrite a user's scans.
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        sys.exit(f"--out {out}: exists and is not an empty folder; name a new or empty one")
    out.mkdir(parents=True, exist_ok=True)
    # The MCAP path, and its cloud as the data for the others.
    wall, rss = run(work, "ingest_mcap", MCAP.resolve())
    cloud = next((work / ".affmap").rglob("cloud.parquet"))
    t = pq.read_table(cloud)
    xyz0 = np.stack([t.column(c).to_numpy() for c in "xyz"], axis=1)
    rgb0 = np.stack([t.column(c).to_numpy() for c in "rgb"], axis=1)
    n0 = len(xyz0)
    rows = [("MCAP (ingest_mcap), zstd, 16 B/point", n0, MCAP.stat().st_size, wall, rss)]
    span = xyz0[:, 0].max() - xyz0[:, 0].min() + 1.0
    xyz = np.concatenate([xyz0 + [k * span, 0, 0] for k in range(a.repeat)]).astype(np.float32)
    rgb = np.concatenate([rgb0] * a.repeat)
    n = len(xyz)
    from plyfile import PlyData, PlyElement
    v = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    v["x"], v["y"], v["z"] = xyz.T
    v["red"], v["green"], v["blue"] = rgb.T
    PlyData([PlyElement.describe(v, "vertex")]).write(str(out / "office.ply"))
    from pypcd4 import Encoding, PointCloud
    packed = PointCloud.encode_rgb(rgb)
    pc = PointCloud.from_points([xyz[:, 0], xyz[:, 1], xyz[:, 2], packed], ("x", "y", "z", "rgb"),
                                (np.float32, np.float32, np.float32, np.float32))
    pc.save(str(out / "office_binary.pcd"), encoding=Encoding.BINARY)
    pc.save(str(out / "office_compressed.pcd"), encoding=Encoding.BINARY_COMPRESSED)
    import laspy
    for ext in ["las", "laz"]:
        h = laspy.LasHeader(point_format=2, version="1.2")
        h.scales = np.array([0.0001, 0.0001, 0.0001])
        h.offsets = xyz.min(axis=0).astype(np.float64)
        las = laspy.LasData(h)
        las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        las.red, las.green, las.blue = (rgb.astype(np.uint16) * 257).T
        las.write(str(out / f"office.{ext}"))
    np.save(out / "office.npy", xyz)
    np.savez(out / "office_stored.npz", points=xyz, colors=rgb)
    np.savez_compressed(out / "office_deflated.npz", points=xyz, colors=rgb)
    for name, label in [("office.ply", "PLY binary"), ("office_binary.pcd", "PCD binary"),
                        ("office_compressed.pcd", "PCD binary_compressed"), ("office.las", "LAS 1.2 fmt 2"),
                        ("office.laz", "LAZ 1.2 fmt 2"), ("office.npy", "NPY (N, 3) float32, no colour"),
                        ("office_stored.npz", "NPZ stored"), ("office_deflated.npz", "NPZ deflated")]:
        f = out / name
        wall, rss = run(work, "ingest_scan", f)
        rows.append((label, n, f.stat().st_size, wall, rss))
    print("| file | points | file MiB | wall s (median of 3) | M points/s | peak RSS MiB |")
    print("|---|---|---|---|---|---|")
    for label, n, size, wall, rss in rows:
        print(f"| {label} | {n:,} | {size / 1048576:.1f} | {wall:.2f} | {n / wall / 1e6:.2f} | {rss:.0f} |")
    print(json.dumps({"work": str(work)}), file=sys.stderr)


if __name__ == "__main__":
    main()
