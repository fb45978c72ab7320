"""Tiled simplification of one cloud too large for one process: spatial tiles with an
overlap margin, each tile a task, read from the file by range, stitched to exactly M points.

1. Sample: every chunk of the file (a range of point indices) gives its bounds and a random
   sample of its points (``SAMPLE_POINTS`` in all).
2. Plan: a k-d tree of ``ceil(N / tile_points)`` leaves on the sample, each cut across the
   widest axis at the quantile that shares the sample evenly; the tiles' cores tile space
   (half-open boxes, the outer faces at infinity), each has a margin of ``MARGIN_SPACINGS``
   output spacings (the spacing M points would have, from the sample's own spacing).
3. Partition: every chunk hands each tile the points in its core-plus-margin box and counts
   the points in each core; M is shared among the tiles in proportion to their core counts
   (largest remainders), so the shares add up to M exactly.
4. Tiles: each tile runs :func:`pcsnet.pipeline.simplify` on its core plus margin with the
   target scaled to that larger set, keeps the outputs inside its core, and then reaches its
   share exactly: the most crowded are removed by weighted sample elimination, or the input
   core points farthest from every output (margin outputs included) are added.
5. Stitch: the tiles' points, in tile order (cores are disjoint: no point is kept twice),
   then :func:`mend_seams`: two independent samplings cut at a face leave pairs closer than
   anywhere inside a tile; one of each such pair is replaced by the input point near the
   faces farthest from every output, which keeps the count.
6. Attributes: the input's fields (colour, intensity, classification, any other) travel
   with the points through the partition, in their stored types (record arrays no larger
   than the file's own records), and each output takes those of its nearest input point in
   its tile, as in one process. Where the input has no normals, each tile's
   outputs carry the normal of the surface the projection fitted at them (PCA of 16 input
   points for the points a tile or the seam repair adds from the input), oriented over the
   whole stitched output as the single-process path orients them.

No task holds the whole cloud: chunks are read by range (NPY and binary PLY by memory map,
LAS/LAZ by laspy's seek), and each tile task holds only its own core and margin. With Ray
(``ray`` given) chunks and tiles are Ray tasks and the pieces travel through Ray's object
store; without it the same functions run one after another in this process (the reference
twin: the result is the same for the same seed).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.attributes import describe
from pcsnet.errors import InputError
from pcsnet.pipeline import MIN_POINTS, SimplifyParams
from pcsnet.sampling import (
    FILL_POOL,
    column_max,
    column_min,
    eliminate,
    farthest_point_sampling,
    greedy_fill,
    search_tree,
)

CHUNK_POINTS = 1_000_000  # points read by one range read
SAMPLE_POINTS = 200_000  # sample of the whole cloud that places the tile boundaries
TILE_POINTS = 1_000_000  # core points of a tile (about): a tile task peaks under 1 GB
MARGIN_SPACINGS = 4.0  # margin around each tile's core, in output spacings
# seams: outputs of two tiles closer than SEAM_CLOSE output spacings are a pair that two
# independent samplings put on both sides of a face; one goes, and as many input points
# within SEAM_POOL spacings of the faces, each the farthest from all outputs, come in
SEAM_CLOSE = 0.8
SEAM_POOL = 2.0
RANGE_FORMATS = (".npy", ".ply", ".las", ".laz")


# --------------------------------------------------------------------------- range reads


class RangeSource:
    """Points of a file read by index range: ``n`` points, ``read(start, stop) -> (k, 3)
    float64`` (the file's frame). Opened anew in each task (only the path travels)."""

    n: int

    def read(self, start: int, stop: int) -> np.ndarray:
        raise NotImplementedError

    def fields(self, start: int, stop: int) -> list[str]:
        """Names of the per-point fields besides x, y, z that the points of the range use
        (a field the format has and every one of them leaves at zero does not count;
        normals count as "normals"), as the whole-file reader names them."""
        return []

    def read_fields(self, start: int, stop: int) -> tuple[np.ndarray, list[str]]:
        """:meth:`read` and :meth:`fields` of one range."""
        return self.read(start, stop), self.fields(start, stop)

    def table(self, start: int, stop: int, names: list[str]) -> np.ndarray:
        """The range's points as a record array ``(k,)``: fields x, y, z (float64), then
        ``names`` in their stored types (booleans as uint8), so that what travels to the
        tiles is no larger than the file's own records."""
        if names:
            raise InputError(f"this format has no fields {names}")
        return _records(self.read(start, stop), {})

    def las_header(self) -> bytes | None:
        """For LAS/LAZ, the header an output of this file is written from
        (:attr:`pcsnet.io.PointCloud.las_header`); None otherwise."""
        return None


class _NpySource(RangeSource):
    def __init__(self, path: Path) -> None:
        try:
            self.array = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as err:
            raise InputError(f"{path.name}: not a valid .npy file ({err})") from err
        a = self.array
        if a.ndim != 2 or a.shape[1] < 3 or a.dtype.kind not in "iuf":
            raise InputError(f"{path.name}: expected a numeric (N, 3) array, got {a.shape}")
        self.n = int(a.shape[0])

    def read(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self.array[start:stop, :3], dtype=np.float64)

    def fields(self, start: int, stop: int) -> list[str]:
        return []  # the whole-file reader takes the first three columns only


class _PlySource(RangeSource):
    def __init__(self, path: Path) -> None:
        from pcsnet.io._common import _HEADER_LIMIT
        from pcsnet.io._ply import _ply_header

        with open(path, "rb") as fh:
            head = fh.read(_HEADER_LIMIT)
        try:
            endian, elements, offset = _ply_header(head)
        except InputError as err:
            raise InputError(f"{path.name}: {err}") from err
        if endian == "":
            raise InputError(f"{path.name}: ascii PLY cannot be read by range; use binary PLY")
        for element in elements:  # the vertices start after the elements before them
            if element.name != "vertex" and any(p.count_code for p in element.props):
                raise InputError(f"{path.name}: PLY list elements before the vertices")
            if element.name != "vertex":
                offset += element.count * _ply_dtype(element, endian).itemsize
                continue
            if any(p.count_code for p in element.props):
                raise InputError(f"{path.name}: PLY vertex has a list property")
            dtype = _ply_dtype(element, endian)
            if not {"x", "y", "z"} <= set(dtype.names or ()):
                raise InputError(f"{path.name}: PLY vertex has no x, y, z")
            if path.stat().st_size < offset + element.count * dtype.itemsize:
                raise InputError(f"{path.name}: truncated PLY body")
            self.records = np.memmap(path, dtype, "r", offset=offset, shape=(element.count,))
            self.n = int(element.count)
            return
        raise InputError(f"{path.name}: PLY file has no 'vertex' element")

    def read(self, start: int, stop: int) -> np.ndarray:
        rec = self.records[start:stop]
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)

    def fields(self, start: int, stop: int) -> list[str]:
        rec = self.records[start:stop]
        return _used(rec.dtype.names or (), lambda name: rec[name])

    def table(self, start: int, stop: int, names: list[str]) -> np.ndarray:
        rec = self.records[start:stop]
        return _records(self.read(start, stop), {n: rec[n] for n in names})


