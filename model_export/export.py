"""Export the per-patch PCS-Net to ONNX with a dynamic batch dimension, check parity against
torch, and write the metadata the runtime reads.

Graph: ``points : (B, n, 3) float32`` in the patch frame → ``simplified : (B, m, 3) float32``
(Q') and ``selected : (B, m) int64`` (row-wise argmax of the sampling matrix S, indices into
the n input points), ``sampled`` (R') and, for a model with refinement steps, ``resampled``
(Q' before them): see :func:`output_names`. The point counts n and m are fixed by the
model; only B is dynamic.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from model_export.parity import ParityReport, tie_aware_parity
from pcsnet.patches import canonical_rotations, to_canonical
from training.checkpoint import read_checkpoint
from training.model import ModelConfig, PCSNet

OPSET = 17
FORMAT_VERSION = "1"


class PatchGraph(nn.Module):
    """The network at a fixed temperature, as the runtime calls it."""

    def __init__(self, net: PCSNet, temperature: float, hard: bool) -> None:
        super().__init__()
        self.net = net
        self.temperature = temperature
        self.hard = hard

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, ...]:
        q, q0, r, s = self.net.outputs(points, self.temperature, hard=self.hard)
        if self.net.cfg.refine:
            return q, s.argmax(dim=-1), r, q0
        return q, s.argmax(dim=-1), r


def output_names(cfg: ModelConfig) -> list[str]:
    """The graph's outputs. simplified: Q' (what the pipeline uses); selected: the row-wise
    argmax of S; sampled: R' = S·P' before the resampling offsets (the ablation's baseline);
    with refinement steps also resampled: Q' before them (R' + offsets, paper Eq. 8), which
    the pipeline takes when the cloud is cut into few, large patches."""
    return ["simplified", "selected", "sampled"] + (["resampled"] if cfg.refine else [])


def load_checkpoint(path: str | Path) -> tuple[PCSNet, dict]:
    """Model and checkpoint dict (:func:`training.checkpoint.read_checkpoint`: migrated to
    the current format) from a training checkpoint (``last.pt``) or a shipped weights file
    (``{"model": state_dict, "model_config": {...}, ...}``)."""
    state = read_checkpoint(path)
    cfg = ModelConfig(**state["model_config"])
    net = PCSNet(cfg)
    net.load_state_dict(state["model"])
    net.eval()
    return net, state


def flops_per_patch(net: PCSNet) -> int:
    """Floating-point operations of one forward pass on one patch (matmuls, 2 per MAC), as
    torch's FLOP counter sees them; the kNN top-k, gathers and max-pools are not counted."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.randn(1, net.cfg.n, 3)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        net(x, 0.1)
    return int(counter.get_total_flops())


def parity(
    net: PCSNet, onnx_path: Path, temperature: float, hard: bool, patches: np.ndarray
) -> ParityReport:
    """Tie-aware parity (:func:`model_export.parity.tie_aware_parity`) of Q' (and of Q' before
    the refinement steps, when the model has them) between onnxruntime and torch on
    ``patches : (B, n, 3)``."""
    names = ["simplified"] + (["resampled"] if net.cfg.refine else [])

    def forward(x: torch.Tensor) -> list[torch.Tensor]:
        q, q0, _, _ = net.outputs(x, temperature, hard)
        return [q, q0][: len(names)]

    return tie_aware_parity(forward, onnx.load(str(onnx_path)), names, patches)


