"""The fuser beside its peers, same run, same input (BENCHMARKS.md "fuser beside the peers").

    python scripts/bench_fuser_peers.py TJY_BINARY OUTDIR [--repeat N]

Three pairs, each registered by `tjy fuse` and by the peers, every error against the pair's
own truth, times as medians of N runs (default 3) on 2 threads:

1. **test world** (the demo bags): the drive georeferenced by `tjy ingest --drive --truth`
   in the world's map frame (laser, target) and `truth/uav_cloud.ply` (image, source),
   truth `truth/uav_cloud_transform.json`.
   - coarse + fine: Open3D 0.20's FPFH + RANSAC (its tutorial pipeline: normals 2 voxels,
     FPFH 5 voxels, mutual filter, edge-length 0.9 and distance 1.5-voxel checkers,
     100,000 iterations / 0.999) + point-to-plane ICP, beside `tjy fuse` (defaults: 0.5 m
     coarse voxel, GICP at 0.1 m). Both get the same voxels and correspondence distance.
   - fine only: Python small_gicp GICP (`align`: its own 12 cm voxel grid and 10-neighbour
     covariances, 1 m correspondences) beside `tjy fuse --no-coarse --fine-voxel 0.12`,
     both from the same start (tjy's coarse result).
2. **3DMatch** (`registration/3dmatch`, from an unknown start): Open3D as above at a
   5 cm voxel (point-to-plane ICP on 2.5 cm voxels, 10 cm correspondences) beside `tjy fuse
   --any-rotation` with the `real_pairs` test's config. Open3D's ICP is also started at
   `gt.npy` itself: where an ICP settles from the truth says how far the truth is from the
   data's own optimum.
3. **small_gicp** (`registration/small_gicp`, from identity): small_gicp `align` (its
   README's 0.25 m voxel) beside `tjy fuse --no-coarse` (0.1 m and 0.25 m fine voxels).

tjy's time is the report's `total` (preprocessing, coarse, fine, apply: no file reading or
writing); a peer's is from its first downsampling to its last transform (no file reading).
One JSON line per measurement.
"""
import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time

import numpy as np
import open3d as o3d
import small_gicp

ap = argparse.ArgumentParser()
ap.add_argument("tjy")
ap.add_argument("out")
ap.add_argument("--repeat", type=int, default=3)
ap.add_argument("--cases", default="world,3dmatch,small_gicp",
                help="comma-separated subset of world, 3dmatch, small_gicp (default: all)")
args = ap.parse_args()
os.makedirs(args.out, exist_ok=True)
root = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
data = os.environ.get("TJY_DATA", os.path.join(root, "..", "shared", "data"))
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
reg = o3d.pipelines.registration


def err(T, gt, centroid=None):
    d = np.linalg.inv(gt) @ T
    e = {
        "rotation_err_deg": float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))),
        "translation_err_mm": float(np.linalg.norm(d[:3, 3]) * 1000),
    }
    if centroid is not None:
        c = np.append(centroid, 1.0)
        e["centroid_err_mm"] = float(np.linalg.norm((T @ c - gt @ c)[:3]) * 1000)
    return e


def emit(**kw):
    print(json.dumps(kw), flush=True)


def median_of(fn):
    runs = [fn() for _ in range(args.repeat)]
    return statistics.median(r[0] for r in runs), runs[-1][1]


def tjy_fuse(source, target, *extra, tag):
    rep = os.path.join(args.out, f"{tag}.json")

    def once():
        subprocess.run([args.tjy, "fuse", "--source", source, "--target", target, "--out",
                        os.path.join(args.out, f"{tag}.ply"), "--report", rep, *extra],
                       check=True, stdout=subprocess.DEVNULL)
        r = json.load(open(rep))
        return r["timings_s"]["total"], r

    t, r = median_of(once)
    T = np.array(r["transform_target_from_source"], dtype=np.float64).reshape(4, 4)
    return t, T, r


def o3d_cloud(xyz):
    c = o3d.geometry.PointCloud()
    c.points = o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, dtype=np.float64))
    return c


