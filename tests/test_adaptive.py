"""Adaptive mode: radius law, saliency-weighted seeds and cells, the saliency network's
export and prediction, and the adaptive training config."""

import hashlib
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pcsnet import adaptive
from pcsnet.errors import ModelError
from pcsnet.patches import voronoi_assign, voronoi_assign_weighted
from pcsnet.saliency import saliency
from pcsnet.sampling import sample_surface, unit_sphere_frame

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def box():
    """(20000, 3) area-uniform samples of a unit cube in its unit-sphere frame, their
    geometric saliency and the half side length."""
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    pts = sample_surface(mesh.vertices, mesh.faces, 20000, seed=0)[0]
    frame = unit_sphere_frame(pts)
    unit = frame.forward(pts)
    return unit, saliency(unit), 0.5 / frame.scale


def edge_distance(unit: np.ndarray, half: float) -> np.ndarray:
    """Distance of cube surface points to the nearest cube edge."""
    a = np.abs(unit)
    face_axis = np.argmax(a, axis=1)
    inplane = np.where(np.arange(3)[None, :] == face_axis[:, None], -np.inf, a)
    return half - inplane.max(axis=1)


def test_radius_factor_law():
    s = np.array([0.0, 0.25, 1.0, 4.0, 64.0])
    f = adaptive.radius_factor(s)
    rel = s / s.mean()
    want = np.clip(np.maximum(rel, 1e-300) ** -adaptive.RADIUS_GAMMA, *adaptive.RADIUS_CLIP)
    np.testing.assert_allclose(f, want)
    assert np.all(np.diff(f) <= 0) and f[0] == 2.0 and f[-1] == 0.5
    np.testing.assert_allclose(adaptive.radius_factor(1e-6 * s), f)  # only ŝ / mean ŝ counts
    np.testing.assert_array_equal(adaptive.radius_factor(np.zeros(4)), np.ones(4))
    with pytest.raises(ValueError, match="finite"):
        adaptive.radius_factor(np.array([1.0, np.nan]))


def test_adaptive_seeds_are_denser_near_box_edges(box):
    unit, sal, half = box
    idx, radii = adaptive.adaptive_seeds(unit, sal, 150, seed=0)
    near = edge_distance(unit, half) < 0.1
    # points are area-uniform, so seeds per point is seeds per unit area
    density_edge = near[idx].sum() / near.sum()
    density_face = (~near[idx]).sum() / (~near).sum()
    assert density_edge > 2.0 * density_face
    assert np.median(radii[near[idx]]) < np.median(radii[~near[idx]])
    # a constant saliency gives no preference (the same placement with uniform radii)
    flat_idx, flat_r = adaptive.adaptive_seeds(unit, np.ones(len(unit)), 150, seed=0)
    flat_edge = near[flat_idx].sum() / near.sum()
    flat_face = (~near[flat_idx]).sum() / (~near).sum()
    assert flat_edge < 1.5 * flat_face
    assert np.ptp(flat_r) < 1e-12


