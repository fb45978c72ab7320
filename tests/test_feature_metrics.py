"""Feature measures on shapes made in code whose answers are known: a cube's edges, a
chamfered cube, a thin plate beside a cube, a gap between two blocks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from pcsnet import feature_metrics as fm
from pcsnet.sampling import sample_surface, unit_sphere_frame


def convex_mesh(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hull of ``points`` with every triangle turned outward."""
    hull = ConvexHull(points)
    v, f = hull.points, hull.simplices.copy()
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - v.mean(axis=0)) < 0
    f[inward] = f[inward][:, ::-1]
    return v, f


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    return convex_mesh(np.asarray(lo) + corners * (np.asarray(hi) - np.asarray(lo)))


def join(*meshes) -> tuple[np.ndarray, np.ndarray]:
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def chamfered_cube(c: float) -> tuple[np.ndarray, np.ndarray]:
    """The cube [−1, 1]³ with every edge cut by a 45° face of width c·√2."""
    pts = []
    for axis in range(3):
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                for s3 in (-1, 1):
                    p = np.array([s1 * (1 - c), s2 * (1 - c), s3 * (1 - c)])
                    p[axis] = s1 * 1.0
                    pts.append(p)
    return convex_mesh(np.array(pts))


def sphere(n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    return convex_mesh(np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])


CUBE = box([-1, -1, -1], [1, 1, 1])


def test_sharp_edges_of_a_cube_welded_or_not_and_with_a_flipped_face():
    seg, deg = fm.sharp_edges(*CUBE)
    assert len(seg) == 12 and np.allclose(deg, 90.0)
    assert np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).sum() == pytest.approx(24.0)
    v, f = CUBE
    loose = v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3)  # no shared vertices
    assert len(fm.sharp_edges(*loose)[0]) == 12
    flipped = f.copy()
    flipped[0] = flipped[0][::-1]
    seg, deg = fm.sharp_edges(v, flipped)
    assert len(seg) == 12 and np.allclose(deg, 90.0)
    assert len(fm.sharp_edges(*sphere())[0]) == 0
    assert len(fm.sharp_edges(*CUBE, angle=95.0)[0]) == 0


def test_nearest_faces_matches_the_brute_force_twin():
    v, f = chamfered_cube(0.3)
    pts = np.random.default_rng(0).normal(size=(300, 3)) * 1.2
    naive = fm.nearest_faces_naive(pts, v, f)
    tri = v[f]

    def dist(idx):
        from pcsnet.metrics import closest_points_on_triangles

        q = closest_points_on_triangles(pts, tri[idx, 0], tri[idx, 1], tri[idx, 2])
        return np.linalg.norm(pts - q, axis=1)

    for backend in ("numpy", "open3d"):
        if backend == "open3d":
            pytest.importorskip("open3d")
        got = fm.nearest_faces(pts, v, f, backend=backend)
        # ties (a point nearest to an edge or vertex) may pick either face: compare distances
        np.testing.assert_allclose(dist(got), dist(naive), atol=1e-5)


def test_segment_distances_are_exact_within_reach():
    seg = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    pts = np.array([[0.5, 0.1, 0.0], [-0.2, 0.0, 0.0], [0.5, 0.0, 0.5], [2.0, 0.0, 0.0]])
    np.testing.assert_allclose(
        fm.segment_distances(pts, seg, 0.3), [0.1, 0.2, np.inf, np.inf], atol=1e-12
    )


def test_edge_normals_zero_on_the_gt_itself_and_45_degrees_on_chamfers():
    exact = fm.edge_normal_error(*CUBE, *CUBE, spacing=0.02, n_samples=20_000)
    assert exact["edge_normal_deg"] == pytest.approx(0.0, abs=1e-6)
    assert exact["edge_band_samples"] > 0
    # in the GT's unit-sphere frame the cube's edge is 2/√3 long: 12 of them
    assert exact["sharp_edge_length"] == pytest.approx(24 / np.sqrt(3))
    # chamfers as wide as the band: every band sample on a chamfer is 45° off its GT face
    cut = fm.edge_normal_error(*chamfered_cube(0.05), *CUBE, spacing=0.02, n_samples=40_000)
    assert 15.0 < cut["edge_normal_deg"] < 45.0
    finer = fm.edge_normal_error(*chamfered_cube(0.01), *CUBE, spacing=0.02, n_samples=40_000)
    assert finer["edge_normal_deg"] < cut["edge_normal_deg"]
    smooth = fm.edge_normal_error(*sphere(), *sphere(), spacing=0.02, n_samples=5000)
    assert np.isnan(smooth["edge_normal_deg"]) and smooth["sharp_edge_length"] == 0.0


