"""Checkpoints on disk: a dict written by ``torch.save`` (``model``: the state dict,
``model_config``, ``config`` and, for a training checkpoint, the optimizer, step, RNG
states...), with ``format``, the version of that layout.

:func:`save_checkpoint` writes the current :data:`FORMAT`; :func:`read_checkpoint` brings an
older one up to it through :func:`migrate`, one explicit step per version, so the rest of
the code reads one layout only.

Versions:

- 0 (no ``format`` entry): the configs leave out the fields added after the first uniform
  model (:data:`V0_LEFT_OUT`) wherever they held their default then.
- 1: every field of every config section is written.
- 2: the model config has no ``saliency_head`` (a saliency regressor on the PCS-Net
  features that no model used; the saliency network is its own model,
  :class:`training.saliency_train.SaliencyNet`).
- 3: the saliency head has ``scale`` (the patch radius as an input), False before; the data
  config has ``saliency_draws`` (subsamples the coarse ŝ target is averaged over), 1 before.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable
from pathlib import Path

import torch

FORMAT = 4

# What a version-0 checkpoint left out of each config section, and the value it meant
V0_LEFT_OUT: dict[str, dict] = {
    "run": {"init_from": "", "t_start": 1.0, "train_only": ""},
    "model": {
        "canonical": False,
        "share_knn": False,
        "edge": "dense",
        "knn": "exact",
        "refine": 0,
        "refine_width": 128,
        "refine_tangent": False,
        "refine_inputs": False,
        "refine_surface": False,
        "refine_gate": False,
        "refine_follow": False,
        "refine_frame": "step",
    },
    "data": {"patching": "fps", "saliency_points": 0},
    "loss": {"gamma": 0.0, "uni_scale": 1.0, "uni_two_sided": False},
    "head": {"context": False, "widths": [], "features": True},
}


def _v0_to_v1(state: dict) -> dict:
    """Write out the fields version 0 left out (:data:`V0_LEFT_OUT`): in ``model_config``,
    in the saliency ``head``, and in each section of ``config`` (a saliency run's config
    without ``head`` had the default head)."""

    def full(section: str, values: dict) -> dict:
        return {**copy.deepcopy(V0_LEFT_OUT[section]), **values}

    if state.get("model_config") is not None:
        state["model_config"] = full("model", state["model_config"])
    if state.get("head") is not None:
        state["head"] = full("head", state["head"])
    config = state.get("config")
    if config:
        if state.get("kind") == "saliency":
            config.setdefault("head", {})
        state["config"] = {
            k: full(k, v) if k in V0_LEFT_OUT and isinstance(v, dict) else v
            for k, v in config.items()
        }
    return state


def _v1_to_v2(state: dict) -> dict:
    """Drop ``saliency_head`` from the model config (in ``model_config`` and in ``config``'s
    model section); ValueError for a model that has the head, which this code no longer
    builds."""
    config = state.get("config") or {}
    for model_cfg in (state.get("model_config"), config.get("model")):
        if model_cfg is not None and model_cfg.pop("saliency_head", False):
            raise ValueError("checkpoint has a saliency head (model.saliency_head): not built now")
    return state


def _v2_to_v3(state: dict) -> dict:
    """Write ``scale = False`` into a saliency checkpoint's head (in ``head`` and in
    ``config``'s head section): the heads written before it had no scale input; and
    ``saliency_draws = 1`` into ``config``'s data section: one subsample before."""
    data = (state.get("config") or {}).get("data")
    if data is not None:
        data.setdefault("saliency_draws", 1)
    if state.get("kind") == "saliency":
        for head in (state.get("head"), (state.get("config") or {}).get("head")):
            if head is not None:
                head.setdefault("scale", False)
    return state


def _v3_to_v4(state: dict) -> dict:
    """Write into a patch network run's config what it meant before these fields existed:
    ``saliency_power = 1.0`` in the loss section (the weights of L_s were ŝ itself) and no
    scan-like patches in the data section (``scan_patches_per_mesh = 0``, the default
    ``scan_noise_max``)."""
    config = state.get("config") or {}
    if str(state.get("kind", "")).startswith("saliency"):
        return state
    if config.get("loss") is not None:
        config["loss"].setdefault("saliency_power", 1.0)
    if config.get("data") is not None:
        config["data"].setdefault("scan_patches_per_mesh", 0)
        config["data"].setdefault("scan_noise_max", 0.015)
    return state


# MIGRATIONS[v] brings a version-v checkpoint to version v + 1
MIGRATIONS: list[Callable[[dict], dict]] = [_v0_to_v1, _v1_to_v2, _v2_to_v3, _v3_to_v4]
assert len(MIGRATIONS) == FORMAT


def migrate(state: dict) -> dict:
    """``state`` (a checkpoint dict of any version, changed in place) at :data:`FORMAT`.
    ValueError for a checkpoint newer than this code."""
    version = int(state.get("format", 0))
    if version > FORMAT:
        raise ValueError(
            f"checkpoint format {version} is newer than this code reads ({FORMAT}): update it"
        )
    for step in MIGRATIONS[version:]:
        state = step(state)
    state["format"] = FORMAT
    return state


def run_identity(config: dict) -> dict:
    """``config`` without the fields that say where things are rather than what the run is
    (``data.data_dir``: the same data may sit under another checkout; the cache key holds
    a hash of the split's files). Two configs with equal identities make the same run, so
    a resume and a card check compare these."""
    data = {k: v for k, v in config.get("data", {}).items() if k != "data_dir"}
    return {**config, "data": data}


def read_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    """The checkpoint at ``path``, migrated to :data:`FORMAT`, tensors on ``device``."""
    return migrate(torch.load(path, map_location=device, weights_only=False))


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write ``state`` at :data:`FORMAT` to ``path`` atomically (a sibling, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({**state, "format": FORMAT}, tmp)
    os.replace(tmp, path)
