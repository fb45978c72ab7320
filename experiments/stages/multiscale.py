"""Prototype: per-point scale selection of the projection's fit by a test on the inner points."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.project import _fit, aggregate

CHUNK = 4096


def fits_at(q, surf, tree, k, weights=None, workers=-1):
    dist, idx = tree.query(q, k=k, workers=workers)
    h2 = np.maximum(dist[:, -1:] ** 2, 1e-24)
    w = np.exp(-(dist**2) / h2)
    if weights is not None:
        w = w * weights[idx]
    c, t, n, coef, *_ = _fit(surf[idx], w)
    return c, t, n, coef, dist[:, -1]


def height(c, t, n, coef, p):
    """signed residual of points p (B, K, 3) against fits."""
    rel = p - c[:, None, :]
    u = (rel * t[:, None, 0]).sum(-1)
    v = (rel * t[:, None, 1]).sum(-1)
    h = (rel * n[:, None, :]).sum(-1)
    poly = coef[:, None, 0] * u * u + coef[:, None, 1] * u * v + coef[:, None, 2] * v * v
    poly = poly + coef[:, None, 3] * u + coef[:, None, 4] * v + coef[:, None, 5]
    return h - poly


def move(q, c, t, n, coef, reach):
    rel = q - c
    u = (rel * t[:, 0]).sum(1)
    v = (rel * t[:, 1]).sum(1)
    hgt = (
        coef[:, 0] * u * u
        + coef[:, 1] * u * v
        + coef[:, 2] * v * v
        + coef[:, 3] * u
        + coef[:, 4] * v
        + coef[:, 5]
    )
    foot = c + u[:, None] * t[:, 0] + v[:, None] * t[:, 1]
    moved = foot + hgt[:, None] * n
    far = np.linalg.norm(moved - q, axis=1) > reach
    moved[far] = foot[far]
    stay = far & (np.linalg.norm(foot - q, axis=1) > reach)
    moved[stay] = q[stay]
    return moved


def project_multiscale(
    points,
    surface,
    scales=(12, 48, 192, 768),
    inner=24,
    gamma=2.5,
    radius=None,
    workers=-1,
    return_choice=False,
):
    q = np.asarray(points, dtype=np.float64)
    surf = np.asarray(surface, dtype=np.float64)
    tree = cKDTree(surf)
    # aggregated clouds for large scales
    levels = []
    if radius is None:
        d = tree.query(surf[:: max(1, len(surf) // 2000)], k=33, workers=workers)[0]
        radius = float(np.median(d[:, -1]))
    for k in scales:
        if k <= 64:
            levels.append((k, surf, tree, None))
        else:
            per_cell = k / 64.0
            cell = radius * math.sqrt(per_cell * math.pi / 32.0)
            cen, cnt = aggregate(surf, cell)
            if cnt.mean() < 0.8 * per_cell:
                cen, cnt = aggregate(surf, cell * math.sqrt(per_cell / cnt.mean()))
            kk = int(min(len(cen), max(32, round(k / cnt.mean()))))
            levels.append((kk, cen, cKDTree(cen), cnt))
    out = np.empty_like(q)
    choice = np.zeros(len(q), dtype=np.int64)
    for lo in range(0, len(q), CHUNK):
        qq = q[lo : lo + CHUNK]
        idx_in = tree.query(qq, k=inner, workers=workers)[1]
        pin = surf[idx_in]
        alive = np.ones(len(qq), bool)
        chosen = np.zeros(len(qq), np.int64)
        fits = []
        for li, (k, s, tr, wts) in enumerate(levels):
            f = fits_at(qq, s, tr, k, wts, workers)
            fits.append(f)
            if li == 0:
                continue
            r = height(*f[:4], pin)
            mean = r.mean(1)
            sd = r.std(1, ddof=1)
            tstat = np.abs(mean) / (sd / math.sqrt(inner) + 1e-12)
            ok = alive & (tstat < gamma)
            chosen[ok] = li
            alive = ok
        res = np.empty_like(qq)
        for li, f in enumerate(fits):
            sel = chosen == li
            if sel.any():
                res[sel] = move(qq[sel], *(a[sel] for a in f))
        out[lo : lo + CHUNK] = res
        choice[lo : lo + CHUNK] = chosen
    return (out, choice) if return_choice else out


def robust_noise(surf, tree, k=32, samples=2000, seed=0):
    from pcsnet.project import _fit

    rng = np.random.default_rng(seed)
    at = surf[rng.choice(len(surf), size=min(samples, len(surf)), replace=False)]
    dist, idx = tree.query(at, k=k + 1)
    r = _fit(surf[idx[:, 1:]], np.ones((len(at), k)))[4]
    return 1.4826 * float(np.median(np.abs(r))) * math.sqrt(k / (k - 6)), float(
        np.median(dist[:, -1])
    )


def project_guarded(
    points, surface, k=None, guard_div=4, tau=3.0, iterations=1, workers=-1, kmax=384
):
    from pcsnet.project import project_support

    q = np.asarray(points, dtype=np.float64)
    surf = np.asarray(surface, dtype=np.float64)
    tree = cKDTree(surf)
    sigma, radius = robust_noise(surf, tree)
    ratio = sigma / radius
    if k is None:
        k = int(min(kmax, max(12, round(12 + 1500.0 * max(0.0, ratio - 0.08)))))
    out = q
    for _ in range(iterations):
        big = project_support(out, surf, k, radius, workers=workers)
        kg = max(12, k // guard_div)
        if kg < k and tau > 0:
            small = project_support(out, surf, kg, radius, workers=workers)
            d = np.linalg.norm(big - small, axis=1)
            med = np.median(d)
            spread = 1.4826 * np.median(np.abs(d - med))
            bad = d > med + tau * spread
            big[bad] = small[bad]
        out = big
    return out, k


def project_ici(
    points, surface, scales=(12, 48, 192, 384), gamma=2.0, workers=-1, return_choice=False
):
    """Intersection of confidence intervals over the scales: the largest support whose
    projected height stays within gamma standard errors of every smaller one's."""
    import pcsnet.project as pj

    q = np.asarray(points, dtype=np.float64)
    surf = np.asarray(surface, dtype=np.float64)
    noise = pj.estimate_noise(surf)
    sig = max(noise.sigma, 1e-12)
    levels = []
    for k in scales:
        if k <= 64:
            levels.append((k, surf, cKDTree(surf), np.ones(len(surf))))
        else:
            per_cell = k / 64.0
            cell = noise.radius * math.sqrt(per_cell * math.pi / 32.0)
            cen, cnt = pj.aggregate(surf, cell)
            if cnt.mean() < 0.8 * per_cell:
                cen, cnt = pj.aggregate(surf, cell * math.sqrt(per_cell / cnt.mean()))
            kk = int(min(len(cen), max(32, round(k / cnt.mean()))))
            levels.append((kk, cen, cKDTree(cen), cnt))
    out = np.empty_like(q)
    choice = np.zeros(len(q), np.int64)
    fits_all = []
    for lo in range(0, len(q), CHUNK):
        qq = q[lo : lo + CHUNK]
        moved, se, normals, parts = [], [], [], []
        for k, s, tr, cnt in levels:
            dist, idx = tr.query(qq, k=k, workers=workers)
            h2 = np.maximum(dist[:, -1:] ** 2, 1e-24)
            w = np.exp(-(dist**2) / h2) * cnt[idx]
            c, t, n, coef, *_ = pj._fit(s[idx], w)
            f = pj.Fits(c, t, n, coef, dist[:, -1])
            parts.append(f)
            moved.append(f.apply(qq))
            neff = w.sum(1) ** 2 / (w**2 / cnt[idx]).sum(1)
            se.append(sig * np.sqrt(4.0 / neff))
            normals.append(n)
        ref = normals[min(1, len(normals) - 1)]
        lo_b = np.full(len(qq), -np.inf)
        hi_b = np.full(len(qq), np.inf)
        alive = np.ones(len(qq), bool)
        chosen = np.zeros(len(qq), np.int64)
        for j in range(len(levels)):
            h = ((moved[j] - qq) * ref).sum(1)
            lo_b = np.maximum(lo_b, h - gamma * se[j])
            hi_b = np.minimum(hi_b, h + gamma * se[j])
            alive &= lo_b <= hi_b
            chosen[alive] = j
        res = np.empty_like(qq)
        fit = parts[0]
        for j in range(1, len(levels)):
            fit = fit.where(chosen == j, parts[j])
        for j in range(len(levels)):
            sel = chosen == j
            res[sel] = moved[j][sel]
        out[lo : lo + CHUNK] = res
        choice[lo : lo + CHUNK] = chosen
        fits_all.append(fit)
    fits = pj.Fits(
        *(
            np.concatenate([getattr(f, a) for f in fits_all])
            for a in ("centroid", "tangents", "normal", "coef", "reach")
        )
    )
    return (out, fits, choice) if return_choice else (out, fits)
