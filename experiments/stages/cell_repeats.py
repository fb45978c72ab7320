"""Uniform-mode patches drawn in proportion to their cell's surface area: a Voronoi cell that
spans both faces of a thin part covers about twice a cell's area and gets the same m
outputs; here a cell whose area (Σ over its points of the squared distance to the 8th
nearest input point) exceeds the median by more than 1.25 × the oversampling factor gets
one more patch (two draws of n points from it, one more per further factor), and the merge
treats the extra patches' outputs as the cell's own. Whole pipeline, val meshes, the bench's
metrics (pcsnet.metrics.evaluate). Lab notes: experiments/results-history.md ("Thin plates
in the merge").

.venv/bin/python experiments/stages/cell_repeats.py --noise 0 0.01 --out /tmp/cells.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet import patches as P  # noqa: E402
from pcsnet.metrics import evaluate  # noqa: E402
from pcsnet.pipeline import Patches, StageRecord  # noqa: E402

SLACK = 0.25
STATE: dict = {}


def repeated_patch(unit, k, n, params, sal):
    t = time.perf_counter()
    seeds = P.lloyd_seeds(unit, P.fps_seeds(unit, k, params.seed), params.lloyd, params.seed)
    labels = P.voronoi_assign(unit, unit[seeds])
    batch, frames, _ = P.extract_patches(unit, unit[seeds], labels, n, params.seed)
    area = cKDTree(unit).query(unit, k=9, workers=-1)[0][:, -1] ** 2
    mass = np.bincount(labels, area, len(seeds))
    reps = np.ceil(mass / np.median(mass) / params.oversampling() - SLACK).astype(int)
    reps = np.maximum(1, reps)
    cell = np.arange(len(seeds))
    for r in range(2, reps.max() + 1):
        sel = np.flatnonzero(reps >= r)
        mask = np.isin(labels, sel)
        remap = np.full(len(seeds), -1)
        remap[sel] = np.arange(len(sel))
        more, f2, _ = P.extract_patches(
            unit[mask], unit[seeds[sel]], remap[labels[mask]], n, params.seed + r
        )
        batch, frames, cell = np.concatenate([batch, more]), frames + f2, np.r_[cell, sel]
    STATE["cell"] = cell
    patches = Patches(seeds=seeds, radii=None, batch=batch, frames=frames)
    return patches, StageRecord("patch", time.perf_counter() - t)


def install() -> None:
    merge = pipeline.merge_patches

    def merge_cells(unit, cand, owner, seed_points, m_target, params, radii=None, **kw):
        owner = np.repeat(STATE["cell"], len(cand) // len(STATE["cell"]))
        return merge(unit, cand, owner, seed_points, m_target, params, radii, **kw)

    pipeline._patch, pipeline.merge_patches = repeated_patch, merge_cells


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    rows = []
    for label in ("pcsnet", "pcsnet[cells by area]"):
        if label != "pcsnet":
            install()
        for f, v, fc, cloud, noise in val_inputs(args.noise):
            pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
            ev = evaluate(pts, mv, mf, v, fc, seed=0)
            rows.append({"mesh": f.stem, "noise": noise, "method": label, **ev})
            print(label, noise, f.stem, ev["components"], ev["holes"], flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
