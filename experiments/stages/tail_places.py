"""Where the heaviest point errors lie: for each method's output on the bench's clouds, the
points split into three places of the GT — within two output spacings of a sharp edge
(dihedral angle above 30°), on a part thinner than three spacings (``thin_region``), and
the rest — with each place's share of the points, of the summed squared distance to the GT
(what D_c's one-way term weighs) and of the worst 1% of the points. Diagnostic only.

.venv/bin/python experiments/stages/tail_places.py --split val --noise 0.02 \
    --methods pcsnet jetwlop --out experiments/rows/tail-places-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_clouds  # noqa: E402

from pcsnet import bench  # noqa: E402
from pcsnet.feature_metrics import (  # noqa: E402
    THIN_SPACINGS,
    nominal_spacing,
    segment_distances,
    sharp_edges,
    thin_region,
)
from pcsnet.metrics import point_to_surface_distances  # noqa: E402


def places(points, v, f, m):
    """0 edge band, 1 thin part, 2 the rest, one label per point."""
    h = nominal_spacing(v, f, m)
    label = np.full(len(points), 2)
    dense, thin = thin_region(v, f, THIN_SPACINGS * h)
    label[thin[cKDTree(dense).query(points, k=1)[1]]] = 1
    seg, _ = sharp_edges(v, f)
    label[segment_distances(points, seg, 2 * h) <= 2 * h] = 0
    return label


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--methods", nargs="+", default=["pcsnet", "jetwlop"])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = []
    for fi, path, v, f, clean in bench_clouds.meshes(args.split):
        cloud = bench_clouds.noisy(clean, fi, args.noise)
        for method in args.methods:
            pts = bench.run_method(method, cloud, 15_000, 0, mesh=False, threads=1)[0]
            d2 = point_to_surface_distances(pts, v, f) ** 2
            label = places(pts, v, f, len(pts))
            worst = d2 >= np.quantile(d2, 0.99)
            row = {"mesh": path.stem, "noise": args.noise, "method": method}
            row["mean_d2"] = float(d2.mean())
            row["q99"] = float(np.sqrt(np.quantile(d2, 0.99)))
            for i, name in enumerate(("edge", "thin", "rest")):
                at = label == i
                row[f"{name}_points"] = float(at.mean())
                row[f"{name}_d2"] = float(d2[at].sum() / d2.sum())
                row[f"{name}_worst"] = float((at & worst).sum() / worst.sum())
            rows.append(row)
            print(json.dumps(row), flush=True)
    Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
