"""The merge's elimination with each candidate's crowding divided by the number of surface
sheets around it, counted from the input: within the elimination's reach 2r a thin part's
two faces put about twice the input points of one face (n_big against k·(2r/ρ)², ρ the
distance to the k-th nearest input point, which stays on one face), so its candidates look
twice as crowded and the elimination thins them. Here each pair's contribution is divided
by the mean of its two points' sheet counts (count over the cloud's LEVEL-th percentile
count, clipped to [1, CLIP]), alone and with the cells drawn by area of `cell_repeats.py`.
Whole pipeline on the val meshes; the bench's metrics and the thin-part share
(pcsnet.feature_metrics).

.venv/bin/python experiments/stages/sheet_count.py --variant sheets --noise 0 0.01 --out F
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import cell_repeats  # noqa: E402
from variants import evaluate_thin, remember_input, val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet.sampling import eliminate  # noqa: E402

K_SMALL = 32
CLIP = 3.0
LEVEL = 25  # the percentile of the counts taken as one sheet (thin parts may hold half a cloud)
STATE: dict = {}


def sheet_counts(candidates: np.ndarray, unit: np.ndarray, reach: float) -> np.ndarray:
    """Sheets around each candidate, over the cloud's LEVEL-th percentile, in [1, CLIP]."""
    tree = STATE.get("tree")
    if tree is None or STATE.get("tree_of") is not unit:
        tree = STATE["tree"] = cKDTree(unit)
        STATE["tree_of"] = unit
    rho = tree.query(candidates, k=K_SMALL, workers=-1)[0][:, -1]
    big = tree.query_ball_point(candidates, reach, return_length=True, workers=-1)
    ratio = big / (K_SMALL * (reach / np.maximum(rho, 1e-12)) ** 2)
    return np.clip(ratio / np.percentile(ratio, LEVEL), 1.0, CLIP)


def eliminate_sheets(candidates, m, alpha=8.0):
    """pcsnet.sampling.eliminate with each pair's weight over the mean sheet count."""
    c = len(candidates)
    spacing = float(np.median(cKDTree(candidates).query(candidates, k=2)[0][:, 1]))
    reach = 2.0 * spacing * np.sqrt(c / m)
    s = sheet_counts(candidates, STATE["unit"], reach)
    STATE["last_s"] = s
    return eliminate(candidates, m, alpha, pair_weights=lambda i, j: 2.0 / (s[i] + s[j]))


def install_sheets() -> None:
    remember_input(STATE)
    pipeline.eliminate = eliminate_sheets


def main() -> None:
    global CLIP
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01])
    ap.add_argument("--variant", choices=["pcsnet", "sheets", "cells+sheets"], required=True)
    ap.add_argument("--clip", type=float, default=CLIP)
    ap.add_argument("--meshes", nargs="*", default=())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    CLIP = args.clip
    if args.variant != "pcsnet":
        install_sheets()
    if args.variant == "cells+sheets":
        cell_repeats.install()
    rows = []
    for f, v, fc, cloud, noise in val_inputs(args.noise, meshes=args.meshes):
        pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate_thin(pts, mv, mf, v, fc, cloud)
        row = {"mesh": f.stem, "noise": noise, "variant": args.variant, "clip": CLIP, **ev}
        rows.append(row)
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
