"""Surface reconstruction from a point cloud: Co3Ne (keeps the points), ball pivoting, Poisson.

``reconstruct`` is the one entry point. Every mesher is called with explicit parameters derived
from the measured mean nearest-neighbour spacing, and everything used is recorded in
``MeshResult.params``.

- ``"co3ne"``: Boltcheva & Lévy's restricted-Voronoi Co3Ne through our extension
  ``pcsnet._co3ne`` over the geogram wheel's static library. The triangles index the input
  points. When the extension is missing, ball pivoting runs instead and ``params`` says so.
- ``"bpa"``: open3d ball pivoting (also keeps the points), normals from a kNN PCA oriented
  along a minimum spanning tree (open3d's own orientation takes minutes on large clouds).
- ``"poisson"``: open3d screened Poisson, for comparison only: it makes new vertices and
  closes open surfaces, so optional density trimming is offered.

open3d and the extension are imported lazily: this module imports with NumPy/SciPy only.
"""

from __future__ import annotations

import ctypes
import importlib.util
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from pcsnet.errors import DependencyError, InputError, ParameterError
from pcsnet.neighbours import Grid
from pcsnet.options import MESHERS
from pcsnet.sampling import as_points, nearest_neighbour_spacing

METHODS = MESHERS

# Co3Ne radius in units of the mean NN spacing: 5x kept blue-noise samples watertight on real
# meshes; below ~2.5x random subsets fall apart (DESIGN.md, known facts).
CO3NE_RADIUS_FACTOR = 5.0
CO3NE_NB_NEIGHBORS = 30
# ball radii of the pivoting passes, in units of the mean NN spacing
BPA_RADIUS_FACTORS = (1.5, 2.5, 4.0)
NORMAL_NB_NEIGHBORS = 16
# a Co3Ne vertex closer than this (times the mean spacing) to an input point is that point
REMAP_TOLERANCE = 1e-6

_co3ne_module: ModuleType | None = None
_co3ne_error: str | None = None


@dataclass(frozen=True)
class MeshResult:
    """A reconstructed triangle mesh and how it was made.

    vertices : (V, 3) float64. For the point-keeping meshers (co3ne, bpa) the first N rows
    are the input points in input order, so ``faces`` index the input points; any vertex the
    mesher made that is not an input point is appended after them.
    faces : (F, 3) int64 indices into ``vertices``.
    method : the mesher that actually ran ("bpa" when "co3ne" was asked and unavailable).
    params : every parameter used, incl. ``radius`` (absolute), ``mean_spacing`` (measured),
    ``seed`` and method-specific counts; ``fallback_from``/``fallback_reason`` on a fallback.
    seconds : wall time of the reconstruction (spacing and remapping included).
    """

    vertices: np.ndarray
    faces: np.ndarray
    method: str
    params: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


def co3ne_available() -> bool:
    """Whether the native Co3Ne extension ``pcsnet._co3ne`` can be imported."""
    return _load_co3ne() is not None


def co3ne_unavailable_reason() -> str | None:
    """Why the extension could not be imported, or None when it can."""
    _load_co3ne()
    return _co3ne_error


def _load_co3ne() -> ModuleType | None:
    global _co3ne_module, _co3ne_error
    if _co3ne_module is not None or _co3ne_error is not None:
        return _co3ne_module
    try:
        from pcsnet import _co3ne
    except ImportError as first:
        # the extension's rpath may point at a build environment that is gone: preload the
        # TBB/OpenMP runtimes bundled with the installed geogram wheel and retry once
        if not _preload_geogram_runtimes():
            _co3ne_error = str(first)
            return None
        try:
            from pcsnet import _co3ne
        except ImportError as second:
            _co3ne_error = str(second)
            return None
    if not hasattr(_co3ne, "reconstruct"):
        # without the built module, the C++ source folder pcsnet/_co3ne/ imports as an empty
        # namespace package
        _co3ne_error = "pcsnet._co3ne is not built (pip install -e . with geogram installed)"
        return None
    _co3ne_module = _co3ne
    return _co3ne_module


def _preload_geogram_runtimes() -> bool:
    spec = importlib.util.find_spec("geogram")
    if spec is None or not spec.submodule_search_locations:
        return False
    libs = Path(next(iter(spec.submodule_search_locations))).parent / "geogram.libs"
    found = sorted(libs.glob("libtbb*.so*")) + sorted(libs.glob("libgomp*.so*"))
    for lib in found:
        try:
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
        except OSError:
            return False
    return bool(found)


