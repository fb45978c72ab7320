"""Tangential relaxation of a simplified cloud: spacing made even without leaving the surface.

Each iteration pushes every point away from its nearest neighbours (a Gaussian-weighted mean
of unit directions, so an evenly surrounded point stays), keeps only the part of the push
that lies in the local tangent plane, then projects the point back onto the surface the
input points describe (a quadratic height field fitted to the ``k`` input points nearest
the point's starting position). The
surface is the starting cloud itself, never the raw scan: relaxing the network's denoised
output keeps it denoised. Cost: one surface fit per point (a k-NN query and a 6×6 solve),
one search for neighbour candidates, then a re-ranking of those candidates every few
iterations: linear in the point count.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import numpy as np

from pcsnet.native import fits_module
from pcsnet.neighbours import Grid, cell_points_for
from pcsnet.options import SUPPORT_HOLD
from pcsnet.sampling import as_points, search_tree

# the loop's two steps in C (float32, the same arithmetic as the NumPy steps below), or None
_NATIVE = fits_module("relax_move")
_NATIVE_CANDIDATES = 4096  # the most neighbour candidates per point the C re-ranking takes

_CHUNK = 131072
_REFRESH = 3  # iterations between neighbour searches
_CANDIDATES = 3  # neighbour candidates per point, in multiples of ``neighbours``
_MIN_ROWS_PER_LANE = 4096  # below this a worker thread costs more than it saves
_BLOCK = 8192  # rows per step block: its (rows, k) temporaries stay in the cache
EDGE = (0.15, 0.3)  # rim measures between which a point's outward move is cut (relax)
STEP = 0.35  # move per iteration, in median spacings, on clean input
# on noisy input a longer step: on the val meshes at σ from 0.5% to 2% and on scan-like
# clouds, 0.5 raises θ_avg by 0.4-0.5° at a cost of at most 0.7% of p2f, where on clean input
# it costs 9% of p2f and 8% of D_h (experiments/results-history.md)
NOISY_STEP = 0.5
NOISY_RATIO = (0.05, 0.2)  # σ / r of the input's noise estimate over which the step ramps


def rim_measure(
    points: np.ndarray, centroid: np.ndarray, normal: np.ndarray, reach: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's offset from its surface's centroid in the tangent plane ``(M, 3)``, that
    offset's length ``(M,)`` and the rim measure ``(M,)``: the length over the support's
    radius ``reach`` (small inside a surface, about 0.3 where every neighbour lies on one
    side: an open boundary, a scan's edge, the end of a thin part)."""
    rel = points - centroid
    rel -= (rel * normal).sum(axis=1, keepdims=True) * normal
    dist = np.sqrt((rel * rel).sum(axis=1))
    return rel, dist, dist / np.maximum(reach, 1e-300)


def _local_surfaces(surface: np.ndarray, tree: Grid, at: np.ndarray, k: int, workers: int):
    """Quadratic height fields of the k surface points nearest each row of ``at : (M, 3)``:
    the frame (centroid ``(M, 3)``, tangents ``(M, 2, 3)``, normal ``(M, 3)``, from PCA) and
    the coefficients ``(M, 6)`` of h = a·u² + b·uv + c·v² + d·u + e·v + f in it (least
    squares with a small ridge on the quadratic terms, so flat or sparse supports stay
    planar). A plane alone sits inside a curved surface by the sagitta of its support, which
    is large when the cloud is coarse; the quadratic term removes that bias."""
    idx = tree.query(at, k=k, workers=workers)[1]
    nb = surface[idx]
    centroid = nb.mean(axis=1)
    centered = nb - centroid[:, None, :]
    vecs = np.linalg.eigh(centered.transpose(0, 2, 1) @ centered)[1]
    normal, tangents = vecs[:, :, 0], vecs[:, :, 1:].transpose(0, 2, 1)
    u = np.einsum("mki,mi->mk", centered, tangents[:, 0])
    v = np.einsum("mki,mi->mk", centered, tangents[:, 1])
    h = np.einsum("mki,mi->mk", centered, normal)
    design = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=2)  # (M, k, 6)
    gram = design.transpose(0, 2, 1) @ design
    scale2 = (u * u + v * v).mean(axis=1)
    # ridge on every non-constant term, in units of the support's extent, so that collinear
    # supports stay solvable; a support of coincident points (extent 0) stays a plane
    ridge = np.zeros((len(at), 6, 6))
    for j in range(3):
        ridge[:, j, j] = 1e-3 * (scale2**2) * k
    for j in (3, 4):
        ridge[:, j, j] = 1e-6 * scale2 * k
    coef = np.zeros((len(at), 6))
    ok = scale2 > 0
    if ok.any():
        rhs = (design[ok] * h[ok][:, :, None]).sum(axis=1)[:, :, None]
        coef[ok] = np.linalg.solve(gram[ok] + ridge[ok], rhs)[:, :, 0]
    return centroid, tangents, normal, coef


