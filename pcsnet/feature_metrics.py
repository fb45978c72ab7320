"""Feature measures: what feature-aware simplification should improve.

Every measure works in the GT mesh's unit-sphere frame (:func:`pcsnet.sampling.unit_sphere_frame`
of the GT vertices, applied to every other input), and every distance is Euclidean and
*unsquared* (like p2f; Chamfer and Hausdorff in :mod:`pcsnet.metrics` are squared). The scale
of "detail" and "thin" is the output's: ``h = sqrt(A / M)``, the nominal spacing of M points
on the GT's area A (:func:`nominal_spacing`), the same for every method at equal M, so that
all of them are measured on the same regions.

- (a) :func:`detail_error`: error where the GT has detail. The detail region H is the top
  10% of ŝ (Eq. 14-15 at the output's scale, :func:`pcsnet.saliency.coarse_saliency` with
  as many subsample points as the output has) over a dense GT sample.
- (b) :func:`edge_normal_error`: on GT edges whose two faces' normals differ by more than
  30°, the angle between reconstructed and GT face normals in a band of 2h around them.
- (c) :func:`thin_share`: the share of points on GT parts thinner than about 3h, for the
  output against the input; :func:`thin_non_manifold_edges` counts the reconstruction's
  non-manifold edges there.

:func:`feature_measures` computes them all for one (GT mesh, output, its mesh, input) case.
NumPy/SciPy only; open3d, when installed, finds nearest triangles faster.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.metrics import _as_faces, closest_points_on_triangles, point_to_surface_distances
from pcsnet.saliency import coarse_saliency
from pcsnet.sampling import as_points, sample_surface, unit_sphere_frame

SHARP_ANGLE = 30.0  # degrees between the normals of an edge's two faces
DETAIL_TOP = 0.10  # share of the dense GT sample that makes the detail region
EDGE_BAND = 2.0  # band half-width around sharp edges, in output spacings
THIN_SPACINGS = 3.0  # "thin": the opposite side of the surface within this many spacings
DENSE_SAMPLES = 100_000
_CHUNK = 4096


def _in_gt_frame(points, mesh_vertices, mesh_faces, gt_vertices, gt_faces):
    """The output points, its mesh and the GT mesh, checked and moved into the GT mesh's
    unit sphere, and that frame: ``(frame, pts, mv, mf, gv, gf)``."""
    frame = unit_sphere_frame(as_points(gt_vertices, "gt_vertices"))
    gv = frame.forward(gt_vertices)
    gf = _as_faces(gt_faces, len(gv), "gt_faces")
    pts = frame.forward(as_points(points))
    mv = frame.forward(as_points(mesh_vertices, "mesh_vertices"))
    mf = _as_faces(mesh_faces, len(mv), "mesh_faces")
    return frame, pts, mv, mf, gv, gf


def output_spacing(points: np.ndarray) -> float:
    """h: mean distance from each of ``points : (N, 3)`` (N ≥ 2) to its nearest other point,
    in the units of ``points``."""
    pts = as_points(points)
    if len(pts) < 2:
        raise ValueError(f"need at least 2 points for a spacing, got {len(pts)}")
    return float(cKDTree(pts).query(pts, k=2)[0][:, 1].mean())


def nominal_spacing(gt_vertices: np.ndarray, gt_faces: np.ndarray, m: int) -> float:
    """h = sqrt(A / m): the spacing of m points spread evenly over the mesh's area A
    (vertices : (V, 3), faces : (F, 3) int, in their own units; an even hexagonal packing has
    nearest neighbours 1.07 h apart)."""
    v = as_points(gt_vertices, "gt_vertices")
    tri = v[_as_faces(gt_faces, len(v), "gt_faces")]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if m <= 0 or not area.sum() > 0:
        raise ValueError(f"need m > 0 and a mesh with area, got m = {m}")
    return float(np.sqrt(area.sum() / m))


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals ``(F, 3) float64`` of the triangles (right-hand rule on the vertex order;
    a degenerate triangle gets the zero vector)."""
    tri = as_points(vertices, "vertices")[_as_faces(faces, len(vertices))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1.0), 0.0)


