"""The grid's k-nearest-neighbour search against scipy's tree and a brute-force scan."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcsnet import neighbours
from pcsnet.neighbours import Grid

pytestmark = pytest.mark.skipif(neighbours._NATIVE is None, reason="pcsnet._fits not built")


def _sphere(n: int, seed: int, noise: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p + rng.normal(0.0, noise, p.shape)


def _brute(points: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest (squared distance, row) pairs of each query, summed axis by axis."""
    d2 = np.zeros((len(queries), len(points)))
    for a in range(3):
        d2 += (queries[:, a, None] - points[None, :, a]) ** 2
    rows = np.broadcast_to(np.arange(len(points)), d2.shape)
    order = np.lexsort((rows, d2), axis=1)[:, :k]
    return np.sqrt(np.take_along_axis(d2, order, axis=1)), order


@pytest.mark.parametrize("k", [1, 2, 9, 24, 68])
def test_the_tree_s_neighbours_and_distances_to_the_bit(k):
    pts = _sphere(20_000, 0, noise=0.005)
    queries = _sphere(3_000, 1, noise=0.02)
    grid = Grid(pts)
    assert grid.cells > 1
    d0, i0 = cKDTree(pts).query(queries, k=k)
    d1, i1 = grid.query(queries, k=k)
    assert d1.shape == d0.shape and i1.shape == i0.shape  # (Q,) each for k = 1
    assert np.array_equal(d1, d0)
    assert np.array_equal(i1, i0)


@pytest.mark.parametrize("k", [24, 83, 192])
def test_cells_sized_for_k_give_the_same_neighbours(k):
    """A grid built for queries of k neighbours (larger cells) answers exactly as the default
    one and the tree, in spatial and in random query order."""
    pts = _sphere(20_000, 2, noise=0.005)
    queries = _sphere(2_000, 3, noise=0.01)
    ordered = queries[cKDTree(queries).indices]
    sized = Grid(pts, neighbours.cell_points_for(k))
    assert sized.cells < Grid(pts).cells
    for q in (queries, ordered):
        d0, i0 = cKDTree(pts).query(q, k=k)
        d1, i1 = sized.query(q, k=k)
        assert np.array_equal(d1, d0) and np.array_equal(i1, i0)


def test_cell_points_for_k_stay_within_their_bounds():
    assert neighbours.cell_points_for(0) == neighbours.CELL_POINTS
    assert neighbours.cell_points_for(4) == neighbours.CELL_POINTS
    assert neighbours.cell_points_for(42) == 21.0
    assert neighbours.cell_points_for(10_000) == neighbours.CELL_POINTS_MOST


def test_ties_go_to_the_smaller_row_as_a_brute_force_scan_orders_them():
    # a lattice: many points at exactly the same distance from a lattice query
    axis = np.arange(8, dtype=np.float64)
    pts = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[np.random.default_rng(2).permutation(len(pts))]
    queries = np.array([[3.0, 3.0, 3.0], [0.0, 0.0, 0.0], [3.5, 3.5, 3.5], [7.0, 2.0, 5.0]])
    for k in (1, 7, 19, 27, 64):
        d, i = Grid(pts).query(queries, k=k)
        bd, bi = _brute(pts, queries, k)
        assert np.array_equal(np.reshape(d, bd.shape), bd)
        assert np.array_equal(np.reshape(i, bi.shape), bi)


def test_queries_far_from_every_cell_are_still_exact():
    pts = _sphere(5_000, 3)
    far = np.array([[40.0, 0.0, 0.0], [0.0, -300.0, 5.0], [1e6, 1e6, 1e6], [0.0, 0.0, 1.5]])
    d0, i0 = cKDTree(pts).query(far, k=5)
    d1, i1 = Grid(pts).query(far, k=5)
    assert np.array_equal(d1, d0) and np.array_equal(i1, i0)


def test_flat_collinear_and_tiny_inputs():
    rng = np.random.default_rng(4)
    plane = np.c_[rng.random((3_000, 2)), np.zeros(3_000)]
    line = np.c_[rng.random(500), np.zeros(500), np.zeros(500)]
    single = np.array([[0.5, -1.0, 2.0]])
    for pts in (plane, line, single):
        q = pts[: min(len(pts), 200)] + rng.normal(0.0, 0.01, (min(len(pts), 200), 3))
        k = min(len(pts), 12)
        d, i = Grid(pts).query(q, k=k)
        bd, bi = _brute(pts, q, k)
        assert np.array_equal(np.reshape(d, bd.shape), bd)
        assert np.array_equal(np.reshape(i, bi.shape), bi)
    d, i = Grid(single).query(single, k=1)
    assert d.shape == (1,) and d[0] == 0.0 and i[0] == 0


