"""Attributes carried from the input onto the outputs (pcsnet.attributes), compressed PCD
and coloured PLY as Open3D writes them, through the io layer, the CLI and the service."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcsnet import attributes, cli
from pcsnet import io as pio
from pcsnet.attributes import AttributeMap, for_outputs
from pcsnet.errors import InputError

o3d = pytest.importorskip("open3d")


def _sphere(n: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _colours(points: np.ndarray) -> np.ndarray:
    """(N, 3) colours in [0, 1] that vary smoothly over the shape."""
    return np.clip((points - points.min(0)) / np.ptp(points, axis=0), 0, 1)


def _o3d_cloud(points: np.ndarray, normals: bool = True):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(_colours(points))
    if normals:
        cloud.normals = o3d.utility.Vector3dVector(points / np.linalg.norm(points, axis=1)[:, None])
    return cloud


# ------------------------------------------------------------------------------- PCD


@pytest.mark.parametrize("normals", [True, False])
def test_open3d_compressed_pcd_is_read(tmp_path, normals):
    """Open3D's compressed=True writes DATA binary_compressed (LZF): once refused."""
    pts = _sphere(5000)
    cloud = _o3d_cloud(pts, normals)
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), cloud, compressed=True)
    o3d.io.write_point_cloud(str(tmp_path / "b.pcd"), cloud, compressed=False)
    assert b"DATA binary_compressed" in (tmp_path / "c.pcd").read_bytes()[:400]
    packed, plain = pio.read_points(tmp_path / "c.pcd"), pio.read_points(tmp_path / "b.pcd")
    np.testing.assert_array_equal(packed.points, plain.points)  # the uncompressed twin
    np.testing.assert_allclose(packed.points, pts, atol=1e-6)
    assert (packed.normals is not None) == normals
    rgb = np.stack([packed.attributes[c] for c in ("red", "green", "blue")], 1)
    np.testing.assert_allclose(rgb, np.round(_colours(pts) * 255), atol=1)


def test_corrupt_compressed_pcd_is_one_line(tmp_path):
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), _o3d_cloud(_sphere(500)), compressed=True)
    data = (tmp_path / "c.pcd").read_bytes()
    for bad in (data[:-50], data[: data.index(b"binary_compressed") + 30]):
        with pytest.raises(InputError) as info:
            pio.read_points_bytes(bad, "c.pcd")
        assert "\n" not in str(info.value) and "c.pcd" in str(info.value)


def test_our_pcd_output_is_read_by_open3d(tmp_path):
    pts = _sphere(400)
    rgb = (np.round(_colours(pts) * 255)).astype(np.uint8)
    attrs = {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}
    attrs["intensity"] = np.arange(400, dtype=np.uint16)
    pio.write_points(tmp_path / "o.pcd", pts, normals=pts, attributes=attrs)
    back = o3d.io.read_point_cloud(str(tmp_path / "o.pcd"))
    np.testing.assert_allclose(np.asarray(back.points), pts, atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.colors) * 255, rgb, atol=0.51)
    again = pio.read_points(tmp_path / "o.pcd")
    np.testing.assert_array_equal(again.attributes["intensity"], attrs["intensity"])


# ------------------------------------------------------------------- the carrying


def test_nearest_input_values_against_brute_force():
    rng = np.random.default_rng(1)
    src = rng.uniform(size=(2000, 3))
    attrs = {"classification": rng.integers(0, 20, 2000).astype(np.uint8)}
    attrs["intensity"] = rng.integers(0, 65535, 2000).astype(np.uint16)
    out = rng.uniform(size=(300, 3))
    carried = AttributeMap(src, attrs).at(out)
    brute = np.argmin(((out[:, None, :] - src[None, :, :]) ** 2).sum(-1), axis=1)
    for name, values in attrs.items():
        np.testing.assert_array_equal(carried.attributes[name], values[brute])
        assert carried.attributes[name].dtype == values.dtype
    np.testing.assert_allclose(np.linalg.norm(carried.normals, axis=1), 1, atol=1e-5)


def test_estimated_normals_are_oriented():
    pts = _sphere(20000)
    out = _sphere(1500, seed=5)
    carried = AttributeMap(pts).at(out)
    assert carried.normal_source == "estimated"
    assert np.all(np.einsum("ij,ij->i", carried.normals, out) > 0.9)  # all outward
    rng = np.random.default_rng(2)
    tile = np.column_stack([rng.uniform(0, 100, (2, 20000)).T, rng.normal(0, 0.05, 20000)])
    flat = AttributeMap(tile).at(tile[::20])
    assert np.all(flat.normals[:, 2] > 0.9)  # a terrain tile: up


