"""Shared pieces of the readers and writers: format lists, the parsed-file record,
validation and text helpers."""

from __future__ import annotations

import io
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pcsnet.errors import (
    InputError,
    ParameterError,
    PcsnetError,
    TooLargeError,
    UnsupportedFormatError,
)

POINT_READ_FORMATS = (
    ".ply", ".xyz", ".txt", ".pts", ".csv", ".obj", ".off", ".pcd", ".npy", ".las", ".laz",
)  # fmt: skip
MESH_READ_FORMATS = (".ply", ".obj", ".off")
POINT_WRITE_FORMATS = (".ply", ".xyz", ".pcd", ".las", ".laz")
MESH_WRITE_FORMATS = (".ply", ".obj")

_TEXT_FORMATS = (".xyz", ".txt", ".pts", ".csv")
_HEADER_LIMIT = 1 << 20  # bytes scanned for a PLY/PCD header before calling it malformed
_ROW_CHUNK = 65536  # rows formatted per write call for text output


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A point cloud as read from a file.

    points : (N, 3) float64, finite.
    normals : (N, 3) float32 aligned with points, or None.
    dropped_nonfinite : number of points removed because a coordinate was NaN or infinite.
    source_format : the file's extension without the dot, e.g. "ply".
    attributes : per-point scalar fields by name, each (N,) in the file's own dtype: colour
        as "red", "green", "blue" (uint8 from PLY/PCD, uint16 from LAS), "intensity",
        "classification" and any other scalar field the file holds.
    las_header : for LAS/LAZ input, an empty LAS file with its version, point format,
        scale, offset, VLRs and EVLRs (CRS records): the template of a LAS output.
    """

    points: np.ndarray
    normals: np.ndarray | None
    dropped_nonfinite: int
    source_format: str
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    las_header: bytes | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class _Raw:
    """What a format reader returns before validation; faces as CSR (flat, counts)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    faces: tuple[np.ndarray, np.ndarray] | None = None
    attributes: dict[str, np.ndarray] | None = None
    las_header: bytes | None = None


def _check_read_params(max_points: int | None, min_points: int, on_nonfinite: str) -> None:
    if on_nonfinite not in ("drop", "error"):
        raise ParameterError(f"on_nonfinite must be 'drop' or 'error', got {on_nonfinite!r}")
    if min_points < 0:
        raise ParameterError(f"min_points must be >= 0, got {min_points}")
    if max_points is not None and max_points < max(min_points, 1):
        raise ParameterError(f"max_points must be >= max(min_points, 1), got {max_points}")


def _extension(name: str, allowed: tuple[str, ...]) -> str:
    ext = Path(name).suffix.lower()
    if ext not in allowed:
        shown = repr(ext) if ext else "no extension"
        raise UnsupportedFormatError(
            f"{name}: unsupported format ({shown}); supported: {', '.join(allowed)}"
        )
    return ext


def _format_name(fmt: str, allowed: tuple[str, ...]) -> str:
    ext = "." + fmt.lower().lstrip(".")
    if ext not in allowed:
        raise UnsupportedFormatError(
            f"unsupported output format {fmt!r}; supported: {', '.join(allowed)}"
        )
    return ext


def _read_file(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path.name}: cannot read file ({exc.strerror or exc})") from exc


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return (text[:200] + "...") if len(text) > 200 else text or type(exc).__name__


def _parse(reader: Callable[..., _Raw], data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """Run a format reader, turning any stray low-level error into a one-line InputError."""
    try:
        return reader(data, want_faces, limit)
    except PcsnetError:
        raise
    except MemoryError as exc:
        raise TooLargeError("file is too large to load into memory") from exc
    except (
        ValueError,  # includes UnicodeDecodeError
        TypeError,
        IndexError,
        KeyError,
        struct.error,
        OverflowError,
        OSError,
        EOFError,
    ) as exc:
        raise InputError(f"malformed file ({_one_line(exc)})") from exc


def _check_max(n: int, limit: int | None) -> None:
    if limit is not None and n > limit:
        raise TooLargeError(f"file holds {n} points, more than the limit of {limit}")


def _finish_points(
    raw: _Raw, ext: str, max_points: int | None, min_points: int, on_nonfinite: str
) -> PointCloud:
    points = np.ascontiguousarray(raw.points, dtype=np.float64)
    normals = raw.normals
    attributes = dict(raw.attributes or {})
    n = points.shape[0]
    _check_max(n, max_points)
    finite = np.isfinite(points).all(axis=1)
    dropped = int(n - np.count_nonzero(finite))
    if dropped:
        if on_nonfinite == "error":
            first = int(np.flatnonzero(~finite)[0])
            raise InputError(
                f"{dropped} point(s) have NaN or infinite coordinates (first at index {first})"
            )
        points = points[finite]
        normals = None if normals is None else normals[finite]
        attributes = {k: v[finite] for k, v in attributes.items()}
    if points.shape[0] < min_points:
        raise InputError(
            f"only {points.shape[0]} valid point(s) after dropping {dropped} non-finite; "
            f"need at least {min_points}"
        )
    if normals is not None:
        normals = np.ascontiguousarray(normals, dtype=np.float32)
    attributes = {k: np.ascontiguousarray(v) for k, v in attributes.items()}
    return PointCloud(points, normals, dropped, ext.lstrip("."), attributes, raw.las_header)


def _decode_text(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"not a text file (invalid UTF-8 at byte {exc.start})") from exc


def _loadtxt(text: str, *, delimiter: str | None = None, comments: str | None = "#") -> np.ndarray:
    """Parse numeric text into a (rows, cols) float64 array; a ragged or bad row is an error."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            arr = np.loadtxt(
                io.StringIO(text),
                dtype=np.float64,
                delimiter=delimiter,
                comments=comments,
                ndmin=2,
            )
    except ValueError as exc:
        message = _one_line(exc).split("; use `usecols`")[0].rstrip(".")
        raise InputError(f"malformed text data: {message}") from exc
    return arr


def _unit_normals(cols: np.ndarray) -> np.ndarray | None:
    """Columns 3..5 of a headerless table are normals only if every finite row is unit-length."""
    if cols.shape[1] < 6 or cols.shape[0] == 0:
        return None
    cand = cols[:, 3:6]
    norms = np.linalg.norm(cand, axis=1)
    ok = np.isfinite(norms)
    if not ok.any() or not np.all(np.abs(norms[ok] - 1.0) < 1e-3):
        return None
    return cand.astype(np.float32)


def _fan_triangulate(flat: np.ndarray, counts: np.ndarray, n_vertices: int) -> np.ndarray:
    """CSR polygons (flat indices, per-face corner counts) → (F, 3) int64 triangle fans."""
    counts = np.asarray(counts, dtype=np.int64)
    flat = np.asarray(flat)
    if flat.dtype.kind == "f" and not np.all(flat == np.round(flat)):
        raise InputError("face indices must be integers")
    flat = flat.astype(np.int64)
    if counts.size and counts.min() < 3:
        bad = int(np.flatnonzero(counts < 3)[0])
        raise InputError(f"face {bad} has {int(counts[bad])} vertices; faces need at least 3")
    if flat.size and (flat.min() < 0 or flat.max() >= n_vertices):
        raise InputError(f"face index out of range [0, {n_vertices})")
    starts = np.cumsum(counts) - counts
    n_tri = counts - 2
    face_of = np.repeat(np.arange(counts.size), n_tri)
    within = np.arange(face_of.size) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    base = starts[face_of]
    tris = np.stack([flat[base], flat[base + within + 1], flat[base + within + 2]], axis=1)
    return np.ascontiguousarray(tris, dtype=np.int64)
