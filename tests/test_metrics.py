"""Metric sanity checks, each fast path against an obviously-correct twin."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import trimesh

from pcsnet import metrics
from pcsnet.sampling import sample_surface

HAS_OPEN3D = importlib.util.find_spec("open3d") is not None


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=1.0)


@pytest.fixture(scope="module")
def small_mesh() -> trimesh.Trimesh:
    """A bumpy, non-convex little mesh: a torus with jittered vertices."""
    mesh = trimesh.creation.torus(1.0, 0.3, major_sections=8, minor_sections=6)
    rng = np.random.default_rng(3)
    return trimesh.Trimesh(mesh.vertices + rng.normal(0, 0.02, mesh.vertices.shape), mesh.faces)


def point_triangle_distance_naive(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Distance from p to triangle abc: to the plane when the projection is inside, else to the
    nearest of the three edges (segment distances)."""
    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n)
    if area2 > 0:
        n = n / area2
        q = p - np.dot(p - a, n) * n
        # barycentric signs of the projection
        inside = all(
            np.dot(np.cross(v1 - v0, q - v0), n) >= 0 for v0, v1 in ((a, b), (b, c), (c, a))
        )
        if inside:
            return abs(np.dot(p - a, n))
    best = np.inf
    for s, t in ((a, b), (b, c), (c, a)):
        st = t - s
        u = 0.0 if not st.any() else np.clip(np.dot(p - s, st) / np.dot(st, st), 0, 1)
        best = min(best, np.linalg.norm(p - (s + u * st)))
    return best


def point_to_surface_naive(points, vertices, faces):
    tri = vertices[faces]
    return np.array(
        [min(point_triangle_distance_naive(p, *t) for t in tri) for p in points], dtype=np.float64
    )


# ------------------------------------------------------------------- surface distances


def test_chamfer_of_mesh_with_itself_is_near_zero(sphere):
    d = metrics.surface_distances(sphere.vertices, sphere.faces, sphere.vertices, sphere.faces)
    assert d["chamfer"] < 1e-4
    assert d["hausdorff"] < 1e-3
    assert d["chamfer"] == pytest.approx(d["gt_to_rec"] + d["rec_to_gt"])


def test_chamfer_grows_with_scale_and_offset(sphere):
    v, f = sphere.vertices, sphere.faces
    base = metrics.chamfer_distance(v, f, v, f, n_samples=20_000)
    scaled = metrics.chamfer_distance(v, f, 1.1 * v, f, n_samples=20_000)
    shifted = metrics.chamfer_distance(v, f, v + [0.2, 0, 0], f, n_samples=20_000)
    assert scaled > 10 * base and shifted > 10 * base
    # a 10% larger sphere is 0.1 away everywhere: each one-way term is about 0.1**2
    assert scaled == pytest.approx(2 * 0.01, rel=0.15)
    h = metrics.hausdorff_distance(v, f, 1.1 * v, f, n_samples=20_000)
    # the coarse icosphere's flat faces sit up to ~1% inside its vertices
    assert 0.0081 < h < 0.016


def test_surface_distances_are_normalized_by_the_gt_frame(sphere):
    v, f = sphere.vertices, sphere.faces
    a = metrics.chamfer_distance(v, f, 1.1 * v, f, n_samples=5_000, seed=1)
    b = metrics.chamfer_distance(7 * v + 3, f, 7 * (1.1 * v) + 3, f, n_samples=5_000, seed=1)
    assert a == pytest.approx(b, rel=1e-9)


def test_surface_distances_deterministic(sphere):
    v, f = sphere.vertices, sphere.faces
    a = metrics.surface_distances(v, f, 1.05 * v, f, n_samples=5_000, seed=4)
    b = metrics.surface_distances(v, f, 1.05 * v, f, n_samples=5_000, seed=4)
    assert a == b


