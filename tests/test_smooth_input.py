"""The input smoothing the projection can fit instead of the raw input
(pcsnet.project.smooth_points, the pipeline's ``smooth_input``)."""

import numpy as np
import pytest

import pcsnet.project as project
from pcsnet.errors import ParameterError
from pcsnet.neighbours import spatial_order
from pcsnet.pipeline import SimplifyParams, simplify


def noisy_sphere(n: int, sigma: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    return pts + rng.normal(0.0, sigma, pts.shape)


def off_sphere(pts: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(pts, axis=1) - 1.0)


def test_smoothing_brings_noisy_points_nearer_the_surface():
    pts = noisy_sphere(20_000, 0.02)
    out = project.smooth_points(pts)
    assert out.shape == pts.shape and out.dtype == np.float64
    assert off_sphere(out).mean() < 0.5 * off_sphere(pts).mean()
    # each point moves along the surface's normal, not along it
    radial = np.abs(((out - pts) * pts).sum(axis=1) / np.linalg.norm(pts, axis=1))
    assert np.median(radial / np.maximum(np.linalg.norm(out - pts, axis=1), 1e-12)) > 0.9


def test_smoothing_in_blocks_gives_the_same_points(monkeypatch):
    pts = noisy_sphere(3_000, 0.02, seed=1)
    whole = project.smooth_points(pts, k=24)
    monkeypatch.setattr(project, "_SMOOTH_BLOCK", 200)  # 750 fits: four blocks
    np.testing.assert_array_equal(project.smooth_points(pts, k=24), whole)


def test_each_point_takes_the_fit_of_its_nearest_fitted_point():
    pts = noisy_sphere(3_000, 0.02, seed=2)
    own = project.fit_at(pts, pts, 24, spread=False).apply(pts)
    np.testing.assert_allclose(project.smooth_points(pts, k=24, every=1), own, atol=1e-12)
    # the fitted points: every fourth along the Z-order curve
    fitted = spatial_order(pts)[::4]
    out = project.smooth_points(pts, k=24, every=4)
    # a fitted point moves onto its own fit
    np.testing.assert_allclose(out[fitted], own[fitted], atol=1e-12)
    # the others onto a neighbour's: as near the surface, within a small share of the noise
    assert abs(off_sphere(out).mean() - off_sphere(own).mean()) < 0.1 * 0.02


def test_too_few_points_are_left_where_they_are():
    pts = noisy_sphere(5, 0.02)
    out = project.smooth_points(pts)
    np.testing.assert_array_equal(out, pts)
    assert out is not pts


def test_the_pipeline_smooths_noisy_input_only():
    noisy = noisy_sphere(20_000, 0.02)
    base = simplify(noisy, SimplifyParams(points=2000, seed=0))
    on = simplify(noisy, SimplifyParams(points=2000, seed=0, smooth_input="on"))
    assert base.meta["project"]["smooth_input"] is None
    assert on.meta["project"]["smooth_input"] == {"k": project.SMOOTH_K}
    # the same network points and support, fitted to the smoothed input
    assert on.meta["project"]["k"] == base.meta["project"]["k"]
    assert off_sphere(on.points).mean() < off_sphere(base.points).mean()
    clean = noisy_sphere(20_000, 0.0)
    a = simplify(clean, SimplifyParams(points=2000, seed=0))
    b = simplify(clean, SimplifyParams(points=2000, seed=0, smooth_input="on"))
    assert b.meta["project"]["smooth_input"] is None
    np.testing.assert_array_equal(a.points, b.points)


def test_a_baseline_with_the_projection_smooths_too():
    noisy = noisy_sphere(20_000, 0.02)
    params = SimplifyParams(points=2000, method="fps", project="jet", smooth_input="on")
    assert simplify(noisy, params).meta["project"]["smooth_input"] == {"k": project.SMOOTH_K}


def test_a_bad_setting_is_refused():
    with pytest.raises(ParameterError, match="smooth_input must be"):
        SimplifyParams(points=10, smooth_input="auto").check()
