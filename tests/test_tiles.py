"""Tiled simplification: range reads equal whole-file reads, the plan and the shares, and
the stitched result (exactly M, no duplicates, even spacing across tile faces)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcsnet.io import read_points, write_points
from pcsnet.pipeline import SimplifyParams
from pcsnet.tiles import (
    TilePlan,
    apportion,
    core_tiles,
    count_points,
    inside,
    mend_seams,
    open_source,
    partition,
    plan_tiles,
    seam_spacing_ratio,
    simplify_tiled,
)


def wavy_sheet(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform over a gently waved unit square."""
    xy = np.random.default_rng(seed).uniform(0.0, 1.0, (n, 2))
    return np.c_[xy, 0.05 * np.sin(6 * xy[:, 0]) * np.cos(5 * xy[:, 1])]


@pytest.mark.parametrize("ext", [".npy", ".ply", ".laz"])
def test_range_reads_match_the_whole_file_reader(tmp_path: Path, ext: str) -> None:
    if ext == ".laz":
        pytest.importorskip("laspy")
        pytest.importorskip("lazrs")
    pts = wavy_sheet(5000) * 100.0
    path = tmp_path / f"cloud{ext}"
    if ext == ".npy":
        np.save(path, pts.astype(np.float32))
    else:
        write_points(path, pts)
    whole = read_points(path).points
    source = open_source(path)
    assert source.n == count_points(path) == 5000
    parts = [source.read(a, min(5000, a + 1234)) for a in range(0, 5000, 1234)]
    np.testing.assert_array_equal(np.concatenate(parts), whole)


def test_count_points_is_none_without_a_range_reader(tmp_path: Path) -> None:
    path = tmp_path / "cloud.xyz"
    write_points(path, wavy_sheet(100))
    assert count_points(path) is None
    ascii_ply = tmp_path / "ascii.ply"
    write_points(ascii_ply, wavy_sheet(100), ascii=True)
    assert count_points(ascii_ply) is None


def test_apportion_adds_up_and_respects_counts() -> None:
    counts = np.array([10, 0, 7, 3, 1000])
    for m in (1, 5, 17, 500, 1020):
        share = apportion(counts, m)
        assert share.sum() == m and (share <= counts).all()
    np.testing.assert_array_equal(apportion(np.array([5, 5]), 5), [3, 2])  # ties by index
    with pytest.raises(ValueError):
        apportion(np.array([1, 2]), 4)


def test_plan_tiles_partitions_space_evenly() -> None:
    sample = wavy_sheet(20000, seed=1)
    plan = plan_tiles(sample, 6, 0.01)
    assert len(plan) == 6 and plan.margin == pytest.approx(0.04)
    owners = np.stack([inside(sample, plan.lo[t], plan.hi[t]) for t in range(6)])
    assert (owners.sum(axis=0) == 1).all()  # every point in exactly one core
    sizes = owners.sum(axis=1)
    assert sizes.max() - sizes.min() <= 2


def test_mend_seams_keeps_the_count_and_lifts_close_pairs() -> None:
    rng = np.random.default_rng(0)
    left = rng.uniform([0, 0, 0], [0.5, 1, 0], (400, 3))
    right = rng.uniform([0.5, 0, 0], [1, 1, 0], (400, 3))
    plan = plan_tiles(np.r_[left, right], 2, 0.01)
    points = np.r_[left, right]
    owner = np.repeat([0, 1], 400)
    pool = rng.uniform([0.45, 0, 0], [0.55, 1, 0], (2000, 3))
    spacing = float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))
    mended, replaced = mend_seams(points, owner, plan, pool, spacing)
    assert len(mended) == len(points) and replaced > 0
    assert len(np.unique(mended, axis=0)) == len(mended)


