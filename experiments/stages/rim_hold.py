"""The relaxation's rim hold (``pcsnet.relax``, ``edge``) on the val meshes: the shipped
projection, then 30 relaxation steps on its fits with the hold off or at several ramps, on
i.i.d. noisy clouds and on scan-like clouds (``pcsnet.scanner``), each meshed with Co3Ne.

.venv/bin/python experiments/stages/rim_hold.py --noise 0 0.01 0.02 --scan 0.005 0.01 \
    --variants off e15 e10 e20 --out experiments/rows/rim-hold-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import keep_row, mesh_row, val_and_scan_clouds  # noqa: E402

from pcsnet.project import project_auto  # noqa: E402
from pcsnet.relax import relax  # noqa: E402

EDGES = {"off": None, "e10": (0.1, 0.2), "e15": (0.15, 0.3), "e20": (0.2, 0.35)}
KEYS = ("p2f", "chamfer", "hausdorff", "G", "pct_under_30", "components", "holes")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--variants", nargs="+", default=["off", "e15"])
    ap.add_argument("--out", default="/tmp/rim-hold-val.json")
    a = ap.parse_args()
    rows = []
    for kind, name, v, fc, cloud, noise, q in val_and_scan_clouds(a.noise, a.scan):
        out, _, fits = project_auto(q, cloud, with_fits=True)
        for variant in a.variants:
            o = relax(out, iterations=30, surfaces=fits.surfaces(), edge=EDGES[variant])
            row = mesh_row(o, v, fc, KEYS, mesh=name, input=kind, noise=noise, variant=variant)
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
