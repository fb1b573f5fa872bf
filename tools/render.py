#!/usr/bin/env python3
"""Renders a mesh to a PNG (software: matplotlib's Agg, painter's algorithm with Lambert
shading, vertex colours when the mesh has them), for the pictures in docs/.

    python3 tools/render.py MESH.ply OUT.png [--faces 150000] [--elev 35] [--azim -60] [--title T]

Needs numpy, matplotlib and open3d (tools/bench sets up such an environment:
`target/bench-venv/bin/python tools/render.py ...`). Meshes over --faces are decimated (quadric)
for the picture only.
"""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import open3d as o3d
from mpl_toolkits.mplot3d.art3d import Poly3DCollection


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mesh")
    ap.add_argument("out")
    ap.add_argument("--faces", type=int, default=150_000)
    ap.add_argument("--elev", type=float, default=35)
    ap.add_argument("--azim", type=float, default=-60)
    ap.add_argument("--title", default="")
    a = ap.parse_args()
    m = o3d.io.read_triangle_mesh(a.mesh)
    v = np.asarray(m.vertices)
    # Large (UTM / State Plane) coordinates: draw relative to the centre.
    centre = v.mean(0)
    m.vertices = o3d.utility.Vector3dVector(v - centre)
    if len(m.triangles) > a.faces:
        m = m.simplify_quadric_decimation(a.faces)
    v = np.asarray(m.vertices)
    f = np.asarray(m.triangles)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    el, az = np.radians(a.elev), np.radians(a.azim)
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    shade = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
    if m.has_vertex_colors() and np.asarray(m.vertex_colors).max() > 0:
        base = np.asarray(m.vertex_colors)[f].mean(1)
    else:
        base = np.tile([0.75, 0.72, 0.65], (len(f), 1))
    colors = np.clip(base * shade[:, None], 0, 1)
    fig = plt.figure(figsize=(10, 8), dpi=120)
    ax = fig.add_subplot(projection="3d")
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolors="none", linewidths=0))
    lo, hi = v.min(0), v.max(0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-9))
    ax.view_init(elev=a.elev, azim=a.azim)
    ax.set_axis_off()
    if a.title:
        ax.set_title(a.title)
    fig.tight_layout()
    fig.savefig(a.out, bbox_inches="tight")


if __name__ == "__main__":
    main()
