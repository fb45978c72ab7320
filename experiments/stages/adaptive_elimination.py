"""Adaptive density by elimination: the uniform network on uniform patches makes F·M
candidates, then a weighted sample elimination whose radius follows the saliency keeps M.

Adaptive mode today sizes its patches by the saliency (small where ŝ is high, up to twice
the uniform radius where it is low), and the network's error scales with its patch's radius:
on val at 1% the points away from the detail region sit 10-17% farther from the GT than in
uniform mode, with either network. Here every patch keeps the uniform size (the F·M
candidates even make them smaller) and the density comes from the elimination instead:
each candidate's wanted spacing is r·s_i with s_i = ``pcsnet.adaptive.radius_factor`` of
the geometric ŝ of its nearest input point (the radius law of adaptive mode), a pair
counts within 2·r·(s_a + s_b)/2, and r is set so that M points at those spacings cover the
surface. Then nothing more, a relaxation on the uniform run's fits, or a fresh projection
and a relaxation on its fits (:func:`by_elimination`).

.venv/bin/python experiments/stages/adaptive_elimination.py --split val --factor 3 \
    --meshes block skull giraffe boot fish --out experiments/rows/adaptive-elimination-val.json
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

from variants import input_clouds  # noqa: E402

from pcsnet.adaptive import radius_factor  # noqa: E402
from pcsnet.bench import _method_params, simplify  # noqa: E402
from pcsnet.feature_metrics import feature_measures  # noqa: E402
from pcsnet.mesh import reconstruct  # noqa: E402
from pcsnet.metrics import evaluate  # noqa: E402
from pcsnet.pipeline import SALIENCY_DRAWS, SALIENCY_POINTS  # noqa: E402
from pcsnet.project import project_auto  # noqa: E402
from pcsnet.relax import EDGE, relax, step_for_noise  # noqa: E402
from pcsnet.saliency import coarse_saliency  # noqa: E402
from pcsnet.sampling import eliminate_pairs, unit_sphere_frame  # noqa: E402

KEYS = ["p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes"]
FEATURE_KEYS = [
    "detail_p2f",
    "detail_hausdorff_mesh",
    "edge_normal_deg",
    "thin_share",
    "thin_share_input",
    "thin_non_manifold_edges",
]


def adaptive_eliminate(cand: np.ndarray, m: int, s: np.ndarray, alpha: float = 8.0):
    """Indices of the ``m`` of ``cand : (C, 3)`` kept by weighted sample elimination with a
    wanted spacing r·s_i per candidate (``s : (C,)`` > 0, relative): pair (a, b) at distance
    d adds (1 − d / (2 r s_ab))^alpha to both weights where d < 2 r s_ab, s_ab the mean of
    the two; the heaviest local maxima go in rounds (``pcsnet.sampling.eliminate_pairs``)."""
    c = len(cand)
    tree = cKDTree(cand)
    spacing = float(np.median(tree.query(cand, k=2)[0][:, 1]))
    r = spacing * np.sqrt(c / m) * np.sqrt(np.mean(1.0 / s**2))
    pairs = tree.query_pairs(2 * r * float(s.max()), output_type="ndarray")
    a, b = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(cand[a] - cand[b], axis=1)
    reach = 2 * r * 0.5 * (s[a] + s[b])
    near = d < reach
    a, b, wv = a[near], b[near], (1.0 - d[near] / reach[near]) ** alpha
    alive = eliminate_pairs(c, m, a, b, wv, np.arange(c))
    return np.flatnonzero(alive)


def _uniform_run(cloud: np.ndarray, m: int, seed: int):
    """The shipped uniform pipeline to ``m`` points (no mesh), and the projection's fits
    and relaxation step it used (in the pipeline's unit frame)."""
    import pcsnet.pipeline as pipeline

    seen: dict = {}
    shipped = pipeline._relax

    def keep_fits(merged, seed_points, radii, fits, params, step):
        seen.update(fits=fits, step=step)
        return shipped(merged, seed_points, radii, fits, params, step)

    pipeline._relax = keep_fits
    try:
        points = simplify(cloud, _method_params("pcsnet", m, seed, False, 1)).points
    finally:
        pipeline._relax = shipped
    return points, seen.get("fits"), seen.get("step", 0.35)


def by_elimination(cloud: np.ndarray, m: int, factor: float, variant: str, seed: int = 0):
    """(points (m, 3), seconds) of one variant on ``cloud``: F·M points of the uniform
    pipeline thinned to m by :func:`adaptive_eliminate`, then

    - ``subset``: nothing more;
    - ``relax``: relaxed (30 iterations, step 0.35, adaptive mode's) with their relative
      spacing on the projection fits the uniform run left them on;
    - ``reproject``: (the uniform run without its relaxation) projected once more, then
      relaxed on those fresh fits."""
    t = time.perf_counter()
    sal = coarse_saliency(cloud, SALIENCY_POINTS, seed=seed, draws=SALIENCY_DRAWS)
    s_in = radius_factor(sal)
    big = int(round(factor * m))
    if variant == "reproject":
        cand = simplify(cloud, _method_params("pcsnet,relax=0", big, seed, False, 1)).points
    else:
        cand, fits, _ = _uniform_run(cloud, big, seed)
    s = s_in[cKDTree(cloud).query(cand, k=1)[1]]
    keep = adaptive_eliminate(cand, m, s)
    pts = cand[keep]
    scale = s[keep] / float(np.median(s[keep]))
    if variant == "relax" and fits is not None:
        frame = unit_sphere_frame(cloud)  # the pipeline's unit frame: its fits live there
        moved = relax(
            frame.forward(pts),
            iterations=30,
            step=0.35,
            scale=scale,
            workers=1,
            surfaces=fits.rows(keep).surfaces(),
            edge=EDGE,
        )
        pts = frame.inverse(moved)
    elif variant == "reproject":
        pts, meta, fits = project_auto(pts, cloud, seed=seed, workers=1, with_fits=True)
        step = step_for_noise(meta["sigma"] / meta["radius"]) if meta.get("radius") else 0.35
        pts = relax(
            pts,
            iterations=30,
            step=step,
            scale=scale,
            workers=1,
            surfaces=fits.surfaces() if fits is not None else None,
            edge=EDGE if fits is not None else None,
        )
    return pts, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--factor", type=float, nargs="+", default=[3.0])
    ap.add_argument("--variants", nargs="+", default=["subset", "relax", "reproject"])
    ap.add_argument("--meshes", nargs="*")
    ap.add_argument("--baselines", nargs="*", default=["pcsnet", "pcsnet,mode=adaptive"])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = []
    clouds = input_clouds([args.noise], meshes=args.meshes or (), split=args.split)
    for _, _, mesh_name, v, fc, cloud, noise in clouds:
        m = 15_000
        runs = [(b, None, None) for b in args.baselines] + [
            (f"{var}-{x:g}", x, var) for x in args.factor for var in args.variants
        ]
        for name, factor, variant in runs:
            if factor is None:
                t = time.perf_counter()
                r = simplify(cloud, _method_params(name, m, 0, True, 1))
                pts, mv, mf, sec = r.points, r.mesh_vertices, r.faces, time.perf_counter() - t
            else:
                pts, sec = by_elimination(cloud, m, factor, variant)
                mesh = reconstruct(pts)
                mv, mf = mesh.vertices, mesh.faces
            ev = evaluate(pts, mv, mf, v, fc, seed=0)
            row = {k: ev[k] for k in KEYS}
            fm = feature_measures(pts, mv, mf, v, fc, cloud)
            row.update({k: fm[k] for k in FEATURE_KEYS})
            row.update(mesh=mesh_name, noise=noise, method=name, seconds=sec)
            rows.append(row)
            print(
                f"{mesh_name[-16:]} {name:>22}: p2f {row['p2f'] * 1e4:.2f} "
                f"detail p2f {row['detail_p2f'] * 1e4:.2f} "
                f"detail Dh {row['detail_hausdorff_mesh'] * 1e2:.3f} "
                f"edge {row['edge_normal_deg']:.2f} G {row['G']:.3f} "
                f"<30 {row['pct_under_30']:.2f} thin {row['thin_share']:.3f}/"
                f"{row['thin_share_input']:.3f} {sec:.1f}s",
                flush=True,
            )
            Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
