"""The input smoothing on denser input: each mesh in its unit sphere, ``--n`` area-uniform
samples with Gaussian noise of each σ, simplified to 10% with ``smooth_input`` off and on;
the mean distance of the output points to the GT mesh (p2f) and the pipeline's seconds.
The bench's clouds hold 150K points; this asks whether the smoothing's gain holds where
the input is several times denser than there (the one-process path's large clouds).

.venv/bin/python experiments/stages/smooth_density.py --split val --n 1000000 \
    --noise 0.01 0.02 --out experiments/rows/smooth-density-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pcsnet import bench  # noqa: E402
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402
from pcsnet.pipeline import SimplifyParams, simplify  # noqa: E402
from pcsnet.sampling import sample_surface, unit_sphere_frame  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--noise", nargs="*", type=float, default=[0.01, 0.02])
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = []
    for fi, path in enumerate(bench.manifest_meshes(bench.DEFAULT_DATA, args.split)):
        name = path.parent.name + "__" + path.stem if path.parent.name else path.stem
        if args.meshes and not any(m in str(path) for m in args.meshes):
            continue
        v, f = read_mesh(path)
        v = unit_sphere_frame(v).forward(v)
        clean = sample_surface(v, f, args.n, seed=fi)[0]
        for sigma in args.noise:
            cloud = clean + np.random.default_rng(1000 + fi).normal(0.0, sigma, clean.shape)
            for smooth in ("off", "on"):
                params = SimplifyParams(
                    points=args.n // 10, smooth_input=smooth, threads=args.threads, seed=0
                )
                t = time.perf_counter()
                res = simplify(cloud, params)
                seconds = time.perf_counter() - t
                d = point_to_surface_distances(res.points, v, f)
                row = {
                    "mesh": str(path),
                    "n": args.n,
                    "noise": sigma,
                    "smooth_input": smooth,
                    "p2f": float(d.mean()),
                    "p2f_sq": float((d**2).mean()),
                    "seconds": seconds,
                }
                rows.append(row)
                print(f"{name} σ={sigma} smooth={smooth}: p2f {row['p2f']:.3e} {seconds:.1f}s")
                Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
