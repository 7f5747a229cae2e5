"""Open3D's cloud-to-mesh distances, timed, for mobiscan's bench-inspect.

usage: open3d_distance.py CLOUD MESH SIGNED_OUT [REPEATS]

Times, best of REPEATS, on all cores (Open3D's default):
  - build: RaycastingScene + add_triangles + a one-point query (the BVH is
    built lazily on the first query, so the build is only complete then);
  - signed: RaycastingScene.compute_signed_distance (sign by ray parity,
    needs a watertight mesh);
  - unsigned: RaycastingScene.compute_distance;
  - cloud_to_cloud: PointCloud.compute_point_cloud_distance to as many points
    sampled uniformly on the mesh (the reference "cloud-to-mesh" of a tool
    without a mesh distance), plus its sampling time apart.
Writes the signed distances as little-endian float32 to SIGNED_OUT and prints
one JSON object with the seconds, point and triangle counts and the version.
"""
import json
import sys
import time

import numpy as np
import open3d as o3d


def best(repeats, fn):
    out = None
    seconds = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        seconds = min(seconds, time.perf_counter() - start)
    return seconds, out


def main():
    cloud_path, mesh_path, signed_out = sys.argv[1], sys.argv[2], sys.argv[3]
    repeats = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    cloud = o3d.io.read_point_cloud(cloud_path)
    points = np.asarray(cloud.points, dtype=np.float32)
    legacy = o3d.io.read_triangle_mesh(mesh_path)
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(legacy)
    query = o3d.core.Tensor(points)

    def build():
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(mesh)
        scene.compute_distance(o3d.core.Tensor(points[:1]))
        return scene

    build_s, scene = best(repeats, build)
    signed_s, signed = best(repeats, lambda: scene.compute_signed_distance(query).numpy())
    unsigned_s, _ = best(repeats, lambda: scene.compute_distance(query).numpy())
    sample_start = time.perf_counter()
    sampled = legacy.sample_points_uniformly(number_of_points=len(points))
    sample_s = time.perf_counter() - sample_start
    c2c_s, _ = best(repeats, lambda: np.asarray(cloud.compute_point_cloud_distance(sampled)))
    signed.astype("<f4").tofile(signed_out)
    print(json.dumps({
        "points": int(len(points)),
        "triangles": int(len(legacy.triangles)),
        "build_seconds": build_s,
        "signed_seconds": signed_s,
        "unsigned_seconds": unsigned_s,
        "cloud_to_cloud_seconds": c2c_s,
        "sample_seconds": sample_s,
        "version": o3d.__version__,
    }))


if __name__ == "__main__":
    main()
