"""The rim pull: points past the edge of an open surface moved back onto it.

Where a noisy input ends (an open boundary: a sheet's rim, a terrain tile's edge, a scan's
last row) its noise spreads it by about σ beyond the surface's edge, and the output's outer
row follows the spread. Before the relaxation, each point at the rim of its fit's support
(:func:`pcsnet.relax.rim_measure` above ``RIM``; outward direction o from the centroid, in
the tangent plane) gets the surface's edge along o from the input points in a strip about
it (half-width ``STRIP`` σ across o, within ``BAND`` σ of its fit's plane). A Gaussian
blur keeps the mass: with t the input's coordinate along o from the point, t_a =
−``INNER`` σ well inside the edge and ρ₀ the strip's count per unit t over the ``LENGTH`` σ
inside t_a, the edge lies at t_a + N(t > t_a) / ρ₀. A point beyond that edge moves onto it
along o, then onto its fit; the relaxation's rim hold keeps it from going out again. Only
on noisy clouds (a clean input has no blur to undo). Off by default (``--rim-pull on``);
figures in ``docs/results.md``.
"""

from __future__ import annotations

import numpy as np

from pcsnet.relax import rim_measure
from pcsnet.sampling import search_tree

RIM = 0.2  # the rim measure above which a point is at the rim of its support
STRIP = 3.0  # half-width of the strip across the outward direction, in σ
BAND = 3.0  # half-height of the strip about the fit's plane, in σ
INNER = 3.0  # t_a: the depth inside the point at which the input is taken as whole, in σ
LENGTH = 3.0  # the interior density is counted over this many σ inside t_a
MIN_INNER = 8  # fewer input points than this inside t_a: the edge is not estimated
_BLOCK = 256  # rim points per ball search


def rim_pull(points: np.ndarray, fits, surface: np.ndarray, sigma: float) -> tuple[np.ndarray, int]:
    """``points : (M, 3)`` with those past the input's edge moved onto it (see the module
    docstring), and how many moved. ``fits``: the :class:`pcsnet.project.Fits` the points lie
    on (one per point), ``surface : (N, 3)`` the input, ``sigma`` its calibrated noise. The
    points that do not move keep their coordinates to the bit."""
    pts = np.array(points, dtype=np.float64)
    if not sigma > 0 or len(pts) == 0 or len(surface) == 0:
        return pts, 0
    rel, dist, measure = rim_measure(pts, fits.centroid, fits.normal, fits.reach)
    rim = np.flatnonzero((measure > RIM) & (dist > 0))
    if not len(rim):
        return pts, 0
    surf = np.asarray(surface, dtype=np.float64)
    tree = search_tree(surf)
    # the strip reaches INNER + LENGTH σ inward, STRIP σ across, BAND σ up and down; outward
    # the input spreads a few σ past the point at most. A strip of 6σ by 3σ holds enough
    # input for the edge to come out within about 0.2σ (std) on a noisy straight edge
    reach = float(np.sqrt((INNER + LENGTH) ** 2 + STRIP**2 + BAND**2)) * sigma
    t_a = -INNER * sigma
    moved = []
    for lo in range(0, len(rim), _BLOCK):
        rows = rim[lo : lo + _BLOCK]
        for i, near in zip(rows, tree.query_ball_point(pts[rows], reach), strict=True):
            o = rel[i] / dist[i]
            n = fits.normal[i]
            x = surf[near] - pts[i]
            t = x @ o
            keep = (np.abs(x @ np.cross(n, o)) < STRIP * sigma) & (np.abs(x @ n) < BAND * sigma)
            t = t[keep]
            inner = int(((t <= t_a) & (t > t_a - LENGTH * sigma)).sum())
            if inner < MIN_INNER:
                continue
            edge = t_a + (t > t_a).sum() * (LENGTH * sigma) / inner
            if edge < 0:
                pts[i] += edge * o
                moved.append(i)
    if moved:
        rows = np.asarray(moved, dtype=np.int64)
        pts[rows] = fits.rows(rows).apply(pts[rows])
    return pts, len(moved)
