"""The merge's elimination told which candidate pairs lie across a thin part, from the
projection's fits of the candidates (positions on the fits, the fits' normals) rather than
from the noisy candidates themselves (`sheets.patch`), alone and with the cells drawn by
area of `cell_repeats.py`. Whole pipeline on the val meshes; the bench's metrics and the
thin-part share (pcsnet.feature_metrics). Lab notes: experiments/results-history.md
("Thin plates in the merge, from the fits").

.venv/bin/python experiments/stages/sheets_fit.py --noise 0 0.01 0.02 --out /tmp/sheets-fit.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import cell_repeats  # noqa: E402
from variants import evaluate_thin, remember_input, val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet.project import project_auto  # noqa: E402
from pcsnet.sampling import eliminate  # noqa: E402

ELEVATION = (0.4, 0.7)  # sine of a pair's rise above the nearer fit plane: ramp to "across"
PARALLEL = (0.8, 0.95)  # |n_a · n_b|: ramp to "parallel sheets"
STATE: dict = {}


def across(points, normals, a, b):
    """Per pair (a, b): 1 on one sheet, ramping to 0 for a pair across a thin part."""
    off = points[b] - points[a]
    dist = np.maximum(np.linalg.norm(off, axis=1), 1e-300)
    na, nb = normals[a], normals[b]
    rise = np.minimum(np.abs((off * na).sum(1)), np.abs((off * nb).sum(1))) / dist
    lo, hi = ELEVATION
    flat = np.clip((hi - rise) / (hi - lo), 0.0, 1.0)
    lo, hi = PARALLEL
    par = np.clip((np.abs((na * nb).sum(1)) - lo) / (hi - lo), 0.0, 1.0)
    return 1.0 - (1.0 - flat) * par


def eliminate_fits(candidates, m, alpha=8.0):
    """pcsnet.sampling.eliminate with each pair's weight times :func:`across` of the
    candidates projected onto fits of the input (``STATE["unit"]``)."""
    moved, _, fits = project_auto(candidates, STATE["unit"], with_fits=True)
    return eliminate(
        candidates, m, alpha, pair_weights=lambda i, j: across(moved, fits.normal, i, j)
    )


def install_sheets() -> None:
    remember_input(STATE)
    pipeline.eliminate = eliminate_fits


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01, 0.02])
    ap.add_argument("--variant", choices=["pcsnet", "sheets", "cells+sheets"], required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    if args.variant != "pcsnet":
        install_sheets()
    if args.variant == "cells+sheets":
        cell_repeats.install()
    rows = []
    for f, v, fc, cloud, noise in val_inputs(args.noise):
        pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate_thin(pts, mv, mf, v, fc, cloud)
        rows.append({"mesh": f.stem, "noise": noise, "variant": args.variant, **ev})
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
