"""The wedge stage (pcsnet.wedge) against the shipped stages, on the i.i.d. and scan-like
clouds, each meshed with Co3Ne; the shipped stages and jetwlop beside them.

- ``after``: the wedge after the relaxation (the stage as the pipeline runs it);
- ``normal``: the same after the relaxation, but each moved point moved only by the part of
  its move along the normal of the fit it was relaxed on (its spacing along the surface kept);
- ``before``: the wedge between the projection and the relaxation, each moved point then
  kept on its plane by the relaxation (its fit replaced by the plane);
- ``offset``: the wedge between the projection and the relaxation, each moved point's fit
  shifted along its normal by the part of the move along it, and the relaxation on the
  shifted fits (the spacing evened again, the points kept near the planes).

``--sweep K,... --accept A,...`` instead measures the points' error right after the
projection, with and without the wedge, for each support K and acceptance A (the share of
the quadratic's residual variance the two planes must stay under).

.venv/bin/python experiments/stages/wedge.py --noise 0 0.005 0.01 0.02 --scan 0.005 0.01 \
    --out experiments/rows/wedge-val.json
.venv/bin/python experiments/stages/wedge.py --noise 0.005 0.01 0.02 --scan \
    --sweep 64 96 128 192 --accept 0.5 0.6 0.7 --out experiments/rows/wedge-sweep-val.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from seek_stages import KEYS  # noqa: E402
from variants import (  # noqa: E402
    cloud_parser,
    keep_row,
    mesh_row,
    network_clouds,
    parse_cloud_args,
    reference_rows,
)

import pcsnet.wedge as wg  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _project, _relax, relax_step  # noqa: E402
from pcsnet.project import NoiseEstimate  # noqa: E402


def wedge_stages(q, cloud, where="after"):
    """The shipped projection and relaxation with the wedge ``where`` (module docstring);
    returns the points and how many the wedge moved."""
    params = SimplifyParams(points=len(q))
    out, fits, stage = _project(q, cloud, params)
    meta = stage.meta["project"]
    k, sigma = wg.support(meta["k"]), NoiseEstimate.from_record(meta).calibrated_sigma()
    if where == "offset":
        moved_to, moved, _ = wg.wedge_fits(out, cloud, k, sigma)
        if fits is not None and moved.any():
            shift = ((moved_to - out) * fits.normal).sum(axis=1) * moved
            fits.coef[:, 5] += shift
            out = out + shift[:, None] * fits.normal
    if where == "before":
        out, moved, normals = wg.wedge_fits(out, cloud, k, sigma)
        if fits is not None and moved.any():
            n = normals[moved]
            t0 = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
            t0 /= np.linalg.norm(t0, axis=1, keepdims=True)
            fits.centroid[moved], fits.normal[moved] = out[moved], n
            fits.tangents[moved] = np.stack([t0, np.cross(n, t0)], 1)
            fits.coef[moved] = 0.0
    out, _ = _relax(out, None, None, fits, params, relax_step(params, meta))
    if where in ("after", "normal"):
        moved_to, moved, _ = wg.wedge_fits(out, cloud, k, sigma)
        if where == "normal":
            n = fits.normals_at(out)
            moved_to = out + ((moved_to - out) * n).sum(axis=1, keepdims=True) * n
        out = moved_to
    return out, int(moved.sum())


def sweep_rows(rows, q, cloud, v, fc, ks, accepts, **base):
    """The points' mean distance to the GT right after the projection, and with the wedge
    at each support in ``ks`` and acceptance in ``accepts``."""
    params = SimplifyParams(points=len(q))
    out, _, stage = _project(q, cloud, params)
    sigma = NoiseEstimate.from_record(stage.meta["project"]).calibrated_sigma()
    row = {**base, "projected": float(point_to_surface_distances(out, v, fc).mean())}
    keep = wg.ACCEPT
    try:
        for k in ks:
            for accept in accepts:
                wg.ACCEPT = accept
                moved, kept, _ = wg.wedge_fits(out, cloud, k, sigma)
                d = float(point_to_surface_distances(moved, v, fc).mean())
                row[f"K{k}_A{accept:g}"] = d
                row[f"K{k}_A{accept:g}_moved"] = int(kept.sum())
    finally:
        wg.ACCEPT = keep
    keep_row(rows, row)


def main():
    ap = cloud_parser("/tmp/wedge-val.json", noise=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--where", nargs="+", default=["after", "normal", "before", "offset"])
    ap.add_argument("--sweep", nargs="*", type=int, default=[])
    ap.add_argument("--accept", nargs="*", type=float, default=[wg.ACCEPT])
    a = parse_cloud_args(ap)
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        if a.sweep:
            sweep_rows(rows, q, cloud, v, fc, a.sweep, a.accept, **base)
            continue
        reference_rows(rows, q, cloud, v, fc, KEYS, **base)
        for where in a.where:
            out, moved = wedge_stages(q, cloud, where)
            row = mesh_row(out, v, fc, KEYS, **base, method=f"wedge-{where}", moved=moved)
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
