#!/usr/bin/env python3
"""Quality and speed tables of ppsurf-stream against screened Poisson (issue 8), one command.

Builds the test sets (the abc_minimal test split as given; ../shared/data/meshes x the paper's
five scan variants through `ppsurf-stream scan`; a scan-shadow set of one-sided scans), runs
`ppsurf-stream recon` and Open3D screened Poisson (estimate_normals 30-NN,
orient_normals_consistent_tangent_plane(30), depth 8, no density trimming) on every input,
evaluates both with `ppsurf-stream eval`, cross-checks our metrics against an independent
implementation (numpy/scipy sampling and k-d trees, Open3D ray-parity occupancy), and writes the
tables into BENCHMARKS.md between the `bench:begin` / `bench:end` markers.

Run through `tools/bench` (sets up the Python environment). Results are cached per input in the
work directory, so an interrupted bench resumes; `--fresh` recomputes.
"""

import argparse
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"
BIN = ROOT / "target" / "release" / "ppsurf-stream"
VARIANTS = ["none", "med", "high", "sparse", "dense"]
# Clean closed solids (MANIFEST.md): cow and elk self-intersect, so inside tests (IoU, F1) are
# unreliable on them; they are benchmarked but kept out of the means.
CLEAN = {"bunny", "fandisk", "knot1", "eight", "rotor", "bone"}


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def timed(cmd, env=None):
    """Runs cmd under /usr/bin/time -v; returns (wall seconds, peak RSS bytes, completed)."""
    t = time.time()
    p = subprocess.run(["/usr/bin/time", "-v"] + [str(c) for c in cmd], capture_output=True, text=True, env=env)
    secs = time.time() - t
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
    rss = int(m.group(1)) * 1024 if m else 0
    return secs, rss, p


def eval_ours(rec, gt):
    p = subprocess.run([BIN, "-q", "eval", rec, gt, "--json"], capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"eval {rec}: {p.stderr}")
    return json.loads(p.stdout)


# ---------------------------------------------------------------- independent metrics


def load_mesh(path):
    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)


def sample(v, f, n, rng):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    if area.sum() <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    idx = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]
    nrm = cr[idx] / np.maximum(np.linalg.norm(cr[idx], axis=1), 1e-300)[:, None]
    return pts, nrm


def occupancy(v, f, q):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return scene.compute_occupancy(o3d.core.Tensor(q.astype(np.float32)), nsamples=5).numpy() > 0.5


def metrics_independent(rec, gt, n=100_000):
    rv, rf = load_mesh(rec)
    gv, gf = load_mesh(gt)
    rng = np.random.default_rng(7)
    rp, rn = sample(rv, rf, n, rng)
    gp, gn = sample(gv, gf, n, rng)
    d_rg, i_rg = cKDTree(gp).query(rp, workers=-1)
    d_gr, _ = cKDTree(rp).query(gp, workers=-1)
    chamfer = (d_rg.sum() + d_gr.sum()) / (len(rp) + len(gp)) * 100
    ne = float(np.mean(np.arccos(np.clip((rn * gn[i_rg]).sum(1), -1, 1))))
    q = np.random.default_rng(42).random((n, 3)) - 0.5
    ir, ig = occupancy(rv, rf, q), occupancy(gv, gf, q)
    union = (ir | ig).sum()
    iou = float((ir & ig).sum() / union) if union else 0.0
    tp, fp, fn = (ir & ig).sum(), (ir & ~ig).sum(), (~ir & ig).sum()
    f1 = float(2 * tp / (2 * tp + fp + fn)) if tp + fp + fn else 0.0
    return {"chamfer_x100": float(chamfer), "iou": iou, "f1": f1, "normal_error": ne}


# ---------------------------------------------------------------- methods


def run_ours(inp, out, args):
    cmd = [BIN, "-q", "recon", inp, "-o", out, "--resolution", str(args.resolution)]
    secs, rss, p = timed(cmd)
    if p.returncode != 0:
        log(f"ours failed on {inp}: {p.stderr[-500:]}")
        return None
    return {"secs": secs, "rss": rss}


POISSON = r"""
import sys, open3d as o3d
pc = o3d.io.read_point_cloud(sys.argv[1])
pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
pc.orient_normals_consistent_tangent_plane(30)
mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=8)
o3d.io.write_triangle_mesh(sys.argv[2], mesh)
"""


def run_poisson(inp, out, args):
    secs, rss, p = timed([sys.executable, "-c", POISSON, inp, out])
    if p.returncode != 0 or not Path(out).exists():
        log(f"poisson failed on {inp}: {p.stderr[-500:]}")
        return None
    return {"secs": secs, "rss": rss}


