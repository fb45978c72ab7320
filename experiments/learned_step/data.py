"""Training and evaluation samples for a learned height correction after the projection:
for output points of the shipped stages (the network's merged output, then the projection
with its fit averaging), the ``K`` input points nearest each one in the frame of the fit it
landed on (origin at the point, z along the fit's normal, x and y its tangents, lengths in
units of the distance to the K-th neighbour), and the target: the signed distance from the
point to the GT surface along that normal, in the same unit.

.venv/bin/python experiments/learned_step/data.py --split train --out /tmp/ls/train.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stages"))

import variants  # noqa: E402
from variants import network_clouds  # noqa: E402

from pcsnet.pipeline import SimplifyParams, _project  # noqa: E402

K = 64


def frames(points, fits, cloud, tree, rows, k=K):
    """(rows, k, 3) neighbourhoods in each fit's frame, the unit (rows,) and the normals."""
    p = points[rows]
    dist, idx = tree.query(p, k=k, workers=-1)
    unit = np.maximum(dist[:, -1], 1e-12)
    n = fits.normal[rows]
    t0, t1 = fits.tangents[rows, 0], fits.tangents[rows, 1]
    rel = cloud[idx] - p[:, None, :]
    local = np.stack([(rel * a[:, None, :]).sum(axis=2) for a in (t0, t1, n)], axis=2)
    return (local / unit[:, None, None]).astype(np.float32), unit, n


def gt_heights(points, normals, v, fc):
    """Signed distance along ``normals`` from ``points`` to their closest GT points."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(fc.astype(np.uint32))
    )
    q = o3d.core.Tensor(points.astype(np.float32))
    closest = scene.compute_closest_points(q)["points"].numpy().astype(np.float64)
    return ((closest - points) * normals).sum(axis=1)


def shipped_projection(q, cloud):
    out, fits, stage = _project(q, cloud, SimplifyParams(points=len(q)))
    return out, fits, stage.meta["project"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="train")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--per-cloud", type=int, default=1500)
    ap.add_argument("--cache", default="/tmp/stage-cache-train")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    xs, ys, feats, names = [], [], [], []
    rng = np.random.default_rng(0)
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, split=a.split):
        out, fits, meta = shipped_projection(q, cloud)
        if fits is None:
            continue
        rows = rng.choice(len(out), size=min(a.per_cloud, len(out)), replace=False)
        x, unit, n = frames(out, fits, cloud, cKDTree(cloud), rows)
        y = gt_heights(out[rows], n, v, fc) / unit
        sigma = meta["sigma"] / max(meta["radius"], 1e-12)
        f = np.column_stack([np.full(len(rows), sigma), meta["radius"] / unit])
        xs.append(x), ys.append(y.astype(np.float32)), feats.append(f.astype(np.float32))
        names += [f"{name}:{kind}{noise:g}"] * len(rows)
        print(name, kind, noise, len(rows), f"|y| median {np.median(np.abs(y)):.4f}", flush=True)
    np.savez(
        a.out,
        x=np.concatenate(xs),
        y=np.concatenate(ys),
        f=np.concatenate(feats),
        cloud=np.array(names),
    )


if __name__ == "__main__":
    main()
