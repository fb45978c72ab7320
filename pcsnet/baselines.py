"""Baseline simplifiers the benchmark compares PCS-Net against.

Every baseline has the signature ``fn(points, m, seed=0) -> (m, 3) float64``: ``points``
is an ``(N, 3)`` float array and exactly ``m`` points (``1 <= m <= N``) come back. When a
method yields a different count, :func:`pcsnet.sampling.exact_count` fixes it: a surplus is
trimmed by farthest point sampling (FPS), a shortfall is filled greedily with the input
points farthest from those kept. A cloud with fewer than ``m`` distinct points therefore
yields repeated points. Methods needing open3d (``ms``) or the ``cgal`` bindings (``wlop``,
``jetwlop``) import them lazily and raise :class:`~pcsnet.errors.DependencyError` when missing.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from numbers import Integral

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from pcsnet.errors import DependencyError, ParameterError, PcsnetError
from pcsnet.sampling import (
    as_points,
    dedupe,
    exact_count,
    farthest_point_sampling,
    farthest_point_sampling_naive,
    unit_sphere_frame,
)

Baseline = Callable[..., np.ndarray]


def _validate(points: np.ndarray, m: int) -> np.ndarray:
    """Check ``points : (N, 3)`` finite and ``1 <= m <= N``; return points as float64."""
    pts = as_points(points)
    if len(pts) == 0:
        raise ValueError("points must not be empty, got shape (0, 3)")
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite (found NaN or inf)")
    if isinstance(m, bool) or not isinstance(m, Integral):
        raise ParameterError(f"m must be an integer in [1, {len(pts)}], got {m!r}")
    if not 1 <= m <= len(pts):
        raise ParameterError(f"m must be in [1, {len(pts)}] (the input size), got {m}")
    return pts


def _cell_ids(ijk: np.ndarray) -> np.ndarray:
    """Dense ids ``(N,) int64`` of the integer grid cells ``ijk : (N, 3)``."""
    ijk = ijk - ijk.min(axis=0)
    dims = ijk.max(axis=0).astype(np.float64) + 1
    if dims.prod() < 2.0**62:  # one int64 key per cell: a 1-D unique is much faster
        d1, d2 = int(dims[1]), int(dims[2])
        key = (ijk[:, 0] * d1 + ijk[:, 1]) * d2 + ijk[:, 2]
        return np.unique(key, return_inverse=True)[1].astype(np.int64)
    return np.unique(ijk, axis=0, return_inverse=True)[1].ravel().astype(np.int64)


def _first_per_group(group: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Index of the lowest ``score`` in each group (ties: lowest index)."""
    order = np.lexsort((score, group))
    g = group[order]
    return order[np.r_[0, np.flatnonzero(np.diff(g)) + 1]] if len(g) else order


def _exact_count(points: np.ndarray, candidates: np.ndarray, m: int, seed: int) -> np.ndarray:
    """:func:`pcsnet.sampling.exact_count`, trimming sets of under 32 points with the exact
    FPS (fpsample's bucket FPS needs at least 2**5 points)."""
    if m < len(candidates) < 32:
        return candidates[farthest_point_sampling_naive(candidates, m, seed)]
    return exact_count(points, candidates, m, seed)


