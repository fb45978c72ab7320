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

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from seek_stages import KEYS, stages  # noqa: E402
from variants import input_clouds, keep_row, mesh_row, network_output  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _relax, relax_step  # noqa: E402

NEAR = 64
SAMPLES = 30000


def local_supports(points, cloud, k=32, seed=0):
    """The support :func:`pcsnet.project.support_size` gives each of ``points`` from the
    noise estimate's residuals around it."""
    rng = np.random.default_rng(seed)
    at = cloud[rng.choice(len(cloud), size=min(SAMPLES, len(cloud)), replace=False)]
    dist, idx = cKDTree(cloud).query(at, k=k + 1, workers=-1)
    res = np.median(np.abs(pj._fit(cloud[idx[:, 1:]], np.ones((len(at), k)))[4]), axis=1)
    nn = cKDTree(at).query(points, k=NEAR, workers=-1)[1]
    sigma = 1.4826 * np.median(res[nn], axis=1) * math.sqrt(k / (k - 6))
    radius = np.median(dist[:, -1][nn], axis=1)
    ratio = sigma / np.maximum(radius, 1e-12)
    raw = pj.SUPPORT_LEAST + 1500.0 * np.maximum(0.0, ratio - 0.05)
    return np.clip(np.round(raw), pj.SUPPORT_LEAST, pj.SUPPORT_MOST).astype(int)


def local_stages(q, cloud):
    """The shipped stages with the support chosen by groups of :func:`local_supports`."""
    params = SimplifyParams(points=len(q))
    ks = local_supports(q, cloud)
    # groups: supports rounded to powers of √2 of the least
    level = np.round(np.log(ks / pj.SUPPORT_LEAST) / math.log(math.sqrt(2))).astype(int)
    out = np.empty_like(q)
    parts, order, metas = [], [], []
    size = pj.support_size
    for lv in np.unique(level):
        rows = np.flatnonzero(level == lv)
        k = int(min(pj.SUPPORT_MOST, round(pj.SUPPORT_LEAST * math.sqrt(2) ** lv)))
        pj.support_size = lambda _n, least=pj.SUPPORT_LEAST, most=pj.SUPPORT_MOST, k=k: k
        try:
            moved, meta, fits = pj.project_auto(q[rows], cloud, with_fits=True)
        finally:
            pj.support_size = size
        out[rows] = moved
        parts.append(fits), order.append(rows), metas.append((len(rows), meta))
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
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--noise", nargs="*", type=float, default=[0.01])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--cache", default="/tmp/stage-cache-current")
    ap.add_argument("--out", default="/tmp/local-support-val.json")
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    rows = []
    clouds = input_clouds(a.noise, a.scan, a.meshes, split=a.split)
    for kind, fi, name, v, fc, cloud, noise in clouds:
        q = network_output(name, fi, cloud, noise, 15000, "" if kind == "iid" else "scan")
        base = dict(mesh=name, input=kind, noise=noise)
        keep_row(rows, mesh_row(variants.jetwlop(q, cloud), v, fc, KEYS, **base, method="jetwlop"))
        keep_row(rows, mesh_row(stages(q, cloud), v, fc, KEYS, **base, method="shipped"))
        out, ks = local_stages(q, cloud)
        row = mesh_row(out, v, fc, KEYS, **base, method="local")
        row["k_quantiles"] = [int(x) for x in np.quantile(ks, [0.1, 0.5, 0.9])]
        keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
