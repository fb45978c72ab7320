"""Per-point attributes of the input carried onto the simplified points and mesh vertices.

Every output point takes the attributes (colour, intensity, classification and any other
scalar field) of its nearest input point, so that a class or a colour is always one that
exists in the input, never a blend. Each output point also gets an oriented unit normal:
the nearest input point's normal when the input has normals; otherwise the normal of the
surface the projection stage fitted at the point (pcsnet.project: a quadratic over a support
that grows with the noise), or where there is none, the normal of the plane fitted to its 16
nearest input points (PCA, which noise of a fraction of that support tilts); oriented
consistently by propagation
along a minimum spanning tree of the outputs' kNN graph (Hoppe et al. 1992), each
connected part turned to face away from the cloud's centre (or, for a flat tile, up along
its thinnest axis). The points themselves are never moved.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix, triu
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from pcsnet.errors import ParameterError
from pcsnet.native import fits_module
from pcsnet.neighbours import Grid, cell_points_for, spatial_order
from pcsnet.sampling import search_tree

ATTRIBUTE_MODES = ("keep", "drop")
NORMAL_NEIGHBOURS = 16  # input points in each output point's fitted plane
ORIENT_NEIGHBOURS = 8  # outputs linked to each other in the orientation graph
FLAT_RATIO = 0.1  # thinnest / widest spread below which a cloud is a flat tile (oriented up)
STATS_POINTS = 200_000  # points of the input the frame and the centre are taken on (at most)
_GRID_LEAST = 100_000  # outputs from which the grid search (in spatial order) finds the kNN
_NATIVE = fits_module("orient")


@dataclass
class Carried:
    """Attributes of a set of output points: normals (M, 3) float32 (unit, oriented), the
    scalar fields by name, each (M,) in the input's dtype, and how the normals were got."""

    normals: np.ndarray
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    # "input" (nearest input normal), "fitted" (the projection's fits) or "estimated" (PCA)
    normal_source: str = "input"

    def names(self) -> list[str]:
        """The attribute names with "normals" last, as listed to the user."""
        return [*self.attributes, "normals"]


