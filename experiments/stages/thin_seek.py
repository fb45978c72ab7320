"""The seek of ``seek.py`` kept only where it finds a sheet away from the large fit: each
network point is moved by the seek; where that move exceeds ``tau`` calibrated σ (the large
fit runs between the two faces of a thin wall, or is biased there) the point is put on a
plain fit over ``k`` input points around its sought position, and keeps that fit in the
relaxation; elsewhere the shipped projection (with its fit averaging) runs from the sought
point. The relaxation on the fits follows. Val and test meshes, i.i.d. and scan-like
clouds, each meshed with Co3Ne; the shipped stages and jetwlop beside them.

.venv/bin/python experiments/stages/thin_seek.py --noise 0.005 0.01 0.02 --scan 0.005 0.01 \
    --taus 1.5 3 --out experiments/rows/thin-seek-val.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from seek import seek_moves  # noqa: E402
from seek_stages import KEYS  # noqa: E402
from variants import (  # noqa: E402
    cloud_parser,
    keep_row,
    mesh_row,
    network_clouds,
    parse_cloud_args,
    reference_rows,
)

import pcsnet.project as pj  # noqa: E402
from pcsnet.pipeline import SimplifyParams, _project, _relax, relax_step  # noqa: E402


def thin_seek(q, cloud, tau, k):
    params = SimplifyParams(points=len(q))
    s, move = seek_moves(q, cloud)
    out, fits, stage = _project(s, cloud, params)
    wall = move > tau
    if wall.any() and fits is not None:
        small = pj.fit_at(s, cloud, k)
        out = np.where(wall[:, None], small.apply(s), out)
        fits = fits.where(wall, small)
    out, _ = _relax(out, None, None, fits, params, relax_step(params, stage.meta["project"]))
    return out, float(wall.mean())


def main():
    ap = cloud_parser("/tmp/thin-seek-val.json")
    ap.add_argument("--taus", nargs="+", type=float, default=[1.5, 3.0])
    ap.add_argument("--k", type=int, default=96)
    a = parse_cloud_args(ap)
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        reference_rows(rows, q, cloud, v, fc, KEYS, **base)
        for tau in a.taus:
            t = time.perf_counter()
            out, share = thin_seek(q, cloud, tau, a.k)
            row = mesh_row(out, v, fc, KEYS, **base, method=f"thin_seek{tau:g}", share=share)
            row["s"] = round(time.perf_counter() - t, 2)
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
