"""Tangential relaxation: spacing evens out, points stay on the surface, thin parts stay."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pcsnet.relax import relax
from pcsnet.sampling import sample_surface, spacing_cv


@pytest.fixture(scope="module")
def sphere_cloud():
    mesh = trimesh.creation.icosphere(subdivisions=5)
    pts = sample_surface(mesh.vertices, mesh.faces, 4000, seed=0)[0]  # i.i.d.: CV ~0.5
    return pts


def test_relax_evens_spacing_and_stays_on_the_surface(sphere_cloud):
    out = relax(sphere_cloud, iterations=15, step=0.5)
    assert out.shape == sphere_cloud.shape
    assert spacing_cv(out) < 0.6 * spacing_cv(sphere_cloud)
    # on the unit sphere: the radius stays 1 to within a fraction of the spacing (the local
    # planes sit a little inside a curved surface: the sagitta of their support)
    spacing = np.median(cKDTree(sphere_cloud).query(sphere_cloud, k=2)[0][:, 1])
    off = np.abs(np.linalg.norm(out, axis=1) - 1.0)
    assert off.max() < 0.3 * spacing and np.median(off) < 0.1 * spacing
    # no point moves more than max_shift spacings (1 by default)
    assert np.linalg.norm(out - sphere_cloud, axis=1).max() <= 1.0 * spacing * 1.01 + 1e-12
    np.testing.assert_array_equal(out, relax(sphere_cloud, iterations=15, step=0.5))


def test_relax_keeps_the_asked_density():
    rng = np.random.default_rng(1)
    plane = np.c_[rng.random((4000, 2)), np.zeros(4000)]
    left = plane[:, 0] < 0.5
    dense = np.concatenate([plane[left], plane[~left][::4]])  # 4x denser on the left
    scale = np.where(dense[:, 0] < 0.5, 0.5, 1.0)
    out = relax(dense, iterations=10, scale=scale)
    assert np.abs(out[:, 2]).max() < 1e-9  # stays in the plane
    spacing = cKDTree(out).query(out, k=2)[0][:, 1]
    inner = (out[:, 0] > 0.05) & (out[:, 0] < 0.95) & (out[:, 1] > 0.05) & (out[:, 1] < 0.95)
    sl = spacing[inner & (out[:, 0] < 0.4)].mean()
    sr = spacing[inner & (out[:, 0] > 0.6)].mean()
    assert 1.5 < sr / sl < 2.5  # still about half the spacing on the dense side
    # without the scale the relaxation does not keep a 4:1 density on purpose either way;
    # what it must keep is the point count and determinism
    assert len(relax(dense, iterations=3)) == len(dense)


def test_relax_edge_cases(sphere_cloud):
    np.testing.assert_array_equal(relax(sphere_cloud, iterations=0), sphere_cloud)
    tiny = sphere_cloud[:5]
    np.testing.assert_array_equal(relax(tiny, iterations=5), tiny)
    with pytest.raises(ValueError, match="iterations"):
        relax(sphere_cloud, iterations=-1)
    with pytest.raises(ValueError, match="scale"):
        relax(sphere_cloud, scale=np.zeros(len(sphere_cloud)))


def test_relax_works_as_well_far_from_the_origin(sphere_cloud):
    # the loop runs in float32 about the cloud's centre: a cloud a million units away and a
    # thousand times larger is relaxed the same, to within float32 chaos
    near = relax(sphere_cloud, iterations=15, step=0.5)
    far = relax(sphere_cloud * 1000.0 + 1e6, iterations=15, step=0.5)
    assert spacing_cv((far - 1e6) / 1000.0) == pytest.approx(spacing_cv(near), rel=0.02)
    off = np.abs(np.linalg.norm((far - 1e6) / 1000.0, axis=1) - 1.0)
    spacing = np.median(cKDTree(sphere_cloud).query(sphere_cloud, k=2)[0][:, 1])
    assert off.max() < 0.3 * spacing


def test_relax_result_does_not_depend_on_the_worker_count():
    mesh = trimesh.creation.icosphere(subdivisions=5)
    pts = sample_surface(mesh.vertices, mesh.faces, 9000, seed=1)[0]  # two row blocks of 4500
    scale = np.random.default_rng(2).uniform(0.7, 1.4, len(pts))
    for sc in (None, scale):
        one = relax(pts, iterations=4, scale=sc, workers=1)
        np.testing.assert_array_equal(one, relax(pts, iterations=4, scale=sc, workers=2))
        np.testing.assert_array_equal(one, relax(pts, iterations=4, scale=sc, workers=3))
        assert not np.array_equal(one, pts)
