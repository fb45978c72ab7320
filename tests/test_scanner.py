"""Tests of pcsnet.scanner on meshes made in code."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

pytest.importorskip("open3d")

from pcsnet.metrics import point_to_surface_distances  # noqa: E402
from pcsnet.scanner import ScanParams, scan  # noqa: E402


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)


def test_exact_count_seeded_and_on_the_surface(torus):
    pts, meta = scan(torus.vertices * 2 + 3, torus.faces, 5000, ScanParams(noise=0.0), seed=1)
    assert pts.shape == (5000, 3) and np.isfinite(pts).all()
    again, _ = scan(torus.vertices * 2 + 3, torus.faces, 5000, ScanParams(noise=0.0), seed=1)
    np.testing.assert_array_equal(pts, again)
    other, _ = scan(torus.vertices * 2 + 3, torus.faces, 5000, ScanParams(noise=0.0), seed=2)
    assert not np.allclose(pts, other)
    # without noise, only the registration offsets (0.2% of the radius) move points off
    dist = point_to_surface_distances((pts - 3) / 2, torus.vertices, torus.faces)
    assert np.median(dist) < 0.01 and len(meta["view_points"]) == 6


def test_holes_density_and_noise_with_range(torus):
    v, f = torus.vertices, torus.faces
    clean, _ = scan(v, f, 8000, ScanParams(noise=0.0, registration=0.0), seed=3)
    noisy, meta = scan(v, f, 8000, ScanParams(noise=0.01, registration=0.0), seed=3)
    # occlusion: some of the surface is seen by no view (holes), unlike i.i.d. samples
    grid = trimesh.sample.sample_surface_even(torus, 4000, seed=0)[0]
    gap = cKDTree(clean).query(grid)[0]
    iid = trimesh.sample.sample_surface(torus, 8000, seed=1)[0]
    assert np.quantile(gap, 0.99) > 2 * np.quantile(cKDTree(iid).query(grid)[0], 0.99)
    # density is uneven: nearest-neighbour spacing varies more than for i.i.d. samples
    nn = cKDTree(clean).query(clean, k=2)[0][:, 1]
    nn_iid = cKDTree(iid).query(iid, k=2)[0][:, 1]
    assert nn.std() / nn.mean() > nn_iid.std() / nn_iid.mean()
    # noise: the noisy scan sits farther from the surface, by about the noise
    d_noisy = point_to_surface_distances(noisy, v, f)
    d_clean = point_to_surface_distances(clean, v, f)
    radius = np.linalg.norm(v - v.mean(0), axis=1).max()
    assert d_clean.mean() < 1e-4 * radius < 0.003 * radius < d_noisy.mean() < 0.03 * radius
    assert meta["noise"] == 0.01 and meta["ray_grid"] >= 128


def test_too_few_views_raise():
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="views"):
        scan(box.vertices, box.faces, 10, ScanParams(views=0))
