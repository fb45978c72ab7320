"""Reading and writing point clouds and triangle meshes.

Shapes and dtypes at this boundary:

- points   : (N, 3) float64, in the file's own frame (never rescaled here)
- normals  : (N, 3) float32, or None when the file carries none
- vertices : (V, 3) float64
- faces    : (F, 3) int64, zero-based indices into vertices (polygons fan-triangulated)

Point formats read: .ply (ascii, binary little/big endian), .xyz .txt .pts .csv (text),
.obj and .off (vertices), .pcd (ascii, binary, binary_compressed), .npy, .las/.laz 1.0-1.4,
point formats 0-10 (the ``las`` extra: laspy and the lazrs LAZ backend).
Mesh formats read: .ply .obj .off. Written: points to .ply/.xyz/.pcd/.las/.laz, meshes to
.ply/.obj.

Per-point attributes (colour, intensity, classification, any scalar field) are read from
PLY, PCD, LAS/LAZ and named text columns into ``PointCloud.attributes``, and written to
PLY, PCD and LAS/LAZ (points) and PLY/OBJ (mesh vertex colour and normals);
``attribute_support`` says which a format holds.

Every reader raises only InputError, UnsupportedFormatError, TooLargeError or
DependencyError, each with a one-line message that names the file. Binary bodies are
checked against the header's counts before any array is allocated, and parsed with
structured dtypes (np.frombuffer), never a Python loop per point. Writes are atomic:
a temporary file in the target directory is renamed over the target only when complete.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import numpy as np

from pcsnet.errors import InputError, PcsnetError
from pcsnet.io._common import (
    MESH_READ_FORMATS,
    MESH_WRITE_FORMATS,
    POINT_READ_FORMATS,
    POINT_WRITE_FORMATS,
    PointCloud,
    _check_max,
    _check_read_params,
    _extension,
    _fan_triangulate,
    _finish_points,
    _format_name,
    _parse,
    _read_file,
)
from pcsnet.io._formats import (
    _POINT_READERS,
)

# the PLY internals are re-exported for the tests, _atomic_write for the fault hooks
from pcsnet.io._ply import _PLY_TYPES as _PLY_TYPES  # noqa: F401
from pcsnet.io._ply import _ply_binary_element as _ply_binary_element  # noqa: F401
from pcsnet.io._ply import _ply_binary_walk as _ply_binary_walk  # noqa: F401
from pcsnet.io._ply import _PlyElement as _PlyElement  # noqa: F401
from pcsnet.io._ply import _PlyProp as _PlyProp  # noqa: F401
from pcsnet.io._write import (
    _atomic_write,
    _check_attributes,
    _check_mesh,
    _check_points,
    _encode_mesh,
    _encode_points,
    attribute_support,
)

__all__ = [
    "MESH_READ_FORMATS",
    "MESH_WRITE_FORMATS",
    "POINT_READ_FORMATS",
    "POINT_WRITE_FORMATS",
    "PointCloud",
    "attribute_support",
    "mesh_to_bytes",
    "points_to_bytes",
    "read_mesh",
    "read_mesh_bytes",
    "read_points",
    "read_points_bytes",
    "write_mesh",
    "write_points",
]

# --------------------------------------------------------------------------- public API


def read_points(
    path: str | os.PathLike[str],
    *,
    max_points: int | None = None,
    min_points: int = 1,
    on_nonfinite: Literal["drop", "error"] = "drop",
) -> PointCloud:
    """Read a point cloud; the format is chosen by the (case-insensitive) extension.

    Returns a PointCloud with points (N, 3) float64 and normals (N, 3) float32 or None.
    max_points bounds the number of points stored in the file (TooLargeError above it;
    header counts are checked before the body is read). Points with a NaN/Inf coordinate
    are dropped and counted (on_nonfinite="drop") or rejected (on_nonfinite="error").
    Fewer than min_points points left is an InputError.
    """
    path = Path(path)
    _check_read_params(max_points, min_points, on_nonfinite)
    return read_points_bytes(
        _read_file(path),
        path.name,
        max_points=max_points,
        min_points=min_points,
        on_nonfinite=on_nonfinite,
    )


def read_points_bytes(
    data: bytes,
    filename: str,
    *,
    max_points: int | None = None,
    min_points: int = 1,
    on_nonfinite: Literal["drop", "error"] = "drop",
) -> PointCloud:
    """Read a point cloud from file contents; the format comes from filename's extension.

    Same contract as read_points: points (N, 3) float64, normals (N, 3) float32 or None.
    """
    _check_read_params(max_points, min_points, on_nonfinite)
    name = Path(filename).name
    ext = _extension(name, POINT_READ_FORMATS)
    with _named_errors(name):
        raw = _parse_bytes(data, ext, False, max_points)
        return _finish_points(raw, ext, max_points, min_points, on_nonfinite)


@contextmanager
def _named_errors(name: str) -> Iterator[None]:
    """Project errors raised inside get the file's name in front of their one line."""
    try:
        yield
    except PcsnetError as exc:
        raise type(exc)(f"{name}: {exc}", code=exc.code) from exc


def _parse_bytes(data: bytes, ext: str, faces: bool, limit: int | None):
    """Raw parse of file contents by extension; an empty file is an InputError."""
    data = data if isinstance(data, bytes) else bytes(data)
    if len(data) == 0:
        raise InputError("file is empty")
    return _parse(_POINT_READERS[ext], data, faces, limit)


