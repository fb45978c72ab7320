"""Tests of pcsnet.project on clouds made in code."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pcsnet import project as pj
from pcsnet.relax import relax
from pcsnet.sampling import sample_surface


def _sphere(n: int, seed: int) -> np.ndarray:
    """n points on the exact unit sphere (icosphere samples pushed out radially)."""
    mesh = trimesh.creation.icosphere(subdivisions=4)
    pts = sample_surface(mesh.vertices, mesh.faces, n, seed)[0]
    return pts / np.linalg.norm(pts, axis=1, keepdims=True)


def _radial(points: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(points, axis=1) - 1.0)


def _project_naive(points, surface, k, weights=None):
    """One point at a time: the same weighted quadratic fit, by numpy's lstsq."""
    out = []
    for q in points:
        d = np.linalg.norm(surface - q, axis=1)
        idx = np.argsort(d, kind="stable")[:k]
        w = np.exp(-(d[idx] ** 2) / d[idx[-1]] ** 2)
        if weights is not None:
            w = w * weights[idx]
        nb = surface[idx]
        c = (nb * w[:, None]).sum(0) / w.sum()
        cov = ((nb - c).T * w) @ (nb - c) / w.sum()
        vecs = np.linalg.eigh(cov)[1]
        n, t1, t2 = vecs[:, 0], vecs[:, 1], vecs[:, 2]
        u, v, h = (nb - c) @ t1, (nb - c) @ t2, (nb - c) @ n
        x = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], 1)
        coef = np.linalg.lstsq(x * np.sqrt(w)[:, None], h * np.sqrt(w), rcond=None)[0]
        uq, vq = (q - c) @ t1, (q - c) @ t2
        hq = np.array([uq * uq, uq * vq, vq * vq, uq, vq, 1.0]) @ coef
        out.append(c + uq * t1 + vq * t2 + hq * n)
    return np.array(out)


def test_project_matches_naive_twin():
    surf = _sphere(3000, 0) * 1.003  # off the unit sphere, so the fit is what counts
    q = _sphere(200, 1) * 1.02
    fast = pj.project(q, surf, k=24)
    np.testing.assert_allclose(fast, _project_naive(q, surf, 24), atol=1e-6)
    wts = np.random.default_rng(0).uniform(1, 5, len(surf))
    fast_w = pj.project(q, surf, k=24, weights=wts)
    np.testing.assert_allclose(fast_w, _project_naive(q, surf, 24, wts), atol=1e-6)


def test_project_puts_clean_points_back_and_keeps_tangential_place():
    surf = _sphere(20000, 2)
    rng = np.random.default_rng(3)
    q = _sphere(1000, 4)
    off = q * (1 + rng.uniform(-0.02, 0.02, (len(q), 1)))
    out = pj.project(off, surf, k=16)
    assert _radial(out).max() < 2e-4 < _radial(off).mean()
    # the move is along the normal: directions from the centre barely change
    cos = (out * off).sum(1) / np.linalg.norm(out, axis=1) / np.linalg.norm(off, axis=1)
    assert cos.min() > 1 - 1e-5


def test_noise_estimate_tracks_sigma():
    clean = _sphere(50000, 5)
    rng = np.random.default_rng(6)
    est0 = pj.estimate_noise(clean, seed=0)
    est = [pj.estimate_noise(clean + rng.normal(0, s, clean.shape), seed=0) for s in (0.005, 0.01)]
    assert est0.sigma < 0.1 * est[0].sigma
    assert 0.6 * 0.005 < est[0].sigma < 1.2 * 0.005 and 0.6 * 0.01 < est[1].sigma < 1.2 * 0.01
    assert est0.spacing > 0 and est0.radius > est0.spacing


