"""The merge's data filter (pcsnet.pipeline.merge_patches, ``data_filter``): the network's
candidates far from every input point are dropped before the trim, never below M."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcsnet.errors import ParameterError
from pcsnet.pipeline import DATA_FILTER_FACTOR, SimplifyParams, merge_patches, simplify


def _plane_and_lifted(rng):
    """An input grid on z = 0, 300 candidates on it and 20 lifted 0.3 above it."""
    g = np.linspace(-1.0, 1.0, 60)
    unit = np.stack([*np.meshgrid(g, g), np.zeros((60, 60))], axis=-1).reshape(-1, 3)
    near = np.column_stack([rng.uniform(-0.9, 0.9, (300, 2)), np.zeros(300)])
    lifted = np.column_stack([rng.uniform(-0.9, 0.9, (20, 2)), np.full(20, 0.3)])
    cand = np.concatenate([near, lifted])
    return unit, cand, cKDTree(unit).query(cand, k=1)[0]


def test_merge_drops_the_candidates_far_from_the_input():
    unit, cand, dist = _plane_and_lifted(np.random.default_rng(0))
    owner = np.zeros(len(cand), dtype=np.int64)
    params = SimplifyParams(points=200)
    out, stats = merge_patches(unit, cand, owner, unit[:1], 200, params, data_distance=dist)
    assert len(out) == 200
    assert stats["off_data"] == 20
    assert np.abs(out[:, 2]).max() == 0.0  # none of the lifted ones is left
    # without the distances the lifted candidates compete in the trim, and some stay
    out_all, stats_all = merge_patches(unit, cand, owner, unit[:1], 200, params)
    assert "off_data" not in stats_all
    assert (out_all[:, 2] > 0).any()


def test_merge_keeps_the_nearest_candidates_when_too_many_are_far():
    unit, cand, dist = _plane_and_lifted(np.random.default_rng(1))
    owner = np.zeros(len(cand), dtype=np.int64)
    out, stats = merge_patches(
        unit, cand, owner, unit[:1], 310, SimplifyParams(points=310), data_distance=dist
    )
    assert len(out) == 310
    assert stats["off_data"] == 10  # the 300 on the plane and the 10 nearest lifted ones stay
    assert (out[:, 2] > 0).sum() == 10
    assert dist[300:].max() > DATA_FILTER_FACTOR * np.median(dist)


def _torus_scan():
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("open3d")
    from pcsnet.scanner import ScanParams, scan

    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)
    return scan(np.asarray(mesh.vertices), np.asarray(mesh.faces), 30000, ScanParams(), seed=1)[0]


def test_filter_runs_on_a_noisy_scan_and_keeps_the_points_near_the_data():
    """A scan-like cloud (occlusion holes, noise along the rays): auto runs the filter as on
    does, the output keeps its count, and its farthest point from the input is nearer than
    without the filter."""
    cloud = _torus_scan()
    tree = cKDTree(cloud)
    runs = {}
    for setting in ("auto", "on", "off"):
        r = simplify(cloud, SimplifyParams(points=3000, threads=1, data_filter=setting))
        assert len(r.points) == 3000
        runs[setting] = r
    assert runs["auto"].meta["data_filter"] and runs["on"].meta["data_filter"]
    assert not runs["off"].meta["data_filter"]
    np.testing.assert_array_equal(runs["auto"].points, runs["on"].points)
    assert runs["on"].meta["merge"]["off_data"] > 0
    assert "off_data" not in runs["off"].meta["merge"]
    far_on = tree.query(runs["on"].points, k=1)[0]
    far_off = tree.query(runs["off"].points, k=1)[0]
    assert far_on.max() < 0.8 * far_off.max()
    assert np.percentile(far_on, 99) < np.percentile(far_off, 99)


def test_auto_leaves_clean_input_alone(torus):
    """On a clean cloud auto does not filter: the same bytes as off; on filters."""
    cloud = torus(6000, seed=3)
    runs = {
        s: simplify(cloud, SimplifyParams(points=600, threads=1, data_filter=s))
        for s in ("auto", "off", "on")
    }
    assert runs["auto"].points.tobytes() == runs["off"].points.tobytes()
    assert not runs["auto"].meta["data_filter"]
    assert runs["on"].meta["data_filter"]
    assert "off_data" in runs["on"].meta["merge"]


def test_bad_setting_is_refused():
    with pytest.raises(ParameterError, match="data_filter"):
        SimplifyParams(points=10, data_filter="always").check()


def test_the_search_built_beside_the_patching_gives_the_merges_result(monkeypatch):
    """Small inputs get the input's search tree and noise estimate on a second thread while
    the patches are cut, large ones in the merge: the same output either way, for each
    filter setting."""
    import pcsnet.pipeline as pipeline

    cloud = _torus_scan()
    for setting in ("auto", "on", "off"):
        params = SimplifyParams(points=2000, threads=1, data_filter=setting, mesh=True)
        beside = simplify(cloud, params)
        with monkeypatch.context() as mp:
            mp.setattr(pipeline, "EARLY_SEARCH_POINTS", 0)
            after = simplify(cloud, params)
        assert beside.points.tobytes() == after.points.tobytes(), setting
        assert beside.faces.tobytes() == after.faces.tobytes(), setting
        assert beside.meta["data_filter"] == after.meta["data_filter"]
