import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from model_export.export import export, load_checkpoint  # noqa: E402
from model_export.parity import tie_aware_parity  # noqa: E402
from pcsnet.errors import ParameterError  # noqa: E402
from training import model as training_model  # noqa: E402
from training.model import ModelConfig, PCSNet  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = ModelConfig(n=96, m=12, k=8, base=8, growth=6, layers=2, blocks=2, compress=12, head=32)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    net = PCSNet(TINY)
    # perturb away from the init so that the parity check sees realistic logits
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    torch.save({"model": net.state_dict(), "model_config": asdict(TINY), "step": 0}, path)
    return path


def real_patches(n, count=6):
    """Patches of a torus cut like the pipeline cuts them."""
    from pcsnet.patches import extract_patches, fps_seeds, voronoi_assign

    u, v = np.random.default_rng(0).uniform(0, 2 * np.pi, (2, 4000))
    pts = np.c_[
        (1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v)
    ]
    seeds = fps_seeds(pts, count, 0)
    labels = voronoi_assign(pts, pts[seeds])
    return extract_patches(pts, pts[seeds], labels, n, 0)[0]


@pytest.mark.parametrize("hard", [False, True])
def test_export_parity_and_dynamic_batch(checkpoint, tmp_path, hard):
    out = tmp_path / "m.onnx"
    meta = export(checkpoint, out, hard=hard, real_patches=real_patches(TINY.n))
    assert meta["parity_max_abs"]["random"] <= 1e-4 and meta["parity_max_abs"]["real"] <= 1e-4
    assert not (tmp_path / "m.onnx.data").exists()  # one self-contained file
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    net, _ = load_checkpoint(checkpoint)
    for b in (1, 5):
        x = real_patches(TINY.n, 6)[:b].astype(np.float32)
        q, sel, r = sess.run(None, {"points": x})
        assert q.shape == r.shape == (b, TINY.m, 3) and sel.shape == (b, TINY.m)
        tie_aware_parity(
            lambda t: net(t, 0.1, hard=hard)[:2], onnx.load(str(out)), ["simplified", "sampled"], x
        ).check()
        with torch.no_grad():
            s = net(torch.from_numpy(x), 0.1, hard=hard)[2].numpy()
        # the selection is an argmax of S: where it differs from torch's, S ties there
        picked = np.take_along_axis(s, sel[..., None], -1)[..., 0]
        assert np.all(picked >= s.max(-1) - 1e-5)
    props = {p.key: p.value for p in __import__("onnx").load(str(out)).metadata_props}
    assert json.loads(props["n"]) == TINY.n and json.loads(props["m"]) == TINY.m
    assert props["mode"] == "uniform" and json.loads(props["hard_selection"]) is hard
    for key in ("temperature", "opset", "normalization", "model_config", "format_version"):
        assert key in props


def test_runtime_reads_the_export(checkpoint, tmp_path):
    from pcsnet.runtime import load_model

    out = tmp_path / "r.onnx"
    export(checkpoint, out)
    model = load_model(out, threads=1)
    assert (model.n, model.m) == (TINY.n, TINY.m)
    x = real_patches(TINY.n, 3)
    q = model.run(x)
    r = model.run(x, "sampled")
    assert q.shape == r.shape == (3, TINY.m, 3)
    # R' = S·P' is a convex combination of the patch points; Q' adds the offsets to it
    assert np.abs(q - r).max() > 1e-6 and np.linalg.norm(r, axis=-1).max() <= 1.0 + 1e-5
    from pcsnet.errors import ModelError

    with pytest.raises(ModelError, match="no output 'nope'"):
        model.run(x, "nope")


