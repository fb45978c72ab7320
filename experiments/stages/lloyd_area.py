"""The Lloyd steps' area weights and the thin parts' share of the output (val, σ = 1% and
scan-like input): the patch seeds' Lloyd steps weight each input point by the squared
distance to its 8th nearest neighbour, so that a densely sampled region does not pull the
centroids; on a part thinner than that distance the neighbours come from both sides, the
weight halves, and the part gets fewer seeds (and so fewer output points) than its area.

Variants (``--area``): ``knn`` (shipped), ``count`` (every input point weighs the same: right
for i.i.d. clouds, wrong where the density varies, as on scans).

    .venv/bin/python experiments/stages/lloyd_area.py --area count --split val --out F
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pcsnet import bench, patches, pipeline  # noqa: E402


def lloyd_counts(points, seeds, iterations, seed):
    """:func:`pcsnet.patches.lloyd_seeds` with every input point weighing the same."""
    from scipy.spatial import cKDTree

    pts = patches.as_points(points)
    idx = np.asarray(seeds, dtype=np.int64)
    if iterations <= 0 or len(idx) < 2:
        return idx
    n, k = len(pts), len(idx)
    size = min(n, max(patches.LLOYD_MIN_POINTS, patches.LLOYD_POINTS_PER_CELL * k))
    sub = np.arange(n)
    if size < n:
        sub = np.sort(np.random.default_rng(seed + 1).choice(n, size, replace=False))
    cloud = pts[sub]
    tree = cKDTree(cloud, balanced_tree=False)
    leaf = tree.indices
    ordered = cloud[leaf]
    area = np.ones(len(cloud))
    cur = pts[idx]
    label = np.empty(len(cloud), dtype=np.intp)
    for _ in range(iterations):
        label[leaf] = patches._nearest_seed(cur, ordered)
        mass = np.bincount(label, area, k)
        cen = np.stack([np.bincount(label, area * cloud[:, c], k) for c in range(3)], axis=1)
        moved = mass > 0
        cen[moved] /= mass[moved, None]
        cen[~moved] = cur[~moved]
        new = sub[tree.query(cen, k=1, workers=-1)[1]]
        new[~moved] = idx[~moved]
        if len(np.unique(new)) < k:
            break
        idx, cur = new, pts[new]
    return idx


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--area", choices=("knn", "count"), default="knn")
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.01])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.area == "count":
        pipeline.lloyd_seeds = lloyd_counts
    rows = bench.quality(
        bench.DEFAULT_DATA,
        args.split,
        ["pcsnet"],
        args.noise,
        None,
        threads=1,
        scans=args.scan,
        features=True,
    )
    for r in rows:
        r["method"] = f"pcsnet,lloyd_area={args.area}"
    Path(args.out).write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