def _nearest_candidates(cand: np.ndarray, gap2: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` entries of each row of ``cand : (rows, C)`` with the smallest ``gap2 :
    (rows, C)``, in candidate order: those up to the row's k-th smallest gap (a partition of
    the values, several times faster than an argpartition); a row with ties at that gap
    takes argpartition's pick."""
    kth = np.partition(gap2, k - 1, axis=1)[:, k - 1 : k]
    near = gap2 <= kth
    tied = np.flatnonzero(near.sum(axis=1) != k)
    if len(tied) == 0:
        return cand[near].reshape(-1, k)
    near[tied] = False
    pick = np.argpartition(gap2[tied], k - 1, axis=1)[:, :k]
    near[tied[:, None], pick] = True
    return cand[near].reshape(-1, k)


def step_for_noise(ratio: float) -> float:
    """The relaxation step for an input whose noise estimate (:func:`pcsnet.project.
    estimate_noise`) has σ / r = ``ratio``: ``STEP`` up to ``NOISY_RATIO[0]`` (a clean
    surface: σ / r under 0.02 on the val meshes), ``NOISY_STEP`` from ``NOISY_RATIO[1]`` on
    (0.19-0.30 at σ = 0.5%), linearly between."""
    lo, hi = NOISY_RATIO
    t = min(1.0, max(0.0, (float(ratio) - lo) / (hi - lo)))
    return STEP + t * (NOISY_STEP - STEP)


def relax(
    points: np.ndarray,
    iterations: int = 4,
    step: float = STEP,
    neighbours: int = 8,
    surface_k: int = 12,
    scale: np.ndarray | None = None,
    max_shift: float | np.ndarray = 1.0,
    workers: int = 0,
    surfaces: tuple[np.ndarray, ...] | None = None,
    edge: tuple[float, float] | None = EDGE,
    support_hold: float | None = SUPPORT_HOLD,
) -> np.ndarray:
    """Relaxed copy ``(M, 3) float64`` of ``points : (M, 3)``.

    ``step``: move per iteration as a fraction of the median nearest-neighbour spacing;
    ``neighbours``: points that push; ``surface_k``: points of the starting cloud that define
    the local surface a point is projected back onto; ``max_shift``: the farthest a point may
    end from its start, in median spacings (one number, or ``(M,)`` one per point).
    ``scale : (M,)`` (> 0), when given, is the wanted relative spacing of each point
    (adaptive mode): distances are measured in units of it, so dense regions stay dense.
    ``workers``: threads for the iterations (0: one per core); the result does not depend on
    it. ``surfaces``: (centroid ``(M, 3)``,
    tangents ``(M, 2, 3)``, normal ``(M, 3)``, coefficients ``(M, 6)``, reach ``(M,)``), one
    height field per point that it is kept on instead of the fit to its ``surface_k``
    neighbours in the cloud, and the radius of its support
    (:meth:`pcsnet.project.Fits.surfaces` of the input: the points stay on the input's
    surface).

    ``edge`` (lo, hi): points at the rim of their support (an open boundary, a scan's
    occlusion edge, the end of a thin part) are held from moving outwards. A point's rim
    measure is the tangential distance from its start to its surface's centroid over the
    support's radius: a median of 0.03–0.04 inside a surface (99th percentile 0.1–0.2), of
    0.27–0.35 within a spacing of a boundary, where every neighbour lies on one side. The
    outward part of its move (away from the centroid) is allowed max_shift spacings below
    ``lo``, none above ``hi``, linearly between: the push of one-sided neighbours would
    otherwise carry a rim point past the surface's end, where its quadratic is
    extrapolated. The hold needs ``surfaces`` (their supports are the input's; the cloud's
    own fits say nothing of where the input ends); None turns it off.

    ``support_hold`` h: with ``surfaces``, no point ends farther than h times its support's
    radius from its start (the tighter of this and ``max_shift``). On clean input a fit's
    support is under a spacing across: at the end of a thin part the one-sided push would
    otherwise carry a point along its quadratic, extrapolated past the end (val meshes at
    σ = 0: 6% of the points travelled farther than their support's radius, and their mean
    distance to the surface grew 3–6 times); None turns it off.
    Deterministic; ``iterations = 0`` returns a copy.
    """
    base = as_points(points).astype(np.float64)
    m = len(base)
    if iterations < 0 or not 0 < step <= 1:
        raise ValueError(f"need iterations >= 0 and 0 < step <= 1, got {iterations}, {step}")
    if iterations == 0 or m <= max(neighbours, surface_k) + 1:
        return base.copy()
    s = np.ones(m) if scale is None else np.asarray(scale, dtype=np.float64)
    if s.shape != (m,) or not np.all(s > 0):
        raise ValueError(f"scale must be ({m},) positive, got {s.shape}")
    if surfaces is not None:
        surfaces = tuple(np.asarray(a, dtype=np.float64) for a in surfaces)
        shapes = [a.shape for a in surfaces]
        if shapes != [(m, 3), (m, 2, 3), (m, 3), (m, 6), (m,)]:
            raise ValueError(f"surfaces must hold one height field and reach per point ({m})")
    # the rows run in the leaf order of a KD-tree, where a point's neighbours sit near it in
    # memory: the per-iteration gathers of neighbour rows then hit the cache. A row's
    # arithmetic does not depend on where it sits (its neighbours and their order do not),
    # so neither does the result
    order = search_tree(base).indices
    if surfaces is not None:
        surfaces = tuple(a[order] for a in surfaces)
    if np.ndim(max_shift):
        max_shift = np.asarray(max_shift, dtype=np.float64)
        if max_shift.shape != (m,) or not np.all(max_shift >= 0):
            raise ValueError(f"max_shift must be a number or ({m},) non-negative")
        max_shift = max_shift[order]
    lanes = max(1, min(workers or os.cpu_count() or 1, m // _MIN_ROWS_PER_LANE))
    with ThreadPoolExecutor(lanes, thread_name_prefix="pcsnet-relax") as pool:
        moved = _relax(
            base[order],
            iterations,
            step,
            neighbours,
            surface_k,
            None if scale is None else s[order],
            s[order],
            max_shift,
            pool,
            lanes,
            surfaces,
            edge,
            support_hold,
        )
    out = np.empty_like(moved)
    out[order] = moved
    return out


def _relax(
    base,
    iterations,
    step,
    neighbours,
    surface_k,
    scale,
    s,
    max_shift,
    pool,
    lanes,
    surfaces,
    edge,
    support_hold,
):
    """The body of :func:`relax`, its row blocks run by ``lanes`` threads of ``pool``."""
    m = len(base)

    def run(fn, items) -> list:
        return [fn(x) for x in items] if lanes == 1 else list(pool.map(fn, items))

    # cells sized for the candidates' search, the largest query made of it
    tree = Grid(base, cell_points_for(min(m, _CANDIDATES * neighbours + 1)))
    if surfaces is not None:
        centroid, tangents, normal, coef, reach = surfaces
    else:
        # fitted in chunks, one per lane at least: the (chunk, k, 6) design matrices stay
        # ~100 MB at any cloud size
        size = min(_CHUNK, -(-m // lanes))
        parts = run(
            lambda lo: _local_surfaces(
                base, tree, base[lo : lo + size], surface_k, 1 if lanes > 1 else -1
            ),
            range(0, m, size),
        )
        centroid, tangents, normal, coef = (
            np.concatenate([part[i] for part in parts]) for i in range(4)
        )
    # the rim hold: the outward direction (centroid to start, in the tangent plane) and the
    # share of the shift limit a point may spend along it
    outward = free = None
    if edge is not None and surfaces is not None:
        rel, dist, rim = rim_measure(base, centroid, normal, reach)
        lo, hi = edge
        free = np.clip((hi - rim) / max(hi - lo, 1e-12), 0.0, 1.0)
        held = free < 1.0
        outward = np.zeros_like(rel)
        outward[held] = rel[held] / np.maximum(dist[held, None], 1e-300)
    # the loop works on coordinate rows (3, M) and (M, k) tables: numpy is several times
    # faster on them than on (M, k, 3) arrays with a trailing axis of 3
    # no point ends more than max_shift spacings from its start, so its neighbours stay
    # among the nearest few dozen of its start: they are searched once and re-ranked
    # (in chunks, the candidates kept as int32: the float64 distances and int64 indices of
    # one query over every row would be 400 bytes a point)
    kc = min(m, _CANDIDATES * neighbours + 1)
    cand = np.empty((m, kc - 1), dtype=np.int32 if m < 2**31 else np.intp)
    nearest = np.empty(m)
    for lo in range(0, m, _CHUNK):
        dist, found = tree.query(base[lo : lo + _CHUNK], k=kc, workers=-1)
        cand[lo : lo + _CHUNK], nearest[lo : lo + _CHUNK] = found[:, 1:], dist[:, 1]
    del dist, found
    # float32 in the loop, about the median point, when its 1e-7 of the extent is far below
    # the spacing (a far outlier can make the extent 1e12 spacings: then float64)
    origin = np.median(base, axis=0)
    extent = float(np.abs(base - origin).max())
    spacing = float(np.median(nearest))
    ftype = np.float32 if spacing > 1e-3 * extent else np.float64
    c0 = (centroid - origin).T.astype(ftype)
    t0, t1, nrm = (a.T.astype(ftype) for a in (tangents[:, 0], tangents[:, 1], normal))
    cf = coef.T.astype(ftype)
    start = (base - origin).T.astype(ftype)
    if outward is not None:
        outward, free = outward.T.astype(ftype), free.astype(ftype)
    s = s.astype(ftype)
    # the support hold: no point ends farther from its start than support_hold radii of its
    # surface's support, beyond which its quadratic is extrapolated
    reach_cap = None
    if support_hold is not None and surfaces is not None:
        reach_cap = (support_hold * reach).astype(ftype)
    # the rows are cut into blocks of about _BLOCK rows, shared out among the workers; a
    # block's step reads every row's position of the last iteration and writes its own rows
    # of the next, so the blocks only meet at the global median spacing h: same arithmetic
    # per row as one block, bit for bit
    cuts = np.linspace(0, m, max(lanes, -(-m // _BLOCK)) + 1).astype(int)
    blocks = [slice(lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]
    native = _NATIVE is not None and ftype is np.float32 and cand.dtype == np.int32
    if native and cand.shape[1] <= _NATIVE_CANDIDATES:
        loop = (iterations, step, neighbours, scale is not None, max_shift, run, blocks, cand)
        p = _native_loop(*loop, c0, t0, t1, nrm, cf, start, s, free, outward, reach_cap)
        return p.astype(np.float64) + origin
    p = start.copy()
    nxt = np.empty_like(p)
    # neighbour tables are (k, rows): the sums over the k neighbours are then k-1 adds of
    # contiguous rows, not a short reduction per row
    idx = np.empty((neighbours, m), dtype=np.intp)
    away: list = [None] * len(blocks)
    limit = np.empty(m, dtype=ftype)

    def near_step(i: int, refresh: bool) -> np.ndarray:
        """Neighbour offsets and distances of block i; returns its nearest-neighbour
        distances (in units of the wanted spacing)."""
        r = blocks[i]
        if refresh:  # points move ≤ step·h per iteration: neighbours change slowly
            c = cand[r]
            gap2 = sum((x[r, None] - x.take(c)) ** 2 for x in p)
            idx[:, r] = _nearest_candidates(c, gap2, neighbours).T
        ix = idx[:, r]
        off = [x[r] - x.take(ix) for x in p]  # (k, rows) per coordinate
        d = np.sqrt(off[0] ** 2 + off[1] ** 2 + off[2] ** 2)
        rel = d if scale is None else d / s[r]
        away[i] = (off, d, rel)
        return rel.min(axis=0)

    def move_step(i: int, h: float, first: bool) -> None:
        r = blocks[i]
        if first:
            cap = max_shift[r] if np.ndim(max_shift) else max_shift
            limit[r] = cap * h * s[r]  # in the spacing of the first iteration
            if reach_cap is not None:
                limit[r] = np.minimum(limit[r], reach_cap[r])
        off, d, rel = away[i]
        w = np.exp(-((rel / h) ** 2))
        # Σ w·(away / d) / Σ w: a Gaussian-weighted mean of the unit directions
        wn = w / np.maximum(d, 1e-12)
        wsum = np.maximum(w.sum(axis=0), 1e-12)
        push = np.stack([(wn * a).sum(axis=0) / wsum for a in off])
        # each point keeps the local surface fitted around its start: max_shift keeps it
        # inside that support, and one fit per point (not per iteration) is most of the cost
        n_r, c_r, a_r, b_r, f_r = nrm[:, r], c0[:, r], t0[:, r], t1[:, r], cf[:, r]
        push -= (push * n_r).sum(axis=0) * n_r
        moved = p[:, r] + (step * h) * s[r] * push - c_r
        if outward is not None:
            # a rim point's outward travel from its start, cut to its share of the limit
            g_r = outward[:, r]
            excess = ((moved + c_r - start[:, r]) * g_r).sum(axis=0) - free[r] * limit[r]
            moved -= np.maximum(excess, 0.0) * g_r
        u = (moved * a_r).sum(axis=0)
        v = (moved * b_r).sum(axis=0)
        height = f_r[0] * u * u + f_r[1] * u * v + f_r[2] * v * v + f_r[3] * u + f_r[4] * v
        height += f_r[5]
        q = c_r + u * a_r + v * b_r + height * n_r
        # no point wanders more than max_shift spacings from where it started: relaxation
        # evens out the spacing locally, it must not drain thin parts or round off ends
        shift = q - start[:, r]
        norm = np.sqrt((shift * shift).sum(axis=0))
        over = norm > limit[r]
        if over.any():
            q[:, over] = start[:, r][:, over] + shift[:, over] * (limit[r][over] / norm[over])
        nxt[:, r] = q

    for it in range(iterations):
        refresh = it % _REFRESH == 0
        mins = run(partial(near_step, refresh=refresh), range(len(blocks)))
        h = float(np.median(np.concatenate(mins)))
        if h <= 0:
            break
        run(partial(move_step, h=h, first=it == 0), range(len(blocks)))
        p, nxt = nxt, p
    return p.T.astype(np.float64) + origin


def _native_loop(
    iterations, step, neighbours, scaled, max_shift, run, blocks, cand,
    c0, t0, t1, nrm, cf, start, s, free, outward, reach_cap,
):  # fmt: skip
    """The loop of :func:`_relax` through the C steps (``pcsnet._fits``): the same
    arithmetic on the same float32 values (the loop's ``(3, M)`` arrays), laid out for them
    one row per point (positions ``(M, 3)``, neighbour table ``(M, k)``, one record of the
    point's surface, start, spacing and rim hold), so that a step reads a few streams
    instead of one per coordinate. Returns the final positions ``(M, 3) float32``."""
    m = len(s)
    rec = np.zeros((m, 26), dtype=np.float32)  # the layout relax.c reads
    for col, part in ((0, c0), (3, t0), (6, t1), (9, nrm), (12, cf), (18, start)):
        rec[:, col : col + len(part)] = part.T
    rec[:, 21] = s
    held = outward is not None
    if held:
        rec[:, 22] = free
        rec[:, 23:26] = outward.T
    p = np.ascontiguousarray(start.T)
    nxt = np.empty_like(p)
    idx = np.empty((m, neighbours), dtype=np.int64)
    limit = np.empty(m, dtype=np.float32)
    rel: list = [None] * len(blocks)

    def near_step(i: int, refresh: bool) -> np.ndarray:
        r = blocks[i]
        rows = r.stop - r.start
        if refresh:
            # the rows whose k-th nearest candidate ties with another are re-ranked by
            # NumPy, as the NumPy loop does
            tied = np.empty(rows, dtype=np.int64)
            args = (r.start, r.stop, m, cand.shape[1], neighbours, p, cand, idx, tied)
            ties = tied[: _NATIVE.relax_refresh(*args)]
            if len(ties):
                c = cand[ties]
                gap2 = sum((x[ties, None] - x.take(c)) ** 2 for x in p.T)
                idx[ties] = _nearest_candidates(c, gap2, neighbours)
        rel[i] = np.empty((rows, neighbours), dtype=np.float32)
        mins = np.empty(rows, dtype=np.float32)
        sc = s if scaled else None
        _NATIVE.relax_near(r.start, r.stop, m, neighbours, p, idx, sc, rel[i], mins)
        return mins

    def move_step(i: int, h: float, first: bool) -> None:
        r = blocks[i]
        if first:
            cap = max_shift[r] if np.ndim(max_shift) else max_shift
            limit[r] = cap * h * s[r]
            if reach_cap is not None:
                limit[r] = np.minimum(limit[r], reach_cap[r])
        w = np.exp(-((rel[i] / h) ** 2))
        args = (r.start, r.stop, m, neighbours, np.float32(step * h), int(held), p, idx)
        _NATIVE.relax_move(*args, w, rec, limit, nxt)

    for it in range(iterations):
        mins = run(partial(near_step, refresh=it % _REFRESH == 0), range(len(blocks)))
        h = float(np.median(np.concatenate(mins)))
        if h <= 0:
            break
        run(partial(move_step, h=h, first=it == 0), range(len(blocks)))
        p, nxt = nxt, p
    return p
