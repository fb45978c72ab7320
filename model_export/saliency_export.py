"""Export the saliency network (paper Fig. 6) to ONNX with a dynamic batch dimension, check
parity against torch and write the metadata that ``pcsnet.adaptive.predict_saliency`` reads.

Graph: ``points : (B, n, 3) float32`` in the patch frame → ``saliency : (B, n) float32``, the
normalized target y = log1p(ŝ / s_ref); ŝ = s_ref · expm1(y) with ``s_ref`` from the metadata.
A network trained with ``[head] scale`` has a second input, ``scale : (B,) float32``, each
patch's radius in the cloud's unit-sphere frame.

``python -m model_export.saliency_export --checkpoint training/checkpoints/saliency/last.pt
--out models/pcsnet-saliency.onnx [--weights-out models/pcsnet-saliency.pt] [--card]``
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import onnx
import torch

from model_export.card import read_run, split_digest
from model_export.export import export_arguments, finish_export, random_patches, run_export
from model_export.parity import ParityReport, tie_aware_parity
from training.checkpoint import read_checkpoint, save_checkpoint
from training.model import ModelConfig
from training.saliency_train import SaliencyNet

OPSET = 17
FORMAT_VERSION = "1"
PARITY_TOL = 1e-4


def load_saliency_checkpoint(path: str | Path) -> tuple[SaliencyNet, dict]:
    """Network and checkpoint dict (:func:`training.checkpoint.read_checkpoint`: migrated to
    the current format) from a saliency training checkpoint or weights file (``{"model":
    state_dict, "model_config": {...}, "target": {...}, ...}``)."""
    state = read_checkpoint(path)
    if "target" not in state:
        raise KeyError(f"{path} is not a saliency checkpoint (no 'target' entry)")
    net = SaliencyNet(ModelConfig(**state["model_config"]), **(state.get("head") or {}))
    net.load_state_dict(state["model"])
    net.eval()
    return net, state


def torus_patches(n: int, count: int = 6, seed: int = 0) -> np.ndarray:
    """``(count, n, 3) float32`` patches of a torus cut the way predict_saliency cuts clouds."""
    from pcsnet.patches import extract_patches, fps_seeds, voronoi_assign

    u, v = np.random.default_rng(seed).uniform(0, 2 * np.pi, (2, max(4000, 2 * n * count)))
    pts = np.c_[
        (1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v)
    ]
    seeds = fps_seeds(pts, count, seed)
    labels = voronoi_assign(pts, pts[seeds])
    return extract_patches(pts, pts[seeds], labels, n, seed)[0]


def parity(
    net: SaliencyNet, onnx_path: Path, patches: np.ndarray, scale: np.ndarray | None = None
) -> ParityReport:
    """Tie-aware parity (:func:`model_export.parity.tie_aware_parity`) of y between
    onnxruntime and torch on ``patches : (B, n, 3)``; a network with the ``scale`` input gets
    ``scale : (B,)`` (default: radii spread over 0.03-0.3)."""
    model = onnx.load(str(onnx_path))
    if not net.scale:
        return tie_aware_parity(lambda x: [net(x)], model, ["saliency"], patches)
    if scale is None:
        scale = np.geomspace(0.03, 0.3, len(patches))
    r = np.ascontiguousarray(scale, dtype=np.float32)
    rt = torch.from_numpy(r)
    return tie_aware_parity(
        lambda x: [net(x, rt)], model, ["saliency"], patches, extra={"scale": r}
    )


def export_saliency(
    checkpoint: str | Path, out: str | Path, real_patches: np.ndarray | None = None
) -> dict:
    """Write ``out`` (one self-contained .onnx file) and return its metadata, including the
    parity error on random and real patches. Raises RuntimeError if parity > 1e-4."""
    net, state = load_saliency_checkpoint(checkpoint)
    cfg = net.cfg
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    example = torch.randn(2, cfg.n, 3)
    example = example / example.norm(dim=-1).amax(dim=1, keepdim=True)[..., None]
    inputs, names, axes = (example,), ["points"], {"points": {0: "batch"}, "saliency": {0: "batch"}}
    if net.scale:  # the patch radii in the cloud's unit-sphere frame, (B,)
        inputs, names, axes = (
            (example, torch.full((2,), 0.1)),
            [*names, "scale"],
            {**axes, "scale": {0: "batch"}},
        )
    torch.onnx.export(
        net,
        inputs,
        str(tmp),
        input_names=names,
        output_names=["saliency"],
        dynamic_axes=axes,
        opset_version=OPSET,
        dynamo=False,
    )
    train_cfg = state.get("config", {})
    epochs = state.get("epochs") or []
    final = epochs[-1] if epochs else {}
    target = state["target"]
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": "saliency",
        "n": cfg.n,
        "s_ref": target["s_ref"],
        "target_normalization": target["normalization"],
        "output": "saliency (B, n): y = log1p(s_hat / s_ref); s_hat = s_ref * expm1(y), "
        "unit-sphere units of the cloud",
        "saliency_definition": _definition(target),
        "patches_per_mesh": train_cfg.get("data", {}).get("patches_per_mesh"),
        "normalization": "patch frame: centre at the seed, farthest patch point at distance 1",
        "opset": OPSET,
        "model_config": asdict(cfg),
        "head": {
            "context": net.context,
            "widths": list(net.widths),
            "features": net.features,
            "scale": net.scale,
        },
        "training_config": train_cfg,
        "parameters": sum(p.numel() for p in net.parameters()),
        "training_steps": state.get("step"),
        "val_metrics": {k: v for k, v in final.items() if k.startswith("val_")},
    }
    real = real_patches if real_patches is not None else torus_patches(cfg.n)
    reports = {"random": parity(net, tmp, random_patches(cfg.n)), "real": parity(net, tmp, real)}
    return finish_export(tmp, out, meta, reports, PARITY_TOL)


def _definition(target: dict) -> str:
    """The saliency target in words, from the training summary's ``target``."""
    k = target.get("saliency_k", 20)
    if target.get("saliency_points"):
        return (
            f"Eq. 14-15, k = {k}, on {target['saliency_points']} random points of the clean "
            "150K cloud (h = 2x their mean spacing), unit-sphere frame; every point takes the "
            "value of its nearest subsample point"
        )
    h = target.get("saliency_h", 0.01)
    return f"Eq. 14-15, k = {k}, h = {h} in the unit-sphere frame, clean 150K cloud"


