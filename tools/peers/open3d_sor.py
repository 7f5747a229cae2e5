"""Open3D's Statistical Outlier Removal, timed, for mobiscan's bench-sor.

usage: open3d_sor.py CLOUD K STD_RATIO KEPT_OUT [REPEATS]
Prints one JSON object: points, kept, seconds (best of REPEATS, SOR call only).
"""
import json
import sys
import time

import numpy as np
import open3d as o3d


def main():
    path, k, ratio, kept_out = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    repeats = int(sys.argv[5]) if len(sys.argv) > 5 else 1
    cloud = o3d.io.read_point_cloud(path, remove_nan_points=True, remove_infinite_points=True)
    best = float("inf")
    kept = None
    for _ in range(repeats):
        start = time.perf_counter()
        _, kept = cloud.remove_statistical_outlier(k, ratio)
        best = min(best, time.perf_counter() - start)
    np.savetxt(kept_out, np.asarray(kept, dtype=np.int64), fmt="%d")
    print(json.dumps({"points": len(cloud.points), "kept": len(kept), "seconds": best, "version": o3d.__version__}))


if __name__ == "__main__":
    main()
