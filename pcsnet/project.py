"""Projection of simplified points onto local polynomial fits of the input.

A simplifier that moves points (the network, WLOP) can leave them off the surface the input
samples: by its own error on clean input, by the noise it did not average out on noisy
input. This stage takes each output point, fits a quadratic height field to the input points
around it (weighted least squares, Gaussian weights centred on the output point, in the PCA
frame of those points: a jet of degree 2, as in CGAL's ``jet_smooth_point_set``) and moves
the point onto the fit along the fit's normal, keeping its tangential place, so the spacing
the simplifier made stays. The support grows with the input's noise: with ``k`` chosen by
:func:`support_size` from :func:`estimate_noise`, a clean input is fitted over few points
(no smoothing of detail), a noisy one over many (the noise averages out); a cloud denser
than the ones the law was fitted on is measured on a subsample of their size and its
support grows with its density (:func:`support_at_density`). Where the large
support is biased (tight curvature, thin parts, creases), :func:`project_auto` blends
towards a fit over a quarter of it, by how far the two disagree beyond what their
predicted noise explains. Where that support has reached its cap before the noise averaged
out, :func:`fit_average` then moves each point to the mean height, at the point, of its
neighbours' fits (:func:`average_heights`). Only the input and the output points are read;
nothing is learned.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields
from itertools import repeat

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.native import fits_module
from pcsnet.neighbours import Grid, cell_points_for, spatial_order
from pcsnet.sampling import as_points, column_max, column_min, search_tree

GUARD_K = 24  # least support of the small fit the large one is blended with (project_auto)
GUARD_DIVISOR = 4  # that fit's support: the large one's over this
BLEND_NEIGHBOURS = 16  # output points over which the blend averages gaps and variances
# median over a cloud of gap² / (its expected variance) between the small and the large fit
# where neither is biased (noisy spheres, σ from 0.25% to 2%: 0.37 to 0.47); a cloud whose
# median is higher has noise the variance model misses, and its variances are scaled up
BLEND_RATIO = 0.45
# a first pass whose variance scale exceeds this ran from points too far off the surface for
# the variance model (noise of the order of the small fit's radius): a second pass starts
# from its output, on the surface, where the model holds again (SECOND_PASS_SCALE)
REPASS_SCALE = 2.0
# the second pass starts from points on the surface, where the variance model holds (val, 12
# meshes at 1% and 2%: the scale its median gap asks for is 1.0-1.49): it scales its
# variances by at most this, so that a higher median gap there, the large fit's bias over
# most of the cloud (thin walls, creases), is what the blend follows
SECOND_PASS_SCALE = 1.0
# a second pass whose median gap asks for a scale within this ran on a cloud whose first
# pass met noise of the order of the small fits' radius; above it, the gap is bias
SECOND_PASS_NOISE = 1.5
ANCHOR_K = 24  # support of the anchor fit whose plane the large fit's neighbours are weighed by
BAND = 3.0  # the anchor band's half-width at the anchor, in noise σ
# the true Gaussian σ over estimate_noise's σ, against the estimate's σ / r: a fit over 32
# neighbours absorbs more of the noise the closer σ comes to its radius (measured on the val
# meshes at σ from 0.25% to 3% of the radius)
_RATIO = (0.10, 0.20, 0.25, 0.30, 0.34, 0.36, 0.38, 0.40, 0.41)
_TRUE_OVER_ESTIMATE = (0.93, 1.0, 1.12, 1.25, 1.5, 1.75, 2.15, 2.8, 3.5)
SUPPORT_LEAST = 12  # the support support_size gives a clean surface sampled finely
SUPPORT_MOST = 384  # the largest support support_size gives
# the cloud size the support law, its cap and the noise calibration were fitted at (the
# bench's clouds: 150K points on each val mesh in its unit sphere). The noise of a larger
# cloud is measured on a random subsample of this many points, where the calibration holds
# (at 1M points and σ = 2% the 32-point fits' radius is about half σ, and σ comes out up to
# 20% low on the val meshes), and its support (support_at_density) grows with the density
# over the subsample's
REFERENCE_POINTS = 150_000
# the support over the law's, against the density over the reference: d ** DENSITY_POWER
# (val meshes at 1M points: 0.5 lowers p2f at 1% and 2%, 0.75 gains more at 2% but loses at
# 1%); and at least the points within SUPPORT_SIGMAS calibrated σ, so that the fits' plane is
# set by the surface rather than by the noise (at 150K points it stays below the cap up to
# σ = 2%)
DENSITY_POWER = 0.5
SUPPORT_SIGMAS = 3.0
# the queries the input's shared search (surface_tree(points)) answers take 1 (the merge's
# data filter), 33 (the noise estimate) and 12 to 64 neighbours (the anchor, small and raw
# fits): cells sized for 32 answer each of them faster than the smallest cells (150K points:
# 15-45% for k = 1 to 64)
SHARED_K = 32
# average_heights: the fits averaged at each point (its own included), the least cosine
# between a neighbour fit's normal and the point's own for that fit to count (about 26°: a
# fit across a crease does not)
AVERAGE_K = 12
AVERAGE_COS = 0.9
AVERAGE_GATE = 3.0  # a neighbour's fit farther than this many predicted deviations does not count
_CHUNK = 4096  # points per neighbour search
# the input smoothing (smooth_points): neighbours per fit, as CGAL's jet_smooth_point_set
# takes by default; a fit made at every SMOOTH_EVERY-th input point; fits per block (their
# arrays stay near 40 MB)
SMOOTH_K = 48
SMOOTH_EVERY = 4
_SMOOTH_BLOCK = 1 << 18
_BLOCK = 256  # neighbourhoods per fit: a (block, 6, k) array stays in cache


@dataclass(frozen=True)
class NoiseEstimate:
    """Noise of a cloud against its own local quadratic fits."""

    sigma: float  # robust spread of the fits' residuals, corrected for the fitted coefficients
    spacing: float  # median nearest-neighbour distance of the cloud
    radius: float  # median distance to the farthest of the fit's neighbours
    fit_points: int  # neighbours per fit
    samples: int  # fits measured
    # the cloud's points over those of the subsample measured (1: the cloud itself); spacing
    # and radius are the subsample's
    density: float = 1.0
    # with a subsample: support_size and the radius of the same estimate on the whole cloud
    cloud_support: int = 0
    whole_radius: float = 0.0

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_record(cls, record: dict) -> NoiseEstimate:
        """The estimate held in a record that carries :meth:`as_dict`'s keys (the
        projection's, :func:`project_auto`)."""
        return cls(**{f.name: record[f.name] for f in fields(cls) if f.name in record})

    def cloud_radius(self) -> float:
        """The radius of a ``fit_points``-point fit in the cloud itself: ``whole_radius``
        where measured, else ``radius`` over √density (on a surface the points within a
        radius grow as its square)."""
        if self.whole_radius > 0:
            return self.whole_radius
        return self.radius / math.sqrt(self.density) if self.density > 1 else self.radius

    def calibrated_sigma(self) -> float:
        """σ of the Gaussian noise this estimate comes from: ``sigma`` corrected by the
        measured ratio of the two at this σ / r."""
        if self.radius <= 0:
            return self.sigma
        ratio = self.sigma / self.radius
        return self.sigma * float(np.interp(ratio, _RATIO, _TRUE_OVER_ESTIMATE))


