"""Fast paths against their slow, obviously-correct twins on small random inputs:
weighted sample elimination, scaled trimming, Lloyd seeds and the merge of patch outputs.

The twins compute the same definitions by full scans (O(N²)). All four algorithms are
deterministic, so results must be equal exactly; the only difference allowed between the
two sides is floating-point summation order (bincount against a plain sum), which on random
inputs never decides a choice."""

from __future__ import annotations

import numpy as np
import pytest

from pcsnet import patches, sampling
from pcsnet.pipeline import SimplifyParams, merge_patches


def _surface(n: int, seed: int) -> np.ndarray:
    """(n, 3) random points on a bumpy sheet, denser on one side."""
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) ** np.array([1.0, 1.6])
    z = 0.1 * np.sin(6.0 * xy[:, 0]) * np.cos(4.0 * xy[:, 1])
    return np.c_[xy, z]


# --- weighted sample elimination ------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("share", [0.9, 0.5, 0.2])
def test_eliminate_equals_the_one_at_a_time_greedy(seed, share):
    pts = _surface(240, seed)
    m = int(share * len(pts))
    fast = sampling.eliminate(pts, m)
    np.testing.assert_array_equal(fast, sampling.eliminate_naive(pts, m))


def test_eliminate_equals_the_greedy_with_isolated_points():
    # a clump and far, weightless points: ties at weight 0 go to the higher index
    rng = np.random.default_rng(3)
    clump = rng.normal(scale=0.01, size=(40, 3))
    far = rng.uniform(5.0, 50.0, size=(25, 3))
    pts = np.concatenate([far[:10], clump, far[10:]])
    for m in (60, 30, 12, 5):
        fast = sampling.eliminate(pts, m)
        np.testing.assert_array_equal(fast, sampling.eliminate_naive(pts, m), err_msg=f"m={m}")


# --- scaled trimming (adaptive mode's merge) -----------------------------------------------


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("share", [0.9, 0.5, 0.1])
def test_scaled_trim_equals_its_brute_force_twin(seed, share):
    pts = _surface(200, seed)
    scale = np.random.default_rng(seed + 100).uniform(0.5, 2.0, len(pts))
    m = max(1, int(share * len(pts)))
    fast = sampling.scaled_trim(pts, scale, m)
    np.testing.assert_array_equal(fast, sampling.scaled_trim_naive(pts, scale, m))


def test_scaled_trim_equals_its_twin_with_exact_duplicates():
    # a duplicate's nearest other point is its twin at distance 0
    for seed in range(4):
        pts = _surface(150, seed)
        pts = np.concatenate([pts, pts[:40]])
        scale = np.random.default_rng(seed).uniform(0.5, 2.0, len(pts))
        for m in (150, 100, 30):
            fast = sampling.scaled_trim(pts, scale, m)
            np.testing.assert_array_equal(fast, sampling.scaled_trim_naive(pts, scale, m))


# --- Lloyd steps on the seeds ---------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("iterations", [1, 3, 8])
def test_lloyd_seeds_equal_their_brute_force_twin(seed, iterations):
    pts = _surface(600, seed)
    start = sampling.farthest_point_sampling(pts, 12, seed)
    fast = patches.lloyd_seeds(pts, start, iterations, seed)
    np.testing.assert_array_equal(fast, patches.lloyd_seeds_naive(pts, start, iterations, seed))


def test_lloyd_seeds_on_a_subsample_equal_their_twin(monkeypatch):
    # the subsample path (large clouds) at a size the twin can afford
    monkeypatch.setattr(patches, "LLOYD_MIN_POINTS", 200)
    monkeypatch.setattr(patches, "LLOYD_POINTS_PER_CELL", 20)
    pts = _surface(900, 7)
    start = sampling.farthest_point_sampling(pts, 10, 7)
    fast = patches.lloyd_seeds(pts, start, 4, 7)
    assert not np.array_equal(fast, start)
    np.testing.assert_array_equal(fast, patches.lloyd_seeds_naive(pts, start, 4, 7))


# --- weighted Voronoi cells (adaptive mode) --------------------------------------------------


def voronoi_assign_weighted_naive(points, seeds, radii):
    """argmin_j |p − s_j| / r_j over every seed."""
    d = np.linalg.norm(points[:, None, :] - seeds[None, :, :], axis=2)
    return (d / radii[None, :]).argmin(axis=1)


@pytest.mark.parametrize("seed", range(4))
def test_weighted_cells_are_the_argmin_over_every_seed(seed):
    # radii spanning 4x, as adaptive mode's clip allows: a big disk well beyond the 8 nearest
    # seeds can still win
    pts = _surface(3000, seed)
    seeds = pts[sampling.farthest_point_sampling(pts, 60, seed)]
    radii = np.random.default_rng(seed).choice([0.5, 2.0], len(seeds))
    fast = patches.voronoi_assign_weighted(pts, seeds, radii)
    np.testing.assert_array_equal(fast, voronoi_assign_weighted_naive(pts, seeds, radii))


# --- merge of the patch outputs -------------------------------------------------------------


