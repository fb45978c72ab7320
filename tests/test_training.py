from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training import losses  # noqa: E402
from training.model import ModelConfig, PCSNet, knn_indices, temperature  # noqa: E402

TINY = ModelConfig(n=64, m=8, k=6, base=8, growth=4, layers=2, blocks=2, compress=8, head=16)


def test_shapes_of_every_module():
    torch.manual_seed(0)
    net = PCSNet(TINY)
    x = torch.randn(3, 64, 3)
    q, r, s = net(x, 1.0)
    assert q.shape == (3, 8, 3) and r.shape == (3, 8, 3) and s.shape == (3, 8, 64)
    assert net.f(x).shape == (3, 64, net.f.out_channels)
    torch.testing.assert_close(s.sum(-1), torch.ones(3, 8))


def test_tsoftmax_limit_gives_one_hot_rows_and_subset():
    torch.manual_seed(1)
    net = PCSNet(TINY).double()
    x = torch.randn(2, 64, 3, dtype=torch.float64)
    with torch.no_grad():
        _, r_soft, s_soft = net(x, 1e-9)
        _, r_hard, s_hard = net(x, 1.0, hard=True)
    assert torch.all(s_soft.amax(-1) > 0.999)
    torch.testing.assert_close(r_soft, r_hard, atol=1e-3, rtol=0)
    assert set(torch.unique(s_hard).tolist()) <= {0.0, 1.0}
    # R' ⊂ P': every row of R' is a row of P'
    d = ((r_hard.unsqueeze(2) - x.unsqueeze(1)) ** 2).sum(-1).amin(-1)
    assert d.max() < 1e-12
    # a hot softmax is far from one-hot
    with torch.no_grad():
        assert net(x, 100.0)[2].amax(-1).max() < 0.5


def test_temperature_schedule():
    assert temperature(0.0) == 1.0 and temperature(0.6) == 1.0
    assert temperature(0.7) == pytest.approx(0.55)
    assert temperature(0.8) == pytest.approx(0.1) and temperature(1.0) == pytest.approx(0.1)


def test_knn_indices_match_brute_force():
    x = torch.randn(2, 50, 5)
    idx = knn_indices(x, 7)
    d = torch.cdist(x, x)
    ref = torch.argsort(d, dim=-1)[..., :7]
    assert torch.equal(torch.sort(idx, -1).values, torch.sort(ref, -1).values)
    assert torch.all(idx[..., 0] == torch.arange(50))


def _naive_terms(q, clean, radius):
    lr = lsp = lrep = 0.0
    for b in range(q.shape[0]):
        for y in q[b]:
            lr += min(float(((y - x) ** 2).sum()) for x in clean[b])
        for x in clean[b]:
            lsp += min(float(((y - x) ** 2).sum()) for y in q[b])
        for i, y in enumerate(q[b]):
            d = min(float(((y - z) ** 2).sum()) for j, z in enumerate(q[b]) if j != i)
            lrep -= min(d, radius**2)
    bq, m, _ = q.shape
    n = clean.shape[1]
    return lr / (bq * m), lsp / (bq * n), lrep / (bq * m)


def test_losses_match_naive_twin():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    clean = torch.randn(2, 10, 3, generator=g, dtype=torch.float64)
    lr, lsp, lrep = _naive_terms(q, clean, 0.5)
    assert losses.reconstruction_loss(q, clean).item() == pytest.approx(lr)
    assert losses.spread_loss(q, clean).item() == pytest.approx(lsp)
    assert losses.repulsion_loss(q, 0.5).item() == pytest.approx(lrep)
    w = torch.rand(2, 10, generator=g, dtype=torch.float64)
    d = ((clean.unsqueeze(2) - q.unsqueeze(1)) ** 2).sum(-1).amin(-1)
    assert losses.spread_loss(q, clean, w).item() == pytest.approx((d * w).mean().item())
    total, terms = losses.total_loss(q, clean, 0.01, 0.0012, 0.5)
    assert total.item() == pytest.approx(0.01 * lr + lsp + 0.0012 * lrep)
    assert set(terms) == {"loss", "l_r", "l_sp", "l_rep"}


def test_forward_is_deterministic():
    torch.manual_seed(3)
    a = PCSNet(TINY)
    torch.manual_seed(3)
    b = PCSNet(TINY)
    x = torch.randn(2, 64, 3)
    with torch.no_grad():
        torch.testing.assert_close(a(x, 0.5)[0], b(x, 0.5)[0], rtol=0, atol=0)


