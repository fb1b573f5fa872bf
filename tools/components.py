#!/usr/bin/env python3
"""Per-component faces, genus and signed volume of a closed triangle mesh (binary or ASCII PLY).

Standard library only. Components by shared vertices (as `ppsurf-stream validate` counts them);
genus from each component's Euler characteristic; signed volume from the divergence theorem
(negative: an inward-facing shell, i.e. a void inside another component).

    python3 tools/components.py MESH.ply [--top 10]
"""

import argparse
import struct
import sys

TYPES = {"char": "b", "int8": "b", "uchar": "B", "uint8": "B", "short": "h", "int16": "h",
         "ushort": "H", "uint16": "H", "int": "i", "int32": "i", "uint": "I", "uint32": "I",
         "float": "f", "float32": "f", "double": "d", "float64": "d"}


def read_ply(path):
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline().decode("ascii").strip()
            header.append(line)
            if line == "end_header":
                break
        body = f.read()
    fmt = next(l.split()[1] for l in header if l.startswith("format"))
    elements = []
    for l in header:
        w = l.split()
        if w and w[0] == "element":
            elements.append((w[1], int(w[2]), []))
        elif w and w[0] == "property":
            elements[-1][2].append(w[1:])
    verts, faces = [], []
    if fmt == "ascii":
        toks = body.decode("ascii").split()
        i = 0
        for name, n, props in elements:
            for _ in range(n):
                vals = []
                for p in props:
                    if p[0] == "list":
                        c = int(toks[i]); i += 1
                        vals.append([int(t) for t in toks[i:i + c]]); i += c
                    else:
                        vals.append(float(toks[i])); i += 1
                if name == "vertex":
                    verts.append(tuple(vals[:3]))
                elif name == "face":
                    faces.append(vals[0])
        return verts, faces
    end = "<" if fmt == "binary_little_endian" else ">"
    off = 0
    for name, n, props in elements:
        if all(p[0] != "list" for p in props):
            rec = struct.Struct(end + "".join(TYPES[p[0]] for p in props))
            for k in range(n):
                vals = rec.unpack_from(body, off + k * rec.size)
                if name == "vertex":
                    verts.append(vals[:3])
            off += n * rec.size
            continue
        for _ in range(n):
            vals = []
            for p in props:
                if p[0] == "list":
                    cs = struct.Struct(end + TYPES[p[1]])
                    c = cs.unpack_from(body, off)[0]; off += cs.size
                    es = struct.Struct(end + TYPES[p[2]] * c)
                    vals.append(list(es.unpack_from(body, off))); off += es.size
                else:
                    s = struct.Struct(end + TYPES[p[0]])
                    vals.append(s.unpack_from(body, off)[0]); off += s.size
            if name == "face":
                faces.append(vals[0])
    return verts, faces


def components(verts, faces):
    parent = list(range(len(verts)))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for f in faces:
        r = find(f[0])
        for v in f[1:]:
            s = find(v)
            if s != r:
                parent[s] = r
    comps = {}
    for fi, f in enumerate(faces):
        comps.setdefault(find(f[0]), []).append(fi)
    out = []
    for fis in comps.values():
        vs, edges, vol = set(), set(), 0.0
        for fi in fis:
            f = faces[fi]
            vs.update(f)
            for a, b in zip(f, f[1:] + f[:1]):
                edges.add((min(a, b), max(a, b)))
            p0 = verts[f[0]]
            for a, b in zip(f[1:-1], f[2:]):
                p1, p2 = verts[a], verts[b]
                vol += (p0[0] * (p1[1] * p2[2] - p1[2] * p2[1]) - p0[1] * (p1[0] * p2[2] - p1[2] * p2[0])
                        + p0[2] * (p1[0] * p2[1] - p1[1] * p2[0])) / 6.0
        chi = len(vs) - len(edges) + len(fis)
        out.append((len(fis), (2 - chi) // 2, vol))
    out.sort(key=lambda c: -c[0])
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mesh")
    ap.add_argument("--top", type=int, default=10)
    a = ap.parse_args()
    verts, faces = read_ply(a.mesh)
    comps = components(verts, faces)
    print(f"{a.mesh}: {len(comps)} components, genus {sum(c[1] for c in comps)}")
    for faces_n, genus, vol in comps[:a.top]:
        print(f"  faces {faces_n:8d}  genus {genus:4d}  volume {vol:+.6g}")
    if len(comps) > a.top:
        rest = comps[a.top:]
        print(f"  ... {len(rest)} more: {sum(c[0] for c in rest)} faces, genus {sum(c[1] for c in rest)}")


if __name__ == "__main__":
    sys.exit(main())
