"""Reading and writing point clouds and triangle meshes.

Shapes and dtypes at this boundary:

- points   : (N, 3) float64, in the file's own frame (never rescaled here)
- normals  : (N, 3) float32, or None when the file carries none
- vertices : (V, 3) float64
- faces    : (F, 3) int64, zero-based indices into vertices (polygons fan-triangulated)

Point formats read: .ply (ascii, binary little/big endian), .xyz .txt .pts .csv (text),
.obj and .off (vertices), .pcd (ascii, binary), .npy, .las/.laz (needs laspy).
Mesh formats read: .ply .obj .off. Written: points to .ply/.xyz, meshes to .ply/.obj.

Every reader raises only InputError, UnsupportedFormatError, TooLargeError or
DependencyError, each with a one-line message that names the file. Binary bodies are
checked against the header's counts before any array is allocated, and parsed with
structured dtypes (np.frombuffer), never a Python loop per point. Writes are atomic:
a temporary file in the target directory is renamed over the target only when complete.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import secrets
import struct
import tokenize
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Literal

import numpy as np

from pcsnet.errors import (
    DependencyError,
    InputError,
    ParameterError,
    PcsnetError,
    TooLargeError,
    UnsupportedFormatError,
)

__all__ = [
    "MESH_READ_FORMATS",
    "MESH_WRITE_FORMATS",
    "POINT_READ_FORMATS",
    "POINT_WRITE_FORMATS",
    "PointCloud",
    "mesh_to_bytes",
    "points_to_bytes",
    "read_mesh",
    "read_mesh_bytes",
    "read_points",
    "read_points_bytes",
    "write_mesh",
    "write_points",
]

POINT_READ_FORMATS = (
    ".ply", ".xyz", ".txt", ".pts", ".csv", ".obj", ".off", ".pcd", ".npy", ".las", ".laz",
)  # fmt: skip
MESH_READ_FORMATS = (".ply", ".obj", ".off")
POINT_WRITE_FORMATS = (".ply", ".xyz")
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
    """

    points: np.ndarray
    normals: np.ndarray | None
    dropped_nonfinite: int
    source_format: str

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class _Raw:
    """What a format reader returns before validation; faces as CSR (flat, counts)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    faces: tuple[np.ndarray, np.ndarray] | None = None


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
    data = data if isinstance(data, bytes) else bytes(data)
    try:
        if len(data) == 0:
            raise InputError("file is empty")
        raw = _parse(_POINT_READERS[ext], data, False, max_points)
        return _finish_points(raw, ext, max_points, min_points, on_nonfinite)
    except PcsnetError as exc:
        raise type(exc)(f"{name}: {exc}", code=exc.code) from exc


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
    data = data if isinstance(data, bytes) else bytes(data)
    try:
        if len(data) == 0:
            raise InputError("file is empty")
        raw = _parse(_POINT_READERS[ext], data, True, max_vertices)
        vertices = np.ascontiguousarray(raw.points, dtype=np.float64)
        _check_max(vertices.shape[0], max_vertices)
        if not np.isfinite(vertices).all():
            raise InputError("mesh has vertices with NaN or infinite coordinates")
        if raw.faces is None or raw.faces[1].size == 0:
            raise InputError("file has no faces")
        return vertices, _fan_triangulate(*raw.faces, vertices.shape[0])
    except PcsnetError as exc:
        raise type(exc)(f"{name}: {exc}", code=exc.code) from exc


def write_points(
    path: str | os.PathLike[str],
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    ascii: bool = False,
) -> None:
    """Write points (N, 3) float and optional normals (N, 3) to .ply or .xyz, atomically.

    PLY is binary little-endian unless ascii=True; coordinates are stored as double,
    normals as float. .xyz is always text: "x y z" or "x y z nx ny nz" per line.
    """
    path = Path(path)
    fmt = _extension(path.name, POINT_WRITE_FORMATS)
    pts, nrm = _check_points(points, normals)
    _atomic_write(path, lambda fh: _encode_points(fh, pts, nrm, fmt, ascii))


def write_mesh(
    path: str | os.PathLike[str],
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    ascii: bool = False,
) -> None:
    """Write vertices (V, 3) float and faces (F, 3) int to .ply or .obj, atomically.

    PLY is binary little-endian unless ascii=True (vertices double, indices int32);
    OBJ is always text with one-based indices.
    """
    path = Path(path)
    fmt = _extension(path.name, MESH_WRITE_FORMATS)
    verts, tris = _check_mesh(vertices, faces)
    _atomic_write(path, lambda fh: _encode_mesh(fh, verts, tris, fmt, ascii))


def points_to_bytes(
    points: np.ndarray,
    fmt: str,
    *,
    normals: np.ndarray | None = None,
    ascii: bool = False,
) -> bytes:
    """Encode points (N, 3) float (normals (N, 3) optional) as "ply" or "xyz" file bytes."""
    ext = _format_name(fmt, POINT_WRITE_FORMATS)
    pts, nrm = _check_points(points, normals)
    buf = io.BytesIO()
    _encode_points(buf, pts, nrm, ext, ascii)
    return buf.getvalue()


def mesh_to_bytes(
    vertices: np.ndarray, faces: np.ndarray, fmt: str, *, ascii: bool = False
) -> bytes:
    """Encode vertices (V, 3) float and faces (F, 3) int as "ply" or "obj" file bytes."""
    ext = _format_name(fmt, MESH_WRITE_FORMATS)
    verts, tris = _check_mesh(vertices, faces)
    buf = io.BytesIO()
    _encode_mesh(buf, verts, tris, ext, ascii)
    return buf.getvalue()


# --------------------------------------------------------------------- shared plumbing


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
    if points.shape[0] < min_points:
        raise InputError(
            f"only {points.shape[0]} valid point(s) after dropping {dropped} non-finite; "
            f"need at least {min_points}"
        )
    if normals is not None:
        normals = np.ascontiguousarray(normals, dtype=np.float32)
    return PointCloud(points, normals, dropped, ext.lstrip("."))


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


# -------------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_STRUCT_CHARS = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}
_STRUCT_CHARS |= {"f4": "f", "f8": "d"}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class _PlyProp:
    name: str
    code: str  # numpy type code of the value (list items for a list property)
    count_code: str | None = None  # numpy type code of a list's length, None for scalars


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[_PlyProp]


def _ply_type(word: str) -> str:
    code = _PLY_TYPES.get(word)
    if code is None:
        raise InputError(f"PLY header: unknown property type {word[:40]!r}")
    return code


def _ply_header(data: bytes) -> tuple[str, list[_PlyElement], int]:
    """Parse a PLY header → (endian prefix or "" for ascii, elements, body offset)."""
    if not data.startswith(b"ply") or data[3:4] not in (b"\n", b"\r"):
        raise InputError("not a PLY file (first line is not 'ply')")
    match = re.search(rb"^end_header[ \t]*\r?(\n|$)", data[:_HEADER_LIMIT], re.MULTILINE)
    if match is None:
        raise InputError("PLY header has no 'end_header' line")
    lines = data[: match.start()].decode("latin-1").splitlines()[1:]
    fmt: str | None = None
    elements: list[_PlyElement] = []
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise InputError(f"PLY header: bad format line {line[:60]!r}")
            fmt = _PLY_FORMATS[words[1]]
        elif key == "element":
            if len(words) != 3 or not re.fullmatch(r"[+-]?\d+", words[2]):
                raise InputError(f"PLY header: bad element line {line[:60]!r}")
            count = int(words[2])
            if count < 0:
                raise InputError(f"PLY header: element {words[1]!r} has negative count {count}")
            elements.append(_PlyElement(words[1], count, []))
        elif key == "property":
            if not elements:
                raise InputError("PLY header: property before any element")
            if len(words) == 5 and words[1] == "list":
                count_code = _ply_type(words[2])
                if count_code[0] == "f":
                    raise InputError(f"PLY header: list length type {words[2]!r} is not integer")
                prop = _PlyProp(words[4], _ply_type(words[3]), count_code)
            elif len(words) == 3:
                prop = _PlyProp(words[2], _ply_type(words[1]))
            else:
                raise InputError(f"PLY header: bad property line {line[:60]!r}")
            if any(p.name == prop.name for p in elements[-1].props):
                raise InputError(f"PLY header: duplicate property {prop.name!r}")
            elements[-1].props.append(prop)
        else:
            raise InputError(f"PLY header: unknown keyword {key[:40]!r}")
    if fmt is None:
        raise InputError("PLY header has no 'format' line")
    return fmt, elements, match.end()


def _read_ply(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    endian, elements, offset = _ply_header(data)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InputError("PLY file has no 'vertex' element")
    vi = names.index("vertex")
    _check_max(elements[vi].count, limit)
    fi = names.index("face") if want_faces and "face" in names else None
    last = vi if fi is None else max(vi, fi)
    body = memoryview(data)[offset:]
    if endian:
        parsed, pos = [], 0
        for element in elements[: last + 1]:
            cols, pos = _ply_binary_element(body, pos, element, endian)
            parsed.append(cols)
    else:
        parsed = _ply_ascii_elements(bytes(body), elements[: last + 1])
    vertex = parsed[vi]
    for axis in "xyz":
        if axis not in vertex or isinstance(vertex[axis], tuple):
            raise InputError(f"PLY vertex element has no scalar '{axis}' property")
    points = _stack_columns([vertex[a] for a in "xyz"], np.float64)
    normals = None
    for keys in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
        if all(k in vertex and not isinstance(vertex[k], tuple) for k in keys):
            normals = _stack_columns([vertex[k] for k in keys], np.float32)
            break
    faces = None
    if fi is not None:
        face = parsed[fi]
        lists = [p.name for p in elements[fi].props if p.count_code is not None]
        key = next((k for k in ("vertex_indices", "vertex_index") if k in lists), None)
        key = key or (lists[0] if lists else None)
        if key is None:
            raise InputError("PLY face element has no list property")
        faces = face[key]
    return _Raw(points, normals, faces)


def _stack_columns(columns: list[np.ndarray], dtype: type) -> np.ndarray:
    """(N,) columns of any dtype/byte order → one (N, k) array, converted in a single copy."""
    out = np.empty((columns[0].shape[0], len(columns)), dtype=dtype)
    for i, col in enumerate(columns):
        out[:, i] = col
    return out


def _ply_binary_element(
    body: memoryview, pos: int, element: _PlyElement, endian: str
) -> tuple[dict, int]:
    """Parse one binary element at byte pos → ({prop: column or (flat, counts)}, next pos)."""
    n, props = element.count, element.props
    remaining = len(body) - pos
    if not any(p.count_code for p in props):
        dtype = np.dtype([(f"p{i}", endian + p.code) for i, p in enumerate(props)])
        need = n * dtype.itemsize
        if need > remaining:
            raise InputError(
                f"truncated PLY body: header declares {n} {element.name} element(s) "
                f"({need} bytes) but only {remaining} bytes remain"
            )
        arr = np.frombuffer(body, dtype, n, pos)
        return {p.name: arr[f"p{i}"] for i, p in enumerate(props)}, pos + need
    min_size = sum(np.dtype(p.count_code or p.code).itemsize for p in props)
    if n * min_size > remaining:
        raise InputError(
            f"truncated PLY body: header declares {n} {element.name} element(s) "
            f"(at least {n * min_size} bytes) but only {remaining} bytes remain"
        )
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return {p.name: (empty, empty) if p.count_code else empty for p in props}, pos
    # Fast path: every list has the length of the first instance's (e.g. all triangles).
    fields, probe = [], pos
    for i, p in enumerate(props):
        if p.count_code is None:
            fields.append((f"p{i}", endian + p.code))
            probe += np.dtype(p.code).itemsize
            continue
        if probe + np.dtype(p.count_code).itemsize > len(body):
            raise InputError(f"truncated PLY body in element {element.name!r}")
        k = int(np.frombuffer(body, endian + p.count_code, 1, probe)[0])
        if k < 0:
            raise InputError(f"PLY {element.name} list has negative length {k}")
        fields += [(f"n{i}", endian + p.count_code), (f"p{i}", endian + p.code, (k,))]
        probe += np.dtype(p.count_code).itemsize + k * np.dtype(p.code).itemsize
        if probe > len(body):
            raise InputError(f"truncated PLY body in element {element.name!r}")
    dtype = np.dtype(fields)
    if n * dtype.itemsize <= remaining:
        arr = np.frombuffer(body, dtype, n, pos)
        ks = {i: dtype[f"p{i}"].shape[0] for i, p in enumerate(props) if p.count_code}
        if all(np.all(arr[f"n{i}"] == k) for i, k in ks.items()):
            out: dict = {}
            for i, p in enumerate(props):
                if p.count_code is None:
                    out[p.name] = arr[f"p{i}"]
                else:
                    out[p.name] = (arr[f"p{i}"].reshape(-1), np.full(n, ks[i], dtype=np.int64))
            return out, pos + n * dtype.itemsize
    return _ply_binary_walk(body, pos, element, endian)


def _ply_binary_walk(
    body: memoryview, pos: int, element: _PlyElement, endian: str
) -> tuple[dict, int]:
    """Slow twin of the fast path for lists of varying length (mixed polygons)."""
    scalars = {p.name: [] for p in element.props}
    lengths = {p.name: [] for p in element.props if p.count_code}
    try:
        for _ in range(element.count):
            for p in element.props:
                if p.count_code is None:
                    fmt = endian + _STRUCT_CHARS[p.code]
                    scalars[p.name].append(struct.unpack_from(fmt, body, pos)[0])
                    pos += struct.calcsize(fmt)
                    continue
                cfmt = endian + _STRUCT_CHARS[p.count_code]
                k = struct.unpack_from(cfmt, body, pos)[0]
                pos += struct.calcsize(cfmt)
                if k < 0:
                    raise InputError(f"PLY {element.name} list has negative length {k}")
                fmt = f"{endian}{k}{_STRUCT_CHARS[p.code]}"
                scalars[p.name].extend(struct.unpack_from(fmt, body, pos))
                lengths[p.name].append(k)
                pos += struct.calcsize(fmt)
    except struct.error as exc:
        raise InputError(f"truncated PLY body in element {element.name!r}") from exc
    out: dict = {}
    for p in element.props:
        values = np.asarray(scalars[p.name], dtype=p.code)
        if p.count_code is None:
            out[p.name] = values
        else:
            out[p.name] = (values, np.asarray(lengths[p.name], dtype=np.int64))
    return out, pos


def _ply_ascii_elements(body: bytes, elements: list[_PlyElement]) -> list[dict]:
    """Parse ascii PLY elements, one instance per line, in header order."""
    newlines = np.flatnonzero(np.frombuffer(body, np.uint8) == ord("\n"))
    n_lines = newlines.size + (1 if body and body[-1:] != b"\n" else 0)
    out, line = [], 0
    for element in elements:
        end = line + element.count
        if end > n_lines:
            raise InputError(
                f"truncated PLY body: header declares {element.count} {element.name} "
                f"element(s) but only {n_lines - line} line(s) remain"
            )
        lo = 0 if line == 0 else int(newlines[line - 1]) + 1
        hi = int(newlines[end - 1]) if end - 1 < newlines.size else len(body)
        chunk = body[lo:hi].decode("ascii", errors="replace") if end > line else ""
        out.append(_ply_ascii_element(chunk, element))
        line = end
    return out


def _ply_ascii_element(chunk: str, element: _PlyElement) -> dict:
    props, n = element.props, element.count
    has_lists = any(p.count_code for p in props)
    try:
        table = _loadtxt(chunk, comments=None)
    except InputError:
        if not has_lists:
            raise
        return _ply_ascii_walk(chunk, element)
    if n and table.shape[0] != n:
        raise InputError(f"PLY {element.name} element: expected {n} lines, found {table.shape[0]}")
    if n == 0:
        table = np.zeros((0, len(props)))
    if not has_lists:
        if table.shape[1] != len(props):
            raise InputError(
                f"PLY {element.name} lines have {table.shape[1]} values, "
                f"header declares {len(props)} properties"
            )
        return {p.name: table[:, i] for i, p in enumerate(props)}
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return {p.name: (empty, empty) if p.count_code else empty for p in props}
    out, col = {}, 0
    for p in props:
        if col >= table.shape[1]:
            return _ply_ascii_walk(chunk, element)
        if p.count_code is None:
            out[p.name] = table[:, col]
            col += 1
            continue
        k = table[0, col]
        if not np.all(table[:, col] == k) or k < 0 or k != int(k):
            return _ply_ascii_walk(chunk, element)
        k = int(k)
        out[p.name] = (table[:, col + 1 : col + 1 + k].reshape(-1), np.full(n, k, np.int64))
        col += 1 + k
    if col != table.shape[1]:
        return _ply_ascii_walk(chunk, element)
    return out


def _ply_ascii_walk(chunk: str, element: _PlyElement) -> dict:
    """Slow twin of the table path for lists of varying length, line by line."""
    values = {p.name: [] for p in element.props}
    lengths = {p.name: [] for p in element.props if p.count_code}
    for row, line in enumerate(chunk.splitlines()):
        words, j = line.split(), 0
        try:
            for p in element.props:
                if p.count_code is None:
                    values[p.name].append(float(words[j]))
                    j += 1
                    continue
                k = int(words[j])
                if k < 0 or j + 1 + k > len(words):
                    raise ValueError
                values[p.name].extend(float(w) for w in words[j + 1 : j + 1 + k])
                lengths[p.name].append(k)
                j += 1 + k
        except (ValueError, IndexError) as exc:
            raise InputError(
                f"PLY {element.name} element: malformed line {row + 1} {line[:60]!r}"
            ) from exc
        if j != len(words):
            raise InputError(f"PLY {element.name} element: extra values on line {row + 1}")
    out: dict = {}
    for p in element.props:
        arr = np.asarray(values[p.name], dtype=np.float64)
        out[p.name] = arr if p.count_code is None else (arr, np.asarray(lengths[p.name]))
    return out


# ------------------------------------------------------------------------------- text


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _next_data_line(text: str, pos: int) -> tuple[str, int, int]:
    """First non-blank, non-comment line at or after pos → (stripped line, start, end)."""
    while pos < len(text):
        nl = text.find("\n", pos)
        end = len(text) if nl < 0 else nl
        line = text[pos:end].strip()
        if line and not line.startswith("#"):
            return line, pos, end
        pos = end + 1
    return "", len(text), len(text)


def _read_table(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """.xyz/.txt/.pts/.csv: rows of x y z [more columns], space or comma separated."""
    text = _decode_text(data)
    first, start, end = _next_data_line(text, 0)
    if not first:
        raise InputError("file has no data lines")
    words = [w.strip("\"'") for w in re.split(r"[,\s]+", first) if w]
    names: list[str] | None = None
    declared: int | None = None
    if not any(_is_number(w) for w in words):
        names, start = [w.lower() for w in words], end + 1  # header row of column names
    elif len(words) == 1 and re.fullmatch(r"\d+", words[0]):
        declared, start = int(words[0]), end + 1  # .pts-style point count line
        _check_max(declared, limit)
    sample = _next_data_line(text, start)[0]
    table = _loadtxt(text[start:], delimiter="," if "," in sample else None)
    if table.shape[0] == 0:
        raise InputError("file has no data rows")
    if declared is not None and declared != table.shape[0]:
        raise InputError(f"count line says {declared} points but the file has {table.shape[0]}")
    if table.shape[1] < 3:
        raise InputError(f"rows have {table.shape[1]} column(s); need at least 3 (x y z)")
    _check_max(table.shape[0], limit)
    if names is not None and len(names) == table.shape[1]:
        return _named_columns(table, names)
    return _Raw(table[:, :3], _unit_normals(table))


def _named_columns(table: np.ndarray, names: list[str]) -> _Raw:
    def pick(*keys: str) -> np.ndarray | None:
        if all(k in names for k in keys):
            return table[:, [names.index(k) for k in keys]]
        return None

    points = pick("x", "y", "z")
    if points is None:
        points = table[:, :3]
    normals = pick("nx", "ny", "nz")
    if normals is None:
        normals = pick("normal_x", "normal_y", "normal_z")
    return _Raw(points, None if normals is None else normals.astype(np.float32))


# -------------------------------------------------------------------------- OBJ / OFF


def _read_obj(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """Wavefront OBJ: 'v x y z ...' vertices, 'f a/b/c ...' polygons (negative = relative)."""
    vertex_lines: list[str] = []
    flat: list[int] = []
    counts: list[int] = []
    for number, line in enumerate(_decode_text(data).splitlines(), start=1):
        key = line[:2]
        if key[:1] in (" ", "\t"):
            line = line.lstrip()
            key = line[:2]
        if key in ("v ", "v\t"):
            vertex_lines.append(line)
        elif want_faces and key in ("f ", "f\t"):
            corners = line.split()[1:]
            try:
                idx = [int(c.split("/", 1)[0]) for c in corners]
            except ValueError as exc:
                raise InputError(f"OBJ line {number}: bad face {line[:60]!r}") from exc
            if 0 in idx:
                raise InputError(f"OBJ line {number}: face index 0 (OBJ indices start at 1)")
            nv = len(vertex_lines)
            flat.extend(i - 1 if i > 0 else nv + i for i in idx)
            counts.append(len(idx))
    _check_max(len(vertex_lines), limit)
    rows = [line.split()[1:4] for line in vertex_lines]
    if any(len(r) < 3 for r in rows):
        raise InputError("OBJ vertex line with fewer than 3 coordinates")
    try:
        points = np.array(rows, dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise InputError("OBJ vertex line with a non-numeric coordinate") from exc
    faces = (np.asarray(flat, np.int64), np.asarray(counts, np.int64)) if want_faces else None
    return _Raw(points, None, faces)


def _read_off(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """Object File Format: '[C][N]OFF', 'nv nf ne', nv vertex lines, nf 'k i j ...' lines."""
    lines = [ln.split("#", 1)[0] for ln in _decode_text(data).splitlines()]
    lines = [ln for ln in lines if ln.strip()]
    if not lines:
        raise InputError("file has no data lines")
    head = lines[0].split()
    keyword = head[0]
    if not keyword.endswith("OFF") or keyword.removesuffix("OFF").strip("STCN"):
        raise InputError(f"not an OFF file (first keyword {keyword[:20]!r})")
    if "BINARY" in head[1:]:
        raise UnsupportedFormatError("binary OFF is not supported; convert it to ascii OFF or PLY")
    counts_words, data_start = head[1:], 1
    if not counts_words:
        if len(lines) < 2:
            raise InputError("OFF header has no vertex/face counts")
        counts_words, data_start = lines[1].split(), 2
    if len(counts_words) < 2 or not all(re.fullmatch(r"[+-]?\d+", w) for w in counts_words[:3]):
        raise InputError("OFF header: bad counts line (expected 'nv nf ne')")
    nv, nf = int(counts_words[0]), int(counts_words[1])
    if nv < 0 or nf < 0:
        raise InputError(f"OFF header: negative counts ({nv} vertices, {nf} faces)")
    _check_max(nv, limit)
    body = lines[data_start:]
    need = nv + (nf if want_faces else 0)
    if need > len(body):
        raise InputError(
            f"truncated OFF body: header declares {nv} vertices and {nf} faces "
            f"but only {len(body)} data lines follow"
        )
    table = _loadtxt("\n".join(body[:nv]), comments=None)
    if nv == 0:
        table = np.zeros((0, 3))
    if table.shape[1] < 3:
        raise InputError("OFF vertex lines need 3 coordinates")
    normals = None
    if "N" in keyword.removesuffix("OFF") and table.shape[1] >= 6:
        normals = table[:, 3:6].astype(np.float32)
    faces = _off_faces(body[nv : nv + nf]) if want_faces else None
    return _Raw(table[:, :3], normals, faces)


def _off_faces(lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    if not lines:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    try:
        table = _loadtxt("\n".join(lines), comments=None)
        k = table[0, 0]
        if np.all(table[:, 0] == k) and k == int(k) and 1 + k <= table.shape[1]:
            k = int(k)
            flat = table[:, 1 : 1 + k].reshape(-1)  # floats: integrality is checked later
            return flat, np.full(len(lines), k, dtype=np.int64)
    except InputError:
        pass  # ragged rows (mixed polygons or per-face colours): parse line by line
    flat: list[int] = []
    counts: list[int] = []
    for row, line in enumerate(lines):
        words = line.split()
        try:
            k = int(words[0])
            if k < 0 or len(words) < 1 + k:
                raise ValueError
            flat.extend(int(w) for w in words[1 : 1 + k])
        except (ValueError, IndexError) as exc:
            raise InputError(f"OFF face {row}: malformed line {line[:60]!r}") from exc
        counts.append(k)
    return np.asarray(flat, np.int64), np.asarray(counts, np.int64)


# -------------------------------------------------------------------------------- PCD

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4"}
_PCD_TYPES |= {("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """Point Cloud Library PCD v0.7 (DATA ascii or binary, little-endian)."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = data.find(b"\n", pos, _HEADER_LIMIT)
        if nl < 0:
            raise InputError("PCD header has no 'DATA' line")
        words = data[pos:nl].decode("latin-1").split()
        pos = nl + 1
        if not words or words[0].startswith("#"):
            continue
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n = int(header.get("POINTS", [str(width * height)])[0])
        mode = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"malformed PCD header ({_one_line(exc)} missing or invalid)") from exc
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise InputError("PCD header: FIELDS, SIZE, TYPE and COUNT lengths differ")
    if n < 0 or min(counts, default=1) < 1:
        raise InputError("PCD header: negative POINTS or non-positive COUNT")
    for axis in "xyz":
        if axis not in fields or counts[fields.index(axis)] != 1:
            raise InputError(f"PCD file has no scalar '{axis}' field")
    _check_max(n, limit)
    if mode == "binary_compressed":
        raise UnsupportedFormatError(
            "PCD 'binary_compressed' data is not supported; save as binary or ascii PCD"
        )
    if mode == "ascii":
        table = _loadtxt(data[pos:].decode("ascii", errors="replace"), comments=None)
        if n == 0:
            table = np.zeros((0, sum(counts)))
        if table.shape[0] != n:
            raise InputError(f"PCD header declares {n} points but the body has {table.shape[0]}")
        if table.shape[1] != sum(counts):
            raise InputError(
                f"PCD rows have {table.shape[1]} values, header declares {sum(counts)}"
            )
        offsets = np.cumsum([0] + counts)
        cols = {f: table[:, offsets[i]] for i, f in enumerate(fields) if counts[i] == 1}
    elif mode == "binary":
        parts = []
        for i, f in enumerate(fields):
            code = _PCD_TYPES.get((types[i], sizes[i]))
            if code is None:
                raise InputError(
                    f"PCD header: unknown type {types[i][:20] + str(sizes[i])!r} for {f!r}"
                )
            parts.append(
                (f"p{i}", "<" + code, (counts[i],)) if counts[i] > 1 else (f"p{i}", "<" + code)
            )
        dtype = np.dtype(parts)
        need, remaining = n * dtype.itemsize, len(data) - pos
        if need > remaining:
            raise InputError(
                f"truncated PCD body: header declares {n} points ({need} bytes) "
                f"but only {remaining} bytes remain"
            )
        arr = np.frombuffer(data, dtype, n, pos)
        cols = {f: arr[f"p{i}"] for i, f in enumerate(fields) if counts[i] == 1}
    else:
        raise InputError(f"PCD header: unknown DATA mode {mode[:20]!r}")
    points = _stack_columns([cols[a] for a in "xyz"], np.float64)
    keys = ("normal_x", "normal_y", "normal_z")
    normals = None
    if all(k in cols for k in keys):
        normals = _stack_columns([cols[k] for k in keys], np.float32)
    return _Raw(points, normals)


