"""Each network point moved onto its nearest input point before the shipped stages
(projection with its fit averaging, relaxation on the fits), on the val meshes' i.i.d. and
scan-like clouds, each meshed with Co3Ne; the shipped stages and jetwlop beside them. On
clean input the nearest input point is on the surface, on the near face of a thin part;
on noisy input it carries the input's noise into the projection's start.

.venv/bin/python experiments/stages/snap_input.py --noise 0 0.005 0.01 0.02 --scan 0.005 0.01 \
    --out experiments/rows/snap-input-val.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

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


def main():
    a = parse_cloud_args(cloud_parser("/tmp/snap-input-val.json", noise=[0.0, 0.005, 0.01, 0.02]))
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        reference_rows(rows, q, cloud, v, fc, KEYS, **base)
        snapped = cloud[cKDTree(cloud).query(q, workers=-1)[1]]
        keep_row(rows, mesh_row(stages(snapped, cloud), v, fc, KEYS, **base, method="snap"))
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