def export(
    checkpoint: str | Path,
    out: str | Path,
    *,
    mode: str = "uniform",
    temperature: float = 0.1,
    hard: bool = False,
    real_patches: np.ndarray | None = None,
    extra_meta: dict | None = None,
) -> dict:
    """Write ``out`` (a single self-contained .onnx file) and return its metadata, including
    the parity error on random and (if given) real patches. Raises if parity > 1e-4."""
    net, state = load_checkpoint(checkpoint)
    cfg = net.cfg
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    graph = PatchGraph(net, temperature, hard).eval()
    example = torch.randn(2, cfg.n, 3)
    example = example / example.norm(dim=-1).amax(dim=1, keepdim=True)[..., None]
    torch.onnx.export(
        graph,
        (example,),
        str(tmp),
        input_names=["points"],
        output_names=output_names(cfg),
        dynamic_axes={name: {0: "batch"} for name in ["points", *output_names(cfg)]},
        opset_version=OPSET,
        dynamo=False,
    )
    train_cfg = state.get("config", {})
    meta = {
        "format_version": FORMAT_VERSION,
        "mode": mode,
        "n": cfg.n,
        "m": cfg.m,
        "temperature": temperature,
        "hard_selection": hard,
        "normalization": "patch frame: centre at the seed, farthest patch point at distance 1"
        + (", principal axes (normal along z)" if cfg.canonical else ""),
        # principal: the runtime turns each patch into its principal frame before the graph
        # (pcsnet.patches.canonical_rotations) and the outputs back
        "frame": "principal" if cfg.canonical else "seed",
        "opset": OPSET,
        "model_config": asdict(cfg),
        "training_config": train_cfg,
        "parameters": sum(p.numel() for p in net.parameters()),
        "flops_per_patch": flops_per_patch(net),
        "training_steps": state.get("step"),
    }
    meta.update(extra_meta or {})
    reports = {"random": parity(net, tmp, temperature, hard, random_patches(cfg.n))}
    if real_patches is not None:
        if cfg.canonical:
            real_patches = to_canonical(real_patches, canonical_rotations(real_patches))
        reports["real"] = parity(net, tmp, temperature, hard, real_patches)
    return finish_export(tmp, out, meta, reports, PARITY_TOL)


PARITY_TOL = 1e-4


def random_patches(n: int, count: int = 8) -> np.ndarray:
    """``(count, n, 3)`` Gaussian points scaled into the unit ball (the patch frame), seed 0:
    the random half of every parity check."""
    rand = np.random.default_rng(0).normal(size=(count, n, 3))
    return rand / np.linalg.norm(rand, axis=2).max(axis=1)[:, None, None]


def finish_export(
    tmp: Path, out: Path, meta: dict, reports: dict[str, ParityReport], tol: float
) -> dict:
    """Refuse ``tmp`` (deleted) when a parity error (:attr:`ParityReport.max_abs`) exceeds
    ``tol``; else write ``meta`` into its ``metadata_props`` (JSON for non-strings), move it to
    ``out`` atomically and return ``meta`` with ``parity_max_abs``, ``parity_ties`` (the
    neighbour choices that differed between the runtimes, all ties), ``sha256`` and
    ``bytes``."""
    errors = {name: r.max_abs for name, r in reports.items()}
    meta["parity_max_abs"] = errors
    meta["parity_ties"] = {
        name: {"flips": r.flips, "patches": len(r.flipped_patches), "of": r.patches}
        for name, r in reports.items()
    }
    if max(errors.values()) > tol:
        tmp.unlink(missing_ok=True)
        problems = "; ".join(f"{name}: {', '.join(r.problems())}" for name, r in reports.items())
        raise RuntimeError(f"ONNX parity check failed: {problems}")
    model = onnx.load(str(tmp))
    model.metadata_props.clear()
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key = k
        entry.value = v if isinstance(v, str) else json.dumps(v)
    onnx.save(model, str(tmp))
    os.replace(tmp, out)
    meta["sha256"] = hashlib.sha256(out.read_bytes()).hexdigest()
    meta["bytes"] = out.stat().st_size
    return meta


def export_arguments(parser, checkpoint_help: str = "training checkpoint or shipped .pt") -> None:
    """The arguments every exporter's command line takes: ``--checkpoint``, ``--out``,
    ``--weights-out`` and ``--card``."""
    parser.add_argument("--checkpoint", required=True, help=checkpoint_help)
    parser.add_argument("--out", required=True, help="output .onnx path")
    parser.add_argument("--weights-out", help="also write the bare weights (.pt) here")
    parser.add_argument("--card", action="store_true", help="write the model card beside the .onnx")


def run_export(out: str | Path, steps, keys: tuple[str, ...]) -> int:
    """An exporter command's run: ``steps()`` (the export, then the weights and the card it
    was asked for) returns the export's metadata, whose ``keys`` are printed as one JSON
    line; an OSError, RuntimeError or KeyError is one ``error:`` line on stderr and exit 2,
    and a failed export leaves no half-written ``out`` behind."""
    import sys

    out = Path(out)
    try:
        meta = steps()
    except (OSError, RuntimeError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        out.with_name(out.name + ".tmp").unlink(missing_ok=True)
    print(json.dumps({k: meta[k] for k in keys}))
    return 0