def _import_open3d(method: str) -> ModuleType:
    try:
        import open3d
    except ImportError as err:
        raise DependencyError(
            f"method '{method}' needs open3d (pip install 'pcsnet[open3d]'): {err}"
        ) from err
    return open3d


def reconstruct(
    points: np.ndarray,
    method: str = "co3ne",
    *,
    radius: float | None = None,
    nb_neighbors: int | None = None,
    seed: int = 0,
    repair: bool = True,
    poisson_depth: int = 8,
    density_quantile: float = 0.0,
    manifold: bool = True,
) -> MeshResult:
    """Triangulate ``points : (N, 3)`` float (N >= 4, finite).

    method : "co3ne" (default; falls back to "bpa" without the extension), "bpa", "poisson".
    radius : absolute length. co3ne: the Co3Ne search radius (default 5 x mean NN spacing);
        bpa: the smallest ball radius, the others keep the ratios of ``BPA_RADIUS_FACTORS``
        (default 1.5 x spacing); poisson: unused.
    nb_neighbors : co3ne: neighbours for normals and candidate triangles (default 30);
        bpa/poisson: neighbours of the PCA normals (default 16). Clamped to N - 1.
    seed : recorded; all three meshers are deterministic for a given input and thread count.
    repair : co3ne only: geogram's repair (fills holes under 5% of the area and 500 edges,
        drops tiny components).
    poisson_depth, density_quantile : poisson only: octree depth, and the share of
        lowest-density vertices removed (0 keeps the closed surface Poisson makes).
    manifold : co3ne and bpa: the manifold repair (:func:`pcsnet.manifold.make_manifold`: no
        edge with more than two faces, the vertices where two sheets cross copied after the
        points, the small holes closed); its counts are ``params["manifold"]`` (False when
        off).
    """
    pts = as_points(points)
    if method not in METHODS:
        raise ParameterError(f"method must be one of {', '.join(METHODS)}, got '{method}'")
    if len(pts) < 4:
        raise InputError(f"need at least 4 points to mesh, got {len(pts)}")
    if not np.isfinite(pts).all():
        raise InputError("points must be finite (found NaN or inf)")
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise ParameterError(f"radius must be a positive length, got {radius}")
    if nb_neighbors is not None and nb_neighbors < 3:
        raise ParameterError(f"nb_neighbors must be >= 3, got {nb_neighbors}")
    if not 0.0 <= density_quantile < 1.0:
        raise ParameterError(f"density_quantile must be in [0, 1), got {density_quantile}")

    start = time.perf_counter()
    spacing = float(nearest_neighbour_spacing(pts).mean())
    if not spacing > 0:
        raise InputError("all points coincide: the mean nearest-neighbour spacing is 0")
    params: dict[str, Any] = {"n_points": len(pts), "mean_spacing": spacing, "seed": int(seed)}

    used = method
    if method == "co3ne":
        module = _load_co3ne()
        if module is None:
            used = "bpa"
            params["fallback_from"] = "co3ne"
            params["fallback_reason"] = f"pcsnet._co3ne unavailable: {_co3ne_error}"
            # the Co3Ne radius is a different quantity from a ball radius
            params["ignored_co3ne_radius"] = radius
            radius = None
        else:
            vertices, faces = _run_co3ne(module, pts, spacing, radius, nb_neighbors, repair, params)
    if used == "bpa":
        vertices, faces = _run_bpa(pts, spacing, radius, nb_neighbors, params)
    elif used == "poisson":
        vertices, faces = _run_poisson(
            pts, spacing, nb_neighbors, poisson_depth, density_quantile, params
        )
    if used in ("co3ne", "bpa"):
        params["manifold"] = False
        if manifold:
            from pcsnet.manifold import make_manifold

            vertices, faces, params["manifold"] = make_manifold(vertices, faces)
    seconds = time.perf_counter() - start
    params["seconds"] = seconds
    return MeshResult(vertices=vertices, faces=faces, method=used, params=params, seconds=seconds)


