import numpy as np
import pytest
import trimesh

from pcsnet import saliency
from pcsnet.sampling import sample_surface


def test_plane_distance_matches_naive():
    pts = np.random.default_rng(0).normal(size=(400, 3))
    np.testing.assert_allclose(
        saliency.plane_distance(pts, 20), saliency.plane_distance_naive(pts, 20), atol=1e-9
    )


def test_flat_plane_has_zero_saliency():
    rng = np.random.default_rng(1)
    pts = np.c_[rng.random((2000, 2)), np.zeros(2000)]
    assert saliency.saliency(pts).max() < 1e-12


def test_edges_of_a_box_are_salient():
    box = trimesh.creation.box(extents=(1, 1, 1))
    pts = sample_surface(box.vertices, box.faces, 20000, seed=0)[0]
    s = saliency.saliency(pts)
    # distance to the nearest of the 12 edges: |two coordinates| near 0.5
    a = np.sort(np.abs(pts), axis=1)
    near_edge = a[:, 1] > 0.48
    assert s[near_edge].mean() > 10 * s[a[:, 1] < 0.4].mean()


def test_smoothing_is_a_weighted_mean():
    pts = np.random.default_rng(2).random((500, 3)) * 0.05
    s = np.random.default_rng(3).random(500)
    sm = saliency.smooth_saliency(pts, s, k=20, h=0.01)
    assert sm.min() >= s.min() - 1e-12 and sm.max() <= s.max() + 1e-12
    assert sm.std() < s.std()
    # huge h: plain mean over the 20 neighbours
    flat = saliency.smooth_saliency(pts, s, k=20, h=1e6)
    from pcsnet.sampling import knn

    _, idx = knn(pts, pts, 20)
    np.testing.assert_allclose(flat, s[idx].mean(axis=1), rtol=1e-9)


def test_coarse_saliency_finds_box_edges_under_noise():
    from scipy.stats import spearmanr

    box = trimesh.creation.box(extents=(1, 1, 1))
    pts = sample_surface(box.vertices, box.faces, 30000, seed=0)[0]
    noisy = pts + np.random.default_rng(4).normal(0, 0.01, pts.shape)
    a = np.sort(np.abs(pts), axis=1)
    near_edge, flat = a[:, 1] > 0.45, a[:, 1] < 0.3
    coarse = saliency.coarse_saliency(noisy, 2000, seed=0)
    assert coarse.shape == (30000,) and (coarse >= 0).all()
    assert coarse[near_edge].mean() > 3 * coarse[flat].mean()
    # at full resolution the noise hides the edges; on the subsample they show
    fine = saliency.saliency(noisy)
    assert fine[near_edge].mean() < 1.5 * fine[flat].mean()
    clean = saliency.coarse_saliency(pts, 2000, seed=0)
    assert spearmanr(coarse, clean)[0] > 0.5
    # deterministic for a seed; every point takes a subsample point's value
    np.testing.assert_array_equal(coarse, saliency.coarse_saliency(noisy, 2000, seed=0))
    assert len(np.unique(coarse)) <= 2000
    # a subsample as large as the cloud is the whole-cloud computation
    small = pts[:3000]
    full = saliency.coarse_saliency(small, 5000)
    assert full.shape == (3000,) and len(np.unique(full)) > 2000
    with pytest.raises(ValueError, match="sub must exceed"):
        saliency.coarse_saliency(pts, 10)


def test_coarse_saliency_draws_average_out_the_subsample():
    rng = np.random.default_rng(0)
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    pts = sample_surface(mesh.vertices, mesh.faces, 30000, seed=0)[0]
    noisy = pts + rng.normal(0.0, 0.01, pts.shape)
    one = saliency.coarse_saliency(noisy, 2000, seed=0)
    np.testing.assert_array_equal(saliency.coarse_saliency(noisy, 2000, seed=0, draws=1), one)
    eight = saliency.coarse_saliency(noisy, 2000, seed=0, draws=8)
    # a reference from 32 other subsamples: the mean over 8 draws is much nearer to it
    ref = saliency.coarse_saliency(noisy, 2000, seed=1, draws=32)
    r1, r8 = (
        np.corrcoef(np.argsort(np.argsort(x)), np.argsort(np.argsort(ref)))[0, 1]
        for x in (one, eight)
    )
    assert r8 > r1 + 0.05, (r1, r8)
    assert eight.min() >= 0.0 and eight.shape == one.shape
    with pytest.raises(ValueError, match="draws"):
        saliency.coarse_saliency(noisy, 2000, draws=0)
