"""p2f of the shipped stages (projection + relaxation on the fits) at fixed supports, val
meshes and noise levels: the data the support rule (pcsnet.project.support_size) is fitted
to.

    .venv/bin/python experiments/stages/support_sweep.py --out /tmp/support.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pcsnet.project as pj  # noqa: E402
from variants import DATA, network_output  # noqa: E402

from pcsnet.bench import manifest_meshes  # noqa: E402
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.metrics import point_to_face  # noqa: E402
from pcsnet.relax import relax  # noqa: E402
from pcsnet.sampling import sample_surface, unit_sphere_frame  # noqa: E402


def stages(q, cloud, k):
    noise = pj.estimate_noise(cloud)
    orig = pj.support_size
    pj.support_size = lambda _n, **_: k
    try:
        out, meta, fits = pj.project_auto(q, cloud, with_fits=True)
    finally:
        pj.support_size = orig
    return relax(out, iterations=30, surfaces=fits.surfaces()), noise, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", nargs="+", default=["fish", "00011084", "block", "giraffe", "boot", "featuretype"])
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0025, 0.005, 0.01, 0.02, 0.03])
    ap.add_argument("--k", nargs="+", type=int, default=[24, 48, 96, 192, 384])
    ap.add_argument("--out", default="/tmp/support.json")
    a = ap.parse_args()
    rows = []
    for fi, f in enumerate(manifest_meshes(DATA, "val")):
        if not any(s in f.stem for s in a.meshes):
            continue
        v, fc = read_mesh(f)
        v = unit_sphere_frame(v).forward(v)
        clean, _ = sample_surface(v, fc, 150_000, seed=fi)
        for noise in a.noise:
            rng = np.random.default_rng(1000 + fi)
            cloud = clean + rng.normal(0.0, noise, clean.shape) if noise > 0 else clean
            q = network_output(f.stem, fi, cloud, noise, 15000)
            for k in a.k:
                out, est, meta = stages(q, cloud, k)
                row = {"mesh": f.stem, "noise": noise, "k": k, "p2f": float(point_to_face(out, v, fc)),
                       "sigma": est.sigma, "radius": est.radius, "guarded": meta["guarded"]}
                rows.append(row)
                print(json.dumps(row), flush=True)
            Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
