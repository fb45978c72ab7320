"""Reconstruction metrics: surface distances, point-to-face distance, triangle quality, health.

Distances are measured after normalizing the ground-truth (GT) mesh to its unit sphere
(:func:`pcsnet.sampling.unit_sphere_frame` of the GT vertices: bounding-box centre at the
origin, farthest GT vertex at distance 1); the same transform is applied to the other side,
so numbers are comparable across meshes of any size. Quality metrics are scale-invariant.

NumPy/SciPy only; open3d, when installed, computes exact point-to-triangle distances faster.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pcsnet.errors import DependencyError, ParameterError
from pcsnet.sampling import as_points, sample_surface, unit_sphere_frame

# query points per chunk in the NumPy point-to-triangle search (bounds memory)
_POINT_CHUNK = 5_000


def _as_faces(faces: np.ndarray, n_vertices: int, name: str = "faces") -> np.ndarray:
    f = np.asarray(faces)
    if f.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name} must be an (F, 3) integer array, got {f.shape} {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.min() < 0 or f.max() >= n_vertices:
        raise ValueError(f"{name} index out of range [0, {n_vertices})")
    return f


def _area(vertices: np.ndarray, faces: np.ndarray) -> float:
    if len(faces) == 0:
        return 0.0
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return float(0.5 * np.linalg.norm(cross, axis=1).sum())


# --------------------------------------------------------------------------- distances


def surface_distances(
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    rec_vertices: np.ndarray,
    rec_faces: np.ndarray,
    n_samples: int = 100_000,
    seed: int = 0,
) -> dict[str, float]:
    """Chamfer and Hausdorff distances between two meshes, from one set of samples.

    gt_vertices : (V, 3) float, gt_faces : (F, 3) int (the reference), rec_vertices : (V', 3),
    rec_faces : (F', 3) int. Both meshes are mapped into the GT unit-sphere frame, then
    ``n_samples`` area-uniform i.i.d. samples are drawn on each (seeds derived from ``seed``).
    With d(x, Y) the Euclidean distance from x to the nearest sample of Y:

    - ``chamfer`` D_c = mean_x∈GT d(x, R)² + mean_y∈R d(y, GT)²  (squared, symmetric sum),
    - ``hausdorff`` D_h = max(max_x∈GT d(x, R)², max_y∈R d(y, GT)²)  (squared, symmetric),
    - ``gt_to_rec`` and ``rec_to_gt``: the two one-way mean squared terms of D_c.

    A reconstruction without area (no faces) gives ``inf`` for all four.
    """
    gv = as_points(gt_vertices, "gt_vertices")
    gf = _as_faces(gt_faces, len(gv), "gt_faces")
    rv = as_points(rec_vertices, "rec_vertices")
    rf = _as_faces(rec_faces, len(rv), "rec_faces")
    if n_samples <= 0:
        raise ParameterError(f"n_samples must be positive, got {n_samples}")
    if _area(gv, gf) <= 0:
        raise ValueError("the GT mesh has no area")
    frame = unit_sphere_frame(gv)
    gv, rv = frame.forward(gv), frame.forward(rv)
    if _area(rv, rf) <= 0:
        inf = float("inf")
        return {"chamfer": inf, "hausdorff": inf, "gt_to_rec": inf, "rec_to_gt": inf}
    seed_gt, seed_rec = np.random.SeedSequence(seed).generate_state(2)
    gt_samples, _ = sample_surface(gv, gf, n_samples, int(seed_gt))
    rec_samples, _ = sample_surface(rv, rf, n_samples, int(seed_rec))
    d_gt = cKDTree(rec_samples).query(gt_samples, k=1, workers=-1)[0] ** 2
    d_rec = cKDTree(gt_samples).query(rec_samples, k=1, workers=-1)[0] ** 2
    return {
        "chamfer": float(d_gt.mean() + d_rec.mean()),
        "hausdorff": float(max(d_gt.max(), d_rec.max())),
        "gt_to_rec": float(d_gt.mean()),
        "rec_to_gt": float(d_rec.mean()),
    }


def chamfer_distance(
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    rec_vertices: np.ndarray,
    rec_faces: np.ndarray,
    n_samples: int = 100_000,
    seed: int = 0,
) -> float:
    """D_c: mean squared NN distance GT samples → reconstruction samples plus the reverse, in
    the GT unit-sphere frame, ``n_samples`` area-uniform samples per mesh (squared, symmetric
    sum). See :func:`surface_distances`; ``inf`` for an empty reconstruction."""
    return surface_distances(gt_vertices, gt_faces, rec_vertices, rec_faces, n_samples, seed)[
        "chamfer"
    ]


def hausdorff_distance(
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    rec_vertices: np.ndarray,
    rec_faces: np.ndarray,
    n_samples: int = 100_000,
    seed: int = 0,
) -> float:
    """D_h: the larger of the two one-way maxima of the squared NN distance between the samples
    of both meshes, in the GT unit-sphere frame (squared, symmetric). See
    :func:`surface_distances`; ``inf`` for an empty reconstruction."""
    return surface_distances(gt_vertices, gt_faces, rec_vertices, rec_faces, n_samples, seed)[
        "hausdorff"
    ]


def closest_points_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Closest point ``(M, 3)`` of triangle (a[i], b[i], c[i]) to p[i], all ``(M, 3)`` float64.

    Voronoi-region classification of Ericson, Real-Time Collision Detection, §5.1.5;
    degenerate (zero-area) triangles fall back to the closest of their three edges.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def safe(num: np.ndarray, den: np.ndarray) -> np.ndarray:
        return num / np.where(den == 0, 1.0, den)

    total = va + vb + vc
    out = a + ab * safe(vb, total)[:, None] + ac * safe(vc, total)[:, None]  # face interior
    # regions in reverse priority: a later assignment wins
    e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    out[e_bc] = (b + (c - b) * safe(d4 - d3, (d4 - d3) + (d5 - d6))[:, None])[e_bc]
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out[e_ac] = (a + ac * safe(d2, d2 - d6)[:, None])[e_ac]
    v_c = (d6 >= 0) & (d5 <= d6)
    out[v_c] = c[v_c]
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out[e_ab] = (a + ab * safe(d1, d1 - d3)[:, None])[e_ab]
    v_b = (d3 >= 0) & (d4 <= d3)
    out[v_b] = b[v_b]
    v_a = (d1 <= 0) & (d2 <= 0)
    out[v_a] = a[v_a]

    degenerate = np.linalg.norm(np.cross(ab, ac), axis=1) <= 1e-14 * (
        np.einsum("ij,ij->i", ab, ab) + np.einsum("ij,ij->i", ac, ac)
    )
    if degenerate.any():
        idx = np.flatnonzero(degenerate)
        best = None
        best_d = None
        for s, t in ((a, b), (b, c), (c, a)):
            q = _closest_on_segments(p[idx], s[idx], t[idx])
            d = ((p[idx] - q) ** 2).sum(axis=1)
            if best is None:
                best, best_d = q, d
            else:
                closer = d < best_d
                best[closer], best_d[closer] = q[closer], d[closer]
        out[idx] = best
    return out


def _closest_on_segments(p: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    st = t - s
    den = np.einsum("ij,ij->i", st, st)
    u = np.einsum("ij,ij->i", p - s, st) / np.where(den == 0, 1.0, den)
    return s + st * np.clip(u, 0.0, 1.0)[:, None]


def _distances_numpy(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance of each point to the mesh: a KD-tree over triangle centroids
    gives an upper bound from a few candidates; every triangle that could beat it (centroid
    within bound + its circumradius-like reach) is then checked exactly."""
    tri = vertices[faces]
    centroid = tri.mean(axis=1)
    reach = np.sqrt(((tri - centroid[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    tree = cKDTree(centroid)
    k = min(8, len(faces))
    _, cand = tree.query(points, k=k, workers=-1)
    cand = cand.reshape(len(points), k)
    rows = np.repeat(np.arange(len(points)), k)
    flat = cand.ravel()
    q = closest_points_on_triangles(points[rows], tri[flat, 0], tri[flat, 1], tri[flat, 2])
    upper = np.sqrt(((points[rows] - q) ** 2).sum(axis=1)).reshape(len(points), k).min(axis=1)

    best = upper.copy()
    radius = upper + reach.max()
    for lo in range(0, len(points), _POINT_CHUNK):
        hi = min(lo + _POINT_CHUNK, len(points))
        balls = tree.query_ball_point(points[lo:hi], radius[lo:hi], workers=-1)
        counts = np.fromiter((len(x) for x in balls), dtype=np.int64, count=hi - lo)
        if counts.sum() == 0:
            continue
        r = np.repeat(np.arange(lo, hi), counts)
        t = np.concatenate([np.asarray(x, dtype=np.int64) for x in balls if len(x)])
        # a triangle can only be closer than the bound if its centroid is within bound + reach
        gap = np.sqrt(((points[r] - centroid[t]) ** 2).sum(axis=1)) - reach[t]
        keep = gap <= upper[r]
        r, t = r[keep], t[keep]
        q = closest_points_on_triangles(points[r], tri[t, 0], tri[t, 1], tri[t, 2])
        d = np.sqrt(((points[r] - q) ** 2).sum(axis=1))
        np.minimum.at(best, r, d)
    return best


def _distances_open3d(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)),
        o3d.core.Tensor(faces.astype(np.uint32)),
    )
    query = o3d.core.Tensor(points.astype(np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)


def point_to_surface_distances(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto"
) -> np.ndarray:
    """Exact unsigned Euclidean distance ``(N,) float64`` from each of ``points : (N, 3)`` to
    the triangle mesh (vertices : (V, 3), faces : (F, 3) int), in the input frame, unsquared.

    backend : "open3d" (RaycastingScene, float32), "numpy" (float64, KD-tree pruned exact
    search) or "auto" (open3d when importable, else numpy).
    """
    pts = as_points(points)
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    if len(f) == 0:
        raise ValueError("faces must not be empty")
    if backend not in ("auto", "open3d", "numpy"):
        raise ParameterError(f"backend must be auto, open3d or numpy, got '{backend}'")
    if backend != "numpy":
        try:
            import open3d  # noqa: F401
        except ImportError as err:
            if backend == "open3d":
                raise DependencyError(f"backend 'open3d' needs open3d: {err}") from err
            backend = "numpy"
        else:
            backend = "open3d"
    if len(pts) == 0:
        return np.zeros(0)
    if backend == "open3d":
        return _distances_open3d(pts, v, f)
    return _distances_numpy(pts, v, f)


def point_to_face(
    points: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray, backend: str = "auto"
) -> float:
    """p2f: mean unsigned (not squared) Euclidean distance from ``points : (N, 3)`` to the GT
    surface (gt_vertices : (V, 3), gt_faces : (F, 3) int), one-way, measured exactly to the
    triangles after mapping points and GT into the GT unit-sphere frame."""
    gv = as_points(gt_vertices, "gt_vertices")
    frame = unit_sphere_frame(gv)
    d = point_to_surface_distances(frame.forward(points), frame.forward(gv), gt_faces, backend)
    return float(d.mean()) if len(d) else 0.0


# --------------------------------------------------------------------------- quality


def _edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return np.stack(
        [
            np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1),
            np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1),
            np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1),
        ],
        axis=1,
    )


def triangle_quality_per_face(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """G of each triangle, ``(F,) float64`` in [0, 1]: G = 2√3·S / (p·h) with S the area,
    p the half-perimeter and h the longest edge (Frey & Borouchaki's radius-ratio-like
    measure; an equilateral triangle scores exactly 1, a degenerate one 0)."""
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    if len(f) == 0:
        return np.zeros(0)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    edges = _edge_lengths(v, f)
    denom = 0.5 * edges.sum(axis=1) * edges.max(axis=1)
    g = 2.0 * np.sqrt(3.0) * area / np.where(denom > 0, denom, 1.0)
    return np.where(denom > 0, np.clip(g, 0.0, 1.0), 0.0)


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean G over triangles, G = 2√3·S/(p·h), p the half-perimeter, h the longest edge
    (1 = equilateral, degenerate triangles count 0). 0.0 for a mesh without faces."""
    g = triangle_quality_per_face(vertices, faces)
    return float(g.mean()) if len(g) else 0.0


def min_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smallest interior angle of each triangle in degrees, ``(F,) float64`` (atan2 of the
    cross and dot products, stable for needles; a degenerate triangle gives 0)."""
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    if len(f) == 0:
        return np.zeros(0)
    tri = v[f]
    angles = []
    for i in range(3):
        e1 = tri[:, (i + 1) % 3] - tri[:, i]
        e2 = tri[:, (i + 2) % 3] - tri[:, i]
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
        angles.append(np.arctan2(cross, np.einsum("ij,ij->i", e1, e2)))
    return np.degrees(np.min(np.stack(angles, axis=1), axis=1))


def angle_stats(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """``theta_avg``: mean over triangles of the minimum angle (degrees); ``pct_under_30``:
    percentage (0-100) of triangles whose minimum angle is under 30°. A mesh without faces
    gets the worst values (0° and 100%)."""
    a = min_angles(vertices, faces)
    if len(a) == 0:
        return {"theta_avg": 0.0, "pct_under_30": 100.0}
    return {"theta_avg": float(a.mean()), "pct_under_30": float(100.0 * (a < 30.0).mean())}


# --------------------------------------------------------------------------- health


def mesh_health(
    vertices: np.ndarray, faces: np.ndarray, n_points: int | None = None
) -> dict[str, Any]:
    """Topology of a triangle mesh, by edge counting (no open3d ``is_watertight``, which grows
    quadratically).

    vertices : (V, 3) float, faces : (F, 3) int. ``n_points``: how many leading vertices are
    input points (default V). Returns ``n_vertices``, ``n_faces``, ``boundary_edges`` (edges
    of one face), ``holes`` (boundary loops: connected parts of those edges),
    ``non_manifold_edges`` (edges of more than two faces), ``degenerate_faces`` (a repeated
    vertex index), ``components`` (connected parts of the faces), ``euler`` (V_used - E + F),
    ``watertight`` (faces present, no boundary nor non-manifold edge) and ``points_used``
    (share of the first ``n_points`` vertices referenced by a face).
    """
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    n_pts = len(v) if n_points is None else int(n_points)
    if not 0 <= n_pts <= len(v):
        raise ParameterError(f"n_points must be in [0, {len(v)}], got {n_points}")
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = edges[:, 0] * max(len(v), 1) + edges[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    used = np.unique(f)
    if len(f):
        graph = coo_matrix(
            (np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(v), len(v))
        )
        _, labels = connected_components(graph, directed=False)
        components = int(len(np.unique(labels[used])))
    else:
        components = 0
    boundary = int((counts == 1).sum())
    holes = 0
    if boundary:  # boundary loops: connected parts of the graph of the one-face edges
        one = uniq[counts == 1]
        a, b = one // max(len(v), 1), one % max(len(v), 1)
        loops = coo_matrix((np.ones(len(one)), (a, b)), shape=(len(v), len(v)))
        _, lab = connected_components(loops, directed=False)
        holes = int(len(np.unique(lab[np.unique(np.r_[a, b])])))
    non_manifold = int((counts > 2).sum())
    return {
        "n_vertices": int(len(v)),
        "n_faces": int(len(f)),
        "boundary_edges": boundary,
        "holes": holes,
        "non_manifold_edges": non_manifold,
        "degenerate_faces": int(degenerate.sum()),
        "components": components,
        "euler": int(len(used) - len(counts) + len(f)),
        "watertight": bool(len(f) > 0 and boundary == 0 and non_manifold == 0),
        "points_used": float((used < n_pts).sum() / n_pts) if n_pts else 0.0,
    }


# --------------------------------------------------------------------------- evaluate


def evaluate(
    points: np.ndarray,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    seed: int = 0,
    n_samples: int = 100_000,
) -> dict[str, Any]:
    """Every metric of a simplified cloud and its reconstruction against the GT mesh.

    points : (N, 3) the simplified cloud; mesh_vertices : (V, 3), mesh_faces : (F, 3) int
    its reconstruction; gt_vertices : (V', 3), gt_faces : (F', 3) int the reference.
    Returns ``chamfer``, ``hausdorff`` (:func:`surface_distances`, GT unit-sphere frame,
    squared), ``p2f`` (:func:`point_to_face`, unsquared), ``G`` (:func:`triangle_quality`),
    ``theta_avg``, ``pct_under_30`` (:func:`angle_stats`), the :func:`mesh_health` keys, with
    ``points_used`` the share of ``points`` that coincide (within 1e-9 of the GT scale) with a
    vertex referenced by a face, and ``note``: "" or why a value is a placeholder. An empty
    reconstruction gives chamfer = hausdorff = inf, G = 0, theta_avg = 0, pct_under_30 = 100.
    """
    pts = as_points(points)
    mv = as_points(mesh_vertices, "mesh_vertices")
    mf = _as_faces(mesh_faces, len(mv), "mesh_faces")
    gv = as_points(gt_vertices, "gt_vertices")
    gf = _as_faces(gt_faces, len(gv), "gt_faces")
    result: dict[str, Any] = {}
    empty = len(mf) == 0 or _area(mv, mf) <= 0
    result.update(surface_distances(gv, gf, mv, mf, n_samples, seed))
    result["p2f"] = point_to_face(pts, gv, gf) if len(pts) else float("nan")
    result["G"] = triangle_quality(mv, mf)
    result.update(angle_stats(mv, mf))
    result.update(mesh_health(mv, mf))
    if len(pts) and len(mf):
        used_vertices = mv[np.unique(mf)]
        tol = 1e-9 * unit_sphere_frame(gv).scale
        dist = cKDTree(used_vertices).query(pts, k=1, workers=-1)[0]
        result["points_used"] = float((dist <= tol).mean())
    else:
        result["points_used"] = 0.0
    result["n_points"] = int(len(pts))
    result["note"] = "empty reconstruction (no faces with area)" if empty else ""
    return result
