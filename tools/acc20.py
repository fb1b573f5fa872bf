#!/usr/bin/env python3
"""The 20-scan accuracy and topology loop of BENCHMARKS.md (Meshing / Pipeline sections).

Standard library only (the machine's python3 has no numpy). Scans: the 3 abc_minimal test shapes
(04_pts_vis as given); `ppsurf-stream scan --variant med|high --seed 42` of bone, bunny, cow,
eight, fandisk, knot1; `--variant none` of bunny, fandisk, knot1, eight, rotor. Each scan goes
through `recon --resolution R [--weights W]`, `eval --json` and `validate --json`; one TSV row
per scan, then means per set and over all 20.

    python3 tools/acc20.py --work /tmp/acc --tag s7113 --weights models/checkpoint/model-0007113.ppsw

Scans are made once per work directory and reused; reconstructions are per tag. `--only none`
restricts the sets (comma list of abc, med, high, none). `--components` also prints, per mesh,
each component's faces, genus and signed volume (tools/components.py). `--tile T` runs the main
job instead of `recon` (`ppsurf-stream --tile T SCAN -o OUT`: the streaming pipeline at its
derived h, e.g. T = 0.5 cuts these unit-cube scans into 2-3 tiles per axis); `--config` then
changes the pipeline's settings.
"""

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"
BIN = ROOT / "target" / "release" / "ppsurf-stream"
MESHES = DATA / "meshes"
NOISY = ["bone", "bunny", "cow", "eight", "fandisk", "knot1"]
CLEAN = ["bunny", "fandisk", "knot1", "eight", "rotor"]


def mesh_file(name):
    for ext in ("ply", "obj", "off"):
        p = MESHES / f"{name}.{ext}"
        if p.exists():
            return p
    raise FileNotFoundError(f"no mesh {name} in {MESHES}")


def scans(work, sets):
    """(set, name, points, ground truth) of the scans in `sets`, making the virtual ones if missing."""
    out = []
    abc = DATA / "abc_minimal"
    if "abc" in sets:
        for line in (abc / "testset.txt").read_text().split():
            out.append(("abc", line[:8], abc / "04_pts_vis" / f"{line}.xyz.ply", abc / "03_meshes" / f"{line}.ply"))
    for variant, names in (("med", NOISY), ("high", NOISY), ("none", CLEAN)):
        if variant not in sets:
            continue
        for name in names:
            pts = work / "scans" / f"{name}_{variant}.ply"
            gt = work / "scans" / f"{name}_gt.ply"
            if not pts.exists() or not gt.exists():
                pts.parent.mkdir(parents=True, exist_ok=True)
                subprocess.run(
                    [BIN, "-q", "scan", mesh_file(name), "-o", pts, "--variant", variant,
                     "--seed", "42", "--normalized-mesh", gt], check=True)
            out.append((variant, name, pts, gt))
    return out


def run_json(cmd, ok_codes=(0,)):
    """Parsed JSON stdout and the exit code (validate exits 70 on an invalid mesh, still printing)."""
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if p.returncode not in ok_codes:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: exit {p.returncode}: {p.stderr[-2000:]}")
    return json.loads(p.stdout), p.returncode


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--tag", required=True)
    ap.add_argument("--weights", type=Path)
    ap.add_argument("--config", type=Path)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--only", default="abc,med,high,none")
    ap.add_argument("--components", action="store_true")
    ap.add_argument("--tile", type=float, help="run the tiled main job with this tile edge instead of recon")
    a = ap.parse_args()
    sets = a.only.split(",")
    rec_dir = a.work / a.tag
    rec_dir.mkdir(parents=True, exist_ok=True)
    keys = ["chamfer_x100", "iou", "f1", "normal_error", "components", "genus", "secs"]
    rows = []
    print("set\tname\t" + "\t".join(keys) + "\tvalid", flush=True)
    for s, name, pts, gt in scans(a.work, sets):
        rec = rec_dir / f"{name}_{s}.ply"
        cmd = [BIN, "-q"]
        if a.config:
            cmd += ["--config", a.config]
        if a.tile:
            cmd += ["--tile", str(a.tile), pts, "-o", rec]
        else:
            cmd += ["recon", pts, "-o", rec, "--resolution", str(a.resolution)]
        if a.weights:
            cmd += ["--weights", a.weights]
        t = time.time()
        subprocess.run([str(c) for c in cmd], check=True)
        secs = time.time() - t
        shutil.rmtree(f"{rec}.work", ignore_errors=True)
        ev, _ = run_json([BIN, "-q", "eval", rec, gt, "--json"])
        va, code = run_json([BIN, "-q", "validate", rec, "--json"], ok_codes=(0, 70))
        r = {"set": s, "name": name, "secs": secs, **{k: ev[k] for k in keys[:4]},
             "components": va["components"], "genus": va["genus"], "valid": code == 0}
        rows.append(r)
        print(f"{s}\t{name}\t" + "\t".join(f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]) for k in keys)
              + f"\t{r['valid']}", flush=True)
        if a.components:
            subprocess.run([sys.executable, str(ROOT / "tools" / "components.py"), str(rec)])
    print()
    for s in sets + ["all"]:
        sel = [r for r in rows if s == "all" or r["set"] == s]
        if not sel:
            continue
        means = [sum(r[k] for r in sel) / len(sel) for k in keys]
        print(f"mean\t{s} ({len(sel)})\t" + "\t".join(f"{m:.3f}" for m in means))


if __name__ == "__main__":
    main()
