"""The projection's fit averaging (pcsnet.project.average_heights) on the val meshes: the
network's merged output, the shipped projection stage (pcsnet.pipeline's, with the fit
averaging off, on where the support reached its cap, or on after every projection, over
several neighbour counts), then the shipped relaxation on its fits; i.i.d. noisy and
scan-like clouds, each meshed with Co3Ne. Each row also carries the rms and the 99th
percentile of the points' distances to the GT, the projection's support and σ / r.

.venv/bin/python experiments/stages/fit_average.py --noise 0 0.005 0.01 0.02 \
    --scan 0.005 0.01 --out experiments/rows/fit-average-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import keep_row, mesh_row, val_and_scan_clouds  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _project, _relax, relax_step  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def stages(q, cloud, setting: str, k: int):
    """The shipped projection and relaxation of the merged output ``q`` with the fit
    averaging ``setting`` over ``k`` neighbours."""
    params = SimplifyParams(points=len(q), fit_average=setting)
    average = pj.average_heights
    pj.average_heights = partial(average, k=k)
    try:
        out, fits, stage = _project(q, cloud, params)
    finally:
        pj.average_heights = average
    meta = stage.meta["project"]
    out, _ = _relax(out, None, None, fits, params, relax_step(params, meta))
    return out, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--settings", nargs="+", default=["off", "auto:12", "on:12"])
    ap.add_argument("--out", default="/tmp/fit-average-val.json")
    a = ap.parse_args()
    rows = []
    for kind, name, v, fc, cloud, noise, q in val_and_scan_clouds(a.noise, a.scan):
        for spec in a.settings:
            setting, _, k = spec.partition(":")
            out, meta = stages(q, cloud, setting, int(k or pj.AVERAGE_K))
            d = point_to_surface_distances(out, v, fc)
            row = mesh_row(out, v, fc, KEYS, mesh=name, input=kind, noise=noise, setting=spec)
            row.update(
                rms=float(np.sqrt(np.mean(d**2))),
                p99=float(np.quantile(d, 0.99)),
                k=meta["k"],
                ratio=meta["sigma"] / meta["radius"] if meta["radius"] > 0 else 0.0,
                averaged=meta["fit_average"] is not None,
            )
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