def test_a_dense_cloud_s_noise_is_measured_on_a_subsample(monkeypatch):
    # 120K points, measured on a 15K subsample: σ as on the cloud itself, a fit's radius
    # about √8 times as large, and the estimate says how much denser the cloud is
    rng = np.random.default_rng(21)
    cloud = _sphere(120_000, 20) + rng.normal(0, 0.02, (120_000, 3))
    whole = pj.estimate_noise(cloud, seed=0, reference=0)
    sub = pj.estimate_noise(cloud, seed=0, reference=15_000)
    assert whole.density == 1.0 and sub.density == 8.0
    assert 0.9 * 0.02 < sub.calibrated_sigma() < 1.1 * 0.02
    assert 2.4 < sub.radius / whole.radius < 3.2
    assert whole.cloud_radius() == whole.radius
    # the law and the fits' radius on the whole cloud ride along; without the latter the
    # cloud's radius is the subsample's over √density
    assert sub.cloud_support == pj.support_size(whole) and whole.cloud_support == 0
    assert sub.cloud_radius() == sub.whole_radius == whole.radius
    bare = pj.NoiseEstimate(sub.sigma, sub.spacing, sub.radius, 32, 2000, density=8.0)
    assert bare.cloud_radius() == pytest.approx(sub.radius / np.sqrt(8.0))
    # the default reference is REFERENCE_POINTS, read when called; clouds up to it are
    # measured whole, as before
    monkeypatch.setattr(pj, "REFERENCE_POINTS", 15_000)
    assert pj.estimate_noise(cloud, seed=0) == sub
    assert pj.estimate_noise(cloud[:15_000], seed=0).density == 1.0
    # an old record without the density reads as the cloud itself
    record = {k: v for k, v in sub.as_dict().items() if k != "density"}
    assert pj.NoiseEstimate.from_record(record).density == 1.0


def test_the_support_grows_with_the_density_over_the_reference():
    def estimate(sigma, radius, density):
        return pj.NoiseEstimate(sigma, 0.0, radius, fit_points=32, samples=2000, density=density)

    clean, noisy = estimate(0.0001, 0.01, 8.0), estimate(0.003, 0.01, 1.0)
    assert pj.support_at_density(clean) == pj.SUPPORT_LEAST  # clean input: the least
    assert pj.support_at_density(noisy) == pj.support_size(noisy)  # at the reference: the law
    law = pj.support_size(estimate(0.003, 0.01, 4.0))
    grown = pj.SUPPORT_LEAST + (law - pj.SUPPORT_LEAST) * 4.0**pj.DENSITY_POWER
    assert pj.support_at_density(estimate(0.003, 0.01, 4.0)) == round(grown)
    # high noise: at least the points within SUPPORT_SIGMAS σ, above the grown law
    high = estimate(0.0041, 0.01, 8.0)
    sigma = high.calibrated_sigma()
    within = 32 * 8.0 * (pj.SUPPORT_SIGMAS * sigma / 0.01) ** 2
    assert pj.support_size(high) == pj.SUPPORT_MOST
    assert pj.support_at_density(high) == round(within) > pj.SUPPORT_MOST * 8.0**pj.DENSITY_POWER
    # never below the law on the whole cloud (low noise at many times the density)
    low = pj.NoiseEstimate(0.0006, 0.0, 0.01, 32, 2000, density=64.0, cloud_support=384)
    assert pj.support_at_density(low) == 384 > pj.support_at_density(estimate(0.0006, 0.01, 64.0))
    assert pj.noisy(pj.NoiseEstimate(0.0001, 0.0, 0.01, 32, 2000, density=8.0, cloud_support=40))


def test_a_dense_noisy_cloud_is_projected_with_the_support_its_density_asks(monkeypatch):
    # a cloud eight times as dense as the reference's: its support grows past the cap and
    # its points land nearer the surface than with the cap's 384 (0.0030 against 0.0037)
    rng = np.random.default_rng(23)
    cloud = _sphere(120_000, 22) + rng.normal(0, 0.04, (120_000, 3))
    q = cloud[:2000]
    capped, meta0 = pj.project_auto(q, cloud, noise=pj.estimate_noise(cloud, reference=0))
    monkeypatch.setattr(pj, "REFERENCE_POINTS", 15_000)
    dense, meta1 = pj.project_auto(q, cloud)
    assert meta0["k"] == pj.SUPPORT_MOST and meta0["density"] == 1.0
    assert meta1["density"] == 8.0 and meta1["k"] > 2 * pj.SUPPORT_MOST
    assert meta1["k_law"] == pj.support_size(pj.NoiseEstimate.from_record(meta1))
    assert _radial(dense).mean() < 0.9 * _radial(capped).mean()


def test_aggregate_keeps_the_sum():
    pts = _sphere(5000, 7)
    centres, counts = pj.aggregate(pts, 0.1)
    assert counts.sum() == len(pts) and len(centres) < len(pts)
    np.testing.assert_allclose((centres * counts[:, None]).sum(0), pts.sum(0), atol=1e-9)
    with pytest.raises(ValueError, match="cell"):
        pj.aggregate(pts, 0.0)


