"""Export the descriptor saliency network to ONNX, check parity against torch and write the
metadata ``pcsnet.adaptive`` reads, and its model card.

Graph: ``descriptors : (B, F) float32`` (:func:`pcsnet.saliency.descriptors` of the cloud
in its unit-sphere frame; F = DESCRIPTOR_COUNT) → ``saliency : (B,) float32``, the normalized
target y = log1p(ŝ / s_ref); ŝ = s_ref · expm1(y) with ``s_ref`` from the metadata. The
standardization of the descriptors is inside the graph.

``python -m model_export.saliency_descriptors_export --checkpoint
training/checkpoints/saliency-descriptors/last.pt --out models/pcsnet-saliency.onnx
[--weights-out models/pcsnet-saliency.pt] [--card]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from model_export.card import read_run, split_digest
from model_export.export import export_arguments, finish_export, run_export
from model_export.parity import ParityReport
from pcsnet.saliency import DESCRIPTOR_COUNT, DESCRIPTOR_SPEC, descriptors
from training.checkpoint import read_checkpoint, save_checkpoint
from training.saliency_descriptors import DescriptorNet

OPSET = 17
FORMAT_VERSION = "1"
PARITY_TOL = 1e-4
CONFIG = "training/configs/saliency-descriptors.toml"


def load_descriptor_checkpoint(path: str | Path) -> tuple[DescriptorNet, dict]:
    """Network and checkpoint dict from a descriptor saliency checkpoint or weights file."""
    state = read_checkpoint(path)
    if state.get("kind") != "saliency-descriptors":
        raise KeyError(f"{path} is not a descriptor saliency checkpoint (kind)")
    if state.get("descriptors") != DESCRIPTOR_SPEC:
        raise KeyError(f"{path} was trained on other descriptors than pcsnet.saliency's")
    model = state["model"]
    hidden = state["config"]["model"]["hidden"]
    net = DescriptorNet(hidden, model["mean"].numpy(), model["std"].numpy())
    net.load_state_dict(model)
    net.eval()
    return net, state


def torus_descriptors(seed: int = 0) -> np.ndarray:
    """Descriptors ``(Q, F) float32`` of a noisy torus in its unit-sphere frame."""
    from pcsnet.sampling import unit_sphere_frame

    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, 40_000))
    pts = np.c_[
        (1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v)
    ]
    pts = pts + rng.normal(0.0, 0.01, pts.shape)
    return descriptors(unit_sphere_frame(pts).forward(pts), seed=seed)[0]


def parity(net: DescriptorNet, onnx_path: Path, x: np.ndarray) -> ParityReport:
    """Largest |y_onnx − y_torch| over the rows of ``x : (B, F)`` (the MLP has no neighbour
    search: no ties to tell apart)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    x = np.ascontiguousarray(x, dtype=np.float32)
    got = sess.run(["saliency"], {"descriptors": x})[0]
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    err = float(np.abs(got - want).max())
    return ParityReport(replay_max_abs=err, own_max_abs=err, searches=[], patches=len(x))


def export_descriptor_saliency(checkpoint: str | Path, out: str | Path) -> dict:
    """Write ``out`` (one .onnx file) and return its metadata, parity included. Raises
    RuntimeError if parity > 1e-4."""
    net, state = load_descriptor_checkpoint(checkpoint)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.onnx.export(
        net,
        (torch.zeros(4, DESCRIPTOR_COUNT),),
        str(tmp),
        input_names=["descriptors"],
        output_names=["saliency"],
        dynamic_axes={"descriptors": {0: "batch"}, "saliency": {0: "batch"}},
        opset_version=OPSET,
        dynamo=False,
    )
    target = state["target"]
    epochs = state.get("epochs") or []
    final = epochs[-1] if epochs else {}
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": "saliency",
        "input": "descriptors",
        "descriptors": DESCRIPTOR_SPEC,
        "s_ref": target["s_ref"],
        "target_normalization": target["normalization"],
        "output": "saliency (B,): y = log1p(s_hat / s_ref); s_hat = s_ref * expm1(y), "
        "unit-sphere units of the cloud",
        "saliency_definition": (
            f"Eq. 14-15, k = {target['saliency_k']}, on {target['saliency_points']} random "
            f"points of the clean cloud (h = {target['saliency_h']})"
        ),
        "opset": OPSET,
        "hidden": state["config"]["model"]["hidden"],
        "training_config": state["config"],
        "parameters": sum(p.numel() for p in net.parameters()),
        "training_steps": state.get("step"),
        "val_metrics": {k: v for k, v in final.items() if k.startswith("val_")},
    }
    rng = np.random.default_rng(0)
    random = net.mean.numpy() + net.std.numpy() * rng.normal(size=(256, DESCRIPTOR_COUNT))
    reports = {"random": parity(net, tmp, random), "real": parity(net, tmp, torus_descriptors())}
    return finish_export(tmp, out, meta, reports, PARITY_TOL)