def test_few_steps_lower_the_loss_on_a_tiny_set():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    # 4 noisy planar patches; the clean target is the plane z = 0
    clean = np.c_[rng.uniform(-1, 1, (4 * 64, 2)), np.zeros(4 * 64)].reshape(4, 64, 3)
    noisy = clean + rng.normal(0, 0.05, clean.shape)
    x = torch.tensor(noisy, dtype=torch.float32)
    y = torch.tensor(clean, dtype=torch.float32)
    net = PCSNet(TINY)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss, _ = losses.total_loss(net(x, 1.0)[0], y, 0.01, 0.0012, 0.3)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else loss.item()
    assert loss.item() < 0.6 * first


def test_smoke_config_trains_logs_checkpoints_and_resumes(tmp_path):
    from training.train import load_config, train

    cfg = load_config("training/configs/smoke.toml")
    cfg.run.out_dir = str(tmp_path / "ck")
    cfg.run.cache_dir = str(tmp_path / "cache")
    cfg.run.steps = 6
    cfg.run.steps_per_epoch = 3
    summary = train(cfg, quiet=True)
    out = tmp_path / "ck" / "smoke"
    assert (out / "last.pt").is_file() and (out / "summary.json").is_file()
    lines = (out / "log.csv").read_text().splitlines()
    assert len(lines) == 3 and "val_p2f" in lines[0]
    assert summary["steps"] == 6 and np.isfinite(summary["final"]["val_chamfer"])
    # the config file is recorded for the model card, relative to the repository root
    assert summary["config_file"] == "training/configs/smoke.toml"
    # the cache is reused and resume continues from step 6 to 9
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1
    cfg.run.steps = 9
    with pytest.raises(ValueError, match="another config"):
        train(cfg, resume=True, quiet=True)


def test_uniformity_loss_matches_naive_twin_and_only_acts_on_short_spacings():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(2, 7, 3, generator=g, dtype=torch.float64)
    h = torch.tensor([0.8, 1.5], dtype=torch.float64)
    naive = naive2 = 0.0
    for b in range(2):
        for i in range(7):
            d = min(float(((q[b, i] - q[b, j]) ** 2).sum()) ** 0.5 for j in range(7) if j != i)
            naive += max(0.0, float(h[b]) - d) ** 2
            naive2 += (float(h[b]) - d) ** 2
    assert losses.uniformity_loss(q, h).item() == pytest.approx(naive / 14, rel=1e-6)
    # two-sided: long spacings count too
    assert losses.uniformity_loss(q, h, two_sided=True).item() == pytest.approx(
        naive2 / 14, rel=1e-6
    )
    assert naive2 > naive
    grid = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="ij"), -1)
    grid = torch.cat([grid.reshape(1, 16, 2), torch.zeros(1, 16, 1)], -1).double()
    assert losses.uniformity_loss(grid, torch.tensor([1.0])).item() == pytest.approx(0, abs=1e-10)
    total, terms = losses.total_loss(grid, grid, 0.01, 0.0012, 0.5, gamma=2.0)
    assert "l_uni" in terms and terms["l_uni"] == pytest.approx(0, abs=1e-10)


def test_fps_spacing_is_the_mean_spacing_of_farthest_points():
    line = torch.linspace(0, 1, 101, dtype=torch.float64).view(1, 101, 1)
    line = torch.cat([line, torch.zeros(1, 101, 2, dtype=torch.float64)], -1)
    # FPS of a segment to 3 points: both ends and the middle, spacing 0.5
    assert losses.fps_spacing(line, 3).item() == pytest.approx(0.5)


def test_canonical_augment_puts_the_normal_on_z_on_both_sides():
    from training.data import augment

    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(3, 200, 2))
    clean = np.concatenate([xy, 0.02 * xy[..., :1] ** 2], axis=2).astype(np.float32)
    noisy, target = augment(clean, np.ones(3, np.float32), 0.0, rng, canonical=True)
    assert np.abs(target[..., 2]).max() < 0.05  # the sheet lies in the xy plane
    assert np.allclose(noisy, target, atol=1e-6)  # no noise: same frame on both sides
    a, b = augment(clean, np.ones(3, np.float32), 0.0, np.random.default_rng(1))
    assert np.abs(b[..., 2]).max() > 0.1  # without it the sheet keeps a random tilt