def random_subset(points: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """``m`` input points drawn uniformly without replacement. Returns ``(m, 3) float64``."""
    pts = _validate(points, m)
    return pts[np.random.default_rng(seed).choice(len(pts), size=m, replace=False)]


def fps(points: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """Farthest point sampling of ``m`` input points, the first chosen with ``seed``.
    Returns ``(m, 3) float64``."""
    pts = _validate(points, m)
    if m < len(pts) < 32:  # fpsample's bucket FPS needs at least 2**5 points
        return pts[farthest_point_sampling_naive(pts, m, seed)]
    return pts[farthest_point_sampling(pts, m, seed)]


def voxel_indices(points: np.ndarray, size: float) -> np.ndarray:
    """One representative per occupied voxel of edge ``size`` (grid anchored at the bounding
    box minimum): the input point nearest the voxel's centroid. Returns sorted ``(C,) int64``."""
    pts = as_points(points)
    ids = _cell_ids(np.floor((pts - pts.min(axis=0)) / size).astype(np.int64))
    count = np.bincount(ids).astype(np.float64)
    centroid = np.stack([np.bincount(ids, pts[:, d]) for d in range(3)], axis=1) / count[:, None]
    d2 = ((pts - centroid[ids]) ** 2).sum(axis=1)
    return np.sort(_first_per_group(ids, d2))


def _voxel_count(pts: np.ndarray, size: float) -> int:
    ijk = np.floor((pts - pts.min(axis=0)) / size).astype(np.int64)
    return int(_cell_ids(ijk).max()) + 1


def voxel(points: np.ndarray, m: int, seed: int = 0, tolerance: float = 0.01) -> np.ndarray:
    """Voxel-grid subsampling: the input point nearest each occupied voxel's centroid.

    The voxel edge is found by bisection on a log scale in [1e-6, 1] × the bounding-box
    diagonal, keeping the smallest count >= m (stopping within ``tolerance`` · m of m); the
    surplus is trimmed by FPS (``seed`` picks its start; the grid itself is deterministic).
    If no size yields m voxels (near-duplicate points), the finest grid is filled up to m.
    Returns ``(m, 3) float64``.
    """
    pts = _validate(points, m)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    if diag == 0:
        return _exact_count(pts, pts[:1], m, seed)
    lo, hi = math.log(diag * 1e-6), math.log(diag)
    best_size, best_count = math.exp(lo), -1
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        count = _voxel_count(pts, math.exp(mid))
        if count >= m:
            lo = mid
            if best_count < m or count < best_count:
                best_size, best_count = math.exp(mid), count
            if count <= m * (1 + tolerance):
                break
        else:
            hi = mid
    return _exact_count(pts, pts[voxel_indices(pts, best_size)], m, seed)


def poisson_disk_indices(points: np.ndarray, radius: float, seed: int) -> np.ndarray:
    """Maximal Poisson-disk subset of ``points : (N, 3)``: no two kept points closer than
    ``radius``, every input point within ``radius`` of a kept one.

    Grid-phase parallel dart throwing (Wei 2008): cells of edge radius/√3 hold at most one
    sample; the 27 cell classes (i, j, k mod 3) are visited in random order, and in each,
    every cell keeps its lowest-priority point not within ``radius`` of an earlier sample
    (cells of one class are > radius apart, so they never conflict). Priorities, grid offset
    and class order come from ``seed``. Returns sorted ``(C,) int64``.
    """
    pts = as_points(points)
    rng = np.random.default_rng(seed)
    cell = radius / math.sqrt(3.0)
    ijk = np.floor((pts - pts.min(axis=0)) / cell + rng.random(3)).astype(np.int64)
    ids = _cell_ids(ijk)
    priority = rng.permutation(len(pts))
    phase = ((ijk % 3) * np.array([9, 3, 1])).sum(axis=1)
    kept: list[np.ndarray] = []
    for ph in rng.permutation(27):
        cand = np.flatnonzero(phase == ph)
        if len(cand) == 0:
            continue
        if kept:
            done = np.concatenate(kept)
            d = cKDTree(pts[done]).query(pts[cand], distance_upper_bound=radius, workers=-1)[0]
            cand = cand[d >= radius]
        if len(cand):
            kept.append(cand[_first_per_group(ids[cand], priority[cand])])
    return np.sort(np.concatenate(kept)) if kept else np.zeros(0, dtype=np.int64)


def poisson_disk_indices_naive(points: np.ndarray, radius: float, seed: int) -> np.ndarray:
    """Sequential dart throwing over a random permutation, O(N·C): the obviously-correct
    twin of :func:`poisson_disk_indices` (same guarantees, different but equally valid set)."""
    pts = as_points(points)
    kept: list[int] = []
    for i in np.random.default_rng(seed).permutation(len(pts)):
        if not kept or ((pts[kept] - pts[i]) ** 2).sum(axis=1).min() >= radius**2:
            kept.append(int(i))
    return np.sort(np.asarray(kept, dtype=np.int64))


def poisson_disk(
    points: np.ndarray, m: int, seed: int = 0, tolerance: float = 0.02, max_steps: int = 12
) -> np.ndarray:
    """Poisson-disk subsampling of the input to exactly ``m`` points.

    The radius is searched on a log scale between the smallest nonzero NN distance (where
    every distinct point is kept) and twice the bounding-box diagonal (one point). On a
    surface the count goes as radius⁻² while it is small, and the number of dropped points
    as radius² while that is small, so each step is a secant in log-log space on whichever
    of the two is the smaller side of m, falling back to bisection of the bracket. It keeps
    the smallest count >= m and stops within ``tolerance`` · m of m; the surplus is trimmed
    by FPS. With fewer than m distinct points, the distinct points are filled up to m.
    Returns ``(m, 3) float64``.
    """
    pts = _validate(points, m)
    n = len(pts)
    distinct = dedupe(pts)
    if m >= len(distinct):
        return _exact_count(pts, pts[distinct], m, seed)
    nn = cKDTree(pts[distinct]).query(pts[distinct], k=2, workers=-1)[0][:, 1]
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    lo, hi = math.log(float(nn.min())), math.log(2 * diag)
    # i.i.d. samples: mean NN spacing ≈ 0.5/√density; jammed discs: count ≈ 0.7·area/r²
    log_r = min(max(math.log(1.67 * float(nn.mean()) * math.sqrt(n / m)), lo), hi)
    n_distinct = len(distinct)
    goal = m * (1 + tolerance / 2)

    def level(count: float) -> float:  # decreasing in r, ~ linear in log r near the goal
        if 2 * m <= n_distinct:
            return math.log(max(count, 0.5))
        return -math.log(max(n_distinct - count, 0.5))

    best, best_count, prev = distinct, n_distinct, None
    for _ in range(max_steps):
        sel = poisson_disk_indices(pts, math.exp(log_r), seed)
        count = len(sel)
        if count >= m:
            lo = max(lo, log_r)
            if count < best_count:
                best, best_count = sel, count
            if count <= m * (1 + tolerance):
                break
        else:
            hi = min(hi, log_r)
        slope = -2.0  # d level / d log(r)
        if prev is not None and prev[1] != count and prev[0] != log_r:
            slope = (level(count) - level(prev[1])) / (log_r - prev[0])
            slope = min(-0.25, max(-8.0, slope))
        prev = (log_r, count)
        step = log_r + (level(goal) - level(count)) / slope
        log_r = step if lo < step < hi else 0.5 * (lo + hi)
    return _exact_count(pts, pts[best], m, seed)


@dataclass(frozen=True)
class WlopParams:
    """Parameters of one CGAL WLOP call; distances in the input's frame."""

    select_percentage: float
    neighbor_radius: float
    number_of_iterations: int
    require_uniform_sampling: bool
    average_spacing: float  # CGAL's definition: mean distance to the 6 nearest neighbours
    output_count: int  # points CGAL returned before the exact-count step

    def as_dict(self) -> dict:
        return asdict(self)


def wlop_with_params(
    points: np.ndarray,
    m: int,
    seed: int = 0,
    *,
    number_of_iterations: int = 35,
    require_uniform_sampling: bool = False,
) -> tuple[np.ndarray, WlopParams]:
    """Weighted locally optimal projection (Huang et al. 2009) through CGAL's
    ``CGAL.CGAL_Point_set_processing_3.wlop_simplify_and_regularize_point_set``.

    Runs in the unit-sphere frame with select_percentage = 100·(m + 0.5)/N (CGAL keeps
    floor(N·p/100) = m points), number_of_iterations = 35 (CGAL's default) and
    neighbor_radius = 2·s·√(N/m), s the average 6-NN spacing of the N distinct input points,
    so s·√(N/m) is about the output spacing: the repulsion then reaches each sample's first
    ring. CGAL's default, 8·s,
    equals this at 16:1 but leaves the output irregular at 100:1 and, being larger at low
    ratios, shrinks curved surfaces more (its bias grows as radius²). CGAL picks its initial
    samples by a fixed-seed shuffle, so ``seed`` permutes the input first. Non-finite output
    rows (none seen) would be dropped before the exact-count step. Returns ``(m, 3) float64``
    and the parameters used.
    """
    pts = _validate(points, m)
    if number_of_iterations < 1:
        raise ParameterError(f"number_of_iterations must be >= 1, got {number_of_iterations}")
    try:
        from CGAL.CGAL_Kernel import Point_3
        from CGAL.CGAL_Point_set_3 import Point_set_3
        from CGAL.CGAL_Point_set_processing_3 import wlop_simplify_and_regularize_point_set
    except ImportError as err:
        raise DependencyError(
            f"the wlop baseline needs the cgal bindings ({err}): pip install pcsnet[wlop]"
        ) from None
    n = len(pts)
    frame = unit_sphere_frame(pts)
    unit = frame.forward(pts)[np.random.default_rng(seed).permutation(n)]
    distinct = unit[dedupe(unit)]  # repeated points would shrink the spacing estimate
    k = min(6, len(distinct) - 1)
    spacing = float(cKDTree(distinct).query(distinct, k=k + 1)[0][:, 1:].mean()) if k else 0.0
    radius = max(2.0 * spacing * math.sqrt(len(distinct) / m), 1e-6)
    percentage = min(100.0, 100.0 * (m + 0.5) / n)
    source, result = Point_set_3(), Point_set_3()
    source.reserve(n)
    for x, y, z in unit.tolist():
        source.insert(Point_3(x, y, z))
    wlop_simplify_and_regularize_point_set(
        source, result, percentage, radius, number_of_iterations, require_uniform_sampling
    )
    out = np.array([[p.x(), p.y(), p.z()] for p in result.points()], dtype=np.float64)
    out = out.reshape(-1, 3)
    out = frame.inverse(out[np.isfinite(out).all(axis=1)])
    params = WlopParams(
        select_percentage=percentage,
        neighbor_radius=radius * frame.scale,
        number_of_iterations=number_of_iterations,
        require_uniform_sampling=require_uniform_sampling,
        average_spacing=spacing * frame.scale,
        output_count=len(out),
    )
    return _exact_count(pts, out, m, seed), params


def wlop(points: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """WLOP simplification, see :func:`wlop_with_params`. Returns ``(m, 3) float64``."""
    return wlop_with_params(points, m, seed)[0]


@dataclass(frozen=True)
class JetParams:
    """Parameters of one CGAL ``jet_smooth_point_set`` call."""

    k: int  # neighbours of each fit
    neighbor_radius: float  # 0: the k nearest neighbours, no radius bound
    degree_fitting: int  # degree of the local polynomial (CGAL's default 2)
    degree_monge: int  # degree of the Monge form (CGAL's default 2)

    def as_dict(self) -> dict:
        return asdict(self)


def jet_smooth(
    points: np.ndarray, k: int = 48, degree_fitting: int = 2, degree_monge: int = 2
) -> tuple[np.ndarray, JetParams]:
    """Jet smoothing (Cazals & Pouget 2003) through CGAL's
    ``CGAL.CGAL_Point_set_processing_3.jet_smooth_point_set``: every point of ``points : (N,
    3)`` moves onto the degree-``degree_fitting`` polynomial fitted to its ``k`` nearest
    neighbours (no radius bound). Runs in the unit-sphere frame; returns the smoothed ``(N,
    3) float64`` in the input's order and frame, and the parameters used."""
    pts = as_points(points)
    if not 2 <= k < len(pts):
        raise ParameterError(f"k must be in [2, {len(pts) - 1}] for {len(pts)} points, got {k}")
    try:
        from CGAL.CGAL_Kernel import Point_3
        from CGAL.CGAL_Point_set_3 import Point_set_3
        from CGAL.CGAL_Point_set_processing_3 import jet_smooth_point_set
    except ImportError as err:
        raise DependencyError(
            f"the jetwlop baseline needs the cgal bindings ({err}): pip install pcsnet[wlop]"
        ) from None
    frame = unit_sphere_frame(pts)
    cloud = Point_set_3()
    cloud.reserve(len(pts))
    for x, y, z in frame.forward(pts).tolist():
        cloud.insert(Point_3(x, y, z))
    jet_smooth_point_set(cloud, k, 0.0, degree_fitting, degree_monge)
    out = np.array([[p.x(), p.y(), p.z()] for p in cloud.points()], dtype=np.float64)
    params = JetParams(
        k=k, neighbor_radius=0.0, degree_fitting=degree_fitting, degree_monge=degree_monge
    )
    return frame.inverse(out.reshape(-1, 3)), params


def jetwlop_with_params(
    points: np.ndarray, m: int, seed: int = 0, *, k: int = 48
) -> tuple[np.ndarray, JetParams, WlopParams]:
    """The classical pipeline: :func:`jet_smooth` of the whole input (``k`` neighbours,
    CGAL's default degrees), then WLOP exactly as the ``wlop`` baseline
    (:func:`wlop_with_params`). Non-finite smoothed points (a degenerate fit) keep their
    input position. Returns ``(m, 3) float64`` and both parameter sets."""
    pts = _validate(points, m)
    k = min(k, len(pts) - 1)
    if k < 2:  # too few points to fit anything: WLOP alone
        out, wp = wlop_with_params(pts, m, seed)
        return out, JetParams(k=0, neighbor_radius=0.0, degree_fitting=2, degree_monge=2), wp
    smooth, jp = jet_smooth(pts, k)
    bad = ~np.isfinite(smooth).all(axis=1)
    smooth[bad] = pts[bad]
    out, wp = wlop_with_params(smooth, m, seed)
    return out, jp, wp


def jetwlop(points: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """Jet smoothing (k = 48) then WLOP, see :func:`jetwlop_with_params`. Returns ``(m, 3)
    float64``."""
    return jetwlop_with_params(points, m, seed)[0]


def orient_normals(points: np.ndarray, normals: np.ndarray, k: int = 10) -> np.ndarray:
    """Consistently orient ``normals : (N, 3)`` of ``points : (N, 3)`` (Hoppe et al. 1992):
    propagate signs along a minimum spanning tree of the kNN graph weighted 1 - |nᵢ·nⱼ|,
    then flip each connected component so its normals point away from the bounding-box
    centre on average. Returns ``(N, 3) float64``."""
    pts, nrm = as_points(points), as_points(normals, "normals")
    n = len(pts)
    k = min(k, n - 1)
    if k < 1:
        return nrm.copy()
    idx = cKDTree(pts).query(pts, k=k + 1, workers=-1)[1]
    rows, cols = np.repeat(np.arange(n), k + 1), idx.ravel()
    a, b = np.minimum(rows, cols), np.maximum(rows, cols)
    key = np.unique(a[a != b] * np.int64(n) + b[a != b])
    a, b = key // n, key % n
    w = 1.0 - np.abs((nrm[a] * nrm[b]).sum(axis=1)) + 1e-6
    tree = minimum_spanning_tree(coo_matrix((w, (a, b)), shape=(n, n)).tocsr()).tocoo()
    ncomp, labels = connected_components(tree, directed=False)
    # a virtual root n joined to one node per component makes the forest one BFS tree
    roots = _first_per_group(labels, np.arange(n))
    ea, eb = np.r_[tree.row, np.full(ncomp, n)], np.r_[tree.col, roots]
    aug = coo_matrix((np.ones(len(ea)), (ea, eb)), shape=(n + 1, n + 1)).tocsr()
    _, parent = breadth_first_order(aug, n, directed=False, return_predecessors=True)
    parent = np.where(parent < 0, n, parent)
    parent[n] = n
    sign = np.ones(n + 1)
    child = np.flatnonzero(parent[:n] < n)
    sign[child] = np.where((nrm[child] * nrm[parent[child]]).sum(axis=1) < 0, -1.0, 1.0)
    while (parent[:n] != n).any():  # pointer jumping: sign becomes relative to the root
        sign, parent = sign * sign[parent], parent[parent]
    nrm = nrm * sign[:n, None]
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    vote = np.bincount(labels, ((pts - centre) * nrm).sum(axis=1), minlength=ncomp)
    return nrm * np.where(vote < 0, -1.0, 1.0)[labels][:, None]


@dataclass(frozen=True)
class MsResult:
    """Output of the mesh-simplification baseline, in the input's frame."""

    points: np.ndarray  # (m, 3) float64: the decimated vertices brought to exactly m
    vertices: np.ndarray  # (V, 3) float64: the decimated mesh, V near m
    faces: np.ndarray  # (F, 3) int64
    params: dict


def ms_reconstruct(
    points: np.ndarray,
    m: int,
    seed: int = 0,
    *,
    knn: int = 30,
    depth: int = 8,
    density_quantile: float = 0.1,
    trim_spacings: float = 3.0,
) -> MsResult:
    """Mesh simplification: screened Poisson on the full input, then quadric decimation.

    In the unit-sphere frame: normals by PCA over ``knn`` neighbours (open3d), oriented by
    :func:`orient_normals`; screened Poisson (open3d, ``depth``, scale 1.1, one thread: its
    multi-threaded solve sums in a varying order, so results would differ run to run); density
    trimming removes vertices in the lowest ``density_quantile`` of Poisson density that are
    also over ``trim_spacings`` × the mean input NN spacing from every input point (Poisson
    closes open scans with false surfaces; the distance guard keeps low-density patches of
    real surface); quadric edge collapse to m·F/V triangles, i.e. about m vertices. The
    exact count is reached by FPS trimming, or by filling from the Poisson vertices (then
    the input points). Raises PcsnetError (code ``reconstruction_failed``) on an empty mesh.
    """
    pts = _validate(points, m)
    if not 1 <= depth <= 12:
        raise ParameterError(f"depth must be in [1, 12], got {depth}")
    if not 0 <= density_quantile < 1:
        raise ParameterError(f"density_quantile must be in [0, 1), got {density_quantile}")
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:
        raise DependencyError(
            f"the ms baseline needs open3d ({err}): pip install 'pcsnet[open3d]'"
        ) from None
    frame = unit_sphere_frame(pts)
    unit = frame.forward(pts)
    k = max(3, min(knn, len(pts) - 1))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(unit))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))
        normals = orient_normals(unit, np.asarray(cloud.normals))
        cloud.normals = o3d.utility.Vector3dVector(normals)
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            cloud, depth=depth, scale=1.1, linear_fit=False, n_threads=1
        )
        vert, density = np.asarray(mesh.vertices), np.asarray(density)
        if len(mesh.triangles) == 0:
            raise PcsnetError(
                "ms: screened Poisson gave an empty mesh", code="reconstruction_failed"
            )
        tree = cKDTree(unit)
        spacing = float(tree.query(unit, k=2, workers=-1)[0][:, 1].mean())
        far = tree.query(vert, workers=-1)[0] > trim_spacings * spacing
        trim = (density < np.quantile(density, density_quantile)) & far
        mesh.remove_vertices_by_mask(trim)
        mesh.remove_unreferenced_vertices()
        dense = np.asarray(mesh.vertices).copy()
        n_faces = len(mesh.triangles)
        if n_faces == 0:
            raise PcsnetError(
                "ms: density trimming left no triangles", code="reconstruction_failed"
            )
        target = max(4, round(m * n_faces / len(dense)))
        simple = mesh.simplify_quadric_decimation(target_number_of_triangles=target)
        simple.remove_degenerate_triangles()
        simple.remove_unreferenced_vertices()
        vertices = frame.inverse(np.asarray(simple.vertices))
        faces = np.asarray(simple.triangles, dtype=np.int64).reshape(-1, 3)
    pool = frame.inverse(dense)
    if len(pool) < m:
        pool = np.concatenate([pool, pts])
    params = {
        "normals_knn": k,
        "poisson_depth": depth,
        "poisson_scale": 1.1,
        "poisson_threads": 1,
        "density_quantile": density_quantile,
        "trim_distance": trim_spacings * spacing * frame.scale,
        "poisson_vertices": len(vert),
        "trimmed_vertices": int(np.count_nonzero(trim)),
        "target_triangles": target,
        "decimated_vertices": len(vertices),
    }
    return MsResult(_exact_count(pool, vertices, m, seed), vertices, faces, params)


