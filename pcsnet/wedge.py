"""Sharp edges: output points moved from a rounded fit onto the two planes of a wedge.

A quadratic height field over the projection's support (:mod:`pcsnet.project`) cannot follow a
sharp edge: across a crease it runs as a fillet inside the corner, and the points near the
edge sit off both faces. This stage looks again at each output point's ``k`` nearest input
points. Where one weighted quadratic leaves a residual variance above the noise's (σ², σ the
projection's calibrated estimate), the support is also cut in two along the direction in
which the quadratic bends most (at each of several quantiles of the points' positions along
it), each half is fitted with a plane (weighted PCA), and the best cut kept. Where those two
planes explain the support better than the quadratic (their residual variance under
``ACCEPT`` times its) and the point lies within ``OFFSET`` output spacings of the cut, the
point is moved onto the plane of its own side (orthogonally) and takes that plane's normal.
On one smooth sheet a quadratic explains its support to the noise and two planes do not beat
it, so nothing moves. Only the input and the output points are read; nothing is learned.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pcsnet.neighbours import Grid, cell_points_for
from pcsnet.project import _fit
from pcsnet.sampling import as_points

K_RANGE = (64, 192)  # input points per fit: the projection's support over K_DIVISOR, in range
K_DIVISOR = 2.5
RATIO = 1.0  # the quadratic's residual variance over σ² above which the wedge is tried
ACCEPT = 0.6  # the wedge is kept below this share of the quadratic's residual variance
OFFSET = 1.0  # and where the point lies within this many output spacings of the cut
CUTS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)  # quantiles of the support where the cut is tried
_BLOCK = 512  # points per block: a (block, k, 6) design matrix stays small


def support(k: int) -> int:
    """Input points per wedge fit for a projection support of ``k``."""
    return int(max(K_RANGE[0], min(K_RANGE[1], round(k / K_DIVISOR))))


def _planes(nb: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted PCA planes of ``nb : (B, k, 3)`` under ``w : (B, k)``: centroids and unit
    normals ``(B, 3)``."""
    ws = np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    c = np.einsum("bk,bki->bi", w, nb) / ws
    d = nb - c[:, None, :]
    cov = np.einsum("bk,bki,bkj->bij", w, d, d)
    return c, np.linalg.eigh(cov)[1][:, :, 0]


def _block(x: np.ndarray, nb: np.ndarray, dist: np.ndarray, sigma: float, spacing: float):
    """The wedge test and move for one block: points ``x : (B, 3)``, their neighbourhoods
    ``nb : (B, k, 3)`` and distances ``dist : (B, k)``. Returns (moved, keep, normals), the
    last two per point (normals zero where not ``keep``)."""
    b = len(x)
    moved, keep, normals = x.copy(), np.zeros(b, dtype=bool), np.zeros((b, 3))
    w = np.exp(-(dist**2) / np.maximum(dist[:, -1:] ** 2, 1e-24))
    c, t, n, coef, res, _ = _fit(nb, w)
    v1 = (w * res * res).sum(axis=1) / w.sum(axis=1)
    flag = np.flatnonzero(v1 > RATIO * sigma**2)
    if len(flag) == 0:
        return moved, keep, normals
    nbf, wf, cf, tf, co = nb[flag], w[flag], c[flag], t[flag], coef[flag]
    # the direction in which the quadratic bends most: the cut runs across it
    a2, b2, c2 = co[:, 0], co[:, 1], co[:, 2]
    hess = np.stack([np.stack([2 * a2, b2], -1), np.stack([b2, 2 * c2], -1)], -2)
    lam, vec = np.linalg.eigh(hess)
    rows = np.arange(len(flag))
    pick = np.where(np.abs(lam[:, 0]) > np.abs(lam[:, 1]), 0, 1)
    axis = vec[rows, :, pick]  # (F, 2) in the fit's tangent frame
    across = tf[:, 0] * axis[:, :1] + tf[:, 1] * axis[:, 1:]  # (F, 3)
    s = np.einsum("bki,bi->bk", nbf - cf[:, None], across)
    sx = np.einsum("bi,bi->b", x[flag] - cf, across)
    best_var = np.full(len(flag), np.inf)
    best = [np.zeros((len(flag), 2, 3)), np.zeros((len(flag), 2, 3)), np.zeros(len(flag))]
    wsum = wf.sum(axis=1)
    for q in CUTS:
        cut = np.quantile(s, q, axis=1)
        first = s <= cut[:, None]
        ca, na = _planes(nbf, wf * first)
        cb, nbn = _planes(nbf, wf * ~first)
        da = np.einsum("bki,bi->bk", nbf - ca[:, None], na)
        db = np.einsum("bki,bi->bk", nbf - cb[:, None], nbn)
        var = (wf * np.where(first, da, db) ** 2).sum(axis=1) / wsum
        better = var < best_var
        best_var[better] = var[better]
        best[0][better] = np.stack([ca, cb], 1)[better]
        best[1][better] = np.stack([na, nbn], 1)[better]
        best[2][better] = cut[better]
    ok = (best_var < ACCEPT * v1[flag]) & (np.abs(sx - best[2]) < OFFSET * spacing)
    side = (sx > best[2]).astype(int)  # 0: the plane of the points at or below the cut
    centre, normal = best[0][rows, side], best[1][rows, side]
    on = x[flag] - np.einsum("bi,bi->b", x[flag] - centre, normal)[:, None] * normal
    moved[flag[ok]] = on[ok]
    keep[flag[ok]] = True
    normals[flag[ok]] = normal[ok]
    return moved, keep, normals


def wedge_fits(
    points: np.ndarray,
    surface: np.ndarray,
    k: int,
    sigma: float,
    workers: int = -1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``points : (M, 3)`` moved onto the wedges of ``surface : (N, 3)`` (the input) where a
    wedge of two planes over the ``k`` input points nearest each explains them better than a
    quadratic (module docstring); ``sigma`` the input's noise (the projection's calibrated
    σ). Returns the points ``(M, 3) float64``, which moved ``(M,) bool`` and their planes'
    unit normals ``(M, 3)`` (zero where not moved). ``workers`` threads (-1: one per core).
    Deterministic."""
    pts = as_points(points).astype(np.float64)
    surf = as_points(surface, "surface")
    m = len(pts)
    k = int(min(k, len(surf)))
    if m < 2 or k < 8:
        return pts.copy(), np.zeros(m, dtype=bool), np.zeros((m, 3))
    tree = Grid(surf, cell_points_for(k))
    spacing = float(np.median(Grid(pts).query(pts, k=2, workers=workers)[0][:, 1]))
    threads = (os.cpu_count() or 1) if workers == -1 else max(1, workers)

    def run(lo: int):
        x = pts[lo : lo + _BLOCK]
        dist, idx = tree.query(x, k=k, workers=1)
        return _block(x, surf[idx], dist, float(sigma), spacing)

    starts = range(0, m, _BLOCK)
    if threads > 1 and len(starts) > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            parts = list(pool.map(run, starts))
    else:
        parts = [run(lo) for lo in starts]
    moved = np.concatenate([p[0] for p in parts])
    keep = np.concatenate([p[1] for p in parts])
    normals = np.concatenate([p[2] for p in parts])
    return moved, keep, normals
