"""Two changes after the shipped projection, on the val meshes (i.i.d. noise), each then
meshed with Co3Ne:

- ``repair-T``: output points whose mean distance to their 8 nearest input points exceeds
  T times the median (the points left outside the noisy input's band) are moved along their
  fit's normal to the height of a 3-step k-nearest mean shift over 32 input points, and
  their fit is shifted with them (so the relaxation keeps them there);
- relaxation settings: ``i30`` (shipped: 30 iterations, step 0.35), ``i50``, ``i30s5`` (step
  0.5), ``i30s6`` (step 0.6), ``i30n6`` (6 pushing neighbours instead of 8).

.venv/bin/python experiments/stages/after_projection.py --noise 0.01 0.02 \
    --variants i30 repair-1.3 repair-1.6 --out /tmp/after-projection.json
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

from variants import keep_row, mesh_row, val_clouds  # noqa: E402

from pcsnet.project import project_auto  # noqa: E402
from pcsnet.relax import relax  # noqa: E402

RELAX = {
    "i30": {"iterations": 30},
    "i50": {"iterations": 50},
    "i30s5": {"iterations": 30, "step": 0.5},
    "i30s6": {"iterations": 30, "step": 0.6},
    "i30n6": {"iterations": 30, "neighbours": 6},
}
KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def repair(out, fits, cloud, tau, k=32, steps=3):
    """The moved points and how many were moved (see the module's text)."""
    tree = cKDTree(cloud)
    d8 = tree.query(out, k=8)[0].mean(axis=1)
    outside = d8 > tau * np.median(d8)
    p = out[outside].copy()
    for _ in range(steps):
        p = cloud[tree.query(p, k=k)[1]].mean(axis=1)
    n = fits.normal[outside]
    g = ((p - out[outside]) * n).sum(axis=1)
    out = out.copy()
    out[outside] += g[:, None] * n
    fits.coef[outside, 5] += g
    return out, int(outside.sum())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01, 0.02])
    ap.add_argument("--variants", nargs="+", default=["i30", "repair-1.3"])
    ap.add_argument("--out", default="/tmp/after-projection.json")
    a = ap.parse_args()
    rows = []
    for name, v, fc, cloud, noise, q in val_clouds([], a.noise):
        for variant in a.variants:
            out, _, fits = project_auto(q, cloud, with_fits=True)
            moved = 0
            if variant.startswith("repair-"):
                out, moved = repair(out, fits, cloud, float(variant.split("-")[1]))
            o = relax(out, surfaces=fits.surfaces(), **RELAX.get(variant, RELAX["i30"]))
            row = mesh_row(o, v, fc, KEYS, mesh=name, noise=noise, variant=variant, moved=moved)
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
