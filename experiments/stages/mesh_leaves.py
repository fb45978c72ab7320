"""What D_c's mesh term counts: the points each method's Co3Ne mesh leaves out, and the
mesh surface against its vertices. For each method's output on the bench's clouds: the
share of the points no face uses and the RMS distance to the GT of those and of the used
ones; D_c's one-way mesh term (``rec_to_gt``, squared distances of mesh samples to GT
samples); the exact mean squared distance of the mesh surface to the GT (400K area samples,
open3d) beside the area-weighted mean squared distance of the faces' vertices; and the
share of that surface term held by the worst 1% and 5% of the faces. Diagnostic only.

.venv/bin/python experiments/stages/mesh_leaves.py --split val --noise 0.02 \
    --methods pcsnet jetwlop --out experiments/rows/mesh-leaves-val.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_clouds  # noqa: E402

from pcsnet import bench  # noqa: E402
from pcsnet.metrics import surface_distances  # noqa: E402
from pcsnet.sampling import sample_surface  # noqa: E402

SURFACE_SAMPLES = 400_000


def gt_distance(v, f):
    """A function giving the exact distance of points to the mesh ``v, f``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))

    def dist(p):
        query = o3d.core.Tensor(np.ascontiguousarray(p, dtype=np.float32))
        return scene.compute_distance(query).numpy().astype(np.float64)

    return dist


def measure(pts, mv, mf, v, f, dist) -> dict:
    err = dist(pts)
    used = np.zeros(len(mv), dtype=bool)
    used[np.unique(mf)] = True
    used = used[: len(pts)]
    samples, face = sample_surface(mv, mf, SURFACE_SAMPLES, seed=1)
    d2 = dist(samples) ** 2
    per_face = np.bincount(face, d2, len(mf))
    worst = np.sort(per_face)[::-1].cumsum() / per_face.sum()
    tri = mv[mf]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    vert_ms = (dist(mv)[mf] ** 2).mean(axis=1)
    sd = surface_distances(v, f, mv, mf, 100_000, 0)
    return {
        "unused_share": float((~used).mean()),
        "rms_unused": float(np.sqrt((err[~used] ** 2).mean())) if (~used).any() else 0.0,
        "rms_used": float(np.sqrt((err[used] ** 2).mean())),
        "points_ms": float((err**2).mean()),
        "rec_to_gt": sd["rec_to_gt"],
        "gt_to_rec": sd["gt_to_rec"],
        "chamfer": sd["chamfer"],
        "surface_ms": float(d2.mean()),
        "vertex_ms_by_area": float(np.average(vert_ms, weights=area)),
        "worst_1pct_faces_share": float(worst[len(mf) // 100]),
        "worst_5pct_faces_share": float(worst[len(mf) // 20]),
        "faces": int(len(mf)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.02])
    ap.add_argument("--methods", nargs="+", default=["pcsnet", "jetwlop"])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = []
    for fi, path, v, f, clean in bench_clouds.meshes(args.split):
        dist = gt_distance(v, f)
        for noise in args.noise:
            cloud = bench_clouds.noisy(clean, fi, noise)
            for method in args.methods:
                pts, mv, mf, _ = bench.run_method(method, cloud, 15_000, 0)
                row = {"mesh": path.stem, "noise": noise, "method": method}
                row.update(measure(pts, mv, mf, v, f, dist))
                rows.append(row)
                print(json.dumps(row), flush=True)
                Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    for noise in args.noise:
        for method in args.methods:
            rs = [r for r in rows if r["method"] == method and r["noise"] == noise]
            keys = [k for k in rs[0] if isinstance(rs[0][k], float) and k != "noise"]
            print(noise, method, {k: round(float(np.mean([r[k] for r in rs])), 7) for k in keys})


if __name__ == "__main__":
    main()
