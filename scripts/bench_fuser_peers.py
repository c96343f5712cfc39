"""Python small_gicp on the real small_gicp pair, beside `tjy fuse` in the same run
(BENCHMARKS.md "fuser"): both errors against T_target_source.txt and both times.

    python scripts/bench_fuser_peers.py TJY_BINARY OUTDIR

small_gicp runs its own preprocessing (0.25 m voxel, 10 neighbours for covariances:
its README's example) and GICP from identity with 2 threads; times are medians of 5.
"""
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import small_gicp

tjy, out = sys.argv[1], sys.argv[2]
os.makedirs(out, exist_ok=True)
root = os.path.join(os.path.dirname(__file__), "..")
data = os.environ.get("TJY_DATA", os.path.join(root, "..", "shared", "data"))
pair = os.path.join(data, "registration", "small_gicp")
gt = np.loadtxt(os.path.join(pair, "T_target_source.txt"))


def read_xyz(path):
    import open3d as o3d  # noqa: PLC0415  (the bench venv has it)

    return np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float64)


def err(T):
    d = np.linalg.inv(gt) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(ang), float(np.linalg.norm(d[:3, 3]) * 1000)


src = read_xyz(os.path.join(pair, "source.ply"))
tgt = read_xyz(os.path.join(pair, "target.ply"))
times = []
for _ in range(5):
    t = time.perf_counter()
    res = small_gicp.align(tgt, src, registration_type="GICP", downsampling_resolution=0.25, num_threads=2)
    times.append(time.perf_counter() - t)
a, tr = err(res.T_target_source)
print(json.dumps({"method": "python small_gicp GICP (0.25 m, 2 threads)", "seconds_median": statistics.median(times),
                  "rotation_err_deg": a, "translation_err_mm": tr}))

times = []
for _ in range(5):
    t = time.perf_counter()
    subprocess.run([tjy, "fuse", "--source", os.path.join(pair, "source.ply"), "--target", os.path.join(pair, "target.ply"),
                    "--out", os.path.join(out, "fused.ply"), "--report", os.path.join(out, "R.json"), "--no-coarse"],
                   check=True, stdout=subprocess.DEVNULL)
    times.append(time.perf_counter() - t)
rep = json.load(open(os.path.join(out, "R.json")))
T = np.array(rep["transform_target_from_source"], dtype=np.float64).reshape(4, 4)
a, tr = err(T)
print(json.dumps({"method": "tjy fuse --no-coarse (whole command: read, GICP, write)", "seconds_median": statistics.median(times),
                  "rotation_err_deg": a, "translation_err_mm": tr, "fine_s": rep.get("timings_s", {})}))
