"""The meshes' extra parts and the mesher's settings, on the bench's clouds (diagnostic only).

For each cloud the method's points are made once (``mesh=False``) and then meshed by each
variant of the mesher:

- ``default``: ``pcsnet.mesh.reconstruct`` as the pipeline runs it;
- ``nb=K``: the same with Co3Ne's neighbour count K in place of ``CO3NE_NB_NEIGHBORS``;
- ``ear500``: geogram's hole filling off (``max_hole_edges = 0``) and every boundary loop of
  up to 500 edges closed by the manifold repair's ear clipping instead.

Each row carries the bench's metrics of that mesh and, for every part beyond the largest, its
faces, the median and largest distance of its vertices to the rest of the mesh and the median
distance to the GT surface (both in mean output spacings), and the boundary loops it had
before geogram's hole filling.

.venv/bin/python experiments/stages/mesh_parts.py --split val --noise 0 0.005 0.01 0.02 \
    --scan 0.005 0.01 --variants default nb=12 nb=16 nb=20 ear500 \
    --out experiments/rows/mesh-parts-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sparse
from scipy.sparse.csgraph import connected_components

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_clouds  # noqa: E402

from pcsnet import bench  # noqa: E402
from pcsnet import mesh as mesher  # noqa: E402
from pcsnet.manifold import _loops_and_edges, drop_fins, make_manifold, split_fans  # noqa: E402
from pcsnet.metrics import evaluate, point_to_surface_distances  # noqa: E402
from pcsnet.scanner import ScanParams, scan  # noqa: E402

KEYS = ["chamfer", "hausdorff", "p2f", "G", "theta_avg", "pct_under_30", "components", "holes"]


def raw_co3ne(pts: np.ndarray, nb: int, hole_edges: int) -> tuple[np.ndarray, np.ndarray]:
    """Co3Ne as ``pcsnet.mesh`` runs it, with ``nb`` neighbours and geogram's hole filling
    up to ``hole_edges`` edges (0: off), mapped onto the points, no manifold repair."""
    spacing = float(mesher.nearest_neighbour_spacing(pts).mean())
    native = dict(nb_neighbors=nb, nb_iterations=0, repair=True, max_n_angle=60.0)
    native.update(max_hole_area=5.0, max_hole_edges=hole_edges, min_comp_area=0.01)
    native.update(min_comp_facets=10, t12=True, strict=False, threads=0)
    rv, rf = mesher._load_co3ne().reconstruct(pts, mesher.CO3NE_RADIUS_FACTOR * spacing, **native)
    v, f, _ = mesher.map_to_input(pts, rv, rf, mesher.REMAP_TOLERANCE * spacing)
    return v, f


def variant_mesh(pts: np.ndarray, variant: str) -> tuple[np.ndarray, np.ndarray]:
    if variant == "default":
        r = mesher.reconstruct(pts)
        return r.vertices, r.faces
    if variant.startswith("nb="):
        r = mesher.reconstruct(pts, nb_neighbors=int(variant[3:]))
        return r.vertices, r.faces
    if variant == "ear500":
        v, f = raw_co3ne(pts, mesher.CO3NE_NB_NEIGHBORS, 0)
        v, f, _ = make_manifold(v, f, hole_edges=500)
        return v, f
    raise ValueError(f"unknown variant {variant!r}")


def face_parts(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Each face's part: connected through shared vertices."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    graph = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    return connected_components(graph, directed=False)[1][f[:, 0]]


def extra_parts(pts, v, f, gv, gf) -> list[dict]:
    """The parts beyond the largest: size, distances, loops before geogram's filling."""
    spacing = float(mesher.nearest_neighbour_spacing(pts).mean())
    part = face_parts(v, f)
    sizes = np.bincount(part)
    main = int(np.argmax(sizes))
    rv, rf = raw_co3ne(pts, mesher.CO3NE_NB_NEIGHBORS, 0)
    rv, rf, _ = split_fans(rv, rf)
    rf, _ = drop_fins(rv, rf)
    loops = _loops_and_edges(rf, len(rv))[0]
    out = []
    for c in np.flatnonzero(sizes):
        if c == main:
            continue
        vs = np.unique(f[part == c])
        rest = point_to_surface_distances(v[vs], v, f[part != c]) / spacing
        gt = point_to_surface_distances(v[vs], gv, gf) / spacing
        own = set(vs.tolist())
        out.append(
            {
                "faces": int(sizes[c]),
                "to_rest_median": float(np.median(rest)),
                "to_rest_max": float(rest.max()),
                "to_gt_median": float(np.median(gt)),
                "raw_loops": sorted(len(lp) for lp in loops if lp[0] in own),
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", default="val")
    ap.add_argument("--method", default="pcsnet")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--variants", nargs="+", default=["default"])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    levels = [("iid", s) for s in args.noise] + [("scan", s) for s in args.scan]
    rows = []
    for fi, path, gv, gf, clean in bench_clouds.meshes(args.split):
        if args.meshes and path.stem not in args.meshes:
            continue
        for kind, s in levels:
            if kind == "scan":
                cloud = scan(gv, gf, 150_000, ScanParams(noise=s), seed=fi)[0]
            else:
                cloud = bench_clouds.noisy(clean, fi, s)
            pts = bench.run_method(args.method, cloud, 15_000, 0, mesh=False, threads=1)[0]
            for variant in args.variants:
                v, f = variant_mesh(pts, variant)
                ev = evaluate(pts, v, f, gv, gf, seed=0)
                row = {k: ev[k] for k in KEYS}
                row.update(mesh=path.stem, input=kind, noise=s, variant=variant)
                if variant == "default":
                    row["extra_parts"] = extra_parts(pts, v, f, gv, gf)
                rows.append(row)
                print(
                    f"{path.stem} {kind} {s:g} {variant}: comps {row['components']} holes "
                    f"{row['holes']} Dc {row['chamfer']:.3e} <30 {row['pct_under_30']:.2f}",
                    flush=True,
                )
            Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
