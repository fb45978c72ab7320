"""A seek before the projection: each output point moved along the normal of its large
(unbanded) fit to the nearest mode of the heights of its 96 nearest input points (a
one-dimensional mean shift, Gaussian kernel 0.7 calibrated σ), then the shipped projection
from there and the relaxation on its fits, on the val meshes (p2f, 1e-4).

A point the network leaves inside a wall a few σ thick otherwise gets its anchor, and so its
band, on the wall's middle. Lab notes: experiments/results-history.md.

.venv/bin/python experiments/stages/seek.py --noise 0.005 0.01 0.02 [--meshes fish ...]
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

from variants import val_clouds  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402
from pcsnet.relax import relax  # noqa: E402

SEEK_K = 96
WIDTH = 0.7
STEPS = 15


def heights(fits: pj.Fits, p: np.ndarray) -> np.ndarray:
    """Heights (M, k) of p : (M, k, 3) above the quadratic fits, one per row."""
    frame = np.concatenate([fits.normal[:, :, None], fits.tangents.transpose(0, 2, 1)], 2)
    local = np.matmul(p - fits.centroid[:, None, :], frame)
    h, u, v = local[:, :, 0], local[:, :, 1], local[:, :, 2]
    co = fits.coef[:, :, None]
    quad = co[:, 0] * u * u + co[:, 1] * u * v + co[:, 2] * v * v + co[:, 3] * u + co[:, 4] * v
    return h - quad - co[:, 5]


def seek_moves(points: np.ndarray, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sought points and each one's move along its large fit's normal, in calibrated σ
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


def seek(points: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    return seek_moves(points, cloud)[0]


def shipped(start: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    out, _, fits = pj.project_auto(start, cloud, with_fits=True)
    return relax(out, iterations=30, surfaces=fits.surfaces())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--noise", nargs="+", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--out", default="/tmp/seek.json")
    a = ap.parse_args()
    rows = []
    for name, v, fc, cloud, noise, q in val_clouds(a.meshes, a.noise):
        row = {"mesh": name, "noise": noise}
        for label in ("shipped", "seek"):
            t = time.perf_counter()
            out = shipped(seek(q, cloud) if label == "seek" else q, cloud)
            row[f"{label}_s"] = round(time.perf_counter() - t, 2)
            row[label] = float(point_to_surface_distances(out, v, fc).mean() * 1e4)
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps(rows, indent=1))
    for noise in a.noise:
        r = [x for x in rows if x["noise"] == noise]
        wins = sum(x["seek"] < x["shipped"] for x in r)
        mean = [np.mean([x[k] for x in r]) for k in ("shipped", "seek")]
        print(f"σ={noise:g}: shipped {mean[0]:.2f}, seek {mean[1]:.2f}, better on {wins}/{len(r)}")


if __name__ == "__main__":
    main()
