"""Writers: validation of what is written, atomic file replacement, PLY/XYZ/OBJ encoders."""

from __future__ import annotations

import contextlib
import os
import re
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from pcsnet.errors import (
    ParameterError,
)
from pcsnet.io._common import (
    _ROW_CHUNK,
)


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


_COLOURS = ("red", "green", "blue")
_PLY_CODES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int"}
_PLY_CODES |= {"u4": "uint", "f4": "float", "f8": "double"}
_PCD_CODES = {"f": "F", "i": "I", "u": "U"}


def _check_attributes(attributes: dict[str, np.ndarray] | None, n: int) -> dict[str, np.ndarray]:
    """Each attribute a numeric (n,) column, named by letters, digits and underscores."""
    out: dict[str, np.ndarray] = {}
    for name, values in (attributes or {}).items():
        arr = np.asarray(values)
        if arr.shape != (n,) or arr.dtype.kind not in "biuf":
            raise ParameterError(
                f"attribute {name!r} must be a numeric ({n},) array, got {arr.dtype} {arr.shape}"
            )
        clean = re.sub(r"\W", "_", str(name)) or "field"
        out[clean] = arr.astype(np.uint8) if arr.dtype.kind == "b" else arr
    return out


def _colour8(values: np.ndarray) -> np.ndarray:
    """Colour as 8 bits: 16-bit colour (LAS) is scaled down unless it only uses 0..255."""
    if values.dtype == np.uint8:
        return values
    v = np.asarray(values, dtype=np.float64)
    if v.size and v.max() > 255:
        v = v / 257.0
    return np.clip(np.round(v), 0, 255).astype(np.uint8)


def _vertex_table(
    points: np.ndarray, normals: np.ndarray | None, attributes: dict[str, np.ndarray]
) -> np.ndarray:
    """One structured record per vertex: x y z double, nx ny nz float, colour as uchar,
    every other attribute in its own type (64-bit integers as double)."""
    fields = [(a, "<f8") for a in "xyz"]
    fields += [(a, "<f4") for a in ("nx", "ny", "nz")] if normals is not None else []
    columns = {}
    for name, values in attributes.items():
        if name in _COLOURS:
            values = _colour8(values)
        elif values.dtype.str.lstrip("<>|=") not in _PLY_CODES:
            values = values.astype(np.float64)
        columns[name] = values
        fields.append((name, "<" + values.dtype.str.lstrip("<>|=")))
    body = np.empty(points.shape[0], dtype=np.dtype(fields))
    for i, a in enumerate("xyz"):
        body[a] = points[:, i]
    if normals is not None:
        for i, a in enumerate(("nx", "ny", "nz")):
            body[a] = normals[:, i]
    for name, values in columns.items():
        body[name] = values
    return body


def _ply_header_bytes(ascii: bool, table: np.ndarray, n_faces: int | None) -> bytes:
    fmt = "ascii" if ascii else "binary_little_endian"
    lines = ["ply", f"format {fmt} 1.0", "comment written by pcsnet"]
    lines.append(f"element vertex {table.shape[0]}")
    for name in table.dtype.names:
        code = table.dtype[name].str.lstrip("<>|=")
        lines.append(f"property {_PLY_CODES[code]} {name}")
    if n_faces is not None:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    return ("\n".join([*lines, "end_header"]) + "\n").encode("ascii")


def _write_table_text(fh: BinaryIO, table: np.ndarray, prefix: str = "") -> None:
    """A structured table as text rows: floats exactly ('%r'), integers as integers."""
    formats = []
    for name in table.dtype.names:
        kind = table.dtype[name].kind
        formats.append("%r" if kind == "f" and table.dtype[name].itemsize == 8 else
                       "%.9g" if kind == "f" else "%d")  # fmt: skip
    row = prefix + " ".join(formats) + "\n"
    for start in range(0, table.shape[0], _ROW_CHUNK):
        block = table[start : start + _ROW_CHUNK]
        flat = [v for rec in block.tolist() for v in rec]
        fh.write(((row * block.shape[0]) % tuple(flat)).encode("ascii"))


def _encode_points(
    fh: BinaryIO,
    points: np.ndarray,
    normals: np.ndarray | None,
    ext: str,
    ascii: bool,
    attributes: dict[str, np.ndarray] | None = None,
    las_header: bytes | None = None,
) -> None:
    attributes = attributes or {}
    if ext == ".xyz":  # x y z [nx ny nz]: the format holds nothing else
        row = "%r %r %r" + (" %.9g %.9g %.9g" if normals is not None else "") + "\n"
        table = points if normals is None else np.hstack([points, normals.astype(np.float64)])
        _write_rows(fh, table, row)
        return
    if ext in (".las", ".laz"):
        from pcsnet.io._las import _encode_las

        _encode_las(fh, points, normals, attributes, las_header, ext == ".laz")
        return
    if ext == ".pcd":
        _encode_pcd(fh, points, normals, attributes)
        return
    table = _vertex_table(points, normals, attributes)
    fh.write(_ply_header_bytes(ascii, table, None))
    if ascii:
        _write_table_text(fh, table)
    else:
        fh.write(table.tobytes())


