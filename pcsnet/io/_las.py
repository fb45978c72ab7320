"""ASPRS LAS/LAZ 1.0-1.4 (point formats 0-10) through laspy: reader, header pre-check, the
header template that outputs inherit (scale, offset, VLRs, EVLRs), and the writer."""

from __future__ import annotations

import io
import struct
from typing import BinaryIO

import numpy as np

from pcsnet.errors import DependencyError, InputError, ParameterError, PcsnetError
from pcsnet.io._common import _check_max, _one_line, _Raw

_LAS_INSTALL = "pip install 'pcsnet[las]'"
_XYZ_DIMS = ("X", "Y", "Z")
_NORMALS = ("normal_x", "normal_y", "normal_z")


def _laspy():
    try:
        import laspy
    except ImportError as exc:
        raise DependencyError(f"LAS/LAZ needs laspy: {_LAS_INSTALL}") from exc
    return laspy


def _check_las_header(data: bytes) -> None:
    """Bound the record counts laspy would loop over, so a corrupt header fails fast.

    The layout follows the version: every version has the VLR count at byte 100 and the
    header size at 94; only LAS 1.4 has the EVLR fields (start at 235, count at 243).
    """
    if len(data) < 227 or not data.startswith(b"LASF"):
        raise InputError("not a LAS file (missing 'LASF' signature or header too short)")
    major, minor = data[24], data[25]
    if major != 1 or minor > 4:
        raise InputError(f"unsupported LAS version {major}.{minor} (1.0 to 1.4 are read)")
    (header_size,) = struct.unpack_from("<H", data, 94)
    (n_vlrs,) = struct.unpack_from("<I", data, 100)
    if n_vlrs * 54 > len(data):
        raise InputError(f"LAS header declares {n_vlrs} VLRs, more than the file holds")
    if minor >= 4 and header_size >= 247 and len(data) >= 247:
        start, n_evlrs = struct.unpack_from("<QI", data, 235)
        if n_evlrs and (start > len(data) or n_evlrs * 60 > len(data) - start):
            raise InputError(f"LAS header declares {n_evlrs} EVLRs, more than the file holds")


def _read_las(data: bytes, want_faces: bool, limit: int | None) -> _Raw:
    """LAS/LAZ → points, plus every point field other than X, Y, Z that is not all zero
    (colour, intensity, classification, returns, GPS time, extra bytes) and the header
    template (an empty LAS file with the input's version, point format, scale, offset,
    VLRs and EVLRs)."""
    laspy = _laspy()
    _check_las_header(data)
    if data[25] == 0:  # laspy knows 1.1 to 1.4; 1.0 has 1.1's header layout
        data = data[:24] + bytes([1, 1]) + data[26:]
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
            raise DependencyError(f"reading LAZ needs a laspy backend: {_LAS_INSTALL}") from exc
        raise InputError(f"malformed LAS file ({_one_line(exc)})") from exc
    except Exception as exc:  # laspy's parsers raise assorted types on corrupt input
        raise InputError(f"malformed LAS file ({_one_line(exc)})") from exc
    points = np.empty((len(las.points), 3), dtype=np.float64)
    points[:, 0], points[:, 1], points[:, 2] = las.x, las.y, las.z
    attributes: dict[str, np.ndarray] = {}
    normals = None
    for name in las.point_format.dimension_names:
        if name in _XYZ_DIMS:
            continue
        values = np.asarray(las[name])
        if values.ndim != 1 or values.dtype.kind not in "biuf":
            continue  # an array-valued extra-bytes field
        if values.dtype.kind == "b":
            values = values.astype(np.uint8)
        if values.size and not values.any():
            continue  # a field the point format has but the file does not use
        attributes[name] = np.ascontiguousarray(values)
    if all(k in attributes for k in _NORMALS):
        normals = np.stack([attributes.pop(k) for k in _NORMALS], axis=1).astype(np.float32)
    return _Raw(points, normals, None, attributes, _template(laspy, las))


