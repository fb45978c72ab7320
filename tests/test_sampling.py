import numpy as np
import pytest
import trimesh

from pcsnet import sampling


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    return rng.normal(size=(3000, 3))


def test_fps_is_exact_farthest_point_order(cloud):
    """Each chosen point is the farthest from those chosen before it, as in the naive twin."""
    fast = sampling.farthest_point_sampling(cloud, 200, seed=3)
    slow = sampling.farthest_point_sampling_naive(cloud, 200, seed=3)
    assert len(np.unique(fast)) == 200
    for idx in (fast, slow):
        d = ((cloud - cloud[idx[0]]) ** 2).sum(1)
        for i in idx[1:]:
            assert d[i] == pytest.approx(d.max(), rel=1e-5)
            d = np.minimum(d, ((cloud - cloud[i]) ** 2).sum(1))

    def cover(idx):
        return sampling.knn(cloud[idx], cloud, 1)[0].max()

    assert cover(fast) == pytest.approx(cover(slow), rel=0.2)


def test_fps_deterministic(cloud):
    a = sampling.farthest_point_sampling(cloud, 100, seed=7)
    b = sampling.farthest_point_sampling(cloud, 100, seed=7)
    c = sampling.farthest_point_sampling(cloud, 100, seed=8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_fps_rejects_bad_k(cloud):
    with pytest.raises(ValueError, match="k must be"):
        sampling.farthest_point_sampling(cloud, 0, seed=0)
    with pytest.raises(ValueError, match="shape"):
        sampling.farthest_point_sampling(cloud[:, :2], 5, seed=0)


def test_knn_matches_naive(cloud):
    q = cloud[:50] + 0.01
    d1, i1 = sampling.knn(cloud, q, 8)
    d2, i2 = sampling.knn_naive(cloud, q, 8)
    np.testing.assert_allclose(d1, d2, atol=1e-12)
    assert np.array_equal(i1, i2)


def test_sample_surface_on_sphere_is_area_uniform():
    mesh = trimesh.creation.icosphere(subdivisions=4)
    pts, face = sampling.sample_surface(mesh.vertices, mesh.faces, 20000, seed=1)
    assert pts.shape == (20000, 3)
    r = np.linalg.norm(pts, axis=1)
    assert r.max() <= 1.0 + 1e-9 and r.min() > 0.98
    # each octant holds about 1/8 of an area-uniform sample
    octant = (pts > 0).astype(int) @ np.array([1, 2, 4])
    counts = np.bincount(octant, minlength=8)
    assert np.all(np.abs(counts / 20000 - 0.125) < 0.015)
    again, _ = sampling.sample_surface(mesh.vertices, mesh.faces, 20000, seed=1)
    assert np.array_equal(pts, again)


def test_unit_sphere_frame_round_trip(cloud):
    pts = cloud * 40 + 7
    frame = sampling.unit_sphere_frame(pts)
    unit = frame.forward(pts)
    assert np.linalg.norm(unit, axis=1).max() == pytest.approx(1.0)
    np.testing.assert_allclose(frame.inverse(unit), pts, atol=1e-9)


def test_dedupe_exact_and_tolerance():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [1.0005, 0, 0], [2, 0, 0]], float)
    assert sampling.dedupe(pts).tolist() == [0, 1, 3, 4]
    assert sampling.dedupe(pts, tol=0.01).tolist() == [0, 1, 4]


def test_exact_count_trims_and_fills(cloud):
    cand = cloud[:500]
    assert sampling.exact_count(cloud, cand, 300, seed=0).shape == (300, 3)
    filled = sampling.exact_count(cloud, cand, 520, seed=0)
    assert filled.shape == (520, 3)
    np.testing.assert_array_equal(filled[:500], cand)
    # the fill adds input points, each far from what was already kept
    assert len(np.unique(filled, axis=0)) == 520


def test_spacing_cv_orders_regular_below_random():
    g = np.stack(np.meshgrid(np.arange(30), np.arange(30), [0]), -1).reshape(-1, 3).astype(float)
    rnd = np.random.default_rng(0).random((900, 3)) * [30, 30, 0]
    assert sampling.spacing_cv(g) < 1e-9
    assert sampling.spacing_cv(rnd) > 0.3


