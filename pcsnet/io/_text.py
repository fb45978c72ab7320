"""Text tables (.xyz .txt .pts .csv) and OBJ / OFF readers."""

from __future__ import annotations

import re

import numpy as np

from pcsnet.errors import (
    InputError,
    UnsupportedFormatError,
)
from pcsnet.io._common import (
    _check_max,
    _decode_text,
    _loadtxt,
    _Raw,
    _unit_normals,
)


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