def test_empty_reconstruction_is_infinite(sphere):
    d = metrics.surface_distances(sphere.vertices, sphere.faces, np.zeros((0, 3)), np.zeros((0, 3)))
    assert d["chamfer"] == np.inf and d["hausdorff"] == np.inf


# ------------------------------------------------------------------- point to face


def test_closest_points_match_naive(small_mesh):
    rng = np.random.default_rng(0)
    tri = small_mesh.vertices[small_mesh.faces]
    idx = rng.integers(len(tri), size=300)
    p = rng.normal(0, 1, (300, 3))
    q = metrics.closest_points_on_triangles(p, tri[idx, 0], tri[idx, 1], tri[idx, 2])
    fast = np.linalg.norm(p - q, axis=1)
    naive = np.array([point_triangle_distance_naive(p[i], *tri[idx[i]]) for i in range(len(p))])
    np.testing.assert_allclose(fast, naive, atol=1e-12)


def test_closest_point_on_degenerate_triangle():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 0, 0]])
    c = np.array([[2.0, 0, 0]])
    p = np.array([[1.5, 1.0, 0]])
    q = metrics.closest_points_on_triangles(p, a, b, c)
    np.testing.assert_allclose(q, [[1.5, 0, 0]], atol=1e-12)


@pytest.fixture(scope="module")
def queries_and_naive(small_mesh):
    rng = np.random.default_rng(1)
    v, f = small_mesh.vertices, small_mesh.faces
    near, _ = sample_surface(v, f, 60, seed=2)
    points = np.concatenate([near + rng.normal(0, 0.05, near.shape), rng.normal(0, 1, (20, 3))])
    return points, point_to_surface_naive(points, v, f)


@pytest.mark.parametrize(
    "backend",
    ["numpy", pytest.param("open3d", marks=pytest.mark.skipif(not HAS_OPEN3D, reason="open3d"))],
)
def test_point_to_surface_exact_vs_naive(small_mesh, queries_and_naive, backend):
    points, naive = queries_and_naive
    v, f = small_mesh.vertices, small_mesh.faces
    fast = metrics.point_to_surface_distances(points, v, f, backend=backend)
    atol = 1e-10 if backend == "numpy" else 1e-5  # open3d computes in float32
    np.testing.assert_allclose(fast, naive, atol=atol)


def test_p2f_of_gt_vertices_is_zero(sphere):
    assert metrics.point_to_face(sphere.vertices, sphere.vertices, sphere.faces) < 1e-6


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_p2f_of_offset_points_is_the_offset(sphere, backend):
    # outward offset along the vertex normals of a convex mesh keeps the vertex the closest
    # surface point; the icosphere is already in its unit frame
    points = sphere.vertices + 0.01 * sphere.vertex_normals
    p2f = metrics.point_to_face(points, sphere.vertices, sphere.faces, backend=backend)
    assert p2f == pytest.approx(0.01, rel=1e-3)
    # in the unit frame: the same numbers for a scaled, moved copy
    big = metrics.point_to_face(5 * points + 2, 5 * sphere.vertices + 2, sphere.faces, backend)
    assert big == pytest.approx(p2f, rel=1e-4)


# ------------------------------------------------------------------- triangle quality


EQUILATERAL = (np.array([[0.0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]]), np.array([[0, 1, 2]]))
RIGHT_ISOSCELES = (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))


def test_equilateral_triangle_scores_one():
    v, f = EQUILATERAL
    assert metrics.triangle_quality(v, f) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(metrics.min_angles(v, f), [60.0])
    assert metrics.angle_stats(v, f) == {"theta_avg": pytest.approx(60.0), "pct_under_30": 0.0}


def test_right_isosceles_triangle():
    v, f = RIGHT_ISOSCELES
    # S = 1/2, p = (2 + √2)/2, h = √2  →  G = √3 / (1 + √2)
    assert metrics.triangle_quality(v, f) == pytest.approx(np.sqrt(3) / (1 + np.sqrt(2)))
    np.testing.assert_allclose(metrics.min_angles(v, f), [45.0])


