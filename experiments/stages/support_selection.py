"""The projection's support on thin walls at high noise: the band, the guard fit and a
per-point choice of the support by intersecting confidence intervals (val and test).

On `casting` and `chair` (test) at σ = 2% the shipped projection pulls the points into the
walls (most of `casting` is 2–4σ thick); each variant here changes one setting of
:mod:`pcsnet.project` for the whole pipeline:

- ``--band B``: the anchor band's half-width in calibrated σ (``BAND``, shipped 3);
- ``--guard-divisor D``: the guard fit's support, the large one's over D (shipped 4);
- ``--second-pass-noise S``: ``SECOND_PASS_NOISE`` (shipped 1.5);
- ``--gamma G`` (> 0): the large fit replaced, point by point, by the fit of a ladder of
  supports k, k/2, k/4, k/8 (at least 24 points, each with the anchor band) chosen by the
  intersection of confidence intervals: the intervals h_j ± G·σ·s_j of the fits' heights
  at the point (s_j their spreads), from the smallest support up; the largest support
  whose interval meets every smaller one's.

Prints one line per mesh (D_c in 1e-5, p2f in 1e-4, the mesh made as the bench makes it)
and the means; ``--out`` keeps the rows as JSON.

    .venv/bin/python experiments/stages/support_selection.py --split val --noise 0.02 \
        --gamma 1.5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pcsnet import bench, project  # noqa: E402
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.metrics import point_to_face, surface_distances  # noqa: E402
from pcsnet.sampling import sample_surface, unit_sphere_frame  # noqa: E402

LEAST = 24  # the smallest support of the ladder
LEVELS = 4  # supports in the ladder: k, k/2, k/4, k/8


def ici_fit_support(gamma: float, shipped):
    """``pcsnet.project.fit_support`` whose banded (large) fits are chosen point by point
    from a ladder of supports by intersecting confidence intervals (``gamma``)."""

    def fit_support(pts, surf, k, radius, workers=-1, anchor=None, band=0.0, tree=None):
        big = shipped(pts, surf, k, radius, workers, anchor, band, tree)
        if anchor is None or band <= 0:
            return big
        sigma = band / project.BAND
        ks = [k]
        while len(ks) < LEVELS and ks[-1] // 2 >= LEAST:
            ks.append(ks[-1] // 2)
        ks = ks[::-1]  # smallest first
        fits = [shipped(pts, surf, kk, radius, workers, anchor, band) for kk in ks[:-1]]
        fits.append(big)
        base = big.apply(pts)
        h = np.stack([((f.apply(pts) - base) * big.normal).sum(axis=1) for f in fits], 1)
        s = np.stack([f.spread for f in fits], axis=1) * sigma
        lo = np.maximum.accumulate(h - gamma * s, axis=1)
        hi = np.minimum.accumulate(h + gamma * s, axis=1)
        ok = lo <= hi
        choice = np.where(ok.all(axis=1), len(ks) - 1, np.argmin(ok, axis=1) - 1).clip(0)
        out = big
        for j in range(len(ks) - 1):
            out = out.where(choice == j, fits[j])
        return out

    return fit_support


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--meshes", nargs="*", default=None, help="mesh names (default: all)")
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--band", type=float, default=project.BAND)
    ap.add_argument("--guard-divisor", type=int, default=project.GUARD_DIVISOR)
    ap.add_argument("--second-pass-noise", type=float, default=project.SECOND_PASS_NOISE)
    ap.add_argument("--gamma", type=float, default=0.0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    project.BAND = args.band
    project.GUARD_DIVISOR = args.guard_divisor
    project.SECOND_PASS_NOISE = args.second_pass_noise
    if args.gamma > 0:
        project.fit_support = ici_fit_support(args.gamma, project.fit_support)
    rows = []
    for fi, f in enumerate(bench.manifest_meshes(bench.DEFAULT_DATA, args.split)):
        name = f.stem.split("__")[-1]
        if args.meshes and name not in args.meshes:
            continue
        v, fc = read_mesh(f)
        v = unit_sphere_frame(v).forward(v)
        clean, _ = sample_surface(v, fc, 150_000, seed=fi)  # the bench's cloud
        rng = np.random.default_rng(1000 + fi)
        cloud = clean + rng.normal(0.0, args.noise, clean.shape)
        pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
        d_c = surface_distances(v, fc, mv, mf)["chamfer"]
        p2f = point_to_face(pts, v, fc)
        rows.append({"mesh": name, "noise": args.noise, "chamfer": d_c, "p2f": p2f})
        print(f"{name:>16} D_c {d_c * 1e5:6.2f} p2f {p2f * 1e4:6.1f}", flush=True)
    if rows:
        d_c = np.mean([r["chamfer"] for r in rows]) * 1e5
        p2f = np.mean([r["p2f"] for r in rows]) * 1e4
        print(f"{'mean':>16} D_c {d_c:6.2f} p2f {p2f:6.1f}")
    if args.out:
        settings = {k: v for k, v in vars(args).items() if k != "out"}
        Path(args.out).write_text(json.dumps({"settings": settings, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
