"""Uniform-mode cells split at the faces of a thin part: a Voronoi cell that spans both
faces of a plate gives the network one patch holding two sheets, and its m outputs come out
as one sheet between them (half the points a face should get; the projection then moves
each to the nearer face). Here the points of each cell are fitted with a plane (PCA) and
their offsets along its normal split in two by a 1D 2-means; where the middle half of the
gap between the groups' means holds at most SEPARATION of the cell's points (one curved sheet
spreads its offsets over the gap: a cap holds a quarter there), or with ``--test separation``
where the groups' means lie at least SEPARATION pooled spreads apart (a cap's offsets, spread
evenly, give 3.5), and each group holds at least MIN_SHARE of the points, the
cell's seed is replaced by two, the point of each group nearest its centroid, and every
point is assigned again to its nearest seed (the faces then fall in different cells).
Optionally with the elimination of `normal_offset.py`. Whole pipeline on the val meshes.

.venv/bin/python experiments/stages/face_splits.py --variant faces --noise 0 0.01 --out F
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import normal_offset  # noqa: E402
from variants import evaluate_thin, val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet import patches as P  # noqa: E402
from pcsnet.pipeline import Patches, StageRecord  # noqa: E402

# "gap": the most of a cell's points the middle of the gap between the groups may hold;
# "separation": the least gap between the groups' means, in units of their pooled spread
TEST = "gap"
SEPARATION = 0.05
MIN_SHARE = 0.2
MIN_POINTS = 32
STATE: dict = {}


def two_means(o: np.ndarray, steps: int = 8):
    thr = float(np.median(o))
    for _ in range(steps):
        lo, hi = o < thr, o >= thr
        if not lo.any() or not hi.any():
            return None
        new = 0.5 * (o[lo].mean() + o[hi].mean())
        if new == thr:
            break
        thr = new
    return o < thr


def face_seeds(unit: np.ndarray, seeds: np.ndarray, labels: np.ndarray):
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(seeds) + 1))
    keep = np.ones(len(seeds), dtype=bool)
    extra = []
    for c in range(len(seeds)):
        idx = order[bounds[c] : bounds[c + 1]]
        if len(idx) < MIN_POINTS:
            continue
        pts = unit[idx]
        x = pts - pts.mean(axis=0)
        n = np.linalg.eigh(x.T @ x)[1][:, 0]
        o = x @ n
        low = two_means(o)
        if low is None:
            continue
        share = min(low.mean(), 1.0 - low.mean())
        if share < MIN_SHARE:
            continue
        a, b = o[low].mean(), o[~low].mean()
        if TEST == "gap":
            if np.mean(np.abs(o - 0.5 * (a + b)) < 0.25 * (b - a)) > SEPARATION:
                continue
        else:
            spread = np.sqrt(0.5 * (o[low].var() + o[~low].var())) + 1e-12
            if (b - a) / spread < SEPARATION:
                continue
        keep[c] = False
        for group in (low, ~low):
            g = pts[group]
            extra.append(idx[group][np.argmin(((g - g.mean(axis=0)) ** 2).sum(axis=1))])
    if not extra:
        return seeds, 0
    return np.unique(np.concatenate([seeds[keep], np.array(extra)])), len(extra) // 2


def face_patch(unit, k, n, params, sal):
    if sal is not None:
        return ORIGINAL["patch"](unit, k, n, params, sal)
    t = time.perf_counter()
    seeds = P.lloyd_seeds(unit, P.fps_seeds(unit, k, params.seed), params.lloyd, params.seed)
    labels = P.voronoi_assign(unit, unit[seeds])
    seeds, split = face_seeds(unit, seeds, labels)
    STATE["split"] = split
    labels = P.voronoi_assign(unit, unit[seeds])
    batch, frames, _ = P.extract_patches(unit, unit[seeds], labels, n, params.seed)
    patches = Patches(seeds=seeds, radii=None, batch=batch, frames=frames)
    return patches, StageRecord("patch", time.perf_counter() - t)


ORIGINAL = {"patch": pipeline._patch}


def install() -> None:
    pipeline._patch = face_patch


def main() -> None:
    global SEPARATION, TEST
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01])
    ap.add_argument("--variant", choices=["pcsnet", "faces", "faces+offset"], required=True)
    ap.add_argument("--test", choices=["gap", "separation"], default=TEST)
    ap.add_argument("--separation", type=float, default=SEPARATION)
    ap.add_argument("--meshes", nargs="*", default=())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    SEPARATION, TEST = args.separation, args.test
    if args.variant != "pcsnet":
        install()
    if args.variant == "faces+offset":
        normal_offset.install()
    rows = []
    for f, v, fc, cloud, noise in val_inputs(args.noise, meshes=args.meshes):
        STATE["split"] = 0
        pts, mv, mf, timings = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate_thin(pts, mv, mf, v, fc, cloud)
        row = {"mesh": f.stem, "noise": noise, "variant": args.variant}
        row.update(test=TEST, separation=SEPARATION, split_cells=STATE["split"], **ev)
        row["seconds"] = timings.get("total")
        rows.append(row)
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