def weld(vertices: np.ndarray, faces: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (an exact grid rounding: vertices in one cell of
    side ``tol``), so that triangles split at duplicated vertices share edges. Returns the
    welded ``(V', 3)`` vertices and the re-indexed ``(F, 3)`` faces."""
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    key = np.floor(v / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return v[first], inverse.reshape(-1)[f]


def sharp_edges(
    vertices: np.ndarray, faces: np.ndarray, angle: float = SHARP_ANGLE
) -> tuple[np.ndarray, np.ndarray]:
    """Sharp edges of a triangle mesh: ``(E, 2, 3) float64`` segments and their angles
    ``(E,)`` in degrees.

    vertices : (V, 3), faces : (F, 3) int. Vertices are first welded (:func:`weld`, tol =
    1e-9 of the mesh's bounding radius). An edge is sharp when it has exactly two faces and
    the angle between their normals exceeds ``angle`` degrees (0° flat, 90° a cube's edge).
    Where the two faces list the edge in the same direction their orientations disagree, and
    one normal is flipped first; boundary and non-manifold edges are never sharp."""
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    if len(f) == 0:
        return np.zeros((0, 2, 3)), np.zeros(0)
    v, f = weld(v, f, 1e-9 * unit_sphere_frame(v).scale)
    normals = face_normals(v, f)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    face_of = np.tile(np.arange(len(f)), 3)
    key = np.sort(directed, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    two = np.flatnonzero(counts == 2)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    a, b = order[starts[two]], order[starts[two] + 1]  # the two half-edges of each edge
    same_direction = (directed[a] == directed[b]).all(axis=1)
    sign = np.where(same_direction, -1.0, 1.0)
    cos = np.einsum("ij,ij->i", normals[face_of[a]], normals[face_of[b]]) * sign
    deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    keep = deg > angle
    ends = directed[a[keep]]
    return v[ends], deg[keep]


def segment_distances(points: np.ndarray, segments: np.ndarray, reach: float) -> np.ndarray:
    """Distance ``(N,) float64`` from each of ``points : (N, 3)`` to the nearest of
    ``segments : (E, 2, 3)``, exact where it is at most ``reach`` (> 0), ``inf`` beyond.
    Segments are cut into pieces no longer than ``reach``; a KD-tree over the pieces'
    midpoints gives the candidates within reach + half a piece."""
    pts = as_points(points)
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3)
    out = np.full(len(pts), np.inf)
    if len(seg) == 0 or len(pts) == 0:
        return out
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    parts = np.maximum(1, np.ceil(length / reach)).astype(np.int64)
    owner = np.repeat(np.arange(len(seg)), parts)
    step = np.concatenate([np.arange(p) for p in parts])
    t0, t1 = step / parts[owner], (step + 1) / parts[owner]
    d = seg[owner, 1] - seg[owner, 0]
    s, e = seg[owner, 0] + t0[:, None] * d, seg[owner, 0] + t1[:, None] * d
    tree = cKDTree(0.5 * (s + e))
    half = 0.5 * float(np.linalg.norm(e - s, axis=1).max())
    for lo in range(0, len(pts), _CHUNK):
        hi = min(lo + _CHUNK, len(pts))
        balls = tree.query_ball_point(pts[lo:hi], reach + half)
        counts = np.fromiter((len(x) for x in balls), dtype=np.int64, count=hi - lo)
        if counts.sum() == 0:
            continue
        r = np.repeat(np.arange(lo, hi), counts)
        j = np.concatenate([np.asarray(x, dtype=np.int64) for x in balls if len(x)])
        st = e[j] - s[j]
        den = np.maximum(np.einsum("ij,ij->i", st, st), 1e-300)
        u = np.clip(np.einsum("ij,ij->i", pts[r] - s[j], st) / den, 0.0, 1.0)
        dist = np.linalg.norm(pts[r] - (s[j] + st * u[:, None]), axis=1)
        np.minimum.at(out, r, dist)
    out[out > reach] = np.inf
    return out


def nearest_faces_naive(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Index ``(N,) int64`` of the triangle nearest to each point, by checking every
    triangle (the obviously-correct twin of :func:`nearest_faces`)."""
    pts = as_points(points)
    tri = as_points(vertices, "vertices")[_as_faces(faces, len(vertices))]
    out = np.empty(len(pts), dtype=np.int64)
    for i, p in enumerate(pts):
        rep = np.repeat(p[None], len(tri), axis=0)
        q = closest_points_on_triangles(rep, tri[:, 0], tri[:, 1], tri[:, 2])
        out[i] = int(np.argmin(((rep - q) ** 2).sum(axis=1)))
    return out


def nearest_faces(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto"
) -> np.ndarray:
    """Index ``(N,) int64`` of the triangle of the mesh (vertices : (V, 3), faces : (F, 3)
    int, F > 0) nearest to each of ``points : (N, 3)``.

    backend: "open3d" (RaycastingScene, float32), "numpy" (a KD-tree over triangle centroids
    bounds the distance; every triangle that could beat the bound is checked exactly) or
    "auto" (open3d when importable). Ties may resolve differently between backends."""
    pts = as_points(points)
    v = as_points(vertices, "vertices")
    f = _as_faces(faces, len(v))
    if len(f) == 0:
        raise ValueError("faces must not be empty")
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    if backend == "auto":
        try:
            import open3d  # noqa: F401

            backend = "open3d"
        except ImportError:
            backend = "numpy"
    if backend == "open3d":
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32))
        )
        ans = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
        return ans["primitive_ids"].numpy().astype(np.int64)
    if backend != "numpy":
        raise ValueError(f"backend must be auto, open3d or numpy, got {backend!r}")
    tri = v[f]
    centroid = tri.mean(axis=1)
    reach = np.sqrt(((tri - centroid[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    tree = cKDTree(centroid)
    best = np.empty(len(pts), dtype=np.int64)
    for lo in range(0, len(pts), _CHUNK):
        p = pts[lo : lo + _CHUNK]
        k = min(8, len(f))
        cand = tree.query(p, k=k)[1].reshape(len(p), k)
        rows = np.repeat(np.arange(len(p)), k)
        q = closest_points_on_triangles(
            p[rows], tri[cand.ravel(), 0], tri[cand.ravel(), 1], tri[cand.ravel(), 2]
        )
        upper = np.sqrt(((p[rows] - q) ** 2).sum(axis=1)).reshape(len(p), k).min(axis=1)
        balls = tree.query_ball_point(p, upper + reach.max())
        counts = np.fromiter((len(x) for x in balls), dtype=np.int64, count=len(p))
        r = np.repeat(np.arange(len(p)), counts)
        t = np.concatenate([np.asarray(x, dtype=np.int64) for x in balls])
        gap = np.sqrt(((p[r] - centroid[t]) ** 2).sum(axis=1)) - reach[t]
        keep = gap <= upper[r] + 1e-12
        r, t = r[keep], t[keep]
        q = closest_points_on_triangles(p[r], tri[t, 0], tri[t, 1], tri[t, 2])
        d = ((p[r] - q) ** 2).sum(axis=1)
        order = np.lexsort((t, d, r))  # per point: nearest first, lower index on a tie
        first = np.unique(r[order], return_index=True)[1]
        best[lo : lo + len(p)] = t[order][first]
    return best


# --------------------------------------------------------------------------- (a) detail


def detail_region(
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    m: int,
    n_dense: int = DENSE_SAMPLES,
    top: float = DETAIL_TOP,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """The GT's high-saliency region at the scale of an m-point output.

    gt_vertices : (V, 3) already in the GT unit-sphere frame, gt_faces : (F, 3) int. Draws
    ``n_dense`` area-uniform samples (``seed``), computes ŝ on them at the scale of ``m``
    points (:func:`pcsnet.saliency.coarse_saliency`: Eq. 14-15 on m random samples, h = 2×
    their spacing, carried to every sample by its nearest subsample point; with m ≥
    n_dense, on all samples) and keeps the samples whose ŝ is in the top ``top`` share.
    Returns ``dense : (n_dense, 3)`` and the mask ``in_detail : (n_dense,) bool``."""
    dense, _ = sample_surface(gt_vertices, gt_faces, n_dense, seed)
    s = coarse_saliency(dense, max(21, min(int(m), n_dense)), seed=seed)
    return dense, s >= np.quantile(s, 1.0 - top)


def detail_error(
    points: np.ndarray,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    n_dense: int = DENSE_SAMPLES,
    top: float = DETAIL_TOP,
    seed: int = 0,
) -> dict[str, float]:
    """Measure (a): error where the GT has detail. All inputs in any common frame; they are
    mapped into the GT unit-sphere frame. points : (M, 3) the output (M > 20), mesh_vertices
    : (V, 3), mesh_faces : (F, 3) int its reconstruction, gt_vertices : (V', 3), gt_faces :
    (F', 3) int the GT. H is :func:`detail_region` with m = M. Unsquared distances:

    - ``detail_p2f``: mean distance to the GT surface of the output points whose nearest
      dense GT sample lies in H (NaN when none does);
    - ``detail_hausdorff_points``: one-sided Hausdorff distance from H to the output points,
      max_x∈H min_p |x − p|; ``detail_mean_points`` the mean of the same distances;
    - ``detail_hausdorff_mesh`` and ``detail_mean_mesh``: the same from H to the
      reconstructed surface (exact point-to-triangle; inf without faces)."""
    frame, pts, mv, mf, gv, gf = _in_gt_frame(
        points, mesh_vertices, mesh_faces, gt_vertices, gt_faces
    )
    if len(pts) <= 20:
        raise ValueError(f"need more than 20 output points, got {len(pts)}")
    dense, in_detail = detail_region(gv, gf, len(pts), n_dense, top, seed)
    region = dense[in_detail]
    near = cKDTree(dense).query(pts, k=1)[1]
    on_detail = pts[in_detail[near]]
    to_points = cKDTree(pts).query(region, k=1)[0]
    out = {
        "detail_p2f": (
            float(point_to_surface_distances(on_detail, gv, gf).mean())
            if len(on_detail)
            else float("nan")
        ),
        "detail_hausdorff_points": float(to_points.max()),
        "detail_mean_points": float(to_points.mean()),
    }
    if len(mf):
        to_mesh = point_to_surface_distances(region, mv, mf)
        out["detail_hausdorff_mesh"] = float(to_mesh.max())
        out["detail_mean_mesh"] = float(to_mesh.mean())
    else:
        out["detail_hausdorff_mesh"] = out["detail_mean_mesh"] = float("inf")
    return out


# --------------------------------------------------------------------------- (b) edges


def edge_normal_error(
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    spacing: float,
    angle: float = SHARP_ANGLE,
    band: float = EDGE_BAND,
    n_samples: int = DENSE_SAMPLES,
    seed: int = 0,
) -> dict[str, float]:
    """Measure (b): normals along the GT's sharp edges.

    mesh_vertices : (V, 3), mesh_faces : (F, 3) int the reconstruction; gt_vertices :
    (V', 3), gt_faces : (F', 3) int the GT; ``spacing`` h of the output in the GT
    unit-sphere frame (:func:`output_spacing` of the mapped output points). Both meshes are
    mapped into that frame and get ``n_samples`` area-uniform samples each. The band is every
    sample within ``band``·h of a sharp GT edge (:func:`sharp_edges`, normals more than
    ``angle``° apart). For a GT sample in the band the angle is between its face's normal and
    that of the nearest reconstructed triangle; for a reconstruction sample, between its
    face's normal and that of the nearest GT triangle; unsigned, arccos |n·n'| in [0°, 90°]
    (reconstructions need not be oriented). Returns ``edge_normal_deg``: the mean over the
    band's samples of both meshes (NaN when the GT has no sharp edge or the reconstruction no
    face); ``edge_band_samples``: how many samples that is; ``sharp_edge_length``: the total
    length of the GT's sharp edges."""
    frame = unit_sphere_frame(as_points(gt_vertices, "gt_vertices"))
    gv = frame.forward(gt_vertices)
    gf = _as_faces(gt_faces, len(gv), "gt_faces")
    mv = frame.forward(as_points(mesh_vertices, "mesh_vertices"))
    mf = _as_faces(mesh_faces, len(mv), "mesh_faces")
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    segments, _ = sharp_edges(gv, gf, angle)
    length = float(np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1).sum())
    nan = {"edge_normal_deg": float("nan"), "edge_band_samples": 0, "sharp_edge_length": length}
    if len(segments) == 0 or len(mf) == 0 or not (face_normals(mv, mf) != 0).any():
        return nan
    reach = band * spacing
    seed_gt, seed_rec = np.random.SeedSequence(seed).generate_state(2)
    angles = []
    for (v_a, f_a, s), (v_b, f_b) in (
        ((gv, gf, int(seed_gt)), (mv, mf)),
        ((mv, mf, int(seed_rec)), (gv, gf)),
    ):
        pts, fi = sample_surface(v_a, f_a, n_samples, s)
        inside = np.isfinite(segment_distances(pts, segments, reach))
        if not inside.any():
            continue
        n_a = face_normals(v_a, f_a)[fi[inside]]
        n_b = face_normals(v_b, f_b)[nearest_faces(pts[inside], v_b, f_b)]
        cos = np.abs(np.einsum("ij,ij->i", n_a, n_b))
        angles.append(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))
    if not angles:
        return nan
    a = np.concatenate(angles)
    return {
        "edge_normal_deg": float(a.mean()),
        "edge_band_samples": int(len(a)),
        "sharp_edge_length": length,
    }


# --------------------------------------------------------------------------- (c) thin parts


def thin_region(
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    thickness: float,
    n_dense: int = DENSE_SAMPLES,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Where the GT is thinner than ``thickness``.

    gt_vertices : (V, 3), gt_faces : (F, 3) int, faces consistently oriented (their normals
    are turned outward as a whole when the signed volume is negative). Draws ``n_dense``
    area-uniform samples x with face normals n (``seed``); x is *thin* when another sample x'
    lies within ``thickness`` of it, faces the other way (n·n' < −0.5) and lies behind it
    ((x' − x)·n < 0): the opposite side of a plate, fin or tube, not the far side of a gap.
    The other sides are looked up among a second, independent sample of the same size.
    Returns ``dense : (n_dense, 3)`` and ``thin : (n_dense,) bool``."""
    v = as_points(gt_vertices, "gt_vertices")
    f = _as_faces(gt_faces, len(v), "gt_faces")
    if not thickness > 0:
        raise ValueError(f"thickness must be positive, got {thickness}")
    tri = v[f]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    normals = face_normals(v, f) * (-1.0 if volume < 0 else 1.0)
    seed_x, seed_y = np.random.SeedSequence(seed).generate_state(2)
    dense, fi = sample_surface(v, f, n_dense, int(seed_x))
    other, fo = sample_surface(v, f, n_dense, int(seed_y))
    nx, no = normals[fi], normals[fo]
    tree = cKDTree(other)
    thin = np.zeros(n_dense, dtype=bool)
    for lo in range(0, n_dense, _CHUNK):
        hi = min(lo + _CHUNK, n_dense)
        balls = tree.query_ball_point(dense[lo:hi], thickness)
        counts = np.fromiter((len(x) for x in balls), dtype=np.int64, count=hi - lo)
        if counts.sum() == 0:
            continue
        r = np.repeat(np.arange(lo, hi), counts)
        j = np.concatenate([np.asarray(x, dtype=np.int64) for x in balls if len(x)])
        facing = np.einsum("ij,ij->i", nx[r], no[j]) < -0.5
        behind = np.einsum("ij,ij->i", other[j] - dense[r], nx[r]) < 0.0
        thin[np.unique(r[facing & behind])] = True
    return dense, thin


def thin_share(points: np.ndarray, dense: np.ndarray, thin: np.ndarray) -> float:
    """Share in [0, 1] of ``points : (N, 3)`` whose nearest sample of ``dense : (D, 3)`` is
    thin (``thin : (D,) bool``, from :func:`thin_region`); NaN for no points."""
    pts = as_points(points)
    if len(pts) == 0:
        return float("nan")
    return float(thin[cKDTree(dense).query(pts, k=1)[1]].mean())


def thin_non_manifold_edges(
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    dense: np.ndarray,
    thin: np.ndarray,
    reach: float,
) -> int:
    """How many edges of the reconstruction (mesh_vertices : (V, 3), mesh_faces : (F, 3)
    int) have more than two faces and a midpoint whose nearest dense GT sample is thin and
    within ``reach`` of it (the same frame as ``dense``)."""
    v = as_points(mesh_vertices, "mesh_vertices")
    f = _as_faces(mesh_faces, len(v), "mesh_faces")
    if len(f) == 0:
        return 0
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    bad = uniq[counts > 2]
    if len(bad) == 0:
        return 0
    mid = 0.5 * (v[bad[:, 0]] + v[bad[:, 1]])
    d, i = cKDTree(dense).query(mid, k=1)
    return int((thin[i] & (d <= reach)).sum())


# --------------------------------------------------------------------------- all of them


def feature_measures(
    points: np.ndarray,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    input_points: np.ndarray | None = None,
    n_dense: int = DENSE_SAMPLES,
    seed: int = 0,
) -> dict[str, Any]:
    """Measures (a), (b) and (c) of one simplified cloud, for the bench.

    points : (M, 3) the output (M > 20), mesh_vertices : (V, 3), mesh_faces : (F, 3) int its
    reconstruction, gt_vertices : (V', 3), gt_faces : (F', 3) int the GT, input_points :
    (N, 3) the cloud that was simplified (for the input's thin share), all in one frame.
    Returns ``spacing`` (h = :func:`nominal_spacing` of M points on the GT, in its
    unit-sphere frame) and ``measured_spacing`` (:func:`output_spacing`), the keys of
    :func:`detail_error` and :func:`edge_normal_error` (band 2h), and ``thin_share`` /
    ``thin_share_input`` (:func:`thin_share` on :func:`thin_region` with thickness 3h; NaN
    for the input when it is not given) and ``thin_non_manifold_edges`` (reach h)."""
    frame, pts, mv, mf, gv, gf = _in_gt_frame(
        points, mesh_vertices, mesh_faces, gt_vertices, gt_faces
    )
    h = nominal_spacing(gv, gf, len(pts))
    out: dict[str, Any] = {"spacing": h, "measured_spacing": output_spacing(pts)}
    out.update(detail_error(pts, mv, mf, gv, gf, n_dense, seed=seed))
    out.update(edge_normal_error(mv, mf, gv, gf, h, n_samples=n_dense, seed=seed))
    dense, thin = thin_region(gv, gf, THIN_SPACINGS * h, n_dense, seed)
    out["thin_share"] = thin_share(pts, dense, thin)
    out["thin_share_input"] = (
        thin_share(frame.forward(as_points(input_points, "input_points")), dense, thin)
        if input_points is not None
        else float("nan")
    )
    out["thin_non_manifold_edges"] = thin_non_manifold_edges(mv, mf, dense, thin, h)
    return out