def _ply_dtype(element, endian: str) -> np.dtype:
    return np.dtype([(p.name, endian + p.code) for p in element.props])


class _LasSource(RangeSource):
    def __init__(self, path: Path) -> None:
        from pcsnet.io._las import _laspy

        self.laspy, self.path = _laspy(), path
        with self.laspy.open(path) as reader:
            self.n = int(reader.header.point_count)

    def read(self, start: int, stop: int) -> np.ndarray:
        return self._xyz(self._records(start, stop))

    def fields(self, start: int, stop: int) -> list[str]:
        return self._used(self._records(start, stop))

    def read_fields(self, start: int, stop: int) -> tuple[np.ndarray, list[str]]:
        pts = self._records(start, stop)  # one decoding of the range for both
        return self._xyz(pts), self._used(pts)

    def table(self, start: int, stop: int, names: list[str]) -> np.ndarray:
        pts = self._records(start, stop)
        return _records(self._xyz(pts), {n: np.asarray(pts[n]) for n in names})

    def las_header(self) -> bytes | None:
        from pcsnet.io._las import _template

        with self.laspy.open(self.path) as reader:
            header = self.laspy.LasData(reader.header)
            evlrs = reader.evlrs
        if evlrs:
            header.evlrs = evlrs
        return _template(self.laspy, header)

    @staticmethod
    def _xyz(pts) -> np.ndarray:
        return np.stack([pts.x, pts.y, pts.z], axis=1).astype(np.float64)

    @staticmethod
    def _used(pts) -> list[str]:
        return _used(pts.point_format.dimension_names, lambda name: np.asarray(pts[name]))

    def _records(self, start: int, stop: int):
        with self.laspy.open(self.path) as reader:
            reader.seek(start)
            return reader.read_points(stop - start)


