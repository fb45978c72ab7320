"""Patches: seed placement, Voronoi cells, fixed-size patch extraction and the patch frame.

A patch is the Voronoi cell of a seed (each point belongs to its nearest seed). The network
sees exactly ``n`` points per patch, expressed in the patch frame: centred at the seed and
scaled so that the farthest patch point is at distance 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.sampling import as_points, farthest_point_sampling

# FPS over more than this many points runs on a random subsample (keeps seeding ~linear in N)
SEED_SUBSAMPLE = 200_000
# Lloyd steps on the seeds run on a subsample of this many points per cell (at least the
# minimum): enough for the cell centroids
LLOYD_POINTS_PER_CELL = 100
LLOYD_MIN_POINTS = 30_000
_PATCH_BLOCK = 1 << 19  # patch points normalised per block in extract_patches


def fps_seeds(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Indices ``(k,) int64`` of k patch seeds by FPS; on clouds larger than
    ``SEED_SUBSAMPLE`` FPS runs on a random subsample of that size (the seeds still index
    ``points : (N, 3)``), so the cost stays about linear in N."""
    pts = as_points(points)
    n = len(pts)
    if not 0 < k <= n:
        raise ValueError(f"number of seeds must be in [1, {n}], got {k}")
    if n <= SEED_SUBSAMPLE or k * 4 > SEED_SUBSAMPLE:
        return farthest_point_sampling(pts, k, seed)
    sub = np.sort(np.random.default_rng(seed).choice(n, SEED_SUBSAMPLE, replace=False))
    return sub[farthest_point_sampling(pts[sub], k, seed)]


def lloyd_seeds(
    points: np.ndarray, seeds: np.ndarray, iterations: int, seed: int, weighted: bool = True
) -> np.ndarray:
    """``iterations`` Lloyd steps on the seed indices ``seeds : (K,)`` of ``points : (N, 3)``:
    each seed moves to the input point nearest the centroid of its Voronoi cell, every input
    point weighted by the surface area it stands for (the squared distance to its 8th nearest
    neighbour, so that a densely sampled region does not pull the centroids). The cells come
    out of nearly equal area, so that the m outputs of every patch have the same spacing. The
    steps run on a random subsample of ``LLOYD_POINTS_PER_CELL`` points per cell (at least
    ``LLOYD_MIN_POINTS``): enough for the centroids. A step whose seeds would collide (two
    snapped to one point) is not taken. ``weighted`` False: every point weighs the same (the
    lab's comparison). Returns ``(K,) int64`` indices into ``points``."""
    pts = as_points(points)
    idx = np.asarray(seeds, dtype=np.int64)
    if iterations <= 0 or len(idx) < 2:
        return idx
    n = len(pts)
    k = len(idx)
    # the centroids need only some points per cell: LLOYD_POINTS_PER_CELL on average
    size = min(n, max(LLOYD_MIN_POINTS, LLOYD_POINTS_PER_CELL * k))
    sub = np.arange(n)
    if size < n:
        sub = np.sort(np.random.default_rng(seed + 1).choice(n, size, replace=False))
    cloud = pts[sub]
    tree = cKDTree(cloud, balanced_tree=False)  # sliding midpoint: a faster build
    # the queries run in the tree's leaf order (neighbouring queries walk the same nodes:
    # several times faster than the random order of the subsample) and are scattered back
    leaf = tree.indices
    ordered = cloud[leaf]
    area = np.ones(len(cloud))
    if weighted:
        kk = min(9, len(cloud))
        area[leaf] = tree.query(ordered, k=kk, workers=-1)[0][:, -1] ** 2
        area = np.maximum(area, 1e-30)
    cur = pts[idx]
    label = np.empty(len(cloud), dtype=np.intp)
    for _ in range(iterations):
        label[leaf] = _nearest_seed(cur, ordered)
        mass = np.bincount(label, area, k)
        cen = np.stack([np.bincount(label, area * cloud[:, c], k) for c in range(3)], axis=1)
        moved = mass > 0
        cen[moved] /= mass[moved, None]
        cen[~moved] = cur[~moved]  # an empty cell keeps its seed
        new = sub[tree.query(cen, k=1, workers=-1)[1]]
        new[~moved] = idx[~moved]
        if len(np.unique(new)) < k:
            break
        idx, cur = new, pts[new]
    return idx