def _run_co3ne(
    module: ModuleType,
    pts: np.ndarray,
    spacing: float,
    radius: float | None,
    nb_neighbors: int | None,
    repair: bool,
    params: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray]:
    k = min(nb_neighbors or CO3NE_NB_NEIGHBORS, 100, len(pts) - 1)
    r = float(radius) if radius is not None else CO3NE_RADIUS_FACTOR * spacing
    native = {
        "nb_neighbors": k,
        "nb_iterations": 0,  # no smoothing: the points are kept where they are
        "repair": bool(repair),
        "max_n_angle": 60.0,
        "max_hole_area": 5.0,
        "max_hole_edges": 500,
        "min_comp_area": 0.01,
        "min_comp_facets": 10,
        "t12": True,
        "strict": False,
        "threads": 0,
    }
    rec_vertices, rec_faces = module.reconstruct(pts, r, **native)
    vertices, faces, counts = map_to_input(pts, rec_vertices, rec_faces, REMAP_TOLERANCE * spacing)
    params.update(
        radius=r,
        radius_factor=r / spacing,
        **native,
        max_hole_area_unit="% of total area",
        min_comp_area_unit="% of total area",
        remap_tolerance=REMAP_TOLERANCE * spacing,
        **counts,
    )
    return vertices, faces