def test_runtime_rejects_missing_and_corrupt_models(tmp_path):
    from pcsnet.errors import ModelError
    from pcsnet.runtime import load_model

    with pytest.raises(ModelError, match="not found"):
        load_model(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        load_model(bad)


SHIPPED = ROOT / "models" / "pcsnet-uniform.onnx"
# the shipped uniform model and the base network it builds on
UNIFORM = sorted((ROOT / "models").glob("pcsnet-uniform*.onnx"))


def shipped_parity(model, net, props, patches):
    """Tie-aware parity of the graph ``model`` with the torch network ``net`` on ``patches``
    turned into the model's frame, as the export checks it."""
    from model_export.parity import tie_aware_parity
    from pcsnet.patches import canonical_rotations, to_canonical

    if net.cfg.canonical:
        patches = to_canonical(patches, canonical_rotations(patches))
    names = ["simplified"] + (["resampled"] if net.cfg.refine else [])
    t, hard = props["temperature"], props["hard_selection"]

    def forward(x):
        return list(net.outputs(x, t, hard)[: len(names)])

    return tie_aware_parity(forward, model, names, patches.astype(np.float32))


def metadata(model):
    return {
        p.key: json.loads(p.value) if p.value[:1] in "[{0123456789tf" else p.value
        for p in model.metadata_props
    }


@pytest.mark.parametrize("shipped", UNIFORM, ids=[p.stem for p in UNIFORM])
def test_shipped_model_matches_shipped_weights(shipped):
    """The shipped graph computes its weights' network: outputs within 1e-4 of torch with
    the graph's neighbour choices replayed, every choice that differs from torch's own a
    tie, and torch's own outputs within 1e-4 on every patch where no choice differed
    (:mod:`model_export.parity`). Exact output agreement is not asked for: which of two
    tied neighbours wins depends on the CPU's float32 kernels."""
    import onnx

    from model_export.export import random_patches

    weights = shipped.with_suffix(".pt")
    model = onnx.load(str(shipped))
    props = metadata(model)
    assert props["mode"] == "uniform"
    if weights.is_file():
        net, _ = load_checkpoint(weights)
        # every field the graph records is the weights' (a graph exported before every
        # field was written out records those that differed from their default)
        own = asdict(net.cfg)
        assert {k: props["model_config"].get(k, v) for k, v in own.items()} == own
        for patches in (real_patches(net.cfg.n, 8), random_patches(net.cfg.n, 4)):
            report = shipped_parity(model, net, props, patches)
            report.check()
            assert len(report.flipped_patches) < report.patches  # step 4 compared something


def perturbed_weight(model, name, delta):
    """A copy of ``model`` with the first entry of initializer ``name`` moved by ``delta``."""
    import onnx
    from onnx import numpy_helper

    out = onnx.ModelProto()
    out.CopyFrom(model)
    init = next(i for i in out.graph.initializer if i.name == name)
    value = numpy_helper.to_array(init).copy()
    value.flat[0] += delta
    init.CopyFrom(numpy_helper.from_array(value, name))
    return out


def swapped_input_axes(model):
    """A copy of ``model`` that swaps the x and y coordinates of its input before using it."""
    import onnx
    from onnx import helper, numpy_helper

    out = onnx.ModelProto()
    out.CopyFrom(model)
    for node in out.graph.node:
        node.input[:] = ["points_yxz" if i == "points" else i for i in node.input]
    order = numpy_helper.from_array(np.array([1, 0, 2], dtype=np.int64), "yxz_order")
    out.graph.initializer.append(order)
    out.graph.node.insert(
        0, helper.make_node("Gather", ["points", "yxz_order"], ["points_yxz"], axis=2)
    )
    return out


SHIPPED_WEIGHTS = SHIPPED.with_suffix(".pt")


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="no shipped weights")
@pytest.mark.parametrize(
    "mutation",
    ["stem bias +1e-3", "offset bias +1e-3", "swapped x/y input"],
)
def test_parity_check_fails_on_a_wrong_graph(mutation):
    """The tie-aware parity check is not lenient: one weight of the shipped graph moved by
    1e-3 (before the neighbour searches, and after them), or its input's x and y swapped,
    fails it on the same patches the shipped graph passes on."""
    import onnx

    model = onnx.load(str(SHIPPED))
    props = metadata(model)
    net, _ = load_checkpoint(SHIPPED_WEIGHTS)
    patches = real_patches(net.cfg.n, 4)
    shipped_parity(model, net, props, patches).check()
    wrong = {
        "stem bias +1e-3": lambda: perturbed_weight(model, "net.f.stem.bias", 1e-3),
        "offset bias +1e-3": lambda: perturbed_weight(model, "net.offset.6.bias", 1e-3),
        "swapped x/y input": lambda: swapped_input_axes(model),
    }[mutation]()
    report = shipped_parity(wrong, net, props, patches)
    with pytest.raises(AssertionError, match="outputs differ|neighbour choices differ"):
        report.check()


