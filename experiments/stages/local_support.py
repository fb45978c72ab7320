"""The projection's support chosen region by region from a local noise estimate, on
scan-like clouds (whose noise grows with range) and i.i.d. ones: at each output point a
local σ and r (the noise estimate's fit residuals at many input points, their median over
the ``NEAR`` sampled points nearest it) give a support by the shipped rule
(:func:`pcsnet.project.support_size`); the points are grouped by that support rounded to a
factor of √2 and each group runs the shipped projection with its support; the fit averaging
and the relaxation then run on the joined points and fits. Val meshes, meshed with Co3Ne,
beside the shipped stages and jetwlop.

.venv/bin/python experiments/stages/local_support.py --noise 0.01 --scan 0.005 0.01 \
    --out experiments/rows/local-support-val.json
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from seek_stages import KEYS  # noqa: E402
from variants import (  # noqa: E402
    cloud_parser,
    keep_row,
    local_noise,
    mesh_row,
    network_clouds,
    parse_cloud_args,
    reference_rows,
)

import pcsnet.project as pj  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _relax, relax_step  # noqa: E402

NEAR = 64
SAMPLES = 30000


def local_supports(points, cloud, k=32, seed=0):
    """The support :func:`pcsnet.project.support_size` gives each of ``points`` from the
    noise estimate's residuals around it (:func:`variants.local_noise`)."""
    sigma, radius = local_noise(cloud, points, k, SAMPLES, NEAR, seed)
    return np.array(
        [
            pj.support_size(pj.NoiseEstimate(s, 0.0, r, k, SAMPLES))
            for s, r in zip(sigma, radius, strict=True)
        ]
    )


def local_stages(q, cloud):
    """The shipped stages with the support chosen by groups of :func:`local_supports`."""
    params = SimplifyParams(points=len(q))
    ks = local_supports(q, cloud)
    # groups: supports rounded to powers of √2 of the least
    level = np.round(np.log(ks / pj.SUPPORT_LEAST) / math.log(math.sqrt(2))).astype(int)
    out = np.empty_like(q)
    parts, order = [], []
    size = pj.support_size
    for lv in np.unique(level):
        rows = np.flatnonzero(level == lv)
        k = int(min(pj.SUPPORT_MOST, round(pj.SUPPORT_LEAST * math.sqrt(2) ** lv)))
        pj.support_size = lambda _n, least=pj.SUPPORT_LEAST, most=pj.SUPPORT_MOST, k=k: k
        try:
            moved, _, fits = pj.project_auto(q[rows], cloud, with_fits=True)
        finally:
            pj.support_size = size
        out[rows] = moved
        parts.append(fits), order.append(rows)
    back = np.argsort(np.concatenate(order))
    joined = pj._join(
        [
            [getattr(f, n) for n in ("centroid", "tangents", "normal", "coef", "reach", "spread")]
            for f in parts
        ]
    )
    fits = joined.rows(back)
    # the fit averaging and the step as the whole cloud's estimate gives them
    noise = pj.estimate_noise(cloud)
    meta = {**noise.as_dict(), "k": pj.support_size(noise), "blend_scale": 1.0}
    out, _ = pj.fit_average(out, fits, meta, params.fit_average)
    out, _ = _relax(out, None, None, fits, params, relax_step(params, meta))
    return out, ks


def main():
    a = parse_cloud_args(cloud_parser("/tmp/local-support-val.json", noise=[0.01]))
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        reference_rows(rows, q, cloud, v, fc, KEYS, **base)
        out, ks = local_stages(q, cloud)
        row = mesh_row(out, v, fc, KEYS, **base, method="local")
        row["k_quantiles"] = [int(x) for x in np.quantile(ks, [0.1, 0.5, 0.9])]
        keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