def lloyd_seeds_naive(
    points: np.ndarray, seeds: np.ndarray, iterations: int, seed: int
) -> np.ndarray:
    """Brute-force twin of :func:`lloyd_seeds` (O(N²) memory, small inputs only): the same
    subsample and area weights, with cells, centroids and the snap to the nearest point
    computed by full scans, one cell at a time."""
    pts = as_points(points)
    idx = np.asarray(seeds, dtype=np.int64)
    if iterations <= 0 or len(idx) < 2:
        return idx
    n, k = len(pts), len(idx)
    size = min(n, max(LLOYD_MIN_POINTS, LLOYD_POINTS_PER_CELL * k))
    sub = np.arange(n)
    if size < n:
        sub = np.sort(np.random.default_rng(seed + 1).choice(n, size, replace=False))
    cloud = pts[sub]
    d = np.linalg.norm(cloud[:, None, :] - cloud[None, :, :], axis=2)
    # distance to the 8th nearest other point (column 0 of a sorted row is the point itself)
    area = np.maximum(np.sort(d, axis=1)[:, min(9, len(cloud)) - 1] ** 2, 1e-30)
    for _ in range(iterations):
        to_seed = np.linalg.norm(cloud[:, None, :] - pts[idx][None, :, :], axis=2)
        label = to_seed.argmin(axis=1)
        new = idx.copy()
        for j in range(k):
            cell = label == j
            if not cell.any():  # an empty cell keeps its seed
                continue
            centroid = (area[cell, None] * cloud[cell]).sum(axis=0) / area[cell].sum()
            new[j] = sub[np.linalg.norm(cloud - centroid, axis=1).argmin()]
        if len(np.unique(new)) < k:
            break
        idx = new
    return idx


