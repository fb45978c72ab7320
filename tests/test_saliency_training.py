"""The saliency network's head: rotation-invariant patch and local features, configs that
name them, a head that learns a patch-level target, and training that resumes exactly."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training.checkpoint import FORMAT  # noqa: E402
from training.data import random_rotations  # noqa: E402
from training.model import ModelConfig  # noqa: E402
from training.saliency_train import (  # noqa: E402
    HeadConfig,
    SaliencyNet,
    invariants,
    load_saliency_config,
    patch_covariance,
    train_saliency,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ModelConfig(n=64, k=8, base=8, growth=4, layers=2, blocks=1, compress=8)


def test_invariants_are_the_characteristic_coefficients_and_rotation_free():
    rot = torch.from_numpy(random_rotations(4, np.random.default_rng(0)))
    cov = rot @ torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)) @ rot.transpose(1, 2)
    got = invariants(cov)
    want = torch.log(torch.tensor([6.0, 11.0, 6.0], dtype=torch.float64)).expand(4, 3)
    torch.testing.assert_close(got, want)
    pts = torch.randn(2, 100, 3, dtype=torch.float64) * torch.tensor([1.0, 0.5, 0.1])
    turned = pts @ rot[:2].transpose(1, 2)
    torch.testing.assert_close(
        invariants(patch_covariance(turned)), invariants(patch_covariance(pts))
    )


def test_context_head_sees_the_whole_patch():
    torch.manual_seed(0)
    x = torch.rand(1, TINY.n, 3)
    far = x.clone()
    far[0, -1] += 5.0  # one point moved far away from point 0
    for kw in ({"context": True}, {"widths": (0.3,)}):
        net = SaliencyNet(TINY, **kw).eval()
        with torch.no_grad():
            assert not torch.allclose(net(x)[0, 0], net(far)[0, 0])
    plain = SaliencyNet(TINY)
    wide = SaliencyNet(TINY, context=True, widths=(0.25, 0.5))
    c = plain.f.out_channels
    assert plain.saliency[0].in_features == c
    assert wide.saliency[0].in_features == c + 2 * c + 3 + 6
    bare = SaliencyNet(TINY, context=True, widths=(0.25, 0.5), features=False)
    assert bare.f is None and bare.saliency[0].in_features == 3 + 6
    with pytest.raises(ValueError, match="without f"):
        SaliencyNet(TINY, features=False)


def test_scale_head_sees_the_patch_radius():
    torch.manual_seed(0)
    net = SaliencyNet(TINY, context=True, features=False, scale=True).eval()
    assert net.saliency[0].in_features == 3 + 1
    x = torch.rand(3, TINY.n, 3)
    with torch.no_grad():
        small, large = net(x, torch.full((3,), 0.05)), net(x, torch.full((3,), 0.2))
        mixed = net(x, torch.tensor([0.05, 0.2, 0.05]))
    assert not torch.allclose(small, large)
    # each patch sees its own radius only
    torch.testing.assert_close(mixed[[0, 2]], small[[0, 2]])
    torch.testing.assert_close(mixed[1], large[1])
    with pytest.raises(ValueError, match="patch radii"):
        net(x)


def test_validator_ranks_within_each_mesh():
    from training.data import PatchSet
    from training.saliency_train import SaliencyConfig, SaliencyValidator

    rng = np.random.default_rng(0)
    val = PatchSet(
        clean=rng.normal(size=(4, 16, 3)).astype(np.float32),
        scale=np.full(4, 0.1, np.float32),
        center=np.zeros((4, 3), np.float32),
        mesh_id=np.array([0, 0, 1, 1], np.int32),
        saliency=rng.random((4, 16)).astype(np.float32),
        names=["a", "b"],
    )
    cfg = SaliencyConfig()
    cfg.data.saliency_points = 5000  # a coarse target: no patch-local reference to compute
    v = SaliencyValidator(cfg, val, 0.5)
    # every point of the second mesh ranked below the first: right within each mesh only
    m = v.score(v.truth + np.where(v.mesh_id == 0, 0.0, -10.0)[:, None])
    assert m["spearman_mesh"] == pytest.approx(1.0) and m["spearman"] < 0.9
    assert m["spearman_patch"] == pytest.approx(1.0)


def test_head_section_of_the_config(tmp_path):
    base = (ROOT / "training/configs/smoke_saliency.toml").read_text()
    plain = load_saliency_config(ROOT / "training/configs/smoke_saliency.toml")
    assert plain.head == HeadConfig() and plain.to_dict()["head"] == asdict(HeadConfig())
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(base + "\n[head]\ncontext = true\nwidths = [0.25, 0.5]\n")
    cfg = load_saliency_config(cfg_file)
    assert cfg.head.context and cfg.head.widths == [0.25, 0.5]
    want = {"context": True, "widths": [0.25, 0.5], "features": True, "scale": False}
    assert cfg.to_dict()["head"] == want
    cfg_file.write_text(base + "\n[head]\nwidths = [0.5]\nfeatures = false\n")
    bare = load_saliency_config(cfg_file)
    want = {"context": False, "widths": [0.5], "features": False, "scale": False}
    assert bare.to_dict()["head"] == want
    cfg_file.write_text(base + "\n[head]\nwide = true\n")
    with pytest.raises(ValueError, match="HeadConfig"):
        load_saliency_config(cfg_file)


def bent_patches(count: int, n: int, rng: np.random.Generator, noise: float):
    """Patches of z = c·(x² + y²) in the unit disk with noise; the target is c for all the
    points of a patch (a patch-level quantity, like the coarse ŝ)."""
    c = rng.uniform(0.0, 0.5, count)
    r, t = np.sqrt(rng.random((count, n))), rng.uniform(0, 2 * np.pi, (count, n))
    x, y = r * np.cos(t), r * np.sin(t)
    pts = np.stack([x, y, c[:, None] * (x**2 + y**2)], axis=-1)
    pts = pts + rng.normal(0.0, noise, pts.shape)
    pts = np.einsum("bij,bnj->bni", random_rotations(count, rng), pts)
    return torch.from_numpy(pts.astype(np.float32)), torch.from_numpy(
        np.repeat(c[:, None], n, axis=1).astype(np.float32)
    )


def test_context_head_learns_a_patch_level_target():
    from scipy.stats import spearmanr

    rng = np.random.default_rng(0)
    val_x, val_y = bent_patches(32, TINY.n, np.random.default_rng(99), 0.05)
    torch.manual_seed(0)
    for features in (True, False):
        net = SaliencyNet(TINY, context=True, widths=(0.5,), features=features)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(150):
            x, y = bent_patches(16, TINY.n, rng, 0.05)
            loss = ((net(x) - y) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred = net(val_x).mean(dim=1).numpy()
        assert spearmanr(pred, val_y[:, 0].numpy()).statistic > 0.8


def test_saliency_training_resumes_where_it_stopped(tmp_path, monkeypatch):
    pytest.importorskip("trimesh")
    import training.saliency_train as st

    def config(name: str):
        cfg = load_saliency_config(ROOT / "training/configs/smoke_saliency.toml")
        cfg.head = HeadConfig(context=True, widths=[0.5])
        cfg.run.name = name
        cfg.run.out_dir = str(tmp_path / "ck")
        cfg.run.cache_dir = str(tmp_path / "cache")
        cfg.run.checkpoint_minutes = 0.0  # a checkpoint after every step
        cfg.run.threads = 1
        return cfg

    whole = train_saliency(config("whole"), quiet=True)
    real_augment = st.augment
    calls = {"n": 0}

    def stop_at_fifth(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real_augment(*args, **kwargs)

    monkeypatch.setattr(st, "augment", stop_at_fifth)
    with pytest.raises(KeyboardInterrupt):
        train_saliency(config("cut"), quiet=True)
    state = torch.load(tmp_path / "ck/cut/last.pt", weights_only=False)
    assert state["step"] == 4 and state["format"] == FORMAT
    assert state["head"] == {"context": True, "widths": [0.5], "features": True, "scale": False}
    monkeypatch.setattr(st, "augment", real_augment)
    resumed = train_saliency(config("cut"), resume=True, quiet=True)
    a = torch.load(tmp_path / "ck/whole/last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "ck/cut/last.pt", weights_only=False)["model"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert resumed["steps"] == whole["steps"] == 6
    for key in ("val_mse", "val_spearman"):
        assert math.isclose(resumed["final"][key], whole["final"][key], rel_tol=1e-6)


def test_export_of_a_context_head_keeps_parity_and_records_it(tmp_path):
    pytest.importorskip("onnxruntime")
    import onnx
    import onnxruntime as ort

    from model_export.parity import tie_aware_parity
    from model_export.saliency_export import export_saliency, load_saliency_checkpoint

    torch.manual_seed(0)
    net = SaliencyNet(TINY, context=True, widths=(0.25, 0.5))
    head = {"context": True, "widths": [0.25, 0.5], "features": True}
    ckpt = tmp_path / "sal.pt"
    target = {"normalization": "log1p(s_hat / s_ref)", "s_ref": 1e-3, "saliency_k": 20}
    torch.save(
        {"model": net.state_dict(), "model_config": asdict(TINY), "head": head, "target": target},
        ckpt,
    )
    loaded, _ = load_saliency_checkpoint(ckpt)
    assert loaded.context and loaded.widths == (0.25, 0.5)
    meta = export_saliency(ckpt, tmp_path / "sal.onnx")
    # a head written before the scale input existed loads without it
    assert max(meta["parity_max_abs"].values()) <= 1e-4 and meta["head"] == {**head, "scale": False}
    x = (torch.rand(3, TINY.n, 3) * 2 - 1).numpy()
    sess = ort.InferenceSession(str(tmp_path / "sal.onnx"), providers=["CPUExecutionProvider"])
    assert sess.run(None, {"points": x})[0].shape == (3, TINY.n)
    # onnxruntime and torch may order a near-tie of the kNN differently: tie-aware parity
    onnx_model = onnx.load(str(tmp_path / "sal.onnx"))
    tie_aware_parity(lambda t: [loaded(t)], onnx_model, ["saliency"], x).check()