def test_thin_region_finds_the_plate_not_the_cube_nor_a_gap():
    plate = box([2.0, 0.0, 0.0], [3.0, 1.0, 0.02])
    cube = box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    v, f = join(cube, plate)
    dense, thin = fm.thin_region(v, f, thickness=0.06, n_dense=20_000, seed=1)
    on_plate = dense[:, 0] > 1.5
    assert thin[on_plate].mean() > 0.95 and not thin[~on_plate].any()
    # a point set on the plate only, on the cube only
    assert fm.thin_share(dense[on_plate][:500], dense, thin) > 0.95
    assert fm.thin_share(dense[~on_plate][:500], dense, thin) == 0.0
    # an area-uniform input puts the plate's share of the area on it
    area_share = (2 * 1.0 + 4 * 0.02) / (2 * 1.0 + 4 * 0.02 + 6.0)
    cloud, _ = sample_surface(v, f, 20_000, seed=2)
    assert fm.thin_share(cloud, dense, thin) == pytest.approx(area_share, abs=0.02)
    # inward-facing triangles as a whole: the signed volume turns them back
    _, thin_flipped = fm.thin_region(v, f[:, ::-1], thickness=0.06, n_dense=20_000, seed=1)
    np.testing.assert_array_equal(thin_flipped, thin)
    # two blocks 0.02 apart: their facing sides are close but the gap is air, not thin
    gap = join(box([0, 0, 0], [1, 1, 1]), box([0, 0, 1.02], [1, 1, 2.02]))
    assert not fm.thin_region(*gap, thickness=0.06, n_dense=20_000)[1].any()


def test_thin_non_manifold_edges_count_only_on_thin_parts():
    v, f = join(box([0, 0, 0], [1, 1, 1]), box([2.0, 0.0, 0.0], [3.0, 1.0, 0.02]))
    dense, thin = fm.thin_region(v, f, thickness=0.06, n_dense=20_000)

    def fan(at):  # three triangles on one edge
        a, b = np.array(at), np.array(at) + [0.1, 0, 0]
        tips = [a + [0.05, 0.05, 0.0], a + [0.05, -0.05, 0.0], a + [0.05, 0.0, 0.05]]
        return np.array([a, b, *tips]), np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])

    assert fm.thin_non_manifold_edges(*fan([2.5, 0.5, 0.02]), dense, thin, 0.05) == 1
    assert fm.thin_non_manifold_edges(*fan([0.5, 0.5, 1.0]), dense, thin, 0.05) == 0
    assert fm.thin_non_manifold_edges(*CUBE, dense, thin, 0.05) == 0


def test_detail_error_sees_points_missing_from_edges():
    frame = unit_sphere_frame(CUBE[0])
    on_surface, _ = sample_surface(*CUBE, 3000, seed=3)
    # the same count kept away from the edges: face interiors only
    inner = on_surface[(np.abs(on_surface) < 0.7).sum(axis=1) == 2]
    inner = np.concatenate([inner] * (len(on_surface) // len(inner) + 1))[: len(on_surface)]
    full = fm.detail_error(on_surface, *CUBE, *CUBE, n_dense=30_000)
    away = fm.detail_error(inner, *CUBE, *CUBE, n_dense=30_000)
    assert full["detail_p2f"] == pytest.approx(0.0, abs=1e-6)  # float32 with open3d
    assert full["detail_hausdorff_mesh"] == pytest.approx(0.0, abs=1e-6)
    # the detail region is the edges and corners: a point 0.3 inside every edge is ≥ 0.3 away
    assert away["detail_hausdorff_points"] > 0.3 / frame.scale
    assert away["detail_mean_points"] > 3 * full["detail_mean_points"]
    with pytest.raises(ValueError, match="more than 20"):
        fm.detail_error(on_surface[:10], *CUBE, *CUBE)


def test_feature_measures_keys_frame_and_seed():
    v, f = join(box([0, 0, 0], [1, 1, 1]), box([2.0, 0.0, 0.0], [3.0, 1.0, 0.02]))
    cloud, _ = sample_surface(v, f, 8000, seed=4)
    out = cloud[::8]
    a = fm.feature_measures(out, v, f, v, f, input_points=cloud, n_dense=20_000, seed=0)
    for key in (
        "spacing",
        "detail_p2f",
        "detail_hausdorff_points",
        "detail_hausdorff_mesh",
        "edge_normal_deg",
        "thin_share",
        "thin_share_input",
        "thin_non_manifold_edges",
    ):
        assert key in a
    assert a["edge_normal_deg"] == pytest.approx(0.0, abs=1e-6)
    assert a["thin_share"] == pytest.approx(a["thin_share_input"], abs=0.05)
    # the regions depend on M only: another output of M points sees the same input share
    other = fm.feature_measures(cloud[1::8], v, f, v, f, input_points=cloud, n_dense=20_000, seed=0)
    assert other["spacing"] == a["spacing"]
    assert other["thin_share_input"] == a["thin_share_input"]
    area = 2 * 1.0 + 4 * 0.02 + 6.0
    assert a["spacing"] == pytest.approx(np.sqrt(area / len(out)) / unit_sphere_frame(v).scale)
    # the same numbers in another frame (measured in the GT's unit sphere)
    s, t = 7.0, np.array([3.0, -2.0, 1.0])
    b = fm.feature_measures(
        out * s + t, v * s + t, f, v * s + t, f, input_points=cloud * s + t, n_dense=20_000
    )
    for key, value in a.items():
        assert b[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