def test_edge_blocks_and_score_head_match_a_naive_twin():
    """The graph-friendly forms (projections before the gather, neighbour-major edges, the
    score head's split first layer) compute the MPU dense block and score(cat(F, max F))."""
    torch.manual_seed(3)
    net = PCSNet(TINY).double().eval()
    x = torch.randn(2, 64, 3, dtype=torch.float64)
    block = net.f.blocks[0]
    feat = torch.relu(net.f.stem(x))
    k = TINY.k
    nn_idx = torch.cdist(feat, feat).argsort(-1)[..., :k]  # brute-force kNN in feature space
    want = torch.zeros(2, 64, feat.shape[-1] + TINY.layers * TINY.growth, dtype=torch.float64)
    for b in range(2):
        for i in range(64):
            grown = []  # per-edge outputs of each layer, (k, g)
            for lay in range(TINY.layers):
                nb = feat[b, nn_idx[b, i]]
                z = block.center[lay](feat[b, i]).expand(k, -1) + block.neigh[lay](nb)
                if grown:
                    z = z + block.dense[lay - 1](torch.cat(grown, -1))
                grown.append(torch.relu(z))
            want[b, i] = torch.cat([feat[b, i], *(h.amax(0) for h in grown)])
    with torch.no_grad():
        torch.testing.assert_close(block(feat), want)
        f = net.f(x)
        glob = f.amax(1, keepdim=True).expand_as(f)
        logits = net.score(torch.cat([f, glob], -1)).transpose(1, 2)
        torch.testing.assert_close(
            net.sampling_matrix(f, 0.5, False), torch.softmax(logits / 0.5, -1)
        )


def test_pooled_edge_block_matches_a_naive_edgeconv_twin():
    """``edge = "pooled"``: each layer is max_j ReLU(W·[u_c, u_j − u_c] + b) on the pooled
    features u of the layers before it, computed on the concatenated edge feature itself."""
    from dataclasses import replace

    torch.manual_seed(4)
    cfg = replace(TINY, edge="pooled")
    net = PCSNet(cfg).double().eval()
    x = torch.randn(2, 64, 3, dtype=torch.float64)
    block = net.f.blocks[0]
    feat = torch.relu(net.f.stem(x))
    k = cfg.k
    nn_idx = torch.cdist(feat, feat).argsort(-1)[..., :k]
    want = torch.zeros(2, 64, feat.shape[-1] + cfg.layers * cfg.growth, dtype=torch.float64)
    for b in range(2):
        u = feat[b]
        for lay in range(cfg.layers):
            # W = [W_a, W_b] on [u_c, u_j − u_c]: W_b = W_n and W_a − W_b = W_c
            wn = block.neigh[lay].weight
            w = torch.cat([block.center[lay].weight + wn, wn], 1)
            y = torch.zeros(64, cfg.growth, dtype=torch.float64)
            for i in range(64):
                nb = u[nn_idx[b, i]]
                edge = torch.cat([u[i].expand(k, -1), nb - u[i]], -1)
                y[i] = torch.relu(edge @ w.t() + block.center[lay].bias).amax(0)
            u = torch.cat([u, y], -1)
        want[b] = u
    with torch.no_grad():
        torch.testing.assert_close(block(feat), want)
        assert net(x, 0.1)[0].shape == (2, cfg.m, 3)
    with pytest.raises(ValueError, match="edge"):
        ModelConfig(edge="sparse")


def test_strata_neighbours_are_the_nearest_point_of_each_strided_stratum():
    from training.model import neighbor_rows, strata_indices

    gen = torch.Generator().manual_seed(5)
    x = torch.randn(3, 48, 5, generator=gen, dtype=torch.float64)
    idx = strata_indices(x, 6)
    d = torch.cdist(x, x)
    for b in range(3):
        for i in range(48):
            for g in range(6):
                members = torch.arange(g, 48, 6)
                assert idx[b, i, g] == members[d[b, i, members].argmin()]
            assert idx[b, i, i % 6] == i  # the point is the nearest of its own stratum
    rows = neighbor_rows(x, 6, "strata").view(3, 6, 48)
    assert torch.equal(rows - (torch.arange(3) * 48).view(3, 1, 1), idx.transpose(1, 2))
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(n=100, m=10, k=8, knn="strata")