def test_support_grows_with_noise_and_denoises():
    clean = _sphere(60000, 8)
    q = _sphere(3000, 9)
    rng = np.random.default_rng(10)
    noisy = clean + rng.normal(0, 0.01, clean.shape)
    out0, meta0 = pj.project_auto(q * 1.01, clean)
    out1, meta1 = pj.project_auto(noisy[:3000], noisy)
    assert meta0["k"] == 12 < meta1["k"]
    assert _radial(out0).mean() < 1e-4
    assert _radial(out1).mean() < 0.3 * _radial(noisy[:3000]).mean()
    again, _ = pj.project_auto(noisy[:3000], noisy)
    np.testing.assert_array_equal(out1, again)


def test_aggregated_support_matches_the_full_fit():
    clean = _sphere(60000, 12)
    noisy = clean + np.random.default_rng(13).normal(0, 0.01, clean.shape)
    q = noisy[:2000]
    est = pj.estimate_noise(noisy)
    full = pj.project(q, noisy, 192)
    fast = pj.project_support(q, noisy, 192, est.radius)
    # the same noise left, to within a tenth
    assert abs(_radial(fast).mean() - _radial(full).mean()) < 0.1 * _radial(full).mean()


def test_pipeline_stage_is_named_switchable_and_recorded():
    from pcsnet.errors import ParameterError
    from pcsnet.pipeline import SimplifyParams, simplify

    clean = _sphere(20000, 14)
    noisy = clean + np.random.default_rng(15).normal(0, 0.01, clean.shape)
    plain = simplify(noisy, SimplifyParams(points=1000, method="fps"))
    assert "project" not in plain.meta  # auto: the baselines stay as they are
    fitted = simplify(noisy, SimplifyParams(points=1000, method="fps", project="jet"))
    assert fitted.points.shape == (1000, 3) and fitted.meta["project"]["k"] > 12
    assert "project" in fitted.timings
    assert _radial(fitted.points).mean() < 0.5 * _radial(plain.points).mean()
    with pytest.raises(ParameterError, match="project"):
        SimplifyParams(points=10, project="mls").check()


def test_no_point_flies_off_beside_a_thin_part():
    # a thin plate (two sheets 0.02 apart): a point beside its rim has all its neighbours on
    # one side; the fit may not carry it farther than its support reaches
    rng = np.random.default_rng(16)
    xy = rng.uniform(0, 1, (20000, 2))
    side = rng.integers(0, 2, 20000)
    plate = np.column_stack([xy, 0.02 * side])
    q = np.column_stack([np.full(200, 1.05), rng.uniform(0, 1, 200), rng.uniform(-0.05, 0.07, 200)])
    out = pj.project(q, plate, k=12)
    reach = cKDTree(plate).query(q, k=12)[0][:, -1]
    assert (np.linalg.norm(out - q, axis=1) <= reach + 1e-12).all()


def test_blend_takes_the_small_fit_on_thin_parts():
    # a thin noisy cylinder (radius 0.03): fits over hundreds of points straddle the tube,
    # the small-support fit does not; the blend moves the points to the small one there
    rng = np.random.default_rng(17)
    t, z = rng.uniform(0, 2 * np.pi, 60000), rng.uniform(-1, 1, 60000)
    tube = np.column_stack([0.03 * np.cos(t), 0.03 * np.sin(t), z])
    flat = np.column_stack([rng.uniform(0.2, 1.2, 60000), rng.uniform(-1, 1, 60000), z * 0])
    cloud = np.concatenate([tube, flat])
    cloud += rng.normal(0, 0.004, cloud.shape)
    q = cloud[::60]
    out, meta = pj.project_auto(q, cloud)
    assert meta["k"] > pj.GUARD_K and 0 < meta["blend"] < 1
    on_tube = np.abs(q[:, 0]) < 0.1
    r = np.hypot(out[on_tube, 0], out[on_tube, 1])
    assert (
        np.abs(r - 0.03).mean() < 0.5 * np.abs(np.hypot(q[on_tube, 0], q[on_tube, 1]) - 0.03).mean()
    )
    assert np.abs(out[~on_tube, 2]).mean() < 0.3 * np.abs(q[~on_tube, 2]).mean()


