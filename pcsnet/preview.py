"""Before/after pictures rendered offscreen (matplotlib's Agg canvas: no display needed):
the input points, the output points coloured by their nearest-neighbour spacing, and the
mesh when one was made, side by side in one PNG seen from the same viewpoint.

matplotlib is optional (``pip install -e .[viz]``): it is imported only when a picture is
drawn, and its absence is a :class:`~pcsnet.errors.DependencyError`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pcsnet.errors import DependencyError
from pcsnet.sampling import nearest_neighbour_spacing

MISSING = "pictures need matplotlib: pip install -e .[viz]"
VIEW = {"elev": 28.0, "azim": -60.0}  # the same viewpoint in every panel


def require_matplotlib() -> None:
    """Raise :class:`DependencyError` (one line saying what to install) without matplotlib."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise DependencyError(MISSING) from None


def _points(name: str, array: np.ndarray | None) -> np.ndarray:
    pts = np.asarray(array, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N > 0, got {pts.shape}")
    return pts


def _marker_size(n: int) -> float:
    # area in points² so that n markers cover a panel about evenly
    return float(np.clip(6000.0 / max(n, 1), 0.05, 12.0))


def _frame(ax, centre: np.ndarray, half: float, title: str) -> None:
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.35)
    ax.view_init(**VIEW)
    ax.set_axis_off()
    ax.set_title(title, fontsize=11)


def _shaded(vertices: np.ndarray, faces: np.ndarray, azim: float, elev: float) -> np.ndarray:
    """(F, 4) RGBA face colours from a light at the viewer's side (two-sided Lambert)."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    a, e = np.radians(azim + 30.0), np.radians(elev + 25.0)
    light = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    lambert = np.abs(normal @ light)
    grey = 0.35 + 0.6 * lambert
    base = np.array([0.78, 0.82, 0.9])
    return np.column_stack([grey[:, None] * base, np.ones(len(faces))])


def render_preview(
    path: str | Path,
    input_points: np.ndarray,
    output_points: np.ndarray,
    faces: np.ndarray | None = None,
    mesh_vertices: np.ndarray | None = None,
    *,
    max_input: int = 20_000,
    seed: int = 0,
    dpi: int = 110,
) -> Path:
    """Write a before/after PNG to ``path`` and return it.

    ``input_points : (N, 3)`` (a random ``max_input`` of them are drawn, chosen with
    ``seed``), ``output_points : (M, 3)`` (coloured by nearest-neighbour spacing relative to
    its mean), optional ``faces : (F, 3) int`` indexing ``mesh_vertices : (V, 3)``. Two panels
    without a mesh, three with one. The file is written atomically (a sibling, then a rename).
    """
    require_matplotlib()
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"preview must be a .png file, got {path.name}")
    inp = _points("input_points", input_points)
    out = _points("output_points", output_points)
    mesh = faces is not None
    if mesh:
        verts = _points("mesh_vertices", mesh_vertices)
        tris = np.asarray(faces)
        if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
            raise ValueError(f"faces must be (F, 3) integers, got {tris.shape} {tris.dtype}")
        if len(tris) and (tris.min() < 0 or tris.max() >= len(verts)):
            raise ValueError(f"faces index outside the {len(verts)} mesh vertices")

    lo, hi = inp.min(axis=0), inp.max(axis=0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-12) * 0.92
    drawn = inp
    if len(inp) > max_input:
        pick = np.random.default_rng(seed).choice(len(inp), max_input, replace=False)
        drawn = inp[np.sort(pick)]

    panels = 3 if mesh else 2
    fig = Figure(figsize=(4.6 * panels, 4.8), dpi=dpi, layout="constrained")
    axes = [fig.add_subplot(1, panels, i + 1, projection="3d") for i in range(panels)]

    shown = f"{len(drawn):,} of {len(inp):,}" if len(drawn) < len(inp) else f"{len(inp):,}"
    axes[0].scatter(*drawn.T, s=_marker_size(len(drawn)), c="#3d4350", linewidths=0)
    _frame(axes[0], centre, half, f"input: {shown} points")

    spacing = nearest_neighbour_spacing(out) if len(out) > 1 else np.ones(1)
    rel = spacing / max(float(spacing.mean()), 1e-300)
    dots = axes[1].scatter(
        *out.T, s=_marker_size(len(out)) * 1.6, c=rel, cmap="viridis", vmin=0.5, vmax=1.5
    )
    dots.set_linewidths(0)
    cv = float(spacing.std() / max(float(spacing.mean()), 1e-12))
    _frame(axes[1], centre, half, f"output: {len(out):,} points (spacing CV {cv:.3f})")
    bar = fig.colorbar(dots, ax=axes[1], shrink=0.55, pad=0.0)
    bar.set_label("nearest-neighbour spacing / mean", fontsize=8)

    if mesh:
        colours = _shaded(verts, tris, VIEW["azim"], VIEW["elev"])
        poly = Poly3DCollection(verts[tris], facecolors=colours, edgecolors="#3c4454")
        poly.set_linewidth(0.15)
        axes[2].add_collection3d(poly)
        _frame(axes[2], centre, half, f"mesh: {len(tris):,} triangles")

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fig.savefig(tmp, format="png", dpi=dpi)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