def _records(xyz: np.ndarray, fields: dict[str, np.ndarray]) -> np.ndarray:
    """A record array of ``xyz : (k, 3)`` as x, y, z float64 and ``fields`` in their own
    types (booleans as uint8)."""
    types = {n: np.uint8 if v.dtype.kind == "b" else v.dtype for n, v in fields.items()}
    out = np.empty(len(xyz), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), *types.items()])
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    for n, v in fields.items():
        out[n] = v
    return out


def _xyz(table: np.ndarray) -> np.ndarray:
    """``(k, 3) float64`` of a record array of :func:`_records`."""
    return np.stack([table["x"], table["y"], table["z"]], axis=1)


def _take(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The rows of ``table``'s fields after x, y, z, as a record array of those fields."""
    names = list(table.dtype.names[3:])
    out = np.empty(len(rows), dtype=[(n, table.dtype[n]) for n in names])
    for n in names:
        out[n] = table[n][rows]
    return out


_XYZ = {"x", "y", "z", "X", "Y", "Z"}
_NORMAL_FIELDS = {"nx", "ny", "nz"}


def _used(names, values) -> list[str]:
    """Of the field ``names`` besides x, y, z, those whose ``values(name)`` are 1-D numbers
    not all zero; "nx", "ny", "nz" together are "normals"."""
    used = []
    for name in names:
        if name in _XYZ:
            continue
        v = values(name)
        if v.ndim == 1 and v.dtype.kind in "biuf" and v.size and v.any():
            used.append(name)
    if _NORMAL_FIELDS <= set(used):
        used = [n for n in used if n not in _NORMAL_FIELDS] + ["normals"]
    return used


def open_source(path: str | Path) -> RangeSource:
    """A :class:`RangeSource` for .npy, binary .ply, .las or .laz; InputError otherwise."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".npy":
        return _NpySource(path)
    if ext == ".ply":
        return _PlySource(path)
    if ext in (".las", ".laz"):
        return _LasSource(path)
    raise InputError(f"{path.name}: the tiled path reads {', '.join(RANGE_FORMATS)}")


def count_points(path: str | Path) -> int | None:
    """Points the file's header declares, or None when its format has no range reader
    (or the header does not parse: the whole-file reader then says why)."""
    try:
        return open_source(path).n
    except Exception:
        return None


def _finite(points: np.ndarray) -> np.ndarray:
    return points[np.isfinite(points).all(axis=1)]


# --------------------------------------------------------------------------- planning


@dataclass
class TilePlan:
    """Tile cores ``lo, hi : (T, 3)`` (half-open, outer faces at ±inf) and the margin."""

    lo: np.ndarray
    hi: np.ndarray
    margin: float

    def __len__(self) -> int:
        return len(self.lo)

    def to_json(self) -> dict[str, Any]:
        """The plan as JSON values (an infinite face as None)."""

        def faces(a: np.ndarray) -> list[list[float | None]]:
            return [[float(v) if np.isfinite(v) else None for v in row] for row in a]

        return {"lo": faces(self.lo), "hi": faces(self.hi), "margin": self.margin}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TilePlan:
        def faces(rows, inf: float) -> np.ndarray:
            return np.array([[inf if v is None else v for v in row] for row in rows], float)

        return cls(faces(data["lo"], -np.inf), faces(data["hi"], np.inf), float(data["margin"]))


def plan_tiles(sample: np.ndarray, n_tiles: int, spacing: float) -> TilePlan:
    """Cut space into ``n_tiles`` boxes holding equal shares of ``sample : (S, 3)``: a box
    that is to hold k tiles is cut across the axis where its points spread widest, at the
    quantile that leaves floor(k/2) tiles' worth on the low side, and each side is cut again
    (a k-d tree with k leaves). Margin: MARGIN_SPACINGS·``spacing``."""
    if n_tiles < 1:
        raise ValueError(f"n_tiles must be at least 1, got {n_tiles}")
    leaves: list[tuple[np.ndarray, np.ndarray]] = []

    def cut(lo: np.ndarray, hi: np.ndarray, pts: np.ndarray, k: int) -> None:
        if k == 1 or len(pts) < 2:
            leaves.append((lo, hi))
            return
        axis = int(np.argmax(column_max(pts) - column_min(pts)))
        order = np.argsort(pts[:, axis], kind="stable")
        split = len(pts) * (k // 2) // k
        at = float(pts[order[split], axis])
        low = pts[:, axis] < at
        if low.all() or not low.any():  # all on one value: no cut separates them
            leaves.append((lo, hi))
            return
        hi_low, lo_high = hi.copy(), lo.copy()
        hi_low[axis] = lo_high[axis] = at
        cut(lo, hi_low, pts[low], k // 2)
        cut(lo_high, hi, pts[~low], k - k // 2)

    cut(np.full(3, -np.inf), np.full(3, np.inf), np.asarray(sample, dtype=np.float64), n_tiles)
    lo = np.stack([b[0] for b in leaves])
    hi = np.stack([b[1] for b in leaves])
    return TilePlan(lo, hi, MARGIN_SPACINGS * spacing)


def inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, pad: float = 0.0) -> np.ndarray:
    """Mask of ``points : (N, 3)`` in the half-open box [lo - pad, hi + pad)."""
    return ((points >= lo - pad) & (points < hi + pad)).all(axis=1)


def distance_to_seams(points: np.ndarray, plan: TilePlan) -> np.ndarray:
    """Distance ``(N,)`` of each of ``points : (N, 3)`` to the nearest inner face of the tile
    whose core holds it (inf for a single tile)."""
    owner = core_tiles(points, plan.lo, plan.hi)
    gaps = np.concatenate([points - plan.lo[owner], plan.hi[owner] - points], axis=1)
    return gaps.min(axis=1)  # inf at outer faces


def seam_spacing_ratio(points: np.ndarray, plan: TilePlan) -> float:
    """Mean nearest-neighbour spacing of the ``points : (M, 3)`` within one median spacing of
    an inner tile face over that of the points farther than three median spacings from every
    face (1 when a seam is as even as a tile's inside; NaN when either set is empty)."""
    d = cKDTree(points).query(points, k=2, workers=-1)[0][:, 1]
    s = float(np.median(d))
    dist = distance_to_seams(points, plan)
    border, interior = d[dist < s], d[dist > 3 * s]
    if len(border) == 0 or len(interior) == 0:
        return float("nan")
    return float(border.mean() / interior.mean())


def apportion(counts: np.ndarray, m: int) -> np.ndarray:
    """Integer shares ``(T,)`` of m proportional to ``counts`` (largest remainders; ties
    by index), each at most its count; they add up to m."""
    counts = np.asarray(counts, dtype=np.int64)
    if m > counts.sum():
        raise ValueError(f"cannot take {m} points from {counts.sum()}")
    exact = m * counts / max(1, counts.sum())
    share = np.minimum(np.floor(exact).astype(np.int64), counts)
    order = np.lexsort((np.arange(len(counts)), -(exact - share)))
    while share.sum() < m:
        for t in order:
            if share.sum() == m:
                break
            if share[t] < counts[t]:
                share[t] += 1
    return share


# --------------------------------------------------------------------------- tasks


def _sample_chunk(path: str, start: int, stop: int, k: int, seed: int):
    """Bounds ``(lo, hi)`` of a chunk's finite points, ``k`` of them at random and the names
    of the fields besides x, y, z its points use."""
    pts, used = open_source(path).read_fields(start, stop)
    pts = _finite(pts)
    if len(pts) == 0:
        return np.full(3, np.inf), np.full(3, -np.inf), pts, used
    rng = np.random.default_rng([seed, start])
    pick = rng.choice(len(pts), min(k, len(pts)), replace=False)
    return column_min(pts), column_max(pts), pts[np.sort(pick)], used


GRID_CELLS = 16_000_000  # largest cell grid over the tiles' cut planes core_tiles builds


def core_tiles(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Index ``(N,)`` of the tile whose core [lo, hi) holds each of ``points : (N, 3)``; the
    cores must tile space (a :class:`TilePlan`'s do). The distinct finite faces along each
    axis cut space into a grid whose every cell lies in one core; a point's cell comes from
    a binary search per axis, so the cost is N log T, not N · T. A grid of more than
    ``GRID_CELLS`` cells falls back to testing each core."""
    edges = [np.unique(np.concatenate([lo[:, a], hi[:, a]])) for a in range(3)]
    edges = [e[np.isfinite(e)] for e in edges]
    shape = tuple(len(e) + 1 for e in edges)
    if math.prod(shape) > GRID_CELLS:
        owner = np.full(len(points), -1, dtype=np.int64)
        for t in range(len(lo)):
            owner[inside(points, lo[t], hi[t])] = t
        return owner
    grid = np.full(shape, -1, dtype=np.int64)
    for t in range(len(lo)):
        # cells along an axis: from the first edge above lo to the last edge below hi
        span = [
            slice(
                int(np.searchsorted(edges[a], lo[t, a], side="right")),
                int(np.searchsorted(edges[a], hi[t, a], side="left")) + 1,
            )
            for a in range(3)
        ]
        grid[tuple(span)] = t
    cell = [np.searchsorted(edges[a], points[:, a], side="right") for a in range(3)]
    return grid[cell[0], cell[1], cell[2]]


def partition(
    points: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    margin: float,
    values: np.ndarray | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """The points ``(N, 3)`` in each tile's core-plus-margin box [lo − margin, hi + margin)
    (T arrays, in the points' order; with ``values : (N, C)``, their rows of it instead) and
    the count of points in each core ``(T,)``. A point can only be in the padded box of a
    tile that meets the core holding it, so each tile tests the points of those cores only."""
    values = points if values is None else values
    owner = core_tiles(points, lo, hi)
    counts = np.bincount(owner, minlength=len(lo))
    order = np.argsort(owner, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    # meets[t, n]: the core of n meets the padded box of t
    meets = ((lo[None] <= hi[:, None] + margin) & (lo[:, None] - margin <= hi[None])).all(axis=2)
    pieces = []
    for t in range(len(lo)):
        near = np.flatnonzero(meets[t])
        rows = np.concatenate([order[starts[n] : starts[n + 1]] for n in near])
        rows = np.sort(rows[inside(points[rows], lo[t], hi[t], margin)])
        pieces.append(values[rows])
    return pieces, counts


def _partition_chunk(
    path: str, start: int, stop: int, lo, hi, margin: float, names: tuple[str, ...] = ()
):
    """The chunk's points in each tile's core-plus-margin box (T arrays of x y z and the
    fields ``names``, :meth:`RangeSource.table`), then its core counts ``(T,)``: T + 1
    values."""
    table = open_source(path).table(start, stop, list(names))
    xyz = _xyz(table)
    finite = np.isfinite(xyz).all(axis=1)
    pieces, counts = partition(xyz[finite], lo, hi, margin, table[finite])
    return (*pieces, counts)


def _simplify_tile(
    lo, hi, share: int, record: dict[str, Any], spacing: float, pool_cap: int, *pieces
):
    """``share`` points ``(share, 3)`` float64 inside the core [lo, hi) of a tile whose
    core-plus-margin points are the concatenated ``pieces`` and their unoriented unit
    normals ``(share, 3)``, its core input points within SEAM_POOL·``spacing`` of the inner
    faces (at most ``pool_cap`` of them, for the seam repair) and theirs (PCA within the
    pool), the median nearest-neighbour spacing of its outputs, the task's peak RSS (MiB),
    and the fields (the pieces' columns after x y z) of the outputs (their nearest input
    point's) and of the pool points."""
    table = np.concatenate(pieces) if pieces else _records(np.empty((0, 3)), {})
    kept, normals, pts, core_pts, seed = _tile_points(lo, hi, share, record, _xyz(table))
    core_rows = np.flatnonzero(inside(pts, lo, hi))
    near = _face_distance(core_pts, lo, hi) < SEAM_POOL * spacing
    pool, pool_rows = core_pts[near], core_rows[near]
    if len(pool) > pool_cap:
        pick = np.sort(np.random.default_rng(seed).choice(len(pool), pool_cap, False))
        pool, pool_rows = pool[pick], pool_rows[pick]
    pool_fields = _take(table, pool_rows)
    nearest = np.zeros(len(kept), dtype=np.int64)  # no fields: no rows need looking up
    if len(table.dtype.names) > 3 and len(kept):  # each output takes its nearest input's
        nearest = search_tree(pts).query(kept, k=1, workers=1)[1]
    fields = _take(table, nearest)
    gap = np.median(cKDTree(kept).query(kept, k=2)[0][:, 1]) if len(kept) > 1 else np.nan
    # the pool's normals from the pool itself (a slab of input points along the faces): no
    # search tree of the whole tile for the few that the seam repair takes in
    pool_normals = _plane_normals(pool, pool)
    rss = peak_rss_mb()
    return kept, normals, pool, pool_normals, float(gap), rss, fields, pool_fields


def _plane_normals(cloud: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Unoriented unit normals ``(len(at), 3)``: the least axis of the
    ``NORMAL_NEIGHBOURS`` points of ``cloud`` nearest each row of ``at`` (PCA)."""
    from pcsnet.attributes import NORMAL_NEIGHBOURS, _pca_normals

    if len(at) == 0:
        return np.empty((0, 3))
    k = min(NORMAL_NEIGHBOURS, len(cloud))
    if k < 3:
        return np.tile([0.0, 0.0, 1.0], (len(at), 1))
    idx = cKDTree(cloud).query(at, k=k, workers=1)[1].reshape(len(at), k)
    return _pca_normals(cloud[idx])


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MiB (Linux ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _face_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` of points inside the box [lo, hi) to its nearest finite face."""
    if len(points) == 0:
        return np.empty(0)
    return np.concatenate([points - lo, hi - points], axis=1).min(axis=1)


def _tile_points(lo, hi, share: int, record: dict[str, Any], pts: np.ndarray):
    """The tile's ``share`` output points and their unoriented normals (the projection's
    fits at them, or PCA of the tile's input points where there are none: points added from
    the input, runs without the projection), the tile's points, its core points and the
    seed."""
    from pcsnet.pipeline import simplify

    core = inside(pts, lo, hi)
    core_pts = pts[core]
    seed = int(record.get("seed", 0))
    if share == 0:
        return np.empty((0, 3)), np.empty((0, 3)), pts, core_pts, seed
    wanted = int(round(share * len(pts) / max(1, len(core_pts))))
    wanted = min(wanted, len(pts) - 1)
    if wanted < 16 or len(pts) < 2 * MIN_POINTS:  # too few for patches: FPS of the core
        kept = core_pts[np.sort(farthest_point_sampling(core_pts, share, seed))]
        return kept, _plane_normals(pts, kept), pts, core_pts, seed
    fields = SimplifyParams.__dataclass_fields__
    params = SimplifyParams(**{k: v for k, v in record.items() if k in fields})
    params.points, params.ratio, params.mesh = wanted, None, False
    result = simplify(pts, params)
    out = result.points
    fitted = result.normals if result.normals is not None else _plane_normals(pts, out)
    own = inside(out, lo, hi)
    kept, normals = out[own], fitted[own]
    if len(kept) > share:
        keep = eliminate(kept, share)
        kept, normals = kept[keep], normals[keep]
    elif len(kept) < share:
        pool = core_pts
        if len(pool) > FILL_POOL:
            pool = pool[np.random.default_rng(seed).choice(len(pool), FILL_POOL, replace=False)]
        added = pool[greedy_fill(out, pool, share - len(kept))]
        kept = np.concatenate([kept, added])
        normals = np.concatenate([normals, _plane_normals(pts, added)])
    return kept, np.asarray(normals, dtype=np.float64), pts, core_pts, seed


def mend_seams(
    points: np.ndarray, owner: np.ndarray, plan: TilePlan, pool: np.ndarray, spacing: float
) -> tuple[np.ndarray, int]:
    """Even the spacing across tile faces, keeping the count: of each pair of outputs of two
    different tiles closer than SEAM_CLOSE·``spacing`` the one of the later tile goes, and as
    many points of ``pool : (P, 3)`` (input points near the faces) come in, each the pool
    point farthest from every output near the faces (greedy farthest insertion).
    ``points : (M, 3)``, ``owner : (M,)`` their tiles. Returns the points and the count
    replaced (the kept points first, in order, then the pool's; :func:`seam_repair`)."""
    keep, added = seam_repair(points, owner, plan, pool, spacing)
    return np.concatenate([points[keep], pool[added]]), len(added)


def seam_repair(
    points: np.ndarray, owner: np.ndarray, plan: TilePlan, pool: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`mend_seams` does, as the mask ``(M,) bool`` of the points that stay and
    the indices into ``pool`` of those that come in (as many as go)."""
    everyone = np.ones(len(points), dtype=bool)
    none = np.empty(0, dtype=np.int64)
    if len(plan) < 2 or not spacing > 0:
        return everyone, none
    dist = np.full(len(points), np.inf)
    for t in range(len(plan)):
        own = owner == t
        dist[own] = _face_distance(points[own], plan.lo[t], plan.hi[t])
    near = np.flatnonzero(dist < 2 * SEAM_CLOSE * spacing)
    pairs = cKDTree(points[near]).query_pairs(SEAM_CLOSE * spacing, output_type="ndarray")
    pairs = near[pairs] if len(pairs) else np.empty((0, 2), dtype=np.int64)
    pairs = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    drop = np.zeros(len(points), dtype=bool)
    for a, b in pairs:
        if not (drop[a] or drop[b]):
            drop[b if (owner[b], b) > (owner[a], a) else a] = True
    count = int(drop.sum())
    if count == 0 or len(pool) < count:
        return everyone, none
    context = points[(dist < 2 * SEAM_POOL * spacing) & ~drop]
    return ~drop, np.asarray(greedy_fill(context, pool, count), dtype=np.int64)


# --------------------------------------------------------------------------- driver


@dataclass
class TiledResult:
    """Exactly M points ``(M, 3)`` float64 in the file's frame, their normals and fields,
    and how they were made."""

    points: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    plan: TilePlan | None = None
    # oriented unit normals (M, 3) float32: the nearest input point's where the input has
    # normals, else those of the surfaces fitted at the points
    normals: np.ndarray | None = None
    # the input's fields besides x, y, z (names as the whole-file reader gives them)
    fields: list[str] = field(default_factory=list)
    # the input's scalar fields at the points: each point's nearest input point's values
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    # for a LAS/LAZ input carried to LAS/LAZ, the header the output is written from
    las_header: bytes | None = None
    # where the normals come from: "input" or "fitted" (pcsnet.attributes.Carried's names)
    normal_source: str = "fitted"


class _InProcess:
    """Runs the tasks here, one after another (the twin of the Ray run)."""

    def map(self, fn, calls, returns: int | None = None):
        return [fn(*args) for args in calls]

    def get(self, values):
        return values


class _OnRay:
    def __init__(self, ray) -> None:
        self.ray = ray

    def map(self, fn, calls, returns: int | None = None):
        task = self.ray.remote(num_cpus=1, max_retries=1, scheduling_strategy="SPREAD")(fn)
        if returns is not None:
            task = task.options(num_returns=returns)
        return [task.remote(*args) for args in calls]

    def get(self, refs):
        return self.ray.get(refs)


def simplify_tiled(
    path: str | Path,
    params: SimplifyParams,
    *,
    tile_points: int = TILE_POINTS,
    chunk_points: int = CHUNK_POINTS,
    ray=None,
    carry: bool = True,
) -> TiledResult:
    """Simplify the cloud in ``path`` (.npy, binary .ply, .las, .laz) to exactly
    M = ``params.target(N)`` points by tiles (see the module's description); ``ray``: the
    connected ray module to run the tasks on, or None to run them in this process;
    ``carry``: the input's fields travel with the points and each output takes those of its
    nearest input point (False: x y z and the fitted normals only)."""
    params.check()
    if tile_points < 1 or chunk_points < 1:
        raise ValueError("tile_points and chunk_points must be at least 1")
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    run = _OnRay(ray) if ray is not None else _InProcess()
    name = str(Path(path).resolve())
    source = open_source(name)
    n = source.n
    if n < MIN_POINTS:
        raise InputError(f"{Path(path).name}: need at least {MIN_POINTS} points, got {n}")
    chunks = [(a, min(n, a + chunk_points)) for a in range(0, n, chunk_points)]
    per_chunk = [max(1, math.ceil(SAMPLE_POINTS * (b - a) / n)) for a, b in chunks]
    sampled = run.get(
        run.map(
            _sample_chunk,
            [(name, a, b, k, params.seed) for (a, b), k in zip(chunks, per_chunk, strict=True)],
        )
    )
    sample = np.concatenate([s[2] for s in sampled])
    fields = sorted({name for s in sampled for name in s[3]})
    if len(sample) < 2:
        raise InputError(f"{Path(path).name}: fewer than 2 finite points")
    timings["sample"] = time.perf_counter() - t0
    # the spacing M points would have on the surface the sample spans (2D scaling)
    sample_spacing = float(np.median(cKDTree(sample).query(sample, k=2)[0][:, 1]))
    m_guess = params.points if params.points is not None else max(1, round(params.ratio * n))
    spacing = sample_spacing * math.sqrt(len(sample) / max(1, m_guess))
    plan = plan_tiles(sample, max(1, math.ceil(n / tile_points)), spacing)
    t = time.perf_counter()
    tiles = len(plan)
    # the columns that travel after x y z: the fields the file uses (its normals as nx ny nz)
    columns = [f for f in fields if f != "normals"]
    if "normals" in fields:
        columns += sorted(_NORMAL_FIELDS)
    columns = columns if carry else []
    parts = run.map(
        _partition_chunk,
        [(name, a, b, plan.lo, plan.hi, plan.margin, tuple(columns)) for a, b in chunks],
        returns=tiles + 1,
    )
    counts = np.sum(run.get([p[tiles] for p in parts]), axis=0)
    timings["partition"] = time.perf_counter() - t
    m = params.target(int(counts.sum()))
    shares = apportion(counts, m)
    record = {k: getattr(params, k) for k in SimplifyParams.__dataclass_fields__}
    record.update(threads=1 if ray is not None else params.threads, mesh=False)
    if record.get("model") is not None:
        record["model"] = str(record["model"])
    pool_cap = max(1000, FILL_POOL // tiles)  # the seam repair's pool, all tiles together
    t = time.perf_counter()
    outs = run.get(
        run.map(
            _simplify_tile,
            [
                (plan.lo[i], plan.hi[i], int(shares[i]), record, spacing, pool_cap)
                + tuple(p[i] for p in parts)
                for i in range(tiles)
            ],
        )
    )
    timings["tiles"] = time.perf_counter() - t
    t = time.perf_counter()
    points = np.concatenate([o[0] for o in outs])
    normals = np.concatenate([o[1] for o in outs])
    owner = np.repeat(np.arange(tiles), [len(o[0]) for o in outs])
    gaps = [o[4] for o in outs if np.isfinite(o[4])]
    pool = np.concatenate([o[2] for o in outs])
    keep, added = seam_repair(points, owner, plan, pool, float(np.median(gaps or [0])))
    points = np.concatenate([points[keep], pool[added]])
    normals = np.concatenate([normals[keep], np.concatenate([o[3] for o in outs])[added]])
    table = np.concatenate(
        [np.concatenate([o[6] for o in outs])[keep], np.concatenate([o[7] for o in outs])[added]]
    )
    replaced = len(added)
    timings["seams"] = time.perf_counter() - t
    if len(points) != m:  # every tile returns its share exactly: a miss is a bug
        raise RuntimeError(f"tiles produced {len(points)} points instead of {m}")
    t = time.perf_counter()
    carried = {c: np.ascontiguousarray(table[c]) for c in columns}
    if carry and "normals" in fields:  # the nearest input point's own normal, as one process
        from pcsnet.attributes import _unit

        given = np.stack([carried.pop(c) for c in sorted(_NORMAL_FIELDS)], axis=1)
        normals = _unit(given.astype(np.float64)).astype(np.float32)
        normal_source = "input"
    else:
        normals = _oriented(sample, points, normals)
        normal_source = "fitted"
    timings["normals"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    meta = {
        "tiled": True,
        "input_points": int(counts.sum()),
        "output_points": int(m),
        "tiles": tiles,
        "chunks": len(chunks),
        "margin": plan.margin,
        "tile_core_points": [int(c) for c in counts],
        "tile_shares": [int(s) for s in shares],
        "seam_points_replaced": replaced,
        "tile_peak_rss_mb": [round(o[5], 1) for o in outs],
        "tile_plan": plan.to_json(),
        "seed": params.seed,
    }
    kept = [*carried, f"normals ({normal_source})"]
    dropped = [] if carry else [f for f in fields if f != "normals"]
    meta["attributes"] = describe(kept, dropped, "attributes=drop")
    header = source.las_header() if carried else None
    return TiledResult(points, meta, timings, plan, normals, fields, carried, header, normal_source)


def _oriented(sample: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The tiles' unoriented ``normals`` at ``points`` oriented over the whole output as
    the single-process path orients them (:class:`pcsnet.attributes.AttributeMap`: along a
    spanning tree of the outputs, each connected part facing away from the cloud's centre,
    or up for a flat cloud), the centre and the flatness taken from the ``sample`` of the
    input: ``(M, 3) float32``."""
    from pcsnet.attributes import AttributeMap

    return AttributeMap(sample).at(points, fitted=normals).normals
