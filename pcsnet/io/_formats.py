"""PCD, NPY and LAS/LAZ readers, and the table of every point reader by extension."""

from __future__ import annotations

import io
import struct
import tokenize
from collections.abc import Callable

import numpy as np

from pcsnet.errors import (
    InputError,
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
from pcsnet.io._las import _read_las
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
    """Point Cloud Library PCD v0.7 (DATA ascii, binary or binary_compressed, little-endian)."""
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
        for i, f in enumerate(fields):  # ascii holds numbers: restore the declared type
            code = _PCD_TYPES.get((types[i], sizes[i]))
            if f in cols and code is not None and f not in ("x", "y", "z"):
                cols[f] = cols[f].astype(code)
    elif mode in ("binary", "binary_compressed"):
        codes = []
        for i, f in enumerate(fields):
            code = _PCD_TYPES.get((types[i], sizes[i]))
            if code is None:
                raise InputError(
                    f"PCD header: unknown type {types[i][:20] + str(sizes[i])!r} for {f!r}"
                )
            codes.append("<" + code)
        if mode == "binary":
            cols = _pcd_binary(data, pos, n, fields, codes, counts)
        else:
            cols = _pcd_compressed(data, pos, n, fields, codes, counts)
    else:
        raise InputError(f"PCD header: unknown DATA mode {mode[:20]!r}")
    points = _stack_columns([cols[a] for a in "xyz"], np.float64)
    keys = ("normal_x", "normal_y", "normal_z")
    normals = None
    if all(k in cols for k in keys):
        normals = _stack_columns([cols[k] for k in keys], np.float32)
    used = {"x", "y", "z", *(keys if normals is not None else ())}
    attributes: dict[str, np.ndarray] = {}
    for f, values in cols.items():
        if f in used or f == "_":
            continue
        if f in ("rgb", "rgba"):  # PCL packs 8-bit colour into the bits of one 4-byte field
            packed = np.ascontiguousarray(values).view(np.uint32) if values.itemsize == 4 else None
            if packed is None:
                packed = np.asarray(values).astype(np.uint32)
            for shift, name in ((16, "red"), (8, "green"), (0, "blue")):
                attributes[name] = ((packed >> shift) & 0xFF).astype(np.uint8)
            continue
        attributes[f] = values
    return _Raw(points, normals, None, attributes)


def _pcd_binary(data, pos, n, fields, codes, counts) -> dict[str, np.ndarray]:
    """DATA binary: one record per point, fields interleaved."""
    parts = [
        (f"p{i}", code, (counts[i],)) if counts[i] > 1 else (f"p{i}", code)
        for i, code in enumerate(codes)
    ]
    dtype = np.dtype(parts)
    need, remaining = n * dtype.itemsize, len(data) - pos
    if need > remaining:
        raise InputError(
            f"truncated PCD body: header declares {n} points ({need} bytes) "
            f"but only {remaining} bytes remain"
        )
    arr = np.frombuffer(data, dtype, n, pos)
    return {f: arr[f"p{i}"] for i, f in enumerate(fields) if counts[i] == 1}


def _pcd_compressed(data, pos, n, fields, codes, counts) -> dict[str, np.ndarray]:
    """DATA binary_compressed (PCL, Open3D): two uint32 sizes, then LZF of the fields laid
    out one after another (all x, then all y, ...)."""
    if len(data) - pos < 8:
        raise InputError("truncated PCD body: no compressed-size words")
    packed_size, size = struct.unpack_from("<II", data, pos)
    widths = [np.dtype(code).itemsize * counts[i] for i, code in enumerate(codes)]
    if size != n * sum(widths):
        raise InputError(
            f"PCD compressed body holds {size} bytes; {n} points of the header's fields "
            f"need {n * sum(widths)}"
        )
    if packed_size > len(data) - pos - 8:
        raise InputError(
            f"truncated PCD body: {packed_size} compressed bytes declared, "
            f"{len(data) - pos - 8} present"
        )
    raw = _lzf_decompress(data[pos + 8 : pos + 8 + packed_size], size)
    cols, at = {}, 0
    for i, f in enumerate(fields):
        if counts[i] == 1:
            cols[f] = np.frombuffer(raw, codes[i], n, at)
        at += n * widths[i]
    return cols


def _lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf's format, which PCL uses) → exactly ``size`` bytes, else InputError.

    Each control byte starts a literal run (< 32: that many + 1 bytes follow) or a back
    reference (length in the top 3 bits, extended by a byte when 7; offset in the low 5
    bits and the next byte); a reference may overlap what it copies.
    """
    out = bytearray()
    i, end = 0, len(src)
    while i < end:
        c = src[i]
        i += 1
        if c < 32:
            run = c + 1
            if i + run > end:
                raise InputError("corrupt PCD compressed body (literal run past the end)")
            out += src[i : i + run]
            i += run
        else:
            length = c >> 5
            if length == 7:
                if i >= end:
                    raise InputError("corrupt PCD compressed body (cut back reference)")
                length += src[i]
                i += 1
            if i >= end:
                raise InputError("corrupt PCD compressed body (cut back reference)")
            ref = len(out) - ((c & 0x1F) << 8) - src[i] - 1
            i += 1
            length += 2
            if ref < 0:
                raise InputError("corrupt PCD compressed body (reference before the start)")
            distance = len(out) - ref
            if length <= distance:
                out += out[ref : ref + length]
            else:  # an overlapping reference repeats the last `distance` bytes
                pattern = out[ref:]
                out += (pattern * (length // distance + 1))[:length]
        if len(out) > size:
            raise InputError(f"corrupt PCD compressed body (more than the {size} bytes declared)")
    if len(out) != size:
        raise InputError(f"corrupt PCD compressed body ({len(out)} bytes, {size} declared)")
    return bytes(out)


# --------------------------------------------------------------------------------- NPY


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


_POINT_READERS: dict[str, Callable[[bytes, bool, int | None], _Raw]] = {
    ".ply": _read_ply,
    ".obj": _read_obj,
    ".off": _read_off,
    ".pcd": _read_pcd,
    ".npy": _read_npy,
    ".las": _read_las,
    ".laz": _read_las,
} | {ext: _read_table for ext in _TEXT_FORMATS}
