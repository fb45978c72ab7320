"""Point sampling primitives: normalization, surface sampling, farthest point sampling, kNN.

NumPy/SciPy (fpsample, a compiled FPS, is used when importable; the elimination's rounds
run in ``pcsnet._fits`` when it is built). Every random function takes an explicit
``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.native import fits_module

_NATIVE = fits_module("elim_compact")  # the elimination's rounds in C, or None


def as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Validate ``points : (N, 3)`` float array and return it as contiguous float64."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float64)


@dataclass(frozen=True)
class SphereFrame:
    """A similarity transform ``x_unit = (x - center) / scale`` to the unit sphere."""

    center: np.ndarray  # (3,) float64
    scale: float

    def forward(self, points: np.ndarray) -> np.ndarray:
        """Map ``points : (N, 3)`` into the unit-sphere frame."""
        return (np.asarray(points, dtype=np.float64) - self.center) / self.scale

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """Map ``points : (N, 3)`` from the unit-sphere frame back to the original frame."""
        return np.asarray(points, dtype=np.float64) * self.scale + self.center


_FRAME_BLOCK = 1 << 20  # rows per block of unit_sphere_frame's passes


def column_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of a tall ``(N, C)`` array, column by column: the same values, about
    ten times faster than NumPy's reduction across the rows of a narrow array."""
    return np.array([a[:, i].min() for i in range(a.shape[1])], dtype=a.dtype)