def test_network_path_projects_before_the_relaxation():
    from pcsnet.pipeline import SimplifyParams, simplify

    pts = _sphere(6000, 18) + np.random.default_rng(19).normal(0, 0.01, (6000, 3))
    on = simplify(pts, SimplifyParams(points=600, threads=1))
    off = simplify(pts, SimplifyParams(points=600, threads=1, project="none"))
    assert "project" in on.meta and "project" not in off.meta
    assert list(on.timings).index("project") < list(on.timings).index("relax")
    assert _radial(on.points).mean() < _radial(off.points).mean()


def test_blend_keeps_the_large_fit_where_the_gap_is_noise():
    # a noisy plane: the large and the small fit differ by the small one's noise everywhere,
    # which the fits' spreads predict; the blend stays with the large fits and their accuracy
    rng = np.random.default_rng(21)
    plane = np.column_stack([rng.uniform(0, 1, (80000, 2)), np.zeros(80000)])
    noisy = plane + rng.normal(0, 0.01, plane.shape)
    q = noisy[:4000]
    out, meta = pj.project_auto(q, noisy)
    assert meta["k"] > meta["guard_k"] and meta["blend"] < 0.1
    small = pj.project(q, noisy, meta["guard_k"])
    inner = (q[:, :2] > 0.1).all(1) & (q[:, :2] < 0.9).all(1)
    assert np.abs(out[inner, 2]).mean() < 0.7 * np.abs(small[inner, 2]).mean()


def test_relaxation_keeps_points_on_the_projection_fits():
    # a clean torus: the relaxation's own surface (fits to 12 output points, a coarse
    # sample) cuts its tight curvature; kept on the input's fits the points stay on it
    torus = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.3, major_sections=192, minor_sections=96
    )
    surf, _ = sample_surface(torus.vertices, torus.faces, 15000, seed=22)
    q, _ = sample_surface(torus.vertices, torus.faces, 1500, seed=23)
    q = q + np.random.default_rng(24).normal(0, 0.01, q.shape)
    out, _, fits = pj.project_auto(q, surf, with_fits=True)
    on_fits = relax(out, iterations=20, surfaces=fits.surfaces())
    on_cloud = relax(out, iterations=20)
    err = [_off_torus(x) for x in (out, on_fits, on_cloud)]
    assert err[1] < 2.5 * err[0] and err[1] < 0.75 * err[2]
    # the spacing is evened as much either way
    cv = [float(np.std(d) / np.mean(d)) for d in (_nn(on_fits), _nn(on_cloud), _nn(out))]
    assert cv[0] < 0.8 * cv[2] and cv[0] < 1.1 * cv[1]
    with pytest.raises(ValueError, match="surfaces"):
        relax(out[:-1], iterations=2, surfaces=fits.surfaces())


def _off_torus(points, major=1.0, tube=0.3):
    ring = np.hypot(points[:, 0], points[:, 1]) - major
    return float(np.abs(np.hypot(ring, points[:, 2]) - tube).mean())


def _nn(points):
    return cKDTree(points).query(points, k=2)[0][:, 1]


def test_band_keeps_a_thin_wall_to_its_sheet(monkeypatch):
    # two noisy sheets 0.03 apart: the large support reaches across; weighed by the distance
    # from a small anchor fit's plane, the far sheet counts little
    rng = np.random.default_rng(26)
    xy = rng.uniform(0, 1, (80000, 2))
    wall = np.column_stack([xy, 0.03 * rng.integers(0, 2, 80000)])
    cloud = wall + rng.normal(0, 0.003, wall.shape)
    lower = cloud[(wall[:, 2] == 0) & (xy > 0.1).all(1) & (xy < 0.9).all(1)][:3000]
    out, meta = pj.project_auto(lower, cloud)
    assert meta["k"] > pj.ANCHOR_K
    monkeypatch.setattr(pj, "BAND", 0.0)
    plain, _ = pj.project_auto(lower, cloud)
    assert np.abs(out[:, 2]).mean() < 0.5 * np.abs(plain[:, 2]).mean()
    assert np.abs(out[:, 2]).mean() < 0.5 * np.abs(lower[:, 2]).mean()


def test_calibrated_sigma_tracks_the_true_noise():
    clean = _sphere(150000, 27)
    rng = np.random.default_rng(28)
    for s in (0.005, 0.02):
        est = pj.estimate_noise(clean + rng.normal(0, s, clean.shape))
        assert 0.75 * s < est.calibrated_sigma() < 1.3 * s


