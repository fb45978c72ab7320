"""Surfaces that curve at the patch's scale: a ring torus (major radius 1.5, tube 0.3, no
noise) sampled at a few sizes and simplified by one or more models; prints the mean and
90th-percentile distance of the output points to the torus, and the nearest-neighbour
spacing CV. With 2 patches each one covers half the torus, far outside the training
patches (about 1/235 of a shape): the check that refinement steps stay on the surface.

    .venv/bin/python bench/curved.py MODEL.onnx [MODEL.onnx ...] [--relax 0] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcsnet.pipeline import SimplifyParams, simplify  # noqa: E402
from pcsnet.sampling import sample_surface  # noqa: E402

MAJOR, TUBE = 1.5, 0.3
CASES = ((2_000, 100), (8_000, 400), (30_000, 3_000))


def tube_distance(pts: np.ndarray) -> np.ndarray:
    """Distance of each point to the ring torus (z its axis)."""
    ring = np.hypot(pts[:, 0], pts[:, 1]) - MAJOR
    return np.abs(np.hypot(ring, pts[:, 2]) - TUBE)


def spacing_cv(pts: np.ndarray) -> float:
    d = cKDTree(pts).query(pts, k=2)[0][:, 1]
    return float(d.std() / d.mean())


def run(models: list[str], relax: int) -> list[dict]:
    torus = trimesh.creation.torus(
        major_radius=MAJOR, minor_radius=TUBE, major_sections=128, minor_sections=64
    )
    rows = []
    for n, m in CASES:
        pts, _ = sample_surface(torus.vertices, torus.faces, n, seed=0)
        # the mesh's facets sit inside the true torus by their sagitta: project onto it
        ring_dir = pts[:, :2] / np.linalg.norm(pts[:, :2], axis=1, keepdims=True)
        centre = np.c_[ring_dir * MAJOR, np.zeros(n)]
        pts = centre + TUBE * (pts - centre) / np.linalg.norm(pts - centre, axis=1, keepdims=True)
        for model in models:
            res = simplify(pts, SimplifyParams(points=m, model=model, relax=relax, threads=1))
            d = tube_distance(res.points)
            rows.append(
                {
                    "model": model,
                    "n": n,
                    "m": m,
                    "relax": relax,
                    "mean": float(d.mean()),
                    "p90": float(np.quantile(d, 0.9)),
                    "cv": spacing_cv(res.points),
                }
            )
            r = rows[-1]
            print(
                f"{Path(model).name:40s} {n:>6d} → {m:<5d} mean {r['mean']:.4f} "
                f"p90 {r['p90']:.4f} cv {r['cv']:.3f}",
                flush=True,
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--relax", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = run(args.models, args.relax)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