def test_neighbor_rows_are_the_knn_in_neighbour_major_order():
    from training.model import neighbor_rows

    x = torch.randn(3, 40, 5, dtype=torch.float64)
    rows = neighbor_rows(x, 6).view(3, 6, 40)
    ref = torch.cdist(x, x).argsort(-1)[..., :6]
    for b in range(3):
        got = torch.sort(rows[b].t() - b * 40, -1).values  # (40, 6) local indices
        assert torch.equal(got, torch.sort(ref[b], -1).values)


def test_refine_step_matches_a_naive_twin_and_starts_at_zero():
    """RefineStep's kernel features are the Gaussian-weighted count and mean shift of the other
    output points at each width; a fresh step leaves the points where they are."""
    from training.model import REFINE_SCALES, RefineStep

    torch.manual_seed(4)
    step = RefineStep(5, 16).double()
    q = torch.rand(2, 9, 3, dtype=torch.float64)
    feat = torch.randn(2, 9, 5, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(step(q, feat), q)  # zero last layer: the identity
        for p in step.mlp[-1].parameters():
            p.normal_()
        want = torch.zeros_like(q)
        for b in range(2):
            for i in range(9):
                parts = [feat[b, i]]
                for s in REFINE_SCALES:
                    rho = torch.zeros(1, dtype=torch.float64)
                    shift = torch.zeros(3, dtype=torch.float64)
                    for j in range(9):
                        if j != i:
                            w = torch.exp(-((q[b, i] - q[b, j]) ** 2).sum() / s**2)
                            rho += w
                            shift += w * (q[b, j] - q[b, i])
                    parts += [rho, shift]
                want[b, i] = q[b, i] + step.mlp(torch.cat(parts))
        torch.testing.assert_close(step(q, feat), want)


def test_refined_model_fine_tunes_from_a_model_without_refinement(tmp_path):
    """init_from loads a model without refinement steps into one with them; the new steps
    start at zero, so the outputs are those of the loaded model until training moves them."""
    from training.train import init_weights

    torch.manual_seed(5)
    plain = PCSNet(TINY).eval()
    path = tmp_path / "plain.pt"
    torch.save({"model": plain.state_dict(), "model_config": asdict(TINY), "step": 7}, path)
    cfg = ModelConfig(**{**asdict(TINY), "refine": 2, "refine_width": 16})
    net = PCSNet(cfg).eval()
    assert init_weights(net, cfg, str(path), "cpu")["step"] == 7
    x = torch.randn(3, TINY.n, 3)
    with torch.no_grad():
        torch.testing.assert_close(net(x)[0], plain(x)[0])
    assert len(net.refine) == 2
    # the other way round (refinement weights into a model without them) is refused
    path2 = tmp_path / "refined.pt"
    torch.save({"model": net.state_dict(), "model_config": asdict(cfg), "step": 0}, path2)
    with pytest.raises(ValueError, match="other model sizes"):
        init_weights(PCSNet(TINY), TINY, str(path2), "cpu")


def test_train_only_moves_only_the_named_parameters(tmp_path):
    """A fine-tune with ``train_only = "refine."`` from a model without refinement: the
    refinement steps learn, every other weight ends as it was loaded."""
    from training.train import load_config, train

    cfg = load_config("training/configs/smoke.toml")
    cfg.run.out_dir = str(tmp_path / "ck")
    cfg.run.cache_dir = str(tmp_path / "cache")
    cfg.run.steps = 3
    cfg.run.steps_per_epoch = 3
    train(cfg, quiet=True)
    base = torch.load(tmp_path / "ck" / "smoke" / "last.pt", weights_only=False)["model"]
    cfg.run.name = "smoke-refine"
    cfg.run.init_from = str(tmp_path / "ck" / "smoke" / "last.pt")
    cfg.run.train_only = "refine."
    cfg.model.refine = 1
    cfg.model.refine_width = 16
    cfg.loss.gamma = 3.0
    train(cfg, quiet=True)
    tuned = torch.load(tmp_path / "ck" / "smoke-refine" / "last.pt", weights_only=False)["model"]
    for name, value in base.items():
        assert torch.equal(tuned[name], value), name
    assert tuned["refine.0.mlp.4.weight"].abs().sum() > 0  # zero at the start, trained since
    cfg.run.train_only = "nothing."
    with pytest.raises(ValueError, match="matches no parameter"):
        train(cfg, quiet=True)


def test_tangent_refine_step_moves_points_in_the_patch_plane_only():
    from training.model import RefineStep

    torch.manual_seed(7)
    step = RefineStep(5, 16, tangent=True)
    free = RefineStep(5, 16)
    with torch.no_grad():
        for p in list(step.mlp[-1].parameters()) + list(free.mlp[-1].parameters()):
            p.normal_()
        q = torch.rand(2, 9, 3)
        feat = torch.randn(2, 9, 5)
        moved = step(q, feat)
        assert torch.equal(moved[..., 2], q[..., 2])
        assert (moved[..., :2] - q[..., :2]).abs().max() > 1e-3
        assert (free(q, feat)[..., 2] - q[..., 2]).abs().max() > 1e-3


def test_refine_step_input_features_match_a_naive_twin():
    """With ``inputs``, a refinement step also sees, at each width, the Gaussian-weighted
    count of the input points around its output point and the move to their weighted mean."""
    from training.model import REFINE_INPUT_SCALES, REFINE_SCALES, RefineStep

    torch.manual_seed(8)
    step = RefineStep(4, 16, inputs=True).double()
    q = torch.rand(1, 5, 3, dtype=torch.float64)
    pts = torch.rand(1, 11, 3, dtype=torch.float64)
    feat = torch.randn(1, 5, 4, dtype=torch.float64)
    with torch.no_grad():
        for p in step.mlp[-1].parameters():
            p.normal_()
        want = torch.zeros_like(q)
        for i in range(5):
            parts = [feat[0, i]]
            for s in REFINE_SCALES:
                w = torch.exp(-((q[0, i] - q[0]) ** 2).sum(-1) / s**2)
                w[i] = 0.0
                parts += [w.sum().view(1), (w[:, None] * (q[0] - q[0, i])).sum(0)]
            for s in REFINE_INPUT_SCALES:
                w = torch.exp(-((q[0, i] - pts[0]) ** 2).sum(-1) / s**2)
                mean_shift = (w[:, None] * (pts[0] - q[0, i])).sum(0) / (w.sum() + 1e-6)
                parts += [w.sum().view(1), mean_shift]
            want[0, i] = q[0, i] + step.mlp(torch.cat(parts))
        torch.testing.assert_close(step(q, feat, pts), want)


def test_local_normals_match_a_naive_weighted_pca():
    """The normals of ``refine_surface`` are the smallest-eigenvalue eigenvectors of the
    Gaussian-weighted covariance of the input points (numpy's eigh as the twin), on curved
    and noisy inputs, up to sign."""
    from training.model import local_moments, normal_of

    rng = np.random.default_rng(3)
    # a bumpy height field, tilted: normals far from the z axis
    xy = rng.uniform(-1, 1, (300, 2))
    z = 0.3 * np.sin(2 * xy[:, 0]) + 0.2 * xy[:, 1] ** 2 + rng.normal(0, 0.02, 300)
    pts = np.c_[xy, z]
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    pts = pts @ rot.T
    q = pts[rng.choice(300, 20, replace=False)] + rng.normal(0, 0.05, (20, 3))
    qt, pt = (torch.tensor(a[None], dtype=torch.float32) for a in (q, pts))
    got = normal_of(local_moments(qt, pt, 0.3)[1])[0].numpy()
    for i in range(20):
        w = np.exp(-((pts - q[i]) ** 2).sum(1) / 0.09)
        mean = (w[:, None] * pts).sum(0) / w.sum()
        cov = ((w[:, None] * (pts - mean)).T @ (pts - mean)) / w.sum()
        want = np.linalg.eigh(cov)[1][:, 0]
        assert abs(abs(got[i] @ want) - 1.0) < 1e-4, i
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)


