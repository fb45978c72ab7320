"""training.checkpoint: the format version, the migrations from older versions, and the
shipped weights read through them."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from training.checkpoint import (  # noqa: E402
    FORMAT,
    V0_LEFT_OUT,
    migrate,
    read_checkpoint,
    run_identity,
    save_checkpoint,
)
from training.model import ModelConfig, PCSNet  # noqa: E402
from training.saliency_train import HeadConfig, SaliencyConfig  # noqa: E402
from training.train import Config, load_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "models").glob("*.pt"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_weights_read_at_the_current_format(path):
    state = read_checkpoint(path)
    assert state["format"] == FORMAT
    if state.get("kind") == "saliency-descriptors":
        from model_export.saliency_descriptors_export import load_descriptor_checkpoint
        from pcsnet.saliency import DESCRIPTOR_SPEC

        assert set(state["config"]) == {"run", "data", "model"}
        assert state["descriptors"] == DESCRIPTOR_SPEC
        load_descriptor_checkpoint(path)  # strict: the sizes are the weights'
        return
    cfg = ModelConfig(**state["model_config"])
    assert asdict(cfg) == state["model_config"]  # every field written out
    if state.get("kind") == "saliency":
        assert set(state["config"]) == {"run", "model", "data", "head"}
        assert set(state["head"]) == set(asdict(HeadConfig()))
    else:
        assert set(state["config"]) == {"run", "model", "data", "loss"}
        assert state["config"]["model"] == state["model_config"]
        PCSNet(cfg).load_state_dict(state["model"])  # strict: the sizes are the weights'


def test_shipped_checkpoints_read_as_the_configs_that_made_them():
    """A version-0 config, migrated, equals the current config read from its TOML file, as
    a resume compares them."""
    for toml, weights in (
        ("uniform", "pcsnet-uniform-v1"),
        ("uniform-base", "pcsnet-uniform-slim-base"),
        ("uniform-refine", "pcsnet-uniform"),
    ):
        state = read_checkpoint(ROOT / "models" / f"{weights}.pt")
        wanted = load_config(ROOT / f"training/configs/{toml}.toml").to_dict()
        assert run_identity(state["config"]) == run_identity(wanted)


def test_run_identity_ignores_where_the_data_sits_and_nothing_else():
    cfg = load_config(ROOT / "training/configs/uniform.toml").to_dict()
    moved = {**cfg, "data": {**cfg["data"], "data_dir": "/elsewhere/shared/data"}}
    other = {**cfg, "data": {**cfg["data"], "n": cfg["data"]["n"] + 1}}
    assert run_identity(moved) == run_identity(cfg)
    assert run_identity(other) != run_identity(cfg)


def test_version_0_fields_left_out_are_written_out():
    state = {
        "model": {},
        "model_config": {"n": 64, "m": 16, "knn": "strata", "k": 8},
        "config": {
            "run": {"name": "x", "t_start": 0.1},
            "model": {"n": 64},
            "data": {"n": 64},
            "loss": {"alpha": 0.1, "gamma": 2.0},
        },
    }
    out = migrate(state)
    assert out["format"] == FORMAT
    assert out["model_config"] == {
        **V0_LEFT_OUT["model"],
        "n": 64,
        "m": 16,
        "knn": "strata",
        "k": 8,
    }
    assert out["config"]["run"] == {"init_from": "", "t_start": 0.1, "train_only": "", "name": "x"}
    assert out["config"]["loss"]["gamma"] == 2.0 and out["config"]["loss"]["uni_two_sided"] is False
    assert out["config"]["data"]["patching"] == "fps" and "head" not in out["config"]
    saliency = migrate({"kind": "saliency", "head": {"widths": [0.5]}, "config": {"run": {}}})
    want = {"context": False, "widths": [0.5], "features": True, "scale": False}
    assert saliency["head"] == want
    assert saliency["config"]["head"] == asdict(HeadConfig())


def test_version_2_saliency_heads_get_no_scale_input_and_targets_one_draw():
    head = {"context": True, "widths": [0.5], "features": False}
    config = {"head": dict(head), "data": {"saliency_points": 5000}}
    state = {"format": 2, "kind": "saliency", "head": dict(head), "config": config}
    out = migrate(state)
    assert out["head"] == out["config"]["head"] == {**head, "scale": False}
    assert out["config"]["data"] == {"saliency_points": 5000, "saliency_draws": 1}
    assert "head" not in migrate({"format": 2, "model_config": {"n": 64}})


def test_version_3_patch_runs_get_the_saliency_power_of_eq_13_and_no_scan_patches():
    loss = {"alpha": 0.01, "saliency_weighted": True}
    out = migrate({"format": 3, "config": {"loss": dict(loss)}})
    assert out["config"]["loss"] == {**loss, "saliency_power": 1.0}
    kept = migrate({"format": 3, "config": {"loss": {**loss, "saliency_power": 2.0}}})
    assert kept["config"]["loss"]["saliency_power"] == 2.0
    saliency_run = migrate({"format": 3, "kind": "saliency", "config": {"loss": dict(loss)}})
    assert saliency_run["config"]["loss"] == loss
    data = migrate({"format": 3, "config": {"data": {"n": 512}}})["config"]["data"]
    assert data == {"n": 512, "scan_patches_per_mesh": 0, "scan_noise_max": 0.015}


def test_version_1_loses_the_unused_saliency_head():
    state = {"format": 1, "model_config": {"n": 64, "saliency_head": False}}
    state["config"] = {"model": {"n": 64, "saliency_head": False}}
    out = migrate(state)
    assert out["model_config"] == {"n": 64} and out["config"]["model"] == {"n": 64}
    with pytest.raises(ValueError, match="saliency head"):
        migrate({"format": 1, "model_config": {"n": 64, "saliency_head": True}})


def test_the_current_format_reads_back_as_written(tmp_path):
    for cfg in (Config(), SaliencyConfig()):
        state = {"model": {}, "model_config": asdict(cfg.model), "config": cfg.to_dict()}
        save_checkpoint(tmp_path / "ck.pt", state)
        back = read_checkpoint(tmp_path / "ck.pt")
        assert back == {**state, "format": FORMAT}
    with pytest.raises(ValueError, match="newer"):
        migrate({"format": FORMAT + 1})