def test_fitted_normals_are_oriented_and_used_without_input_normals():
    pts = _sphere(20000)
    out = _sphere(1500, seed=5)
    rng = np.random.default_rng(3)
    flipped = out * rng.choice([-1.0, 1.0], size=(len(out), 1))  # unoriented, as fits give
    carried = AttributeMap(pts, {"c": np.arange(20000)}).at(out, fitted=flipped)
    assert carried.normal_source == "fitted"
    np.testing.assert_allclose(carried.normals, out, atol=1e-6)  # the fits' own, outward
    brute = np.argmin(((out[:, None] - pts[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(carried.attributes["c"], brute)
    given = -pts  # input normals still win over fitted ones
    assert AttributeMap(pts, {}, given).at(out, fitted=flipped).normal_source == "input"
    with pytest.raises(ValueError, match="fitted normals"):
        AttributeMap(pts).at(out, fitted=flipped[:10])


@pytest.mark.skipif(attributes._NATIVE is None, reason="pcsnet._fits not built")
@pytest.mark.parametrize("m", [3000, 120_000])  # the tree's and the grid's neighbour search
def test_native_orientation_matches_the_scipy_tree(m, monkeypatch):
    """orient.c (Kruskal with a parity union-find) gives the signs of SciPy's MST walked from
    each part's root: two separate spheres, noisy normals of random sign."""
    rng = np.random.default_rng(7)
    pts = np.concatenate([_sphere(m // 2, seed=1), _sphere(m - m // 2, seed=2) + [3.0, 0, 0]])
    true = pts - np.where(pts[:, :1] > 1.5, [3.0, 0, 0], 0.0)
    noisy = true + rng.normal(0, 0.2, true.shape)
    noisy *= rng.choice([-1.0, 1.0], size=(m, 1)) / np.linalg.norm(noisy, axis=1, keepdims=True)
    amap = AttributeMap(pts[::10])
    native = amap._orient(pts, noisy.copy(), 2)
    monkeypatch.setattr(attributes, "_NATIVE", None)
    fallback = amap._orient(pts, noisy.copy(), 2)
    # the same trees but where float32 weights tie (then the signs may differ at a point)
    assert np.mean(np.all(native == fallback, axis=1)) > 0.999
    # each sphere's normals point out of it (the noise turns none past 90°)
    assert np.all(np.einsum("ij,ij->i", native, true) > 0)
    assert np.all(np.einsum("ij,ij->i", fallback, true) > 0)


def test_pipeline_normals_come_from_the_fits_and_beat_pca_under_noise():
    from pcsnet.pipeline import SimplifyParams, simplify

    rng = np.random.default_rng(4)
    noisy = _sphere(40000, seed=4) + rng.normal(0.0, 0.01, (40000, 3))
    res = simplify(noisy, SimplifyParams(points=4000, relax=5))
    truth = res.points / np.linalg.norm(res.points, axis=1, keepdims=True)

    def error(n):
        return np.degrees(np.arccos(np.clip(np.abs((n * truth).sum(axis=1)), 0, 1))).mean()

    fitted = AttributeMap(noisy).at(res.points, fitted=res.normals)
    pca = AttributeMap(noisy).at(res.points)
    assert error(fitted.normals) < 0.5 * error(pca.normals), (
        error(fitted.normals),
        error(pca.normals),
    )
    assert np.all((fitted.normals * truth).sum(axis=1) > 0)  # outward
    none = simplify(noisy, SimplifyParams(points=4000, relax=0, project="none"))
    assert none.normals is None


def test_input_normals_win_and_drop_drops():
    pts = _sphere(3000)
    given = -pts  # inward on purpose: the input's own orientation is kept
    carried = AttributeMap(pts, {}, given).at(pts[:100])
    np.testing.assert_allclose(carried.normals, given[:100], atol=1e-6)
    on_points, on_mesh, line = for_outputs(
        pts, {"red": np.zeros(3000, np.uint8)}, given, pts[:10], None, "drop", [(".ply", False)]
    )
    assert on_points is None and on_mesh is None
    assert line.startswith("attributes kept: none; dropped: red, normals")


# --------------------------------------------------------------------------- the CLI


@pytest.fixture
def coloured_ply(tmp_path, torus):
    """A coloured torus with normals as Open3D writes PLY."""
    pts = torus(6000, seed=3)
    cloud = _o3d_cloud(pts)
    path = tmp_path / "scan.ply"
    o3d.io.write_point_cloud(str(path), cloud)
    return path, pts


def _simplify(capsys, model, *argv) -> tuple[int, str]:
    code = cli.main(["simplify", *argv, "--model", str(model), "--quiet"])
    return code, capsys.readouterr().err


def test_cli_carries_colours_and_normals(service_model, coloured_ply, tmp_path, capsys):
    """Colour and normals once vanished from the output without a word."""
    src, pts = coloured_ply
    out, mesh = tmp_path / "out.ply", tmp_path / "mesh.obj"
    code, err = _simplify(capsys, service_model, str(src), "-o", str(out), "--points", "600",
                          "--mesh", str(mesh))  # fmt: skip
    assert code == 0, err
    assert "attributes kept: red, green, blue, normals (input); dropped: none" in err
    result = pio.read_points(out)
    assert len(result) == 600 and result.normals is not None
    source = pio.read_points(src)
    nearest = cKDTree(source.points).query(result.points)[1]
    for c in ("red", "green", "blue"):
        np.testing.assert_array_equal(result.attributes[c], source.attributes[c][nearest])
    text = mesh.read_text()
    v_line = next(ln for ln in text.splitlines() if ln.startswith("v "))
    assert len(v_line.split()) == 7 and "\nvn " in text and "//" in text


def test_cli_drop_keeps_the_same_points(service_model, coloured_ply, tmp_path, capsys):
    src, _ = coloured_ply
    keep, drop = tmp_path / "keep.ply", tmp_path / "drop.ply"
    code, _ = _simplify(capsys, service_model, str(src), "-o", str(keep), "--points", "500")
    assert code == 0
    code, err = _simplify(capsys, service_model, str(src), "-o", str(drop), "--points", "500",
                          "--attributes", "drop")  # fmt: skip
    assert code == 0 and "dropped: red, green, blue, normals" in err
    kept, dropped = pio.read_points(keep), pio.read_points(drop)
    np.testing.assert_array_equal(kept.points, dropped.points)  # attributes move no point
    assert dropped.attributes == {} and dropped.normals is None


def test_cli_xyz_output_says_what_it_dropped(service_model, coloured_ply, tmp_path, capsys):
    src, _ = coloured_ply
    code, err = _simplify(capsys, service_model, str(src), "-o", str(tmp_path / "o.xyz"),
                          "--points", "400")  # fmt: skip
    assert code == 0
    assert "kept: normals (input); dropped: red, green, blue (not held by xyz)" in err
    assert np.loadtxt(tmp_path / "o.xyz").shape == (400, 6)


def test_cli_compressed_pcd_round_trip(service_model, tmp_path, capsys, torus):
    pts = torus(5000, seed=4)
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), _o3d_cloud(pts), compressed=True)
    code, err = _simplify(capsys, service_model, str(tmp_path / "c.pcd"), "-o",
                          str(tmp_path / "o.pcd"), "--points", "500")  # fmt: skip
    assert code == 0, err
    back = o3d.io.read_point_cloud(str(tmp_path / "o.pcd"))
    assert len(back.points) == 500 and back.has_colors() and back.has_normals()


# ----------------------------------------------------------------------- the service


def test_service_carries_and_drops(live_server, coloured_ply):
    src, _ = coloured_ply
    data = src.read_bytes()
    with httpx.Client(base_url=live_server.url, timeout=120) as client:
        r = client.post("/v1/simplify", files={"file": ("s.ply", data)}, data={"points": "400"})
        assert r.status_code == 200, r.text
        assert r.headers["x-attributes"].startswith("attributes kept: red, green, blue, normals")
        out = pio.read_points_bytes(r.content, "o.ply")
        assert {"red", "green", "blue"} <= set(out.attributes) and out.normals is not None
        form = {"points": "400", "attributes": "drop"}
        r = client.post("/v1/simplify", files={"file": ("s.ply", data)}, data=form)
        assert r.status_code == 200 and "dropped: red, green, blue" in r.headers["x-attributes"]
        assert pio.read_points_bytes(r.content, "o.ply").attributes == {}
        form = {"points": "400", "output": "mesh", "format": "obj"}
        r = client.post("/v1/simplify", files={"file": ("s.ply", data)}, data=form)
        assert r.status_code == 200 and "\nvn " in r.text
        form = {"points": "400", "attributes": "some"}
        r = client.post("/v1/simplify", files={"file": ("s.ply", data)}, data=form)
        assert r.status_code == 422 and r.json()["error"]["code"]
        o3d_pcd = src.with_suffix(".pcd")
        o3d.io.write_point_cloud(str(o3d_pcd), o3d.io.read_point_cloud(str(src)), compressed=True)
        files = {"file": ("s.pcd", o3d_pcd.read_bytes())}
        r = client.post("/v1/simplify", files=files, data={"points": "300", "format": "pcd"})
        assert r.status_code == 200, r.text
        assert len(pio.read_points_bytes(r.content, "o.pcd")) == 300


@pytest.mark.parametrize("scale", [1e-200, 1.0, 1e200])
def test_lookup_survives_any_scale_and_a_far_outlier(scale):
    """Squared distances of 1e200-scaled or ±1e300 coordinates overflow: the lookup runs in
    a frame set by the bulk of the cloud, clipped, so every output gets a unit normal."""
    pts = np.r_[_sphere(3000) * scale, [[1e300, -1e300, 0.0]]]
    carried = AttributeMap(pts, {"i": np.arange(3001)}).at(pts[:500])
    np.testing.assert_array_equal(carried.attributes["i"], np.arange(500))
    np.testing.assert_allclose(np.linalg.norm(carried.normals, axis=1), 1, atol=1e-4)
    assert np.all(np.einsum("ij,ij->i", carried.normals, pts[:500] / scale) > 0.9)
