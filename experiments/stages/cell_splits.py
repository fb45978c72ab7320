"""Uniform-mode cells split by surface area: a Voronoi cell that spans both faces of a thin
part covers about twice a cell's surface and gets the same m outputs, so thin parts come
out of the network with fewer points than their share. Here a cell whose area (Σ over its
points of the squared distance to the 8th nearest input point, as `cell_repeats.py`)
exceeds the median by more than SPLIT_AT is split into round(area / median) cells by a few
k-means steps over its points (seeds: the points nearest the k-means centres), and every
point is assigned again to its nearest seed. Unlike the repeated draws of `cell_repeats.py`
each part gets its own patch, so the extra outputs do not pile up over the same ground.
Whole pipeline on the val meshes; the bench's metrics and the thin-part share.

.venv/bin/python experiments/stages/cell_splits.py --variant splits --noise 0 0.01 --out F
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

from variants import evaluate_thin, val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet import patches as P  # noqa: E402
from pcsnet.pipeline import Patches, StageRecord  # noqa: E402

SPLIT_AT = 1.5
KMEANS_STEPS = 5
STATE: dict = {}


def split_seeds(unit: np.ndarray, seeds: np.ndarray, labels: np.ndarray, seed: int):
    """Seeds with every cell of more than SPLIT_AT × the median area split by k-means."""
    area = cKDTree(unit).query(unit, k=9, workers=-1)[0][:, -1] ** 2
    mass = np.bincount(labels, area, len(seeds))
    med = float(np.median(mass))
    parts = np.where(mass > SPLIT_AT * med, np.maximum(1, np.rint(mass / med)), 1).astype(int)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(seeds) + 1))
    rng = np.random.default_rng(seed)
    out = []
    for c in np.flatnonzero(parts > 1):
        idx = order[bounds[c] : bounds[c + 1]]
        q = min(parts[c], len(idx))
        if q < 2:
            continue
        pts = unit[idx]
        centres = pts[P.fps_seeds(pts, q, int(rng.integers(1 << 31)))]
        for _ in range(KMEANS_STEPS):
            near = cKDTree(centres).query(pts, k=1)[1]
            for j in range(q):
                sel = near == j
                if sel.any():
                    centres[j] = pts[sel].mean(axis=0)
        nearest = idx[cKDTree(pts).query(centres, k=1)[1]]
        out.append((c, np.unique(nearest)))
    if not out:
        return seeds, 0
    keep = np.ones(len(seeds), dtype=bool)
    keep[[c for c, _ in out]] = False
    new = np.concatenate([seeds[keep], *[n for _, n in out]])
    return np.unique(new), len(new) - len(seeds)


def split_patch(unit, k, n, params, sal):
    if sal is not None:
        return ORIGINAL["patch"](unit, k, n, params, sal)
    t = time.perf_counter()
    seeds = P.lloyd_seeds(unit, P.fps_seeds(unit, k, params.seed), params.lloyd, params.seed)
    labels = P.voronoi_assign(unit, unit[seeds])
    seeds, added = split_seeds(unit, seeds, labels, params.seed)
    STATE["added"] = added
    labels = P.voronoi_assign(unit, unit[seeds])
    batch, frames, _ = P.extract_patches(unit, unit[seeds], labels, n, params.seed)
    patches = Patches(seeds=seeds, radii=None, batch=batch, frames=frames)
    return patches, StageRecord("patch", time.perf_counter() - t)


ORIGINAL = {"patch": pipeline._patch}


def install() -> None:
    pipeline._patch = split_patch


def main() -> None:
    global SPLIT_AT
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01])
    ap.add_argument("--variant", choices=["pcsnet", "splits"], required=True)
    ap.add_argument("--split-at", type=float, default=SPLIT_AT)
    ap.add_argument("--meshes", nargs="*", default=())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    SPLIT_AT = args.split_at
    if args.variant == "splits":
        install()
    rows = []
    for f, v, fc, cloud, noise in val_inputs(args.noise, meshes=args.meshes):
        STATE["added"] = 0
        pts, mv, mf, timings = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate_thin(pts, mv, mf, v, fc, cloud)
        row = {"mesh": f.stem, "noise": noise, "variant": args.variant, "split_at": SPLIT_AT}
        row.update(ev, added_patches=STATE["added"], seconds=timings.get("total"))
        rows.append(row)
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
