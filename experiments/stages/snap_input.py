"""Each network point moved onto its nearest input point before the shipped stages
(projection with its fit averaging, relaxation on the fits), on the val meshes' i.i.d. and
scan-like clouds, each meshed with Co3Ne; the shipped stages and jetwlop beside them. On
clean input the nearest input point is on the surface, on the near face of a thin part;
on noisy input it carries the input's noise into the projection's start.

.venv/bin/python experiments/stages/snap_input.py --noise 0 0.005 0.01 0.02 --scan 0.005 0.01 \
    --out experiments/rows/snap-input-val.json

``--gates G ...`` adds, for each G, the snap kept off thin plates: a point stays where the
network put it when the 24 input points nearest its snap target hold two sheets (the largest
gap between their sorted heights along their PCA normal, with at least a quarter of them on
each side, above G input spacings); ``--no-plain`` leaves out the plain snap's row.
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
from variants import (  # noqa: E402
    cloud_parser,
    keep_row,
    mesh_row,
    network_clouds,
    parse_cloud_args,
    reference_rows,
)


def sheet_gaps(cloud, tree, at, k=24):
    """For each of ``at``: the largest gap between the sorted heights of its ``k`` nearest
    points of ``cloud`` along their PCA normal, with at least a quarter of them on each side,
    in units of the cloud's median nearest-neighbour spacing."""
    idx = tree.query(at, k=k, workers=-1)[1]
    nb = cloud[idx]
    centred = nb - nb.mean(axis=1, keepdims=True)
    normal = np.linalg.eigh(np.einsum("bki,bkj->bij", centred, centred))[1][:, :, 0]
    heights = np.sort(np.einsum("bki,bi->bk", centred, normal), axis=1)
    gaps = np.diff(heights, axis=1)[:, k // 4 - 1 : k - k // 4]
    sample = cloud[:: max(1, len(cloud) // 20000)]
    spacing = np.median(tree.query(sample, k=2, workers=-1)[0][:, 1])
    return gaps.max(axis=1) / spacing


def main():
    ap = cloud_parser("/tmp/snap-input-val.json", noise=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--gates", nargs="*", type=float, default=[])
    ap.add_argument("--no-plain", action="store_true")
    a = parse_cloud_args(ap)
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        reference_rows(rows, q, cloud, v, fc, KEYS, **base)
        tree = cKDTree(cloud)
        snapped = cloud[tree.query(q, workers=-1)[1]]
        if not a.no_plain:
            keep_row(rows, mesh_row(stages(snapped, cloud), v, fc, KEYS, **base, method="snap"))
        if a.gates:
            gap = sheet_gaps(cloud, tree, snapped)
        for g in a.gates:
            two = gap > g
            start = np.where(two[:, None], q, snapped)
            row = mesh_row(stages(start, cloud), v, fc, KEYS, **base, method=f"snap-gated{g:g}")
            keep_row(rows, {**row, "unsnapped": int(two.sum())})
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
