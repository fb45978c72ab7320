"""Picture: a CAD part and a mesh with thin parts, each simplified by the uniform and the
adaptive mode, points coloured by local density, with a close-up of a sharp edge (the CAD
part) and of a thin part.

Cloud: the mesh in its unit sphere, 150K surface samples (seed = 0), 1% Gaussian noise; both
modes simplify it to 15K points. Density of an output point: 1 / (π r²) with r its distance
to the 8th nearest output point, relative to the mean density of the uniform output (one
colour scale for all panels). Close-ups: a ball of ``--zoom`` (unit-sphere units) around the
place with the most GT sharp edge (dihedral angle > 30°, ``pcsnet.feature_metrics``) or the
most GT thin-part samples (thinner than 3 output spacings) within it; sharp edges drawn in
red. The numbers printed and in the panel titles: the share of output points within two
output spacings of a sharp edge, and the share on thin parts, against the input's shares.
Run by hand:

    .venv/bin/python bench/feature_figure.py [--cad pugan_test_pueva__fandisk]
        [--thin pugan_test_pueva__elk] [--out docs/features.png]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from density_figure import density  # noqa: E402

from pcsnet.bench import DEFAULT_DATA, manifest_meshes  # noqa: E402
from pcsnet.feature_metrics import (  # noqa: E402
    EDGE_BAND,
    THIN_SPACINGS,
    nominal_spacing,
    segment_distances,
    sharp_edges,
    thin_region,
    thin_share,
)
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.pipeline import SimplifyParams, simplify  # noqa: E402
from pcsnet.sampling import sample_surface, unit_sphere_frame  # noqa: E402

M = 15_000


def busiest(points: np.ndarray, radius: float) -> np.ndarray:
    """The point of ``points`` with the most others within ``radius``."""
    counts = cKDTree(points).query_ball_point(points, radius, return_length=True)
    return points[int(np.argmax(counts))]


def case(name: str, files: dict, threads: int, zoom: float, focus: str) -> dict:
    """Both modes on one mesh; ``focus``: "edge" or "thin", what the close-up shows."""
    v, fc = read_mesh(files[name])
    v = unit_sphere_frame(v).forward(v)
    clean, _ = sample_surface(v, fc, 150_000, seed=0)
    cloud = clean + np.random.default_rng(1).normal(0.0, 0.01, clean.shape)
    spacing = nominal_spacing(v, fc, M)
    edges, _ = sharp_edges(v, fc)
    dense, thin = thin_region(v, fc, THIN_SPACINGS * spacing)
    outs = {
        mode: simplify(cloud, SimplifyParams(points=M, mode=mode, threads=threads)).points
        for mode in ("uniform", "adaptive")
    }
    band = EDGE_BAND * spacing

    def near_edges(p: np.ndarray) -> float:
        if len(edges) == 0:
            return float("nan")
        return float((segment_distances(p, edges, band) <= band).mean())

    stats = {
        "input": {"edge_share": near_edges(clean), "thin_share": thin_share(clean, dense, thin)}
    }
    for mode, pts in outs.items():
        stats[mode] = {"edge_share": near_edges(pts), "thin_share": thin_share(pts, dense, thin)}
    if focus == "edge" and len(edges):
        centre, what = busiest(edges.mean(axis=1), zoom), "sharp edge"
    elif focus == "thin" and thin.any():
        centre, what = busiest(dense[thin], zoom), "thin part"
    else:
        raise SystemExit(f"error: {name} has no {focus} to show")
    return {
        "name": name,
        "clean": clean,
        "outs": outs,
        "edges": edges,
        "centre": centre,
        "what": what,
        "stats": stats,
    }


def draw(cases: list[dict], zoom: float, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(len(cases), 4, figsize=(20, 5.2 * len(cases)), constrained_layout=True)
    ax = np.atleast_2d(ax)
    for row, c in zip(ax, cases, strict=True):
        ref = float(np.mean(density(c["outs"]["uniform"])))
        mean = c["clean"].mean(axis=0)
        axes = np.linalg.svd(c["clean"][::50] - mean, full_matrices=False)[2]
        s = c["stats"]
        for i, mode in enumerate(("uniform", "adaptive")):
            pts = c["outs"][mode]
            d = density(pts) / ref
            shares = f"edge band {s[mode]['edge_share']:.3f}, thin {s[mode]['thin_share']:.3f}"
            for j, close in ((i, False), (i + 2, True)):
                a = row[j]
                sel = np.ones(len(pts), bool)
                if close:
                    sel = np.linalg.norm(pts - c["centre"], axis=1) < zoom
                q = (pts[sel] - mean) @ axes[:2].T
                o = np.argsort((pts[sel] - mean) @ axes[2])  # far side first
                sc = a.scatter(
                    q[o, 0], q[o, 1], c=d[sel][o], s=6.0 if close else 0.6, vmin=0, vmax=3
                )
                if close and len(c["edges"]):
                    mid = c["edges"].mean(axis=1)
                    for e in c["edges"][np.linalg.norm(mid - c["centre"], axis=1) < zoom]:
                        ex = (e - mean) @ axes[:2].T
                        a.plot(ex[:, 0], ex[:, 1], color="red", linewidth=0.8)
                title = f"{mode}" + (f": close-up of a {c['what']}" if close else f": {shares}")
                if j == 0:
                    inp = s["input"]
                    title = (
                        f"{c['name'].split('__')[-1]} (input: edge band {inp['edge_share']:.3f}, "
                        f"thin {inp['thin_share']:.3f})\n{title}"
                    )
                a.set_title(title)
                a.set_aspect("equal")
                a.axis("off")
        fig.colorbar(sc, ax=row[-1], shrink=0.8, label="density / uniform mean")
    fig.suptitle(
        "150K points, σ = 1%, → 15K: uniform against adaptive mode (shares of points in the "
        "band of two spacings about the sharp edges, red, and on thin parts)"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cad", default="pugan_test_pueva__fandisk")
    p.add_argument("--thin", default="pugan_test_pueva__elk")
    p.add_argument("--zoom", type=float, default=0.2)
    p.add_argument("--out", type=Path, default=Path("docs/features.png"))
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    files = {f.stem: f for f in manifest_meshes(DEFAULT_DATA, "test")}
    for name in (args.cad, args.thin):
        if name not in files:
            print(f"error: no test mesh {name}", file=sys.stderr)
            return 2
    cases = [
        case(args.cad, files, args.threads, args.zoom, "edge"),
        case(args.thin, files, args.threads, args.zoom, "thin"),
    ]
    draw(cases, args.zoom, args.out)
    print(json.dumps({c["name"]: c["stats"] for c in cases}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