def test_greedy_fill_matches_naive(cloud):
    kept, pool = cloud[:300], cloud[300:]
    fast = sampling.greedy_fill(kept, pool, 150)
    slow = sampling.greedy_fill_naive(kept, pool, 150)
    assert np.array_equal(fast, slow)


@pytest.mark.parametrize("size", [1e-200, 1.0, 1e200])
def test_unit_sphere_frame_at_extreme_scales(cloud, size):
    frame = sampling.unit_sphere_frame(cloud * size)
    assert np.linalg.norm(frame.forward(cloud * size), axis=1).max() == pytest.approx(1.0)


@pytest.mark.parametrize("dup_share", [0.001, 0.5])
def test_exact_dedupe_keeps_first_occurrences_like_a_naive_scan(dup_share):
    from pcsnet.sampling import dedupe

    rng = np.random.default_rng(4)
    pts = rng.random((4000, 3))
    k = int(dup_share * len(pts))
    pts[rng.choice(len(pts), k, replace=False)] = pts[rng.integers(0, len(pts), k)]
    pts[10] = [0.0, 0.5, 0.5]
    pts[20] = [-0.0, 0.5, 0.5]  # equal to row 10 as a value
    seen, want = set(), []
    for i, row in enumerate(pts):
        key = tuple(float(v) + 0.0 for v in row)
        if key not in seen:
            seen.add(key)
            want.append(i)
    got = dedupe(pts)
    assert got.dtype == np.int64 and got.tolist() == want


def test_eliminate_removes_the_crowding_points():
    """A 40×40 unit grid plus 200 intruders, each 0.1 from a grid point: eliminating back to
    1600 points takes one point of every crowded pair, so no two survivors are closer than
    0.9."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0)), -1).reshape(-1, 2)
    host = rng.choice(len(g), 200, replace=False)
    ang = rng.uniform(0, 2 * np.pi, 200)
    intruders = g[host] + 0.1 * np.c_[np.cos(ang), np.sin(ang)]
    pts = np.c_[np.concatenate([g, intruders]), np.zeros(1800)]
    keep = sampling.eliminate(pts, 1600)
    assert len(keep) == 1600 and np.all(np.diff(keep) > 0)
    d = cKDTree(pts[keep]).query(pts[keep], k=2)[0][:, 1]
    assert d.min() > 0.9
    assert np.array_equal(keep, sampling.eliminate(pts, 1600))  # deterministic
    assert np.array_equal(sampling.eliminate(pts, 1800), np.arange(1800))
    with pytest.raises(ValueError):
        sampling.eliminate(pts, 0)


def test_column_min_and_max_equal_numpys_reductions():
    from pcsnet.sampling import column_max, column_min

    rng = np.random.default_rng(3)
    for a in (
        rng.normal(size=(1000, 3)),
        rng.integers(-50, 50, size=(777, 3)),
        rng.normal(size=(5, 2)).astype(np.float32),
    ):
        np.testing.assert_array_equal(column_min(a), a.min(axis=0))
        np.testing.assert_array_equal(column_max(a), a.max(axis=0))
        assert column_min(a).dtype == a.dtype
    with_nan = rng.normal(size=(10, 3))
    with_nan[4, 1] = np.nan
    np.testing.assert_array_equal(column_min(with_nan), with_nan.min(axis=0))
    with pytest.raises(ValueError):
        column_min(np.empty((0, 3)))


def test_unit_sphere_frame_over_blocks_equals_the_whole_array_formula(monkeypatch):
    from pcsnet import sampling

    pts = np.random.default_rng(4).normal(size=(5000, 3)) * [3.0, 1.0, 0.2] + 7.0
    whole = sampling.unit_sphere_frame(pts)
    monkeypatch.setattr(sampling, "_FRAME_BLOCK", 333)
    blocked = sampling.unit_sphere_frame(pts)
    center = 0.5 * pts.min(axis=0) + 0.5 * pts.max(axis=0)
    offset = pts - center
    big = np.abs(offset).max()
    scale = big * np.sqrt(((offset / big) ** 2).sum(axis=1).max())
    for f in (whole, blocked):
        np.testing.assert_array_equal(f.center, center)
        assert f.scale == scale
