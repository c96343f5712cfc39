"""Peers for the road-surface benchmark: Open3D Poisson (depth 9) and pymeshlab screened
Poisson (depth 9) on exactly the points `surface_bench` wrote (12 cm voxel centroids of
the demo drive's road with normals). Times are medians of 3 runs; each mesh is written as
OBJ for `surface_bench` to score against the analytic road.

    python scripts/bench_poisson.py OUTDIR
"""
import json
import statistics
import sys
import time

import numpy as np

out = sys.argv[1]
import open3d as o3d  # noqa: E402

pcd = o3d.io.read_point_cloud(f"{out}/road_points.ply")
res = {}
times = []
for _ in range(3):
    t = time.perf_counter()
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=9)
    times.append(time.perf_counter() - t)
o3d.io.write_triangle_mesh(f"{out}/open3d_poisson_d9.obj", mesh, write_vertex_normals=False)
res["open3d_poisson_depth9"] = {"seconds_median": statistics.median(times), "triangles": len(mesh.triangles),
                                "threads": o3d.utility.get_num_threads() if hasattr(o3d.utility, "get_num_threads") else None}
print(json.dumps({"method": "open3d", **res["open3d_poisson_depth9"]}))

import pymeshlab  # noqa: E402

times = []
for _ in range(3):
    ms = pymeshlab.MeshSet()
    pts = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals)
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pts, v_normals_matrix=nrm))
    t = time.perf_counter()
    ms.generate_surface_reconstruction_screened_poisson(depth=9)
    times.append(time.perf_counter() - t)
ms.save_current_mesh(f"{out}/pymeshlab_spsr_d9.obj", save_vertex_normal=False)
m = ms.current_mesh()
print(json.dumps({"method": "pymeshlab", "seconds_median": statistics.median(times), "triangles": m.face_number()}))
