#!/usr/bin/env python3
"""Independent reader for the info cross-check: prints one JSON object per file with
point_count and data bounds, using laspy (LAS/LAZ), plyfile (PLY) and numpy (XYZ text).
Exit code 3 when a needed package is missing (the Rust test then skips with a notice)."""
import json
import sys

try:
    import numpy as np
except ImportError:
    sys.exit(3)


def las_info(path):
    import laspy
    with laspy.open(path) as f:
        pts = f.read()
    x, y, z = np.asarray(pts.x), np.asarray(pts.y), np.asarray(pts.z)
    return len(x), [x.min(), y.min(), z.min()], [x.max(), y.max(), z.max()]


def ply_info(path):
    from plyfile import PlyData
    v = PlyData.read(path)["vertex"]
    x, y, z = (np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z"))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    x, y, z = x[ok], y[ok], z[ok]
    return len(x), [x.min(), y.min(), z.min()], [x.max(), y.max(), z.max()]


def xyz_info(path):
    a = np.loadtxt(path, usecols=(0, 1, 2), dtype=np.float64)
    return len(a), a.min(axis=0).tolist(), a.max(axis=0).tolist()


for path in sys.argv[1:]:
    low = path.lower()
    try:
        if low.endswith((".las", ".laz")):
            n, lo, hi = las_info(path)
        elif low.endswith(".ply"):
            n, lo, hi = ply_info(path)
        else:
            n, lo, hi = xyz_info(path)
    except ImportError as e:
        print(f"missing package: {e}", file=sys.stderr)
        sys.exit(3)
    print(json.dumps({"path": path, "point_count": int(n), "bounds_min": [float(v) for v in lo], "bounds_max": [float(v) for v in hi]}))
