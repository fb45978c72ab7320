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

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench_clouds import dense_clouds, p2f_row  # noqa: E402

from pcsnet.pipeline import SimplifyParams, simplify  # noqa: E402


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
    for path, v, f, sigma, cloud in dense_clouds(args.split, args.n, args.noise, args.meshes):
        for smooth in ("off", "on"):
            params = SimplifyParams(
                points=args.n // 10, smooth_input=smooth, threads=args.threads, seed=0
            )
            t = time.perf_counter()
            res = simplify(cloud, params)
            row = p2f_row(path, v, f, args.n, sigma, res.points, time.perf_counter() - t)
            row["smooth_input"] = smooth
            rows.append(row)
            print(
                f"{path.stem} σ={sigma} smooth={smooth}: p2f {row['p2f']:.3e} {row['seconds']:.1f}s"
            )
            Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