def test_nothing_to_fit_moves_nothing():
    surf = _sphere(2000, 29)
    empty, meta, fits = pj.project_auto(np.zeros((0, 3)), surf, with_fits=True)
    assert empty.shape == (0, 3) and fits is None and meta["median_shift"] == 0.0
    q = _sphere(10, 30) * 1.1
    out, meta = pj.project_auto(q, surf[:5])
    np.testing.assert_array_equal(out, q)


@pytest.mark.parametrize("k", [96, 384])
def test_spread_predicts_the_scatter_of_the_fitted_height(k):
    # a plane with noise along its normal, redrawn: the standard deviation of the fitted
    # height at one point matches the predicted spread (raw points at k = 96, count-weighted
    # cell centroids at k = 384), the noise well under the support's radius
    rng = np.random.default_rng(31)
    plane = np.column_stack([rng.uniform(0, 1, (40000, 2)), np.zeros(40000)])
    at = np.array([[0.5, 0.5, 0.0]])
    radius = cKDTree(plane).query(at, k=33)[0][0, -1]
    heights, spreads = [], []
    for i in range(200):
        cloud = plane + np.random.default_rng(100 + i).normal(0, 0.002, plane.shape) * [0, 0, 1]
        fits = pj.fit_support(at, cloud, k, radius)
        heights.append(fits.apply(at)[0, 2])
        spreads.append(fits.spread[0])
    assert np.std(heights) / 0.002 == pytest.approx(np.mean(spreads), rel=0.15)


def test_second_pass_starts_from_the_first_passes_output(monkeypatch):
    # a variance scale above REPASS_SCALE runs the projection again from the moved points
    rng = np.random.default_rng(41)
    cloud = _sphere(20000, 42) + rng.normal(0, 0.02, (20000, 3))
    q = _sphere(1000, 43) + rng.normal(0, 0.01, (1000, 3))
    monkeypatch.setattr(pj, "REPASS_SCALE", float("inf"))
    once, meta1 = pj.project_auto(q, cloud)
    twice_by_hand, _ = pj.project_auto(once, cloud)
    assert meta1["passes"] == 1
    monkeypatch.setattr(pj, "REPASS_SCALE", 0.0)
    twice, meta2 = pj.project_auto(q, cloud)
    assert meta2["passes"] == 2 and meta2["first_blend_scale"] == meta1["blend_scale"]
    np.testing.assert_allclose(twice, twice_by_hand, rtol=0, atol=1e-12)
    assert _radial(twice).mean() <= _radial(once).mean() * 1.05


def test_second_pass_scale_is_capped_where_the_large_fit_is_biased(monkeypatch):
    # two noisy sheets 7.5σ apart and nothing else: the large fits lean across to the far
    # sheet everywhere, so the median gap between the fits is bias, not noise the variance
    # model missed; the second pass starts on the surface and holds its scale to
    # SECOND_PASS_SCALE, so the blend follows the small fits to the nearer sheet, and the
    # relaxation keeps the small fits where the blend took them
    rng = np.random.default_rng(45)
    xy = rng.uniform(0, 1, (80000, 2))
    wall = np.column_stack([xy, 0.03 * rng.integers(0, 2, 80000)])
    cloud = wall + rng.normal(0, 0.004, wall.shape)
    q = cloud[::40]
    inner = (q[:, :2] > 0.1).all(1) & (q[:, :2] < 0.9).all(1)

    def err(p):
        return np.minimum(np.abs(p[inner, 2]), np.abs(p[inner, 2] - 0.03)).mean()

    capped, meta, fits = pj.project_auto(q, cloud, with_fits=True)
    assert meta["passes"] == 2 and meta["first_blend_scale"] > pj.REPASS_SCALE
    assert meta["second_gap_scale"] > pj.SECOND_PASS_NOISE
    assert meta["blend_scale"] == pj.SECOND_PASS_SCALE
    assert fits.reach.min() < 0.75 * fits.reach.max()
    monkeypatch.setattr(pj, "SECOND_PASS_SCALE", float("inf"))
    free, meta_free = pj.project_auto(q, cloud)
    assert meta_free["blend_scale"] > 1.5 and meta_free["blend"] < meta["blend"]
    assert err(capped) < 0.8 * err(free) and err(capped) < 0.6 * err(q)


