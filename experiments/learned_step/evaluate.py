"""The learned height correction (``train.py``) between the projection and the relaxation,
on the val meshes' i.i.d. and scan-like clouds: each projected point moved along its fit's
normal by ``gain`` times the predicted correction, its fit shifted with it (the relaxation
keeps it there), then the shipped relaxation; meshed with Co3Ne beside the shipped stages
and jetwlop.

.venv/bin/python experiments/learned_step/evaluate.py --model /tmp/ls/height.pt \
    --out experiments/rows/learned-step-val.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stages"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from data import frames, shipped_projection  # noqa: E402
from train import HeightNet  # noqa: E402
from variants import cloud_parser, keep_row, mesh_row, network_clouds, parse_cloud_args  # noqa: E402

from pcsnet.pipeline import SimplifyParams, _relax, relax_step  # noqa: E402

KEYS = ("p2f", "chamfer", "hausdorff", "G", "theta_avg", "pct_under_30", "components", "holes")


def corrected(q, cloud, model, gains):
    """{gain: relaxed points} after the projection and the correction at each gain (0: the
    shipped stages)."""
    out, fits, meta = shipped_projection(q, cloud)
    params = SimplifyParams(points=len(q))
    step = relax_step(params, meta)
    x, unit, n = frames(out, fits, cloud, cKDTree(cloud), np.arange(len(out)))
    sigma = meta["sigma"] / max(meta["radius"], 1e-12)
    f = np.column_stack([np.full(len(out), sigma), meta["radius"] / unit]).astype(np.float32)
    with torch.no_grad():
        pred = (
            torch.cat(
                [
                    model(torch.from_numpy(x[i : i + 4096]), torch.from_numpy(f[i : i + 4096]))
                    for i in range(0, len(x), 4096)
                ]
            )
            .numpy()
            .astype(np.float64)
        )
    dh = pred * unit
    res = {}
    base = fits.coef[:, 5].copy()
    for gain in gains:
        fits.coef[:, 5] = base + gain * dh
        moved = out + (gain * dh)[:, None] * n
        res[gain] = _relax(moved, None, None, fits, params, step)[0]
    fits.coef[:, 5] = base
    return res


def main():
    ap = cloud_parser("/tmp/learned-step-val.json", noise=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--model", required=True)
    ap.add_argument("--gains", nargs="+", type=float, default=[0.0, 0.5, 1.0])
    a = parse_cloud_args(ap)
    torch.set_num_threads(1)
    model = HeightNet()
    model.load_state_dict(torch.load(a.model))
    model.eval()
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        keep_row(rows, mesh_row(variants.jetwlop(q, cloud), v, fc, KEYS, **base, method="jetwlop"))
        for gain, out in corrected(q, cloud, model, a.gains).items():
            keep_row(rows, mesh_row(out, v, fc, KEYS, **base, method=f"gain{gain:g}"))
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
