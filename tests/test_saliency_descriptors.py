"""The saliency network on absolute-scale descriptors: the descriptors, a smoke training run,
its export and prediction, and the shipped model."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pcsnet import adaptive
from pcsnet.errors import ModelError
from pcsnet.saliency import (
    DESCRIPTOR_COUNT,
    DESCRIPTOR_SPEC,
    coarse_saliency,
    descriptors,
    spearman,
)
from pcsnet.sampling import sample_surface, unit_sphere_frame

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def _cube(n: int = 20000, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    pts = sample_surface(mesh.vertices, mesh.faces, n, seed=seed)[0]
    pts = pts + np.random.default_rng(seed + 1).normal(0.0, noise, pts.shape)
    return unit_sphere_frame(pts).forward(pts)


def _edge_distance(unit: np.ndarray) -> np.ndarray:
    """Distance of the points of a cube centred at the origin to its nearest edge."""
    a = np.abs(unit)
    half = float(np.median(a.max(axis=1)))
    face_axis = np.argmax(a, axis=1)
    inplane = np.where(np.arange(3)[None, :] == face_axis[:, None], -np.inf, a)
    return half - inplane.max(axis=1)


def test_descriptors_shape_determinism_and_rotation_invariance():
    unit = _cube(noise=0.005)
    x, q = descriptors(unit, seed=3)
    assert x.shape == (5000, DESCRIPTOR_COUNT) and x.dtype == np.float32
    assert q.dtype == np.int64 and np.all(np.diff(q) > 0) and q.max() < len(unit)
    assert np.isfinite(x).all()
    again, q2 = descriptors(unit, seed=3)
    np.testing.assert_array_equal(x, again)
    np.testing.assert_array_equal(q, q2)
    assert not np.array_equal(descriptors(unit, seed=4)[1], q)
    # a rotation about the origin changes no length and no eigenvalue
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(0).random(3))
    turned, q3 = descriptors(unit @ rot[:3, :3].T, seed=3)
    np.testing.assert_array_equal(q, q3)
    np.testing.assert_allclose(turned, x, rtol=1e-3, atol=2e-3)


def test_descriptors_see_edges_and_noise():
    unit = _cube()
    x, q = descriptors(unit, seed=0)
    near = _edge_distance(unit[q])
    # surface variation at the middle scale (column 6 + 5): high at edges, ~0 inside faces
    variation = x[:, 11]
    assert np.median(variation[near < 0.02]) > 20 * np.median(variation[near > 0.2]) + 1e-6
    # noise raises the thinnest eigenvalue of the smallest scale inside the faces
    noisy, qn = descriptors(_cube(noise=0.01), seed=0)
    flat, flat_noisy = near > 0.2, _edge_distance(_cube(noise=0.01)[qn]) > 0.2
    assert np.median(noisy[flat_noisy, 0]) > np.median(x[flat, 0]) + 3.0


def test_descriptors_of_small_clouds_and_refusals():
    unit = _cube(200)
    x, q = descriptors(unit, seed=0)
    assert x.shape == (200, DESCRIPTOR_COUNT) and np.isfinite(x).all()
    assert descriptors(unit[:9], seed=0)[0].shape == (9, DESCRIPTOR_COUNT)
    with pytest.raises(ValueError, match="more than 8 points"):
        descriptors(unit[:8], seed=0)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        descriptors(unit[:, :2], seed=0)


# --- smoke training, export, prediction ------------------------------------------------------


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """(onnx path, checkpoint, export metadata, training summary) of the smoke config."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from model_export.saliency_descriptors_export import export_descriptor_saliency
    from training.saliency_descriptors import load_descriptor_config, train_descriptor_saliency

    tmp = tmp_path_factory.mktemp("sal_desc")
    cfg = load_descriptor_config(ROOT / "training/configs/smoke_saliency_descriptors.toml")
    cfg.run.out_dir = str(tmp / "ck")
    cfg.run.cache_dir = str(tmp / "cache")
    summary = train_descriptor_saliency(cfg, quiet=True)
    ckpt = tmp / "ck" / cfg.run.name / "last.pt"
    out = tmp / "saliency.onnx"
    return out, ckpt, export_descriptor_saliency(ckpt, out), summary


def test_smoke_training_logs_validates_and_resumes(smoke):
    from training.saliency_descriptors import load_descriptor_config, train_descriptor_saliency

    _, ckpt, _, summary = smoke
    lines = (ckpt.parent / "log.csv").read_text().splitlines()
    assert len(lines) == 3 and "val_spearman" in lines[0]
    assert summary["steps"] == 40 and summary["kind"] == "saliency-descriptors"
    assert -1.0 <= summary["final"]["val_spearman"] <= 1.0
    assert len(summary["val_spearman_per_mesh"]) == 3
    assert summary["target"]["s_ref"] > 0 and summary["descriptors"] == DESCRIPTOR_SPEC
    # a resume past the end changes nothing; more steps continue from the checkpoint
    cfg = load_descriptor_config(ROOT / "training/configs/smoke_saliency_descriptors.toml")
    cfg.run.out_dir = str(ckpt.parent.parent)
    cfg.run.cache_dir = str(ckpt.parent.parent.parent / "cache")
    again = train_descriptor_saliency(cfg, resume=True, quiet=True)
    assert again["steps"] == 40 and again["final"] == summary["final"]
    cfg.run.steps = 41
    with pytest.raises(ValueError, match="another config"):
        train_descriptor_saliency(cfg, resume=True, quiet=True)


