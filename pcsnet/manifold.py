"""The manifold repair of a point-keeping mesher's output: an edge-manifold mesh whose first
vertices are still the output points.

Co3Ne's own repair leaves every edge with at most two faces by giving the faces at an edge
shared by more a copy of its vertices each; mapped back onto the output points
(:func:`pcsnet.mesh.map_to_input`) those copies are one vertex again and the edge has three
or four faces once more, mostly where two sheets of a thin part cross. Downstream tools
(slicers, Boolean operations, remeshers) refuse such edges. :func:`make_manifold` gives, at
each end of such an edge, every fan of faces around the vertex but the largest a copy of the
vertex (appended after the others, at the same place): two sheets that cross become two
sheets that touch, and no boundary is made. What a fan split cannot part (a face joined to
both sheets) is dropped, keeping the two faces that continue the surface across the edge;
then every boundary loop of at most ``hole_edges`` edges is closed by ear clipping, adding no
edge the mesh already has. No vertex moves.
"""

from __future__ import annotations

import numpy as np

# boundary loops of at most this many edges are closed (Co3Ne's own repair closes the holes
# under 500 edges that it can; the small ones it leaves lie beside the crowded edges)
HOLE_EDGES = 24


def _directed_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each face's three directed edges ``(3F, 2)`` (a→b, b→c, c→a) and their faces."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return e, np.tile(np.arange(len(faces)), 3)


def _keys(edges: np.ndarray, n: int) -> np.ndarray:
    lo, hi = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
    return lo * n + hi