class AttributeMap:
    """The input cloud's attributes, ready to be looked up at any output positions.

    source : (N, 3) float input points (the frame of the outputs).
    attributes : scalar fields by name, each (N,) numeric.
    normals : (N, 3) input normals, or None to estimate them.
    """

    def __init__(
        self,
        source: np.ndarray,
        attributes: Mapping[str, np.ndarray] | None = None,
        normals: np.ndarray | None = None,
    ) -> None:
        source = np.asarray(source, dtype=np.float64)
        if source.ndim != 2 or source.shape[1] != 3 or len(source) == 0:
            raise ParameterError(f"source must be a non-empty (N, 3) array, got {source.shape}")
        n = len(source)
        attrs = {k: np.asarray(v) for k, v in (attributes or {}).items()}
        for name, values in attrs.items():
            if values.shape != (n,):
                raise ParameterError(f"attribute {name!r} must be ({n},), got {values.shape}")
        if normals is not None and np.asarray(normals).shape != (n, 3):
            raise ParameterError(f"normals must be ({n}, 3), got {np.asarray(normals).shape}")
        self.attributes = attrs
        self.normals = None if normals is None else np.asarray(normals, dtype=np.float32)
        self.size = n
        # the frame and the orientation's centre are statistics of the bulk of the cloud,
        # taken on every k-th point of a large one (deterministic; at 10M points the full
        # median and covariance cost seconds and move nothing)
        sample = source[:: max(1, n // STATS_POINTS)]
        # lookups run in a frame set by the bulk of the cloud (median centre, 95th-percentile
        # extent), clipped so that squared distances stay finite at any input scale
        self.origin = np.median(sample, axis=0)
        with np.errstate(over="ignore", invalid="ignore"):
            radius = np.abs(sample - self.origin).max(axis=1)  # no squares: no overflow
        finite = radius[np.isfinite(radius)]
        extent = float(np.percentile(finite, 95)) if len(finite) else 1.0
        self.extent = extent if np.isfinite(extent) and extent > 0 else 1.0
        self._raw = source
        self._source: np.ndarray | None = None
        self._tree: cKDTree | None = None
        framed = self._frame(sample)
        bulk = framed[np.abs(framed).max(axis=1) <= 1.0]
        bulk = bulk if len(bulk) > 3 else framed
        self.centre = bulk.mean(axis=0)
        spread, axes = np.linalg.eigh(
            np.cov((bulk - self.centre).T) if len(bulk) > 3 else np.eye(3)
        )
        self.up = None
        if spread[-1] > 0 and np.sqrt(max(spread[0], 0) / spread[-1]) < FLAT_RATIO:
            up = axes[:, 0]
            self.up = up if up[np.argmax(np.abs(up))] > 0 else -up  # e.g. +z for a terrain tile

    @property
    def source(self) -> np.ndarray:
        """The input points in the lookup frame, ``(N, 3)``, made on first use."""
        if self._source is None:
            self._source = self._frame(self._raw)
        return self._source

    @property
    def tree(self) -> cKDTree:
        """Search tree of the input, built on first use (a run with fitted normals and no
        scalar fields needs none): :func:`pcsnet.sampling.search_tree`'s, quick to build and
        queried as fast as a median-split one."""
        if self._tree is None:
            self._tree = search_tree(self.source)
        return self._tree

    def _frame(self, points: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            return np.clip((points - self.origin) / self.extent, -1e100, 1e100)

    def at(
        self, points: np.ndarray, workers: int = -1, fitted: np.ndarray | None = None
    ) -> Carried:
        """Attributes at ``points : (M, 3)``: nearest input point's fields, oriented normals.
        ``fitted : (M, 3)``: unoriented normals of surfaces fitted at the points, used (and
        oriented) when the input has none."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ParameterError(f"points must be (M, 3), got {pts.shape}")
        if fitted is not None and np.shape(fitted) != pts.shape:
            raise ParameterError(f"fitted normals must be {pts.shape}, got {np.shape(fitted)}")
        pts = self._frame(pts)
        k = min(NORMAL_NEIGHBOURS, self.size)
        if self.normals is not None:
            nearest = self.tree.query(pts, k=1, workers=workers)[1]
            normals = _unit(self.normals[nearest].astype(np.float64))
            source = "input"
        elif fitted is not None:
            nearest = self.tree.query(pts, k=1, workers=workers)[1] if self.attributes else None
            normals = self._orient(pts, _unit(np.asarray(fitted, dtype=np.float64)), workers)
            source = "fitted"
        else:
            idx = self.tree.query(pts, k=k, workers=workers)[1].reshape(len(pts), k)
            nearest = idx[:, 0]
            normals = self._orient(pts, _pca_normals(self.source[idx]), workers)
            source = "estimated"
        attrs = {name: values[nearest] for name, values in self.attributes.items()}
        return Carried(normals.astype(np.float32), attrs, source)

    def _orient(self, pts: np.ndarray, normals: np.ndarray, workers: int) -> np.ndarray:
        """Consistent signs along the MST of the kNN graph; each part faces outwards/up."""
        m = len(pts)
        if m > 1:
            k = min(ORIENT_NEIGHBOURS + 1, m)
            idx = _neighbours(pts, k, workers)
            if _NATIVE is not None and m * (k - 1) < 2**32 - 1:  # Kruskal (orient.c)
                flip = np.empty(m, dtype=np.uint8)
                part = np.empty(m, dtype=np.int64)
                n_parts = _NATIVE.orient(m, k, idx, np.ascontiguousarray(normals), flip, part)
                normals[flip.view(bool)] *= -1.0
            else:
                normals, part, n_parts = _orient_scipy(normals, idx)
        else:
            part, n_parts = np.zeros(m, dtype=np.int64), 1
        # each connected part as a whole faces away from the centre (or up, for a tile)
        outward = pts - self.centre if self.up is None else np.broadcast_to(self.up, pts.shape)
        score = np.einsum("ij,ij->i", normals, outward)
        votes = np.bincount(part, weights=score, minlength=n_parts)
        return normals * np.where(votes[part] < 0, -1.0, 1.0)[:, None]


def _neighbours(pts: np.ndarray, k: int, workers: int) -> np.ndarray:
    """``(M, k)`` rows of the k points of ``pts`` nearest each (itself first), queried in
    the points' spatial order, where neighbouring queries walk the same cells (several times
    faster than the points' own order on large clouds)."""
    m = len(pts)
    idx = np.empty((m, k), dtype=np.int64)
    if m >= _GRID_LEAST:
        order = spatial_order(pts)
        grid = Grid(pts, cell_points_for(k))
        idx[order] = grid.query(pts[order], k=k, workers=workers)[1].reshape(-1, k)
        del grid
    else:
        search = search_tree(pts)
        leaf = search.indices
        idx[leaf] = search.query(pts[leaf], k=k, workers=workers)[1].reshape(-1, k)
    return idx


def _orient_scipy(normals: np.ndarray, idx: np.ndarray) -> tuple:
    """:meth:`AttributeMap._orient`'s signs through SciPy's MST and a walk of each part from
    its root, when the C build is missing: (normals flipped, part of each, parts)."""
    m, k = idx.shape
    rows = np.repeat(np.arange(m), k - 1)
    cols = idx[:, 1:].reshape(-1)
    # weight 1 - |cos|: the tree follows the smoothest changes of direction
    dots = np.abs((normals[idx[:, 1:]] * normals[:, None, :]).sum(axis=2)).reshape(-1)
    graph = coo_matrix((1.0 - dots + 1e-9, (rows, cols)), shape=(m, m)).tocsr()
    # the tree of the symmetric graph, each edge once (the upper triangle)
    tree = minimum_spanning_tree(triu(graph.maximum(graph.T), format="csr"))
    tree = tree + tree.T
    n_parts, part = connected_components(tree, directed=False)
    flip = np.zeros(m, dtype=bool)
    for root in np.unique(part, return_index=True)[1]:
        order, pred = breadth_first_order(tree, int(root), directed=False)
        flip[order] = _flips(normals, order, pred)
    normals[flip] = -normals[flip]
    return normals, part, n_parts


def _flips(normals: np.ndarray, order: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Which of the tree's nodes ``order`` (BFS order from its root, ``pred`` the parents)
    flip so that each agrees with its parent once the parent has flipped: a node flips when
    an odd number of the edges on its path to the root join disagreeing normals. The parity
    is summed by pointer jumping (each step doubles the path covered): log₂(depth) vector
    steps instead of a loop over the nodes. Returns ``(len(order),) bool``."""
    slot = np.empty(len(pred), dtype=np.int64)
    slot[order] = np.arange(len(order))
    up = slot[pred[order[1:]]]  # parent slot of each non-root node, in BFS order
    parent = np.concatenate([[0], up])
    dots = np.einsum("ij,ij->i", normals[order[1:]], normals[order[up]])
    odd = np.concatenate([[False], dots < 0])
    # jump[i]: the ancestor 2^s steps up (the root stays at itself); odd[i]: the parity of
    # the disagreeing edges between i and jump[i]
    jump = parent
    while (jump != 0).any():
        odd = odd ^ odd[jump]
        jump = jump[jump]
    return odd


def _pca_normals(neighbourhoods: np.ndarray) -> np.ndarray:
    """(M, k, 3) → (M, 3) unit normals: the smallest principal axis of each neighbourhood."""
    centred = neighbourhoods - neighbourhoods.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred)
    _, vectors = np.linalg.eigh(cov)
    return _unit(vectors[:, :, 0])


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def subset(carried: Carried, index: np.ndarray) -> Carried:
    """The carried values of the points at ``index`` (e.g. mesh vertex → output point)."""
    attrs = {k: v[index] for k, v in carried.attributes.items()}
    return Carried(carried.normals[index], attrs, carried.normal_source)


def select(carried: Carried, names: list[str]) -> tuple[np.ndarray | None, dict]:
    """(normals or None, attributes) restricted to ``names`` (what a format can hold)."""
    normals = carried.normals if "normals" in names else None
    return normals, {k: v for k, v in carried.attributes.items() if k in names}


def for_outputs(
    cloud_points: np.ndarray,
    attributes: Mapping[str, np.ndarray],
    normals: np.ndarray | None,
    points: np.ndarray,
    mesh_vertices: np.ndarray | None,
    mode: str,
    formats: list[tuple[str, bool]],
    fitted: np.ndarray | None = None,
) -> tuple[Carried | None, Carried | None, str]:
    """What the outputs of one run carry: (for the points, for the mesh vertices, the line
    naming what was kept and dropped). ``formats`` lists each output written as
    (extension, is_mesh); a field one of them cannot hold is listed as dropped. ``fitted``:
    the run's fitted normals at the points (:attr:`pcsnet.pipeline.Result.normals`).

    Mesh vertices take the values of their nearest output point (Co3Ne and ball pivoting
    keep the points as vertices, so these are the points' own values).
    """
    if mode not in ATTRIBUTE_MODES:
        raise ParameterError(f"attributes must be keep or drop, got {mode!r}")
    present = [*attributes, *(["normals"] if normals is not None else [])]
    if mode == "drop":
        return None, None, describe([], present, "attributes=drop")
    carried = AttributeMap(cloud_points, attributes, normals).at(points, fitted=fitted)
    on_mesh = None
    if mesh_vertices is not None:
        on_mesh = subset(carried, cKDTree(points).query(mesh_vertices, k=1, workers=-1)[1])
    return carried, on_mesh, carried_line(carried, formats)


def carried_line(carried: Carried, formats: list[tuple[str, bool]]) -> str:
    """The line naming which of ``carried``'s fields every output of ``formats`` ((extension,
    is_mesh) pairs) holds, and which none of them can."""
    from pcsnet.io import attribute_support

    names = carried.names()
    kept = [n for n in names if all(n in attribute_support(f, names, mesh=m) for f, m in formats)]
    dropped = [n for n in names if n not in kept]
    shown = [f"normals ({carried.normal_source})" if n == "normals" else n for n in kept]
    exts = ", ".join(sorted({f.lstrip(".") for f, m in formats}))
    return describe(shown, dropped, f"not held by {exts}")


def write_outputs(cloud, result, mode: str, out: Path, mesh_out: Path | None = None) -> str:
    """Write ``result``'s points to ``out`` (and its mesh to ``mesh_out``) with the
    attributes of ``cloud`` (a pcsnet.io.PointCloud) carried, or none when ``mode`` is
    "drop"; LAS/LAZ outputs start from the input's LAS header. Returns the line naming
    what was kept and dropped (also set as ``result.meta["attributes"]``)."""
    import time

    from pcsnet.io import write_mesh, write_points

    t = time.perf_counter()
    formats = [(Path(out).suffix.lower(), False)]
    formats += [(Path(mesh_out).suffix.lower(), True)] if mesh_out is not None else []
    on_points, on_mesh, line = for_outputs(
        cloud.points,
        cloud.attributes,
        cloud.normals,
        result.points,
        result.mesh_vertices if mesh_out is not None else None,
        mode,
        formats,
        result.normals,
    )
    result.timings["attributes"] = time.perf_counter() - t
    result.meta["attributes"] = line
    normals, attrs = select(on_points, on_points.names()) if on_points else (None, None)
    write_points(out, result.points, normals=normals, attributes=attrs, las_header=cloud.las_header)
    if mesh_out is not None:
        normals, attrs = select(on_mesh, on_mesh.names()) if on_mesh else (None, None)
        write_mesh(mesh_out, result.mesh_vertices, result.faces, normals=normals, attributes=attrs)
    return line


def describe(kept: list[str], dropped: list[str], why: str = "") -> str:
    """One line naming the attributes kept and dropped, e.g. for stderr or a header."""
    text = f"attributes kept: {', '.join(kept) or 'none'}; dropped: {', '.join(dropped) or 'none'}"
    return f"{text} ({why})" if why and dropped else text
