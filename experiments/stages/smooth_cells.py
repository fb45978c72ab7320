"""The input smoothing made on cell centroids: the input is binned into cells of about
``--per-cell`` points (``pcsnet.project.aggregate``'s cells), a fit of the ``k / per-cell``
nearest centroids, weighted by their counts, is made at each centroid, and every input
point moves onto its own cell's fit. Against the product's smoothing (a fit of the 48
nearest points at every fourth point along a Z-order curve, each point onto the fit of
its nearest fitted point) it needs no search of the fitted points and a quarter of the
neighbours per fit. Everything else is the shipped pipeline with ``smooth_input=on``; the
clouds and the scoring are those of ``pcsnet.bench`` (rows comparable with the
noise-range bench's).

.venv/bin/python experiments/stages/smooth_cells.py --split val --noise 0.005 0.01 0.02 \
    --scan 0.005 0.01 --out experiments/rows/smooth-cells-val.json
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench_clouds import quality_rows  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.sampling import as_points, column_max, column_min  # noqa: E402

STATE = {"per_cell": 4.0, "k": pj.SMOOTH_K}


def _cells(pts: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroids, counts and each point's cell (``pcsnet.project.aggregate``'s cells)."""
    lo = column_min(pts)
    inverse = pj._cell_ranks(pts, lo, cell)
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, pts[:, d]) for d in range(3)], axis=1)
    return sums / counts[:, None], counts.astype(np.float64), inverse


def smooth_cells(points, k=pj.SMOOTH_K, workers=-1, tree=None, every=pj.SMOOTH_EVERY):
    """``points`` moved onto count-weighted fits of cell centroids (module docstring)."""
    pts = as_points(points).astype(np.float64)
    k = min(int(STATE["k"]), len(pts))
    if k < 6:
        return pts.copy()
    per_cell = STATE["per_cell"]
    diag = float(np.linalg.norm(column_max(pts) - column_min(pts)))
    cell = diag * math.sqrt(per_cell / len(pts))
    centres, counts, inverse = _cells(pts, cell)
    # on a surface the count grows as cell²: one correction
    centres, counts, inverse = _cells(pts, cell * math.sqrt(per_cell / counts.mean()))
    kk = int(min(len(centres), max(6, round(k / counts.mean()))))
    fits = pj.fit_at(centres, centres, kk, workers, weights=counts, spread=False)
    return fits.rows(inverse).apply(pts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--per-cell", type=float, default=4.0)
    ap.add_argument("--k", type=int, default=pj.SMOOTH_K, help="input points per fit")
    ap.add_argument("--product", action="store_true", help="the product's smoothing instead")
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    STATE.update(per_cell=args.per_cell, k=args.k)
    if args.product:
        name = "pcsnet,smooth_input=on"
    else:
        pj.smooth_points = smooth_cells
        name = f"pcsnet,smooth_input=on[cells of {args.per_cell:g}, k {args.k}]"
    quality_rows(
        args.split, "pcsnet,smooth_input=on", args.noise, args.scan, args.meshes, name, args.out
    )


if __name__ == "__main__":
    main()
