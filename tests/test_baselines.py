"""Tests of pcsnet.baselines on small clouds made in code."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pcsnet import baselines
from pcsnet.errors import DependencyError, ParameterError
from pcsnet.sampling import sample_surface, spacing_cv

SUBSAMPLERS = ["random", "fps", "voxel", "pdisk"]
SEEDED = ["random", "fps", "pdisk"]  # output changes with the seed on a typical cloud


def _sphere(n: int, seed: int = 0, subdivisions: int = 4) -> np.ndarray:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return sample_surface(mesh.vertices, mesh.faces, n, seed)[0]


@pytest.fixture(scope="module")
def sphere() -> np.ndarray:
    return _sphere(5000)


@pytest.fixture(scope="module")
def torus() -> np.ndarray:
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    return sample_surface(mesh.vertices, mesh.faces, 4000, 1)[0]


@pytest.fixture(scope="module")
def noisy_plane() -> np.ndarray:
    rng = np.random.default_rng(2)
    xy = rng.random((3000, 2))
    return np.column_stack([xy, 0.005 * rng.standard_normal(3000)])


@pytest.fixture(scope="module")
def duplicated() -> np.ndarray:
    """600 distinct points, each repeated 5 times, shuffled."""
    base = _sphere(600, seed=3)
    return np.random.default_rng(4).permutation(np.repeat(base, 5, axis=0))


def _nearest_distance(queries: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    return cKDTree(cloud).query(queries)[0]


def _radial_rms(points: np.ndarray) -> float:
    return float(np.sqrt(((np.linalg.norm(points, axis=1) - 1.0) ** 2).mean()))


@pytest.mark.parametrize("name", SUBSAMPLERS)
@pytest.mark.parametrize("cloud", ["sphere", "torus", "noisy_plane"])
def test_subsamplers_exact_count_and_subset(name, cloud, request):
    pts = request.getfixturevalue(cloud)
    n = len(pts)
    for m in (1, 7, 400, n - 1, n):
        out = baselines.BASELINES[name](pts, m, seed=0)
        assert out.shape == (m, 3) and out.dtype == np.float64
        assert np.isfinite(out).all()
        assert _nearest_distance(out, pts).max() == 0.0  # rows are input points
        if m < n:
            assert len(np.unique(out, axis=0)) == m or name == "random"


@pytest.mark.parametrize("name", SUBSAMPLERS)
def test_duplicated_cloud(name, duplicated):
    for m in (300, 600, 1000, len(duplicated) - 1):
        out = baselines.BASELINES[name](duplicated, m, seed=1)
        assert out.shape == (m, 3) and np.isfinite(out).all()
        distinct = len(np.unique(out, axis=0))
        if name != "random":  # a fill repeats points only once all 600 are used
            assert distinct == min(m, 600)


@pytest.mark.parametrize("name", SUBSAMPLERS)
def test_tiny_cloud(name):
    pts = _sphere(20, seed=14)
    for m in (1, 2, 5, 19, 20):
        out = baselines.BASELINES[name](pts, m, seed=0)
        assert out.shape == (m, 3) and _nearest_distance(out, pts).max() == 0.0


@pytest.mark.parametrize("name", SUBSAMPLERS)
def test_same_seed_same_output(name, torus):
    a = baselines.BASELINES[name](torus, 300, seed=5)
    b = baselines.BASELINES[name](torus, 300, seed=5)
    np.testing.assert_array_equal(a, b)
    if name in SEEDED:
        c = baselines.BASELINES[name](torus, 300, seed=6)
        assert not np.array_equal(np.sort(a, axis=0), np.sort(c, axis=0))


def test_regular_samplers_beat_random_spacing(sphere):
    cv = {name: spacing_cv(baselines.BASELINES[name](sphere, 500, seed=0)) for name in SUBSAMPLERS}
    assert cv["fps"] < 0.5 * cv["random"]
    assert cv["pdisk"] < 0.5 * cv["random"]
    assert cv["voxel"] < cv["random"]


def test_poisson_disk_matches_naive_twin():
    pts = _sphere(2000, seed=7)
    radius = 0.15
    fast = baselines.poisson_disk_indices(pts, radius, seed=0)
    slow = baselines.poisson_disk_indices_naive(pts, radius, seed=0)
    for sel in (fast, slow):
        kept = pts[sel]
        assert cKDTree(kept).query(kept, k=2)[0][:, 1].min() >= radius  # disc property
        assert _nearest_distance(pts, kept).max() < radius  # maximal: every point covered
    assert abs(len(fast) - len(slow)) < 0.1 * len(slow)


def test_poisson_disk_radius_search_lands_near_m(sphere, monkeypatch):
    counts: list[int] = []
    inner = baselines.poisson_disk_indices

    def recording(points, radius, seed):
        sel = inner(points, radius, seed)
        counts.append(len(sel))
        return sel

    monkeypatch.setattr(baselines, "poisson_disk_indices", recording)
    for m in (50, 500, 4000, 4990):
        counts.clear()
        assert len(baselines.poisson_disk(sphere, m, seed=0)) == m
        assert m <= counts[-1] <= 1.02 * m  # the search stopped inside the tolerance
        assert len(counts) <= 8


def test_voxel_indices_match_naive_grouping():
    rng = np.random.default_rng(8)
    pts = rng.random((1500, 3))
    size = 0.13
    fast = baselines.voxel_indices(pts, size)
    cells: dict[tuple, list[int]] = {}
    for i, key in enumerate(map(tuple, np.floor((pts - pts.min(axis=0)) / size).astype(int))):
        cells.setdefault(key, []).append(i)
    slow = []
    for members in cells.values():
        centroid = pts[members].mean(axis=0)
        slow.append(members[int(np.argmin(((pts[members] - centroid) ** 2).sum(axis=1)))])
    np.testing.assert_array_equal(fast, np.sort(slow))


@pytest.mark.parametrize("name", list(baselines.BASELINES))
def test_input_validation(name, sphere):
    fn = baselines.BASELINES[name]
    small = sphere[:50]
    for bad_m in (0, -3, 51):
        with pytest.raises(ParameterError, match=r"m must be in \[1, 50\]"):
            fn(small, bad_m)
    for bad_m in (2.5, True):
        with pytest.raises(ParameterError, match="integer"):
            fn(small, bad_m)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        fn(small[:, :2], 5)
    with pytest.raises(ValueError, match="finite"):
        fn(np.vstack([small, [[np.nan, 0, 0]]]), 5)


def test_registry_and_availability():
    assert list(baselines.BASELINES) == [
        "random",
        "fps",
        "voxel",
        "pdisk",
        "wlop",
        "jetwlop",
        "ms",
    ]
    available = baselines.available_baselines()
    assert available[:4] == SUBSAMPLERS
    assert set(available) <= set(baselines.BASELINES)


@pytest.mark.parametrize(
    ("name", "module", "hint"),
    [
        ("wlop", "CGAL.CGAL_Point_set_processing_3", "pcsnet\\[wlop\\]"),
        ("jetwlop", "CGAL.CGAL_Point_set_processing_3", "pcsnet\\[wlop\\]"),
        ("ms", "open3d", "open3d"),
    ],
)
def test_missing_dependency_is_one_readable_error(name, module, hint, sphere, monkeypatch):
    monkeypatch.setitem(sys.modules, module, None)  # makes the lazy import fail
    with pytest.raises(DependencyError, match=hint):
        baselines.BASELINES[name](sphere, 100)


def test_orient_normals_consistent_on_torus(torus):
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    pts, face = sample_surface(mesh.vertices, mesh.faces, 3000, 9)
    truth = mesh.face_normals[face]
    flipped = truth * np.random.default_rng(0).choice([-1.0, 1.0], size=(len(pts), 1))
    oriented = baselines.orient_normals(pts, flipped)
    assert ((oriented * truth).sum(axis=1) > 0).mean() > 0.99  # outward, not just consistent


# --- WLOP (cgal bindings) ---------------------------------------------------------------


@pytest.fixture(scope="module")
def noisy_sphere() -> np.ndarray:
    pts = _sphere(8000, seed=10)
    return pts * (1.0 + 0.01 * np.random.default_rng(11).standard_normal(len(pts)))[:, None]


def test_wlop_denoises_and_records_params(noisy_sphere):
    pytest.importorskip("CGAL.CGAL_Point_set_processing_3")
    m = 800
    out, params = baselines.wlop_with_params(noisy_sphere, m, seed=0)
    assert out.shape == (m, 3) and np.isfinite(out).all()
    assert _radial_rms(out) < 0.7 * _radial_rms(noisy_sphere)  # input noise: 0.01
    assert params.output_count == m  # CGAL's own count already hit m
    assert params.number_of_iterations == 35 and params.require_uniform_sampling is False
    ratio = np.sqrt(len(noisy_sphere) / m)
    assert params.neighbor_radius == pytest.approx(2 * params.average_spacing * ratio)
    assert abs(params.select_percentage - 10.0) < 0.01
    assert spacing_cv(out) < 0.5 * spacing_cv(baselines.random_subset(noisy_sphere, m))
    np.testing.assert_array_equal(out, baselines.wlop(noisy_sphere, m, seed=0))
    other = baselines.wlop(noisy_sphere, m, seed=1)
    assert not np.allclose(np.sort(out, axis=0), np.sort(other, axis=0))


def test_wlop_exact_count_extremes(duplicated):
    pytest.importorskip("CGAL.CGAL_Point_set_processing_3")
    pts = _sphere(400, seed=12)
    for cloud, m in ((pts, 1), (pts, 399), (pts, 400), (duplicated[:500], 450)):
        out, _ = baselines.wlop_with_params(cloud, m, seed=0, number_of_iterations=3)
        assert out.shape == (m, 3) and np.isfinite(out).all()
        if m > 1:  # a single WLOP sample moves to the cloud's L1 median, off the surface
            assert np.abs(np.linalg.norm(out, axis=1) - 1).max() < 0.1


def test_jet_smooth_keeps_order_and_denoises(noisy_sphere):
    pytest.importorskip("CGAL.CGAL_Point_set_processing_3")
    shifted = noisy_sphere * 3.0 + 7.0  # smoothing runs in the unit-sphere frame
    smooth, params = baselines.jet_smooth(shifted, k=48)
    smooth = (smooth - 7.0) / 3.0
    assert smooth.shape == noisy_sphere.shape and np.isfinite(smooth).all()
    assert params.k == 48 and params.degree_fitting == 2 and params.degree_monge == 2
    # each point moves along its normal by about the noise, not to another point's place
    assert np.linalg.norm(smooth - noisy_sphere, axis=1).max() < 0.05
    assert _radial_rms(smooth) < 0.5 * _radial_rms(noisy_sphere)
    with pytest.raises(ParameterError, match="k must be"):
        baselines.jet_smooth(noisy_sphere[:10], k=48)


def test_jetwlop_beats_wlop_on_noise_and_is_seeded(noisy_sphere):
    pytest.importorskip("CGAL.CGAL_Point_set_processing_3")
    m = 800
    out, jet, wp = baselines.jetwlop_with_params(noisy_sphere, m, seed=0)
    assert out.shape == (m, 3) and np.isfinite(out).all()
    assert jet.k == 48 and wp.number_of_iterations == 35 and wp.output_count == m
    assert _radial_rms(out) < _radial_rms(baselines.wlop(noisy_sphere, m, seed=0))
    np.testing.assert_array_equal(out, baselines.jetwlop(noisy_sphere, m, seed=0))
    small = _sphere(40, seed=5)  # fewer points than k: the fit uses all of them
    assert baselines.jetwlop(small, 10).shape == (10, 3)


# --- MS (open3d) ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def open3d():
    if "ms" not in baselines.available_baselines():
        pytest.skip("open3d does not import here")


@pytest.fixture(scope="module")
def small_sphere() -> np.ndarray:
    return _sphere(3000, seed=13)


def test_ms_mesh_on_sphere(open3d, small_sphere):
    result = baselines.ms_reconstruct(small_sphere, 300, seed=0)
    vertices, faces = result.vertices, result.faces
    assert abs(len(vertices) - 300) <= 15 and result.params["decimated_vertices"] == len(vertices)
    assert faces.dtype == np.int64 and faces.min() >= 0 and faces.max() < len(vertices)
    assert np.abs(np.linalg.norm(vertices, axis=1) - 1).max() < 0.03  # on the true surface
    assert result.points.shape == (300, 3) and np.isfinite(result.points).all()
    assert _nearest_distance(result.points, vertices).max() < 0.05
    again_vertices, again_faces = baselines.ms_mesh(small_sphere, 300, seed=0)  # deterministic
    np.testing.assert_array_equal(again_vertices, vertices)
    np.testing.assert_array_equal(again_faces, faces)


def test_ms_exact_count_and_fill(open3d, small_sphere, duplicated):
    out = baselines.ms(small_sphere, len(small_sphere) - 1, seed=0)
    assert out.shape == (len(small_sphere) - 1, 3)
    assert np.abs(np.linalg.norm(out, axis=1) - 1).max() < 0.05
    for cloud, m in ((duplicated, 1000), (small_sphere, 1)):
        result = baselines.ms_reconstruct(cloud, m, seed=0, depth=6)
        assert result.points.shape == (m, 3) and np.isfinite(result.points).all()
        if m > 1:  # a 4-triangle mesh (m = 1) cannot follow the sphere
            assert np.abs(np.linalg.norm(result.points, axis=1) - 1).max() < 0.05


def test_ms_trims_false_surface_of_open_scan(open3d, small_sphere):
    hemisphere = small_sphere[small_sphere[:, 2] > 0]
    untrimmed = baselines.ms_reconstruct(hemisphere, 300, seed=0, depth=7, density_quantile=0)
    assert untrimmed.params["trimmed_vertices"] == 0
    assert _nearest_distance(untrimmed.vertices, hemisphere).max() > 0.5  # the closing cap
    result = baselines.ms_reconstruct(hemisphere, 300, seed=0, depth=7)
    assert result.params["trimmed_vertices"] > 0 and result.params["poisson_depth"] == 7
    # what is left of the cap is a skirt at the rim, within a few spacings of the scan
    assert _nearest_distance(result.vertices, hemisphere).max() < 0.25
    assert result.points.shape == (300, 3)
