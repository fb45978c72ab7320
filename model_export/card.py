"""Model card (markdown) for an exported model, from the training run's summary.json and
log.csv and the export metadata."""

from __future__ import annotations

import csv
import json
from pathlib import Path


def split_digest(data_dir: str, split: str) -> str:
    """The split hash a card names (training.data.split_hash), or "unavailable" where the
    data is not at hand."""
    from training.data import split_files, split_hash

    try:
        return split_hash(split_files(data_dir, split))
    except OSError:
        return "unavailable"


def read_run(run_dir: Path) -> tuple[dict, list[dict]]:
    """A training run's ``summary.json`` and the rows of its ``log.csv``."""
    summary = json.loads((run_dir / "summary.json").read_text())
    with open(run_dir / "log.csv", newline="") as fh:
        return summary, list(csv.DictReader(fh))


def write_card(card: Path, run_dir: Path, meta: dict, title: str) -> str:
    """Write ``card`` and return its text."""
    summary, rows = read_run(run_dir)
    cfg = summary["config"]
    data_dir = cfg["data"]["data_dir"]
    final = summary["final"]
    ref = summary.get("fps_reference", {})
    lines = [
        f"# {title}",
        "",
        f"- file: `{card.with_suffix('.onnx').name}` ({meta['bytes']} bytes, "
        f"sha256 `{meta['sha256']}`)",
        f"- mode: {meta['mode']}; patch: n = {meta['n']} inputs → m = {meta['m']} outputs",
        f"- inference: T-Softmax at t = {meta['temperature']}, "
        f"{'hard argmax' if meta['hard_selection'] else 'soft'} selection",
        f"- {meta.get('normalization', 'patch frame: centre at the seed, unit radius')}",
        *_features_line(meta.get("model_config") or {}),
        *_refine_line(meta.get("model_config") or {}),
        f"- parameters: {meta['parameters']}; {meta['flops_per_patch'] / 1e6:.1f} MFLOP per patch "
        "(matmuls; the neighbour search's top-k or argmin, gathers and pools not counted)",
        "- pipeline figures (val and test splits, beside the baselines): `docs/results.md`",
        f"- ONNX opset {meta['opset']}; parity vs torch (max abs, patch frame): "
        + ", ".join(f"{k} {v:.2e}" for k, v in meta["parity_max_abs"].items()),
        f"- trained from commit `{summary['commit']}` with "
        "`python -m training train --config "
        f"{summary.get('config_file') or 'training/configs/' + cfg['run']['name'] + '.toml'}`",
        f"- steps: {summary['steps']} (batch {cfg['run']['batch_size']}), training wall time "
        f"{summary['train_seconds'] / 60:.1f} min + {summary['prep_seconds']:.0f} s data prep, "
        f"{summary['device']}, {summary['threads']} thread(s)",
        "",
        *cpu_section(card.with_suffix(".onnx").name),
        "## Data",
        "",
        *(
            ["- synthetic shapes made in code (smoke run), not the shared data"]
            if cfg["data"].get("synthetic")
            else []
        ),
        f"- train: the {len(summary['train_meshes'])} `train` meshes of the shared data manifest "
        f"(split hash `{split_digest(data_dir, 'train')}`), {summary['train_patches']} patches",
        f"- val: the {len(summary['val_meshes'])} `val` meshes (split hash "
        f"`{split_digest(data_dir, 'val')}`), {summary['val_patches']} patches, "
        f"{cfg['data']['val_noise']:g} noise, fixed seed",
        f"- each mesh: unit sphere, {cfg['data']['points_per_mesh']} random surface samples, "
        f"{_patching(cfg['data'])}, {cfg['data']['n']} random "
        f"points per cell; input noise σ ~ U[0, {cfg['data']['noise_max']:g}] of the radius, "
        "random rotation, targets clean"
        + (
            "; both then turned into the noisy patch's principal frame (normal along z), with a "
            "random turn about the normal and a random flip of it"
            if cfg["model"].get("canonical")
            else ""
        ),
        *(
            [
                f"- also {cfg['data']['scan_patches_per_mesh']} scan-like patches per train mesh "
                "(`pcsnet.scanner`, ray noise σ ~ U[0.1, 1] × "
                f"{cfg['data'].get('scan_noise_max', 0.015):g} per mesh; cells of the scan at "
                "the same scale; targets the mesh's clean samples of the cell where the scan saw "
                "it), drawn into the batches with the others"
            ]
            if cfg["data"].get("scan_patches_per_mesh")
            else []
        ),
        *_loss_line(cfg),
        *_fine_tune(summary, cfg),
        "",
        "## Final losses and validation (patch level, last epoch)",
        "",
        "| quantity | value |",
        "|---|---|",
    ]
    for k in ("loss", "l_r", "l_sp", "l_rep", "l_uni"):
        if k in final:
            lines.append(f"| train {k} | {final[k]:.4e} |")
    for k in ("chamfer", "p2f", "spacing_cv"):
        lines.append(
            f"| val {k}: soft S / hard argmax / FPS of the noisy patch | {final['val_' + k]:.4e} / "
            f"{final['val_hard_' + k]:.4e} / {ref.get(k, float('nan')):.4e} |"
        )
    lines += [
        "",
        "Chamfer: squared, symmetric, unit-sphere frame of the mesh; p2f: mean distance of the "
        "output to the GT mesh; spacing_cv: std/mean of the nearest-neighbour spacing inside "
        "each output patch.",
        "",
        "## Training log (per epoch)",
        "",
        "| epoch | step | min | t | loss | val chamfer | val p2f | val cv | hard p2f | hard cv |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['epoch']} | {r['step']} | {float(r['seconds']) / 60:.1f} "
            f"| {float(r['temperature']):.2f} "
            f"| {float(r['loss']):.3e} | {float(r['val_chamfer']):.3e} | {float(r['val_p2f']):.4f} "
            f"| {float(r['val_spacing_cv']):.3f} | {float(r['val_hard_p2f']):.4f} "
            f"| {float(r['val_hard_spacing_cv']):.3f} |"
        )
    lines += ["", "## Configuration", "", "```json", json.dumps(cfg, indent=1), "```", ""]
    text = "\n".join(lines)
    card.write_text(text)
    return text