# ------------------------------------------------------------------------ NPY and LAS


def _read_npy(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """NumPy .npy holding a numeric (N, >=3) array; never unpickles."""
    fh = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    except (ValueError, OSError, SyntaxError, tokenize.TokenError) as exc:
        raise InputError(f"not a valid .npy file ({_one_line(exc)})") from exc
    bad_shape = len(shape) != 2 or shape[1] < 3 or shape[0] < 0  # (-1, 3) would read "all"
    if dtype.hasobject or dtype.kind not in "iuf" or bad_shape:
        got = f"shape {str(shape)[:60]} dtype {str(dtype)[:60]}"  # the header may be long
        raise InputError(f"expected a numeric (N, 3) array, got {got}")
    _check_max(shape[0], limit)
    count = shape[0] * shape[1]
    need, remaining = count * dtype.itemsize, len(data) - fh.tell()
    if need > remaining:
        raise InputError(
            f"truncated .npy body: header declares {shape} ({need} bytes) "
            f"but only {remaining} bytes remain"
        )
    flat = np.frombuffer(data, dtype, count, fh.tell())
    table = flat.reshape(shape, order="F" if fortran else "C").astype(np.float64)
    return _Raw(table[:, :3], _unit_normals(table))


def _read_las(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """ASPRS LAS/LAZ through laspy (LAZ also needs a laspy backend such as lazrs)."""
    try:
        import laspy
    except ImportError as exc:
        raise DependencyError("reading LAS/LAZ needs laspy: pip install 'pcsnet[las]'") from exc
    _check_las_header(data)
    try:
        with laspy.open(io.BytesIO(data)) as reader:
            header = reader.header
            n = int(header.point_count)
            _check_max(n, limit)
            need, avail = n * header.point_format.size, len(data) - header.offset_to_point_data
            if not header.are_points_compressed and need > avail:
                raise InputError(
                    f"truncated LAS body: header declares {n} points ({need} bytes) "
                    f"but only {max(avail, 0)} bytes follow"
                )
            las = reader.read()
    except PcsnetError:
        raise
    except laspy.errors.LaspyException as exc:
        if "backend" in str(exc).lower():
            raise DependencyError(
                "reading LAZ needs a laspy backend: pip install 'laspy[lazrs]'"
            ) from exc
        raise InputError(f"malformed LAS file ({_one_line(exc)})") from exc
    except Exception as exc:  # laspy's parsers raise assorted types on corrupt input
        raise InputError(f"malformed LAS file ({_one_line(exc)})") from exc
    points = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    return _Raw(points.astype(np.float64))


def _check_las_header(data: bytes) -> None:
    """Bound the record counts laspy would loop over, so a corrupt header fails fast."""
    if len(data) < 227 or not data.startswith(b"LASF"):
        raise InputError("not a LAS file (missing 'LASF' signature or header too short)")
    (n_vlrs,) = struct.unpack_from("<I", data, 100)
    n_evlrs = struct.unpack_from("<I", data, 243)[0] if len(data) >= 247 else 0
    if n_vlrs * 54 > len(data) or n_evlrs * 60 > len(data):
        raise InputError(
            f"LAS header declares {n_vlrs} VLRs and {n_evlrs} EVLRs, more than the file holds"
        )


_POINT_READERS: dict[str, Callable[[bytes, bool, int | None], _Raw]] = {
    ".ply": _read_ply,
    ".obj": _read_obj,
    ".off": _read_off,
    ".pcd": _read_pcd,
    ".npy": _read_npy,
    ".las": _read_las,
    ".laz": _read_las,
} | {ext: _read_table for ext in _TEXT_FORMATS}


# ---------------------------------------------------------------------------- writing


def _check_points(
    points: np.ndarray, normals: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.dtype.kind not in "biuf":
        raise ParameterError(f"points must be a numeric (N, 3) array, got {pts.dtype} {pts.shape}")
    pts = pts.astype(np.float64, copy=False)
    if not np.isfinite(pts).all():
        raise ParameterError("points contain NaN or infinite coordinates")
    if normals is None:
        return pts, None
    nrm = np.asarray(normals)
    if nrm.shape != pts.shape or nrm.dtype.kind not in "biuf":
        raise ParameterError(
            f"normals must be a numeric {pts.shape} array, got {nrm.dtype} {nrm.shape}"
        )
    return pts, nrm.astype(np.float32, copy=False)


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    verts, _ = _check_points(vertices, None)
    tris = np.asarray(faces)
    if tris.ndim != 2 or tris.shape[1] != 3 or tris.dtype.kind not in "iu":
        raise ParameterError(
            f"faces must be an integer (F, 3) array, got {tris.dtype} {tris.shape}"
        )
    if tris.size and (tris.min() < 0 or tris.max() >= verts.shape[0]):
        raise ParameterError(f"face indices must lie in [0, {verts.shape[0]})")
    if verts.shape[0] > np.iinfo(np.int32).max:
        raise ParameterError("too many vertices for 32-bit PLY/OBJ indices")
    return verts, tris.astype(np.int64, copy=False)


def _atomic_write(path: Path, encode: Callable[[BinaryIO], None]) -> None:
    """Write via a temporary sibling file and os.replace; on failure nothing is left behind."""
    parent = path.parent
    for _ in range(100):
        tmp = parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            # 0o666 filtered by the umask, as for any ordinarily created file.
            fd = os.open(
                tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666
            )
        except FileExistsError:
            continue
        break
    else:
        raise OSError(f"cannot create a temporary file next to {path}")
    try:
        with os.fdopen(fd, "wb") as fh:
            encode(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _write_rows(fh: BinaryIO, table: np.ndarray, row_format: str) -> None:
    """Format a 2-D table row by row, a chunk of rows per write ('%r' = shortest exact float)."""
    for start in range(0, table.shape[0], _ROW_CHUNK):
        block = table[start : start + _ROW_CHUNK]
        fh.write(((row_format * block.shape[0]) % tuple(block.ravel().tolist())).encode("ascii"))


def _ply_header_bytes(ascii: bool, n: int, normals: bool, n_faces: int | None) -> bytes:
    fmt = "ascii" if ascii else "binary_little_endian"
    lines = ["ply", f"format {fmt} 1.0", "comment written by pcsnet", f"element vertex {n}"]
    lines += [f"property double {a}" for a in "xyz"]
    if normals:
        lines += [f"property float {a}" for a in ("nx", "ny", "nz")]
    if n_faces is not None:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    return ("\n".join([*lines, "end_header"]) + "\n").encode("ascii")


def _encode_points(
    fh: BinaryIO, points: np.ndarray, normals: np.ndarray | None, ext: str, ascii: bool
) -> None:
    n = points.shape[0]
    row = "%r %r %r" + (" %.9g %.9g %.9g" if normals is not None else "") + "\n"
    table = points if normals is None else np.hstack([points, normals.astype(np.float64)])
    if ext == ".xyz":
        _write_rows(fh, table, row)
        return
    fh.write(_ply_header_bytes(ascii, n, normals is not None, None))
    if ascii:
        _write_rows(fh, table, row)
        return
    fields = [(a, "<f8") for a in "xyz"]
    fields += [(a, "<f4") for a in ("nx", "ny", "nz")] if normals is not None else []
    body = np.empty(n, dtype=np.dtype(fields))
    for i, a in enumerate("xyz"):
        body[a] = points[:, i]
    if normals is not None:
        for i, a in enumerate(("nx", "ny", "nz")):
            body[a] = normals[:, i]
    fh.write(body.tobytes())


def _encode_mesh(
    fh: BinaryIO, vertices: np.ndarray, faces: np.ndarray, ext: str, ascii: bool
) -> None:
    if ext == ".obj":
        fh.write(b"# written by pcsnet\n")
        _write_rows(fh, vertices, "v %r %r %r\n")
        _write_rows(fh, faces + 1, "f %d %d %d\n")
        return
    fh.write(_ply_header_bytes(ascii, vertices.shape[0], False, faces.shape[0]))
    if ascii:
        _write_rows(fh, vertices, "%r %r %r\n")
        _write_rows(fh, faces, "3 %d %d %d\n")
        return
    fh.write(vertices.astype("<f8").tobytes())
    body = np.empty(faces.shape[0], dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    body["n"] = 3
    body["i"] = faces
    fh.write(body.tobytes())
