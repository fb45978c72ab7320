"""Writers: validation of what is written, atomic file replacement, PLY/XYZ/OBJ encoders."""

from __future__ import annotations

import contextlib
import os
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