METHODS = {"ppsurf-stream": run_ours, "poisson": run_poisson}


# ---------------------------------------------------------------- test sets


def abc_set(work):
    names = (DATA / "abc_minimal" / "testset.txt").read_text().split()
    return [("abc", n[:8], DATA / "abc_minimal" / "04_pts_vis" / f"{n}.xyz.ply", DATA / "abc_minimal" / "03_meshes" / f"{n}.ply") for n in names]


def mesh_set(work, variants, seed):
    out = []
    for m in sorted((DATA / "meshes").iterdir()):
        name = m.stem
        for var in variants:
            d = work / "scans" / var
            d.mkdir(parents=True, exist_ok=True)
            pts, gt = d / f"{name}.ply", d / f"{name}_gt.ply"
            if not pts.exists() or not gt.exists():
                p = subprocess.run([BIN, "-q", "scan", m, "-o", pts, "--variant", var, "--seed", str(seed), "--normalized-mesh", gt], capture_output=True, text=True)
                if p.returncode != 0:
                    raise RuntimeError(f"scan {m}: {p.stderr}")
            out.append((var, name, pts, gt))
    return out


def look_at_rays(eye, w=176, h=144, fov_h=43.6, fov_v=34.6):
    fwd = -eye / np.linalg.norm(eye)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    xs = np.tan(np.radians(fov_h / 2)) * np.linspace(-1, 1, w)
    ys = np.tan(np.radians(fov_v / 2)) * np.linspace(-1, 1, h)
    gx, gy = np.meshgrid(xs, ys)
    d = fwd[None, None] + gx[..., None] * right + gy[..., None] * up
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(eye, d.shape)
    return np.concatenate([o, d], axis=-1).reshape(-1, 6)


def shadow_set(work, seed):
    """One-sided scans: 6 stations in a 120-degree arc on one side, 20-50 degrees up, 2.5-3.5
    units away, noise sigma 0.005 x range. GT samples farther than 0.02 from every scan point
    were never seen: the scan shadow (its region is measured separately)."""
    out = []
    rng = np.random.default_rng(seed)
    d = work / "scans" / "shadow"
    d.mkdir(parents=True, exist_ok=True)
    for name in sorted(CLEAN):
        gt = work / "scans" / "none" / f"{name}_gt.ply"
        pts = d / f"{name}.ply"
        if not pts.exists():
            v, f = load_mesh(gt)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
            cloud = []
            for _ in range(6):
                az, el, r = np.radians(rng.uniform(-60, 60)), np.radians(rng.uniform(20, 50)), rng.uniform(2.5, 3.5)
                eye = r * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
                rays = look_at_rays(eye)
                t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
                hit = np.isfinite(t)
                tt = t[hit] + rng.normal(0, 0.005, hit.sum()) * t[hit]
                cloud.append(rays[hit, :3] + tt[:, None] * rays[hit, 3:])
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(cloud)))
            o3d.io.write_point_cloud(str(pts), pc)
        out.append(("shadow", name, pts, gt))
    return out


def shadow_errors(rec, gt, pts, n=100_000):
    """Mean distance (x100) from GT samples to the reconstruction, in the shadow and elsewhere."""
    gv, gf = load_mesh(gt)
    rv, rf = load_mesh(rec)
    rng = np.random.default_rng(3)
    gp, _ = sample(gv, gf, n, rng)
    rp, _ = sample(rv, rf, n, rng)
    scan = np.asarray(o3d.io.read_point_cloud(str(pts)).points)
    seen = cKDTree(scan).query(gp, workers=-1)[0] <= 0.02
    d = cKDTree(rp).query(gp, workers=-1)[0] * 100
    return {"shadow_fraction": float(1 - seen.mean()), "shadow_x100": float(d[~seen].mean()) if (~seen).any() else float("nan"), "seen_x100": float(d[seen].mean())}


# ---------------------------------------------------------------- tables