def test_a_noise_bound_second_pass_keeps_the_relaxation_on_the_large_fits(monkeypatch):
    # a second pass whose gap asks for a scale within SECOND_PASS_NOISE ran because the small
    # fits meet noise of the order of their radius: their tilt would carry relaxed points off, so
    # every point keeps the large fit (shifted by the blend)
    rng = np.random.default_rng(47)
    sphere = _sphere(60000, 48)
    cloud = sphere + rng.normal(0, 0.03, sphere.shape)
    q = sphere[::20] + rng.normal(0, 0.05, (3000, 3))
    monkeypatch.setattr(pj, "REPASS_SCALE", 0.0)
    out, meta, fits = pj.project_auto(q, cloud, with_fits=True)
    assert meta["passes"] == 2 and meta["second_gap_scale"] <= pj.SECOND_PASS_NOISE
    small = pj.fit_support(out, cloud, meta["guard_k"], meta["radius"])
    assert fits.reach.min() > small.reach.max()
    on_large = relax(out, iterations=30, surfaces=fits.surfaces())
    on_small = relax(out, iterations=30, surfaces=small.surfaces())
    assert _radial(on_large).mean() < 0.85 * _radial(on_small).mean()


def _numpy_fit(monkeypatch, *args):
    """pj._fit through the NumPy arithmetic, whether or not the C build is there."""
    with monkeypatch.context() as m:
        m.setattr(pj, "_NATIVE", None)
        return pj._fit(*args)


@pytest.mark.skipif(pj._NATIVE is None, reason="pcsnet._fits not built")
@pytest.mark.parametrize("k", [6, 24, 64, 200])
def test_native_fits_match_the_numpy_arithmetic(monkeypatch, k):
    """The C build gives the NumPy version's fits to rounding: the same centroids, normals
    (up to sign), heights at query points, spreads, with and without noise weights, on
    curved, flat and near-collinear neighbourhoods far from the origin."""
    rng = np.random.default_rng(k)
    b = 300
    nb = rng.normal(size=(b, k, 3)) * [1.0, 0.7, 0.05] + rng.normal(size=(b, 1, 3)) * 5
    nb[:, :, 2] += 0.3 * nb[:, :, 0] ** 2
    nb[:100, :, 2] = 7.0  # flat
    nb[100:150, :, 1:] = 1e-9 * rng.normal(size=(50, k, 2))  # nearly on a line
    w = rng.uniform(0.1, 1.0, (b, k))
    at = nb[:, 0] + 0.01
    q = nb[:, 1] + 0.02
    for noise in (None, rng.uniform(0.5, 2.0, (b, k))):
        want = _numpy_fit(monkeypatch, nb, w, False, at, noise)
        got = pj._fit(nb, w, False, at, noise)
        np.testing.assert_allclose(got[0], want[0], atol=1e-12)
        np.testing.assert_allclose(np.abs((got[2] * want[2]).sum(axis=1)), 1.0, atol=1e-9)
        fits = [pj.Fits(r[0], r[1], r[2], r[3], np.full(b, np.inf), r[5]) for r in (want, got)]
        np.testing.assert_allclose(fits[1].apply(q), fits[0].apply(q), atol=1e-9)
        np.testing.assert_allclose(got[5], want[5], rtol=1e-7, atol=1e-12)
    plain = pj._fit(nb, w, False)
    assert plain[4] is None and plain[5] is None
    np.testing.assert_allclose(plain[3], got[3], atol=1e-12)