@pytest.mark.parametrize("fit_average", ["auto", "on"])
def test_tiled_result_is_exact_without_duplicates_or_seams(tmp_path: Path, fit_average) -> None:
    path = tmp_path / "sheet.npy"
    np.save(path, wavy_sheet(40000))
    params = SimplifyParams(points=4000, threads=1, fit_average=fit_average)
    result = simplify_tiled(path, params, tile_points=10000, chunk_points=15000)
    assert result.meta["tiles"] == 4 and result.meta["chunks"] == 3
    assert result.points.shape == (4000, 3)
    assert len(np.unique(result.points, axis=0)) == 4000
    assert sum(result.meta["tile_shares"]) == 4000
    # spacing at tile faces within 10% of tile insides
    assert abs(seam_spacing_ratio(result.points, result.plan) - 1.0) < 0.10
    plan = TilePlan.from_json(json.loads(json.dumps(result.meta["tile_plan"])))
    np.testing.assert_array_equal(plan.lo, result.plan.lo)
    np.testing.assert_array_equal(plan.hi, result.plan.hi)
    # no gap: every input point has an output within a few output spacings
    d_out = float(np.median(cKDTree(result.points).query(result.points, k=2)[0][:, 1]))
    gap = cKDTree(result.points).query(wavy_sheet(40000), k=1)[0].max()
    assert gap < 3 * d_out
    again = simplify_tiled(path, params, tile_points=10000, chunk_points=15000)
    np.testing.assert_array_equal(again.points, result.points)  # same seed, same output


def test_one_tile_is_plain_simplify_of_the_core(tmp_path: Path) -> None:
    path = tmp_path / "sheet.ply"
    write_points(path, wavy_sheet(3000, seed=2))
    result = simplify_tiled(path, SimplifyParams(points=300, relax=5, threads=1))
    assert result.meta["tiles"] == 1 and result.meta["seam_points_replaced"] == 0
    assert result.points.shape == (300, 3)


def test_laz_by_tiles_reads_chunks_by_seek(tmp_path: Path) -> None:
    pytest.importorskip("laspy")
    pytest.importorskip("lazrs")
    path = tmp_path / "sheet.laz"
    fields = {
        "classification": np.full(12000, 2, dtype=np.uint8),
        "intensity": np.arange(12000, dtype=np.uint16),
    }
    write_points(path, wavy_sheet(12000, seed=4) * 100.0, attributes=fields)
    params = SimplifyParams(points=1200, relax=5, threads=1)
    result = simplify_tiled(path, params, tile_points=6000, chunk_points=5000)
    assert result.meta["tiles"] == 2 and result.meta["chunks"] == 3
    assert result.points.shape == (1200, 3)
    assert len(np.unique(result.points, axis=0)) == 1200
    # the fields the file uses, as the whole-file reader names them (the point format's
    # other fields, all zero, are none of them), each output with its nearest input point's
    whole = read_points(path)
    assert result.fields == sorted(whole.attributes) == ["classification", "intensity"]
    nearest = cKDTree(whole.points).query(result.points, k=1)[1]
    for name in ("classification", "intensity"):
        np.testing.assert_array_equal(result.attributes[name], whole.attributes[name][nearest])
    assert result.las_header is not None


@pytest.mark.parametrize("n_tiles", [1, 2, 7, 40])
def test_partition_matches_testing_every_tile(n_tiles) -> None:
    # the pieces and core counts equal those of testing every point against every box, in
    # the points' order, also for points exactly on a cut plane
    sample = wavy_sheet(20000, seed=3)
    plan = plan_tiles(sample, n_tiles, 0.01)
    points = wavy_sheet(30000, seed=4)
    for axis in (0, 1):  # 50 points on a cut plane across each axis that has one
        faces = plan.lo[:, axis][np.isfinite(plan.lo[:, axis])]
        if len(faces):
            points[50 * axis : 50 * axis + 50, axis] = faces[-1]
    pieces, counts = partition(points, plan.lo, plan.hi, plan.margin)
    for t in range(n_tiles):
        np.testing.assert_array_equal(
            pieces[t], points[inside(points, plan.lo[t], plan.hi[t], plan.margin)]
        )
        assert counts[t] == inside(points, plan.lo[t], plan.hi[t]).sum()
    assert counts.sum() == len(points)
    np.testing.assert_array_equal(
        core_tiles(points, plan.lo, plan.hi),
        np.argmax(
            np.stack([inside(points, plan.lo[t], plan.hi[t]) for t in range(n_tiles)]), axis=0
        ),
    )


