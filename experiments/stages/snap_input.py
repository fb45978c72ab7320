"""Each network point moved onto its nearest input point before the shipped stages
(projection with its fit averaging, relaxation on the fits), on the val meshes' i.i.d. and
scan-like clouds, each meshed with Co3Ne; the shipped stages and jetwlop beside them. On
clean input the nearest input point is on the surface, on the near face of a thin part;
on noisy input it carries the input's noise into the projection's start.

.venv/bin/python experiments/stages/snap_input.py --noise 0 0.005 0.01 0.02 --scan 0.005 0.01 \
    --out experiments/rows/snap-input-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from seek_stages import KEYS, stages  # noqa: E402
from variants import input_clouds, keep_row, mesh_row, network_output  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--cache", default="/tmp/stage-cache-current")
    ap.add_argument("--out", default="/tmp/snap-input-val.json")
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    rows = []
    clouds = input_clouds(a.noise, a.scan, a.meshes, split=a.split)
    for kind, fi, name, v, fc, cloud, noise in clouds:
        q = network_output(name, fi, cloud, noise, 15000, "" if kind == "iid" else "scan")
        base = dict(mesh=name, input=kind, noise=noise)
        keep_row(rows, mesh_row(variants.jetwlop(q, cloud), v, fc, KEYS, **base, method="jetwlop"))
        keep_row(rows, mesh_row(stages(q, cloud), v, fc, KEYS, **base, method="shipped"))
        snapped = cloud[cKDTree(cloud).query(q, workers=-1)[1]]
        keep_row(rows, mesh_row(stages(snapped, cloud), v, fc, KEYS, **base, method="snap"))
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