def test_threads_and_the_tree_fallback_give_the_same_answer(monkeypatch):
    pts = _sphere(30_000, 5, noise=0.01)
    q = _sphere(20_000, 6, noise=0.01)
    one = Grid(pts).query(q, k=16, workers=1)
    every = Grid(pts).query(q, k=16, workers=-1)
    monkeypatch.setattr(neighbours, "_NATIVE", None)
    fallback = Grid(pts)
    assert fallback.cells == 0  # no grid: the tree answers
    tree = fallback.query(q, k=16, workers=-1)
    for a, b, c in zip(one, every, tree, strict=True):
        assert np.array_equal(a, b) and np.array_equal(a, c)


def test_searches_from_several_threads_share_the_pool_and_a_forked_child_makes_its_own():
    import os
    from concurrent.futures import ThreadPoolExecutor

    pts = _sphere(30_000, 7, noise=0.01)
    grids = [Grid(pts), Grid(pts, neighbours.cell_points_for(24))]
    qs = [_sphere(12_000, 8 + i, noise=0.01) for i in range(4)]
    alone = [grids[i % 2].query(q, k=12, workers=1) for i, q in enumerate(qs)]
    with ThreadPoolExecutor(4) as callers:  # four callers at once, each with two workers
        shared = list(callers.map(lambda i: grids[i % 2].query(qs[i], k=12, workers=2), range(4)))
    for (d0, i0), (d1, i1) in zip(alone, shared, strict=True):
        assert np.array_equal(d0, d1) and np.array_equal(i0, i1)
    assert 2 in neighbours._POOLS  # kept for the next search
    if not hasattr(os, "fork"):
        return
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its searches must not wait on the parent's threads
        import signal

        signal.alarm(30)  # a child stuck on them dies, and the parent reads no answer
        ok = 0
        try:
            d, i = grids[0].query(qs[0], k=12, workers=2)
            ok = int(np.array_equal(d, alone[0][0]) and np.array_equal(i, alone[0][1]))
        finally:
            os.write(write, bytes([ok]))
            os._exit(0)
    os.close(write)
    answer = os.read(read, 1)
    os.waitpid(pid, 0)
    assert answer == b"\x01"


def test_the_cell_count_is_capped_over_a_wide_box(monkeypatch):
    monkeypatch.setattr(neighbours, "BOX_CELLS", 4096)
    rng = np.random.default_rng(7)
    pts = np.concatenate([_sphere(20_000, 8), rng.normal(0.0, 50.0, (20, 3))])
    grid = Grid(pts)
    assert grid.cells <= 4096
    q = _sphere(500, 9)
    d0, i0 = cKDTree(pts).query(q, k=10)
    d1, i1 = grid.query(q, k=10)
    assert np.array_equal(d1, d0) and np.array_equal(i1, i0)


def test_a_k_outside_the_points_is_refused():
    grid = Grid(_sphere(100, 10))
    with pytest.raises(ValueError, match="k must be from 1 to 100"):
        grid.query(np.zeros((1, 3)), k=101)
    with pytest.raises(ValueError, match="k must be from 1 to 100"):
        grid.query(np.zeros((1, 3)), k=0)


def test_coincident_or_unbounded_points_fall_back_to_the_tree():
    same = np.ones((50, 3))
    wide = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1e308, 0.0, 0.0], [-1e308, 1.0, 0.0]])
    for pts in (same, wide):
        grid = Grid(pts)
        assert grid.cells == 0  # no grid was built: the tree answers
        q = pts[:3] + 0.5
        d0, i0 = cKDTree(pts).query(q, k=2)
        d1, i1 = grid.query(q, k=2)
        assert np.array_equal(d1, d0) and np.array_equal(i1, i0)


def test_the_spatial_order_is_a_permutation_that_keeps_neighbours_together():
    pts = _sphere(20_000, seed=5, noise=0.01)
    order = neighbours.spatial_order(pts)
    assert order.dtype == np.int64
    assert np.array_equal(np.sort(order), np.arange(len(pts)))
    # consecutive points along the curve lie a few spacings apart (about 2 and 3 here:
    # median and mean), those of the random input about a sphere's width (80)
    step = np.linalg.norm(np.diff(pts[order], axis=0), axis=1)
    spacing = cKDTree(pts).query(pts, k=2)[0][:, 1].mean()
    assert np.median(step) < 3.0 * spacing
    assert step.mean() < 5.0 * spacing
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).mean() > 40.0 * spacing
    # the same points give the same order; a coarser cell gives another
    assert np.array_equal(neighbours.spatial_order(pts.copy()), order)
    assert not np.array_equal(neighbours.spatial_order(pts, cell=0.5), order)


def test_the_spatial_order_of_degenerate_points_is_the_row_order():
    wide = np.array([[0.0, 0.0, 0.0], [1e308, 0.0, 0.0], [-1e308, 0.0, 0.0]])
    for pts in (np.zeros((0, 3)), np.ones((1, 3)), np.ones((7, 3)), wide):
        assert np.array_equal(neighbours.spatial_order(pts), np.arange(len(pts)))
