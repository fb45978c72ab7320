import numpy as np
import pytest
import trimesh

from pcsnet import patches
from pcsnet.sampling import sample_surface


@pytest.fixture
def torus_cloud():
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    return sample_surface(mesh.vertices, mesh.faces, 8000, seed=0)[0]


def test_voronoi_assign_is_nearest_seed(torus_cloud):
    seeds = torus_cloud[patches.fps_seeds(torus_cloud, 20, seed=1)]
    labels = patches.voronoi_assign(torus_cloud, seeds)
    brute = np.argmin(((torus_cloud[:, None] - seeds[None]) ** 2).sum(-1), axis=1)
    assert np.array_equal(labels, brute)


def test_cells_partition_all_points(torus_cloud):
    seeds = torus_cloud[patches.fps_seeds(torus_cloud, 30, seed=2)]
    labels = patches.voronoi_assign(torus_cloud, seeds)
    groups = patches.cells(labels, 30)
    allidx = np.sort(np.concatenate(groups))
    assert np.array_equal(allidx, np.arange(len(torus_cloud)))
    for j, g in enumerate(groups):
        assert np.all(labels[g] == j)


def test_extract_patches_shapes_frames_and_inverse(torus_cloud):
    si = patches.fps_seeds(torus_cloud, 12, seed=0)
    labels = patches.voronoi_assign(torus_cloud, torus_cloud[si])
    batch, frames, index = patches.extract_patches(
        torus_cloud, torus_cloud[si], labels, 256, seed=5
    )
    assert batch.shape == (12, 256, 3) and batch.dtype == np.float32
    norms = np.linalg.norm(batch, axis=2)
    np.testing.assert_allclose(norms.max(axis=1), 1.0, rtol=1e-5)
    for j, fr in enumerate(frames):
        back = batch[j].astype(np.float64) * fr.scale + fr.center
        np.testing.assert_allclose(back, torus_cloud[index[j]], atol=1e-5)
        # cells of ~670 points give 256 distinct points from the seed's own cell
        assert len(np.unique(index[j])) == 256
        assert np.all(labels[index[j]] == j)
    again = patches.extract_patches(torus_cloud, torus_cloud[si], labels, 256, seed=5)[0]
    assert np.array_equal(batch, again)


def test_small_cells_are_padded(torus_cloud):
    si = patches.fps_seeds(torus_cloud, 100, seed=0)
    labels = patches.voronoi_assign(torus_cloud, torus_cloud[si])
    _, _, index = patches.extract_patches(torus_cloud, torus_cloud[si], labels, 256, seed=0)
    for j in range(100):
        cell = np.flatnonzero(labels == j)
        assert set(index[j]) == set(cell)  # every cell point used, the rest repeats


def test_halo_draws_across_cell_border(torus_cloud):
    si = patches.fps_seeds(torus_cloud, 40, seed=0)
    labels = patches.voronoi_assign(torus_cloud, torus_cloud[si])
    _, _, index = patches.extract_patches(torus_cloud, torus_cloud[si], labels, 128, 0, halo=300)
    outside = [np.mean(labels[index[j]] != j) for j in range(40)]
    assert np.mean(outside) > 0.05


def test_poisson_disk_seeds_respect_radius(torus_cloud):
    radii = np.full(len(torus_cloud), 0.2)
    radii[torus_cloud[:, 0] > 0] = 0.1  # denser where the radius is small
    idx = patches.poisson_disk_seeds(torus_cloud, radii, seed=0)
    sel = torus_cloud[idx]
    d = np.sqrt(((sel[:, None] - sel[None]) ** 2).sum(-1))
    lim = np.minimum(radii[idx][:, None], radii[idx][None])
    np.fill_diagonal(d, np.inf)
    assert np.all(d >= lim - 1e-12)
    assert (sel[:, 0] > 0).sum() > 2 * (sel[:, 0] <= 0).sum()
    assert np.array_equal(idx, patches.poisson_disk_seeds(torus_cloud, radii, seed=0))


def test_weighted_voronoi_gives_small_radius_seeds_small_cells():
    pts = np.random.default_rng(0).random((4000, 3)) * [2, 1, 0]
    seeds = np.array([[0.5, 0.5, 0], [1.5, 0.5, 0]])
    plain = patches.voronoi_assign(pts, seeds)
    weighted = patches.voronoi_assign_weighted(pts, seeds, np.array([0.5, 1.0]))
    assert abs(np.mean(plain == 0) - 0.5) < 0.05
    assert np.mean(weighted == 0) < 0.4


def test_canonical_rotations_align_the_normal_and_invert(torus_cloud):
    seeds = torus_cloud[patches.fps_seeds(torus_cloud, 120, seed=1)]
    labels = patches.voronoi_assign(torus_cloud, seeds)
    batch, _, _ = patches.extract_patches(torus_cloud, seeds, labels, 64, seed=0)
    rot = patches.canonical_rotations(batch)
    assert np.allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    assert np.allclose(rot.transpose(0, 2, 1) @ rot, np.eye(3), atol=1e-5)
    canon = patches.to_canonical(batch, rot)
    spread = canon.std(axis=1)
    assert np.all(spread[:, 2] <= spread[:, 1] + 1e-6) and np.all(
        spread[:, 1] <= spread[:, 0] + 1e-6
    )
    assert np.all(spread[:, 2] < 0.5 * spread[:, 1])  # small torus patches are nearly flat
    assert np.abs(patches.from_canonical(canon, rot) - batch).max() < 1e-5


def test_lloyd_seeds_even_out_the_cell_areas_on_a_non_uniform_cloud():
    """A plane sampled 4× denser on one half: the Lloyd steps, weighting each point by the
    area it stands for, bring the cells (counted on an even sampling of the plane) closer to
    equal area than the FPS seeds; the seeds stay distinct input points."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    dense = rng.random((16000, 2)) * [0.5, 1.0]
    sparse = rng.random((4000, 2)) * [0.5, 1.0] + [0.5, 0.0]
    pts = np.c_[np.concatenate([dense, sparse]), np.zeros(20000)]
    even = np.c_[rng.random((40000, 2)), np.zeros(40000)]
    fps = patches.fps_seeds(pts, 60, 0)
    moved = patches.lloyd_seeds(pts, fps, 5, 0)
    assert len(np.unique(moved)) == 60 and moved.dtype == np.int64

    def area_cv(idx):
        count = np.bincount(cKDTree(pts[idx]).query(even)[1], minlength=len(idx))
        return count.std() / count.mean()

    assert area_cv(moved) < 0.7 * area_cv(fps)
    assert np.array_equal(patches.lloyd_seeds(pts, fps, 0, 0), fps)
    assert np.array_equal(moved, patches.lloyd_seeds(pts, fps, 5, 0))
