"""Geometric point saliency (paper Eq. 14-15).

``s_i`` is the distance of point i to the least-squares plane of its k nearest neighbours;
``ŝ_i`` is the Gaussian-weighted average of ``s`` over the same neighbourhood with width h.
Both are computed in the unit-sphere frame of the cloud, so h = 0.01 means 1% of its radius.
"""

from __future__ import annotations

import numpy as np

from pcsnet.sampling import as_points, knn, unit_sphere_frame

_CHUNK = 65536


def plane_distance(points: np.ndarray, k: int = 20) -> np.ndarray:
    """Raw saliency ``s : (N,) float64`` (Eq. 14): distance from each point of
    ``points : (N, 3)`` to the least-squares plane of its k nearest neighbours (the point
    itself excluded from the fit). Distances are in the units of ``points``."""
    pts = as_points(points)
    if len(pts) <= k:
        raise ValueError(f"need more than k={k} points, got {len(pts)}")
    _, idx = knn(pts, pts, k + 1)
    out = np.empty(len(pts))
    for lo in range(0, len(pts), _CHUNK):
        hi = min(lo + _CHUNK, len(pts))
        nb = pts[idx[lo:hi, 1:]]  # (c, k, 3)
        centroid = nb.mean(axis=1)
        centered = nb - centroid[:, None, :]
        cov = np.einsum("cki,ckj->cij", centered, centered)
        # the plane normal is the eigenvector of the smallest eigenvalue
        _, vecs = np.linalg.eigh(cov)
        normal = vecs[:, :, 0]
        out[lo:hi] = np.abs(((pts[lo:hi] - centroid) * normal).sum(axis=1))
    return out


def smooth_saliency(points: np.ndarray, s: np.ndarray, k: int = 20, h: float = 0.01) -> np.ndarray:
    """Smoothed saliency ``ŝ : (N,)`` (Eq. 15): Gaussian-weighted mean of ``s : (N,)`` over the
    k nearest neighbours (the point itself included) with weights exp(-d²/h²)."""
    pts = as_points(points)
    s = np.asarray(s, dtype=np.float64)
    if s.shape != (len(pts),):
        raise ValueError(f"s must have shape ({len(pts)},), got {s.shape}")
    dist, idx = knn(pts, pts, k)
    w = np.exp(-(dist**2) / (h * h))
    return (w * s[idx]).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300)


def saliency(points: np.ndarray, k: int = 20, h: float = 0.01) -> np.ndarray:
    """Smoothed saliency ``ŝ : (N,) float64`` of ``points : (N, 3)`` computed in the
    unit-sphere frame of the cloud (Eq. 14 then Eq. 15)."""
    unit = unit_sphere_frame(points).forward(as_points(points))
    return smooth_saliency(unit, plane_distance(unit, k), k, h)


