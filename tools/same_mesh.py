#!/usr/bin/env python3
"""Whether two binary PLY meshes hold the same mesh whatever their vertex and face order.

Usage: same_mesh.py A.ply B.ply   (numpy; e.g. target/bench-venv/bin/python)

Vertices are sorted by position (and colour), faces renumbered, rotated to start at their
smallest vertex (orientation kept) and sorted: the same canonical form as
tests/common::canonical_mesh. Exits 0 when equal, 1 otherwise.
"""
import sys

import numpy as np


def read(path):
    b = open(path, "rb").read()
    end = b.index(b"end_header\n") + len(b"end_header\n")
    h = b[:end].decode()
    nv = int(h.split("element vertex ")[1].split()[0])
    nf = int(h.split("element face ")[1].split()[0])
    f = "<f8" if "property double x" in h else "<f4"
    vt = [("x", f), ("y", f), ("z", f)] + ([("r", "u1"), ("g", "u1"), ("b", "u1")] if "uchar red" in h else [])
    v = np.frombuffer(b, dtype=np.dtype(vt), count=nv, offset=end)
    faces = np.frombuffer(b, dtype=np.dtype([("n", "u1"), ("i", "<u4", 3)]), count=nf, offset=end + v.nbytes)["i"]
    cols = [v[k].astype(np.float64) for k in ("x", "y", "z")] + ([v[k].astype(np.float64) for k in "rgb"] if "r" in v.dtype.names else [])
    return np.stack(cols, 1), faces


def canonical(mesh):
    verts, faces = mesh
    order = np.lexsort(verts.T[::-1])
    rank = np.empty(len(verts), np.int64)
    rank[order] = np.arange(len(verts))
    g = rank[faces]
    k = np.argmin(g, 1)
    g = np.stack([g[np.arange(len(g)), (k + j) % 3] for j in range(3)], 1)
    return verts[order], g[np.lexsort(g.T[::-1])]


def main():
    (va, fa), (vb, fb) = (canonical(read(p)) for p in sys.argv[1:3])
    same = va.shape == vb.shape and fa.shape == fb.shape and np.array_equal(va, vb) and np.array_equal(fa, fb)
    print(f"{len(va)} / {len(vb)} vertices, {len(fa)} / {len(fb)} faces: {'same mesh' if same else 'different'}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
