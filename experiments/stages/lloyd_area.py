"""The Lloyd steps' area weights and the thin parts' share of the output (val, σ = 1% and
scan-like input): the patch seeds' Lloyd steps weight each input point by the squared
distance to its 8th nearest neighbour, so that a densely sampled region does not pull the
centroids; on a part thinner than that distance the neighbours come from both sides, the
weight halves, and the part gets fewer seeds (and so fewer output points) than its area.

Variants (``--area``): ``knn`` (shipped), ``count`` (every input point weighs the same: right
for i.i.d. clouds, wrong where the density varies, as on scans).

    .venv/bin/python experiments/stages/lloyd_area.py --area count --split val --out F
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pcsnet import bench, patches, pipeline  # noqa: E402


def lloyd_counts(points, seeds, iterations, seed):
    """:func:`pcsnet.patches.lloyd_seeds` with every input point weighing the same."""
    return patches.lloyd_seeds(points, seeds, iterations, seed, weighted=False)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--area", choices=("knn", "count"), default="knn")
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.01])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.area == "count":
        pipeline.lloyd_seeds = lloyd_counts
    rows = bench.quality(
        bench.DEFAULT_DATA,
        args.split,
        ["pcsnet"],
        args.noise,
        None,
        threads=1,
        scans=args.scan,
        features=True,
    )
    for r in rows:
        r["method"] = f"pcsnet,lloyd_area={args.area}"
    Path(args.out).write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