def column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of a tall ``(N, C)`` array, column by column (see column_min)."""
    return np.array([a[:, i].max() for i in range(a.shape[1])], dtype=a.dtype)


def unit_sphere_frame(points: np.ndarray) -> SphereFrame:
    """Frame that puts the bounding-box centre of ``points : (N, 3)`` at the origin and the
    farthest point at distance 1 (the bounding sphere about that centre)."""
    pts = as_points(points)
    if len(pts) == 0:
        raise ValueError("points must not be empty")
    center = 0.5 * column_min(pts) + 0.5 * column_max(pts)
    # divide by the largest coordinate first so the squares neither overflow nor underflow;
    # row blocks keep the temporaries small (the same values as over the whole array)
    blocks = range(0, len(pts), _FRAME_BLOCK)
    big = max(float(np.abs(pts[lo : lo + _FRAME_BLOCK] - center).max()) for lo in blocks)
    if big > 0:
        norm2 = max(
            float((((pts[lo : lo + _FRAME_BLOCK] - center) / big) ** 2).sum(axis=1).max())
            for lo in blocks
        )
        scale = big * float(np.sqrt(norm2))
    else:
        scale = 0.0
    if not np.isfinite(scale) or scale <= 0:
        scale = 1.0
    return SphereFrame(center=center, scale=scale)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted i.i.d. random samples on a triangle mesh.

    vertices : (V, 3) float, faces : (F, 3) int. Returns ``points : (n, 3) float64`` and
    ``face_index : (n,) int64`` (the triangle each sample lies on).
    """
    v = as_points(vertices, "vertices")
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F > 0, got {f.shape}")
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError("mesh has zero surface area")
    rng = np.random.default_rng(seed)
    face_index = rng.choice(len(f), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = tri[face_index, 0], tri[face_index, 1], tri[face_index, 2]
    pts = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    return pts, face_index


def farthest_point_sampling(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Indices of ``k`` points chosen by farthest point sampling.

    points : (N, 3) float. Returns ``(k,) int64`` indices, the first chosen at random with
    ``seed``. Uses fpsample's bucket KD-line FPS when available (150K → 15K in ~0.1 s),
    else the exact O(N·k) NumPy loop :func:`farthest_point_sampling_naive`.
    """
    pts = as_points(points)
    n = len(pts)
    if not 0 < k <= n:
        raise ValueError(f"k must be in [1, {n}], got {k}")
    start = int(np.random.default_rng(seed).integers(n))
    if k == n:
        return np.random.default_rng(seed).permutation(n).astype(np.int64)
    if n < 1024:  # the exact loop is fast here, and fpsample needs 2**h <= n
        return farthest_point_sampling_naive(pts, k, seed)
    try:
        import fpsample
    except ImportError:  # pragma: no cover - fpsample is a runtime dependency
        return farthest_point_sampling_naive(pts, k, seed)
    height = 7 if n > 4096 else 5
    idx = fpsample.bucket_fps_kdline_sampling(pts.astype(np.float32), k, h=height, start_idx=start)
    return np.asarray(idx, dtype=np.int64)


def farthest_point_sampling_naive(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Exact FPS, O(N·k): the obviously-correct twin of :func:`farthest_point_sampling`."""
    pts = as_points(points)
    n = len(pts)
    if not 0 < k <= n:
        raise ValueError(f"k must be in [1, {n}], got {k}")
    idx = np.empty(k, dtype=np.int64)
    idx[0] = int(np.random.default_rng(seed).integers(n))
    dist = ((pts - pts[idx[0]]) ** 2).sum(axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, ((pts - pts[idx[i]]) ** 2).sum(axis=1))
    return idx


def knn(points: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours of each query among ``points`` (:class:`pcsnet.neighbours.Grid`).

    points : (N, 3), queries : (Q, 3). Returns ``dist : (Q, k) float64`` (Euclidean, not
    squared) and ``idx : (Q, k) int64``, sorted by distance. A query that is itself in
    ``points`` gets itself as its first neighbour.
    """
    pts = as_points(points)
    q = as_points(queries, "queries")
    if not 0 < k <= len(pts):
        raise ValueError(f"k must be in [1, {len(pts)}], got {k}")
    from pcsnet.neighbours import Grid, cell_points_for  # it builds on this module

    dist, idx = Grid(pts, cell_points_for(k)).query(q, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    return dist, idx.astype(np.int64)


def knn_naive(points: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force twin of :func:`knn` (O(N·Q) memory: small inputs only)."""
    pts = as_points(points)
    q = as_points(queries, "queries")
    d2 = ((q[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return np.sqrt(np.take_along_axis(d2, idx, axis=1)), idx.astype(np.int64)


def nearest_neighbour_spacing(points: np.ndarray) -> np.ndarray:
    """Distance of each point of ``points : (N, 3)`` to its nearest other point, ``(N,)``."""
    dist, _ = knn(points, points, 2)
    return dist[:, 1]


def spacing_cv(points: np.ndarray) -> float:
    """Coefficient of variation (std / mean) of the nearest-neighbour spacing: 0 is perfectly
    regular; i.i.d. samples score about 0.5."""
    s = nearest_neighbour_spacing(points)
    return float(s.std() / max(s.mean(), 1e-12))


def _exact_unique(pts: np.ndarray) -> np.ndarray:
    """Sorted indices of the first occurrence of each distinct row of ``pts : (N, 3)``.

    Rows are sorted by a 64-bit hash of their bits (one sort instead of a three-key
    lexicographic one); rows that share a hash are then compared exactly, so a collision can
    never merge two different points."""
    x = np.ascontiguousarray(pts, dtype=np.float64) + 0.0  # −0.0 → 0.0: equal values, equal bits
    bits = x.view(np.uint64)
    with np.errstate(over="ignore"):
        key = (
            bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)
            ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
            ^ bits[:, 2] * np.uint64(0x165667B19E3779F9)
        )
    sk = np.sort(key)
    if not (sk[1:] == sk[:-1]).any():  # no two rows share a hash: all distinct
        return np.arange(len(x), dtype=np.int64)
    order = np.argsort(key)
    sk = key[order]
    tie = np.flatnonzero(sk[1:] == sk[:-1])
    keep = np.ones(len(x), dtype=bool)
    if len(tie) > len(x) // 8:  # mostly duplicates: one lexicographic sort of everything
        cand = np.arange(len(x))
    elif len(tie):
        # every row in a run of equal keys: exact lexicographic check among them only
        cand = np.unique(np.concatenate([order[tie], order[tie + 1]]))
    else:
        cand = np.empty(0, dtype=np.int64)
    if len(cand):
        sub = x[cand]
        o = np.lexsort((sub[:, 2], sub[:, 1], sub[:, 0]))
        dup = np.zeros(len(cand), dtype=bool)
        dup[o[1:]] = np.all(sub[o[1:]] == sub[o[:-1]], axis=1)
        keep[cand[dup]] = False
    return np.flatnonzero(keep).astype(np.int64, copy=False)


def search_tree(points: np.ndarray) -> cKDTree:
    """A ``cKDTree`` of ``points : (N, 3)``, split at sliding midpoints rather than medians
    and without shrinking each node's box to its points: the same exact neighbours and pairs
    as the default tree, built in 4.6 s against 7.6 s with shrunk boxes at 10M points on a
    surface (about 60% of a median-split build's time), queried as fast."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def dedupe(points: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Indices of the first occurrence of each distinct point of ``points : (N, 3)``.

    With ``tol == 0`` exact duplicates are removed; otherwise points closer than ``tol`` to an
    earlier kept point are dropped. Returned indices are sorted.
    """
    pts = as_points(points)
    if tol <= 0:
        return _exact_unique(pts)
    pairs = search_tree(pts).query_pairs(tol, output_type="ndarray")
    keep = np.ones(len(pts), dtype=bool)
    if len(pairs):
        # drop the later index of each close pair, unless that one was dropped already
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        for i, j in pairs:
            if keep[i]:
                keep[j] = False
    return np.flatnonzero(keep).astype(np.int64)


FILL_POOL = 200_000  # the greedy fill searches at most this many input points


def exact_count(points: np.ndarray, candidates: np.ndarray, m: int, seed: int) -> np.ndarray:
    """Return exactly ``m`` points: trim ``candidates : (C, 3)`` by FPS when C > m, or fill
    from ``points : (N, 3)`` when C < m by greedy farthest-point insertion (each added point is
    the input point farthest from everything kept so far; on large inputs the search runs over
    a random pool of ``FILL_POOL`` input points). Result ``(m, 3) float64``; the candidates
    come first, unchanged, when filling."""
    pts = as_points(points)
    cand = as_points(candidates, "candidates")
    if m <= 0:
        raise ValueError(f"m must be positive, got {m}")
    if len(cand) > m:
        return cand[np.sort(farthest_point_sampling(cand, m, seed))]
    if len(cand) == m:
        return cand
    need = m - len(cand)
    if len(pts) < need:
        raise ValueError(f"cannot fill to {m} points from {len(pts)} inputs")
    if len(cand) == 0:
        return pts[farthest_point_sampling(pts, m, seed)]
    pool = pts
    if len(pts) > FILL_POOL:
        pool = pts[np.random.default_rng(seed).choice(len(pts), FILL_POOL, replace=False)]
    return np.concatenate([cand, pool[greedy_fill(cand, pool, need)]], axis=0)


def eliminate_pairs(
    c: int, m: int, a: np.ndarray, b: np.ndarray, wv: np.ndarray, ident: np.ndarray
) -> np.ndarray:
    """The rounds of :func:`eliminate` over a pair list: ``c`` points, pairs ``(a[i], b[i])``
    (int arrays of point slots, each pair once) adding ``wv[i]`` to both weights, ties
    broken by ``ident : (c,)`` (the higher goes first). Every point whose weight (then
    ident) is above all its living neighbours' and among the ``left − m`` heaviest goes in
    the same round, until ``m`` are left. Returns the living mask ``(c,) bool``."""
    a_later = ident[a] > ident[b]
    w = np.bincount(a, wv, c) + np.bincount(b, wv, c)
    alive = np.ones(c, dtype=bool)
    left = c
    native = _NATIVE
    while left > m:
        # a point is a local maximum when no living neighbour outranks it (weight, then index)
        top = alive.copy()
        if native is not None:  # the same marks and sums in C, one pass over the pairs
            native.elim_losers(len(a), c, a, b, w, a_later, top)
        else:
            wa, wb = w[a], w[b]
            a_wins = (wa > wb) | ((wa == wb) & a_later)
            top[np.where(a_wins, b, a)] = False
        # ... and among the `surplus` heaviest (weight, then index): the one-at-a-time
        # greedy would take them before any lighter point (a lighter local maximum may still
        # drop out of the top once its crowded neighbours have gone); the surplus-th heaviest
        # living point is found by a partition, not a sort
        surplus = left - m
        heavy = alive
        if surplus < left:
            wl = w[alive]
            thr = np.partition(wl, left - surplus)[left - surplus]
            tied = np.sort(ident[alive & (w == thr)])
            thr_id = tied[len(tied) - (surplus - int((wl > thr).sum()))]
            heavy = (w > thr) | ((w == thr) & (ident >= thr_id))
        gone = np.flatnonzero(top & heavy)
        alive[gone] = False
        left -= len(gone)
        # only the pairs of two living points stay; the weights are summed afresh over them:
        # subtracting the removed points' shares leaves rounding residues that break exact
        # ties (an isolated pair, a point left without neighbours), which go by index
        if native is not None:
            kept = native.elim_compact(len(a), c, a, b, wv, a_later, alive, w)
            a, b, wv, a_later = a[:kept], b[:kept], wv[:kept], a_later[:kept]
            continue
        keep = alive[a] & alive[b]
        a, b, wv, a_later = a[keep], b[keep], wv[keep], a_later[keep]
        w = np.bincount(a, wv, c) + np.bincount(b, wv, c)
    return alive


def eliminate(candidates: np.ndarray, m: int, alpha: float = 8.0, pair_weights=None) -> np.ndarray:
    """Sorted indices ``(m,) int64`` of the ``candidates : (C, 3)`` kept by weighted sample
    elimination (Yuksel 2015): every point carries the weight Σ_j (1 − d_ij / 2r)^alpha over
    its neighbours closer than 2r (r: the spacing m points would have, estimated from the
    candidates' own median spacing), and the most crowded points are removed until m remain,
    each removal lowering its neighbours' weights. Removals run in rounds: every point whose
    weight (ties: the higher index) is above all its living neighbours' can go in the same
    round, so the result equals the one-at-a-time greedy's (:func:`eliminate_naive`): a round
    takes only local maxima among the heaviest surplus points, which the greedy removes too.
    Where FPS trimming keeps the points that cover the holes and lets
    the surplus fall anywhere, this takes the surplus out where the points crowd; it evens a
    merged set whose patches came out at slightly different densities. ``pair_weights``,
    when given, is called with the candidate indices ``(i, j)`` of every pair within 2r and
    returns a factor per pair ``(P,)`` that scales its contribution to both weights.
    Deterministic."""
    cand = as_points(candidates, "candidates")
    c = len(cand)
    if not 0 < m <= c:
        raise ValueError(f"m must be in [1, {c}], got {m}")
    if m == c:
        return np.arange(c, dtype=np.int64)
    tree = search_tree(cand)
    # the rounds work on slots in the tree's leaf order, where a point's neighbours sit near
    # it in memory (random gathers over a large set dominate otherwise); ties go by the
    # original index ``ident``
    ident = tree.indices.astype(np.int64)
    ordered = cand[ident]
    from pcsnet.neighbours import Grid  # it builds on this module

    spacing = float(np.median(Grid(ordered).query(ordered, k=2, workers=-1)[0][:, 1]))
    r = max(spacing * np.sqrt(c / m), 1e-12)
    pairs = tree.query_pairs(2 * r, output_type="ndarray")
    slot = np.empty(c, dtype=np.int64)
    slot[ident] = np.arange(c)
    a, b = slot[pairs[:, 0]], slot[pairs[:, 1]]
    del pairs
    # |p_a - p_b| summed coordinate by coordinate (in np.linalg.norm's order): a reduction
    # over rows of three is several times slower
    gap2 = np.zeros(len(a))
    for x in ordered.T.copy():
        gap2 += (x[a] - x[b]) ** 2
    wv = (1.0 - np.sqrt(gap2) / (2 * r)) ** alpha
    del gap2
    if pair_weights is not None:
        wv *= pair_weights(ident[a], ident[b])
    alive = eliminate_pairs(c, m, a, b, wv, ident)
    return np.sort(ident[alive])


def _pairwise(points: np.ndarray) -> np.ndarray:
    """Euclidean distances ``(N, N)`` between the rows of ``points : (N, 3)``."""
    return np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)


def eliminate_naive(candidates: np.ndarray, m: int, alpha: float = 8.0) -> np.ndarray:
    """One-at-a-time twin of :func:`eliminate` (O(C²) memory, small inputs only): the same
    weights and radius, every weight summed afresh over the living points, and the heaviest
    point (ties: the higher index) removed until m remain."""
    cand = as_points(candidates, "candidates")
    c = len(cand)
    if not 0 < m <= c:
        raise ValueError(f"m must be in [1, {c}], got {m}")
    d = _pairwise(cand)
    np.fill_diagonal(d, np.inf)
    r = max(float(np.median(d.min(axis=1))) * np.sqrt(c / m), 1e-12)
    contrib = np.where(d <= 2 * r, (1.0 - np.minimum(d, 2 * r) / (2 * r)) ** alpha, 0.0)
    alive = np.ones(c, dtype=bool)
    for _ in range(c - m):
        living = np.flatnonzero(alive)
        w = contrib[np.ix_(living, living)].sum(axis=1)
        heaviest = np.flatnonzero(w == w.max())[-1]
        alive[living[heaviest]] = False
    return np.flatnonzero(alive).astype(np.int64)


def scaled_trim(candidates: np.ndarray, scale: np.ndarray, m: int) -> np.ndarray:
    """Sorted indices ``(m,) int64`` of the ``candidates : (C, 3)`` kept when C − m of them
    are removed by scaled elimination: each round scores every point by its nearest-neighbour
    distance divided by its ``scale : (C,)`` (> 0: the wanted local spacing, relative) and
    removes up to half of the remaining surplus, lowest scores first, never both points of a
    nearest-neighbour pair in one round. Unlike FPS, which makes spacing uniform everywhere,
    this keeps the density that ``scale`` asks for (adaptive mode) while breaking up the
    closest pairs. Deterministic (ties broken by index); each round removes at least one
    point (the lowest-ranked point always goes)."""
    cand = as_points(candidates, "candidates")
    w = np.asarray(scale, dtype=np.float64)
    if w.shape != (len(cand),) or not np.all(w > 0):
        raise ValueError(f"scale must be ({len(cand)},) positive, got {w.shape}")
    if not 0 < m <= len(cand):
        raise ValueError(f"m must be in [1, {len(cand)}], got {m}")
    alive = np.arange(len(cand))
    while len(alive) > m:
        surplus = len(alive) - m
        if len(alive) == 1:
            break
        dist, nb = cKDTree(cand[alive]).query(cand[alive], k=2, workers=-1)
        score = dist[:, 1] / w[alive]
        partner = nb[:, 1]
        rank = np.empty(len(alive), dtype=np.int64)
        rank[np.lexsort((np.arange(len(alive)), score))] = np.arange(len(alive))
        budget = max(1, (surplus + 1) // 2)
        # of a pair, only the lower-ranked (closer, relative to its scale) point may go
        gone = (rank < budget) & (rank < rank[partner])
        gone[rank == 0] = True  # exact duplicates can be each other's second neighbour
        alive = alive[~gone]
    return np.sort(alive).astype(np.int64)


def scaled_trim_naive(candidates: np.ndarray, scale: np.ndarray, m: int) -> np.ndarray:
    """Brute-force twin of :func:`scaled_trim` (O(C²) memory, small inputs only): the same
    rounds, each point's nearest other point found by a full scan (ties: the lower index),
    the removal rule applied point by point."""
    cand = as_points(candidates, "candidates")
    w = np.asarray(scale, dtype=np.float64)
    if w.shape != (len(cand),) or not np.all(w > 0):
        raise ValueError(f"scale must be ({len(cand)},) positive, got {w.shape}")
    if not 0 < m <= len(cand):
        raise ValueError(f"m must be in [1, {len(cand)}], got {m}")
    alive = list(range(len(cand)))
    while len(alive) > m and len(alive) > 1:
        d = _pairwise(cand[alive])
        np.fill_diagonal(d, np.inf)
        partner = d.argmin(axis=1)
        score = [d[i, partner[i]] / w[alive[i]] for i in range(len(alive))]
        order = sorted(range(len(alive)), key=lambda i: (score[i], i))
        rank = {i: r for r, i in enumerate(order)}
        budget = max(1, (len(alive) - m + 1) // 2)
        gone = {
            i
            for i in range(len(alive))
            if rank[i] == 0 or (rank[i] < budget and rank[i] < rank[int(partner[i])])
        }
        alive = [p for i, p in enumerate(alive) if i not in gone]
    return np.asarray(sorted(alive), dtype=np.int64)


def greedy_fill(kept: np.ndarray, pool: np.ndarray, count: int) -> np.ndarray:
    """Indices ``(count,) int64`` into ``pool : (P, 3)`` chosen one at a time, each the pool
    point farthest from ``kept : (C, 3)`` and from those chosen before it (FPS continued from
    a start set). Only the pool points inside the chosen point's ball of influence are
    updated, so each step costs an argmax plus a small KD-tree ball query."""
    dist = cKDTree(kept).query(pool, k=1, workers=-1)[0]
    tree = cKDTree(pool)
    out = np.empty(count, dtype=np.int64)
    for i in range(count):
        j = int(np.argmax(dist))
        out[i] = j
        near = np.asarray(tree.query_ball_point(pool[j], dist[j]), dtype=np.int64)
        if len(near):
            d = np.sqrt(((pool[near] - pool[j]) ** 2).sum(axis=1))
            dist[near] = np.minimum(dist[near], d)
        dist[j] = 0.0
    return out


def greedy_fill_naive(kept: np.ndarray, pool: np.ndarray, count: int) -> np.ndarray:
    """O(P·count) twin of :func:`greedy_fill`."""
    dist = cKDTree(kept).query(pool, k=1)[0] ** 2
    out = np.empty(count, dtype=np.int64)
    for i in range(count):
        j = int(np.argmax(dist))
        out[i] = j
        dist = np.minimum(dist, ((pool - pool[j]) ** 2).sum(axis=1))
    return out
