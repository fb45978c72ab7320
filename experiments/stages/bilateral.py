"""Prototype: the projection's large fit with bilateral weights about a small anchor fit
(neighbours far from the anchor's plane, beyond the noise and the anchor's curvature, count
less), so that a support straddling a thin wall keeps to the nearer sheet."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

import pcsnet.project as pj

CHUNK = 4096


GUARD_SPREAD = 3.0  # the guard these variants were measured with: median gap + 3 MADs


def bilateral_fits(q, surf, k, radius, sigma, anchor_k=24, tau=3.0, workers=-1):
    tree = cKDTree(surf)
    anchor = pj.fit_at(q, surf, anchor_k, workers, tree=tree)
    if k <= 64:
        cen, cnt, kk = surf, np.ones(len(surf)), k
    else:
        per_cell = k / 64.0
        cell = radius * math.sqrt(per_cell * math.pi / 32.0)
        cen, cnt = pj.aggregate(surf, cell)
        if cnt.mean() < 0.8 * per_cell:
            cen, cnt = pj.aggregate(surf, cell * math.sqrt(per_cell / cnt.mean()))
        kk = int(min(len(cen), max(32, round(k / cnt.mean()))))
    ctree = cKDTree(cen)
    parts = []
    for lo in range(0, len(q), CHUNK):
        qq = q[lo : lo + CHUNK]
        dist, idx = ctree.query(qq, k=kk, workers=workers)
        h2 = np.maximum(dist[:, -1:] ** 2, 1e-24)
        w = np.exp(-(dist**2) / h2) * cnt[idx]
        c0 = anchor.centroid[lo : lo + CHUNK]
        n0 = anchor.normal[lo : lo + CHUNK]
        co = anchor.coef[lo : lo + CHUNK]
        kappa = 2.0 * np.maximum(np.abs(co[:, 0]), np.abs(co[:, 2])) + np.abs(co[:, 1])
        rel = cen[idx] - c0[:, None, :]
        off = (rel * n0[:, None, :]).sum(-1)
        d2 = (rel**2).sum(-1) - off**2
        band = tau * sigma + 0.5 * kappa[:, None] * d2
        w = w * np.exp(-((off / np.maximum(band, 1e-12)) ** 2))
        c, t, n, coef, *_ = pj._fit(cen[idx], w)
        parts.append((c, t, n, coef, dist[:, -1]))
    return pj.Fits(*(np.concatenate([p[i] for p in parts]) for i in range(5)))


RATIO = [0.10, 0.20, 0.25, 0.30, 0.34, 0.36, 0.38, 0.40, 0.41]
TRUE_OVER_EST = [0.93, 1.0, 1.12, 1.25, 1.5, 1.75, 2.15, 2.8, 3.5]


def corrected_sigma(noise):
    ratio = noise.sigma / max(noise.radius, 1e-12)
    return noise.sigma * float(np.interp(ratio, RATIO, TRUE_OVER_EST))


def project_bilateral(points, surface, tau=3.0, workers=-1, correct=True):
    pts = np.asarray(points, dtype=np.float64)
    surf = np.asarray(surface, dtype=np.float64)
    noise = pj.estimate_noise(surf)
    k = pj.support_size(noise)
    sig = corrected_sigma(noise) if correct else noise.sigma
    fits = bilateral_fits(pts, surf, k, noise.radius, sig, tau=tau, workers=workers)
    out = fits.apply(pts)
    guard_k = max(pj.GUARD_K, k // pj.GUARD_DIVISOR)
    if k > guard_k:
        small = pj.fit_support(pts, surf, guard_k, noise.radius, workers)
        near = small.apply(pts)
        gap = np.linalg.norm(out - near, axis=1)
        med = float(np.median(gap))
        spread = 1.4826 * float(np.median(np.abs(gap - med)))
        refused = gap > med + GUARD_SPREAD * spread
        out[refused] = near[refused]
        fits = fits.where(refused, small)
    return out, fits
