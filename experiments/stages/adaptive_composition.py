"""How much of adaptive mode's higher p2f is only where its points are.

For each mesh at σ = 1%: uniform and adaptive mode on the same cloud, each point's distance
to the GT split by whether its nearest dense GT sample is in the detail region H (the top
10% of ŝ at the output's scale, ``pcsnet.feature_metrics.detail_region``). The
"composition-only" p2f is what adaptive mode would score with uniform mode's mean distance
in H and outside it and its own share of points in H: the cost of moving points to where
every method's points sit farther from the GT, before any change in accuracy.

.venv/bin/python experiments/stages/adaptive_composition.py --split val \
    --out experiments/rows/adaptive-composition-val.json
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

from variants import input_clouds  # noqa: E402

from pcsnet.bench import _method_params, simplify  # noqa: E402
from pcsnet.feature_metrics import detail_region  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402

MODES = {"uniform": "pcsnet", "adaptive": "pcsnet,mode=adaptive"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    m = 15_000
    rows = []
    for _, _, name, v, fc, cloud, noise in input_clouds([args.noise], split=args.split):
        dense, in_detail = detail_region(v, fc, m)
        tree = cKDTree(dense)
        row: dict = {"mesh": name, "noise": noise}
        for mode, method in MODES.items():
            pts = simplify(cloud, _method_params(method, m, 0, False, 1)).points
            d = point_to_surface_distances(pts, v, fc)
            inside = in_detail[tree.query(pts, k=1)[1]]
            row[mode] = {
                "p2f": float(d.mean()),
                "detail": float(d[inside].mean()),
                "rest": float(d[~inside].mean()),
                "detail_points": int(inside.sum()),
            }
        u, a = row["uniform"], row["adaptive"]
        share = a["detail_points"] / m
        row["composition_only"] = share * u["detail"] + (1 - share) * u["rest"]
        rows.append(row)
        print(
            f"{name}: uniform {u['p2f'] * 1e4:.2f}, adaptive {a['p2f'] * 1e4:.2f}, "
            f"composition only {row['composition_only'] * 1e4:.2f} (1e-4); points in H "
            f"{u['detail_points'] / m:.3f} -> {share:.3f}",
            flush=True,
        )
        Path(args.out).write_text(json.dumps(rows, indent=1))
    mean = {k: float(np.mean([r[k]["p2f"] for r in rows])) for k in MODES}
    comp = float(np.mean([r["composition_only"] for r in rows]))
    print(
        f"means: uniform {mean['uniform'] * 1e4:.3f}, adaptive {mean['adaptive'] * 1e4:.3f} "
        f"({100 * (mean['adaptive'] / mean['uniform'] - 1):+.1f}%), composition only "
        f"{comp * 1e4:.3f} ({100 * (comp / mean['uniform'] - 1):+.1f}%)"
    )


if __name__ == "__main__":
    main()