def merge_patches_naive(
    unit: np.ndarray,
    cand: np.ndarray,
    owner: np.ndarray,
    seed_points: np.ndarray,
    m_target: int,
    params: SimplifyParams,
    radii: np.ndarray | None = None,
) -> np.ndarray:
    """Twin of :func:`pcsnet.pipeline.merge_patches` by full scans: own-cell filter (the
    weighted cell over every seed), near-duplicates dropped in index order against the
    points kept before them, then the naive trim twins (or the exact count's fill)."""
    rel = None if radii is None else radii / float(np.median(radii))
    if params.keep_own_cell and len(seed_points) > 1:
        d = np.linalg.norm(cand[:, None, :] - seed_points[None, :, :], axis=2)
        nearest = (d if radii is None else d / radii[None, :]).argmin(axis=1)
        cand, owner = cand[nearest == owner], owner[nearest == owner]
    if len(cand) > 1:
        d = np.linalg.norm(cand[:, None, :] - cand[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        tol = 0.25 * float(np.median(d.min(axis=1)))
        tol *= 1.0 if rel is None else min(1.0, float(rel.min()))
        kept: list[int] = []
        for i in range(len(cand)):
            if all(d[i, j] > tol for j in kept):
                kept.append(i)
        cand, owner = cand[kept], owner[kept]
    if rel is not None and len(cand) > m_target:
        return cand[sampling.scaled_trim_naive(cand, rel[owner], m_target)]
    if params.trim == "elimination" and len(cand) > m_target:
        return cand[sampling.eliminate_naive(cand, m_target)]
    if len(cand) > m_target:
        return cand[np.sort(sampling.farthest_point_sampling_naive(cand, m_target, params.seed))]
    if len(cand) == m_target:
        return cand
    return np.concatenate(
        [cand, unit[sampling.greedy_fill_naive(cand, unit, m_target - len(cand))]]
    )


def _patch_outputs(seed: int, k: int, m: int, jitter: float):
    """A cloud, k seeds and k·m candidates scattered around the seeds, as a network's patch
    outputs would be (some leave their own cell, some nearly coincide)."""
    rng = np.random.default_rng(seed)
    unit = _surface(800, seed)
    seeds = unit[sampling.farthest_point_sampling(unit, k, seed)]
    owner = np.repeat(np.arange(k), m)
    cand = seeds[owner] + rng.normal(scale=jitter, size=(k * m, 3)) * np.array([1, 1, 0.2])
    near = rng.choice(len(cand), len(cand) // 20, replace=False)  # near-duplicates
    cand[near[1:]] = cand[near[:-1]] + 1e-5
    return unit, cand, owner, seeds


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize(
    ("trim", "m_target"), [("elimination", 150), ("fps", 150), ("elimination", 400)]
)
def test_merge_equals_its_twin_in_uniform_mode(seed, trim, m_target):
    unit, cand, owner, seeds = _patch_outputs(seed, k=12, m=24, jitter=0.08)
    params = SimplifyParams(points=m_target, trim=trim, seed=seed)
    fast, stats = merge_patches(unit, cand, owner, seeds, m_target, params)
    assert len(fast) == m_target
    if m_target > stats["after_filter"]:
        assert stats["filled"] == m_target - stats["after_filter"]
    naive = merge_patches_naive(unit, cand, owner, seeds, m_target, params)
    np.testing.assert_array_equal(fast, naive)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("k", [8, 30])
def test_merge_equals_its_twin_in_adaptive_mode(seed, k):
    unit, cand, owner, seeds = _patch_outputs(seed, k=k, m=240 // k, jitter=0.1)
    radii = np.random.default_rng(seed).uniform(0.05, 0.2, len(seeds))
    params = SimplifyParams(points=120, mode="adaptive", seed=seed)
    fast, _ = merge_patches(unit, cand, owner, seeds, 120, params, radii)
    np.testing.assert_array_equal(
        fast, merge_patches_naive(unit, cand, owner, seeds, 120, params, radii)
    )


# --- normal orientation along a spanning tree -----------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_orientation_flips_equal_the_parent_by_parent_loop(seed):
    """The flips found by pointer jumping are those of flipping each node to agree with its
    (already flipped) parent, in BFS order, one node at a time."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree
    from scipy.spatial import cKDTree

    from pcsnet.attributes import _flips

    rng = np.random.default_rng(seed)
    pts = rng.random((1500, 3))
    idx = cKDTree(pts).query(pts, k=6)[1]
    rows, cols = np.repeat(np.arange(len(pts)), 5), idx[:, 1:].ravel()
    graph = coo_matrix((rng.random(len(rows)) + 0.01, (rows, cols)), shape=(1500, 1500))
    tree = minimum_spanning_tree(graph.tocsr())
    tree = tree + tree.T
    order, pred = breadth_first_order(tree, int(rng.integers(1500)), directed=False)
    normals = rng.normal(size=(1500, 3))
    loop = normals.copy()
    for node in order[1:]:
        if loop[node] @ loop[pred[node]] < 0:
            loop[node] = -loop[node]
    flip = np.zeros(1500, dtype=bool)
    flip[order] = _flips(normals, order, pred)
    jumped = np.where(flip[:, None], -normals, normals)
    np.testing.assert_array_equal(jumped[order], loop[order])
    assert 0 < flip.sum() < len(order)  # the case flips some nodes, not all


@pytest.mark.skipif(sampling._NATIVE is None, reason="pcsnet._fits not built")
def test_eliminate_rounds_in_c_give_the_numpy_rounds_result(monkeypatch):
    pts = _surface(20_000, 7)
    pts = pts[np.random.default_rng(8).permutation(len(pts))]
    for m in (18_000, 9_000, 2_500):
        fast = sampling.eliminate(pts, m)
        with monkeypatch.context() as mp:
            mp.setattr(sampling, "_NATIVE", None)
            slow = sampling.eliminate(pts, m)
        np.testing.assert_array_equal(fast, slow, err_msg=f"m={m}")
