"""The merge's data filter (pcsnet.pipeline.merge_patches, ``data_filter``) on the val meshes:
the whole pipeline with the filter off, auto (the shipped setting: on noisy input), or on at
several factors (pcsnet.pipeline.DATA_FILTER_FACTOR: a candidate farther from the input than
that many times the candidates' median distance to it is dropped); i.i.d. noisy and
scan-like clouds (variants.input_clouds: the clouds of pcsnet.bench.quality), each meshed
with Co3Ne. Each row also carries the candidates dropped, the rms and the 99th percentile of
the points' distances to the GT.

.venv/bin/python experiments/stages/data_filter.py --noise 0 0.005 0.01 0.02 \
    --scan 0.005 0.01 --out experiments/rows/data-filter-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import input_clouds, keep_row, mesh_row  # noqa: E402

import pcsnet.pipeline as pl  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def run(cloud, spec: str, m: int):
    """The pipeline on ``cloud`` with the filter ``spec``: off, auto or on:FACTOR."""
    setting, _, factor = spec.partition(":")
    shipped = pl.DATA_FILTER_FACTOR
    pl.DATA_FILTER_FACTOR = float(factor or shipped)
    try:
        return pl.simplify(cloud, pl.SimplifyParams(points=m, threads=0, data_filter=setting))
    finally:
        pl.DATA_FILTER_FACTOR = shipped


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--settings", nargs="+", default=["off", "auto", "on:2", "on:3.5"])
    ap.add_argument("--out", default="/tmp/data-filter-val.json")
    a = ap.parse_args()
    rows = []
    for kind, _, name, v, fc, cloud, noise in input_clouds(a.noise, a.scan):
        for spec in a.settings:
            r = run(cloud, spec, 15000)
            d = point_to_surface_distances(r.points, v, fc)
            row = mesh_row(r.points, v, fc, KEYS, mesh=name, input=kind, noise=noise, setting=spec)
            row.update(
                rms=float(np.sqrt(np.mean(d**2))),
                p99=float(np.quantile(d, 0.99)),
                off_data=r.meta["merge"].get("off_data", 0),
                filtered=bool(r.meta["data_filter"]),
            )
            keep_row(rows, row)
        Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
