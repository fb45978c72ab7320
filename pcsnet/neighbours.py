"""Exact k-nearest-neighbour search over a grid of cells, for the pipeline's hot searches.

:class:`Grid` answers ``query(x, k)`` as ``scipy.spatial.cKDTree.query`` does (distances
ascending, rows; 1-D arrays for k = 1) through the C search of ``pcsnet._fits`` (grid.c):
the points grouped by cell, each query visiting the cells around its own in the order of a
lower bound of their distance and stopping once no cell can hold a nearer point. On the
surface clouds of the pipeline, queried in spatial order, it runs 1.2 to 2 times as fast as
the tree (150K and 10M points, k from 1 to 68) and builds 1.7 to 4 times as fast; queries in
random order gain nothing. The neighbours are the exact k nearest, ties broken by the smaller row,
and the distances are summed as the tree sums them, so they agree to the bit. A query the
grid cannot resolve within its reach (a point far from every cell) is answered by a
``cKDTree`` of the same points, built when first needed; so is every query when the C
build is missing (``PCSNET_FITS=numpy``, or a build without the extension).
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.native import fits_module
from pcsnet.sampling import as_points, column_max, column_min, search_tree

# points per occupied cell the build aims at by default, and at least: the cells a query
# visits against the points it measures (150K points, k from 1 to 68 in random order: 4 to
# 12 within the machine's noise of one another; 10M, the projection's queries: 5 no slower
# than 10 and 16). Queries in spatial order of up to 64 neighbours gain from larger cells:
# cell_points_for, pcsnet.project.SHARED_K
CELL_POINTS = 5.0
# a search built for one k: cells of about k / 2 points (within CELL_POINTS and
# CELL_POINTS_MOST) visit fewer cells per query (150K points, in spatial order: k = 42
# 24% and k = 83 over the projection's cell centroids 40% faster than at CELL_POINTS)
CELL_POINTS_MOST = 64.0
REACH = 12  # the offsets a query may visit reach this many cells from its own
BOX_CELLS = 1 << 24  # cells of the dense index over the points' box at most (64 MB)
_QUERY_CHUNK = 8192  # queries per C call at most: the threads split the work in such chunks
_QUERY_MIN = 256  # and at least this many, where there are that many


_NATIVE = fits_module("grid_build")

# worker pools of the searches, one per thread count, made on first use and kept: a pool per
# query would start and join its threads on every call, and each start waits for the GIL
# held by the pipeline's other threads (a 150K run makes 16 such searches; its thread starts
# took 34 ms with a pool per query, 15 ms with these). Its tasks are C searches of disjoint
# rows, so callers on several threads may share it
_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _pool(threads: int) -> ThreadPoolExecutor:
    """The process's pool of ``threads`` search workers."""
    with _POOLS_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="pcsnet-grid")
            _POOLS[threads] = pool
        return pool


def _after_fork() -> None:
    """A forked child has none of its parent's worker threads: it makes its own pools."""
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork)


def _spread_bits(c: np.ndarray) -> np.ndarray:
    """The low 21 bits of each of ``c : (N,) int64`` spread to every third bit (a Morton
    code's share of one axis)."""
    x = c.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in (
        (32, 0x1F00000000FFFF),
        (16, 0x1F0000FF0000FF),
        (8, 0x100F00F00F00F00F),
        (4, 0x10C30C30C30C30C3),
        (2, 0x1249249249249249),
    ):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def spatial_order(points: np.ndarray, cell: float = 0.0) -> np.ndarray:
    """A permutation ``(N,) int64`` of ``points : (N, 3)`` along a Z-order (Morton) curve
    over cells of edge ``cell`` (0: about :data:`CELL_POINTS` points per cell of a surface
    in the points' box), ties in row order. Queries made in this order visit the same cells
    one after another: a search of random-order points answers them 1.5 to 2 times as fast
    (150K and 1M points, k = 1 and 48)."""
    pts = as_points(points)
    if len(pts) < 2:
        return np.arange(len(pts), dtype=np.int64)
    lo, hi = column_min(pts), column_max(pts)
    with np.errstate(over="ignore", invalid="ignore"):
        diag = float(np.linalg.norm(hi - lo))
    if not (diag > 0 and math.isfinite(diag)):  # one place, or coordinates past float range
        return np.arange(len(pts), dtype=np.int64)
    if not cell > 0:
        cell = diag * math.sqrt(CELL_POINTS / len(pts))
    # 21 bits per axis: coarser cells where the box spans more than 2^21 of them
    cell = max(float(cell), float(np.max(hi - lo)) / float((1 << 21) - 1))
    code = np.zeros(len(pts), dtype=np.uint64)
    for axis in range(3):
        c = np.floor((pts[:, axis] - lo[axis]) / cell).astype(np.int64)
        code |= _spread_bits(c) << np.uint64(axis)
    return np.argsort(code, kind="stable").astype(np.int64, copy=False)