def write_descriptor_card(card: Path, run_dir: Path, meta: dict, config: str = CONFIG) -> str:
    """Model card (markdown) from the run's summary.json and log.csv and the export
    metadata; returns its text."""
    summary, rows = read_run(run_dir)
    cfg = summary["config"]
    data = cfg["data"]

    def hashed(split: str) -> str:
        return split_digest(data["data_dir"], split)

    final = summary["final"]
    spec = meta["descriptors"]
    per_mesh = summary["val_spearman_per_mesh"]
    lines = [
        "# PCS-Net saliency network",
        "",
        f"- file: `{card.with_suffix('.onnx').name}` ({meta['bytes']} bytes, "
        f"sha256 `{meta['sha256']}`)",
        f"- graph: descriptors (B, {spec['count']}) float32 → saliency (B,) float32; dynamic batch",
        "- input: `pcsnet.saliency.descriptors` of the cloud in its unit-sphere frame "
        f"(neighbourhoods of {', '.join(str(c) for c in spec['scales'])} × the coarse ŝ's "
        f"neighbourhood, drawn from {spec['support']} points of the cloud, at "
        f"{spec['queries']} query points; every other point takes its nearest query point's "
        "value)",
        f"- output: y = {meta['target_normalization']} with s_ref = {meta['s_ref']:.6e} (the "
        "median ŝ of the train query points, unit-sphere units); ŝ = s_ref · expm1(y)",
        f"- target: the coarse geometric saliency ŝ, {meta['saliency_definition']}",
        f"- architecture: standardization, MLP {meta['hidden'] + [1]} with ReLU; "
        f"{meta['parameters']} parameters",
        f"- ONNX opset {meta['opset']}; parity vs torch (max abs): "
        + ", ".join(f"{k} {v:.2e}" for k, v in meta["parity_max_abs"].items()),
        f"- trained from commit `{summary['commit']}` with "
        f"`python -m training saliency-descriptors --config {config}`",
        f"- steps: {summary['steps']} (batch {cfg['run']['batch_size']}), training wall time "
        f"{summary['train_seconds'] / 60:.1f} min + {summary['prep_seconds']:.0f} s data prep, "
        f"{summary['device']}, {summary['threads']} thread(s); trained from scratch",
        "",
        "## Data",
        "",
        f"- train: the {len(summary['train_meshes'])} `train` meshes of the shared data "
        f"manifest (split hash `{hashed('train')}`), each {data['draws_per_mesh']} times: "
        f"{data['points_per_mesh']} random surface samples in the unit sphere, Gaussian noise "
        f"σ ~ U[0, {data['noise_max']:g}] of the radius; {summary['train_points']} query "
        "points in all",
        f"- val: the {len(summary['val_meshes'])} `val` meshes (split hash `{hashed('val')}`), "
        f"σ = {data['val_noise']:g}, the clouds and seeds of `bench/saliency_eval.py`: ρ over "
        "every point of each cloud, then the mean over meshes",
        "",
        "## Validation (last epoch)",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| train MSE of y (last epoch's mean) | {final['train_mse']:.4e} |",
        f"| val MSE of y, every point | {final['val_mse']:.4e} |",
        f"| val Spearman ρ against the clean coarse ŝ, mean over meshes | "
        f"{final['val_spearman']:.4f} |",
        "",
        "| val mesh | ρ |",
        "|---|---|",
        *(f"| {name} | {rho:.3f} |" for name, rho in per_mesh.items()),
        "",
        "## Training log (per epoch)",
        "",
        "| epoch | step | min | train mse | val mse | val ρ |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['epoch']} | {r['step']} | {float(r['seconds']) / 60:.1f} "
            f"| {float(r['train_mse']):.3e} | {float(r['val_mse']):.3e} "
            f"| {float(r['val_spearman']):.4f} |"
        )
    lines += ["", "## Configuration", "", "```json", json.dumps(cfg, indent=1), "```", ""]
    text = "\n".join(lines)
    card.write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m model_export.saliency_descriptors_export", description=__doc__
    )
    export_arguments(p)
    p.add_argument(
        "--config", default=CONFIG, help="the training configuration, as the card names it"
    )
    args = p.parse_args(argv)

    def steps() -> dict:
        meta = export_descriptor_saliency(args.checkpoint, args.out)
        if args.weights_out:
            net, state = load_descriptor_checkpoint(args.checkpoint)
            keep = ("config", "step", "target", "epochs", "kind", "descriptors")
            save_checkpoint(
                args.weights_out, {"model": net.state_dict(), **{k: state.get(k) for k in keep}}
            )
        if args.card:
            card = Path(args.out).with_suffix(".md")
            write_descriptor_card(card, Path(args.checkpoint).parent, meta, args.config)
        return meta

    return run_export(args.out, steps, ("s_ref", "parity_max_abs", "bytes", "sha256"))


if __name__ == "__main__":
    sys.exit(main())