def _patching(data: dict) -> str:
    """How the training patches were cut, in words."""
    k = data["patches_per_mesh"]
    if data.get("patching") != "adaptive":
        return f"{k} FPS seeds + Voronoi cells"
    scale = data.get("saliency_points") or "all"
    return (
        f"~{k} seeds by saliency-weighted Poisson disk + weighted Voronoi cells (ŝ: Eq. 14-15 "
        f"on {scale} points of the clean cloud)"
    )


def _loss_line(cfg: dict) -> list[str]:
    """The card line of the loss when it is more than the paper's."""
    loss = cfg.get("loss", {})
    if not loss.get("gamma"):
        return []
    term = "(h − d)²" if loss.get("uni_two_sided") else "max(0, h − d)²"
    return [
        f"- loss: α·L_r + L_sp + β·L_rep + γ·L_uni with α = {loss.get('alpha')}, "
        f"β = {loss.get('beta')}, γ = {loss['gamma']}; L_uni = mean over Q' of {term}, "
        f"d the nearest-neighbour distance, h = {loss.get('uni_scale', 1.0)} × the FPS spacing of "
        "the clean patch"
    ]


def _features_line(model_cfg: dict) -> list[str]:
    """The card line of the feature extractor's neighbourhoods and edge layers."""
    if not model_cfg:
        return []
    k = model_cfg.get("k")
    if model_cfg.get("knn", "exact") == "strata":
        hood = f"the nearest point of each of {k} strided strata of the patch (`knn = strata`)"
    else:
        hood = f"the {k} nearest points"
    layers = (
        "pooled EdgeConv layers (`edge = pooled`, `training/model.py` PooledEdgeBlock)"
        if model_cfg.get("edge", "dense") == "pooled"
        else "MPU-style dense edge layers (`training/model.py` DenseEdgeBlock)"
    )
    search = "one search per extractor" if model_cfg.get("share_knn") else "one search per block"
    blocks = model_cfg.get("blocks")
    return [
        f"- features: {blocks} block{'' if blocks == 1 else 's'} of {model_cfg.get('layers')} "
        f"{layers} on a {model_cfg.get('base')}-channel stem, growth {model_cfg.get('growth')}, "
        f"score head of width {model_cfg.get('head')}; neighbourhoods in feature space: "
        f"{hood}, {search}"
    ]


def _refine_line(model_cfg: dict) -> list[str]:
    """The card line of the neighbour-aware refinement steps, when the model has them."""
    steps = model_cfg.get("refine", 0)
    if not steps:
        return []
    from pcsnet.pipeline import REFINE_MIN_PATCHES
    from training.model import (
        REFINE_GATE,
        REFINE_INPUT_SCALES,
        REFINE_NORMAL_SCALE,
        REFINE_SCALES,
    )

    widths = "/".join(f"{w:g}" for w in REFINE_SCALES)
    extra = ""
    if model_cfg.get("refine_inputs"):
        near = "/".join(f"{w:g}" for w in REFINE_INPUT_SCALES)
        extra += f", and the same of the input points at widths {near}"
    if model_cfg.get("refine_tangent"):
        extra += "; moves in the patch plane only"
    if model_cfg.get("refine_surface"):
        extra += (
            "; moves held to the local tangent plane of the input points (normal from their "
            f"covariance at width {REFINE_NORMAL_SCALE:g})"
        )
    if model_cfg.get("refine_gate"):
        lo, hi = REFINE_GATE
        extra += f", gated off where they spread in one direction (λ2/λ3 from {lo:g} to {hi:g})"
    if model_cfg.get("refine_surface") and model_cfg.get("refine_frame") == "once":
        extra += "; normal and gate estimated once, at Q' before the steps"
    if model_cfg.get("refine_follow"):
        extra += ", each moved point kept at its height above that surface"
    return [
        f"- output: Q' = R' + offsets (paper Eq. 8), then {steps} neighbour-aware refinement "
        "steps (`training/model.py` RefineStep, our addition: Gaussian-weighted neighbour "
        f"count and mean shift of the other outputs at widths {widths}{extra}; MLP width "
        f"{model_cfg.get('refine_width')}). The pipeline uses them when a cloud is cut into "
        f"at least {REFINE_MIN_PATCHES} patches and Q' before them below (`refine` setting)"
    ]