def coarse_saliency(
    points: np.ndarray,
    sub: int,
    k: int = 20,
    h_factor: float = 2.0,
    seed: int = 0,
    draws: int = 1,
) -> np.ndarray:
    """ŝ at the scale of a ``sub``-point subsample, ``(N,) float64``: Eq. 14-15 on ``sub``
    random points of ``points : (N, 3)`` (in the cloud's unit-sphere frame, h = ``h_factor``
    × their mean nearest-neighbour spacing), each point taking the value of its nearest
    subsample point; with ``draws`` > 1, the mean of that over ``draws`` independent
    subsamples (the first is the one ``draws`` = 1 takes). With ``sub`` ≥ N it is
    :func:`saliency` with h from the spacing.

    At the full 150K resolution ŝ lives at the scale of the point spacing (~0.5% of the
    radius), where 1% noise hides it; on a 5K subsample it measures detail at ~3% of the
    radius, which survives that noise (docs/results.md, adaptive mode). Which points a
    subsample holds moves each plane fit by about as much as the noise does; the mean over
    draws keeps the scale and averages that out."""
    from scipy.spatial import cKDTree

    pts = unit_sphere_frame(points).forward(as_points(points))
    if sub <= k:
        raise ValueError(f"sub must exceed k={k}, got {sub}")
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    whole = sub >= len(pts)  # every point: one draw, nothing to carry
    draws = 1 if whole else draws
    rng = np.random.default_rng(seed)
    total = np.zeros(len(pts))
    for _ in range(draws):
        q = pts if whole else pts[np.sort(rng.choice(len(pts), sub, replace=False))]
        tree = cKDTree(q)
        spacing = float(np.mean(tree.query(q, k=2)[0][:, 1]))
        s = smooth_saliency(q, plane_distance(q, k), k, h_factor * spacing)
        total += s if whole else s[tree.query(pts, k=1, workers=-1)[1]]
    return total / draws


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman ρ of two ``(N,)`` rankings (Pearson of the ranks; ties broken by order,
    fine for continuous data): how the saliency predictors are scored
    (bench/saliency_eval.py, the saliency network's validation)."""
    ra = np.argsort(np.argsort(a)).astype(np.float64)
    rb = np.argsort(np.argsort(b)).astype(np.float64)
    return float(np.corrcoef(ra, rb)[0, 1])


def plane_distance_naive(points: np.ndarray, k: int = 20) -> np.ndarray:
    """Per-point loop twin of :func:`plane_distance` (brute-force neighbours, SVD fit)."""
    pts = as_points(points)
    out = np.empty(len(pts))
    for i, p in enumerate(pts):
        d = ((pts - p) ** 2).sum(axis=1)
        nb = pts[np.argsort(d, kind="stable")[1 : k + 1]]
        c = nb.mean(axis=0)
        normal = np.linalg.svd(nb - c)[2][-1]
        out[i] = abs(np.dot(p - c, normal))
    return out


# --- descriptors of the saliency network ---------------------------------------------------

# Neighbourhood sizes of the descriptors, in units of the coarse ŝ's neighbourhood: scale c
# holds c·|S|/5000 points of the support subsample S, i.e. about as much surface as c nearest
# neighbours among 5,000 points (the scale the coarse ŝ is computed at, SALIENCY_POINTS).
DESCRIPTOR_SCALES = (6, 20, 60)
DESCRIPTOR_SUPPORT = 30_000  # points of the cloud the neighbourhoods are drawn from
DESCRIPTOR_QUERIES = 5_000  # points the descriptors are computed at
DESCRIPTOR_SMOOTH = 20  # query neighbours of the smoothed copy (Eq. 15's k)
DESCRIPTOR_MIN_K = 8
DESCRIPTOR_PER_SCALE = 6
DESCRIPTOR_GLOBAL = 4
DESCRIPTOR_COUNT = 3 * DESCRIPTOR_PER_SCALE * len(DESCRIPTOR_SCALES) + DESCRIPTOR_GLOBAL
# Everything that changes the descriptors; a saliency model records it and is refused when
# it does not match.
DESCRIPTOR_SPEC = {
    "scales": list(DESCRIPTOR_SCALES),
    "support": DESCRIPTOR_SUPPORT,
    "queries": DESCRIPTOR_QUERIES,
    "smooth": DESCRIPTOR_SMOOTH,
    "min_k": DESCRIPTOR_MIN_K,
    "count": DESCRIPTOR_COUNT,
    "version": 1,
}


def descriptors(unit_points: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-invariant multi-scale descriptors of a cloud, the saliency network's input.

    ``unit_points : (N, 3)``, the cloud in its unit-sphere frame, so every length below is
    absolute (a fraction of the cloud's radius): the coarse ŝ the network predicts is too,
    and a patch frame that divides by the patch radius hides it. Returns ``(features : (Q,
    DESCRIPTOR_COUNT) float32, query : (Q,) int64)``: the descriptors at Q = min(N,
    DESCRIPTOR_QUERIES) random points (sorted indices into ``unit_points``).

    The neighbourhoods are drawn from S, min(N, DESCRIPTOR_SUPPORT) random points of the
    cloud (all of it when smaller). At each scale c of :data:`DESCRIPTOR_SCALES` a query
    point's k = max(DESCRIPTOR_MIN_K, round(c·|S| / 5000)) nearest points of S give, with
    λ1 ≤ λ2 ≤ λ3 the eigenvalues of their covariance:

    - log λ1, log λ2, log λ3 (thickness and extent: noise adds σ² to λ1 at every scale,
      curvature a term growing with the neighbourhood's size, so the scales separate them);
    - log of the query point's distance to the neighbourhood's least-squares plane (Eq. 14
      at that scale), + 1e-7;
    - log of the distance to the k-th neighbour (the neighbourhood's radius: density);
    - λ1 / (λ1 + λ2 + λ3) (surface variation).

    Then the same 6·len(scales) values averaged over the DESCRIPTOR_SMOOTH nearest query
    points (as Eq. 15 smooths s), the same values minus their median over the cloud, and
    four values of the whole cloud: the medians of log λ1 at each scale and the log mean
    nearest-neighbour spacing of the query points. Deterministic for a ``seed``.
    """
    from scipy.spatial import cKDTree

    pts = as_points(unit_points, "unit_points")
    n = len(pts)
    if n <= DESCRIPTOR_MIN_K:
        raise ValueError(f"need more than {DESCRIPTOR_MIN_K} points, got {n}")
    rng = np.random.default_rng(seed)
    support = pts if n <= DESCRIPTOR_SUPPORT else pts[rng.choice(n, DESCRIPTOR_SUPPORT, False)]
    query = np.sort(rng.choice(n, min(n, DESCRIPTOR_QUERIES), replace=False)).astype(np.int64)
    q = pts[query]
    ks = [
        min(len(support) - 1, max(DESCRIPTOR_MIN_K, round(c * len(support) / 5000)))
        for c in DESCRIPTOR_SCALES
    ]
    dist, idx = cKDTree(support).query(q, k=max(ks), workers=-1)
    per_scale = []
    for k in ks:
        nb = support[idx[:, :k]]
        centroid = nb.mean(axis=1)
        centered = nb - centroid[:, None, :]
        cov = np.einsum("qki,qkj->qij", centered, centered) / k
        lam, vec = np.linalg.eigh(cov)
        lam = np.maximum(lam, 1e-14)
        plane = np.abs(((q - centroid) * vec[:, :, 0]).sum(axis=1))
        per_scale += [
            np.log(lam[:, 0]),
            np.log(lam[:, 1]),
            np.log(lam[:, 2]),
            np.log(plane + 1e-7),
            np.log(np.maximum(dist[:, k - 1], 1e-12)),
            lam[:, 0] / lam.sum(axis=1),
        ]
    local = np.stack(per_scale, axis=1)
    tree = cKDTree(q)
    smooth_k = min(len(q), DESCRIPTOR_SMOOTH)
    near = tree.query(q, k=smooth_k, workers=-1)[1].reshape(len(q), smooth_k)
    smoothed = local[near].mean(axis=1)
    median = np.median(local, axis=0)
    spacing = tree.query(q, k=2)[0][:, 1] if len(q) > 1 else np.ones(1)
    whole = np.concatenate(
        [median[::DESCRIPTOR_PER_SCALE], [np.log(max(float(np.mean(spacing)), 1e-12))]]
    )
    glob = np.broadcast_to(whole, (len(q), len(whole)))
    features = np.concatenate([local, smoothed, local - median, glob], axis=1)
    return features.astype(np.float32), query