def _frames(nb: np.ndarray, w: np.ndarray):
    """Weighted PCA frames of neighbourhoods ``nb : (B, k, 3)`` with weights ``w : (B, k)``:
    centroid ``(B, 3)`` and the eigenvectors ``(B, 3, 3)`` as columns, smallest (the normal)
    first."""
    wn = w / w.sum(axis=1, keepdims=True)
    centroid = np.matmul(wn[:, None, :], nb)[:, 0]
    centered = nb - centroid[:, None, :]
    cov = np.matmul(centered.transpose(0, 2, 1) * wn[:, None, :], centered)
    return centroid, np.linalg.eigh(cov)[1]


# the C build of _fit, fit_near, the cell ranks and average_heights' heights, or None
_NATIVE = fits_module()


def _fit(
    nb: np.ndarray,
    w: np.ndarray,
    residuals: bool = True,
    at: np.ndarray | None = None,
    noise: np.ndarray | None = None,
):
    """Weighted quadratic height fields h = a·u² + b·uv + c·v² + d·u + e·v + f of
    neighbourhoods ``nb : (B, k, 3)`` in their PCA frames. Returns centroid ``(B, 3)``,
    tangents ``(B, 2, 3)``, normal ``(B, 3)``, coefficients ``(B, 6)``, the residuals ``(B,
    k)`` (None unless ``residuals``) and the spread ``(B,)`` (None unless ``at``): the
    standard deviation of the fitted height at ``at : (B, 3)``, per unit noise, for
    independent noise in h of variance ``noise : (B, k)`` (× σ², ones when None) at each
    neighbour: x·C·x with C = G⁻¹ XᵀW diag(noise) W X G⁻¹ (G = XᵀWX) and x the monomials
    at ``at``. A small ridge on the non-constant terms (in units of the support's extent)
    keeps flat, collinear or coincident supports solvable and planar. Every product is a
    batched matmul over (B, 6, k) blocks: callers pass a few hundred neighbourhoods at a
    time (``_BLOCK``) so the blocks stay in cache. Without ``residuals``, the C build
    (``pcsnet._fits``, when built) does the same arithmetic one neighbourhood at a time, its
    frames from a Jacobi eigen-solver: the same fits to rounding, the frames' signs
    possibly flipped."""
    if _NATIVE is not None and not residuals:
        return _fit_native(nb, w, at, noise)
    centroid, vecs = _frames(nb, w)
    local = np.matmul(nb - centroid[:, None, :], vecs)  # (B, k, 3): h, u, v
    h, u, v = local[:, :, 0], local[:, :, 1], local[:, :, 2]
    design = np.empty(u.shape + (6,))
    np.multiply(u, u, out=design[:, :, 0])
    np.multiply(u, v, out=design[:, :, 1])
    np.multiply(v, v, out=design[:, :, 2])
    design[:, :, 3] = u
    design[:, :, 4] = v
    design[:, :, 5] = 1.0
    weighted = design.transpose(0, 2, 1) * w[:, None, :]  # (B, 6, k)
    gram = np.matmul(weighted, design)
    rhs = np.matmul(weighted, h[:, :, None])
    wsum = w.sum(axis=1)
    # weighted mean of u² + v², floored so that a support of coincident points (u = v = 0)
    # still gets a ridge and a solvable system
    scale2 = np.maximum((gram[:, 3, 3] + gram[:, 4, 4]) / wsum, 1e-30)
    diag = np.arange(6)
    gram[:, diag[:3], diag[:3]] += (1e-6 * scale2**2 * wsum)[:, None]
    gram[:, diag[3:5], diag[3:5]] += (1e-9 * scale2 * wsum)[:, None]
    gram[:, 5, 5] += 1e-12 * wsum
    spread = None
    if at is None:
        coef = np.linalg.solve(gram, rhs)[:, :, 0]
    else:
        pq = np.matmul((at - centroid)[:, None, :], vecs[:, :, 1:])[:, 0]  # (B, 2): u, v
        x = np.stack([pq[:, 0] ** 2, pq[:, 0] * pq[:, 1], pq[:, 1] ** 2, pq[:, 0], pq[:, 1]], 1)
        x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
        # one solve for the coefficients and for G⁻¹x (G is symmetric): the height at ``at``
        # is (G⁻¹x)·XᵀW h, a weighted sum of the neighbours' heights
        both = np.linalg.solve(gram, np.concatenate([rhs, x[:, :, None]], axis=2))
        coef = both[:, :, 0]
        lever = np.matmul(both[:, None, :, 1], weighted)[:, 0]  # (B, k)
        var = (lever * lever * (1.0 if noise is None else noise)).sum(axis=1)
        spread = np.sqrt(var)
    residual = h - np.matmul(design, coef[:, :, None])[:, :, 0] if residuals else None
    tangents = vecs[:, :, 1:].transpose(0, 2, 1)
    return centroid, tangents, vecs[:, :, 0], coef, residual, spread


def _fit_native(nb, w, at, noise):
    """:func:`_fit` without residuals through ``pcsnet._fits``."""
    b, k = w.shape
    centroid, vecs = np.empty((b, 3)), np.empty((b, 3, 3))
    coef, spread = np.empty((b, 6)), np.empty(b)
    c = np.ascontiguousarray
    at_ = None if at is None else c(at, dtype=np.float64)
    noise_ = None if noise is None else c(noise, dtype=np.float64)
    args = (c(nb, dtype=np.float64), c(w, dtype=np.float64), at_, noise_)
    if _NATIVE.fit(b, k, *args, centroid, vecs, coef, spread):
        raise np.linalg.LinAlgError("Singular matrix")
    tangents = vecs[:, :, 1:].transpose(0, 2, 1)
    return centroid, tangents, vecs[:, :, 0], coef, None, spread if at is not None else None


