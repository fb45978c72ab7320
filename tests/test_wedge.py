"""The wedge stage (pcsnet.wedge): points near a sharp edge moved from the rounded fit onto
the plane of their side; nothing moves on a smooth surface."""

import numpy as np
import pytest
import trimesh

from pcsnet.errors import ParameterError
from pcsnet.pipeline import SimplifyParams, simplify
from pcsnet.project import project_auto
from pcsnet.sampling import sample_surface
from pcsnet.wedge import support, wedge_fits


def _cube_distance(p: np.ndarray) -> np.ndarray:
    """Distance of ``p`` to the surface of the cube [-0.5, 0.5]³."""
    q = np.abs(p) - 0.5
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + np.abs(inside)


def _cube(n: int, sigma: float, seed: int = 0) -> np.ndarray:
    box = trimesh.creation.box()
    pts, _ = sample_surface(box.vertices, box.faces, n, seed=seed)
    return pts + np.random.default_rng(seed).normal(0.0, sigma, pts.shape)


@pytest.fixture(scope="module")
def projected_cube():
    cloud = _cube(40_000, 0.01)
    rng = np.random.default_rng(1)
    start = cloud[rng.choice(len(cloud), 3000, replace=False)]
    out, meta, fits = project_auto(start, cloud, with_fits=True)
    return cloud, out, meta


def test_points_at_the_edges_move_onto_the_faces(projected_cube):
    """On a noisy cube the projection rounds the edges; the wedge moves the points there onto
    the faces: their distance to the cube falls by more than a third, and the points it
    moves lie near an edge."""
    cloud, out, meta = projected_cube
    sigma = 0.01
    moved, keep, normals = wedge_fits(out, cloud, support(meta["k"]), sigma)
    assert keep.sum() > 50
    before, after = _cube_distance(out[keep]), _cube_distance(moved[keep])
    assert after.mean() < 0.67 * before.mean()
    np.testing.assert_array_equal(moved[~keep], out[~keep])
    # two of the three coordinates near ±0.5: within reach of an edge
    near = (np.abs(np.abs(out[keep]) - 0.5) < 0.08).sum(axis=1) >= 2
    assert near.mean() > 0.9
    # each moved point takes its face's normal, along one axis (but near a corner, where a
    # third face meets the two)
    along = np.abs(normals[keep]).max(axis=1)
    assert np.median(along) > 0.99 and (along > 0.95).mean() > 0.95


def test_nothing_moves_on_a_smooth_surface():
    sphere = trimesh.creation.icosphere(subdivisions=5)
    cloud, _ = sample_surface(sphere.vertices, sphere.faces, 40_000, seed=0)
    cloud += np.random.default_rng(0).normal(0.0, 0.01, cloud.shape)
    start = cloud[np.random.default_rng(1).choice(len(cloud), 3000, replace=False)]
    out, meta = project_auto(start, cloud)
    moved, keep, _ = wedge_fits(out, cloud, support(meta["k"]), 0.01)
    assert keep.mean() < 0.01


def test_threads_do_not_change_the_result(projected_cube):
    cloud, out, meta = projected_cube
    one = wedge_fits(out, cloud, support(meta["k"]), 0.01, workers=1)
    two = wedge_fits(out, cloud, support(meta["k"]), 0.01, workers=2)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)


def test_tiny_inputs_come_back_unchanged():
    pts = np.random.default_rng(0).normal(size=(5, 3))
    moved, keep, normals = wedge_fits(pts, pts, 64, 0.01)
    np.testing.assert_array_equal(moved, pts)
    assert not keep.any() and not normals.any()


def test_the_pipeline_runs_it_when_asked():
    """``wedge``: off (the default) never runs the stage, on runs it in either mode; where it
    runs its record is in the timings and the meta, the points lie closer to the cube and
    the output normals of the moved points are their planes'."""
    cloud = _cube(20_000, 0.01)
    runs = {
        (mode, setting): simplify(
            cloud, SimplifyParams(points=1500, mode=mode, wedge=setting, threads=1)
        )
        for mode, setting in (("uniform", "off"), ("uniform", "on"), ("adaptive", "on"))
    }
    assert "wedge" not in runs["uniform", "off"].timings
    assert SimplifyParams().wedge == "off"
    for key in (("uniform", "on"), ("adaptive", "on")):
        r = runs[key]
        assert "wedge" in r.timings and r.meta["wedge"]["moved"] > 0
    on, off = runs["uniform", "on"], runs["uniform", "off"]
    assert _cube_distance(on.points).mean() < _cube_distance(off.points).mean()
    assert np.abs(on.normals).max(axis=1).mean() > np.abs(off.normals).max(axis=1).mean()


def test_bad_setting_is_a_parameter_error():
    with pytest.raises(ParameterError, match="wedge"):
        SimplifyParams(points=10, wedge="auto").check()