def fmt(x, nd=3):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def mean(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return sum(xs) / len(xs) if xs else float("nan")


def tables(results, cross, shadow, args, machine):
    lines = [
        "<!-- bench:begin (generated by tools/bench; do not edit by hand) -->",
        f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `tools/bench` on {machine}; ppsurf-stream `recon --resolution {args.resolution}` with "
        f"`{args.weights_note}`; screened Poisson = Open3D {o3d.__version__} `estimate_normals` 30-NN, `orient_normals_consistent_tangent_plane(30)`, "
        "`create_from_point_cloud_poisson(depth=8)`, no density trimming. Metrics by `ppsurf-stream eval` (100k samples; IoU/F1 on 100k uniform points "
        "in [−0.5, 0.5]³, seed 42). Means over the clean solids for the mesh sets (cow and elk self-intersect: their IoU/F1 are unreliable, listed per shape only). "
        "Seconds and peak RSS per shape from /usr/bin/time (2-core machine; a training run may share it).",
        "",
        "| set | method | shapes | Chamfer×100 ↓ | IoU ↑ | F1 ↑ | normal error ↓ | closed | s / shape | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    sets = ["abc"] + [v for v in VARIANTS if any(r["set"] == v for r in results)] + (["shadow"] if shadow else [])
    for s in sets:
        for meth in METHODS:
            rs = [r for r in results if r["set"] == s and r["method"] == meth and (s == "abc" or r["shape"] in CLEAN)]
            ok = [r for r in rs if r.get("metrics")]
            if not rs:
                continue
            g = lambda k: mean([r["metrics"][k] for r in ok])
            closed = sum(1 for r in ok if r["metrics"]["closed"])
            lines.append(
                f"| {s} | {meth} | {len(ok)}/{len(rs)} | {fmt(g('chamfer_x100'))} | {fmt(g('iou'))} | {fmt(g('f1'))} | {fmt(g('normal_error'))} | "
                f"{closed}/{len(rs)} | {fmt(mean([r['secs'] for r in ok]), 1)} | {fmt(mean([r['rss'] / 2**20 for r in ok]), 0)} |"
            )
    lines += ["", "Per shape (Chamfer×100 / IoU, ours vs Poisson):", "", "| set | shape | ppsurf-stream | poisson |", "|---|---|---|---|"]
    for s in sets:
        for shape in sorted({r["shape"] for r in results if r["set"] == s}):
            cell = []
            for meth in METHODS:
                r = next((r for r in results if r["set"] == s and r["shape"] == shape and r["method"] == meth), None)
                cell.append(f"{fmt(r['metrics']['chamfer_x100'])} / {fmt(r['metrics']['iou'])}" if r and r.get("metrics") else "failed")
            lines.append(f"| {s} | {shape} | {cell[0]} | {cell[1]} |")
    if shadow:
        lines += [
            "",
            "Scan shadows (one-sided scans, 6 stations in a 120° arc; GT samples farther than 0.02 from every scan point are the shadow): mean distance "
            "×100 from GT samples to the reconstruction.",
            "",
            "| method | shapes | shadow fraction of the surface | in the shadow ↓ | seen ↓ |",
            "|---|---|---|---|---|",
        ]
        for meth in METHODS:
            rs = [r for r in shadow if r["method"] == meth]
            lines.append(
                f"| {meth} | {len(rs)} | {fmt(mean([r['shadow_fraction'] for r in rs]), 2)} | {fmt(mean([r['shadow_x100'] for r in rs]))} | {fmt(mean([r['seen_x100'] for r in rs]))} |"
            )
    lines += [
        "",
        "Metric cross-check (ours vs an independent numpy/scipy + Open3D 5-ray-parity implementation; bars: Chamfer and normal error within 2 % "
        "relative, IoU and F1 within 0.02; closed, manifold reconstructions only, since inside/outside is undefined for the others):",
        "",
        "| pair | Chamfer×100 ours / indep. | IoU | F1 | normal error | pass |",
        "|---|---|---|---|---|---|",
    ]
    for c in cross:
        a, b = c["ours"], c["independent"]
        lines.append(
            f"| {c['pair']} | {fmt(a['chamfer_x100'])} / {fmt(b['chamfer_x100'])} | {fmt(a['iou'])} / {fmt(b['iou'])} | {fmt(a['f1'])} / {fmt(b['f1'])} | "
            f"{fmt(a['normal_error'])} / {fmt(b['normal_error'])} | {'yes' if c['pass'] else '**no**'} |"
        )
    lines.append("<!-- bench:end -->")
    return "\n".join(lines)


def write_benchmarks(text):
    p = ROOT / "BENCHMARKS.md"
    s = p.read_text()
    pat = re.compile(r"<!-- bench:begin.*?<!-- bench:end -->", re.S)
    if pat.search(s):
        s = pat.sub(lambda _: text, s)
    else:
        s = s.rstrip() + "\n\n## Evaluation against screened Poisson (issue 8)\n\n" + text + "\n"
    p.write_text(s)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/ppsurf-bench"))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--sets", default="abc,meshes,shadow")
    ap.add_argument("--fresh", action="store_true")
    ap.add_argument("--no-write", action="store_true", help="print the tables instead of writing BENCHMARKS.md")
    ap.add_argument("--report-only", action="store_true", help="tables from the cached results only; run nothing new")
    args = ap.parse_args()
    if not DATA.exists():
        sys.exit(f"{DATA} is absent: the bench needs ../shared/data")
    args.work.mkdir(parents=True, exist_ok=True)
    cache_p = args.work / "results.json"
    cache = {} if args.fresh or not cache_p.exists() else json.loads(cache_p.read_text())
    # `recon` without --weights uses models/recon.ppsw (session 40); the cache keys carry a hash
    # of it, so that results of another model are not mixed in.
    weights = ROOT / "models" / "recon.ppsw"
    info = subprocess.run([BIN, "model", "info", "--json", "--weights", weights], capture_output=True, text=True)
    note = json.loads(info.stdout).get("note", "") if info.returncode == 0 else ""
    args.weights_note = "models/recon.ppsw" + (f" ({note})" if note else "")
    weights_tag = hashlib.sha256(weights.read_bytes()).hexdigest()[:12] if weights.exists() else "none"
    sets = args.sets.split(",")
    inputs = []
    if "abc" in sets:
        inputs += abc_set(args.work)
    if "meshes" in sets or "shadow" in sets:
        inputs += mesh_set(args.work, args.variants.split(",") if "meshes" in sets else ["none"], args.seed)
    if "shadow" in sets:
        inputs += shadow_set(args.work, args.seed)
    if "meshes" not in sets:
        inputs = [i for i in inputs if i[0] in ("abc", "shadow")]
    results, shadow = [], []
    for k, (s, shape, pts, gt) in enumerate(inputs):
        for meth, fn in METHODS.items():
            key = f"{s}/{shape}/{meth}/{args.resolution}" + (f"/{weights_tag}" if meth != "poisson" else "")
            if key not in cache and args.report_only:
                continue
            if key not in cache:
                out = args.work / "rec" / s / f"{shape}.{meth}.ply"
                out.parent.mkdir(parents=True, exist_ok=True)
                log(f"[{k + 1}/{len(inputs)}] {meth} {s}/{shape}")
                r = fn(pts, out, args)
                entry = {"set": s, "shape": shape, "method": meth, "out": str(out), "gt": str(gt), "pts": str(pts)}
                if r:
                    entry.update(r)
                    entry["metrics"] = eval_ours(out, gt)
                    if s == "shadow":
                        entry.update(shadow_errors(out, gt, pts))
                cache[key] = entry
                cache_p.write_text(json.dumps(cache, indent=1))
            e = cache[key]
            (shadow if s == "shadow" else results).append(e)
            if s == "shadow" and e.get("metrics"):
                results.append(e)
    # Cross-check on up to 12 pairs: both methods on the ABC shapes and on medium- and high-noise
    # scans of clean solids. Only closed, manifold reconstructions: inside/outside (IoU, F1) is
    # undefined for a mesh that does not bound a solid, and two robust inside tests may then
    # legitimately differ.
    cross = []
    solid = [e for e in results if e.get("metrics") and e["metrics"]["closed"] and e["metrics"]["manifold"]]
    pairs = [e for e in solid if e["set"] == "abc"]
    pairs += [e for e in solid if e["set"] in ("med", "high") and e["shape"] in ("bunny", "fandisk", "knot1", "eight")]
    pairs = pairs[:12]
    for e in pairs:
        ours = e["metrics"]
        ind = metrics_independent(e["out"], e["gt"])
        ok = (
            abs(ours["chamfer_x100"] - ind["chamfer_x100"]) <= 0.02 * ind["chamfer_x100"]
            and abs(ours["normal_error"] - ind["normal_error"]) <= 0.02 * ind["normal_error"]
            and abs(ours["iou"] - ind["iou"]) <= 0.02
            and abs(ours["f1"] - ind["f1"]) <= 0.02
        )
        cross.append({"pair": f"{e['set']}/{e['shape']} {e['method']}", "ours": ours, "independent": ind, "pass": ok})
        log(f"cross-check {e['set']}/{e['shape']} {e['method']}: {'pass' if ok else 'FAIL'} {ours} vs {ind}")
    machine = f"{platform.machine()}, {os.cpu_count()} cores"
    text = tables(results, cross, shadow, args, machine)
    if args.no_write:
        print(text)
    else:
        write_benchmarks(text)
        log("BENCHMARKS.md updated")
    if not all(c["pass"] for c in cross):
        sys.exit("metric cross-check failed")


if __name__ == "__main__":
    main()