def estimate_noise(
    points: np.ndarray,
    k: int = 32,
    samples: int = 2000,
    seed: int = 0,
    tree: Grid | cKDTree | None = None,
    reference: int | None = None,
) -> NoiseEstimate:
    """Noise level of ``points : (N, 3)``: the robust spread (1.4826 × median absolute
    value) of the residuals of unweighted quadratic fits to the ``k`` nearest neighbours of
    ``samples`` random points, times √(k / (k − 6)) (six fitted coefficients), and the
    median nearest-neighbour spacing. On a clean surface the residual is the fit's own error
    (cubic terms), far below the spacing; with Gaussian noise of std σ it is about σ while σ
    is well below the fits' radius, and falls short of it as σ nears that radius (the fit
    absorbs part of the noise): :meth:`NoiseEstimate.calibrated_sigma` corrects for that. In
    the points' units. ``tree``: a search of ``points`` (:func:`surface_tree`) when one is at
    hand. A cloud of more than ``reference`` points (None: :data:`REFERENCE_POINTS`; 0: no
    limit) is measured on a random subsample of that many (:attr:`NoiseEstimate.density`:
    how much denser the cloud is)."""
    pts = as_points(points)
    n = len(pts)
    k = min(k, n - 1)
    if k < 8:
        return NoiseEstimate(sigma=0.0, spacing=0.0, radius=0.0, fit_points=k, samples=0)
    rng = np.random.default_rng(seed)
    density = 1.0
    reference = REFERENCE_POINTS if reference is None else int(reference)
    cloud_support, whole_radius = 0, 0.0
    if reference and n > reference:
        # a denser cloud is measured on a random subsample of the reference's size, and on
        # itself for the support the law gives at its own density and its fits' radius
        whole = estimate_noise(pts, k, samples, seed, tree, reference=0)
        cloud_support, whole_radius = support_size(whole), whole.radius
        pts = pts[np.sort(rng.choice(n, size=reference, replace=False))]
        density, n, tree = len(points) / reference, reference, None
    at = pts[rng.choice(n, size=min(samples, n), replace=False)]
    tree = surface_tree(pts) if tree is None else tree
    dist, idx = tree.query(at, k=k + 1, workers=-1)
    spacing = float(np.median(dist[:, 1]))
    radius = float(np.median(dist[:, -1]))
    nb = pts[idx[:, 1:]]
    residual = _fit(nb, np.ones(nb.shape[:2]))[4]
    # the median absolute residual, not the rms: the fits that straddle a crease or a thin
    # part have residuals far above the noise, and a few of them would set an rms
    sigma = float(1.4826 * np.median(np.abs(residual)) * math.sqrt(k / (k - 6)))
    return NoiseEstimate(sigma, spacing, radius, k, len(at), density, cloud_support, whole_radius)


def surface_tree(points: np.ndarray, k: int = 0) -> Grid:
    """The nearest-neighbour search of ``points`` the fits use: a
    :class:`pcsnet.neighbours.Grid` (exact, the tree's distances to the bit, faster to
    build and to query on a surface), its cells sized for queries of ``k`` neighbours when
    that is known (0: a search shared by queries of several k, sized for ``SHARED_K``)."""
    return Grid(points, cell_points_for(k or SHARED_K))


def aggregate(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroids ``(C, 3) float64`` and point counts ``(C,) float64`` of the occupied cells
    of a grid of edge ``cell`` (anchored at the bounding-box minimum) over ``points : (N,
    3)``. A count-weighted fit to the centroids sums the same points as a fit to the points
    themselves, up to each cell's own spread: a fit over k points costs k / (mean count)."""
    pts = as_points(points)
    if not cell > 0:
        raise ValueError(f"cell must be > 0, got {cell}")
    lo = column_min(pts)
    if _NATIVE is not None and hasattr(_NATIVE, "cell_ranks") and len(pts):
        # the same cells and order from the C build: floor((p - lo) / cell) is monotone in
        # p, so the largest cell index of each axis is the one of its largest coordinate
        dims = (np.floor((column_max(pts) - lo) / cell).astype(np.int64) + 1).tolist()
        inverse = np.empty(len(pts), dtype=np.int64)
        data = np.ascontiguousarray(pts, dtype=np.float64)
        _NATIVE.cell_ranks(data, len(pts), *map(float, lo), float(cell), *dims, inverse)
    else:
        inverse = _cell_ranks(pts, lo, cell)
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, pts[:, d]) for d in range(3)], axis=1)
    return sums / counts[:, None], counts.astype(np.float64)


def _cell_ranks(pts: np.ndarray, lo: np.ndarray, cell: float) -> np.ndarray:
    """Each point's cell of :func:`aggregate`, ranked in ascending key order."""
    rel = pts - lo
    rel /= cell
    ijk = np.floor(rel, out=rel).astype(np.int64)
    del rel
    dims = column_max(ijk) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    del ijk
    # the cells in key order, as np.unique gives them, from one unstable argsort (np.unique's
    # inverse takes a stable one, three times slower at 10M points); the sums still run in
    # the points' own order (bincount), so every centroid is the same to the bit
    order = np.argsort(key)
    sorted_key = key[order]
    first = np.empty(len(key), dtype=bool)
    first[:1] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
    inverse = np.empty(len(key), dtype=np.intp)
    inverse[order] = np.cumsum(first) - 1
    return inverse


