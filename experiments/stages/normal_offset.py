"""The merge's elimination with each pair's distance lengthened by its offset along the
input's normals: d'² = d² + C · min(|(q_b − q_a)·n_a|, |(q_b − q_a)·n_b|)² for pairs whose normals
are near parallel (|n_a · n_b| > PARALLEL), n the PCA normal of the K nearest input points
of each candidate and q its nearest input point (so a candidate off the surface, or between
the faces, does not look apart from its neighbours), less BAND times the input's noise.
Two faces of a thin part lie apart along their normals, points of one face beside each
other, so the elimination stops counting the pairs across a plate as crowding. Alone and
with the cells split by area of `cell_splits.py`; whole pipeline on the val meshes, the
bench's metrics and the thin share.

.venv/bin/python experiments/stages/normal_offset.py --variant offset+splits --noise 0 --out F
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import cell_splits  # noqa: E402
from variants import evaluate_thin, remember_input, val_inputs  # noqa: E402

import pcsnet.pipeline as pipeline  # noqa: E402
from pcsnet import bench  # noqa: E402
from pcsnet.project import estimate_noise  # noqa: E402
from pcsnet.sampling import eliminate  # noqa: E402

C = 8.0
K = 16
BAND = 3.0  # rises within this many noise σ (the projection's estimate) count as none
PARALLEL = 0.9  # |n_a · n_b| above which a pair may lie across a plate
ALPHA = 8.0
STATE: dict = {}


def input_planes(candidates: np.ndarray, unit: np.ndarray):
    """Each candidate's nearest input point, and the PCA normal of its K nearest input
    points (on a plate thinner than their reach both faces give the same normal)."""
    dist, idx = cKDTree(unit).query(candidates, k=K, workers=-1)
    nb = unit[idx]
    x = nb - nb.mean(axis=1, keepdims=True)
    n = np.linalg.eigh(np.einsum("cki,ckj->cij", x, x))[1][:, :, 0]
    return unit[idx[:, 0]], n


def eliminate_offset(candidates, m, alpha=ALPHA):
    c = len(candidates)
    spacing = float(np.median(cKDTree(candidates).query(candidates, k=2)[0][:, 1]))
    reach = 2.0 * spacing * np.sqrt(c / m)
    on, n = input_planes(candidates, STATE["unit"])
    if "sigma" not in STATE or STATE.get("sigma_of") is not STATE["unit"]:
        STATE["sigma"] = estimate_noise(STATE["unit"]).calibrated_sigma()
        STATE["sigma_of"] = STATE["unit"]

    def factor(i, j):
        d = np.linalg.norm(candidates[j] - candidates[i], axis=1)
        off = on[j] - on[i]
        rise = np.minimum(np.abs((off * n[i]).sum(1)), np.abs((off * n[j]).sum(1)))
        rise = np.maximum(rise - BAND * STATE["sigma"], 0.0)
        rise = rise * (np.abs((n[i] * n[j]).sum(1)) > PARALLEL)
        d2 = np.sqrt(d * d + C * rise * rise)
        base = np.maximum(1.0 - d / reach, 1e-12)
        return (np.clip(1.0 - d2 / reach, 0.0, None) / base) ** alpha

    return eliminate(candidates, m, alpha, pair_weights=factor)


def install() -> None:
    remember_input(STATE)
    pipeline.eliminate = eliminate_offset


def main() -> None:
    global C
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0, 0.01])
    ap.add_argument("--variant", choices=["offset", "offset+splits"], required=True)
    ap.add_argument("--c", type=float, default=C)
    ap.add_argument("--meshes", nargs="*", default=())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    C = args.c
    install()
    if args.variant == "offset+splits":
        cell_splits.install()
    rows = []
    for f, v, fc, cloud, noise in val_inputs(args.noise, meshes=args.meshes):
        pts, mv, mf, _ = bench.run_method("pcsnet", cloud, 15_000, 0)
        ev = evaluate_thin(pts, mv, mf, v, fc, cloud)
        row = {"mesh": f.stem, "noise": noise, "variant": args.variant, "c": C, **ev}
        rows.append(row)
        print(json.dumps(rows[-1], default=float), flush=True)
    args.out.write_text(json.dumps(rows, indent=0, default=float))


if __name__ == "__main__":
    main()
