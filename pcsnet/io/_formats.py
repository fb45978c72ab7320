"""PCD, NPY and LAS/LAZ readers, and the table of every point reader by extension."""

from __future__ import annotations

import io
import struct
import tokenize
from collections.abc import Callable

import numpy as np

from pcsnet.errors import (
    DependencyError,
    InputError,
    PcsnetError,
    UnsupportedFormatError,
)
from pcsnet.io._common import (
    _HEADER_LIMIT,
    _TEXT_FORMATS,
    _check_max,
    _loadtxt,
    _one_line,
    _Raw,
    _unit_normals,
)
from pcsnet.io._ply import (
    _read_ply,
    _stack_columns,
)
from pcsnet.io._text import (
    _read_obj,
    _read_off,
    _read_table,
)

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