def test_export_parity_dynamic_batch_and_metadata(smoke):
    import onnx
    import onnxruntime as ort
    import torch

    from model_export.saliency_descriptors_export import (
        load_descriptor_checkpoint,
        torus_descriptors,
    )

    out, ckpt, meta, summary = smoke
    assert max(meta["parity_max_abs"].values()) <= 1e-4
    net, _ = load_descriptor_checkpoint(ckpt)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = torus_descriptors(seed=1)
    for b in (1, 7, len(x)):
        got = sess.run(None, {"descriptors": x[:b]})[0]
        with torch.no_grad():
            want = net(torch.from_numpy(x[:b])).numpy()
        assert got.shape == (b,)
        np.testing.assert_allclose(got, want, atol=1e-5)
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["kind"] == "saliency" and props["input"] == "descriptors"
    assert json.loads(props["descriptors"]) == DESCRIPTOR_SPEC
    assert json.loads(props["s_ref"]) == pytest.approx(summary["target"]["s_ref"])


def test_prediction_through_adaptive_mode(smoke):
    out = smoke[0]
    unit = _cube(6000, noise=0.005)
    s = adaptive.predict_saliency(unit, out, seed=0, threads=1)
    assert s.shape == (len(unit),) and s.dtype == np.float64
    assert np.isfinite(s).all() and s.min() >= 0.0
    np.testing.assert_array_equal(s, adaptive.predict_saliency(unit, out, seed=0, threads=1))
    assert adaptive.predict_saliency(unit[:100], out, seed=0).shape == (100,)
    idx, _ = adaptive.adaptive_seeds(unit, s, 30, seed=0)
    assert abs(len(idx) - 30) <= 2


def test_a_model_on_other_descriptors_is_refused(smoke, tmp_path):
    import onnx

    model = onnx.load(str(smoke[0]))
    for p in model.metadata_props:
        if p.key == "descriptors":
            p.value = json.dumps({**DESCRIPTOR_SPEC, "version": 0})
    bad = tmp_path / "other.onnx"
    onnx.save(model, str(bad))
    with pytest.raises(ModelError, match="other descriptors"):
        adaptive.predict_saliency(_cube(500), bad, seed=0)


def test_the_wrong_checkpoint_kind_is_refused(tmp_path):
    pytest.importorskip("torch")
    import torch

    from model_export.saliency_descriptors_export import main

    ck = tmp_path / "x.pt"
    torch.save({"model": {}, "kind": "saliency", "format": 3}, ck)
    assert main(["--checkpoint", str(ck), "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


# --- the shipped model -----------------------------------------------------------------------


def test_the_shipped_network_ranks_cube_edges_above_faces():
    model = adaptive.load_saliency_model(None, threads=1)
    assert model.meta["input"] == "descriptors"
    unit = _cube(60000, noise=0.005)
    s = model.predict(unit, seed=0)
    near = _edge_distance(unit)
    assert np.median(s[near < 0.03]) > 3.0 * np.median(s[near > 0.2])


def test_the_shipped_card_names_the_shipped_file():
    import hashlib

    card = (ROOT / "models/pcsnet-saliency.md").read_text()
    onnx_bytes = (ROOT / "models/pcsnet-saliency.onnx").read_bytes()
    assert hashlib.sha256(onnx_bytes).hexdigest() in card
    assert "saliency-descriptors --config training/configs/saliency-descriptors.toml" in card


@pytest.mark.skipif(not (DATA / "manifest.csv").is_file(), reason="shared data absent")
def test_the_shipped_network_beats_the_geometric_saliency_on_a_val_mesh():
    from pcsnet.bench import manifest_meshes
    from pcsnet.io import read_mesh

    f = manifest_meshes(DATA, "val")[5]
    v, fc = read_mesh(f)
    v = unit_sphere_frame(v).forward(v)
    clean, _ = sample_surface(v, fc, 150_000, seed=5)
    noisy = clean + np.random.default_rng(1005).normal(0.0, 0.01, clean.shape)
    unit = unit_sphere_frame(noisy).forward(noisy)
    truth = coarse_saliency(clean, 5000, seed=5)
    net = spearman(adaptive.predict_saliency(unit, None, seed=0, threads=1), truth)
    geometric = spearman(coarse_saliency(noisy, 5000, seed=0), truth)
    assert net > 0.6 and net > geometric + 0.1


def test_adaptive_mode_runs_on_the_shipped_saliency_network():
    from pcsnet.pipeline import SimplifyParams, simplify

    cloud = _cube(12000, noise=0.003) * 2.0 + 0.5
    params = SimplifyParams(points=900, mode="adaptive", saliency="network", threads=1)
    r = simplify(cloud, params)
    assert r.points.shape == (900, 3) and len(np.unique(r.points, axis=0)) == 900
    assert r.meta["saliency"]["source"] == "network" and r.meta["saliency"]["mean"] > 0
    geo = simplify(cloud, SimplifyParams(points=900, mode="adaptive", threads=1))
    assert geo.meta["saliency"]["source"] == "geometric"
    assert not np.array_equal(r.points, geo.points)