def cell_points_for(k: int) -> float:
    """Points per cell for a :class:`Grid` queried with ``k`` neighbours (0: not known, the
    default :data:`CELL_POINTS`)."""
    return float(min(CELL_POINTS_MOST, max(CELL_POINTS, 0.5 * k)))


class Grid:
    """Exact k-nearest-neighbour search over ``points : (N, 3)`` (see the module
    docstring). ``data`` is the points as float64, ``n`` their count."""

    def __init__(self, points: np.ndarray, cell_points: float = CELL_POINTS):
        self.data = as_points(points)
        self.n = len(self.data)
        self._tree: cKDTree | None = None
        self._grid = None
        self.cell = 0.0
        self.cells = 0
        if _NATIVE is None or self.n == 0:
            return
        lo, hi = column_min(self.data), column_max(self.data)
        with np.errstate(over="ignore", invalid="ignore"):
            diag = float(np.linalg.norm(hi - lo))
        if not (diag > 0 and math.isfinite(diag)):  # one point, or coordinates the tree takes
            return
        # a surface whose area is about its box's squared diagonal; the count of cells then
        # corrects the edge once (on a surface the points per cell grow as the edge squared)
        cell = diag * math.sqrt(cell_points / self.n)
        # the least edge whose box has at most BOX_CELLS cells (floor(span / edge) + 1 per
        # axis)
        span = hi - lo
        least = float(np.prod(np.maximum(span, diag * 1e-9)) / BOX_CELLS) ** (1.0 / 3.0)
        while np.prod(np.floor(span / least) + 1.0) > BOX_CELLS:
            least *= 1.05
        for attempt in range(2):
            cell = max(cell, least)
            self._grid, self.cells = _NATIVE.grid_build(self.data, self.n, cell, REACH, BOX_CELLS)
            self.cell = cell
            per_cell = self.n / self.cells
            wanted = max(cell * math.sqrt(cell_points / per_cell), least)
            if attempt or 0.5 * cell_points <= per_cell <= 2.0 * cell_points or wanted == cell:
                break
            self._grid = None
            cell = wanted

    def _fallback(self) -> cKDTree:
        if self._tree is None:
            self._tree = search_tree(self.data)
        return self._tree

    def query(self, x: np.ndarray, k: int = 1, workers: int = 1):
        """Distances ``(Q, k)`` ascending and rows ``(Q, k)`` of the ``k`` points nearest
        each of ``x : (Q, 3)`` (``(Q,)`` each for k = 1, as ``cKDTree.query`` gives them);
        ``workers`` threads (-1: one per core). Needs 1 <= k <= N."""
        q = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        k = int(k)
        if not 1 <= k <= self.n:
            raise ValueError(f"k must be from 1 to {self.n}, got {k}")
        if self._grid is None:
            return self._fallback().query(q, k=k, workers=workers)
        dist = np.empty((len(q), k))
        rows = np.empty((len(q), k), dtype=np.int64)
        resolved = np.empty(len(q), dtype=np.uint8)

        threads = (os.cpu_count() or 1) if workers == -1 else max(1, int(workers))
        # consecutive queries in one call: each starts from its predecessor's k-th distance
        step = max(_QUERY_MIN, min(_QUERY_CHUNK, -(-len(q) // threads)))

        def run(lo: int) -> int:
            hi = min(lo + step, len(q))
            args = (q[lo:hi], hi - lo, k, dist[lo:hi], rows[lo:hi], resolved[lo:hi])
            return _NATIVE.grid_query(self._grid, *args)

        starts = range(0, len(q), step)
        if threads > 1 and len(starts) > 1:
            unresolved = sum(_pool(threads).map(run, starts))
        else:
            unresolved = sum(map(run, starts))
        if unresolved:
            todo = np.flatnonzero(resolved == 0)
            d, r = self._fallback().query(q[todo], k=k, workers=workers)
            dist[todo], rows[todo] = np.reshape(d, (-1, k)), np.reshape(r, (-1, k))
        if k == 1:
            return dist[:, 0], rows[:, 0]
        return dist, rows
