"""The points Co3Ne leaves out of the mesh, moved onto their nearest input point and the
whole set meshed again (and, in a second row, those points relaxed for 10 iterations among
the others held, on 12-point fits made where they now are), on clean clouds: at σ = 0 the
unused points are the ones left off the surface inside thin parts (test `camel`: 90% of
them on parts thinner than the feature bench's threshold, at 35.6e-4 from the GT against
1.55e-4 for all). The shipped stages beside it; meshed with Co3Ne.

.venv/bin/python experiments/stages/unused_snap.py --split val --out /tmp/unused-snap-val.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from seek_stages import KEYS, stages  # noqa: E402
from variants import cloud_parser, keep_row, network_clouds, parse_cloud_args  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.mesh import reconstruct  # noqa: E402
from pcsnet.metrics import evaluate  # noqa: E402
from pcsnet.relax import relax  # noqa: E402


def row_of(points, mr, v, fc, **base):
    ev = evaluate(points, mr.vertices, mr.faces, v, fc)
    return {**base, **{k: float(ev[k]) for k in KEYS}}


def main():
    a = parse_cloud_args(cloud_parser("/tmp/unused-snap.json", noise=[0.0], scan=[]))
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        out = stages(q, cloud)
        mr = reconstruct(out)
        base = dict(mesh=name, input=kind, noise=noise)
        keep_row(rows, row_of(out, mr, v, fc, **base, method="shipped"))
        used = cKDTree(mr.vertices[np.unique(mr.faces)]).query(out)[0] < 1e-12
        moved = out.copy()
        moved[~used] = cloud[cKDTree(cloud).query(out[~used])[1]]
        mr2 = reconstruct(moved)
        row = row_of(moved, mr2, v, fc, **base, method="unused_snap")
        row["unused"] = int((~used).sum())
        keep_row(rows, row)
        # the moved points relaxed among the held others, on fits made where they now are
        fits = pj.fit_at(moved, cloud, pj.SUPPORT_LEAST)
        shift = np.where(used, 0.0, 1.0)
        relaxed = relax(moved, iterations=10, max_shift=shift, surfaces=fits.surfaces())
        mr3 = reconstruct(relaxed)
        keep_row(rows, row_of(relaxed, mr3, v, fc, **base, method="unused_snap_relax"))
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
