"""The projection's support on scan-like input: the shipped stages (projection, fit
averaging, relaxation on the fits) with the support :func:`pcsnet.project.support_size`
gives scaled by a factor, on the val meshes' scan-like clouds (and i.i.d. ones for the
same factors), each meshed with Co3Ne; factor 0 is the jetwlop row. Also the spread of a
local noise estimate over each cloud (the residuals of the estimate's fits at many more
points, their median over the nearest of them), to see how far one support fits a whole
scan.

.venv/bin/python experiments/stages/scan_support.py --scan 0.005 0.01 \
    --factors 0.7 1 1.4 2 --out experiments/rows/scan-support-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from variants import keep_row, local_noise, mesh_row, shipped_stages, val_and_scan_clouds  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def stages(q, cloud, factor: float):
    """The shipped projection and relaxation of the merged output ``q`` with the support
    scaled by ``factor``."""
    size = pj.support_size

    def scaled(noise, least=pj.SUPPORT_LEAST, most=pj.SUPPORT_MOST):
        k = size(noise, least, most)
        return k if k <= least else int(min(2 * most, max(least, round(factor * k))))

    pj.support_size = scaled
    try:
        return shipped_stages(q, cloud)
    finally:
        pj.support_size = size


def local_spread(cloud, k=32, samples=30000, near=64, seed=0):
    """Quantiles (10, 50, 90%) of a local σ / r over the cloud: the estimate's residuals at
    ``samples`` points, each one's σ the median over its ``near`` nearest sampled points
    of their fits' median absolute residuals, over the median radius of their fits."""
    sigma, radius = local_noise(cloud, None, k, samples, near, seed)
    return [float(x) for x in np.quantile(sigma / radius, [0.1, 0.5, 0.9])]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--factors", nargs="+", type=float, default=[0.7, 1.0, 1.4, 2.0])
    ap.add_argument("--cache", default="/tmp/stage-cache-current")
    ap.add_argument("--out", default="/tmp/scan-support-val.json")
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    rows = []
    for kind, name, v, fc, cloud, noise, q in val_and_scan_clouds(a.noise, a.scan):
        spread = local_spread(cloud)
        jw = variants.jetwlop(q, cloud)
        keep_row(rows, mesh_row(jw, v, fc, KEYS, mesh=name, input=kind, noise=noise, factor=0))
        for factor in a.factors:
            out, meta = stages(q, cloud, factor)
            d = point_to_surface_distances(out, v, fc)
            row = mesh_row(out, v, fc, KEYS, mesh=name, input=kind, noise=noise, factor=factor)
            row.update(
                rms=float(np.sqrt(np.mean(d**2))),
                p99=float(np.quantile(d, 0.99)),
                k=meta["k"],
                ratio=meta["sigma"] / meta["radius"] if meta["radius"] > 0 else 0.0,
                local_ratio=spread,
                averaged=meta["fit_average"] is not None,
            )
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
