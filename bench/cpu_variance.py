"""How far the outputs of one model move when other float32 kernels run it.

Two runtimes (or one runtime on two CPUs) round float32 differently; the network's
neighbour searches then break near-ties differently, and a flipped neighbour moves a few
outputs by about 1e-3 of the patch radius. This script measures that spread on this machine
by selecting other kernels:

- torch with ``ATEN_CPU_CAPABILITY`` = default (no SIMD) and avx2 (each in its own process),
  against onnxruntime, on real and random patches: output differences and differing
  neighbour choices (:mod:`model_export.parity`);
- onnxruntime with its graph optimizations off and on (fused against unfused kernels), and
  with 1 and 2 intra-op threads, end to end through the pipeline on the example scan: how
  many output points move, and how far (unit-sphere units of the cloud), and whether two runs
  with the same settings give the same bytes.

``python bench/cpu_variance.py [--model models/pcsnet-uniform.onnx] [--out FILE.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def patches_for(n: int) -> np.ndarray:
    """Patches of tori cut as the pipeline cuts them (a sparse cloud of 4,000 points in 4
    and in 8 cells, whose patches repeat points, and a dense one of 40,000 in 32), plus 8
    random ones: 52 patches."""
    from model_export.export import random_patches
    from pcsnet.patches import extract_patches, fps_seeds, voronoi_assign

    sets = []
    for count, cells in ((4000, 4), (4000, 8), (40000, 32)):
        u, v = np.random.default_rng(0).uniform(0, 2 * np.pi, (2, count))
        pts = np.c_[
            (1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v)
        ]
        seeds = fps_seeds(pts, cells, 0)
        labels = voronoi_assign(pts, pts[seeds])
        sets.append(extract_patches(pts, pts[seeds], labels, n, 0)[0])
    return np.concatenate([*sets, random_patches(n, 8)])


def torch_side(model_path: str) -> dict:
    """Run in a child process under one ATEN_CPU_CAPABILITY: torch's own outputs and the
    tie-aware parity with onnxruntime."""
    import onnx
    import torch

    from model_export.export import load_checkpoint, parity
    from pcsnet.patches import canonical_rotations, to_canonical

    net, _ = load_checkpoint(Path(model_path).with_suffix(".pt"))
    props = {p.key: p.value for p in onnx.load(model_path).metadata_props}
    t, hard = json.loads(props["temperature"]), json.loads(props["hard_selection"])
    raw = patches_for(net.cfg.n).astype(np.float32)
    x = to_canonical(raw, canonical_rotations(raw)) if net.cfg.canonical else raw
    x = x.astype(np.float32)
    report = parity(net, Path(model_path), t, hard, x)
    with torch.no_grad():
        own = net.outputs(torch.from_numpy(x), t, hard)[0].numpy()
    np.save(os.environ["CPU_VARIANCE_OUT"], own)
    out = {"capability": torch.backends.cpu.get_cpu_capability(), **report.summary()}
    if net.cfg.canonical:  # the graph also fed patches unturned, which the pipeline never does
        out["seed_frame_input"] = parity(net, Path(model_path), t, hard, raw).summary()
    return out


def pipeline_run(model: str, level: str, threads: int) -> np.ndarray:
    """The example scan through the pipeline with onnxruntime at one optimization level."""
    import onnxruntime as ort

    from pcsnet.io import read_points
    from pcsnet.pipeline import SimplifyParams
    from pcsnet.simplifier import Simplifier

    original = ort.InferenceSession

    def session(path, sess_options=None, **kwargs):
        sess_options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, level)
        return original(path, sess_options=sess_options, **kwargs)

    ort.InferenceSession = session
    try:
        cloud = read_points(ROOT / "examples" / "torus_scan.ply").points
        # a new Simplifier: its sessions are opened now, at this level
        params = SimplifyParams(ratio=0.1, model=model, threads=threads)
        out = Simplifier().simplify(cloud, params)
    finally:
        ort.InferenceSession = original
    return np.asarray(out.points)


def moved(a: np.ndarray, b: np.ndarray, scale: float) -> dict:
    """Points of ``a`` with no equal point in ``b``, and their distance to ``b``'s nearest."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(b).query(a)
    d = d / scale
    return {
        "points": len(a),
        "moved": int((d > 0).sum()),
        "moved_share": float((d > 0).mean()),
        "max_move": float(d.max()),
        "median_move_of_moved": float(np.median(d[d > 0])) if (d > 0).any() else 0.0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "pcsnet-uniform.onnx"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(torch_side(args.model)))
        return 0

    import tempfile

    result: dict = {"model": Path(args.model).name, "torch": {}, "onnxruntime": {}}
    own = {}
    with tempfile.TemporaryDirectory() as tmp:
        for cap in ("default", "avx2"):
            path = Path(tmp) / f"{cap}.npy"
            env = {**os.environ, "ATEN_CPU_CAPABILITY": cap, "CPU_VARIANCE_OUT": str(path)}
            cmd = [sys.executable, __file__, "--child", "--model", args.model]
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            result["torch"][cap] = json.loads(res.stdout.strip().splitlines()[-1])
            own[cap] = np.load(path)
    diff = np.abs(own["default"] - own["avx2"])
    result["torch"]["default_vs_avx2"] = {
        "max_abs": float(diff.max()),
        "outputs_over_1e-4": float((diff.max(-1) > 1e-4).mean()),
    }
    print(json.dumps(result["torch"], indent=1), flush=True)

    from pcsnet.io import read_points

    cloud = read_points(ROOT / "examples" / "torus_scan.ply").points
    scale = float(np.linalg.norm(cloud - cloud.mean(0), axis=1).max())
    base = pipeline_run(args.model, "ORT_ENABLE_ALL", 1)
    again = pipeline_run(args.model, "ORT_ENABLE_ALL", 1)
    result["onnxruntime"]["same_settings_same_bytes"] = bool(base.tobytes() == again.tobytes())
    others = (("ORT_ENABLE_ALL", 2), ("ORT_DISABLE_ALL", 1), ("ORT_ENABLE_BASIC", 1))
    for level, threads in others:
        other = pipeline_run(args.model, level, threads)
        result["onnxruntime"][f"{level}/{threads} threads vs ORT_ENABLE_ALL/1"] = {
            "same_bytes": bool(other.tobytes() == base.tobytes()),
            **moved(other, base, scale),
        }
    print(json.dumps(result["onnxruntime"], indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