def test_surface_refine_step_moves_along_the_local_surface_only():
    """With ``surface``, a refinement step keeps only the part of its move that lies in the
    local tangent plane: on a sphere of input points the move of each point has no radial
    part, where the same step without the option moves points off the sphere."""
    from training.model import RefineStep

    torch.manual_seed(9)
    gen = torch.Generator().manual_seed(9)
    pts = torch.randn(1, 2000, 3, generator=gen)
    pts = pts / pts.norm(dim=-1, keepdim=True)  # unit sphere: radius = normal direction
    q = pts[:, :40] * 1.02
    feat = torch.randn(1, 40, 5, generator=gen)
    surf = RefineStep(5, 16, surface=True)
    free = RefineStep(5, 16)
    with torch.no_grad():
        for p in surf.mlp[-1].parameters():
            p.normal_(0.0, 0.05)
        free.load_state_dict(surf.state_dict())
        radial = q / q.norm(dim=-1, keepdim=True)
        move = surf(q, feat, pts) - q
        free_move = free(q, feat, pts) - q
        assert move.norm(dim=-1).min() > 1e-3  # it does move
        # tangential: the radial part is what the sampled normal's tilt leaves (a few %)
        assert ((move * radial).sum(-1).abs() / move.norm(dim=-1)).max() < 0.05
        assert ((free_move * radial).sum(-1).abs() / free_move.norm(dim=-1)).max() > 0.1