def map_to_input(
    points: np.ndarray, rec_vertices: np.ndarray, rec_faces: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Re-index a mesh made from ``points : (N, 3)`` so its faces index the input points.

    rec_vertices : (V, 3) float, rec_faces : (F, 3) int. A mesher may reorder, merge or
    duplicate vertices; each vertex within ``tol`` of an input point becomes that point, the
    others are appended after the N input points. Faces that collapse (a repeated index once
    duplicates are merged back) are dropped. Returns ``vertices : (N + new, 3) float64``,
    ``faces : (F', 3) int64`` and the counts ``n_remapped``, ``n_new_vertices``,
    ``n_dropped_faces``, ``n_unused_points``.
    """
    pts = as_points(points)
    rv = as_points(rec_vertices, "rec_vertices")
    rf = np.asarray(rec_faces, dtype=np.int64).reshape(-1, 3)
    if len(rv):
        dist, nearest = Grid(pts).query(rv, k=1, workers=-1)
        hit = dist <= tol
    else:
        nearest = np.zeros(0, dtype=np.int64)
        hit = np.zeros(0, dtype=bool)
    new_index = np.empty(len(rv), dtype=np.int64)
    new_index[hit] = nearest[hit]
    n_new = int((~hit).sum())
    new_index[~hit] = len(pts) + np.arange(n_new)
    vertices = np.concatenate([pts, rv[~hit]], axis=0)
    faces = new_index[rf] if len(rf) else np.zeros((0, 3), dtype=np.int64)
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    faces = np.ascontiguousarray(faces[ok])
    used = np.zeros(len(pts), dtype=bool)
    used[faces[faces < len(pts)]] = True
    counts = {
        "n_remapped": int(hit.sum()),
        "n_new_vertices": n_new,
        "n_dropped_faces": int((~ok).sum()),
        "n_unused_points": int((~used).sum()),
    }
    return vertices, faces, counts


def estimate_normals(points: np.ndarray, nb_neighbors: int = NORMAL_NB_NEIGHBORS) -> np.ndarray:
    """Unit normals ``(N, 3) float64`` of ``points : (N, 3)``, consistently oriented.

    Each normal is the least-variance axis of its ``nb_neighbors`` nearest points (PCA). Signs
    are propagated along a minimum spanning tree of the kNN graph weighted by
    ``1 - |n_i . n_j|`` (Hoppe et al. 1992); in each connected part the point farthest from
    the centroid is made to face outward. O(N k log N), no Python loop over points.
    """
    pts = as_points(points)
    n = len(pts)
    k = int(min(max(nb_neighbors, 3), n))
    _, idx = cKDTree(pts).query(pts, k=k, workers=-1)
    nbrs = pts[idx]
    centered = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = centered.transpose(0, 2, 1) @ centered
    normals = np.linalg.eigh(cov)[1][:, :, 0]  # eigenvalues ascend: column 0 is the normal

    rows = np.repeat(np.arange(n), k - 1)
    cols = idx[:, 1:].ravel()
    dots = np.abs((normals[rows] * normals[cols]).sum(axis=1))
    weight = 1.0 - dots + 1e-9  # zero weights would read as missing edges
    graph = coo_matrix((weight, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    tree = minimum_spanning_tree(graph)
    tree = tree + tree.T
    n_parts, labels = connected_components(tree, directed=False)

    # root of each part: its point farthest from the cloud centroid, facing outward
    centroid = pts.mean(axis=0)
    far = ((pts - centroid) ** 2).sum(axis=1)
    order = np.lexsort((-far, labels))
    first = np.searchsorted(labels[order], np.arange(n_parts))
    roots = order[first]
    parent = _tree_parents(tree, roots, n)

    rel = np.where((normals * normals[parent]).sum(axis=1) < 0, -1.0, 1.0)
    rel[roots] = 1.0
    # pointer jumping: acc[i] is the product of rel from i up to (excluding) up[i]; after
    # ~log2(depth) rounds every up[i] is a root and acc[i] the flip relative to it
    acc, up = rel, parent
    while not np.array_equal(up[up], up):
        acc, up = acc * acc[up], up[up]
    root_sign = np.ones(n)
    outward = ((pts[roots] - centroid) * normals[roots]).sum(axis=1)
    root_sign[roots] = np.where(outward < 0, -1.0, 1.0)
    return normals * (acc * root_sign[up])[:, None]


def _tree_parents(tree, roots: np.ndarray, n: int) -> np.ndarray:
    """Parent ``(n,) int64`` of each vertex of a spanning forest, roots their own parent: one
    breadth-first pass from a virtual vertex joined to every root."""
    m = len(roots)
    links = coo_matrix((np.ones(m), (np.full(m, n), roots)), shape=(n + 1, n + 1))
    forest = coo_matrix(tree, shape=(n, n))
    joined = coo_matrix(
        (
            np.concatenate([forest.data, links.data]),
            (np.concatenate([forest.row, links.row]), np.concatenate([forest.col, links.col])),
        ),
        shape=(n + 1, n + 1),
    ).tocsr()
    _, pred = breadth_first_order(joined, n, directed=False, return_predecessors=True)
    parent = pred[:n].astype(np.int64)
    parent[roots] = roots
    return parent


def _point_cloud(o3d: ModuleType, pts: np.ndarray, normals: np.ndarray):
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts)
    pcd.normals = o3d.utility.Vector3dVector(normals)
    return pcd


def _run_bpa(
    pts: np.ndarray,
    spacing: float,
    radius: float | None,
    nb_neighbors: int | None,
    params: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray]:
    o3d = _import_open3d("bpa")
    k = min(nb_neighbors or NORMAL_NB_NEIGHBORS, len(pts))
    base = float(radius) if radius is not None else BPA_RADIUS_FACTORS[0] * spacing
    radii = [base * f / BPA_RADIUS_FACTORS[0] for f in BPA_RADIUS_FACTORS]
    pcd = _point_cloud(o3d, pts, estimate_normals(pts, k))
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pcd, o3d.utility.DoubleVector(radii)
    )
    rec_vertices = np.asarray(mesh.vertices, dtype=np.float64)
    rec_faces = np.asarray(mesh.triangles, dtype=np.int64)
    vertices, faces, counts = map_to_input(pts, rec_vertices, rec_faces, REMAP_TOLERANCE * spacing)
    params.update(
        radius=radii[0],
        radii=radii,
        radius_factors=[r / spacing for r in radii],
        nb_neighbors=k,
        normal_orientation="mst",
        remap_tolerance=REMAP_TOLERANCE * spacing,
        **counts,
    )
    return vertices, faces


def _run_poisson(
    pts: np.ndarray,
    spacing: float,
    nb_neighbors: int | None,
    depth: int,
    density_quantile: float,
    params: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray]:
    o3d = _import_open3d("poisson")
    if not 1 <= depth <= 14:
        raise ParameterError(f"poisson_depth must be in [1, 14], got {depth}")
    k = min(nb_neighbors or NORMAL_NB_NEIGHBORS, len(pts))
    pcd = _point_cloud(o3d, pts, estimate_normals(pts, k))
    scale, linear_fit = 1.1, False
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=depth, width=0, scale=scale, linear_fit=linear_fit, n_threads=1
    )
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    density = np.asarray(densities, dtype=np.float64)
    n_trimmed = 0
    if density_quantile > 0 and len(vertices):
        keep = density >= np.quantile(density, density_quantile)
        n_trimmed = int((~keep).sum())
        faces = faces[keep[faces].all(axis=1)]
        new_index = np.cumsum(keep) - 1
        vertices = vertices[keep]
        faces = new_index[faces]
    params.update(
        radius=None,
        nb_neighbors=k,
        normal_orientation="mst",
        depth=depth,
        scale=scale,
        linear_fit=linear_fit,
        n_threads=1,
        density_quantile=density_quantile,
        n_trimmed_vertices=n_trimmed,
    )
    return np.ascontiguousarray(vertices), np.ascontiguousarray(faces, dtype=np.int64)
