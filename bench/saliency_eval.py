"""Saliency at inference: how well each predictor of ŝ ranks the points of a noisy cloud.

For each mesh of a split: unit sphere, 150K surface samples (seed = mesh index), Gaussian
noise σ = 1% of the radius. The truth is the coarse geometric saliency of the *clean* cloud
(``pcsnet.saliency.coarse_saliency`` on 5K points, the adaptive model's training target).
Predictors, all from the noisy cloud alone:

- ``network``: the saliency network through ``pcsnet.adaptive.predict_saliency``;
- ``geometric-5k``: the same coarse geometric ŝ computed on the noisy cloud, one subsample;
- ``geometric-5k-mean``: its mean over ``SALIENCY_DRAWS`` subsamples (adaptive mode's
  default source, ``pcsnet.pipeline``);
- ``geometric-full``: Eq. 14-15 on the whole noisy cloud (the paper's scale).

Reports Spearman ρ of each against the truth, per mesh and on average, and the seconds each
takes. Run by hand (a few minutes):

    .venv/bin/python bench/saliency_eval.py [--split val] [--model models/pcsnet-saliency.onnx]
        [--predictors network,geometric-5k] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from pcsnet.bench import DEFAULT_DATA, manifest_meshes
from pcsnet.io import read_mesh
from pcsnet.pipeline import SALIENCY_DRAWS
from pcsnet.saliency import coarse_saliency, saliency, spearman
from pcsnet.sampling import sample_surface, unit_sphere_frame

SUBSAMPLE = 5000
NOISE = 0.01


PREDICTORS = ("network", "geometric-5k", "geometric-5k-mean", "geometric-full")


def evaluate(
    split: str, model: Path | None, limit: int | None, predictors=PREDICTORS
) -> list[dict]:
    from pcsnet.adaptive import predict_saliency

    rows = []
    for i, f in enumerate(manifest_meshes(DEFAULT_DATA, split)[: limit or None]):
        v, fc = read_mesh(f)
        v = unit_sphere_frame(v).forward(v)
        clean, _ = sample_surface(v, fc, 150_000, seed=i)
        noisy = clean + np.random.default_rng(1000 + i).normal(0.0, NOISE, clean.shape)
        unit = unit_sphere_frame(noisy).forward(noisy)
        truth = coarse_saliency(clean, SUBSAMPLE, seed=i)
        row: dict = {"mesh": f.stem}
        for name in predictors:
            t = time.perf_counter()
            if name == "network":
                pred = predict_saliency(unit, model, seed=0, threads=1)
            elif name == "geometric-5k":
                pred = coarse_saliency(noisy, SUBSAMPLE, seed=0)
            elif name == "geometric-5k-mean":
                pred = coarse_saliency(noisy, SUBSAMPLE, seed=0, draws=SALIENCY_DRAWS)
            else:
                pred = saliency(noisy)
            row[f"{name}_seconds"] = time.perf_counter() - t
            row[name] = spearman(pred, truth)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="val")
    p.add_argument("--model", type=Path, default=None, help="saliency ONNX model")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--predictors", default=",".join(PREDICTORS), help="comma-separated subset to run"
    )
    args = p.parse_args()
    names = args.predictors.split(",")
    unknown = set(names) - set(PREDICTORS)
    if unknown:
        p.error(f"unknown predictors {sorted(unknown)}; choose from {', '.join(PREDICTORS)}")
    rows = evaluate(args.split, args.model, args.limit, names)
    print(
        f"| predictor (split {args.split}, σ = {NOISE:g}, {len(rows)} meshes) | mean Spearman ρ "
        "vs clean coarse ŝ | min | max | seconds per 150K cloud |"
    )
    print("|---|---|---|---|---|")
    for n in names:
        vals = [r[n] for r in rows]
        secs = np.mean([r[f"{n}_seconds"] for r in rows])
        print(f"| {n} | {np.mean(vals):.3f} | {min(vals):.3f} | {max(vals):.3f} | {secs:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