def test_refine_frame_once_reuses_the_normal_and_gate_of_the_first_step():
    """``refine_frame = "once"``: every step is held to the tangent plane (and gate) estimated
    at Q'₀, so the whole refinement moves each point orthogonally to that normal; "step"
    re-estimates them where each step starts and gives other outputs."""
    from dataclasses import replace

    from training.model import surface_frame

    torch.manual_seed(11)
    cfg = replace(TINY, refine=2, refine_surface=True, refine_gate=True, refine_frame="once")
    net = PCSNet(cfg).double().eval()
    per_step = PCSNet(replace(cfg, refine_frame="step")).double().eval()
    with torch.no_grad():
        for step in net.refine:
            for p in step.mlp[-1].parameters():
                p.normal_(0.0, 0.05)
        per_step.load_state_dict(net.state_dict())
        x = torch.randn(2, TINY.n, 3, dtype=torch.float64)
        x[..., 2] *= 0.1  # a noisy slab: a surface at the kernel's width
        q, q0, _, _ = net.outputs(x)
        _, nrm, gate = surface_frame(q0, x, True)
        move = q - q0
        assert move.norm(dim=-1).max() > 1e-3 and gate.max() > 0.5
        assert (move * nrm).sum(-1).abs().max() < 1e-9
        q_step = per_step.outputs(x)[0]
        assert (q_step - q).abs().max() > 1e-6
    with pytest.raises(ValueError, match="refine_frame"):
        ModelConfig(refine_frame="twice")
    with pytest.raises(ValueError, match="refine_follow"):
        ModelConfig(refine_frame="once", refine_follow=True)


def test_planar_gate_matches_eigenvalues_and_closes_on_strips():
    """``refine_gate``: the smoothstep of λ2/λ3 of the local covariance (numpy's eigvalsh
    as the twin); 1 inside a disc of input points, 0 along a thin strip."""
    from training.model import REFINE_GATE, local_moments, normal_of, planar_gate

    rng = np.random.default_rng(4)
    disc = rng.uniform(-1, 1, (4000, 2))
    disc = disc[np.hypot(*disc.T) < 1]
    disc = np.c_[disc, rng.normal(0, 0.01, len(disc))]
    strip = np.c_[
        rng.uniform(-1, 1, 2000), rng.uniform(-0.03, 0.03, 2000), rng.normal(0, 0.01, 2000)
    ]
    for pts, want_gate in ((disc, 1.0), (strip, 0.0)):
        q = pts[rng.choice(len(pts), 16, replace=False)]
        qt, pt = (torch.tensor(a[None], dtype=torch.float32) for a in (q, pts))
        cov = local_moments(qt, pt, 0.25)[1]
        gate = planar_gate(cov, normal_of(cov))[0, :, 0].numpy()
        lam = np.linalg.eigvalsh(cov[0].double().numpy())
        lo, hi = REFINE_GATE
        t = np.clip((lam[:, 1] / lam[:, 2] - lo) / (hi - lo), 0, 1)
        np.testing.assert_allclose(gate, t * t * (3 - 2 * t), atol=1e-3)
        assert np.all(np.abs(gate - want_gate) < 0.01)


def test_follow_refine_step_keeps_the_height_above_a_curved_surface():
    """With ``follow``, a moved point is put back at the height it had above the local input
    surface: on a unit sphere of input points, points 0.02 above it stay 0.02 above it after
    large moves (up to the kernel's sagitta error), where the tangential move alone leaves
    the sphere by its sagitta."""
    from training.model import RefineStep

    gen = torch.Generator().manual_seed(10)
    pts = torch.randn(1, 3000, 3, generator=gen)
    pts = pts / pts.norm(dim=-1, keepdim=True)
    q = pts[:, :40] * 1.02
    feat = torch.randn(1, 40, 5, generator=gen)
    follow = RefineStep(5, 16, surface=True, follow=True)
    with torch.no_grad():
        for p in follow.mlp[-1].parameters():
            p.normal_(0.0, 0.05, generator=gen)
        tangent = RefineStep(5, 16, surface=True)
        tangent.load_state_dict(follow.state_dict())
        moved = follow(q, feat, pts)
        assert (moved - q).norm(dim=-1).mean() > 0.05
        off = (moved.norm(dim=-1) - 1.02).abs()
        off_tangent = (tangent(q, feat, pts).norm(dim=-1) - 1.02).abs()
        assert off.max() < 0.01 and off_tangent.max() > 2 * off.max()