def test_parity_check_accepts_a_tie_and_nothing_wider():
    """At a search, a replayed choice that differs from torch's own counts as a tie when the
    two candidates are equally near (here: a point and its exact twin), and as a failure when
    it is any other member of the stratum; the probed graph exposes both searches of the
    shipped model."""
    import onnx

    from model_export.parity import TIE_RTOL, SearchReplay, with_search_outputs

    probed, searches = with_search_outputs(onnx.load(str(SHIPPED)))
    assert [op for op, _ in searches] == ["ArgMin", "ArgMin"]
    assert [o.name for o in probed.graph.output][-2:] == [name for _, name in searches]
    n, k = 32, 4
    half = torch.randn(1, n // 2, 5)
    x = torch.cat([half, half], 1)  # point j + n/2 is j's twin, in the same stratum
    own = training_model.strata_distances(x, k).argmin(-1)  # (1, n, k), always the first twin
    twin = own + n // (2 * k)
    replay = SearchReplay([("ArgMin", twin.numpy())])
    got = replay.strata(x, k)
    assert torch.equal(got, training_model.strata_member_indices(twin, k))
    rep = replay.reports[0]
    assert rep.flips == n * k and rep.max_gap <= TIE_RTOL and rep.patches == {0}
    other = (own + 1) % (n // k)  # the next member of each stratum: no tie
    replay = SearchReplay([("ArgMin", other.numpy())])
    replay.strata(x, k)
    assert replay.reports[0].max_gap > 1e3 * TIE_RTOL
    # the same for the exact search: a twin swapped into the top-k is a tie
    own_k = training_model.knn_indices(x, 3, sort=False)
    swapped = torch.where(own_k < n // 2, own_k + n // 2, own_k - n // 2)
    replay = SearchReplay([("TopK", swapped.numpy())])
    replay.knn(x, 3, sort=False)
    assert replay.reports[0].flips > 0 and replay.reports[0].max_gap <= TIE_RTOL


def _has_refinement(onnx_path: Path) -> bool:
    weights = onnx_path.with_suffix(".pt")
    return weights.is_file() and bool(
        torch.load(weights, weights_only=False)["model_config"].get("refine")
    )


REFINED = [p for p in UNIFORM if _has_refinement(p)]


@pytest.mark.skipif(not REFINED, reason="no shipped weights")
@pytest.mark.parametrize("refined_path", REFINED, ids=[p.stem for p in REFINED])
def test_shipped_refinement_sits_on_the_unchanged_base_network(refined_path):
    """The refinement steps of the shipped refined models were trained alone
    (``train_only``) on a shipped base network (``init_from``): every other weight equals the
    base's."""
    refined = torch.load(refined_path.with_suffix(".pt"), weights_only=False)
    run = refined["config"]["run"]
    assert run["train_only"] == "refine."
    base = torch.load(ROOT / run["init_from"], weights_only=False)
    assert refined["model_config"]["refine"] == 2 and not base["model_config"].get("refine")
    assert {k for k in refined["model"] if not k.startswith("refine.")} == set(base["model"])
    for name, value in base["model"].items():
        assert torch.equal(refined["model"][name], value), name


def test_export_command_line(checkpoint, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "cli.onnx"
    cmd = [sys.executable, "-m", "model_export", "--checkpoint", str(checkpoint)]
    res = subprocess.run(
        [*cmd, "--out", str(out), "--mode", "adaptive", "--weights-out", str(tmp_path / "w.pt")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["parity_max_abs"]["real"] <= 1e-4
    assert out.is_file() and (tmp_path / "w.pt").is_file()
    assert not (tmp_path / "cli.onnx.tmp").exists()
    # a missing checkpoint: one line, exit 2, nothing written
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "model_export",
            "--checkpoint",
            str(tmp_path / "none.pt"),
            "--out",
            str(tmp_path / "bad.onnx"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli.onnx", "w.pt"]


def test_principal_frame_model_is_run_in_each_patch_principal_frame(tmp_path):
    from pcsnet.patches import canonical_rotations, from_canonical, to_canonical
    from pcsnet.runtime import load_model

    cfg = ModelConfig(**{**asdict(TINY), "canonical": True})
    torch.manual_seed(1)
    net = PCSNet(cfg)
    ck = tmp_path / "canon.pt"
    torch.save({"model": net.state_dict(), "model_config": asdict(cfg), "step": 0}, ck)
    out = tmp_path / "canon.onnx"
    meta = export(ck, out, real_patches=real_patches(cfg.n))
    assert meta["frame"] == "principal" and "principal axes" in meta["normalization"]
    model = load_model(out, threads=1)
    x = real_patches(cfg.n, 4)
    rot = canonical_rotations(x)
    canon = to_canonical(x, rot).astype(np.float32)
    # the runtime feeds the graph the patches in their principal frames and turns the
    # outputs back; the graph itself computes the network (tie-aware parity)
    raw = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    graph_q = raw.run(["simplified"], {"points": canon})[0]
    np.testing.assert_allclose(model.run(x), from_canonical(graph_q, rot), atol=1e-6)
    tie_aware_parity(lambda t: net(t, 0.1)[:1], onnx.load(str(out)), ["simplified"], canon).check()
    # a seed-frame model of the same weights sees the patches as they are
    seed = tmp_path / "seed.onnx"
    export(checkpoint_of(net, TINY, tmp_path), seed)
    raw = ort.InferenceSession(str(seed), providers=["CPUExecutionProvider"])
    plain = x.astype(np.float32)
    graph_q = raw.run(["simplified"], {"points": plain})[0]
    np.testing.assert_allclose(load_model(seed, threads=1).run(x), graph_q, atol=1e-6)
    tie_aware_parity(lambda t: net(t, 0.1)[:1], onnx.load(str(seed)), ["simplified"], plain).check()


def checkpoint_of(net, cfg, tmp_path):
    path = tmp_path / "plain.pt"
    torch.save({"model": net.state_dict(), "model_config": asdict(cfg), "step": 0}, path)
    return path


def test_shared_knn_model_searches_once_per_extractor(tmp_path):
    import onnx

    counts = {}
    for share in (False, True):
        cfg = ModelConfig(**{**asdict(TINY), "share_knn": share})
        torch.manual_seed(2)
        net = PCSNet(cfg)
        ck = tmp_path / f"sk{share}.pt"
        torch.save({"model": net.state_dict(), "model_config": asdict(cfg), "step": 0}, ck)
        out = tmp_path / f"sk{share}.onnx"
        meta = export(ck, out, real_patches=real_patches(cfg.n))
        assert max(meta["parity_max_abs"].values()) <= 1e-4
        counts[share] = sum(n.op_type == "TopK" for n in onnx.load(str(out)).graph.node)
    # two blocks, two extractors (P' and R'): four searches, or one per extractor
    assert counts == {False: 4, True: 2}


FAST = {"edge": "pooled", "knn": "strata", "k": 4, "share_knn": True, "refine_frame": "once"}


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"refine_surface": True, "refine_gate": True},
        {"refine_surface": True, "refine_gate": True, **FAST},
    ],
)
def test_refined_model_exports_with_parity(tmp_path, options):
    import onnx

    cfg = ModelConfig(**{**asdict(TINY), "refine": 2, "refine_width": 16, **options})
    torch.manual_seed(6)
    net = PCSNet(cfg)
    with torch.no_grad():  # move the zero-initialised last layers so that the steps act
        for p in net.refine.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ck = tmp_path / "refined.pt"
    torch.save({"model": net.state_dict(), "model_config": asdict(cfg), "step": 0}, ck)
    out = tmp_path / "refined.onnx"
    meta = export(ck, out, real_patches=real_patches(cfg.n))
    assert max(meta["parity_max_abs"].values()) <= 1e-4
    assert meta["model_config"]["refine"] == 2
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = real_patches(cfg.n)[:3].astype(np.float32)
    got = sess.run(["simplified", "sampled", "resampled"], {"points": x})
    assert got[0].shape == (3, cfg.m, 3)
    assert np.abs(got[0] - got[1]).max() > 1e-3  # the steps moved the points
    assert np.abs(got[0] - got[2]).max() > 1e-3  # resampled: Q' before the steps
    tie_aware_parity(
        lambda t: net.outputs(t, 0.1)[:2], onnx.load(str(out)), ["simplified", "resampled"], x
    ).check()
    assert meta["model_config"].get("refine_gate", False) == bool(options)
    ops = [node.op_type for node in onnx.load(str(out)).graph.node]
    if options.get("knn") == "strata":  # one argmin search per extractor, no top-k
        assert ops.count("TopK") == 0 and ops.count("ArgMin") == 2
        assert meta["model_config"]["edge"] == "pooled"


def test_pipeline_uses_the_refinement_from_eight_patches_up(tmp_path, torus, checkpoint):
    """``refine="auto"``: a model with refinement steps gives Q' after them when the cloud is
    cut into at least REFINE_MIN_PATCHES patches and Q' before them ("resampled") below;
    "on" and "off" force either; a model without steps ignores the setting."""
    from pcsnet.pipeline import REFINE_MIN_PATCHES, SimplifyParams, simplify

    cfg = ModelConfig(
        **{
            **asdict(TINY),
            "canonical": True,
            "refine": 2,
            "refine_width": 16,
            "refine_surface": True,
            "refine_gate": True,
        }
    )
    torch.manual_seed(11)
    net = PCSNet(cfg)
    with torch.no_grad():
        for p in net.refine.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ck = tmp_path / "refined.pt"
    torch.save({"model": net.state_dict(), "model_config": asdict(cfg), "step": 0}, ck)
    model = tmp_path / "refined.onnx"
    export(ck, model)
    cloud = torus(4000, seed=2)

    def run(points, refine):
        p = SimplifyParams(points=points, model=str(model), threads=1, relax=0, refine=refine)
        return simplify(cloud, p)

    # patches = ceil(1.2 M / m): just below and at the threshold
    few = (REFINE_MIN_PATCHES - 1) * cfg.m * 10 // 12
    many = REFINE_MIN_PATCHES * cfg.m * 10 // 12
    for points, auto_refines in ((few, False), (many, True)):
        auto, on, off = (run(points, r) for r in ("auto", "on", "off"))
        assert auto.meta["patches"] == (
            REFINE_MIN_PATCHES - 1 if not auto_refines else REFINE_MIN_PATCHES
        )
        assert (
            auto.meta["refined"] is auto_refines and on.meta["refined"] and not off.meta["refined"]
        )
        assert np.array_equal(auto.points, (on if auto_refines else off).points)
        assert not np.allclose(on.points, off.points)
    with pytest.raises(ParameterError, match="refine must be"):
        run(many, "yes")
    # a model without steps: the same points whatever the setting, and no "refined" entry
    plain = tmp_path / "plain.onnx"
    export(checkpoint, plain)
    p_on, p_off = (
        simplify(cloud, SimplifyParams(points=few, model=str(plain), threads=1, relax=0, refine=r))
        for r in ("on", "off")
    )
    assert np.array_equal(p_on.points, p_off.points) and "refined" not in p_on.meta
