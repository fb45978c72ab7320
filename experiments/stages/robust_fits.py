"""The projection's large fits made robust: after the shipped fit, each neighbour's weight is
multiplied by Tukey's biweight of its residual from that fit, (1 − (r / cσ)²)² inside cσ
and 0 outside (σ the input's calibrated noise, r in the input's units), and the fit is made
again, ``--iterations`` times. Where a support straddles a thin wall's far face or a
crease, those neighbours lie far off the fitted height and drop out; on a smooth surface
almost every residual is inside cσ and the fit stays as it was. Only the large, banded fit
changes (the small and anchor fits, the blend, the second pass, the fit averaging and the
relaxation are the shipped ones). The clouds and the scoring are those of ``pcsnet.bench``
(the noise-range bench's rows are comparable row for row).

.venv/bin/python experiments/stages/robust_fits.py --split val --noise 0.01 0.02 \
    --c 3 --out experiments/rows/robust-fits-val.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench_clouds import quality_rows  # noqa: E402

import pcsnet.project as pj  # noqa: E402

_shipped_fit_near = pj._fit_near
_shipped_project_once = pj._project_once
STATE = {"sigma": 0.0, "c": 3.0, "iterations": 1}


def _robust_fit_near(surf, idx, dist, k, counts, anchor=None, band=0.0, at=None):
    """:func:`pcsnet.project._fit_near`; the banded (large) fit refitted with Tukey weights."""
    out = _shipped_fit_near(surf, idx, dist, k, counts, anchor, band, at)
    sigma = STATE["sigma"]
    if anchor is None or band <= 0 or sigma <= 0:
        return out
    idx, dist = idx[:, :k], dist[:, :k]
    nb = surf[idx]
    w0, noise = pj.fit_weights(dist, idx, counts, pj._band_weights(nb, anchor, slice(None), band))
    centroid, tangents, normal, coef = out[0], out[1], out[2], out[3]
    cut = STATE["c"] * sigma
    for _ in range(STATE["iterations"]):
        rel = nb - centroid[:, None, :]
        u = (rel * tangents[:, None, 0]).sum(axis=2)
        v = (rel * tangents[:, None, 1]).sum(axis=2)
        h = (rel * normal[:, None, :]).sum(axis=2)
        basis = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=2)
        r = h - (basis * coef[:, None, :]).sum(axis=2)
        t = np.clip(1.0 - (r / cut) ** 2, 0.0, None) ** 2
        w = w0 * t
        # a support left with too little weight keeps the shipped fit
        ok = (t > 0).sum(axis=1) >= 12
        w[~ok] = w0[~ok]
        centroid, tangents, normal, coef, _, spread = pj._fit(nb, w, True, at, noise)
    reach = out[4]
    return centroid, tangents, normal, coef, reach, spread if at is not None else None


def _project_once(pts, surf, noise, *args, **kwargs):
    STATE["sigma"] = noise.calibrated_sigma()
    return _shipped_project_once(pts, surf, noise, *args, **kwargs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[])
    ap.add_argument("--c", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    STATE.update(c=args.c, iterations=args.iterations)
    pj._fit_near = _robust_fit_near
    pj._project_once = _project_once
    name = f"pcsnet[robust c={args.c:g} it={args.iterations}]"
    quality_rows(args.split, "pcsnet", args.noise, args.scan, args.meshes, name, args.out)


if __name__ == "__main__":
    main()
