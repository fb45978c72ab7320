"""The projection on input much denser than its noise. ``--ratio 99`` runs the product as
it is (its support at the input's density, ``pcsnet.project.support_at_density``), with
``--whole`` as it was before that (the noise measured on the whole cloud, the support capped
at 384 points). The variants that led to it: when the input's noise estimate has
σ / r above ``--ratio`` (r the radius of its 32-point fits; the calibration of
``NoiseEstimate.calibrated_sigma`` stops at 0.41, and the support law is at its cap from
0.3), the projection fits a random subsample of the input instead, halved until its own
estimate is back under ``--ratio`` (at least ``--floor`` points). Everything else is the
shipped pipeline. Each mesh in its unit sphere, ``--n`` area-uniform samples with Gaussian
noise of each σ, simplified to 10%; the mean distance of the output points to the GT mesh.

.venv/bin/python experiments/stages/dense_projection.py --split val --n 1000000 \
    --noise 0.01 0.02 --out experiments/rows/dense-projection-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench_clouds import dense_clouds, p2f_row  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.pipeline import SimplifyParams, simplify  # noqa: E402

_shipped_project_auto = pj.project_auto
STATE = {"reference": 0, "ratio": 0.3, "floor": 100_000, "used": None, "gamma": None, "k": None}
_shipped_support_size = pj.support_size
_shipped_calibrated = pj.NoiseEstimate.calibrated_sigma


def _project_auto(
    points, surface, seed=0, workers=-1, with_fits=False, blend=True, noise=None, trees=None
):
    surf = np.asarray(surface)
    est = noise if noise is not None else pj.estimate_noise(surf, seed=seed)
    n = len(surf)
    rng = np.random.default_rng(seed)
    sub = surf
    if STATE["reference"]:  # the estimate on a subsample of the reference's size
        if n > STATE["reference"]:
            n = STATE["reference"]
            sub = surf[np.sort(rng.choice(len(surf), size=n, replace=False))]
            est = pj.estimate_noise(sub, seed=seed)
    else:
        while (
            est.radius > 0 and est.sigma / est.radius > STATE["ratio"] and n // 2 >= STATE["floor"]
        ):
            n //= 2
            sub = surf[np.sort(rng.choice(len(surf), size=n, replace=False))]
            est = pj.estimate_noise(sub, seed=seed)
    STATE["used"] = n
    if sub is surf:
        return _shipped_project_auto(points, surf, seed, workers, with_fits, blend, noise, trees)
    if STATE["gamma"] is None:  # the subsample's fits
        if trees:
            trees.clear()
        return _shipped_project_auto(points, sub, seed, workers, with_fits, blend, est, None)
    # every input point, the support scaled from the subsample's by (N / n)^gamma, the band
    # from the subsample's calibrated σ
    k = int(round(_shipped_support_size(est) * (len(surf) / n) ** STATE["gamma"]))
    sigma = est.calibrated_sigma()
    STATE["k"] = k
    full = noise if noise is not None else pj.estimate_noise(surf, seed=seed)
    pj.support_size = lambda _noise, *a, **kw: k
    pj.NoiseEstimate.calibrated_sigma = lambda self: sigma
    try:
        return _shipped_project_auto(points, surf, seed, workers, with_fits, blend, full, trees)
    finally:
        pj.support_size = _shipped_support_size
        pj.NoiseEstimate.calibrated_sigma = _shipped_calibrated


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--noise", nargs="*", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--ratio", type=float, default=0.3)
    ap.add_argument("--floor", type=int, default=100_000)
    ap.add_argument("--reference", type=int, default=0, help="estimate on this many points")
    ap.add_argument(
        "--whole",
        action="store_true",
        help="the product with its noise measured on the whole cloud (REFERENCE_POINTS = 0: "
        "the support law at the cloud's own density, capped at 384)",
    )
    ap.add_argument(
        "--gamma", type=float, default=None, help="every point, k scaled by (N/n)^gamma"
    )
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    STATE.update(ratio=args.ratio, floor=args.floor, gamma=args.gamma, reference=args.reference)
    if args.whole:
        pj.REFERENCE_POINTS = 0
    pj.project_auto = _project_auto
    if args.reference:
        method = f"pcsnet[dense reference {args.reference} gamma {args.gamma}]"
    elif args.ratio < 1:
        method = f"pcsnet[dense ratio {args.ratio:g} floor {args.floor} gamma {args.gamma}]"
    else:  # the lab's subsampling never runs: the product as it is
        method = "pcsnet[whole-cloud noise]" if args.whole else "pcsnet"
    rows = []
    for path, v, f, sigma, cloud in dense_clouds(args.split, args.n, args.noise, args.meshes):
        params = SimplifyParams(points=args.n // 10, threads=args.threads, seed=0)
        STATE["k"] = None
        t = time.perf_counter()
        res = simplify(cloud, params)
        row = p2f_row(path, v, f, args.n, sigma, res.points, time.perf_counter() - t)
        row["method"] = method
        row["projected_on"] = STATE["used"]
        row["k"] = STATE["k"] or res.meta["project"]["k"]
        rows.append(row)
        print(
            f"{path.stem} σ={sigma}: p2f {row['p2f']:.3e} on {STATE['used']} k {row['k']} "
            f"{row['seconds']:.1f}s",
            flush=True,
        )
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