def _fine_tune(summary: dict, cfg: dict) -> list[str]:
    """The card line of a fine-tune: where its weights started, at which temperature."""
    init = summary.get("init_from")
    if not init:
        return []
    loss = cfg.get("loss", {})
    only = cfg["run"].get("train_only")
    return [
        f"- fine-tuned from `{cfg['run'].get('init_from')}` (its step {init.get('step')}, "
        f"run `{init.get('run')}`), "
        + (f"training only the parameters `{only}*`, " if only else "")
        + f"T-Softmax from t = {cfg['run'].get('t_start', 1.0)}; loss: "
        + (
            "the one above"  # with a uniformity term the loss line states it whole
            if loss.get("gamma")
            else (
                (
                    "L_s (Eq. 13, saliency-weighted L_sp"
                    + (
                        f", weights ∝ ŝ^{loss['saliency_power']:g}"
                        if loss.get("saliency_power", 1.0) != 1.0
                        else ""
                    )
                    + ")"
                )
                if loss.get("saliency_weighted")
                else "L_sp"
            )
            + f", α = {loss.get('alpha')}, β = {loss.get('beta')}"
        )
    ]


VARIANCE_FILE = Path(__file__).resolve().parents[1] / "docs" / "bench-cpu-variance.json"


def cpu_section(model_name: str, variance_file: Path = VARIANCE_FILE) -> list[str]:
    """The card's "Across CPUs" section: what may differ between machines, and the figures of
    ``bench/cpu_variance.py`` (``docs/bench-cpu-variance.json``) when they were measured for
    the model file ``model_name``."""
    lines = [
        "## Across CPUs",
        "",
        "- Same machine, same model, same settings (seed, threads) → the same output bytes. "
        "Across CPUs the float32 kernels of onnxruntime (and torch) round differently; "
        "continuous parts of the network then agree to about 1e-5 of the patch radius, but "
        "the neighbour search in feature space (argmin per stratum, or top-k) can break a "
        "near-tie the other way, which moves a few outputs of that patch by up to about "
        "3e-3 of the patch radius. The parity check of the export and the tests accepts "
        "such a differing choice only where the two candidates are within 1e-6 of the "
        "row's distance scale (`model_export/parity.py`).",
    ]
    v = json.loads(variance_file.read_text()) if variance_file.is_file() else {}
    if v.get("model") != model_name:
        return [*lines, ""]
    t = v["torch"]
    for cap in ("default", "avx2"):
        r = t[cap]
        lines.append(
            f"- torch with `ATEN_CPU_CAPABILITY={cap}` against onnxruntime, {r['patches']} "
            f"patches in the model's frame: {r['tie_flips']} differing neighbour choices on "
            f"{r['patches_with_ties']} patches (largest gap {r['max_tie_gap']:.1e} of the "
            f"scale{': exact ties' if r['max_tie_gap'] < 1e-12 else ''}), outputs within "
            f"{max(r['own_max_abs'], r['flipped_max_abs']):.1e}"
        )
        seed = r.get("seed_frame_input")
        if seed:
            lines.append(
                f"  - the same patches fed unturned: {seed['tie_flips']} near-tie flips "
                f"(gap {seed['max_tie_gap']:.1e}) on {seed['patches_with_ties']} patches move "
                f"outputs by {seed['flipped_max_abs']:.1e}; elsewhere within "
                f"{seed['own_max_abs']:.1e}"
            )
    lines.append(
        f"- torch default against avx2 kernels: outputs within "
        f"{t['default_vs_avx2']['max_abs']:.1e}"
    )
    o = v["onnxruntime"]
    lines.append(
        "- onnxruntime end to end (the example scan, 37,600 → 3,760): two runs with the same "
        f"settings give {'the same' if o['same_settings_same_bytes'] else 'different'} bytes; "
        + "; ".join(
            f"{name.split(' vs ')[0]}: "
            + ("the same bytes" if r["same_bytes"] else f"{r['moved']} points moved")
            for name, r in o.items()
            if isinstance(r, dict)
        )
    )
    return [*lines, ""]
