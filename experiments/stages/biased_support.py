"""Clouds whose projection stays biased: the second pass of pcsnet.project.project_auto
asks for a variance scale above SECOND_PASS_NOISE when the large fit's bias covers most of
the cloud (thin walls, thin slats), not a few far network points. For each mesh of a split,
the shipped stages' p2f with the support as the noise rule gives it and with the support
halved (and quartered), the scales both passes asked for, and, for the clouds that ask for
more than SECOND_PASS_NOISE, their mesh measures. The train meshes serve to choose a rule
without the test split.

.venv/bin/python experiments/stages/biased_support.py --split train --noise 0.01 0.02 \
    --out experiments/rows/biased-support-train.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from scan_support import stages  # noqa: E402
from variants import cloud_parser, keep_row, mesh_row, network_clouds, parse_cloud_args  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def main():
    ap = cloud_parser(
        "/tmp/biased-support.json", [0.01, 0.02], [], "train", "/tmp/stage-cache-train"
    )
    ap.add_argument("--factors", nargs="+", type=float, default=[1.0, 0.5, 0.25])
    ap.add_argument("--mesh-all", action="store_true", help="mesh measures for every cloud")
    a = parse_cloud_args(ap)
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        outs = {}
        for factor in a.factors:
            out, meta = stages(q, cloud, factor)
            outs[factor] = (out, meta)
        biased = outs[1.0][1].get("second_gap_scale", 0.0) > pj.SECOND_PASS_NOISE
        for factor, (out, meta) in outs.items():
            base = dict(mesh=name, input=kind, noise=noise, factor=factor, biased=biased)
            if biased or a.mesh_all:
                row = mesh_row(out, v, fc, KEYS, **base)
            else:
                row = {**base, "p2f": float(point_to_surface_distances(out, v, fc).mean())}
            row.update(
                k=meta["k"],
                passes=meta["passes"],
                first_scale=meta.get("first_blend_scale", meta["blend_scale"]),
                second_gap_scale=meta.get("second_gap_scale", 0.0),
            )
            keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))
    for noise in a.noise:
        for biased in (True, False):
            r = [x for x in rows if x["noise"] == noise and x["biased"] == biased]
            if not r:
                continue
            means = {f: 1e4 * np.mean([x["p2f"] for x in r if x["factor"] == f]) for f in a.factors}
            count = len(r) // len(a.factors)
            print(f"σ {noise:g}, second pass biased {biased}: {count} clouds, p2f {means}")


if __name__ == "__main__":
    main()