def _architecture(head: dict, parameters: int) -> str:
    """The card's architecture line, from the export metadata's ``head``."""
    widths = ", ".join(f"{w:g}" for w in head.get("widths", []))
    local = f"the local covariance at widths {widths} (patch frame)" if widths else ""
    if head.get("features") is False:
        seen = [s for s in ("the whole patch" if head.get("context") else "", local) if s]
        return (
            "- architecture: shared MLP [128, 128, 64, 1] on the log invariants (tr, E2, det) "
            f"of the covariance of {' and of '.join(seen)}; no f(·) (the paper's Fig. 6 has "
            f"f(·) + MLP); {parameters} parameters"
        )
    extra = []
    if head.get("context"):
        extra.append("the whole patch (max and mean of f, log invariants of its covariance)")
    if local:
        extra.append("the log invariants of " + local)
    seen = "; the MLP also sees " + " and ".join(extra) if extra else ""
    return (
        f"- architecture: f(·) of PCS-Net + shared MLP [128, 128, 64, 1] (paper Fig. 6){seen}; "
        f"{parameters} parameters"
    )


def write_saliency_card(
    card: Path, run_dir: Path, meta: dict, config: str = "training/configs/saliency.toml"
) -> str:
    """Model card (markdown) from the run's summary.json and log.csv and the export
    metadata, naming ``config`` as the training configuration the run used; returns its
    text."""
    summary, rows = read_run(run_dir)
    cfg = summary["config"]
    data = cfg["data"]

    def hashed(split: str) -> str:
        return split_digest(data["data_dir"], split)

    final = summary["final"]
    ref = summary.get("reference", {})
    lines = [
        "# PCS-Net saliency network",
        "",
        f"- file: `{card.with_suffix('.onnx').name}` ({meta['bytes']} bytes, "
        f"sha256 `{meta['sha256']}`)",
        f"- graph: points (B, {meta['n']}, 3) float32, patch frame → saliency (B, {meta['n']}) "
        "float32; dynamic batch",
        f"- output: y = {meta['target_normalization']} with s_ref = {meta['s_ref']:.6e} (the "
        "median ŝ of the train patch points, unit-sphere units); ŝ = s_ref · expm1(y)",
        f"- target: smoothed geometric saliency ŝ, {meta['saliency_definition']}",
        _architecture(meta.get("head", {}), meta["parameters"]),
        f"- ONNX opset {meta['opset']}; parity vs torch (max abs): "
        + ", ".join(f"{k} {v:.2e}" for k, v in meta["parity_max_abs"].items()),
        f"- trained from commit `{summary['commit']}` with "
        f"`python -m training saliency --config {config}`",
        f"- steps: {summary['steps']} (batch {cfg['run']['batch_size']}), training wall time "
        f"{summary['train_seconds'] / 60:.1f} min + {summary['prep_seconds']:.0f} s data prep, "
        f"{summary['device']}, {summary['threads']} thread(s); trained from scratch",
        "",
        "## Data",
        "",
        f"- train: the {len(summary['train_meshes'])} `train` meshes of the shared data "
        f"manifest (split hash `{hashed('train')}`), {summary['train_patches']} patches",
        f"- val: the {len(summary['val_meshes'])} `val` meshes (split hash `{hashed('val')}`), "
        f"{summary['val_patches']} patches, {data['val_noise']:g} noise, fixed seed",
        f"- each mesh: unit sphere, {data['points_per_mesh']} random surface samples, ŝ on the "
        f"clean cloud, {data['patches_per_mesh']} FPS seeds + Voronoi cells, {data['n']} "
        f"random points per cell; input noise σ ~ U[0, {data['noise_max']:g}] of the radius, "
        "random rotation",
        "",
        "## Validation (last epoch)",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| train MSE of y (last epoch's mean) | {final['train_mse']:.4e} |",
        f"| val MSE of y | {final['val_mse']:.4e} |",
        f"| val MSE of y predicting the train mean (reference) | "
        f"{ref.get('mse_constant_train_mean', float('nan')):.4e} |",
        f"| val Spearman ρ, predicted vs geometric ŝ, all val points | "
        f"{final['val_spearman']:.4f} |",
        *(
            [f"| val Spearman ρ, mean over meshes | {final['val_spearman_mesh']:.4f} |"]
            if "val_spearman_mesh" in final
            else []
        ),
        f"| val Spearman ρ, mean over patches | {final['val_spearman_patch']:.4f} |",
        *(
            [
                "| val Spearman ρ of ŝ recomputed on the noisy patch itself (reference) | "
                f"{ref['spearman_geometric_on_noisy_patch']:.4f} |"
            ]
            if "spearman_geometric_on_noisy_patch" in ref
            else []
        ),
        "",
        "## Training log (per epoch)",
        "",
        "| epoch | step | min | train mse | val mse | val spearman | per-patch spearman |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['epoch']} | {r['step']} | {float(r['seconds']) / 60:.1f} "
            f"| {float(r['train_mse']):.3e} | {float(r['val_mse']):.3e} "
            f"| {float(r['val_spearman']):.4f} | {float(r['val_spearman_patch']):.4f} |"
        )
    lines += ["", "## Configuration", "", "```json", json.dumps(cfg, indent=1), "```", ""]
    text = "\n".join(lines)
    card.write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m model_export.saliency_export", description=__doc__)
    export_arguments(p, "saliency checkpoint or shipped .pt")
    p.add_argument(
        "--config",
        default="training/configs/saliency.toml",
        help="the training configuration the run used, as the card names it",
    )
    args = p.parse_args(argv)

    def steps() -> dict:
        meta = export_saliency(args.checkpoint, args.out)
        if args.weights_out:
            net, state = load_saliency_checkpoint(args.checkpoint)
            keep = ("config", "step", "target", "epochs", "kind", "head")
            weights = {"model": net.state_dict(), "model_config": asdict(net.cfg)}
            save_checkpoint(args.weights_out, {**weights, **{k: state.get(k) for k in keep}})
        if args.card:
            card = Path(args.out).with_suffix(".md")
            write_saliency_card(card, Path(args.checkpoint).parent, meta, args.config)
        return meta

    return run_export(args.out, steps, ("n", "s_ref", "parity_max_abs", "bytes", "sha256"))


if __name__ == "__main__":
    sys.exit(main())