def o3d_pipeline(src, tgt, voxel, fine_voxel, max_corr, start=None):
    """Open3D's global registration tutorial pipeline, then point-to-plane ICP."""
    t0 = time.perf_counter()
    if start is None:
        s, t = src.voxel_down_sample(voxel), tgt.voxel_down_sample(voxel)
        for c in (s, t):
            c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        fs = reg.compute_fpfh_feature(s, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        ft = reg.compute_fpfh_feature(t, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        d = 1.5 * voxel
        coarse = reg.registration_ransac_based_on_feature_matching(
            s, t, fs, ft, True, d, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
            reg.RANSACConvergenceCriteria(100000, 0.999)).transformation
    else:
        coarse = start
    t1 = time.perf_counter()
    fine_src, fine_tgt = src.voxel_down_sample(fine_voxel), tgt.voxel_down_sample(fine_voxel)
    fine_tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    fine = reg.registration_icp(fine_src, fine_tgt, max_corr, coarse, reg.TransformationEstimationPointToPlane(),
                                reg.ICPConvergenceCriteria(max_iteration=64))
    t2 = time.perf_counter()
    return (t2 - t0, t1 - t0, t2 - t1), np.asarray(coarse), np.asarray(fine.transformation), fine.fitness


def o3d_case(case, src, tgt, gt, centroid, voxel, fine_voxel, max_corr, start=None, label="open3d"):
    runs = [o3d_pipeline(src, tgt, voxel, fine_voxel, max_corr, start) for _ in range(args.repeat)]
    _, coarse, fine, fitness = runs[-1]
    emit(case=case, method=label, seconds_median=statistics.median(r[0][0] for r in runs),
         coarse_s=statistics.median(r[0][1] for r in runs), fine_s=statistics.median(r[0][2] for r in runs),
         coarse=err(coarse, gt, centroid), **err(fine, gt, centroid), fitness=fitness)


def tjy_case(case, label, source, target, gt, centroid, *extra, tag):
    t, T, r = tjy_fuse(source, target, *extra, tag=tag)
    c = r.get("coarse", {}).get("transform_target_from_source")
    emit(case=case, method=label, seconds_median=t, timings_s=r["timings_s"],
         coarse=err(np.array(c), gt, centroid) if c else None, **err(T, gt, centroid),
         fine=[{k: f[k] for k in ("class", "source_points", "target_points", "iterations", "rmse_m", "fitness")}
               for f in r["fine"]])
    return T, r


def xyz_of(path):
    return np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float64)


# ---- 1. the test world --------------------------------------------------------------
if "world" in args.cases.split(","):
    truth_dir = os.path.join(root, "bags", "demo_truth")
    world = json.load(open(os.path.join(truth_dir, "world.json")))
    g = world["geo"]
    laser = os.path.join(args.out, "world_laser.ply")
    subprocess.run([args.tjy, "ingest", "--drive", os.path.join(root, "bags", "demo_drive"), "--truth", truth_dir,
                    "--map-origin", f"{g['latitude_deg']!r},{g['longitude_deg']!r},{g['altitude_m']!r}", "--out", laser],
                   check=True, stdout=subprocess.DEVNULL)
    uav = os.path.join(truth_dir, "uav_cloud.ply")
    gt = np.array(json.load(open(os.path.join(truth_dir, "uav_cloud_transform.json")))["t_map_uavmap"])
    src_xyz, tgt_xyz = xyz_of(uav), xyz_of(laser)
    centroid = src_xyz.mean(axis=0)
    emit(case="world", source_points=len(src_xyz), target_points=len(tgt_xyz))
    T, r = tjy_case("world", "tjy fuse (defaults)", uav, laser, gt, centroid, tag="world_tjy")
    o3d_case("world", o3d_cloud(src_xyz), o3d_cloud(tgt_xyz), gt, centroid, 0.5, 0.1, 1.0)
    start = np.array(r["coarse"]["transform_target_from_source"])
    init = ",".join(repr(float(v)) for v in start.reshape(-1))
    emit(case="world_fine", start=err(start, gt, centroid))
    times = []
    for _ in range(args.repeat):
        a = time.perf_counter()
        res = small_gicp.align(tgt_xyz, src_xyz, init_T_target_source=start, registration_type="GICP",
                               downsampling_resolution=0.12, max_correspondence_distance=1.0, num_threads=2)
        times.append(time.perf_counter() - a)
    emit(case="world_fine", method="python small_gicp GICP (0.12 m, k 10, 2 threads)", seconds_median=statistics.median(times),
         iterations=res.iterations, **err(res.T_target_source, gt, centroid))
    for k in (20, 10):
        cfg = os.path.join(args.out, f"fine_k{k}.json")
        json.dump({"fine": {"neighbours": k}}, open(cfg, "w"))
        tjy_case("world_fine", f"tjy fuse --no-coarse --fine-voxel 0.12 (k {k})", uav, laser, gt, centroid, "--config", cfg,
                 "--no-coarse", "--init", init, "--fine-voxel", "0.12", tag=f"world_fine_k{k}")

# ---- 2. 3DMatch -----------------------------------------------------------------------
if "3dmatch" in args.cases.split(","):
    pair = os.path.join(data, "registration", "3dmatch")
    src_xyz, tgt_xyz = np.load(os.path.join(pair, "src.npy")), np.load(os.path.join(pair, "ref.npy"))
    gt = np.load(os.path.join(pair, "gt.npy"))
    centroid = src_xyz.mean(axis=0)
    cfg = os.path.join(args.out, "3dmatch.json")
    json.dump({"method": "gicp",
               "coarse": {"voxel_m": 0.05, "normal_sign": "towards_viewpoint", "max_tilt_deg": None},
               "fine": {"voxel_m": 0.025, "max_correspondence_m": 0.1}}, open(cfg, "w"))
    tjy_case("3dmatch", "tjy fuse --any-rotation (real_pairs config)", os.path.join(pair, "src.npy"),
             os.path.join(pair, "ref.npy"), gt, centroid, "--config", cfg, tag="3dmatch_tjy")
    s3, t3 = o3d_cloud(src_xyz), o3d_cloud(tgt_xyz)
    o3d_case("3dmatch", s3, t3, gt, centroid, 0.05, 0.025, 0.1)
    o3d_case("3dmatch", s3, t3, gt, centroid, 0.05, 0.025, 0.1, start=gt, label="open3d point-to-plane ICP started at gt.npy")

# ---- 3. small_gicp ------------------------------------------------------------------
if "small_gicp" in args.cases.split(","):
    pair = os.path.join(data, "registration", "small_gicp")
    gt = np.loadtxt(os.path.join(pair, "T_target_source.txt"))
    src_p, tgt_p = os.path.join(pair, "source.ply"), os.path.join(pair, "target.ply")
    src_xyz, tgt_xyz = xyz_of(src_p), xyz_of(tgt_p)
    centroid = src_xyz.mean(axis=0)
    times = []
    for _ in range(args.repeat):
        a = time.perf_counter()
        res = small_gicp.align(tgt_xyz, src_xyz, registration_type="GICP", downsampling_resolution=0.25, num_threads=2)
        times.append(time.perf_counter() - a)
    emit(case="small_gicp", method="python small_gicp GICP (0.25 m, k 10, 2 threads)", seconds_median=statistics.median(times),
         **err(res.T_target_source, gt, centroid))
    for k in (20, 10):
        cfg = os.path.join(args.out, f"fine_k{k}.json")
        json.dump({"fine": {"neighbours": k}}, open(cfg, "w"))
        for vox in ("0.1", "0.25"):
            tjy_case("small_gicp", f"tjy fuse --no-coarse --fine-voxel {vox} (k {k})", src_p, tgt_p, gt, centroid,
                     "--config", cfg, "--no-coarse", "--fine-voxel", vox, tag=f"small_gicp_{vox}_k{k}")
