"""Meshing wrappers: Co3Ne through the native extension, ball pivoting, Poisson."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import threading

import numpy as np
import pytest
import trimesh

from pcsnet import mesh
from pcsnet.errors import DependencyError, InputError, ParameterError
from pcsnet.metrics import mesh_health
from pcsnet.sampling import farthest_point_sampling, nearest_neighbour_spacing, sample_surface

HAS_CO3NE = mesh.co3ne_available()
HAS_OPEN3D = importlib.util.find_spec("open3d") is not None
needs_co3ne = pytest.mark.skipif(
    not HAS_CO3NE, reason=f"pcsnet._co3ne not built: {mesh.co3ne_unavailable_reason()}"
)
needs_open3d = pytest.mark.skipif(not HAS_OPEN3D, reason="open3d not installed")


def fps_samples(shape: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """Blue-noise-like points: FPS of 10x as many i.i.d. surface samples."""
    dense, _ = sample_surface(shape.vertices, shape.faces, 10 * n, seed)
    return dense[farthest_point_sampling(dense, n, seed)]


@pytest.fixture(scope="module")
def torus_points() -> np.ndarray:
    return fps_samples(trimesh.creation.torus(1.0, 0.35), 8000)


@pytest.fixture(scope="module")
def sphere_points() -> np.ndarray:
    return fps_samples(trimesh.creation.icosphere(subdivisions=4), 5000, seed=1)


@pytest.fixture(scope="module")
def small_torus_points() -> np.ndarray:
    return fps_samples(trimesh.creation.torus(1.0, 0.35), 2500, seed=2)


# ------------------------------------------------------------------- co3ne


@needs_co3ne
@pytest.mark.parametrize("cloud, euler", [("torus_points", 0), ("sphere_points", 2)])
def test_co3ne_is_watertight_and_keeps_points(cloud, euler, request):
    points = request.getfixturevalue(cloud)
    result = mesh.reconstruct(points, "co3ne")
    assert result.method == "co3ne"
    assert result.vertices.dtype == np.float64 and result.faces.dtype == np.int64
    np.testing.assert_array_equal(result.vertices[: len(points)], points)
    health = mesh_health(result.vertices, result.faces, n_points=len(points))
    assert health["watertight"] and health["components"] == 1 and health["euler"] == euler
    assert health["points_used"] > 0.99
    spacing = nearest_neighbour_spacing(points).mean()
    p = result.params
    assert p["radius"] == pytest.approx(5 * spacing) and p["mean_spacing"] == pytest.approx(spacing)
    assert p["nb_neighbors"] == 30 and p["nb_iterations"] == 0 and p["repair"] is True
    assert p["n_remapped"] + p["n_new_vertices"] >= len(points) - p["n_unused_points"]
    assert p["seconds"] == result.seconds > 0


@needs_co3ne
def test_co3ne_deterministic_and_explicit_params(torus_points):
    a = mesh.reconstruct(torus_points, radius=0.1, nb_neighbors=20, seed=5)
    b = mesh.reconstruct(torus_points, radius=0.1, nb_neighbors=20, seed=5)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.params["radius"] == 0.1 and a.params["nb_neighbors"] == 20 and a.params["seed"] == 5


@needs_co3ne
def test_extension_honours_nb_neighbors_without_smoothing(small_torus_points):
    # geogram reads co3ne:nb_neighbors when nb_iterations == 0: the argument must reach it
    from pcsnet import _co3ne

    r = 5 * nearest_neighbour_spacing(small_torus_points).mean()
    _, f8 = _co3ne.reconstruct(small_torus_points, r, nb_neighbors=8)
    _, f30 = _co3ne.reconstruct(small_torus_points, r, nb_neighbors=30)
    assert f8.dtype == np.int32
    assert not np.array_equal(f8, f30)


@needs_co3ne
def test_extension_rejects_bad_input(small_torus_points):
    from pcsnet import _co3ne

    with pytest.raises(ValueError, match="radius"):
        _co3ne.reconstruct(small_torus_points, -1.0)
    with pytest.raises(ValueError, match="nb_neighbors"):
        _co3ne.reconstruct(small_torus_points[:20], 0.1, nb_neighbors=30)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        _co3ne.reconstruct(np.zeros((50, 2)), 0.1)
    bad = small_torus_points.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        _co3ne.reconstruct(bad, 0.1)


@needs_co3ne
def test_extension_threads_give_serial_results(small_torus_points):
    from pcsnet import _co3ne

    r = 5 * nearest_neighbour_spacing(small_torus_points).mean()
    serial = _co3ne.reconstruct(small_torus_points, r)[1]
    out: list[np.ndarray] = []
    threads = [
        threading.Thread(target=lambda: out.append(_co3ne.reconstruct(small_torus_points, r)[1]))
        for _ in range(3)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out) == 3 and all(np.array_equal(f, serial) for f in out)


# ------------------------------------------------------------------- fallbacks


@needs_open3d
def test_co3ne_falls_back_to_bpa(monkeypatch, small_torus_points):
    monkeypatch.setattr(mesh, "_co3ne_module", None)
    monkeypatch.setattr(mesh, "_co3ne_error", "not built (test)")
    result = mesh.reconstruct(small_torus_points, "co3ne", radius=99.0)
    assert result.method == "bpa"
    assert result.params["fallback_from"] == "co3ne"
    assert "not built (test)" in result.params["fallback_reason"]
    # the Co3Ne radius is not reused as a ball radius
    spacing = result.params["mean_spacing"]
    assert result.params["radius"] == pytest.approx(1.5 * spacing)


@needs_open3d
def test_bpa_returns_a_mesh_on_the_input_points(small_torus_points):
    result = mesh.reconstruct(small_torus_points, "bpa")
    assert result.method == "bpa" and len(result.faces) > len(small_torus_points)
    np.testing.assert_array_equal(result.vertices[: len(small_torus_points)], small_torus_points)
    health = mesh_health(result.vertices, result.faces, n_points=len(small_torus_points))
    assert health["points_used"] > 0.95 and health["non_manifold_edges"] == 0
    spacing = result.params["mean_spacing"]
    np.testing.assert_allclose(result.params["radii"], np.array([1.5, 2.5, 4.0]) * spacing)
    again = mesh.reconstruct(small_torus_points, "bpa")
    np.testing.assert_array_equal(result.faces, again.faces)


@needs_open3d
def test_poisson_with_density_trimming(small_torus_points):
    full = mesh.reconstruct(small_torus_points, "poisson", poisson_depth=6)
    trimmed = mesh.reconstruct(small_torus_points, "poisson", poisson_depth=6, density_quantile=0.1)
    assert full.method == "poisson" and len(full.faces) > 0
    assert len(trimmed.vertices) < len(full.vertices)
    assert trimmed.params["n_trimmed_vertices"] > 0 and trimmed.params["depth"] == 6
    assert trimmed.faces.max() < len(trimmed.vertices)


def test_bpa_without_open3d_is_a_dependency_error(monkeypatch, small_torus_points):
    monkeypatch.setitem(sys.modules, "open3d", None)
    with pytest.raises(DependencyError, match="open3d"):
        mesh.reconstruct(small_torus_points, "bpa")


def test_modules_import_without_open3d():
    code = (
        "import sys; sys.modules['open3d'] = None\n"
        "import pcsnet.mesh, pcsnet.metrics\n"
        "assert 'open3d' not in {m for m in sys.modules if sys.modules[m] is not None}\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------- helpers


def test_normals_are_consistently_oriented(sphere_points):
    normals = mesh.estimate_normals(sphere_points)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert ((normals * sphere_points).sum(axis=1) > 0).all()  # outward on the unit sphere


def test_normals_on_two_parts():
    a = fps_samples(trimesh.creation.icosphere(subdivisions=3), 800)
    cloud = np.concatenate([a, 0.5 * a + [5.0, 0, 0]])
    normals = mesh.estimate_normals(cloud)
    centers = np.repeat([[0.0, 0, 0], [5.0, 0, 0]], len(a), axis=0)
    assert ((normals * (cloud - centers)).sum(axis=1) > 0).mean() == 1.0


def test_map_to_input_handles_reorder_duplicates_and_new_vertices():
    ico = trimesh.creation.icosphere(subdivisions=1)
    points = ico.vertices
    perm = np.random.default_rng(0).permutation(len(points))
    inverse = np.argsort(perm)
    rec_v = np.concatenate([points[perm], points[perm[:1]], [[3.0, 3.0, 3.0]]])
    rec_f = inverse[ico.faces]
    dup = len(points)  # a duplicate of points[perm[0]]
    rec_f[rec_f == 0] = dup
    rec_f = np.concatenate([rec_f, [[0, dup, 1], [0, 1, len(points) + 1]]])
    v, f, counts = mesh.map_to_input(points, rec_v, rec_f, tol=1e-9)
    assert counts == {
        "n_remapped": len(points) + 1,
        "n_new_vertices": 1,
        "n_dropped_faces": 1,
        "n_unused_points": 0,
    }
    np.testing.assert_array_equal(v[: len(points)], points)
    np.testing.assert_array_equal(f[: len(ico.faces)], ico.faces)
    np.testing.assert_array_equal(v[f[-1]], [points[perm[0]], points[perm[1]], [3.0, 3.0, 3.0]])


def test_bad_inputs_raise(small_torus_points):
    with pytest.raises(ParameterError, match="method"):
        mesh.reconstruct(small_torus_points, "marching")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        mesh.reconstruct(np.zeros((10, 2)))
    with pytest.raises(InputError, match="finite"):
        mesh.reconstruct(np.full((10, 3), np.nan))
    with pytest.raises(InputError, match="at least"):
        mesh.reconstruct(np.zeros((3, 3)))
    with pytest.raises(ParameterError, match="radius"):
        mesh.reconstruct(small_torus_points, radius=-1.0)