def voronoi_assign(points: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Cell label ``(N,) int64`` of each point of ``points : (N, 3)``: the index of its nearest
    row of ``seeds : (K, 3)`` (ties go to the lower index, as the KD-tree returns them)."""
    pts = as_points(points)
    sd = as_points(seeds, "seeds")
    return _nearest_seed(sd, pts).astype(np.int64)


def _nearest_seed(seeds: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Row of ``seeds : (K, 3)`` nearest each of ``points : (N, 3)``, ``(N,) intp``: a search
    bounded at three seed spacings prunes most of the tree; the few points farther than that
    from every seed are searched again without the bound."""
    tree = cKDTree(seeds)
    if len(seeds) < 2:
        return np.zeros(len(points), dtype=np.intp)
    bound = 3.0 * float(np.median(tree.query(seeds, k=2)[0][:, 1]))
    dist, label = tree.query(points, k=1, workers=-1, distance_upper_bound=bound)
    far = np.flatnonzero(~np.isfinite(dist))
    if len(far):
        label[far] = tree.query(points[far], k=1, workers=-1)[1]
    return label


def voronoi_assign_weighted(points: np.ndarray, seeds: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Multiplicatively weighted Voronoi cells: point → argmin_j |p - s_j| / r_j, using the
    ``radii : (K,)`` of the seeds (Poisson-disk radii in adaptive mode: small radius, small
    cell). Candidates come from the 8 nearest seeds, and from 4× as many for a point where a
    seed beyond them could still win (the last one's distance over the largest radius is
    below the best score), until none can. Returns ``(N,) int64``."""
    pts = as_points(points)
    sd = as_points(seeds, "seeds")
    r = np.asarray(radii, dtype=np.float64)
    if r.shape != (len(sd),) or not np.all(r > 0):
        raise ValueError(f"radii must be ({len(sd)},) positive, got {r.shape}")
    tree = cKDTree(sd)
    out = np.empty(len(pts), dtype=np.int64)
    todo = np.arange(len(pts))
    kk = min(8, len(sd))
    while len(todo):
        dist, idx = tree.query(pts[todo], k=kk, workers=-1)
        if kk == 1:
            out[todo] = idx
            break
        score = dist / r[idx]
        best = np.argmin(score, axis=1)
        rows = np.arange(len(todo))
        out[todo] = idx[rows, best]
        if kk == len(sd):
            break
        todo = todo[dist[:, -1] < score[rows, best] * r.max()]
        kk = min(4 * kk, len(sd))
    return out


def cells(labels: np.ndarray, k: int) -> list[np.ndarray]:
    """Split point indices by cell label: ``cells(labels)[j]`` is the sorted ``int64`` index
    array of the points in cell j (possibly empty)."""
    lab = np.asarray(labels)
    # a stable sort of 16-bit keys is a radix sort, O(N); the order is the same
    small = len(lab) > 0 and lab.min() >= 0 and lab.max() < 1 << 16
    key = lab.astype(np.uint16) if small else lab
    order = np.argsort(key, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(k + 1))
    return [order[bounds[j] : bounds[j + 1]] for j in range(k)]


@dataclass(frozen=True)
class PatchFrame:
    """``x_patch = (x - center) / scale`` for one patch."""

    center: np.ndarray  # (3,)
    scale: float


def pick_fixed(index: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly n entries of ``index``: a random subset without replacement when it has at
    least n, otherwise all of them followed by random repeats (padding)."""
    if len(index) == 0:
        raise ValueError("cannot build a patch from an empty cell")
    if len(index) >= n:
        return index[rng.choice(len(index), n, replace=False)]
    pad = index[rng.integers(0, len(index), n - len(index))]
    return np.concatenate([index, pad])


def patch_frame(patch: np.ndarray, center: np.ndarray) -> PatchFrame:
    """Frame centred at ``center : (3,)`` whose unit is the distance to the farthest point of
    ``patch : (n, 3)`` (a tiny floor keeps a degenerate patch finite)."""
    c = np.asarray(center, dtype=np.float64)
    scale = float(np.sqrt(((patch - c) ** 2).sum(axis=1).max()))
    return PatchFrame(center=c, scale=max(scale, 1e-9))


def canonical_rotations(batch: np.ndarray) -> np.ndarray:
    """Rotations ``(K, 3, 3) float32`` that turn each patch of ``batch : (K, n, 3)`` into its
    principal frame: ``batch[j] @ rot[j]`` has the patch's normal (least-variance axis) along
    z and its longest axis along x. The columns of ``rot[j]`` are those axes (a proper
    rotation: det +1); ``q @ rot[j].T`` goes back. A surface patch then lies near the xy
    plane whatever its orientation in the cloud, so the network's m output slots can spread
    over it evenly. Signs of the axes follow ``numpy.linalg.eigh`` (deterministic)."""
    x = np.asarray(batch, dtype=np.float64)
    centered = x - x.mean(axis=1, keepdims=True)
    vecs = np.linalg.eigh(centered.transpose(0, 2, 1) @ centered)[1]  # ascending eigenvalues
    rot = vecs[:, :, ::-1].copy()  # x: largest, y: middle, z: smallest (normal)
    flip = np.linalg.det(rot) < 0
    rot[flip, :, 2] *= -1
    return rot.astype(np.float32)


def to_canonical(batch: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``batch : (K, n, 3)`` in the frames of ``rot : (K, 3, 3)`` (see
    :func:`canonical_rotations`)."""
    return np.einsum("kni,kij->knj", batch, rot).astype(np.float32)


def from_canonical(q: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_canonical` for ``q : (K, m, 3)``."""
    return np.einsum("kmj,kij->kmi", q, rot)


def extract_patches(
    points: np.ndarray,
    seed_points: np.ndarray,
    labels: np.ndarray,
    n: int,
    seed: int,
    halo: int = 0,
) -> tuple[np.ndarray, list[PatchFrame], np.ndarray]:
    """Fixed-size network inputs for every cell.

    points : (N, 3), seed_points : (K, 3), labels : (N,) cell of each point. With
    ``halo == 0`` the n points are drawn from the seed's own cell; with ``halo > 0`` they are
    drawn from the seed's ``n + halo`` nearest points (context across the cell border).
    Returns ``batch : (K, n, 3) float32`` in each patch frame, the frames, and
    ``index : (K, n) int64`` of the chosen points in ``points``. Empty cells (possible only
    for weighted cells) fall back to the seed's nearest points.
    """
    pts = as_points(points)
    sd = as_points(seed_points, "seed_points")
    k = len(sd)
    rng = np.random.default_rng(seed)
    groups = cells(np.asarray(labels, dtype=np.int64), k)
    tree = None
    index = np.empty((k, n), dtype=np.int64)
    for j in range(k):  # the draws, cell by cell in one stream; the arithmetic below is batched
        cell = groups[j]
        if halo > 0 or len(cell) == 0:
            if tree is None:
                tree = cKDTree(pts)
            want = min(len(pts), n + halo if halo > 0 else n)
            cell = np.sort(np.atleast_1d(tree.query(sd[j], k=want)[1]).astype(np.int64))
        index[j] = pick_fixed(cell, n, rng)
    batch = np.empty((k, n, 3), dtype=np.float32)
    scale = np.empty(k)
    step = max(1, _PATCH_BLOCK // n)  # cells per block: (block, n, 3) float64 stays small
    for lo in range(0, k, step):
        rows = slice(lo, lo + step)
        offset = pts[index[rows]] - sd[rows, None, :]
        # patch_frame's unit, for a block of patches at once
        dist2 = offset[..., 0] ** 2 + offset[..., 1] ** 2 + offset[..., 2] ** 2  # a row sum
        scale[rows] = np.maximum(np.sqrt(dist2.max(axis=1)), 1e-9)
        batch[rows] = offset / scale[rows, None, None]
    frames = [PatchFrame(center=sd[j].copy(), scale=float(scale[j])) for j in range(k)]
    return batch, frames, index


def poisson_disk_seeds(
    points: np.ndarray, radii: np.ndarray, seed: int, max_seeds: int | None = None
) -> np.ndarray:
    """Saliency-weighted Poisson-disk seed placement (adaptive mode).

    points : (N, 3); radii : (N,) the disk radius wanted at each point (small where the
    surface has detail). Points are visited in a random order (``seed``) and a point becomes a
    seed when no earlier seed lies within ``min(r_p, r_s)`` of it. Returns ``(K,) int64``.
    """
    pts = as_points(points)
    r = np.asarray(radii, dtype=np.float64)
    if r.shape != (len(pts),) or not np.all(r > 0):
        raise ValueError(f"radii must be ({len(pts)},) positive, got {r.shape}")
    order = np.random.default_rng(seed).permutation(len(pts))
    rmax = float(r.max())
    cell = rmax
    grid: dict[tuple[int, int, int], list[int]] = {}
    chosen: list[int] = []
    keys = np.floor(pts / cell).astype(np.int64)
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
    for i in order:
        kx, ky, kz = keys[i]
        p, ri = pts[i], r[i]
        ok = True
        for dx, dy, dz in offsets:
            for j in grid.get((kx + dx, ky + dy, kz + dz), ()):
                lim = min(ri, r[j])
                d = pts[j] - p
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < lim * lim:
                    ok = False
                    break
            if not ok:
                break
        if ok:
            grid.setdefault((int(kx), int(ky), int(kz)), []).append(int(i))
            chosen.append(int(i))
            if max_seeds is not None and len(chosen) >= max_seeds:
                break
    return np.asarray(chosen, dtype=np.int64)