def _encode_pcd(
    fh: BinaryIO, points: np.ndarray, normals: np.ndarray | None, attributes: dict
) -> None:
    """PCD 0.7, DATA binary: x y z as F 4 (what PCL and Open3D read) when float32 keeps
    them within 1e-6 of the extent, else F 8 (georeferenced coordinates); normal_x.. as F 4,
    colour packed into one 'rgb' field as PCL does (8 bits a channel in a 4-byte float),
    other fields in their types."""
    extent = float(np.ptp(points, axis=0).max()) if points.size else 0.0
    coarse = float(np.abs(points).max()) * 2.0**-24 if points.size else 0.0
    xyz = "<f4" if coarse <= 1e-6 * extent else "<f8"
    fields = [(a, xyz) for a in "xyz"]
    columns: dict[str, np.ndarray] = {}
    if normals is not None:
        for i, a in enumerate(("normal_x", "normal_y", "normal_z")):
            columns[a] = normals[:, i].astype("<f4")
    rest = dict(attributes)
    if all(k in rest for k in _COLOURS):
        r, g, b = (_colour8(rest.pop(k)).astype(np.uint32) for k in _COLOURS)
        columns["rgb"] = ((r << 16) | (g << 8) | b).view("<f4")
    for name, values in rest.items():
        columns[name] = values if values.dtype.itemsize <= 8 else values.astype(np.float64)
    fields += [(k, "<" + v.dtype.str.lstrip("<>|=")) for k, v in columns.items()]
    body = np.empty(points.shape[0], dtype=np.dtype(fields))
    for i, a in enumerate("xyz"):
        body[a] = points[:, i]
    for name, values in columns.items():
        body[name] = values
    names = body.dtype.names
    header = [
        "# .PCD v0.7 - written by pcsnet",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(body.dtype[k].itemsize) for k in names),
        "TYPE " + " ".join(_PCD_CODES[body.dtype[k].kind] for k in names),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {points.shape[0]}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {points.shape[0]}",
        "DATA binary",
    ]
    fh.write(("\n".join(header) + "\n").encode("ascii"))
    fh.write(body.tobytes())


def _encode_mesh(
    fh: BinaryIO,
    vertices: np.ndarray,
    faces: np.ndarray,
    ext: str,
    ascii: bool,
    normals: np.ndarray | None = None,
    attributes: dict[str, np.ndarray] | None = None,
) -> None:
    attributes = attributes or {}
    if ext == ".obj":  # vertex colour as "v x y z r g b" (0..1), normals as "vn"
        fh.write(b"# written by pcsnet\n")
        colour = all(k in attributes for k in _COLOURS)
        if colour:
            rgb = np.stack([_colour8(attributes[k]) for k in _COLOURS], 1) / 255.0
            _write_rows(fh, np.hstack([vertices, rgb]), "v %r %r %r %.6g %.6g %.6g\n")
        else:
            _write_rows(fh, vertices, "v %r %r %r\n")
        if normals is not None:
            _write_rows(fh, normals.astype(np.float64), "vn %.9g %.9g %.9g\n")
            _write_rows(fh, np.repeat(faces + 1, 2, axis=1), "f %d//%d %d//%d %d//%d\n")
        else:
            _write_rows(fh, faces + 1, "f %d %d %d\n")
        return
    table = _vertex_table(vertices, normals, attributes)
    fh.write(_ply_header_bytes(ascii, table, faces.shape[0]))
    if ascii:
        _write_table_text(fh, table)
        _write_rows(fh, faces, "3 %d %d %d\n")
        return
    fh.write(table.tobytes())
    body = np.empty(faces.shape[0], dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    body["n"] = 3
    body["i"] = faces
    fh.write(body.tobytes())


def attribute_support(fmt: str, names: list[str], *, mesh: bool = False) -> list[str]:
    """Which of ``names`` (attribute names, "normals" among them) a file of extension
    ``fmt`` holds: PLY, PCD and LAS/LAZ every one; XYZ the normals only; OBJ meshes colour
    and normals."""
    ext = "." + fmt.lower().lstrip(".")
    if ext == ".xyz":
        return [n for n in names if n == "normals"]
    if ext == ".obj" and mesh:
        colour = all(k in names for k in _COLOURS)
        return [n for n in names if n == "normals" or (colour and n in _COLOURS)]
    return list(names)