def _template(laspy, las) -> bytes:
    """An empty LAS file carrying ``las``'s version, point format (extra bytes included),
    scale, offset, VLRs and EVLRs: what an output of this input is written from."""
    src = las.header
    header = laspy.LasHeader(version=src.version, point_format=src.point_format)
    header.scales, header.offsets = src.scales, src.offsets
    header.vlrs = [v for v in src.vlrs if type(v).__name__ != "ExtraBytesVlr"]
    for attr in ("system_identifier", "global_encoding"):
        setattr(header, attr, getattr(src, attr))
    empty = laspy.LasData(header)
    if getattr(las, "evlrs", None):
        empty.evlrs = las.evlrs
    buf = io.BytesIO()
    empty.write(buf)
    return buf.getvalue()


def _scale_offset(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A decimal scale fine enough for the extent within int32, and the extent's centre."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    span = float(np.max(hi - lo)) if points.size else 1.0
    exp = int(np.ceil(np.log10(max(span, 1e-9) / 2**30)))
    scale = 10.0 ** min(max(exp, -9), 0)
    offset = np.round((lo + hi) / 2 / scale) * scale if points.size else np.zeros(3)
    return np.full(3, scale), offset


def _encode_las(
    fh: BinaryIO,
    points: np.ndarray,
    normals: np.ndarray | None,
    attributes: dict[str, np.ndarray],
    template: bytes | None,
    compress: bool,
) -> None:
    """Write LAS/LAZ: from the input's template when there is one (its version, point
    format, scale, offset, VLRs and EVLRs), else LAS 1.4 point format 6 (7 with colour)
    with a decimal scale for the extent. Fields the point format lacks become extra bytes."""
    laspy = _laspy()
    evlrs = None
    if template is not None:
        tmpl = laspy.read(io.BytesIO(template))
        header, evlrs = tmpl.header, getattr(tmpl, "evlrs", None)
        header.point_count = 0
    else:
        colour = all(k in attributes for k in ("red", "green", "blue"))
        header = laspy.LasHeader(version="1.4", point_format=7 if colour else 6)
        header.scales, header.offsets = _scale_offset(points)
    dims = set(header.point_format.dimension_names)
    # LAS names extra-bytes fields in at most 32 bytes
    extra = {(k if k in dims else k[:32]): v for k, v in attributes.items()}
    if normals is not None:
        extra |= {k: normals[:, i].astype(np.float32) for i, k in enumerate(_NORMALS)}
    new = [
        laspy.ExtraBytesParams(name, _extra_type(values.dtype))
        for name, values in extra.items()
        if name not in dims
    ]
    try:
        _fill_las(laspy, header, new, extra, points, fh, compress, evlrs)
    except PcsnetError:
        raise
    except (laspy.errors.LaspyException, ValueError, TypeError, OverflowError) as exc:
        raise ParameterError(f"cannot write LAS ({_one_line(exc)})") from exc


def _fill_las(laspy, header, new, extra, points, fh, compress, evlrs) -> None:
    """Add the extra-bytes fields, set coordinates and fields (cast and clipped to each
    field's type), write."""
    if new:
        header.add_extra_dims(new)
    las = laspy.LasData(header)
    coords = (points - header.offsets) / header.scales
    if points.size and (np.abs(coords).max() >= 2**31 - 1):
        raise ParameterError("points lie outside the range the LAS scale and offset can hold")
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    for name, values in extra.items():
        if name in ("red", "green", "blue", "nir") and values.dtype == np.uint8:
            values = values.astype(np.uint16) * 257  # LAS colour is 16-bit
        target = las[name]
        kind = np.asarray(target).dtype
        if kind.kind in "iu":
            info = np.iinfo(kind)
            rounded = np.round(values) if values.dtype.kind == "f" else values
            values = np.clip(rounded, info.min, info.max)
        las[name] = np.asarray(values).astype(kind, copy=False)
    if evlrs:
        las.evlrs = evlrs
    las.write(fh, do_compress=compress)


def _extra_type(dtype: np.dtype) -> str:
    return dtype.str.lstrip("<>|=") if dtype.kind in "iuf" else "f8"