@dataclass(frozen=True)
class Fits:
    """Local quadratic height fields, one per point: ``centroid (M, 3)``, ``tangents (M, 2,
    3)``, ``normal (M, 3)``, ``coef (M, 6)`` of h = a·u² + b·uv + c·v² + d·u + e·v + f in the
    frame, ``reach (M,)``, the radius of each fit's support, and ``spread (M,)`` (None when
    not known), the standard deviation of each fit's height at the point it was made for,
    per unit noise σ of its input points."""

    centroid: np.ndarray
    tangents: np.ndarray
    normal: np.ndarray
    coef: np.ndarray
    reach: np.ndarray
    spread: np.ndarray | None = None

    def where(self, mask: np.ndarray, other: Fits) -> Fits:
        """These fits, with ``other``'s in the rows where ``mask : (M,) bool`` is set."""
        out = {}
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a is None or b is None:
                out[f.name] = None
                continue
            out[f.name] = np.where(mask.reshape(-1, *[1] * (a.ndim - 1)), b, a)
        return Fits(**out)

    def reorder(self, rows: np.ndarray) -> None:
        """Puts the fits of ``rows`` (a permutation) in that order, in place, one array at a
        time (a copy of every array at once would hold twice the fits of a large cloud)."""
        for f in fields(self):
            a = getattr(self, f.name)
            if a is not None:
                a[...] = a[rows]

    def rows(self, index) -> Fits:
        """The fits of ``index`` (an integer array or a slice), as a new :class:`Fits`."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        return Fits(**{name: None if a is None else a[index] for name, a in arrays.items()})

    def surfaces(self) -> tuple[np.ndarray, ...]:
        """(centroid, tangents, normal, coef, reach): the surfaces :func:`pcsnet.relax.relax`
        keeps the points on, and their supports' radii."""
        return self.centroid, self.tangents, self.normal, self.coef, self.reach

    def _uv(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``points`` as float64 and their tangential coordinates u, v in each fit's frame."""
        q = np.asarray(points, dtype=np.float64)
        rel = q - self.centroid
        return q, (rel * self.tangents[:, 0]).sum(axis=1), (rel * self.tangents[:, 1]).sum(axis=1)

    def normals_at(self, points: np.ndarray) -> np.ndarray:
        """Unit normals ``(M, 3)`` of each fit's height field at ``points : (M, 3)`` (taken
        at their tangential coordinates; signs as the fits' frames have them)."""
        _, u, v = self._uv(points)
        a, b, c, d, e = self.coef[:, :5].T
        # the surface point + h·n has tangents t_u + h_u·n and t_v + h_v·n
        hu, hv = 2.0 * a * u + b * v + d, b * u + 2.0 * c * v + e
        n = self.normal - hu[:, None] * self.tangents[:, 0] - hv[:, None] * self.tangents[:, 1]
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``points : (M, 3)`` moved along each fit's normal onto it, their tangential
        coordinates kept; a move longer than the fit's reach goes to the fit's plane instead,
        and a point whose plane is farther than that stays: a quadratic extrapolated past its
        support (a point beside a thin part, all its neighbours on one side) can fly off."""
        q, u, v = self._uv(points)
        basis = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=1)
        height = (basis * self.coef).sum(axis=1)
        foot = self.centroid + u[:, None] * self.tangents[:, 0] + v[:, None] * self.tangents[:, 1]
        moved = foot + height[:, None] * self.normal
        far = np.linalg.norm(moved - q, axis=1) > self.reach
        moved[far] = foot[far]
        stay = far & (np.linalg.norm(foot - q, axis=1) > self.reach)
        moved[stay] = q[stay]
        return moved


def fit_at(
    points: np.ndarray,
    surface: np.ndarray,
    k: int,
    workers: int = -1,
    weights: np.ndarray | None = None,
    tree: Grid | cKDTree | None = None,
    anchor: Fits | None = None,
    band: float = 0.0,
    inner: int = 0,
    spread: bool = True,
):
    """:class:`Fits` at ``points : (M, 3)``: for each, the ``k`` points of ``surface : (N,
    3)`` nearest it, Gaussian weights exp(−d²/h²) with h the distance to the k-th of them (so
    the nearest count most), times ``weights : (N,)`` when given (the counts of
    :func:`aggregate`'s centroids), and a weighted quadratic height field in their PCA frame.
    With ``anchor`` (one fit per point, from a small support) and ``band`` > 0, each
    neighbour's weight is also multiplied by exp(−(o / b)²), o its distance from the
    anchor's plane and b = band + κ·d²/2 (d its distance along the plane, κ the anchor's
    largest curvature): where the support straddles a thin wall or a crease, the points of
    the far sheet count little, while a curved surface keeps its points. Needs 6 <= k <= N.
    With ``inner`` (6 <= inner < k), also the fits to the ``inner`` nearest of the same
    neighbours (from the same search, without the band, without spreads): returns ``(fits,
    inner_fits)``. ``spread`` False leaves :attr:`Fits.spread` None (it costs a 6 × 6
    inverse per fit)."""
    pts = as_points(points).astype(np.float64)
    surf = as_points(surface, "surface")
    tree = surface_tree(surf, k) if tree is None else tree

    near = _NATIVE is not None and hasattr(_NATIVE, "fit_near")
    counts = None if weights is None else np.ascontiguousarray(weights, dtype=np.float64)

    def block(start: int, off: int, dist_c: np.ndarray, idx_c: np.ndarray) -> tuple:
        dist, idx = dist_c[off : off + _BLOCK], idx_c[off : off + _BLOCK]
        at = pts[start + off : start + off + len(idx)]
        if near:  # the C build reads the neighbourhoods from surf itself
            lo = start + off
            small = _fit_near(surf, idx, dist, inner, counts) if inner else None
            banded = anchor is not None and band > 0
            rows = anchor.rows(slice(lo, lo + len(idx))) if banded else None
            return small, _fit_near(surf, idx, dist, k, counts, rows, band, at if spread else None)
        nb = surf[idx]
        small = None
        if inner:
            small = _fit_rows(nb[:, :inner], dist[:, :inner], idx[:, :inner], weights, None, None)
        band_w = None
        if anchor is not None and band > 0:
            lo = start + off
            band_w = _band_weights(nb, anchor, slice(lo, lo + _BLOCK), band)
        return small, _fit_rows(nb, dist, idx, weights, band_w, at if spread else None)

    # the blocks are independent and NumPy's batched linear algebra releases the GIL: a
    # thread per core; the results are joined in block order, whatever finishes first
    threads = (os.cpu_count() or 1) if workers == -1 else max(1, workers)
    results: list = []
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for start in range(0, len(pts), _CHUNK):
            dist_c, idx_c = tree.query(pts[start : start + _CHUNK], k=k, workers=workers)
            offsets = range(0, len(idx_c), _BLOCK)
            results += pool.map(block, repeat(start), offsets, repeat(dist_c), repeat(idx_c))
    parts = [r[1] for r in results]
    if inner:
        return _join(parts), _join([r[0] for r in results])
    return _join(parts)


def fit_weights(dist, idx, weights, extra) -> tuple:
    """:func:`fit_at`'s neighbour weights ``(B, k)`` for the neighbourhoods ``dist, idx``:
    exp(−d²/h²) with h the k-th distance, times ``weights[idx]`` (cell counts) and ``extra``
    when given; and each neighbour's noise variance per unit σ² (1 / its count; None without
    counts)."""
    h2 = np.maximum(dist[:, -1:] ** 2, 1e-24)
    w = np.exp(-(dist**2) / h2)
    noise = None
    if weights is not None:
        w = w * weights[idx]
        noise = 1.0 / weights[idx]
    if extra is not None:
        w = w * extra
    return w, noise


def _fit_rows(nb, dist, idx, weights, extra, at) -> tuple:
    """One block of :func:`fit_at`: the fits' arrays, reaches and spreads at ``at``. A
    neighbour that is a centroid of ``weights`` points carries 1 / weights of the noise
    variance."""
    w, noise = fit_weights(dist, idx, weights, extra)
    centroid, tangents, normal, coef, _, spread = _fit(nb, w, False, at, noise)
    return centroid, tangents, normal, coef, dist[:, -1], spread


def _fit_near(surf, idx, dist, k, counts, anchor=None, band=0.0, at=None) -> tuple:
    """:func:`_fit_rows` of the first ``k`` neighbours ``idx, dist : (B, K)`` of each row,
    the band about the ``anchor`` fits (one per row) when given, through the C build's
    ``fit_near``: the (B, k, 3) neighbourhoods are read from ``surf`` there, not gathered
    here. The same arithmetic as :func:`_fit_rows` and :func:`_band_weights` but for the
    exponentials' last bit (the C library's against NumPy's)."""
    b, stride = idx.shape
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    dist = np.ascontiguousarray(dist, dtype=np.float64)
    rows = None
    if anchor is not None:
        co = anchor.coef
        kappa = 2.0 * np.maximum(np.abs(co[:, 0]), np.abs(co[:, 2])) + np.abs(co[:, 1])
        rows = np.ascontiguousarray(np.c_[anchor.centroid, anchor.normal, kappa])
    at_ = None if at is None else np.ascontiguousarray(at, dtype=np.float64)
    centroid, vecs = np.empty((b, 3)), np.empty((b, 3, 3))
    coef, spread = np.empty((b, 6)), np.empty(b)
    args = (surf, idx, dist, counts, rows, float(band), at_, centroid, vecs, coef, spread)
    if _NATIVE.fit_near(b, k, stride, len(surf), *args):
        raise np.linalg.LinAlgError("Singular matrix")
    tangents = vecs[:, :, 1:].transpose(0, 2, 1)
    reach = dist[:, k - 1]
    return centroid, tangents, vecs[:, :, 0], coef, reach, spread if at is not None else None


