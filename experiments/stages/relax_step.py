"""The relaxation's step against the input's noise, on the val meshes: the shipped
projection, then 30 relaxation steps on its fits (rim hold on) with a step of 0.35 or 0.5
median spacings, on i.i.d. noisy clouds and on scan-like clouds (``pcsnet.scanner``), each
meshed with Co3Ne. Each row carries the projection's σ / r (its noise estimate's σ over the
radius of its fits), the measure a noise-dependent step would be chosen from.

.venv/bin/python experiments/stages/relax_step.py --noise 0.005 0.01 0.02 --scan 0.005 0.01 \
    --steps 0.35 0.5 --out experiments/rows/relax-step-val.json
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

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--steps", nargs="+", type=float, default=[0.35, 0.5])
    ap.add_argument("--out", default="/tmp/relax-step-val.json")
    a = ap.parse_args()
    rows = []
    for kind, name, v, fc, cloud, noise, q in val_and_scan_clouds(a.noise, a.scan):
        out, meta, fits = project_auto(q, cloud, with_fits=True)
        ratio = meta["sigma"] / meta["radius"] if meta["radius"] > 0 else 0.0
        for step in a.steps:
            o = relax(out, iterations=30, step=step, surfaces=fits.surfaces())
            row = mesh_row(
                o, v, fc, KEYS, mesh=name, input=kind, noise=noise, step=step, ratio=ratio
            )
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
