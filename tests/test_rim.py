"""The rim pull (pcsnet.rim): points past the edge of a noisy open surface go back onto it."""

from __future__ import annotations

import numpy as np
import pytest

from pcsnet.errors import ParameterError
from pcsnet.pipeline import SimplifyParams, simplify
from pcsnet.project import fit_at
from pcsnet.rim import rim_pull

SIGMA = 0.02


def noisy_square(n: int = 60_000, sigma: float = SIGMA, seed: int = 0) -> np.ndarray:
    """A flat square sheet [-1, 1]² at z = 0 with isotropic Gaussian noise of std ``sigma``:
    its open boundary is blurred by the noise as much as its height."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]
    return pts + rng.normal(0.0, sigma, pts.shape)


def test_points_past_the_edge_move_onto_it_and_the_others_keep_their_bits():
    surface = noisy_square()
    # a row past the edge x = 1 (where the noise spreads the input), a row on it, and
    # interior points, all on the plane
    y = np.linspace(-0.6, 0.6, 13)
    past = np.c_[np.full_like(y, 1.0 + 1.5 * SIGMA), y, np.zeros_like(y)]
    on = np.c_[np.full_like(y, 1.0), y, np.zeros_like(y)]
    inside = np.c_[np.full_like(y, 0.2), y, np.zeros_like(y)]
    points = np.concatenate([past, on, inside])
    fits = fit_at(points, surface, 384)
    out, moved = rim_pull(points, fits, surface, SIGMA)
    assert moved >= len(past)
    # the rows past and on the edge end near it (the edge estimate counts the input in a
    # strip: its scatter is a fraction of σ); none is pushed far inside
    off = out[:26, 0] - 1.0
    assert np.all(np.abs(off) < 0.8 * SIGMA)
    assert abs(off.mean()) < 0.2 * SIGMA
    # the interior points are not at a rim: untouched
    np.testing.assert_array_equal(out[26:], inside)
    # the moved points stay on their fits (the plane, within the fits' noise)
    assert np.all(np.abs(out[:, 2]) < 0.5 * SIGMA)


def test_clean_input_or_no_rim_leaves_every_point():
    surface = noisy_square(sigma=0.0)
    y = np.linspace(-0.5, 0.5, 5)
    points = np.c_[np.full_like(y, 1.0), y, np.zeros_like(y)]
    fits = fit_at(points, surface, 24)
    out, moved = rim_pull(points, fits, surface, 0.0)
    assert moved == 0
    np.testing.assert_array_equal(out, points)


def test_the_pipeline_pulls_the_outer_row_of_a_noisy_sheet_in_only_when_asked():
    cloud = noisy_square(40_000, seed=1)
    base = simplify(cloud, SimplifyParams(points=2000, seed=0))
    pulled = simplify(cloud, SimplifyParams(points=2000, seed=0, rim_pull="on"))
    assert "rim_pull" not in base.meta and "rim_pull" not in base.timings
    info = pulled.meta["rim_pull"]
    assert info["noisy"] and info["moved"] > 0
    assert "rim_pull" in pulled.timings

    # the output's overshoot past the square's edges (the median of the outermost points
    # along each side) shrinks
    def overshoot(p: np.ndarray) -> float:
        edge = np.abs(p[:, :2]).max(axis=1)
        return float(np.median(np.sort(edge)[-100:]) - 1.0)

    assert overshoot(pulled.points) < overshoot(base.points) - 0.25 * SIGMA
    assert len(pulled.points) == 2000


def test_the_setting_is_checked():
    with pytest.raises(ParameterError, match="rim_pull must be"):
        SimplifyParams(points=10, rim_pull="auto").check()