def _join(parts: list) -> Fits:
    if not parts:
        empty = [np.zeros((0, 3)), np.zeros((0, 2, 3)), np.zeros((0, 3)), np.zeros((0, 6))]
        return Fits(*empty, np.zeros(0), np.zeros(0))
    spread = None if parts[0][5] is None else np.concatenate([p[5] for p in parts])
    return Fits(*(np.concatenate([p[i] for p in parts]) for i in range(5)), spread)


def _band_weights(nb: np.ndarray, anchor: Fits, rows: slice, band: float) -> np.ndarray:
    """exp(−(o / b)²) of neighbourhoods ``nb : (B, k, 3)`` about the anchor fits of ``rows``
    (see :func:`fit_at`)."""
    c0, n0, co = anchor.centroid[rows], anchor.normal[rows], anchor.coef[rows]
    kappa = 2.0 * np.maximum(np.abs(co[:, 0]), np.abs(co[:, 2])) + np.abs(co[:, 1])
    rel = nb - c0[:, None, :]
    off = (rel * n0[:, None, :]).sum(axis=2)
    along2 = np.maximum((rel * rel).sum(axis=2) - off * off, 0.0)
    b = band + 0.5 * kappa[:, None] * along2
    return np.exp(-((off / np.maximum(b, 1e-12)) ** 2))


def smooth_points(
    points: np.ndarray,
    k: int = SMOOTH_K,
    workers: int = -1,
    every: int = SMOOTH_EVERY,
) -> np.ndarray:
    """Copy ``(N, 3) float64`` of ``points : (N, 3)`` moved onto local quadratic fits, as
    jet smoothing moves them: fits of the ``k`` nearest points (:func:`fit_at`, Gaussian
    weights) are made at every ``every``-th point, and each point moves onto the fit made at
    the fitted point nearest it (its own when it is one; ``every = 1``: every point onto its
    own). The fits are made to the unmoved points, ``_SMOOTH_BLOCK`` of them at a time so
    that their arrays stay small; the points are searched in Z order, in a search of their
    own.

    Why (the pipeline's ``smooth_input``): on noisy input the projection's fits to the
    smoothed points, with the support the raw input's noise asks for, lie nearer the surface
    than its fits to the raw points, most on thin walls, where each input point's fit leans
    towards its own face while a fit centred between the faces does not. Neighbouring fits
    differ little, so a fit per ``every`` points (4: a quarter of the cost) does about as
    well as one per point (val meshes: experiments/results-history.md)."""
    pts = as_points(points).astype(np.float64)
    k = min(int(k), len(pts))
    if k < 6:  # a quadratic needs six points
        return pts.copy()
    # the points in Z order, and everything below on them in that order: the fitted ones
    # are every ``every``-th along the curve (spread evenly over the surface), and the
    # searches and fits, made in that order, read one cell after another (150K points in
    # input order: 0.52 s with the search at hand; sorted, its own search included, 0.30 to
    # 0.37 s)
    order = spatial_order(pts)
    pts = pts[order]
    tree = surface_tree(pts, k)
    at = np.arange(0, len(pts), max(1, int(every)))
    if len(at) == len(pts):
        near = np.arange(len(pts))
    else:
        near = Grid(pts[at]).query(pts, k=1, workers=workers)[1].astype(np.int64, copy=False)
    # the points grouped by the block of fits they take theirs from
    group = np.argsort(near, kind="stable")
    starts = np.arange(0, len(at), _SMOOTH_BLOCK)
    bounds = np.searchsorted(near[group], np.r_[starts, len(at)])
    out = np.empty_like(pts)
    for i, lo in enumerate(starts):
        fits = fit_at(pts[at[lo : lo + _SMOOTH_BLOCK]], pts, k, workers, tree=tree, spread=False)
        who = group[bounds[i] : bounds[i + 1]]
        out[order[who]] = fits.rows(near[who] - lo).apply(pts[who])
    return out