def ms_mesh(points: np.ndarray, m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The decimated mesh of :func:`ms_reconstruct`: ``vertices : (V, 3) float64`` (V near m,
    not exactly m) and ``faces : (F, 3) int64``."""
    result = ms_reconstruct(points, m, seed)
    return result.vertices, result.faces


def ms(points: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """Mesh-simplification baseline, see :func:`ms_reconstruct`. Returns ``(m, 3) float64``."""
    return ms_reconstruct(points, m, seed).points


BASELINES: dict[str, Baseline] = {
    "random": random_subset,
    "fps": fps,
    "voxel": voxel,
    "pdisk": poisson_disk,
    "wlop": wlop,
    "jetwlop": jetwlop,
    "ms": ms,
}

_REQUIRES = {
    "wlop": "CGAL.CGAL_Point_set_processing_3",
    "jetwlop": "CGAL.CGAL_Point_set_processing_3",
    "ms": "open3d",
}


@functools.cache
def _importable(module: str) -> bool:
    try:
        __import__(module)
    except (ImportError, OSError):
        return False
    return True


def available_baselines() -> list[str]:
    """Names in :data:`BASELINES` whose optional dependencies import on this machine."""
    return [name for name in BASELINES if name not in _REQUIRES or _importable(_REQUIRES[name])]
