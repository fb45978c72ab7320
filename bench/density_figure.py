"""Picture: one test mesh simplified by the uniform and the adaptive mode, coloured by local
point density, plus the clean coarse saliency that adaptive mode follows.

Cloud: the mesh in its unit sphere, 150K surface samples (seed = 0), 1% Gaussian noise; both
modes simplify it to 15K points. Density of an output point: 1 / (π r²) with r its distance
to the 8th nearest output point, shown relative to the mean density of the uniform output (one
colour scale for both panels). Run by hand:

    .venv/bin/python bench/density_figure.py [--mesh pugan_test_pueva__camel]
        [--out docs/density.png]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.bench import DEFAULT_DATA, manifest_meshes
from pcsnet.io import read_mesh
from pcsnet.pipeline import SALIENCY_POINTS, SimplifyParams, simplify
from pcsnet.saliency import coarse_saliency
from pcsnet.sampling import sample_surface, unit_sphere_frame


def density(points: np.ndarray, k: int = 8) -> np.ndarray:
    r = cKDTree(points).query(points, k=k + 1)[0][:, -1]
    return 1.0 / (np.pi * np.maximum(r, 1e-12) ** 2)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mesh", default="pugan_test_pueva__camel")
    p.add_argument("--out", type=Path, default=Path("docs/density.png"))
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    files = {f.stem: f for f in manifest_meshes(DEFAULT_DATA, "test")}
    if args.mesh not in files:
        print(f"error: no test mesh {args.mesh}", file=sys.stderr)
        return 2
    v, fc = read_mesh(files[args.mesh])
    v = unit_sphere_frame(v).forward(v)
    clean, _ = sample_surface(v, fc, 150_000, seed=0)
    cloud = clean + np.random.default_rng(1).normal(0.0, 0.01, clean.shape)
    truth = coarse_saliency(clean, SALIENCY_POINTS, seed=0)
    tree = cKDTree(clean)
    outs, stats = {}, {}
    for mode in ("uniform", "adaptive"):
        r = simplify(cloud, SimplifyParams(points=15_000, mode=mode, threads=args.threads))
        outs[mode] = r.points
        sal = truth[tree.query(r.points, k=1)[1]]
        stats[mode] = {"saliency_ratio": float(sal.mean() / truth.mean())}
    ref = float(np.mean(density(outs["uniform"])))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # view: the two largest principal axes of the mesh
    centred = clean - clean.mean(axis=0)
    axes = np.linalg.svd(centred[::50], full_matrices=False)[2]
    fig, ax = plt.subplots(1, 3, figsize=(15, 5.2), constrained_layout=True)
    xy = centred @ axes[:2].T
    order = np.argsort(centred @ axes[2])  # far side first
    sc = ax[0].scatter(xy[order, 0], xy[order, 1], c=np.log10(truth[order] + 1e-9), s=0.3)
    ax[0].set_title("clean coarse saliency ŝ (log10)\n")
    fig.colorbar(sc, ax=ax[0], shrink=0.8)
    for i, mode in enumerate(("uniform", "adaptive"), start=1):
        pts = outs[mode] - clean.mean(axis=0)
        d = density(outs[mode]) / ref
        q = pts @ axes[:2].T
        o = np.argsort(pts @ axes[2])
        sc = ax[i].scatter(q[o, 0], q[o, 1], c=d[o], s=1.0, cmap="viridis", vmin=0.0, vmax=3.0)
        ratio = stats[mode]["saliency_ratio"]
        ax[i].set_title(f"{mode}: density / uniform mean\n(saliency ratio {ratio:.2f})")
        stats[mode]["density_p90_over_p10"] = float(np.percentile(d, 90) / np.percentile(d, 10))
        fig.colorbar(sc, ax=ax[i], shrink=0.8)
    for a in ax:
        a.set_aspect("equal")
        a.axis("off")
    fig.suptitle(f"{args.mesh}: 150K points, σ = 1%, → 15K")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