def project(
    points: np.ndarray,
    surface: np.ndarray,
    k: int,
    iterations: int = 1,
    workers: int = -1,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Copy ``(M, 3) float64`` of ``points : (M, 3)`` moved onto local fits of ``surface :
    (N, 3)`` over ``k`` points each (:func:`fit_at`, :meth:`Fits.apply`). ``weights : (N,)``
    (> 0), when given, weight the surface points. Repeated ``iterations`` times, each from
    the moved points (a point far off the surface first gets a support on the nearest side,
    then a centred one). Deterministic."""
    pts = as_points(points).astype(np.float64)
    surf = as_points(surface, "surface")
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (len(surf),) or not np.all(weights > 0):
            raise ValueError(f"weights must be ({len(surf)},) positive, got {weights.shape}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    k = min(int(k), len(surf))
    if k < 6:  # a quadratic needs six points
        return pts.copy()
    tree = surface_tree(surf, k)
    out = pts.copy()
    for _ in range(iterations):
        out = fit_at(out, surf, k, workers, weights, tree).apply(out)
    return out


def noisy(noise: NoiseEstimate) -> bool:
    """Whether a cloud of this noise is noisy: its support (:func:`support_at_density`) is
    above the least, which a clean surface sampled finely gets."""
    return support_at_density(noise) > SUPPORT_LEAST


def support_size(noise: NoiseEstimate, least: int = SUPPORT_LEAST, most: int = SUPPORT_MOST) -> int:
    """Input points per fit for a cloud of this noise: ``least`` while σ / r (the noise over
    the radius of the estimate's fits) is under 0.05, a clean surface sampled finely, then
    15 more points per 0.01 of σ / r, up to ``most``: the fit's variance falls as 1 / k, its
    bias on curved parts grows with the support."""
    if noise.radius <= 0:
        return least
    ratio = noise.sigma / noise.radius
    return int(min(most, max(least, round(least + 1500.0 * max(0.0, ratio - 0.05)))))


def support_at_density(noise: NoiseEstimate) -> int:
    """Input points per fit for the cloud ``noise`` describes: :func:`support_size` at the
    density measured; on a cloud denser than that (``noise.density`` d > 1) that is noisy,
    the law's excess over :data:`SUPPORT_LEAST` times d ** :data:`DENSITY_POWER`, at least
    the cloud's points within :data:`SUPPORT_SIGMAS` calibrated σ of a point, and at least
    the support the law gives on the whole cloud (``noise.cloud_support``).

    Why: the law and its cap were fitted on clouds of :data:`REFERENCE_POINTS` points. On a
    denser cloud the same count covers a smaller part of the surface: at 1M points and σ =
    2% the 384 points of the cap lie within about 2σ, where the noise, not the surface, sets
    a fit's plane (val meshes, 1M → 100K: p2f 7.1e-3 with the cap, 3.2e-3 with this). The
    law's support grows linearly in σ / r, that is as the square root of the density, so
    the excess times √d carries it on to the cloud's own density, with its cap √d times as
    large. Where the law's offset makes that fall short of the law on the whole cloud (low
    noise at many times the density: a 10M-point torus at σ = 0.15%, 192 points against
    384, its points' mean distance to the torus 2.4e-4 against 1.6e-4), the whole cloud's
    support holds (experiments/results-history.md)."""
    k = support_size(noise)
    if noise.density <= 1 or k <= SUPPORT_LEAST or noise.radius <= 0:
        return max(k, noise.cloud_support)
    grown = SUPPORT_LEAST + (k - SUPPORT_LEAST) * noise.density**DENSITY_POWER
    # points within a radius ρ: fit_points · (ρ / r)² in the subsample, d times as many here
    reach = SUPPORT_SIGMAS * noise.calibrated_sigma() / noise.radius
    within = noise.fit_points * noise.density * reach**2
    return int(round(max(grown, within, noise.cloud_support)))


def fit_support(
    points: np.ndarray,
    surface: np.ndarray,
    k: int,
    radius: float,
    workers: int = -1,
    anchor: Fits | None = None,
    band: float = 0.0,
    tree: Grid | cKDTree | None = None,
) -> Fits:
    """:func:`fit_at` over ``k`` input points; above 64, the fits are made to
    :func:`aggregate` centroids of cells sized from ``radius`` (the distance to the 32nd
    neighbour, :class:`NoiseEstimate`; widened once if they hold too few) that hold about
    k / 64 points each, weighted by their counts, so a fit costs about 64 neighbours
    whatever k. ``anchor``, ``band``: see :func:`fit_at`; ``tree``: a search of ``surface``
    (:func:`surface_tree`) when one is at hand."""
    surf = as_points(surface, "surface")
    if not _on_centroids(k, radius):
        kk = min(int(k), len(surf))
        return fit_at(points, surf, kk, workers, tree=tree, anchor=anchor, band=band)
    per_cell = k / 64.0
    cell = radius * math.sqrt(per_cell * math.pi / 32.0)
    centres, counts = aggregate(surf, cell)
    if counts.mean() < 0.8 * per_cell:  # on a surface the count grows as cell²: one correction
        centres, counts = aggregate(surf, cell * math.sqrt(per_cell / counts.mean()))
    kk = int(min(len(centres), max(32, round(k / counts.mean()))))
    return fit_at(points, centres, kk, workers, weights=counts, anchor=anchor, band=band)


def _on_centroids(k: int, radius: float) -> bool:
    """Whether :func:`fit_support` fits ``k`` points through cell centroids."""
    return k > 64 and radius > 0


def project_support(
    points: np.ndarray, surface: np.ndarray, k: int, radius: float, workers: int = -1
) -> np.ndarray:
    """``points`` moved onto :func:`fit_support`'s fits."""
    pts = as_points(points).astype(np.float64)
    if min(int(k), len(surface)) < 6:
        return pts.copy()
    return fit_support(pts, surface, k, radius, workers).apply(pts)


def project_auto(
    points: np.ndarray,
    surface: np.ndarray,
    seed: int = 0,
    workers: int = -1,
    with_fits: bool = False,
    blend: bool = True,
    noise: NoiseEstimate | None = None,
    trees: list | None = None,
):
    """:func:`project_support` with ``k`` from :func:`support_size` of
    :func:`estimate_noise` of the ``surface`` (``noise``, when the caller has it), the large
    fit's neighbours weighed by their distance from the plane of a fit over ``ANCHOR_K``
    points (a band of ``BAND`` times the calibrated noise σ, widened by the anchor's
    curvature: :func:`fit_at`), and blended with a small fit over k / GUARD_DIVISOR points
    (at least ``GUARD_K``).

    The blend: a large fit has less variance and more bias (curvature, thin parts and
    creases its support straddles) than a small one. With g the small fit's height above
    the large one along the large one's normal, and Δv = σ² (s_small² − s_large²) the
    variance the small fit adds (σ the calibrated noise, s the fits' spreads at the point),
    E[g²] ≈ b² + Δv where b is the large fit's bias; the combination that minimises the
    expected squared error moves the point by w·g, w = max(0, 1 − Δv / g²), with g² and Δv
    averaged over the ``BLEND_NEIGHBOURS`` nearest output points (bias varies slowly over
    the surface, the noise in g² does not). Where the cloud's median g² / Δv exceeds
    ``BLEND_RATIO`` the variance model falls short (the small fits meet noise of the order of
    their radius) and Δv is scaled by the excess; when that scale exceeds ``REPASS_SCALE``
    the whole projection runs a second time from the moved points, its scale held to at most
    ``SECOND_PASS_SCALE``.

    ``blend`` False leaves the large fits alone (the ablation's row). ``trees``: a list
    holding one search tree of ``surface`` (:func:`surface_tree`) when the caller built one;
    it is emptied as the tree is freed. Returns the moved points
    ``(M, 3)`` and the parameters used (the noise estimate, k, the mean blend weight and the
    variance scale of the last pass, the passes, the median move; after a second pass the
    first pass's scale and the one the second pass's median gap asked for), and with
    ``with_fits`` the :class:`Fits` each point landed on as a third value (the large fit
    shifted by w·g, or where w > 1/2 the small one shifted by −(1 − w)·g, unless a second
    pass ran and its median gap asked for a scale within ``SECOND_PASS_NOISE``: the small
    fits then meet noise of the order of their radius; None where nothing was fitted: no
    points, or fewer than six surface points)."""
    pts = as_points(points).astype(np.float64)
    surf = as_points(surface, "surface")
    # one search tree of the input serves the noise estimate and the first pass, which frees
    # it (``trees`` is emptied) before its fits to cell centroids
    if trees is None:
        trees = [surface_tree(surf)] if len(surf) else []
    if noise is None:
        noise = estimate_noise(surf, seed=seed, tree=trees[0] if trees else None)
    k = support_at_density(noise)
    guard_k = max(GUARD_K, k // GUARD_DIVISOR)
    meta = {**noise.as_dict(), "k": k, "k_law": support_size(noise), "guard_k": guard_k}
    meta.update(blend=0.0, blend_scale=1.0)
    meta.update(passes=1, median_shift=0.0)
    if min(k, len(surf)) < 6 or len(pts) == 0:  # a quadratic needs six points: nothing moves
        return (pts, meta, None) if with_fits else (pts, meta)
    args = (surf, noise, k, guard_k, workers, blend)
    # the points are worked on in the leaf order of a search tree of theirs: consecutive
    # neighbour searches then walk the same part of the input's tree (twice as fast as a
    # scattered order at 96 neighbours). Each point's result does not depend on the order;
    # the results are put back in the points' own order at the end
    order = search_tree(pts).indices if len(pts) > 1 else np.arange(len(pts))
    start = pts[order]
    out, fits, meta["blend"], meta["blend_scale"], _ = _project_once(start, *args, trees=trees)
    if meta["blend_scale"] > REPASS_SCALE:
        meta["first_blend_scale"] = meta["blend_scale"]
        fits = None  # freed before the second pass makes its own
        out, fits, meta["blend"], meta["blend_scale"], meta["second_gap_scale"] = _project_once(
            out, *args, second=True
        )
        meta["passes"] = 2
    back = np.empty_like(order)
    back[order] = np.arange(len(order))
    out = out[back]
    if fits is not None:
        fits.reorder(back)
    meta["median_shift"] = float(np.median(np.linalg.norm(out - pts, axis=1)))
    if not np.isfinite(out).all():
        raise RuntimeError("projection produced non-finite points")
    return (out, meta, fits) if with_fits else (out, meta)


def _project_once(pts, surf, noise, k, guard_k, workers, blend, second=False, trees=None):
    """One pass of :func:`project_auto` from ``pts`` (``second``: the second pass, its scale
    held to ``SECOND_PASS_SCALE``): the moved points, the fits they landed on, the mean blend
    weight, the variance scale used and the one the median gap asked for. The fits to raw
    points share one search tree, freed before the fits to cell centroids (at 10M input
    points it holds about 300 MB); ``trees``: a list holding that tree when one is at hand,
    emptied here so that the tree is freed."""
    tree = trees.pop() if trees else surface_tree(surf)
    anchor = small = None
    radius = noise.cloud_radius()  # the cells of fits to centroids are sized from it
    raw_small = not _on_centroids(guard_k, radius)
    if k > guard_k and ANCHOR_K < guard_k <= len(surf) and raw_small:
        # both small fits are to raw points: one search serves them
        small, anchor = fit_at(pts, surf, guard_k, workers, tree=tree, inner=ANCHOR_K)
    elif k > ANCHOR_K:
        anchor = fit_at(pts, surf, min(ANCHOR_K, len(surf)), workers, tree=tree, spread=False)
    sigma = noise.calibrated_sigma()
    aggregated = _on_centroids(k, radius)
    if not aggregated:
        fits = fit_support(pts, surf, k, radius, workers, anchor, BAND * sigma, tree)
    needs_small = blend and k > guard_k and len(pts) > 1
    if needs_small and small is None and raw_small:
        small = fit_support(pts, surf, guard_k, radius, workers, tree=tree)
    del tree
    if aggregated:
        fits = fit_support(pts, surf, k, radius, workers, anchor, BAND * sigma)
    del anchor
    out = fits.apply(pts)
    if not needs_small:
        return out, fits, 0.0, 1.0, 1.0
    if small is None:
        small = fit_support(pts, surf, guard_k, radius, workers)
    gap = ((small.apply(pts) - out) * fits.normal).sum(axis=1)
    added = np.maximum(small.spread**2 - fits.spread**2, 1e-30) * sigma**2
    asked = max(1.0, float(np.median(gap**2 / added)) / BLEND_RATIO)
    noisy_small = second and asked <= SECOND_PASS_NOISE
    scale = min(asked, SECOND_PASS_SCALE) if second else asked
    gap2, added = _neighbour_means(pts, np.stack([gap**2, added], axis=1), workers).T
    w = np.clip(1.0 - scale * added / np.maximum(gap2, 1e-30), 0.0, 1.0)
    out = out + (w * gap)[:, None] * fits.normal
    # the surfaces the relaxation keeps the points on: the fit nearer the blend, shifted onto
    # it (a point the relaxation moves keeps the offset: the smaller fit follows a biased
    # region more closely), unless the small fits are that noisy: their tilt then carries
    # the relaxed points off the surface; shifted in place: both are this pass's own arrays,
    # 160 MB each at a million points
    fits.coef[:, 5] += w * gap
    if noisy_small:
        return out, fits, float(w.mean()), scale, asked
    small.coef[:, 5] += (w - 1.0) * gap * (small.normal * fits.normal).sum(axis=1)
    return out, fits.where(w > 0.5, small), float(w.mean()), scale, asked


def _neighbour_means(points: np.ndarray, values: np.ndarray, workers: int) -> np.ndarray:
    """Mean ``(M, C)`` of ``values : (M, C)`` over each point's ``BLEND_NEIGHBOURS`` nearest
    points (itself included), searched in chunks so the neighbour lists stay small."""
    k = min(BLEND_NEIGHBOURS, len(points))
    tree = surface_tree(points, k)
    out = np.empty_like(values)
    for lo in range(0, len(points), 16 * _CHUNK):
        near = tree.query(points[lo : lo + 16 * _CHUNK], k=k, workers=workers)[1]
        out[lo : lo + len(near)] = values[near].mean(axis=1)
    return out


def average_heights(
    points: np.ndarray,
    fits: Fits,
    noise: float,
    k: int = AVERAGE_K,
    workers: int = -1,
) -> tuple[np.ndarray, np.ndarray]:
    """``points : (M, 3)``, each on its fit of ``fits``, moved along that fit's normal to the
    mean height there of the fits of its ``k`` nearest points (itself included). A
    neighbour's fit counts where its normal at the point is within ``AVERAGE_COS`` of the
    point's own (not across a crease) and its height there is within ``AVERAGE_GATE`` times
    the two fits' predicted height deviation, ``noise`` · √(s_own² + s_other²) with s their
    :attr:`Fits.spread` (not the far face of a thin part, whose normal is parallel); without
    spreads only the normals are checked. ``noise``: the σ of the input's noise the fits'
    spreads are scaled by. The fits are shifted with their points, in place, so that each
    point stays on its own.

    Why: a fit's error at its point has a part that the fits of the next points, made from
    other neighbourhoods, do not share; their mean has less of it, while each is still
    evaluated near its own support (unlike a larger support, which bends less than the
    surface). It pays where the support has reached its cap (:data:`SUPPORT_MOST`) before the
    noise averaged out, and costs accuracy on clean input, where a fit is exact at its point
    and a neighbour's is an extrapolation (val meshes: experiments/results-history.md).
    Returns the moved points and each point's shift along its fit's normal ``(M,)``."""
    pts = as_points(points).astype(np.float64)
    shift = np.zeros(len(pts))
    k = min(int(k), len(pts))
    if k < 2:
        return pts.copy(), shift
    # the points in the leaf order of a search tree of theirs: consecutive rows are near one
    # another, so the neighbour searches walk the same part of the tree and the neighbours'
    # fits are read from nearby rows; each point's result does not depend on the order
    order = search_tree(pts).indices
    placed = pts[order]
    tree = Grid(placed, cell_points_for(k))
    table = _fit_table(fits)[order]
    native = _NATIVE is not None and hasattr(_NATIVE, "heights")

    def block(lo: int) -> None:
        rows = slice(lo, min(lo + 2 * _CHUNK, len(pts)))
        at = placed[rows]
        own = fits.rows(order[rows])
        normal = own.normals_at(at)
        near = tree.query(at, k=k, workers=1)[1].astype(np.int64, copy=False)
        if native:
            out = np.empty(len(at))
            args = (own.normal, normal, None if fits.spread is None else own.spread, near)
            consts = (rows.start, float(noise), AVERAGE_COS, AVERAGE_GATE)
            _NATIVE.heights(len(at), k, len(table), table, at, *args, *consts, out)
            shift[order[rows]] = out
            return
        total = np.zeros(len(at))
        count = np.zeros(len(at))
        for i in range(k):
            j = near[:, i]
            height, cosine, spread = _neighbour_height(table[j], at, own.normal, normal)
            counts = cosine > AVERAGE_COS
            if fits.spread is not None:
                reach = AVERAGE_GATE * noise * np.sqrt(own.spread**2 + spread**2)
                counts &= np.abs(height) <= reach
            counts |= j == np.arange(rows.start, rows.stop)
            total += np.where(counts, height, 0.0)
            count += counts
        shift[order[rows]] = total / np.maximum(count, 1.0)

    # the blocks write disjoint rows of ``shift``; NumPy, the tree search and the C heights
    # release the GIL
    threads = (os.cpu_count() or 1) if workers == -1 else max(1, workers)
    with ThreadPoolExecutor(max_workers=threads) as pool:
        list(pool.map(block, range(0, len(pts), 2 * _CHUNK)))
    fits.coef[:, 5] += shift
    return pts + shift[:, None] * fits.normal, shift


def _fit_table(fits: Fits) -> np.ndarray:
    """The fits' arrays side by side, ``(M, 20)``: centroid, the two tangents, normal, the
    six coefficients, reach and spread (0 without spreads), so that one gather of rows
    serves :func:`_neighbour_height`."""
    spread = np.zeros(len(fits.reach)) if fits.spread is None else fits.spread
    parts = [fits.centroid, fits.tangents.reshape(-1, 6), fits.normal, fits.coef]
    return np.concatenate([*parts, fits.reach[:, None], spread[:, None]], axis=1)


def _neighbour_height(table: np.ndarray, at: np.ndarray, axis: np.ndarray, normal: np.ndarray):
    """For fits given as rows of :func:`_fit_table` at the points ``at : (B, 3)``: the move
    :meth:`Fits.apply` makes, measured along ``axis : (B, 3)``, |cos| of the angle between
    the fit's normal there (:meth:`Fits.normals_at`) and ``normal : (B, 3)``, and the fits'
    spreads. Written out rather than through those methods: in the fit's frame the point is
    u·t₁ + v·t₂ + w·n from the centroid, so the move is (h(u, v) − w)·n (−w·n where that
    exceeds the reach, none where |w| does too) and the moved point keeps u and v."""
    t1, t2, n = table[:, 3:6], table[:, 6:9], table[:, 9:12]
    rel = at - table[:, 0:3]
    u = (rel * t1).sum(axis=1)
    v = (rel * t2).sum(axis=1)
    w = (rel * n).sum(axis=1)
    a, b, c, d, e, f, reach, spread = table[:, 12:].T
    move = a * u * u + b * u * v + c * v * v + d * u + e * v + f - w
    move = np.where(np.abs(move) > reach, np.where(np.abs(w) > reach, 0.0, -w), move)
    hu, hv = 2.0 * a * u + b * v + d, b * u + 2.0 * c * v + e
    surface = n - hu[:, None] * t1 - hv[:, None] * t2
    cosine = np.abs((surface * normal).sum(axis=1)) / np.linalg.norm(surface, axis=1)
    return move * (n * axis).sum(axis=1), cosine, spread


def fit_average(
    points: np.ndarray, fits: Fits | None, meta: dict, setting: str = "auto", workers: int = -1
) -> tuple[np.ndarray, dict | None]:
    """The fit averaging as the pipeline runs it after :func:`project_auto`: ``points`` and
    their ``fits`` (moved and shifted in place) through :func:`average_heights` when
    ``setting`` is "on", or "auto" and the projection's support (``meta``, its record)
    reached :data:`SUPPORT_MOST`; the noise it is given is the calibrated σ scaled by the
    variance scale the blend found. Returns the points and the stage's record (the
    neighbours averaged and the median shift; None when it did not run)."""
    run = setting == "on" or (setting == "auto" and meta["k"] >= SUPPORT_MOST)
    if fits is None or not run:
        return points, None
    sigma = NoiseEstimate.from_record(meta).calibrated_sigma() * math.sqrt(meta["blend_scale"])
    out, shift = average_heights(points, fits, sigma, workers=workers)
    return out, {"k": AVERAGE_K, "median_shift": float(np.median(np.abs(shift)))}
