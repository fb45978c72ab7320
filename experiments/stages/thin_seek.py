"""The seek of ``seek.py`` kept only where it finds a sheet away from the large fit: each
network point is moved by the seek; where that move exceeds ``tau`` calibrated σ (the large
fit runs between the two faces of a thin wall, or is biased there) the point is put on a
plain fit over ``k`` input points around its sought position, and keeps that fit in the
relaxation; elsewhere the shipped projection (with its fit averaging) runs from the sought
point. The relaxation on the fits follows. Val and test meshes, i.i.d. and scan-like
clouds, each meshed with Co3Ne; the shipped stages and jetwlop beside them.

.venv/bin/python experiments/stages/thin_seek.py --noise 0.005 0.01 0.02 --scan 0.005 0.01 \
    --taus 1.5 3 --out experiments/rows/thin-seek-val.json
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

import variants  # noqa: E402
from seek import SEEK_K, STEPS, WIDTH, heights  # noqa: E402
from variants import input_clouds, keep_row, mesh_row, network_output  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _project, _relax, relax_step  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def seek_moves(points, cloud):
    """The seek's points and each one's move along its large fit's normal, in calibrated σ
    (zeros where the support is at its least: nothing is sought)."""
    noise = pj.estimate_noise(cloud)
    k = pj.support_size(noise)
    sigma = noise.calibrated_sigma()
    if k <= pj.ANCHOR_K:
        return points, np.zeros(len(points))
    large = pj.fit_support(points, cloud, k, noise.radius)
    dist, idx = cKDTree(cloud).query(points, k=SEEK_K, workers=-1)
    h = heights(large, cloud[idx]) / (WIDTH * sigma)
    start = heights(large, points[:, None, :])[:, 0] / (WIDTH * sigma)
    log_near = -(dist**2) / dist[:, -1:] ** 2
    t = start.copy()
    for _ in range(STEPS):
        w = np.exp(log_near - 0.5 * (h - t[:, None]) ** 2)
        t = (w * h).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300)
    move = (t - start) * WIDTH
    return points + (move * sigma)[:, None] * large.normal, np.abs(move)


def shipped(q, cloud):
    params = SimplifyParams(points=len(q))
    out, fits, stage = _project(q, cloud, params)
    out, _ = _relax(out, None, None, fits, params, relax_step(params, stage.meta["project"]))
    return out


def thin_seek(q, cloud, tau, k):
    params = SimplifyParams(points=len(q))
    s, move = seek_moves(q, cloud)
    out, fits, stage = _project(s, cloud, params)
    wall = move > tau
    if wall.any() and fits is not None:
        small = pj.fit_at(s, cloud, k)
        out = np.where(wall[:, None], small.apply(s), out)
        fits = fits.where(wall, small)
    out, _ = _relax(out, None, None, fits, params, relax_step(params, stage.meta["project"]))
    return out, float(wall.mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--noise", nargs="*", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--taus", nargs="+", type=float, default=[1.5, 3.0])
    ap.add_argument("--k", type=int, default=96)
    ap.add_argument("--cache", default="/tmp/stage-cache-current")
    ap.add_argument("--out", default="/tmp/thin-seek-val.json")
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    rows = []
    for kind, fi, name, v, fc, cloud, noise in input_clouds(
        a.noise, a.scan, a.meshes, split=a.split
    ):
        q = network_output(name, fi, cloud, noise, 15000, "" if kind == "iid" else "scan")
        base = dict(mesh=name, input=kind, noise=noise)
        jw = variants.jetwlop(q, cloud)
        keep_row(rows, mesh_row(jw, v, fc, KEYS, **base, method="jetwlop"))
        keep_row(rows, mesh_row(shipped(q, cloud), v, fc, KEYS, **base, method="shipped"))
        for tau in a.taus:
            t = time.perf_counter()
            out, share = thin_seek(q, cloud, tau, a.k)
            row = mesh_row(out, v, fc, KEYS, **base, method=f"thin_seek{tau:g}", share=share)
            row["s"] = round(time.perf_counter() - t, 2)
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