@pytest.mark.parametrize("k", [20, 150])
def test_adaptive_seed_count_close_to_k_and_deterministic(box, k):
    unit, sal, _ = box
    idx, radii = adaptive.adaptive_seeds(unit, sal, k, seed=3)
    assert idx.dtype == np.int64 and radii.dtype == np.float64
    assert idx.shape == radii.shape and abs(len(idx) - k) <= max(2, k // 50)
    assert len(np.unique(idx)) == len(idx) and idx.min() >= 0 and idx.max() < len(unit)
    # radii follow the law: r0 · radius_factor at the seeds, with one r0
    ratio = radii / adaptive.radius_factor(sal)[idx]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    # Poisson-disk property: no two seeds closer than the smaller of their radii
    p = unit[idx]
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    assert np.all(d >= np.minimum(radii[:, None], radii[None]) - 1e-12)
    again = adaptive.adaptive_seeds(unit, sal, k, seed=3)
    assert np.array_equal(idx, again[0]) and np.array_equal(radii, again[1])
    assert not np.array_equal(idx, adaptive.adaptive_seeds(unit, sal, k, seed=4)[0])


def test_adaptive_seeds_validate_inputs(box):
    unit, sal, _ = box
    with pytest.raises(ValueError, match="number of seeds"):
        adaptive.adaptive_seeds(unit, sal, 0, 0)
    with pytest.raises(ValueError, match="saliency must have shape"):
        adaptive.adaptive_seeds(unit, sal[:10], 5, 0)
    idx, radii = adaptive.adaptive_seeds(unit[:50], sal[:50], 50, 0)  # every point a seed
    assert np.array_equal(idx, np.arange(50)) and np.all(radii > 0)


def test_adaptive_cells_give_salient_seeds_small_cells(box):
    unit, sal, half = box
    idx, radii = adaptive.adaptive_seeds(unit, sal, 60, seed=0)
    labels = adaptive.adaptive_cells(unit, unit[idx], radii)
    assert labels.shape == (len(unit),) and labels.dtype == np.int64
    np.testing.assert_array_equal(labels, voronoi_assign_weighted(unit, unit[idx], radii))
    # weighted cells fit the disks: points lie within ~their seed's radius, closer (in units
    # of that radius) than with nearest-seed cells
    rel = np.linalg.norm(unit - unit[idx][labels], axis=1) / radii[labels]
    plain = voronoi_assign(unit, unit[idx])
    rel_plain = np.linalg.norm(unit - unit[idx][plain], axis=1) / radii[plain]
    assert rel.max() < 2.5 and np.percentile(rel, 99) < np.percentile(rel_plain, 99)
    sizes = np.bincount(labels, minlength=len(idx))
    small, big = radii < 1.5 * radii.min(), radii > 3.0 * radii.min()
    assert small.any() and big.any() and sizes[small].mean() < sizes[big].mean()


# --- saliency network: smoke training, export, prediction ----------------------------------


def _smoke_saliency(tmp_path_factory, name: str, **head):
    """Train the smoke saliency config (``head``: [head] fields to set) and export it:
    (onnx path, checkpoint, export metadata, training summary)."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from model_export.saliency_export import export_saliency
    from training.saliency_train import load_saliency_config, train_saliency

    tmp = tmp_path_factory.mktemp(name)
    cfg = load_saliency_config(ROOT / "training/configs/smoke_saliency.toml")
    cfg.run.out_dir = str(tmp / "ck")
    cfg.run.cache_dir = str(tmp / "cache")
    for key, value in head.items():
        setattr(cfg.head, key, value)
    summary = train_saliency(cfg, quiet=True)
    ckpt = tmp / "ck" / "smoke_saliency" / "last.pt"
    out = tmp / "saliency.onnx"
    return out, ckpt, export_saliency(ckpt, out), summary


@pytest.fixture(scope="module")
def saliency_model(tmp_path_factory):
    return _smoke_saliency(tmp_path_factory, "sal")


@pytest.fixture(scope="module")
def scaled_saliency_model(tmp_path_factory):
    """A smoke saliency network with the patch-radius input ([head] scale), exported."""
    return _smoke_saliency(tmp_path_factory, "sal_scale", context=True, scale=True)


def test_scaled_saliency_export_feeds_the_patch_radii(scaled_saliency_model, box):
    import onnxruntime as ort

    from model_export.saliency_export import torus_patches

    out, _, meta, _ = scaled_saliency_model
    assert max(meta["parity_max_abs"].values()) <= 1e-4 and meta["head"]["scale"] is True
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["points", "scale"]
    n = int(meta["n"])
    x = torus_patches(n, 2, seed=1)
    near = sess.run(None, {"points": x, "scale": np.full(2, 0.05, np.float32)})[0]
    far = sess.run(None, {"points": x, "scale": np.full(2, 0.2, np.float32)})[0]
    assert near.shape == (2, n) and not np.allclose(near, far)
    s = adaptive.predict_saliency(box[0][:6000], out, seed=0, threads=1)
    assert s.shape == (6000,) and np.isfinite(s).all() and (s >= 0).all()


def test_saliency_training_logs_and_reports_metrics(saliency_model):
    _, ckpt, _, summary = saliency_model
    lines = (ckpt.parent / "log.csv").read_text().splitlines()
    assert len(lines) == 3 and "val_spearman" in lines[0] and "val_mse" in lines[0]
    assert summary["steps"] == 6 and np.isfinite(summary["final"]["val_mse"])
    assert -1.0 <= summary["final"]["val_spearman"] <= 1.0
    assert summary["target"]["normalization"] == "log1p(s_hat / s_ref)"
    assert summary["target"]["s_ref"] > 0


def test_saliency_export_parity_dynamic_batch_and_metadata(saliency_model):
    import onnx
    import onnxruntime as ort

    from model_export.parity import tie_aware_parity
    from model_export.saliency_export import load_saliency_checkpoint, torus_patches

    out, ckpt, meta, summary = saliency_model
    assert max(meta["parity_max_abs"].values()) <= 1e-4
    net, _ = load_saliency_checkpoint(ckpt)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = torus_patches(net.cfg.n, 5, seed=1)
    for b in (1, 5):
        got = sess.run(None, {"points": x[:b]})[0]
        assert got.shape == (b, net.cfg.n)
        tie_aware_parity(lambda t: [net(t)], onnx.load(str(out)), ["saliency"], x[:b]).check()
    props = {p.key: p.value for p in __import__("onnx").load(str(out)).metadata_props}
    assert props["kind"] == "saliency" and json.loads(props["n"]) == net.cfg.n
    assert json.loads(props["s_ref"]) == pytest.approx(summary["target"]["s_ref"])
    assert "val_spearman" in json.loads(props["val_metrics"])


def test_predict_saliency_on_a_cloud(saliency_model, box):
    out = saliency_model[0]
    unit = box[0][:6000]
    s = adaptive.predict_saliency(unit, out, seed=0, threads=1)
    assert s.shape == (len(unit),) and s.dtype == np.float64
    assert np.isfinite(s).all() and s.min() >= 0.0
    np.testing.assert_array_equal(s, adaptive.predict_saliency(unit, out, seed=0, threads=1))
    # a cloud smaller than one patch is padded and still gets a value per point
    assert adaptive.predict_saliency(unit[:100], out, seed=0).shape == (100,)
    idx, radii = adaptive.adaptive_seeds(unit, s, 30, seed=0)
    assert abs(len(idx) - 30) <= 2


def test_predict_saliency_rejects_missing_and_wrong_models(tmp_path, box):
    with pytest.raises(ModelError, match="not found"):
        adaptive.predict_saliency(box[0][:500], tmp_path / "none.onnx", seed=0)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        adaptive.predict_saliency(box[0][:500], bad, seed=0)


# --- adaptive training data and config -----------------------------------------------------


def test_uniform_config_cache_key_is_unchanged():
    pytest.importorskip("torch")
    from training.data import CACHE_VERSION, cache_key
    from training.train import load_config

    cfg = load_config(ROOT / "training/configs/uniform.toml")
    added = ("patching", "saliency_points", "saliency_draws")
    added += ("scan_patches_per_mesh", "scan_noise_max")
    legacy = {k: v for k, v in asdict(cfg.data).items() if k not in added}
    blob = json.dumps(
        {"cfg": legacy, "split": "train", "data": "h", "v": CACHE_VERSION}, sort_keys=True
    )
    assert cache_key(cfg.data, "train", "h") == hashlib.sha256(blob.encode()).hexdigest()[:16]
    drawn = replace(cfg.data, saliency_points=5000)
    assert cache_key(replace(drawn, saliency_draws=8), "train", "h") != cache_key(
        drawn, "train", "h"
    )
    ada = load_config(ROOT / "training/configs/adaptive.toml")
    assert ada.data.patching == "adaptive" and ada.loss.saliency_weighted
    assert cache_key(ada.data, "train", "h") != cache_key(cfg.data, "train", "h")
    assert (ada.model.n, ada.model.m) == (cfg.model.n, cfg.model.m)
    assert ada.data.saliency_points == 5000 and ada.run.t_start == 0.1
    assert ada.to_dict()["data"]["saliency_points"] == 5000
    fine = load_config(ROOT / "training/configs/adaptive.toml")
    fine.data.saliency_points = 0
    assert cache_key(fine.data, "train", "h") != cache_key(ada.data, "train", "h")


def test_saliency_points_gives_coarse_training_saliency():
    from training.data import DataConfig, mesh_patches

    box = trimesh.creation.box(extents=(1, 1, 1))
    fine = DataConfig(points_per_mesh=20000, n=256, patches_per_mesh=20, with_saliency=True)
    coarse = DataConfig(**{**asdict(fine), "saliency_points": 1500})
    _, _, _, s_fine = mesh_patches(box.vertices, box.faces, fine, 20, seed=0)
    _, _, _, s_coarse = mesh_patches(box.vertices, box.faces, coarse, 20, seed=0)
    assert s_fine.shape == s_coarse.shape == (20, 256)
    # a subsample of 1500 points has at most 1500 distinct values
    assert len(np.unique(s_coarse)) <= 1500 < len(np.unique(s_fine))


UNIFORM_CKPT = ROOT / "training/checkpoints/uniform/last.pt"


@pytest.mark.skipif(not UNIFORM_CKPT.is_file(), reason="no uniform checkpoint")
def test_uniform_checkpoint_still_resumes_with_the_current_config():
    pytest.importorskip("torch")
    from training.checkpoint import read_checkpoint, run_identity
    from training.train import load_config

    state = read_checkpoint(UNIFORM_CKPT)
    wanted = load_config(ROOT / "training/configs/uniform.toml").to_dict()
    assert run_identity(state["config"]) == run_identity(wanted)


def test_adaptive_smoke_run_fine_tunes_from_init_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    from training.model import PCSNet
    from training.train import init_weights, load_config, train

    cfg = load_config(ROOT / "training/configs/smoke_adaptive.toml")
    cfg.run.out_dir = str(tmp_path / "ck")
    cfg.run.cache_dir = str(tmp_path / "cache")
    torch.manual_seed(5)
    origin = PCSNet(cfg.model)
    init = tmp_path / "origin.pt"
    torch.save({"model": origin.state_dict(), "model_config": asdict(cfg.model), "step": 7}, init)
    # init_weights loads the weights; other sizes are refused
    net = PCSNet(cfg.model)
    assert init_weights(net, cfg.model, str(init), "cpu")["step"] == 7
    for a, b in zip(net.state_dict().values(), origin.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    other = type(cfg.model)(**{**asdict(cfg.model), "m": 8})
    with pytest.raises(ValueError, match="other model sizes"):
        init_weights(PCSNet(other), other, str(init), "cpu")

    cfg.run.init_from = str(init)
    cfg.run.steps = 4
    cfg.run.steps_per_epoch = 2
    summary = train(cfg, quiet=True)
    assert summary["init_from"]["step"] == 7
    assert summary["config"]["data"]["patching"] == "adaptive"
    assert summary["steps"] == 4 and np.isfinite(summary["final"]["val_p2f"])
    assert abs(summary["train_patches"] - 3 * cfg.data.patches_per_mesh) <= 6
    assert len((tmp_path / "ck" / "smoke_adaptive" / "log.csv").read_text().splitlines()) == 3
    with pytest.raises(ValueError, match="init_from checkpoint not found"):
        cfg.run.init_from = str(tmp_path / "missing.pt")
        train(cfg, quiet=True)


def test_adaptive_patches_are_smaller_where_saliency_is_high():
    from training.data import DataConfig, mesh_patches, synthetic_meshes

    name, v, f = synthetic_meshes()[2]  # the box
    assert name == "box"
    cfg = DataConfig(synthetic=True, points_per_mesh=5000, patches_per_mesh=16, n=128)
    ada = DataConfig(**{**asdict(cfg), "patching": "adaptive", "with_saliency": True})
    _, scale_fps, _, _ = mesh_patches(v, f, cfg, 16, seed=0)
    _, scale_ada, _, sal = mesh_patches(v, f, ada, 16, seed=0)
    assert sal is not None and sal.shape == (len(scale_ada), 128)
    # salient patches (edges, corners) are smaller than the flat ones
    mean_sal = sal.mean(axis=1)
    hi = mean_sal > np.median(mean_sal)
    assert scale_ada[hi].mean() < scale_ada[~hi].mean()
    assert np.ptp(scale_ada) > np.ptp(scale_fps)
    with pytest.raises(ValueError, match="patching"):
        DataConfig(patching="grid")


# --- adaptive mode end to end ----------------------------------------------------------------


def test_scaled_trim_keeps_the_asked_density_and_breaks_close_pairs():
    from pcsnet.sampling import farthest_point_sampling, scaled_trim

    rng = np.random.default_rng(0)
    pts = np.c_[rng.random((6000, 2)), np.zeros(6000)]
    left = pts[:, 0] < 0.5
    scale = np.where(left, 0.5, 1.0)  # the left half wants half the spacing: 4x the density
    keep = scaled_trim(pts, scale, 1500)
    assert len(keep) == 1500 == len(np.unique(keep)) and np.all(np.diff(keep) > 0)
    share_left = left[keep].mean()
    assert 0.7 < share_left < 0.9  # 4:1 density → 80% on the left
    fps = farthest_point_sampling(pts, 1500, 0)
    assert abs(left[fps].mean() - 0.5) < 0.05  # FPS evens it out
    # the closest pairs are gone: the smallest kept spacing beats random subsampling's
    from scipy.spatial import cKDTree

    def min_nn(idx):
        q = pts[idx]
        return cKDTree(q).query(q, k=2)[0][:, 1].min()

    rand = rng.choice(6000, 1500, replace=False)
    rand_left = rand[left[rand]]
    assert min_nn(keep[left[keep]]) > 3 * min_nn(rand_left)
    np.testing.assert_array_equal(keep, scaled_trim(pts, scale, 1500))  # deterministic
    # exact duplicates are removed too, and m = C keeps everything
    dup = np.concatenate([pts[:100], pts[:100]])
    assert len(np.unique(dup[scaled_trim(dup, np.ones(200), 100)], axis=0)) == 100
    assert len(scaled_trim(pts[:50], np.ones(50), 50)) == 50
    with pytest.raises(ValueError, match="positive"):
        scaled_trim(pts, np.zeros(len(pts)), 10)
    with pytest.raises(ValueError, match="m must be"):
        scaled_trim(pts, scale, 0)


@pytest.fixture(scope="module")
def adaptive_model(tmp_path_factory):
    pytest.importorskip("torch")
    from model_export.export import export
    from training.train import load_config, train

    tmp = tmp_path_factory.mktemp("ada")
    cfg = load_config(ROOT / "training/configs/smoke_adaptive.toml")
    cfg.run.out_dir = str(tmp / "ck")
    cfg.run.cache_dir = str(tmp / "cache")
    train(cfg, quiet=True)
    out = tmp / "pcsnet-adaptive.onnx"
    export(tmp / "ck" / "smoke_adaptive" / "last.pt", out, mode="adaptive")
    return out


def test_adaptive_mode_end_to_end(adaptive_model, saliency_model, box, monkeypatch):
    from pcsnet import pipeline
    from pcsnet.errors import ParameterError
    from pcsnet.pipeline import SimplifyParams, simplify

    cloud = box[0][:8000] * 3.0 + 1.0
    calls = []
    real = pipeline.merge_patches

    def spy(*args, **kw):
        calls.append(args[-1] if len(args) == 7 else kw.get("radii"))
        return real(*args, **kw)

    monkeypatch.setattr(pipeline, "merge_patches", spy)
    params = SimplifyParams(
        points=700,
        mode="adaptive",
        model=adaptive_model,
        saliency="network",
        saliency_model=saliency_model[0],
        threads=1,
        mesh=True,
    )
    stages = []
    r = simplify(cloud, params, progress=lambda s, f: stages.append(s))
    assert r.points.shape == (700, 3) and len(np.unique(r.points, axis=0)) == 700
    assert r.faces is not None and len(r.faces) > 0
    assert "saliency" in stages and r.timings["saliency"] > 0
    assert r.meta["model"]["mode"] == "adaptive" and r.meta["saliency"]["mean"] > 0
    # the seeds are saliency-weighted Poisson-disk seeds: their radii reach the merge
    assert calls and calls[0] is not None and len(calls[0]) == r.meta["patches"]
    # the output stays near the input (unit-sphere frame 3x the box)
    from scipy.spatial import cKDTree

    assert cKDTree(cloud).query(r.points)[0].max() < 0.5
    again = simplify(cloud, params)
    np.testing.assert_array_equal(r.points, again.points)  # deterministic
    # the default ŝ is geometric (no saliency network needed)
    geo = simplify(
        cloud, SimplifyParams(points=700, mode="adaptive", model=adaptive_model, threads=1)
    )
    assert geo.points.shape == (700, 3) and geo.meta["saliency"]["source"] == "geometric"
    assert r.meta["saliency"]["source"] == "network"
    with pytest.raises(ParameterError, match="saliency must be"):
        simplify(cloud, SimplifyParams(points=700, mode="adaptive", saliency="magic"))
    # the wrong model for a mode is refused with one line
    with pytest.raises(ParameterError, match="is a adaptive model|is a uniform model"):
        simplify(cloud, SimplifyParams(points=700, model=adaptive_model, threads=1))


def test_adaptive_mode_through_the_live_server(
    adaptive_model, start_server, service_model, tmp_path
):
    import io
    import time

    import httpx

    from pcsnet.io import read_points_bytes

    server = start_server(adaptive_model_path=adaptive_model)
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    pts = sample_surface(mesh.vertices, mesh.faces, 6000, seed=2)[0]
    buf = io.BytesIO()
    np.save(buf, pts)
    body = buf.getvalue()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        card = c.get("/v1/model").json()
        assert card["modes"]["uniform"]["available"] is True
        ada = card["modes"]["adaptive"]
        assert ada["available"] is True and ada["model"]["metadata"]["mode"] == "adaptive"
        assert ada["model"]["file"] == adaptive_model.name and "geometric" in ada["saliency"]
        data = {"points": "500", "mode": "adaptive"}
        r = c.post("/v1/simplify", files={"file": ("box.npy", body)}, data=data)
        assert r.status_code == 200, r.text
        geo = read_points_bytes(r.content, "o.ply").points
        assert geo.shape == (500, 3)
        # the saliency network beside the shipped uniform model: ŝ from it on request
        net = {**data, "saliency": "network"}
        r = c.post("/v1/simplify", files={"file": ("box.npy", body)}, data=net)
        assert r.status_code == 200, r.text
        from_net = read_points_bytes(r.content, "o.ply").points
        assert from_net.shape == (500, 3) and not np.array_equal(from_net, geo)
        bad = {**data, "saliency": "magic"}
        r = c.post("/v1/simplify", files={"file": ("box.npy", body)}, data=bad)
        assert r.status_code == 422 and "saliency" in r.text
        r = c.post("/v1/jobs", files={"file": ("box.npy", body)}, data={**data, "output": "mesh"})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        deadline = time.monotonic() + 120
        while (job := c.get(f"/v1/jobs/{job_id}").json())["status"] not in ("done", "failed"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert job["status"] == "done", job
        assert c.get(f"/v1/jobs/{job_id}/result").status_code == 200
    # without the saliency network, saliency=network is refused and geometric still runs
    missing = start_server(
        adaptive_model_path=adaptive_model, saliency_model_path=tmp_path / "none.onnx"
    )
    with httpx.Client(base_url=missing.url, timeout=120) as c:
        r = c.post("/v1/simplify", files={"file": ("box.npy", body)}, data=net)
        assert r.status_code == 422 and "none.onnx" in r.json()["error"]["message"]
        r = c.post("/v1/simplify", files={"file": ("box.npy", body)}, data=data)
        assert r.status_code == 200, r.text
    # without an adaptive model the mode is refused with a 422 and the card says why
    alone = tmp_path / "models" / "pcsnet-uniform.onnx"  # no adaptive model beside it
    alone.parent.mkdir()
    alone.write_bytes(service_model.read_bytes())
    plain = start_server(model_path=alone)
    with httpx.Client(base_url=plain.url, timeout=60) as c:
        ada = c.get("/v1/model").json()["modes"]["adaptive"]
        assert ada["available"] is False and "not installed" in ada["reason"]
        r = c.post("/v1/simplify", files={"file": ("box.npy", body)}, data=data)
        assert r.status_code == 422 and "adaptive" in r.json()["error"]["message"]