def test_the_saliency_loss_weights_average_one_and_sharpen_with_the_power():
    from training.train import saliency_weights

    sal = np.array([[0.5, 1.0, 2.0, 4.0]], dtype=np.float32)
    one = saliency_weights(sal)
    assert one.dtype == np.float32 and one.shape == sal.shape
    assert np.allclose(one, sal / sal.mean()) and np.isclose(one.mean(), 1.0)
    two = saliency_weights(sal, 2.0)
    assert np.isclose(two.mean(), 1.0)
    assert np.allclose(two, sal**2 / (sal**2).mean())
    assert two[0, -1] / two[0, 0] == pytest.approx((one[0, -1] / one[0, 0]) ** 2)


def test_scan_like_patches_pair_the_scan_with_clean_samples_where_it_saw_the_surface():
    pytest.importorskip("open3d")
    from training.data import DataConfig, augment_pairs, mesh_scan_patches, synthetic_meshes

    cfg = DataConfig(points_per_mesh=6000, patches_per_mesh=24, n=128, scan_noise_max=0.01)
    _, v, f = synthetic_meshes()[0]  # the unit sphere: every clean sample lies on it
    noisy, clean, scale = mesh_scan_patches(v, f, cfg, 10, seed=3)
    assert noisy.shape == clean.shape == (len(scale), 128, 3) and 0 < len(scale) <= 10
    assert noisy.dtype == clean.dtype == np.float32
    # both in the noisy patch's frame: its farthest point at 1, the targets about as far
    assert np.allclose(np.linalg.norm(noisy, axis=2).max(axis=1), 1.0, atol=1e-5)
    assert np.linalg.norm(clean, axis=2).max() < 1.6
    # the scan's cells at the i.i.d. patches' scale (24 cells on a sphere of radius 1)
    assert 0.25 < float(np.median(scale)) < 0.6
    # the targets lie near the inputs: the same cell, the seen part of the surface
    near = [
        np.linalg.norm(c[:, None] - x[None], axis=2).min(axis=1).mean()
        for x, c in zip(noisy, clean, strict=True)
    ]
    assert max(near) < 0.25
    # augment_pairs turns both sides alike: each pair's distances are kept
    rng = np.random.default_rng(0)
    x, t = augment_pairs(noisy, clean, rng, canonical=True)
    before = np.linalg.norm(noisy[:, :5, None] - clean[:, None, :5], axis=3)
    after = np.linalg.norm(x[:, :5, None] - t[:, None, :5], axis=3)
    assert np.allclose(before, after, atol=1e-5)


def test_a_smoke_run_with_scan_like_patches_trains_and_caches_them(tmp_path):
    pytest.importorskip("open3d")
    from training.train import load_config, train

    cfg = load_config("training/configs/smoke.toml")
    cfg.run.out_dir = str(tmp_path / "ck")
    cfg.run.cache_dir = str(tmp_path / "cache")
    cfg.run.steps = 4
    cfg.run.steps_per_epoch = 2
    cfg.data.scan_patches_per_mesh = 6
    summary = train(cfg, quiet=True)
    assert summary["steps"] == 4 and np.isfinite(summary["final"]["val_chamfer"])
    caches = sorted(p.name for p in (tmp_path / "cache").glob("*.npz"))
    assert len(caches) == 2 and caches[0].startswith("scan-train-")
    # the i.i.d. patches keep the key they have without scan-like patches
    from training.data import DataConfig, cache_key

    plain = DataConfig(**{**cfg.data.__dict__, "scan_patches_per_mesh": 0})
    assert cache_key(plain, "train", "synthetic") == cache_key(cfg.data, "train", "synthetic")
    assert cache_key(cfg.data, "train", "synthetic", scan=True) != cache_key(
        cfg.data, "train", "synthetic"
    )