def test_core_tiles_without_the_grid_gives_the_same_owners(monkeypatch) -> None:
    import pcsnet.tiles as tiles

    plan = plan_tiles(wavy_sheet(20000, seed=5), 12, 0.01)
    points = wavy_sheet(5000, seed=6)
    with_grid = core_tiles(points, plan.lo, plan.hi)
    monkeypatch.setattr(tiles, "GRID_CELLS", 0)
    np.testing.assert_array_equal(core_tiles(points, plan.lo, plan.hi), with_grid)


def _sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_tiled_normals_are_fitted_and_face_out_across_tiles(tmp_path: Path) -> None:
    """Each tile's outputs carry the normal of the surface fitted at them; oriented over the
    whole output, every one faces out of the sphere, whichever tile it came from."""
    path = tmp_path / "sphere.npy"
    np.save(path, _sphere(40000))
    result = simplify_tiled(path, SimplifyParams(points=4000, threads=1), tile_points=10000)
    assert result.meta["tiles"] == 4 and result.normals.shape == (4000, 3)
    assert result.normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(result.normals, axis=1), 1.0, atol=1e-5)
    radial = result.points / np.linalg.norm(result.points, axis=1, keepdims=True)
    cos = (result.normals * radial).sum(axis=1)
    assert cos.min() > 0  # outward everywhere: one orientation over all the tiles
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 2.0
    assert result.fields == []
    assert result.meta["attributes"] == "attributes kept: normals (fitted); dropped: none"


def test_tiled_path_carries_the_nearest_input_points_fields(tmp_path: Path) -> None:
    """Each output takes the fields of its nearest input point, in their stored type; a
    field left at zero everywhere is none; without ``carry`` the fields are named as
    dropped."""
    path = tmp_path / "sheet.ply"
    pts = wavy_sheet(20000, seed=3)
    fields = {"intensity": np.arange(20000, dtype=np.uint16), "unused": np.zeros(20000)}
    write_points(path, pts, attributes=fields)
    params = SimplifyParams(points=2000, threads=1)
    result = simplify_tiled(path, params, tile_points=8000)
    assert result.meta["tiles"] == 3 and result.fields == ["intensity"]
    assert list(result.attributes) == ["intensity"]
    got = result.attributes["intensity"]
    assert got.dtype == np.uint16 and len(got) == 2000
    np.testing.assert_array_equal(got, cKDTree(pts).query(result.points, k=1)[1])
    assert (
        result.meta["attributes"] == "attributes kept: intensity, normals (fitted); dropped: none"
    )
    assert np.abs(result.normals[:, 2]).min() > 0.8  # the sheet is nearly flat
    bare = simplify_tiled(path, params, tile_points=8000, carry=False)
    np.testing.assert_array_equal(bare.points, result.points)
    assert bare.attributes == {}
    assert bare.meta["attributes"] == (
        "attributes kept: normals (fitted); dropped: intensity (attributes=drop)"
    )


def test_tiled_path_keeps_the_inputs_own_normals(tmp_path: Path) -> None:
    """An input with normals gives each output its nearest input point's, as in one
    process, not a fitted one."""
    path = tmp_path / "sphere.ply"
    pts = _sphere(30000, seed=2)
    given = np.roll(pts, 1, axis=1)  # normals unlike any fitted one: the test can tell
    write_points(path, pts, normals=given)
    result = simplify_tiled(path, SimplifyParams(points=3000, threads=1), tile_points=10000)
    assert result.fields == ["normals"] and result.attributes == {}
    nearest = cKDTree(pts).query(result.points, k=1)[1]
    np.testing.assert_allclose(result.normals, given[nearest], atol=1e-6)
    assert result.meta["attributes"] == "attributes kept: normals (input); dropped: none"