def test_degenerate_triangles_score_zero():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]])
    f = np.array([[0, 1, 2], [0, 3, 1]])
    np.testing.assert_allclose(metrics.triangle_quality_per_face(v, f), [0.0, 0.0])
    np.testing.assert_allclose(metrics.min_angles(v, f), [0.0, 0.0])


def test_angle_stats_share_under_30():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [1, 0.2, 0]])
    f = np.array([[0, 1, 2], [0, 1, 3]])  # equilateral + a needle (min angle ~11°)
    stats = metrics.angle_stats(v, f)
    assert stats["pct_under_30"] == pytest.approx(50.0)
    needle = np.degrees(np.arctan2(0.2, 1.0))
    assert stats["theta_avg"] == pytest.approx((60 + needle) / 2)


def test_quality_vectorized_matches_loop(small_mesh):
    v, f = small_mesh.vertices, small_mesh.faces
    loop = []
    for tri in v[f]:
        e = [np.linalg.norm(tri[(i + 1) % 3] - tri[i]) for i in range(3)]
        s = 0.5 * np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
        loop.append(2 * np.sqrt(3) * s / (0.5 * sum(e) * max(e)))
    np.testing.assert_allclose(metrics.triangle_quality_per_face(v, f), loop, rtol=1e-12)


# ------------------------------------------------------------------- health


def test_health_of_closed_icosphere(sphere):
    h = metrics.mesh_health(sphere.vertices, sphere.faces)
    assert h["boundary_edges"] == 0 and h["non_manifold_edges"] == 0
    assert h["components"] == 1 and h["euler"] == 2 and h["watertight"]
    assert h["points_used"] == 1.0


def test_health_of_open_and_non_manifold_meshes(sphere):
    open_faces = sphere.faces[5:]
    h = metrics.mesh_health(sphere.vertices, open_faces)
    assert h["boundary_edges"] > 0 and not h["watertight"]
    # a second sphere far away, plus a fin on one edge of the first
    v = np.concatenate([sphere.vertices, sphere.vertices + 10, [[0, 0, 5.0]]])
    e = sphere.faces[0, :2]
    f = np.concatenate(
        [sphere.faces, sphere.faces + len(sphere.vertices), [[e[0], e[1], len(v) - 1]]]
    )
    h = metrics.mesh_health(v, f, n_points=len(sphere.vertices))
    assert h["components"] == 2
    assert h["non_manifold_edges"] == 1 and h["boundary_edges"] == 2
    assert h["points_used"] == 1.0


def test_health_of_empty_mesh():
    h = metrics.mesh_health(np.zeros((5, 3)), np.zeros((0, 3), dtype=np.int64))
    assert h["components"] == 0 and not h["watertight"] and h["points_used"] == 0.0


# ------------------------------------------------------------------- evaluate


def test_evaluate_perfect_and_empty(sphere):
    v, f = sphere.vertices, sphere.faces
    r = metrics.evaluate(v, v, f, v, f, n_samples=10_000)
    for key in ("chamfer", "hausdorff", "p2f", "G", "theta_avg", "pct_under_30", "boundary_edges"):
        assert key in r
    assert r["chamfer"] < 1e-3 and r["p2f"] < 1e-6 and r["G"] > 0.9
    assert r["points_used"] == 1.0 and r["watertight"] and r["note"] == ""
    e = metrics.evaluate(v, np.zeros((0, 3)), np.zeros((0, 3), dtype=int), v, f, n_samples=1_000)
    assert e["chamfer"] == np.inf and e["G"] == 0.0 and e["note"]
    assert e["p2f"] < 1e-6 and e["points_used"] == 0.0


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="faces"):
        metrics.triangle_quality(np.zeros((3, 3)), np.array([[0, 1]]))
    with pytest.raises(ValueError, match="range"):
        metrics.mesh_health(np.zeros((3, 3)), np.array([[0, 1, 3]]))