def read_mesh(
    path: str | os.PathLike[str], *, max_vertices: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from .ply, .obj or .off.

    Returns vertices (V, 3) float64 and faces (F, 3) int64 (zero-based; polygons are
    fan-triangulated). Non-finite vertices, out-of-range indices, faces with fewer than
    three corners and files without faces are InputErrors.
    """
    path = Path(path)
    _extension(path.name, MESH_READ_FORMATS)  # reject the format before reading the file
    return read_mesh_bytes(_read_file(path), path.name, max_vertices=max_vertices)


def read_mesh_bytes(
    data: bytes, filename: str, *, max_vertices: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from file contents; vertices (V, 3) float64, faces (F, 3) int64."""
    _check_read_params(max_vertices, 0, "drop")
    name = Path(filename).name
    ext = _extension(name, MESH_READ_FORMATS)
    with _named_errors(name):
        raw = _parse_bytes(data, ext, True, max_vertices)
        vertices = np.ascontiguousarray(raw.points, dtype=np.float64)
        _check_max(vertices.shape[0], max_vertices)
        if not np.isfinite(vertices).all():
            raise InputError("mesh has vertices with NaN or infinite coordinates")
        if raw.faces is None or raw.faces[1].size == 0:
            raise InputError("file has no faces")
        return vertices, _fan_triangulate(*raw.faces, vertices.shape[0])


def write_points(
    path: str | os.PathLike[str],
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    attributes: dict[str, np.ndarray] | None = None,
    las_header: bytes | None = None,
    ascii: bool = False,
) -> None:
    """Write points (N, 3) float, optional normals (N, 3) and attributes (each (N,)
    numeric) to .ply, .xyz, .pcd, .las or .laz, atomically.

    PLY is binary little-endian unless ascii=True; coordinates are stored as double,
    normals as float, colour ("red", "green", "blue") as uchar, other attributes in their
    own type. .xyz is always text: "x y z" or "x y z nx ny nz" per line (no attributes).
    PCD is binary with colour packed into "rgb". LAS/LAZ start from ``las_header`` (a
    ``PointCloud.las_header``: version, point format, scale, offset, VLRs and EVLRs kept)
    or LAS 1.4 point format 6/7; fields the point format lacks are stored as extra bytes.
    """
    path = Path(path)
    fmt = _extension(path.name, POINT_WRITE_FORMATS)
    pts, nrm = _check_points(points, normals)
    attrs = _check_attributes(attributes, pts.shape[0])
    _atomic_write(path, lambda fh: _encode_points(fh, pts, nrm, fmt, ascii, attrs, las_header))


def write_mesh(
    path: str | os.PathLike[str],
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    attributes: dict[str, np.ndarray] | None = None,
    ascii: bool = False,
) -> None:
    """Write vertices (V, 3) float and faces (F, 3) int to .ply or .obj, atomically, with
    optional vertex normals (V, 3) and attributes (each (V,)).

    PLY is binary little-endian unless ascii=True (vertices double, indices int32, every
    attribute as a vertex property); OBJ is always text with one-based indices, colour as
    "v x y z r g b" (0..1) and normals as "vn" lines.
    """
    path = Path(path)
    fmt = _extension(path.name, MESH_WRITE_FORMATS)
    verts, tris = _check_mesh(vertices, faces)
    _, nrm = _check_points(verts, normals)
    attrs = _check_attributes(attributes, verts.shape[0])
    _atomic_write(path, lambda fh: _encode_mesh(fh, verts, tris, fmt, ascii, nrm, attrs))


def points_to_bytes(
    points: np.ndarray,
    fmt: str,
    *,
    normals: np.ndarray | None = None,
    attributes: dict[str, np.ndarray] | None = None,
    las_header: bytes | None = None,
    ascii: bool = False,
) -> bytes:
    """Encode points (N, 3) float (normals (N, 3), attributes (N,) optional) as the bytes
    of a "ply", "xyz", "pcd", "las" or "laz" file (as write_points)."""
    ext = _format_name(fmt, POINT_WRITE_FORMATS)
    pts, nrm = _check_points(points, normals)
    attrs = _check_attributes(attributes, pts.shape[0])
    buf = io.BytesIO()
    _encode_points(buf, pts, nrm, ext, ascii, attrs, las_header)
    return buf.getvalue()


def mesh_to_bytes(
    vertices: np.ndarray,
    faces: np.ndarray,
    fmt: str,
    *,
    normals: np.ndarray | None = None,
    attributes: dict[str, np.ndarray] | None = None,
    ascii: bool = False,
) -> bytes:
    """Encode vertices (V, 3) float and faces (F, 3) int (vertex normals and attributes
    optional) as "ply" or "obj" file bytes (as write_mesh)."""
    ext = _format_name(fmt, MESH_WRITE_FORMATS)
    verts, tris = _check_mesh(vertices, faces)
    _, nrm = _check_points(verts, normals)
    attrs = _check_attributes(attributes, verts.shape[0])
    buf = io.BytesIO()
    _encode_mesh(buf, verts, tris, ext, ascii, nrm, attrs)
    return buf.getvalue()
