"""p2f of the shipped stages (projection + relaxation on the fits) at fixed supports, val
meshes and noise levels: the data the support rule (pcsnet.project.support_size) is fitted
to.

    .venv/bin/python experiments/stages/support_sweep.py --out /tmp/support.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import val_clouds  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.metrics import point_to_face  # noqa: E402
from pcsnet.relax import relax  # noqa: E402


def stages(q, cloud, k):
    orig = pj.support_size
    pj.support_size = lambda _n, **_: k
    try:
        out, meta, fits = pj.project_auto(q, cloud, with_fits=True)
    finally:
        pj.support_size = orig
    return relax(out, iterations=30, surfaces=fits.surfaces()), meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--meshes",
        nargs="+",
        default=["fish", "00011084", "block", "giraffe", "boot", "featuretype"],
    )
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0025, 0.005, 0.01, 0.02, 0.03])
    ap.add_argument("--k", nargs="+", type=int, default=[24, 48, 96, 192, 384])
    ap.add_argument("--out", default="/tmp/support.json")
    a = ap.parse_args()
    rows = []
    for name, v, fc, cloud, noise, q in val_clouds(a.meshes, a.noise):
        for k in a.k:
            out, meta = stages(q, cloud, k)
            row = {
                "mesh": name,
                "noise": noise,
                "k": k,
                "p2f": float(point_to_face(out, v, fc)),
                "sigma": meta["sigma"],
                "radius": meta["radius"],
                "blend": meta["blend"],
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
        Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
