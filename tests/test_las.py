"""LAS/LAZ as laspy writes them (versions 1.0-1.4, point formats 0-10, VLRs and EVLRs,
LAZ): read, written back with scale, offset and CRS records kept, and round-tripped
through the CLI and the service; the las extra and the Docker image that installs it."""

from __future__ import annotations

import io
import re
import struct
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import finished_job

from pcsnet import cli
from pcsnet import io as pio
from pcsnet.errors import InputError

laspy = pytest.importorskip("laspy")

ROOT = Path(__file__).resolve().parents[1]
WKT = b'PROJCS["WGS 84 / UTM zone 32N"]'
# (version, point format) pairs laspy writes; 1.0 is made from 1.1 by its version byte
LAYOUTS = [("1.1", 0), ("1.1", 1), ("1.2", 2), ("1.2", 3), ("1.3", 4), ("1.3", 5)]
LAYOUTS += [("1.4", f) for f in range(6, 11)]


def _torus(n: int, seed: int = 0) -> np.ndarray:
    u, v = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, (2, n))
    ring = 1.0 + 0.35 * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], axis=1)


def las_bytes(
    version: str = "1.2",
    point_format: int = 3,
    n: int = 3000,
    *,
    vlr: bool = True,
    evlr: bool = False,
    compress: bool = False,
    extra: bool = False,
) -> bytes:
    """A torus tile in UTM-like coordinates as laspy writes it: scale 1 mm, a projection
    VLR, classification by height, intensity, colour where the point format has it."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([500000.0, 4000000.0, 100.0])
    if vlr:
        header.vlrs.append(laspy.VLR("LASF_Projection", 2112, "wkt", WKT))
    if extra:
        header.add_extra_dim(laspy.ExtraBytesParams("reflectance", "f4"))
    las = laspy.LasData(header)
    pts = _torus(n) * 10 + header.offsets
    las.x, las.y, las.z = pts.T
    las.intensity = np.arange(n) % 4000
    las.classification = np.where(pts[:, 2] > header.offsets[2], 6, 2)
    if "red" in las.point_format.dimension_names:
        las.red = np.linspace(0, 65535, n).astype(np.uint16)
        las.green = np.full(n, 32768, np.uint16)
        las.blue = 65535 - las.red
    if extra:
        las.reflectance = np.linspace(0, 1, n).astype(np.float32)
    if evlr:
        from laspy.vlrs.vlrlist import VLRList

        las.evlrs = VLRList([laspy.VLR("LASF_Projection", 2112, "wkt evlr", WKT * 3)])
    buf = io.BytesIO()
    las.write(buf, do_compress=compress)
    return buf.getvalue()


def _las(data: bytes):
    return laspy.read(io.BytesIO(data))


# ------------------------------------------------------------------------------- reading


def test_las12_with_projection_vlr_is_read():
    """LAS 1.2 with a VLR: the pre-check once read 1.4's EVLR count at byte 243 (inside
    the VLR) and refused the file."""
    data = las_bytes("1.2", 3)
    cloud = pio.read_points_bytes(data, "t.las")
    assert len(cloud) == 3000
    np.testing.assert_allclose(cloud.points, np.column_stack(_xyz(data)), atol=1e-9)


def _xyz(data: bytes):
    las = _las(data)
    return np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)


@pytest.mark.parametrize(("version", "point_format"), LAYOUTS)
@pytest.mark.parametrize("compress", [False, True], ids=["las", "laz"])
def test_every_version_and_point_format(version, point_format, compress):
    data = las_bytes(version, point_format, 500, evlr=version == "1.4", compress=compress)
    cloud = pio.read_points_bytes(data, "t.laz" if compress else "t.las")
    np.testing.assert_allclose(cloud.points, np.column_stack(_xyz(data)), atol=1e-9)
    assert cloud.attributes["classification"].max() == 6
    assert "intensity" in cloud.attributes
    assert ("red" in cloud.attributes) == ("red" in _las(data).point_format.dimension_names)
    assert cloud.las_header is not None


def test_las10_is_read():
    data = bytearray(las_bytes("1.1", 1, 400))
    data[25] = 0  # LAS 1.0 has the layout of 1.1
    cloud = pio.read_points_bytes(bytes(data), "old.las")
    assert len(cloud) == 400


def test_laz_is_read_with_the_las_extra():
    """The las extra brings a LAZ backend (lazrs): LAZ 1.2 and 1.4 read."""
    assert laspy.LazBackend.detect_available(), "the las extra installs lazrs"
    for version, fmt in (("1.2", 3), ("1.4", 7)):
        data = las_bytes(version, fmt, compress=True, evlr=version == "1.4")
        assert len(pio.read_points_bytes(data, "t.laz")) == 3000


def test_las_extra_pins_a_laz_backend():
    text = (ROOT / "pyproject.toml").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("las = "))
    assert re.search(r'"laspy==[\d.]+"', line) and re.search(r'"lazrs==[\d.]+"', line)


def test_evlr_count_is_checked_for_14_only():
    data = bytearray(las_bytes("1.4", 6, 200, evlr=True))
    struct.pack_into("<I", data, 243, 2**32 - 1)
    with pytest.raises(InputError, match="EVLRs"):
        pio.read_points_bytes(bytes(data), "t.las")
    for version in ("1.2", "1.3"):  # there, bytes 243..246 lie in the first VLR
        data = las_bytes(version, 1, 200)
        assert struct.unpack_from("<I", data, 243)[0] * 60 > len(data)
        assert len(pio.read_points_bytes(data, "t.las")) == 200


# ------------------------------------------------------------------------------- writing


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_las_output_keeps_scale_offset_crs_and_fields(ext):
    data = las_bytes("1.4", 7, 600, evlr=True, extra=True)
    cloud = pio.read_points_bytes(data, "t.las")
    keep = np.arange(0, 600, 3)
    attrs = {k: v[keep] for k, v in cloud.attributes.items()}
    out = pio.points_to_bytes(
        cloud.points[keep], ext, attributes=attrs, las_header=cloud.las_header
    )
    las, src = _las(out), _las(data)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 7
    np.testing.assert_array_equal(las.header.scales, src.header.scales)
    np.testing.assert_array_equal(las.header.offsets, src.header.offsets)
    assert any(getattr(v, "string", None) == WKT.decode() for v in las.header.vlrs) or any(
        v.record_id == 2112 for v in las.header.vlrs
    )
    assert [e.record_id for e in las.evlrs] == [2112]
    assert las.header.are_points_compressed == (ext == "laz")
    np.testing.assert_array_equal(np.asarray(las.classification), src.classification[keep])
    np.testing.assert_array_equal(np.asarray(las.red), src.red[keep])
    np.testing.assert_allclose(np.asarray(las.reflectance), src.reflectance[keep])
    np.testing.assert_allclose(np.asarray(las.x), src.x[keep], atol=1e-9)


def test_las_output_from_a_ply_input_picks_a_fine_scale():
    pts = _torus(300)
    rgb = {c: np.full(300, 200, np.uint8) for c in ("red", "green", "blue")}
    las = _las(pio.points_to_bytes(pts, "las", attributes=rgb))
    assert las.header.point_format.id == 7
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), pts, atol=1e-7)
    assert int(las.red[0]) == 200 * 257  # 8-bit colour scaled to LAS's 16 bits


# ------------------------------------------------------------------ CLI and service


@pytest.mark.parametrize(
    ("version", "point_format", "ext"),
    [("1.2", 3, "las"), ("1.3", 5, "las"), ("1.4", 7, "las"), ("1.2", 3, "laz"), ("1.4", 8, "laz")],
)
def test_cli_round_trip(service_model, tmp_path, capsys, version, point_format, ext):
    src = tmp_path / f"tile.{ext}"
    src.write_bytes(las_bytes(version, point_format, evlr=version == "1.4", compress=ext == "laz"))
    out, mesh = tmp_path / f"out.{ext}", tmp_path / "mesh.ply"
    argv = ["simplify", str(src), "-o", str(out), "--mesh", str(mesh), "--points", "400"]
    code = cli.main([*argv, "--model", str(service_model), "--quiet"])
    err = capsys.readouterr().err
    assert code == 0, err
    las = _las(out.read_bytes())
    assert len(las.points) == 400 and str(las.header.version) == version
    np.testing.assert_array_equal(las.header.offsets, [500000.0, 4000000.0, 100.0])
    assert any(v.record_id == 2112 for v in las.header.vlrs)
    assert [e.record_id for e in las.evlrs or []] == ([2112] if version == "1.4" else [])
    assert set(np.unique(las.classification)) <= {2, 6}
    assert "attributes kept: intensity, classification" in err
    vertices = pio.read_points(mesh)
    assert {"red", "green", "blue"} <= set(vertices.attributes) or "red" not in err
    assert vertices.normals is not None


def test_cli_bad_las_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.las"
    bad.write_bytes(las_bytes()[:300])
    code = cli.main(["simplify", str(bad), "-o", str(tmp_path / "o.las"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "bad.las" in err
    assert str(tmp_path) not in err and not (tmp_path / "o.las").exists()


@pytest.mark.parametrize(("version", "ext"), [("1.2", "las"), ("1.3", "las"), ("1.4", "laz")])
def test_service_round_trip(live_server, version, ext):
    data = las_bytes(
        version, {"1.2": 3, "1.3": 5}.get(version, 7), evlr=version == "1.4", compress=ext == "laz"
    )
    with httpx.Client(base_url=live_server.url, timeout=120) as client:
        r = client.post(
            "/v1/simplify",
            files={"file": (f"tile.{ext}", data)},
            data={"points": "300", "format": ext},
        )
        assert r.status_code == 200, r.text
        las = _las(r.content)
        assert len(las.points) == 300 and str(las.header.version) == version
        assert any(v.record_id == 2112 for v in las.header.vlrs)
        assert "classification" in r.headers["x-attributes"]
        r = client.post(
            "/v1/simplify",
            files={"file": (f"tile.{ext}", data)},
            data={"points": "300", "output": "mesh", "format": "ply"},
        )
        assert r.status_code == 200, r.text
        mesh = pio.read_points_bytes(r.content, "m.ply")
        assert {"red", "green", "blue"} <= set(mesh.attributes) and mesh.normals is not None
        r = client.post("/v1/simplify", files={"file": ("t.las", data[:300])}, data={"points": "9"})
        assert r.status_code == 400 and r.json()["error"]["code"]


def test_service_job_keeps_las_header(live_server):
    data = las_bytes("1.4", 7, evlr=True, compress=True)
    with httpx.Client(base_url=live_server.url, timeout=120) as client:
        r = client.post(
            "/v1/jobs", files={"file": ("t.laz", data)}, data={"points": "250", "format": "laz"}
        )
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        job = finished_job(client, job_id)
        assert job["status"] == "done", job
        res = client.get(f"/v1/jobs/{job_id}/result")
        las = _las(res.content)
        assert len(las.points) == 250 and [e.record_id for e in las.evlrs] == [2112]
        assert np.asarray(las.red).max() > 255  # colour carried, 16-bit as in the input
        assert "red" in res.headers["x-attributes"]


# ------------------------------------------------------------------------------ Docker


def test_docker_image_installs_the_las_extra():
    """The image's requirements line takes the las extra (laspy and lazrs): the line's own
    script is run against pyproject.toml; nothing is built."""
    text = (ROOT / "docker" / "Dockerfile").read_text()
    line = next(ln for ln in text.splitlines() if "> /tmp/requirements.txt" in ln)
    script = re.search(r'python -c "(.*)" > /tmp/requirements.txt', line).group(1)
    listed = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    assert any(r.startswith("laspy==") for r in listed), listed
    assert any(r.startswith("lazrs==") for r in listed), listed
