#!/usr/bin/env python3
"""Peer registration runs for `bench-register`: Open3D 0.20 and small_gicp.

Reads one JSON object on stdin:

    {"threads": 2, "tasks": [TASK, ...]}

and prints one JSON object per task on stdout, in order. Clouds are read
from the files named in each task before any clock starts; only the
registration itself is timed. Task kinds:

- "open3d_global": Open3D's global-registration recipe with the same
  parameters the Rust pipeline uses: voxel downsampling, normals (hybrid
  radius 2v, 30), FPFH (hybrid radius 5v, 100), RANSAC on feature matches
  with the mutual filter, edge-length (0.9) and distance checkers, then
  point-to-plane ICP on the downsampled clouds and on the fine clouds.
  Keys: source, target, fine_source, fine_target (optional), voxel, ransac_distance,
  ransac_iterations, confidence, coarse_icp_distance, fine_icp_distance,
  spacing, seed.
- "small_gicp": small_gicp's align() on preprocessed clouds (normals or
  covariances and the k-d tree built outside the timed call) from a given
  initial guess. Keys: source, target, init (4x4), type ("ICP",
  "PLANE_ICP", "GICP"), max_distance, max_iterations, rotation_epsilon,
  translation_epsilon.
- "open3d_icp": Open3D's registration_icp alone, same inputs as small_gicp.

A peer that is not installed gives {"id": ..., "skipped": "reason"}.
"""

import json
import sys
import time


def load_points(path):
    import numpy as np
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(path)
    return pcd, np.asarray(pcd.points)


def run_open3d_global(task, threads):
    import numpy as np
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, _ = load_points(task["source"])
    tgt, _ = load_points(task["target"])
    fine, _ = load_points(task["fine_source"])
    # The fine target the Rust pipeline uses (thinned), when given.
    fine_target = load_points(task["fine_target"])[0] if task.get("fine_target") else None
    v = task["voxel"]
    o3d.utility.random.seed(int(task.get("seed", 0)))
    t0 = time.perf_counter()
    s_down = src.voxel_down_sample(v)
    t_down = tgt.voxel_down_sample(v)
    for p in (s_down, t_down):
        p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
    t_full = fine_target if fine_target is not None else o3d.geometry.PointCloud(tgt)
    t_full.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    t1 = time.perf_counter()
    fs = reg.compute_fpfh_feature(s_down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
    ft = reg.compute_fpfh_feature(t_down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
    t2 = time.perf_counter()
    d = task["ransac_distance"]
    ransac = reg.registration_ransac_based_on_feature_matching(
        s_down,
        t_down,
        fs,
        ft,
        True,
        d,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(d),
        ],
        reg.RANSACConvergenceCriteria(int(task["ransac_iterations"]), float(task["confidence"])),
    )
    t3 = time.perf_counter()
    coarse_icp = reg.registration_icp(
        s_down,
        t_down,
        task["coarse_icp_distance"],
        ransac.transformation,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=30),
    )
    fine_icp = reg.registration_icp(
        fine,
        t_full,
        task["fine_icp_distance"],
        coarse_icp.transformation,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=40),
    )
    t4 = time.perf_counter()
    return {
        "transform": np.asarray(fine_icp.transformation).tolist(),
        "coarse_transform": np.asarray(ransac.transformation).tolist(),
        "fitness": fine_icp.fitness,
        "inlier_rmse": fine_icp.inlier_rmse,
        "seconds": {
            "preprocess": t1 - t0,
            "descriptors": t2 - t1,
            "ransac": t3 - t2,
            "icp": t4 - t3,
            "coarse": t3 - t1,
            "total": t4 - t0,
        },
    }


def run_small_gicp(task, threads):
    import numpy as np
    import small_gicp

    _, src = load_points(task["source"])
    _, tgt = load_points(task["target"])
    kind = task["type"]
    t0 = time.perf_counter()
    target = small_gicp.PointCloud(tgt)
    source = small_gicp.PointCloud(src)
    tree = small_gicp.KdTree(target, num_threads=threads)
    if kind == "GICP":
        small_gicp.estimate_covariances(target, tree, num_threads=threads)
        source_tree = small_gicp.KdTree(source, num_threads=threads)
        small_gicp.estimate_covariances(source, source_tree, num_threads=threads)
    elif kind == "PLANE_ICP":
        small_gicp.estimate_normals(target, tree, num_threads=threads)
    t1 = time.perf_counter()
    result = small_gicp.align(
        target,
        source,
        tree,
        np.asarray(task["init"], dtype=np.float64),
        registration_type=kind,
        max_correspondence_distance=task["max_distance"],
        num_threads=threads,
        max_iterations=int(task["max_iterations"]),
        rotation_epsilon=task["rotation_epsilon"],
        translation_epsilon=task["translation_epsilon"],
    )
    t2 = time.perf_counter()
    return {
        "transform": np.asarray(result.T_target_source).tolist(),
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "seconds": {"preprocess": t1 - t0, "icp": t2 - t1, "total": t2 - t0},
    }


def run_open3d_icp(task, threads):
    import numpy as np
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, _ = load_points(task["source"])
    tgt, _ = load_points(task["target"])
    t0 = time.perf_counter()
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    t1 = time.perf_counter()
    result = reg.registration_icp(
        src,
        tgt,
        task["max_distance"],
        np.asarray(task["init"], dtype=np.float64),
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=int(task["max_iterations"])),
    )
    t2 = time.perf_counter()
    return {
        "transform": np.asarray(result.transformation).tolist(),
        "fitness": result.fitness,
        "seconds": {"preprocess": t1 - t0, "icp": t2 - t1, "total": t2 - t0},
    }


RUNNERS = {
    "open3d_global": ("open3d", run_open3d_global),
    "open3d_icp": ("open3d", run_open3d_icp),
    "small_gicp": ("small_gicp", run_small_gicp),
}


def main():
    request = json.load(sys.stdin)
    threads = int(request.get("threads", 2))
    available = {}
    for module in ("open3d", "small_gicp", "numpy"):
        try:
            __import__(module)
            available[module] = None
        except ImportError as error:  # a missing peer is skipped, visibly
            available[module] = str(error)
    if available["numpy"] is None and available["open3d"] is None:
        import open3d as o3d

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    for task in request["tasks"]:
        out = {"id": task.get("id")}
        module, runner = RUNNERS.get(task.get("kind"), (None, None))
        if runner is None:
            out["error"] = f"unknown task kind {task.get('kind')!r}"
        elif available.get(module) or available.get("numpy") or (module != "open3d" and available.get("open3d")):
            missing = available.get(module) or available.get("numpy") or available.get("open3d")
            out["skipped"] = f"{module} is not installed ({missing})"
        else:
            try:
                out.update(runner(task, threads))
            except Exception as error:  # report, do not abort the batch
                out["error"] = f"{type(error).__name__}: {error}"
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
