"""The relaxation held near creases: on scans the relaxation raises p2f on every val mesh
(it fills the creases the network's points left thin, where every fit is worst;
experiments/results-history.md, "The relaxation on scans"). Here each point's travel limit
(relax's ``max_shift``, 1 spacing shipped) falls to 0 where the fits' normals turn: the crease
measure of a point is 1 − min |n_i · n_j| over its 8 nearest output points (their fits'
normals after the projection), taken as the largest over those 8 (a spacing's reach), and
the limit ramps from 1 at LO to 0 at HI. Whole pipeline on the val meshes (i.i.d. and
scan-like), the bench's metrics.

.venv/bin/python experiments/stages/crease_hold.py --variant hold --scan 0.005 0.01 --out F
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

from gap_snap import scan_inputs  # noqa: E402
from variants import val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
import pcsnet.relax as relax_module  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet.metrics import evaluate  # noqa: E402

LO, HI = 0.03, 0.134  # 1 − cos of 14° and 30°
STATE: dict = {}


def limits(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    near = cKDTree(points).query(points, k=9, workers=-1)[1]
    turn = 1.0 - np.abs(np.einsum("mki,mi->mk", normals[near[:, 1:]], normals)).min(axis=1)
    turn = turn[near].max(axis=1)
    STATE["held"] = int((turn > LO).sum())
    return np.clip((HI - turn) / (HI - LO), 0.0, 1.0)


def install() -> None:
    relax_stage = pipeline._relax
    original = relax_module.relax

    def held_relax(merged, seed_points, radii, fits, params, step):
        if fits is None:
            return relax_stage(merged, seed_points, radii, fits, params, step)
        cap = limits(merged, fits.normal)

        def relax_with_cap(*args, **kwargs):
            kwargs["max_shift"] = cap
            return original(*args, **kwargs)

        relax_module.relax = relax_with_cap
        try:
            return relax_stage(merged, seed_points, radii, fits, params, step)
        finally:
            relax_module.relax = original

    pipeline._relax = held_relax


def main() -> None:
    global LO, HI
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.01])
    ap.add_argument("--scan", nargs="*", type=float, default=[])
    ap.add_argument("--variant", choices=["pcsnet", "hold"], required=True)
    ap.add_argument("--ramp", nargs=2, type=float, default=[LO, HI])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    LO, HI = args.ramp
    if args.variant == "hold":
        install()
    rows = []
    inputs = [("iid", x) for x in val_inputs(args.noise)]
    inputs += [("scan", x) for x in scan_inputs(args.scan)]
    for kind, (f, v, fc, cloud, noise) in inputs:
        STATE["held"] = 0
        pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate(pts, mv, mf, v, fc, seed=0)
        row = {"mesh": f.stem, "input": kind, "noise": noise, "variant": args.variant}
        row.update(ramp=[LO, HI], held=STATE["held"], **ev)
        rows.append(row)
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