def _counted(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct values of ``key`` ascending and how often each occurs (a sort, not
    NumPy's hashing ``unique``, which is several times slower on edge keys)."""
    ranked = np.sort(key)
    starts = np.flatnonzero(np.r_[True, ranked[1:] != ranked[:-1]])
    return ranked[starts], np.diff(np.r_[starts, len(ranked)])


def _unit_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _root(parent: dict[int, int], a: int) -> int:
    """The representative of ``a`` in the union-find forest ``parent`` (paths halved)."""
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


def split_fans(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """At each end of every edge with more than two faces, the faces around the vertex
    grouped into fans (joined across the vertex's edges that have exactly two faces); every
    fan but the largest gets a copy of the vertex, appended after ``vertices``. Returns the
    vertices, the faces and the number of copies made."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.array(faces, dtype=np.int64)
    n = len(v)
    if not len(f):
        return v, f, 0
    uniq, counts = _counted(_keys(_directed_edges(f)[0], n))
    crowded = uniq[counts > 2]
    if not len(crowded):
        return v, f, 0
    # fans are read from the faces as they came (a copy made for one vertex must not change
    # the edges another vertex's fans are found from); the copies are written into ``f``
    f0 = f.copy()
    flat = f0.ravel()
    by_vertex = np.argsort(flat, kind="stable")
    ranked = flat[by_vertex]
    copies: list[int] = []
    for x in np.unique(np.r_[crowded // n, crowded % n]).tolist():
        lo, hi = np.searchsorted(ranked, [x, x + 1])
        around = (by_vertex[lo:hi] // 3).tolist()
        # the faces joined across each edge (x, y) that has exactly two faces
        parent = {fi: fi for fi in around}
        across: dict[int, list[int]] = {}
        for fi in around:
            for y in f0[fi].tolist():
                if y != x:
                    across.setdefault(min(x, y) * n + max(x, y), []).append(fi)
        keys = np.fromiter(across, dtype=np.int64, count=len(across))
        seen = counts[np.searchsorted(uniq, keys)]
        for k, c in zip(keys.tolist(), seen.tolist(), strict=True):
            pair = across[k]
            if c == 2 and len(pair) == 2:
                parent[_root(parent, pair[0])] = _root(parent, pair[1])
        fans: dict[int, list[int]] = {}
        for fi in around:
            fans.setdefault(_root(parent, fi), []).append(fi)
        for fan in sorted(fans.values(), key=len, reverse=True)[1:]:
            copy = n + len(copies)
            copies.append(x)
            rows = f[fan]
            rows[f0[fan] == x] = copy
            f[fan] = rows
    if copies:
        v = np.vstack([v, v[np.asarray(copies)]])
    return v, f, len(copies)


def drop_fins(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """``faces`` without the faces beyond two at each edge: of the faces at an edge shared by
    more than two, the pair that runs along it in opposite directions (a consistently
    oriented continuation) with the most nearly equal normals is kept (any pair when no pair
    runs both ways). Dropping faces only lowers the other edges' counts, so one pass leaves
    every edge with at most two. Returns the kept faces and how many were dropped."""
    f = np.asarray(faces, dtype=np.int64)
    if not len(f):
        return f, 0
    edges, owner = _directed_edges(f)
    key = _keys(edges, len(vertices))
    if _counted(key)[1].max() <= 2:
        return f, 0
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    crowded = np.flatnonzero(counts > 2)
    if not len(crowded):
        return f, 0
    normals = _unit_normals(vertices, f)
    keep = np.ones(len(f), dtype=bool)
    for g in crowded:
        rows = order[starts[g] : starts[g] + counts[g]]
        fs = owner[rows]
        forward = edges[rows, 0] < edges[rows, 1]
        best, pair = -np.inf, (0, 1)
        for i in range(len(fs)):
            for j in range(i + 1, len(fs)):
                agree = float(normals[fs[i]] @ normals[fs[j]])
                # a pair running both ways beats any pair that does not
                score = agree + (4.0 if forward[i] != forward[j] else 0.0)
                if score > best:
                    best, pair = score, (i, j)
        drop = np.ones(len(fs), dtype=bool)
        drop[list(pair)] = False
        keep[fs[drop]] = False
    return f[keep], int((~keep).sum())


def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """The boundary loops of ``faces``, each a vertex list in the order a face closing it
    runs (against the direction of the faces along it); a loop through a vertex twice is
    split there into simple loops."""
    f = np.asarray(faces, dtype=np.int64)
    return _loops_and_edges(f, int(f.max()) + 1 if len(f) else 1)[0]


def _loops_and_edges(f: np.ndarray, n: int) -> tuple[list[list[int]], np.ndarray]:
    """:func:`boundary_loops` of ``f`` and its edges' keys ascending (vertex ids below
    ``n``), which :func:`close_holes` checks its diagonals against."""
    if not len(f):
        return [], np.zeros(0, dtype=np.int64)
    edges, _ = _directed_edges(f)
    key = _keys(edges, n)
    uniq, counts = _counted(key)
    boundary = edges[counts[np.searchsorted(uniq, key)] == 1]
    following: dict[int, list[int]] = {}
    for a, b in boundary.tolist():
        following.setdefault(b, []).append(a)
    loops = []
    for start in list(following):
        while following.get(start):
            walk, x = [start], following[start].pop()
            while x != start and following.get(x):
                walk.append(x)
                x = following[x].pop()
            if x != start:
                continue
            stack: list[int] = []
            at: dict[int, int] = {}
            for y in walk:
                if y in at:  # a simple loop closes at y: split it off
                    i = at[y]
                    loops.append(stack[i:])
                    for z in stack[i + 1 :]:
                        del at[z]
                    del stack[i + 1 :]
                else:
                    at[y] = len(stack)
                    stack.append(y)
            loops.append(stack)
    return [loop for loop in loops if len(loop) >= 3], uniq


def _min_angles(p: np.ndarray) -> np.ndarray:
    """The smallest angle (radians) of each triangle ``p : (T, 3, 3)``; 0 for a degenerate
    one."""
    worst = np.full(len(p), np.pi)
    for i in range(3):
        u, w = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        den = np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1)
        cos = np.einsum("ij,ij->i", u, w) / np.where(den > 0, den, 1.0)
        angle = np.where(den > 0, np.arccos(np.clip(cos, -1.0, 1.0)), 0.0)
        worst = np.minimum(worst, angle)
    return worst


def close_holes(
    vertices: np.ndarray, faces: np.ndarray, hole_edges: int = HOLE_EDGES
) -> tuple[np.ndarray, int]:
    """``faces`` with every boundary loop of at most ``hole_edges`` edges closed by ear
    clipping: the ear with the largest smallest angle first, oriented as the faces around
    the loop; a loop whose every ear would add an edge the mesh already has stays open.
    Returns the faces (the new ones after the old) and how many loops were closed."""
    f = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    loops, existing = _loops_and_edges(f, n)
    loops = [loop for loop in loops if len(loop) <= hole_edges]
    if not loops:
        return f, 0
    made: set[int] = set()  # the diagonals of the loops closed so far
    new: list[tuple[int, int, int]] = []
    closed = 0
    for loop in loops:
        ring, ears, added = list(loop), [], set()
        while len(ring) > 3:
            r = np.asarray(ring)
            prev, nxt = np.roll(r, 1), np.roll(r, -1)
            diagonals = np.minimum(prev, nxt) * n + np.maximum(prev, nxt)
            at = np.minimum(np.searchsorted(existing, diagonals), len(existing) - 1)
            free = (prev != nxt) & (existing[at] != diagonals)
            free &= np.array([d not in added and d not in made for d in diagonals.tolist()])
            if not free.any():
                break
            score = np.where(free, _min_angles(vertices[np.stack([prev, r, nxt], axis=1)]), -1.0)
            i = int(np.argmax(score))
            diagonal = int(diagonals[i])
            ears.append((ring[i - 1], ring[i], ring[(i + 1) % len(ring)]))
            added.add(diagonal)
            ring.pop(i)
        if len(ring) > 3:
            continue
        new += ears + [(ring[0], ring[1], ring[2])]
        made |= added
        closed += 1
    if new:
        f = np.vstack([f, np.asarray(new, dtype=np.int64)])
    return f, closed


def make_manifold(
    vertices: np.ndarray, faces: np.ndarray, hole_edges: int = HOLE_EDGES
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """:func:`split_fans`, :func:`drop_fins` for what the split leaves, then
    :func:`close_holes`: vertices (``vertices`` first, then the copies) and faces ``(F', 3)
    int64`` with no edge shared by more than two faces, and the counts ``split_vertices``,
    ``dropped_faces``, ``closed_holes`` and ``added_faces``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    info = {"split_vertices": 0, "dropped_faces": 0, "closed_holes": 0, "added_faces": 0}
    if len(f):
        # the common case first: every edge with exactly two faces (a closed manifold)
        key = np.sort(_keys(_directed_edges(f)[0], len(v)))
        same = key[1:] == key[:-1]
        crowded = bool((same[1:] & same[:-1]).any())
        single = ~(np.r_[False, same] | np.r_[same, False])
        if not crowded and not single.any():
            return v, f, info
    v, f, info["split_vertices"] = split_fans(v, f)
    kept, info["dropped_faces"] = drop_fins(v, f)
    closed_faces, info["closed_holes"] = close_holes(v, kept, hole_edges)
    info["added_faces"] = int(len(closed_faces) - len(kept))
    return v, closed_faces, info