@pytest.mark.skipif(pj._NATIVE is None, reason="pcsnet._fits not built")
def test_projection_is_the_same_with_the_native_fits(monkeypatch):
    """The whole projection (anchor, band, blend) lands the points in the same places with
    the C build and with NumPy."""
    rng = np.random.default_rng(3)
    surf = _sphere(30000, 4) + rng.normal(0.0, 0.01, (30000, 3))
    q = _sphere(3000, 5) * 1.01
    fast = pj.project_auto(q, surf)[0]
    with monkeypatch.context() as m:
        m.setattr(pj, "_NATIVE", None)
        slow = pj.project_auto(q, surf)[0]
    np.testing.assert_allclose(fast, slow, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_fit_averaging_lowers_the_error_where_the_support_is_capped(seed):
    """On a sphere with 3% noise the support reaches its cap; the mean of the neighbours'
    fits lies nearer the surface than each point's own (measured: 0.83-0.85 of the error),
    and every point stays on its own fit, shifted with it."""
    rng = np.random.default_rng(seed)
    cloud = _sphere(40000, seed) + rng.normal(0, 0.03, (40000, 3))
    q = _sphere(2000, seed + 10) * (1 + rng.normal(0, 0.01, (2000, 1)))
    out, meta, fits = pj.project_auto(q, cloud, with_fits=True)
    assert meta["k"] == pj.SUPPORT_MOST
    start = out.copy()
    moved, record = pj.fit_average(out, fits, meta)
    assert record["k"] == pj.AVERAGE_K and record["median_shift"] > 0
    assert _radial(moved).mean() < 0.9 * _radial(start).mean()
    shift = np.linalg.norm(moved - start, axis=1)
    assert np.median(shift) == pytest.approx(record["median_shift"], rel=1e-9)
    stays = np.linalg.norm(fits.apply(moved) - moved, axis=1) < 1e-9
    assert stays.mean() > 0.99


def test_fit_averaging_keeps_the_faces_of_a_thin_plate_apart():
    """Two faces 0.04 apart with noise 0.004: the fits of the far face are parallel to the
    near one's, and only the height gate keeps them out of the mean (without it the share
    of points in the plate's middle rose from 7% to 38%)."""
    rng = np.random.default_rng(3)
    t, n, m = 0.04, 60000, 6000
    faces = np.where(rng.random(n) < 0.5, t / 2, -t / 2)
    cloud = np.column_stack([rng.uniform(-1, 1, (n, 2)), faces])
    cloud += rng.normal(0, 0.004, cloud.shape)
    side = np.where(rng.random(m) < 0.5, t / 2, -t / 2)
    q = np.column_stack([rng.uniform(-0.9, 0.9, (m, 2)), side + rng.normal(0, 0.004, m)])
    out, meta, fits = pj.project_auto(q, cloud, with_fits=True)
    moved, _ = pj.fit_average(out, fits, meta, "on")

    def error(p):
        return np.abs(np.abs(p[:, 2]) - t / 2).mean()

    def middle(p):
        return np.mean(np.abs(p[:, 2]) < t / 4)

    assert error(moved) < error(out)
    assert middle(moved) <= middle(out) + 0.01


def test_fit_averaging_is_switchable_and_runs_on_noisy_input_only():
    """``fit_average``: auto runs it where the projection's support reached its cap (noisy
    input) and not on clean input; on and off force it; the record names it."""
    from pcsnet.errors import ParameterError
    from pcsnet.pipeline import SimplifyParams, simplify

    clean = _sphere(20000, 21)
    noisy = clean + np.random.default_rng(22).normal(0, 0.05, clean.shape)
    runs = {}
    for name, cloud, setting in (
        ("clean", clean, "auto"),
        ("clean-on", clean, "on"),
        ("noisy", noisy, "auto"),
        ("noisy-off", noisy, "off"),
    ):
        params = SimplifyParams(points=1000, method="fps", project="jet", fit_average=setting)
        runs[name] = simplify(cloud, params)
    assert runs["clean"].meta["project"]["fit_average"] is None
    assert runs["clean-on"].meta["project"]["fit_average"]["k"] == pj.AVERAGE_K
    assert runs["noisy"].meta["project"]["fit_average"]["median_shift"] > 0
    assert runs["noisy-off"].meta["project"]["fit_average"] is None
    assert _radial(runs["noisy"].points).mean() < _radial(runs["noisy-off"].points).mean()
    with pytest.raises(ParameterError, match="fit_average"):
        SimplifyParams(points=10, fit_average="always").check()


@pytest.mark.skipif(
    pj._NATIVE is None or not hasattr(pj._NATIVE, "heights"), reason="pcsnet._fits not built"
)
def test_native_fit_averaging_matches_the_numpy_arithmetic(monkeypatch):
    """The C heights give the NumPy loop's shifts to rounding, with spreads (the height gate)
    and without (normals only), on a noisy sphere and on a thin plate, whose far face the
    gate keeps out."""
    import dataclasses

    rng = np.random.default_rng(8)
    sphere = _sphere(30000, 9) + rng.normal(0, 0.03, (30000, 3))
    plate = np.column_stack(
        [rng.uniform(-1, 1, (30000, 2)), np.where(rng.random(30000) < 0.5, 0.02, -0.02)]
    )
    plate += rng.normal(0, 0.004, plate.shape)
    for cloud, q in ((sphere, _sphere(3000, 10)), (plate, plate[rng.choice(30000, 3000)])):
        out, _, fits = pj.project_auto(q, cloud, with_fits=True)
        for spread in (fits.spread, None):
            shifts = []
            for native in (pj._NATIVE, None):
                f = dataclasses.replace(fits, coef=fits.coef.copy(), spread=spread)
                with monkeypatch.context() as m:
                    m.setattr(pj, "_NATIVE", native)
                    shifts.append(pj.average_heights(out, f, 0.01)[1])
            assert np.abs(shifts[0]).max() > 0
            np.testing.assert_allclose(shifts[0], shifts[1], rtol=0, atol=1e-12)


@pytest.mark.skipif(
    pj._NATIVE is None or not hasattr(pj._NATIVE, "heights"), reason="pcsnet._fits not built"
)
def test_native_heights_refuse_bad_arguments():
    """A neighbour index outside the table or a buffer of the wrong size is a ValueError,
    not a read past the arrays."""
    z = np.zeros
    args = (z(80), z(6), z(6), z(6), None)
    with pytest.raises(ValueError, match="outside the table"):
        pj._NATIVE.heights(2, 3, 4, *args, np.full(6, 9, dtype=np.int64), 0, 0.1, 0.9, 3.0, z(2))
    with pytest.raises(ValueError, match="table: expected 80"):
        pj._NATIVE.heights(2, 3, 4, z(79), *args[1:], z(6, dtype=np.int64), 0, 0.1, 0.9, 3.0, z(2))


@pytest.mark.skipif(
    pj._NATIVE is None or not hasattr(pj._NATIVE, "fit_near"), reason="pcsnet._fits not built"
)
@pytest.mark.parametrize("counted", [False, True])
def test_fits_read_from_the_search_match_the_gathered_ones(monkeypatch, counted):
    """fit_near (neighbourhoods read from the surface by index, weights and the anchor band
    in C) gives the fits of a gather, _fit_rows and _band_weights, for a prefix of the
    neighbour lists too (the inner fits)."""
    rng = np.random.default_rng(11)
    surf = _sphere(20000, 12) + rng.normal(0.0, 0.01, (20000, 3))
    at = _sphere(500, 13) * 1.005
    dist, idx = cKDTree(surf).query(at, k=40)
    counts = rng.integers(1, 6, len(surf)).astype(np.float64) if counted else None
    anchor = pj.fit_at(at, surf, 24, spread=False)
    for k, anc, band, where in ((40, anchor, 0.02, at), (24, None, 0.0, None)):
        got = pj._fit_near(surf, idx, dist, k, counts, anc, band, where)
        nb = surf[idx[:, :k]]
        extra = None if anc is None else pj._band_weights(nb, anc, slice(0, len(at)), band)
        with monkeypatch.context() as m:
            m.setattr(pj, "_NATIVE", None)
            want = pj._fit_rows(nb, dist[:, :k], idx[:, :k], counts, extra, where)
        np.testing.assert_allclose(got[0], want[0], atol=1e-12)
        np.testing.assert_allclose(np.abs((got[2] * want[2]).sum(axis=1)), 1.0, atol=1e-9)
        fits = [pj.Fits(r[0], r[1], r[2], r[3], r[4], r[5]) for r in (want, got)]
        np.testing.assert_allclose(fits[1].apply(at), fits[0].apply(at), atol=1e-9)
        assert np.array_equal(got[4], want[4])
        if where is None:
            assert got[5] is None
        else:
            np.testing.assert_allclose(got[5], want[5], rtol=1e-7, atol=1e-12)
    bad = idx.copy()
    bad[3, 5] = len(surf)
    with pytest.raises(ValueError, match="outside surf"):
        pj._fit_near(surf, bad, dist, 40, counts)


@pytest.mark.skipif(
    pj._NATIVE is None or not hasattr(pj._NATIVE, "cell_ranks"), reason="pcsnet._fits not built"
)
@pytest.mark.parametrize("cell", [0.003, 0.05, 3.0])
def test_cell_centroids_are_the_same_to_the_bit_from_the_c_build(monkeypatch, cell):
    rng = np.random.default_rng(14)
    pts = np.concatenate([_sphere(50000, 15) * 2.0 + 7.0, rng.normal(-3.0, 0.1, (100, 3))])
    got = pj.aggregate(pts, cell)
    with monkeypatch.context() as m:
        m.setattr(pj, "_NATIVE", None)
        want = pj.aggregate(pts, cell)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert got[1].sum() == len(pts)
