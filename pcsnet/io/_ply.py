"""PLY reader: ascii and binary little/big endian, any property order, extra properties ignored."""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import numpy as np

from pcsnet.errors import (
    InputError,
)
from pcsnet.io._common import (
    _HEADER_LIMIT,
    _check_max,
    _loadtxt,
    _Raw,
)

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_STRUCT_CHARS = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}
_STRUCT_CHARS |= {"f4": "f", "f8": "d"}
# colour property spellings of other writers → the names used here (and by LAS)
_COLOUR_NAMES = {"r": "red", "g": "green", "b": "blue", "diffuse_red": "red"}
_COLOUR_NAMES |= {"diffuse_green": "green", "diffuse_blue": "blue"}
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
    used = {"x", "y", "z"}
    for keys in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
        if all(k in vertex and not isinstance(vertex[k], tuple) for k in keys):
            normals = _stack_columns([vertex[k] for k in keys], np.float32)
            used.update(keys)
            break
    attributes = {}
    for prop in elements[vi].props:
        if prop.name in used or prop.count_code is not None:
            continue
        name = _COLOUR_NAMES.get(prop.name.lower(), prop.name)
        attributes.setdefault(name, np.asarray(vertex[prop.name]).astype(prop.code, copy=False))
    faces = None
    if fi is not None:
        face = parsed[fi]
        lists = [p.name for p in elements[fi].props if p.count_code is not None]
        key = next((k for k in ("vertex_indices", "vertex_index") if k in lists), None)
        key = key or (lists[0] if lists else None)
        if key is None:
            raise InputError("PLY face element has no list property")
        faces = face[key]
    return _Raw(points, normals, faces, attributes)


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
