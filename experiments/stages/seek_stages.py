"""The seek of ``seek.py`` in front of the shipped stages as they are now (projection with
its fit averaging, then the relaxation on the fits), on the val meshes' i.i.d. and
scan-like clouds, each meshed with Co3Ne; the jetwlop row beside them.

.venv/bin/python experiments/stages/seek_stages.py --noise 0.005 0.01 0.02 \
    --scan 0.005 0.01 --out experiments/rows/seek-stages-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from seek import seek  # noqa: E402
from variants import keep_row, mesh_row, shipped_stages, val_and_scan_clouds  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def stages(q, cloud):
    """The shipped projection (with its fit averaging) and relaxation of ``q``."""
    return shipped_stages(q, cloud)[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--cache", default="/tmp/stage-cache-current")
    ap.add_argument("--out", default="/tmp/seek-stages-val.json")
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    rows = []
    for kind, name, v, fc, cloud, noise, q in val_and_scan_clouds(a.noise, a.scan):
        jw = variants.jetwlop(q, cloud)
        row = mesh_row(jw, v, fc, KEYS, mesh=name, input=kind, noise=noise, method="jetwlop")
        keep_row(rows, row)
        for label in ("shipped", "seek"):
            t = time.perf_counter()
            out = stages(seek(q, cloud) if label == "seek" else q, cloud)
            row = mesh_row(out, v, fc, KEYS, mesh=name, input=kind, noise=noise, method=label)
            row["s"] = round(time.perf_counter() - t, 2)
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
