"""Points left in the gap of a thin wall moved onto its nearer face, after the relaxation.

On `casting` the worst tenth of the output points lie inside the walls, where no input point
is: their nearest input point is 3.5× as far as the median output point's (scan 0.5%: 143
against 41, 1e-4), because the projection's large fit spans both faces and lands between
them. Here a point whose nearest input point is farther than FACTOR × the median over the
output moves along the normal of the fit it was projected onto to the nearest mode of the
heights of its K nearest input points (the densest of the 1-D mean-shift modes from five
starting heights, kernel width
max(σ, input spacing), σ the projection's calibrated noise). Only those points move; the
others keep the shipped pipeline's positions. Whole pipeline on the val meshes (i.i.d. and
scan-like), the bench's metrics.

.venv/bin/python experiments/stages/gap_snap.py --noise 0 0.01 0.02 --scan 0.005 0.01 --out F
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import DATA, remember_input, val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet.bench import manifest_meshes  # noqa: E402
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.metrics import evaluate  # noqa: E402
from pcsnet.project import estimate_noise  # noqa: E402
from pcsnet.sampling import unit_sphere_frame  # noqa: E402
from pcsnet.scanner import ScanParams, scan  # noqa: E402

FACTOR = 2.5
K = 64
STEPS = 12
STATE: dict = {}


def snap(points: np.ndarray, unit: np.ndarray, normals: np.ndarray, sigma: float) -> np.ndarray:
    tree = cKDTree(unit)
    d = tree.query(points, k=1, workers=-1)[0]
    far = np.flatnonzero(d > FACTOR * np.median(d))
    STATE["moved"] = len(far)
    if not len(far):
        return points
    spacing = float(np.median(tree.query(unit[:: max(1, len(unit) // 20000)], k=2)[0][:, 1]))
    width = max(sigma, spacing)
    idx = tree.query(points[far], k=K, workers=-1)[1]
    n = normals[far]
    h = ((unit[idx] - points[far][:, None, :]) * n[:, None, :]).sum(axis=2)
    # mean shift from five starting heights (the quantiles of the heights); the mode with
    # the most kernel weight wins
    best = np.zeros(len(far))
    best_w = np.full(len(far), -1.0)
    for q in (0.1, 0.3, 0.5, 0.7, 0.9):
        at = np.quantile(h, q, axis=1)
        for _ in range(STEPS):
            w = np.exp(-0.5 * ((h - at[:, None]) / width) ** 2)
            at = (w * h).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300)
        mass = np.exp(-0.5 * ((h - at[:, None]) / width) ** 2).sum(axis=1)
        better = mass > best_w
        best[better], best_w[better] = at[better], mass[better]
    at = best
    out = points.copy()
    out[far] = points[far] + at[:, None] * n
    return out


def install() -> None:
    relax_stage = pipeline._relax
    remember_input(STATE)

    def relax_then_snap(merged, seed_points, radii, fits, params, step):
        out, stage = relax_stage(merged, seed_points, radii, fits, params, step)
        t = time.perf_counter()
        if fits is not None:
            unit = STATE["unit"]
            sigma = estimate_noise(unit).calibrated_sigma()
            out = snap(out, unit, fits.normals_at(out), sigma)
        STATE["snap_seconds"] = time.perf_counter() - t
        return out, stage

    pipeline._relax = relax_then_snap


def scan_inputs(noises):
    for noise in noises:
        for fi, f in enumerate(manifest_meshes(DATA, "val")):
            v, fc = read_mesh(f)
            v = unit_sphere_frame(v).forward(v)
            yield f, v, fc, scan(v, fc, 150_000, ScanParams(noise=noise), seed=fi)[0], noise


def main() -> None:
    global FACTOR
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.01])
    ap.add_argument("--scan", nargs="*", type=float, default=[])
    ap.add_argument("--variant", choices=["pcsnet", "snap"], required=True)
    ap.add_argument("--factor", type=float, default=FACTOR)
    ap.add_argument("--meshes", nargs="*", default=())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    FACTOR = args.factor
    if args.variant == "snap":
        install()
    rows = []
    inputs = [("iid", x) for x in val_inputs(args.noise, meshes=args.meshes)]
    inputs += [("scan", x) for x in scan_inputs(args.scan)]
    for kind, (f, v, fc, cloud, noise) in inputs:
        if args.meshes and not any(s in f.stem for s in args.meshes):
            continue
        STATE["moved"] = 0
        pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate(pts, mv, mf, v, fc, seed=0)
        row = {"mesh": f.stem, "input": kind, "noise": noise, "variant": args.variant}
        row.update(factor=FACTOR, moved=STATE["moved"], **ev)
        rows.append(row)
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
