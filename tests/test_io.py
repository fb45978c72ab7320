"""Tests for pcsnet.io: round trips, hand-written fixtures, malformed inputs, atomic writes."""

from __future__ import annotations

import csv
import io
import struct
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pcsnet import io as pio
from pcsnet.errors import (
    DependencyError,
    InputError,
    ParameterError,
    TooLargeError,
    UnsupportedFormatError,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
READ_ERRORS = (InputError, UnsupportedFormatError, TooLargeError, DependencyError)


def _cloud(n: int = 50, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * 10.0
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals.astype(np.float32)


def _cube() -> tuple[np.ndarray, np.ndarray]:
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
        dtype=np.float64,
    )
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]
    faces = np.array([[q[0], q[i], q[i + 1]] for q in quads for i in (1, 2)], dtype=np.int64)
    return vertices, faces


def _raises(exc_type: type, fn, *args, **kwargs) -> str:
    """Assert fn raises exc_type with a one-line message; return the message."""
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    message = str(info.value)
    assert message and "\n" not in message and "Traceback" not in message
    return message


def _ply_bytes(header_lines: list[str], body: bytes, fmt: str = "binary_little_endian") -> bytes:
    head = ["ply", f"format {fmt} 1.0", *header_lines, "end_header"]
    return ("\n".join(head) + "\n").encode("ascii") + body


# ------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("ascii", [False, True])
@pytest.mark.parametrize("with_normals", [False, True])
@pytest.mark.parametrize("ext", [".ply", ".xyz", ".PLY"])
def test_write_read_points_round_trip(tmp_path, ext, with_normals, ascii):
    points, normals = _cloud()
    path = tmp_path / f"cloud{ext}"
    pio.write_points(path, points, normals=normals if with_normals else None, ascii=ascii)
    cloud = pio.read_points(path)
    assert cloud.points.dtype == np.float64 and cloud.points.shape == (50, 3)
    np.testing.assert_array_equal(cloud.points, points)  # doubles / shortest repr: exact
    assert cloud.dropped_nonfinite == 0
    assert cloud.source_format == ext.lower().lstrip(".")
    if with_normals:
        assert cloud.normals.dtype == np.float32
        np.testing.assert_allclose(cloud.normals, normals, atol=1e-6)
    else:
        assert cloud.normals is None
    assert len(cloud) == 50


@pytest.mark.parametrize("ext,ascii", [(".ply", False), (".ply", True), (".obj", False)])
def test_write_read_mesh_round_trip(tmp_path, ext, ascii):
    vertices, faces = _cube()
    path = tmp_path / f"cube{ext}"
    pio.write_mesh(path, vertices, faces, ascii=ascii)
    v, f = pio.read_mesh(path)
    assert v.dtype == np.float64 and f.dtype == np.int64
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f, faces)
    assert len(pio.read_points(path)) == 8


@pytest.mark.parametrize("fmt", ["ply", "xyz", ".PLY"])
def test_points_bytes_round_trip(fmt):
    points, normals = _cloud(20)
    data = pio.points_to_bytes(points, fmt, normals=normals)
    cloud = pio.read_points_bytes(data, "upload." + fmt.lstrip("."))
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_allclose(cloud.normals, normals, atol=1e-6)


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_mesh_bytes_round_trip(fmt):
    vertices, faces = _cube()
    v, f = pio.read_mesh_bytes(pio.mesh_to_bytes(vertices, faces, fmt), f"m.{fmt}")
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f, faces)


def test_unsupported_write_formats():
    points, _ = _cloud(5)
    _raises(UnsupportedFormatError, pio.points_to_bytes, points, "obj")
    _raises(UnsupportedFormatError, pio.mesh_to_bytes, *_cube(), "xyz")


def test_write_validates_arrays(tmp_path):
    points, _ = _cloud(5)
    _raises(ParameterError, pio.write_points, tmp_path / "a.ply", points[:, :2])
    _raises(ParameterError, pio.write_points, tmp_path / "a.ply", points, normals=points[:3])
    bad = points.copy()
    bad[0, 0] = np.nan
    _raises(ParameterError, pio.write_points, tmp_path / "a.ply", bad)
    vertices, faces = _cube()
    _raises(ParameterError, pio.write_mesh, tmp_path / "a.ply", vertices, faces + 100)
    _raises(ParameterError, pio.write_mesh, tmp_path / "a.ply", vertices, faces.astype(float))
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------- hand-made fixtures


def test_ply_shuffled_properties_extras_and_faces(tmp_path):
    points, normals = _cloud(4)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], dtype=np.uint8)
    vdt = np.dtype(
        [
            ("red", "u1"),
            ("nz", "<f4"),
            ("z", "<f8"),
            ("green", "u1"),
            ("x", "<f8"),
            ("quality", "<f4"),
            ("nx", "<f4"),
            ("y", "<f8"),
            ("blue", "u1"),
            ("ny", "<f4"),
        ]
    )
    body = np.zeros(4, vdt)
    for i, a in enumerate("xyz"):
        body[a] = points[:, i]
        body["n" + a] = normals[:, i]
    body["red"], body["green"], body["blue"] = rgb.T
    header = ["comment made by hand", "obj_info test", "element vertex 4"]
    header += [f"property {t} {n}" for n, t in [
        ("red", "uchar"), ("nz", "float"), ("z", "double"), ("green", "uint8"), ("x", "float64"),
        ("quality", "float32"), ("nx", "float"), ("y", "double"), ("blue", "uchar"),
        ("ny", "float"),
    ]]  # fmt: skip
    header += ["element face 2", "property list uchar int vertex_indices", "property uchar flag"]
    faces = struct.pack("<B3iB", 3, 0, 1, 2, 7) + struct.pack("<B3iB", 3, 0, 2, 3, 7)
    path = tmp_path / "shuffled.ply"
    path.write_bytes(_ply_bytes(header, body.tobytes() + faces))
    cloud = pio.read_points(path)
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_allclose(cloud.normals, normals)
    v, f = pio.read_mesh(path)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3]])


def test_ply_faces_before_vertices_ascii_and_binary(tmp_path):
    points, _ = _cloud(4)
    rows = "\n".join(" ".join(repr(c) for c in p) for p in points.tolist())
    header = ["element face 2", "property list uchar uint vertex_indices"]
    header += ["element vertex 4", "property double x", "property double y", "property double z"]
    text = "4 0 1 2 3\n3 0 1 2\n" + rows + "\n"
    path = tmp_path / "a.ply"
    path.write_bytes(_ply_bytes(header, text.encode(), "ascii"))
    np.testing.assert_array_equal(pio.read_points(path).points, points)
    _, f = pio.read_mesh(path)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [0, 1, 2]])
    faces = struct.pack("<B4I", 4, 0, 1, 2, 3) + struct.pack("<B3I", 3, 0, 1, 2)
    path.write_bytes(_ply_bytes(header, faces + points.astype("<f8").tobytes()))
    np.testing.assert_array_equal(pio.read_points(path).points, points)
    np.testing.assert_array_equal(pio.read_mesh(path)[1], [[0, 1, 2], [0, 2, 3], [0, 1, 2]])


def test_ply_big_endian_and_all_scalar_types(tmp_path):
    types = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double"]
    types += ["int8", "uint8", "int16", "uint16", "int32", "uint32", "float32", "float64"]
    codes = {t: pio._PLY_TYPES[t] for t in types}
    for endian, fmt in (("<", "binary_little_endian"), (">", "binary_big_endian")):
        for coord in types:
            fields = [(a, endian + codes[coord]) for a in "xyz"]
            fields += [(f"e{i}", endian + codes[t]) for i, t in enumerate(types)]
            body = np.zeros(3, np.dtype(fields))
            for i, a in enumerate("xyz"):
                body[a] = [1 + i, 20 + i, 100 + i]
            header = ["element vertex 3"] + [f"property {coord} {a}" for a in "xyz"]
            header += [f"property {t} e{i}" for i, t in enumerate(types)]
            path = tmp_path / "types.ply"
            path.write_bytes(_ply_bytes(header, body.tobytes(), fmt))
            got = pio.read_points(path).points
            np.testing.assert_array_equal(got, [[1, 2, 3], [20, 21, 22], [100, 101, 102]])


def test_ply_big_endian_mesh(tmp_path):
    vertices, faces = _cube()
    header = ["element vertex 8"] + [f"property float {a}" for a in "xyz"]
    header += ["element face 12", "property list uchar int vertex_indices"]
    fdt = np.dtype([("n", "u1"), ("i", ">i4", (3,))])
    fbody = np.zeros(12, fdt)
    fbody["n"], fbody["i"] = 3, faces
    body = vertices.astype(">f4").tobytes() + fbody.tobytes()
    path = tmp_path / "be.ply"
    path.write_bytes(_ply_bytes(header, body, "binary_big_endian"))
    v, f = pio.read_mesh(path)
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f, faces)


def test_ply_mixed_polygons_fast_path_matches_walk(tmp_path, monkeypatch):
    vertices, _ = _cube()
    polys = [[0, 3, 2, 1], [4, 5, 6], [0, 1, 5, 4, 7], [2, 3, 7]]
    header = ["element vertex 8"] + [f"property double {a}" for a in "xyz"]
    header += ["element face 4", "property list uchar int vertex_indices"]
    faces = b"".join(struct.pack(f"<B{len(p)}i", len(p), *p) for p in polys)
    path = tmp_path / "mixed.ply"
    path.write_bytes(_ply_bytes(header, vertices.tobytes() + faces))
    _, f = pio.read_mesh(path)
    expected = [[0, 3, 2], [0, 2, 1], [4, 5, 6], [0, 1, 5], [0, 5, 4], [0, 4, 7], [2, 3, 7]]
    np.testing.assert_array_equal(f, expected)
    # All-triangle faces take the structured-dtype path; the slow walk must agree with it.
    tris = np.array(expected)
    body = np.zeros(7, np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    body["n"], body["i"] = 3, tris
    element = pio._PlyElement("face", 7, [pio._PlyProp("vertex_indices", "i4", "u1")])
    walk, end_walk = pio._ply_binary_walk(memoryview(body.tobytes()), 0, element, "<")
    from pcsnet.io import _ply

    # the reader's own module: that is where _ply_binary_element looks the walk up
    monkeypatch.setattr(_ply, "_ply_binary_walk", lambda *a: pytest.fail("slow path used"))
    fast, end_fast = pio._ply_binary_element(memoryview(body.tobytes()), 0, element, "<")
    assert end_walk == end_fast == body.nbytes
    for got in (walk, fast):
        flat, counts = got["vertex_indices"]
        np.testing.assert_array_equal(flat.reshape(-1, 3), tris)
        np.testing.assert_array_equal(counts, 3)


def test_ply_ascii_mixed_polygons(tmp_path):
    header = ["element vertex 5"] + [f"property float {a}" for a in "xyz"]
    header += ["element face 2", "property list uchar int vertex_indices"]
    body = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 1 4\n"
    path = tmp_path / "m.ply"
    path.write_bytes(_ply_bytes(header, body.encode(), "ascii"))
    np.testing.assert_array_equal(pio.read_mesh(path)[1], [[0, 1, 2], [0, 2, 3], [0, 1, 4]])


def test_text_formats(tmp_path):
    points, normals = _cloud(6)
    rows = [" ".join(repr(c) for c in p) for p in points.tolist()]
    (tmp_path / "a.xyz").write_text("# scan\n\n" + "\n".join(rows) + "\n")
    (tmp_path / "b.txt").write_text("\n".join(r.replace(" ", "\t") for r in rows))
    (tmp_path / "c.pts").write_text("6\n" + "\n".join(r + " 12 200 3 4" for r in rows) + "\n")
    with_n = [
        f"{r} {n[0]!r} {n[1]!r} {n[2]!r}" for r, n in zip(rows, normals.tolist(), strict=True)
    ]
    (tmp_path / "d.xyz").write_text("\r\n".join(with_n) + "\r\n")
    csv_rows = [r.replace(" ", ",") for r in rows]
    (tmp_path / "e.csv").write_text("x,y,z,intensity\n" + "\n".join(c + ",5" for c in csv_rows))
    (tmp_path / "f.CSV").write_text("\n".join(csv_rows))
    named = ["nz,z,x,y,nx,ny"]
    for p, n in zip(points, normals, strict=True):
        named.append(",".join(repr(float(v)) for v in (n[2], p[2], p[0], p[1], n[0], n[1])))
    (tmp_path / "g.csv").write_text("\n".join(named))
    for name in ["a.xyz", "b.txt", "c.pts", "d.xyz", "e.csv", "f.CSV", "g.csv"]:
        cloud = pio.read_points(tmp_path / name)
        np.testing.assert_array_equal(cloud.points, points, err_msg=name)
        if name in ("d.xyz", "g.csv"):
            np.testing.assert_allclose(cloud.normals, normals, atol=1e-6)
        else:
            assert cloud.normals is None, name  # colour/intensity columns are not normals


def test_obj_and_off_fixtures(tmp_path):
    vertices, faces = _cube()
    vlines = "\n".join("v " + " ".join(repr(c) for c in v) for v in vertices.tolist())
    obj = f"# cube\nmtllib x.mtl\no cube\n{vlines}\nvt 0 0\nvn 0 0 1\n"
    obj += "f 1/1/1 4/1/1 3/1/1 2/1/1\nf -4//1 -3//1 -2//1 -1//1\n"
    obj += "f 1 2 6 5\nf 3 4 8 7\nf 2 3 7 6\nf 1 5 8 4\n"
    (tmp_path / "cube.obj").write_text(obj)
    v, f = pio.read_mesh(tmp_path / "cube.obj")
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f, faces)
    np.testing.assert_array_equal(pio.read_points(tmp_path / "cube.obj").points, vertices)

    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]
    off = "OFF\n# comment\n8 6 0\n" + vlines.replace("v ", "") + "\n"
    off += "\n".join("4 " + " ".join(map(str, q)) for q in quads) + "\n"
    (tmp_path / "cube.off").write_text(off)
    v, f = pio.read_mesh(tmp_path / "cube.off")
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f, faces)
    # Counts on the keyword line, per-vertex colours, per-face colours, mixed polygons.
    coff = "COFF 4 2 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n"
    coff += "0 1 0 1 1 1 255\n3 0 1 2 255 0 0\n4 0 1 2 3\n"
    (tmp_path / "c.off").write_text(coff)
    v, f = pio.read_mesh(tmp_path / "c.off")
    np.testing.assert_array_equal(v[:, :2], [[0, 0], [1, 0], [1, 1], [0, 1]])
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 1, 2], [0, 2, 3]])
    assert pio.read_points(tmp_path / "c.off").normals is None


def test_pcd_ascii_and_binary(tmp_path):
    points, normals = _cloud(5)
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        "FIELDS x y z normal_x normal_y normal_z rgb hist\n"
        "SIZE 4 4 8 4 4 4 4 2\nTYPE F F F F F F U I\nCOUNT 1 1 1 1 1 1 1 3\n"
        "WIDTH 5\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5\n"
    )
    p32 = points.astype(np.float32)
    rows = [
        f"{p[0]!r} {p[1]!r} {p[2]!r} {n[0]!r} {n[1]!r} {n[2]!r} 4278190080 1 2 3"
        for p, n in zip(p32.tolist(), normals.tolist(), strict=True)
    ]
    (tmp_path / "a.pcd").write_text(head + "DATA ascii\n" + "\n".join(rows) + "\n")
    dt = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f8"), ("nx", "<f4"), ("ny", "<f4")]
        + [("nz", "<f4"), ("rgb", "<u4"), ("hist", "<i2", (3,))]
    )
    body = np.zeros(5, dt)
    body["x"], body["y"], body["z"] = p32[:, 0], p32[:, 1], p32[:, 2]
    body["nx"], body["ny"], body["nz"] = normals.T
    (tmp_path / "b.pcd").write_bytes((head + "DATA binary\n").encode() + body.tobytes())
    for name in ("a.pcd", "b.pcd"):
        cloud = pio.read_points(tmp_path / name)
        np.testing.assert_allclose(cloud.points, p32, rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(cloud.normals, normals, atol=1e-6)
        assert cloud.source_format == "pcd"
    compressed = (head + "DATA binary_compressed\n").encode() + b"\0" * 16
    (tmp_path / "c.pcd").write_bytes(compressed)  # sizes that do not match the header
    assert "compressed" in _raises(InputError, pio.read_points, tmp_path / "c.pcd")


def test_pcd_binary_nan_points_are_dropped(tmp_path):
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 2\nDATA binary\n"
    body = np.array([[0, 0, 0], [np.nan, np.nan, np.nan], [1, 2, 3], [4, 5, 6]], "<f4")
    (tmp_path / "org.pcd").write_bytes(head.encode() + body.tobytes())
    cloud = pio.read_points(tmp_path / "org.pcd")
    assert cloud.dropped_nonfinite == 1 and len(cloud) == 3


def test_npy_fixtures(tmp_path):
    points, normals = _cloud(7)
    np.save(tmp_path / "a.npy", points)
    np.save(tmp_path / "b.npy", np.asfortranarray(np.hstack([points, normals])))
    np.save(tmp_path / "c.npy", np.hstack([points, np.full((7, 2), 3.0)]).astype(np.float32))
    np.save(tmp_path / "d.npy", np.arange(12, dtype=np.int16).reshape(4, 3))
    np.testing.assert_array_equal(pio.read_points(tmp_path / "a.npy").points, points)
    cloud = pio.read_points(tmp_path / "b.npy")
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_allclose(cloud.normals, normals)
    cloud = pio.read_points(tmp_path / "c.npy")
    np.testing.assert_allclose(cloud.points, points, rtol=1e-6)
    assert cloud.normals is None
    np.testing.assert_array_equal(pio.read_points(tmp_path / "d.npy").points[1], [3, 4, 5])
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}] * 3), allow_pickle=True)
    _raises(InputError, pio.read_points, tmp_path / "obj.npy")
    np.save(tmp_path / "flat.npy", points.ravel())
    _raises(InputError, pio.read_points, tmp_path / "flat.npy")
    data = (tmp_path / "a.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[:-10])
    assert "truncated" in _raises(InputError, pio.read_points, tmp_path / "t.npy")


def test_las_round_trip(tmp_path):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([500000.0, 4000000.0, 0.0])
    las = laspy.LasData(header)
    rng = np.random.default_rng(3)
    points = np.round(rng.uniform(0, 100, (30, 3)), 3) + header.offsets
    las.x, las.y, las.z = points.T
    las.write(tmp_path / "scan.LAS")
    cloud = pio.read_points(tmp_path / "scan.LAS")
    np.testing.assert_allclose(cloud.points, points, atol=1e-6)
    assert cloud.source_format == "las"
    (tmp_path / "bad.las").write_bytes(b"LASF" + b"\0" * 50)
    _raises(InputError, pio.read_points, tmp_path / "bad.las")


def test_las_truncated_and_laz_without_backend(tmp_path):
    laspy = pytest.importorskip("laspy")
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x, las.y, las.z = np.random.default_rng(4).uniform(0, 1, (20, 3)).T
    buf = io.BytesIO()
    las.write(buf)
    data = buf.getvalue()
    assert "truncated" in _raises(InputError, pio.read_points_bytes, data[:-40], "a.las")
    many_vlrs = bytearray(data)
    many_vlrs[100:104] = struct.pack("<I", 2**32 - 1)
    _raises(InputError, pio.read_points_bytes, bytes(many_vlrs), "a.las")
    if not laspy.LazBackend.detect_available():
        compressed = bytearray(data)
        compressed[104] |= 0x80  # point format id with the LAZ compression bit
        message = _raises(DependencyError, pio.read_points_bytes, bytes(compressed), "a.laz")
        assert "pip install" in message


def test_missing_laspy_is_a_dependency_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "laspy", None)
    message = _raises(DependencyError, pio.read_points_bytes, b"LASF....", "a.laz")
    assert "pip install" in message


# ------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize("ext", pio.POINT_READ_FORMATS)
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"empty{ext}"
    path.write_bytes(b"")
    assert "empty" in _raises(InputError, pio.read_points, path)


def test_unknown_extension_lists_supported(tmp_path):
    path = tmp_path / "cloud.stl"
    path.write_bytes(b"solid x")
    message = _raises(UnsupportedFormatError, pio.read_points, path)
    assert ".ply" in message and ".pcd" in message
    _raises(UnsupportedFormatError, pio.read_mesh, tmp_path / "a.xyz")
    _raises(UnsupportedFormatError, pio.read_points_bytes, b"1 2 3", "noext")
    _raises(UnsupportedFormatError, pio.write_points, tmp_path / "a.off", np.zeros((1, 3)))
    (tmp_path / "b.off").write_text("OFF BINARY\n1 0 0\n")
    assert "binary OFF" in _raises(UnsupportedFormatError, pio.read_points, tmp_path / "b.off")


def test_missing_file(tmp_path):
    _raises(InputError, pio.read_points, tmp_path / "nope.ply")


def test_truncated_binary_ply(tmp_path):
    points, _ = _cloud(10)
    data = pio.points_to_bytes(points, "ply")
    path = tmp_path / "t.ply"
    path.write_bytes(data[:-5])
    assert "truncated" in _raises(InputError, pio.read_points, path)
    vertices, faces = _cube()
    data = pio.mesh_to_bytes(vertices, faces, "ply")
    path.write_bytes(data[:-3])
    pio.read_points(path)  # the vertex block is complete
    assert "truncated" in _raises(InputError, pio.read_mesh, path)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_absurd_header_count_fails_fast(tmp_path, fmt):
    header = ["element vertex 1000000000000"] + [f"property float {a}" for a in "xyz"]
    header += ["element face 1000000000000", "property list uchar int vertex_indices"]
    body = b"\0" * 36 if fmt != "ascii" else b"0 0 0\n1 1 1\n"
    path = tmp_path / "huge.ply"
    path.write_bytes(_ply_bytes(header, body, fmt))
    start = time.perf_counter()
    assert "1000000000000" in _raises(InputError, pio.read_points, path)
    _raises(InputError, pio.read_mesh, path)
    _raises(TooLargeError, pio.read_points, path, max_points=1000)
    assert time.perf_counter() - start < 1.0


def test_absurd_counts_in_other_headers(tmp_path):
    (tmp_path / "a.off").write_text("OFF\n1000000000000 1 0\n0 0 0\n")
    _raises(InputError, pio.read_points, tmp_path / "a.off")
    head = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1000000000000\nHEIGHT 1\nDATA binary\n"
    (tmp_path / "a.pcd").write_bytes(head.encode() + b"\0" * 24)
    _raises(InputError, pio.read_points, tmp_path / "a.pcd")
    npy = bytearray(pio.points_to_bytes(np.zeros((1, 3)), "ply"))  # any bytes; header below
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000, 3), }"
    header = header.ljust(117) + "\n"
    npy = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + b"\0" * 48
    (tmp_path / "a.npy").write_bytes(npy)
    _raises(InputError, pio.read_points, tmp_path / "a.npy")
    (tmp_path / "b.pts").write_text("1000000000000\n1 2 3\n")
    _raises(InputError, pio.read_points, tmp_path / "b.pts")
    _raises(TooLargeError, pio.read_points, tmp_path / "b.pts", max_points=10)


def test_nonfinite_points_dropped_or_rejected(tmp_path):
    points, normals = _cloud(10)
    points[2, 1] = np.nan
    points[7, 0] = np.inf
    header = ["element vertex 10"] + [f"property double {a}" for a in "xyz"]
    header += [f"property float {a}" for a in ("nx", "ny", "nz")]
    body = np.hstack([points, normals]).astype("<f8")
    fields = np.zeros(10, np.dtype([(a, "<f8") for a in "xyz"] + [(a, "<f4") for a in "abc"]))
    for i, a in enumerate("xyzabc"):
        fields[a] = body[:, i]
    path = tmp_path / "nan.ply"
    path.write_bytes(_ply_bytes(header, fields.tobytes()))
    cloud = pio.read_points(path)
    keep = np.ones(10, bool)
    keep[[2, 7]] = False
    assert cloud.dropped_nonfinite == 2 and len(cloud) == 8
    np.testing.assert_array_equal(cloud.points, points[keep])
    np.testing.assert_allclose(cloud.normals, normals[keep])
    assert "index 2" in _raises(InputError, pio.read_points, path, on_nonfinite="error")
    (tmp_path / "nan.xyz").write_text("1 2 3\nnan 1 1\n4 5 inf\n")
    assert pio.read_points(tmp_path / "nan.xyz").dropped_nonfinite == 2
    _raises(InputError, pio.read_points, tmp_path / "nan.xyz", min_points=2)


def test_point_count_limits(tmp_path):
    points, _ = _cloud(10)
    path = tmp_path / "a.ply"
    pio.write_points(path, points)
    _raises(TooLargeError, pio.read_points, path, max_points=9)
    assert len(pio.read_points(path, max_points=10)) == 10
    assert "at least 11" in _raises(InputError, pio.read_points, path, min_points=11)
    pio.write_points(tmp_path / "a.xyz", points)
    _raises(TooLargeError, pio.read_points, tmp_path / "a.xyz", max_points=9)
    _raises(ParameterError, pio.read_points, path, on_nonfinite="keep")
    _raises(ParameterError, pio.read_points, path, min_points=-1)
    _raises(ParameterError, pio.read_points, path, max_points=0)
    view = memoryview(pio.points_to_bytes(points, "xyz"))
    assert len(pio.read_points_bytes(view, "a.xyz")) == 10


@pytest.mark.parametrize(
    "name,content,needle",
    [
        ("a.xyz", "1 2 3\n4 foo 6\n", "foo"),
        ("a.xyz", "1 2 3\n4 5\n", "columns"),
        ("a.txt", "1 2\n3 4\n", "at least 3"),
        ("a.csv", "x,y,z\n", "no data"),
        ("a.csv", "# only a comment\n\n", "no data"),
        ("a.pts", "3\n1 2 3\n4 5 6\n", "count line"),
        ("a.obj", "v 1 2 3\nv 1 x 3\n", "non-numeric"),
        ("a.obj", "v 1 2\n", "fewer than 3"),
        ("a.off", "NOT 1 0 0\n", "not an OFF"),
        ("a.off", "OFF\n2 0 0\n1 2 3\n", "truncated"),
        ("a.off", "OFF\n-1 0 0\n", "negative"),
        ("a.pcd", "FIELDS x y z\nDATA ascii\n1 2 3\n", "PCD header"),
        ("a.pcd", "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\n", "DATA"),
        ("a.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
        ("a.ply", "plyx\n", "not a PLY"),
        ("a.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n", "half"),
        ("a.ply", "ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", "negative"),
        ("a.ply", "ply\nformat ascii 1.0\nelement vertex many\nend_header\n", "element"),
        ("a.ply", "ply\nformat ebcdic 1.0\nend_header\n", "format"),
        ("a.ply", "ply\nelement vertex 0\nend_header\n", "format"),
        ("a.ply", "ply\nformat ascii 1.0\nproperty float x\nend_header\n", "before any"),
        ("a.ply", "ply\nformat ascii 1.0\nfrobnicate 3\nend_header\n", "keyword"),
        ("a.ply", "ply\nformat ascii 1.0\nelement face 0\nend_header\n", "vertex"),
        (
            "a.ply",
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n1 2 3\n4 five 6\n",
            "five",
        ),
        (
            "a.ply",
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n1 2 3 4\n",
            "4 values",
        ),
        (
            "a.ply",
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            "end_header\n1 2\n",
            "'z'",
        ),
    ],
)
def test_malformed_inputs(tmp_path, name, content, needle):
    path = tmp_path / name
    path.write_text(content)
    message = _raises(InputError, pio.read_points, path)
    assert needle.lower() in message.lower(), message
    assert message.startswith(name)


def test_binary_garbage_in_text_format(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_bytes(b"\xff\xfe\x00\x81" * 10)
    assert "UTF-8" in _raises(InputError, pio.read_points, path)


def test_mesh_specific_errors(tmp_path):
    points, _ = _cloud(5)
    pio.write_points(tmp_path / "p.ply", points)
    assert "no faces" in _raises(InputError, pio.read_mesh, tmp_path / "p.ply")
    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    assert "out of range" in _raises(InputError, pio.read_mesh, tmp_path / "a.obj")
    (tmp_path / "b.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    _raises(InputError, pio.read_mesh, tmp_path / "b.obj")
    (tmp_path / "c.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n")
    assert "at least 3" in _raises(InputError, pio.read_mesh, tmp_path / "c.off")
    (tmp_path / "d.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n")
    _raises(InputError, pio.read_mesh, tmp_path / "d.off")
    _raises(TooLargeError, pio.read_mesh, tmp_path / "d.off", max_vertices=2)
    (tmp_path / "e.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1.5 2\n")
    assert "integers" in _raises(InputError, pio.read_mesh, tmp_path / "e.off")


def test_corrupted_files_raise_only_project_errors(tmp_path):
    """Truncate and flip bytes of valid files: a reader may succeed or raise a project error."""
    points, normals = _cloud(12)
    vertices, faces = _cube()
    samples = {
        "a.ply": pio.points_to_bytes(points, "ply", normals=normals),
        "b.ply": pio.mesh_to_bytes(vertices, faces, "ply", ascii=True),
        "c.ply": pio.mesh_to_bytes(vertices, faces, "ply"),
        "d.xyz": pio.points_to_bytes(points, "xyz", normals=normals),
        "e.obj": pio.mesh_to_bytes(vertices, faces, "obj"),
        "f.off": b"OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
        "g.pcd": b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nDATA binary\n" + b"\1" * 24,
        "h.npy": pio.points_to_bytes(points, "xyz"),  # not npy at all
    }
    rng = np.random.default_rng(7)
    outcomes = {"ok": 0, "error": 0}
    for name, data in samples.items():
        variants = [data[: int(k)] for k in rng.integers(1, len(data), 25)]
        for _ in range(25):
            buf = bytearray(data)
            for at in rng.integers(0, len(buf), 3):
                buf[at] = int(rng.integers(0, 256))
            variants.append(bytes(buf))
        for variant in variants:
            for reader in (pio.read_points_bytes, pio.read_mesh_bytes):
                try:
                    reader(variant, name)
                    outcomes["ok"] += 1
                except READ_ERRORS as exc:
                    assert "\n" not in str(exc)
                    outcomes["error"] += 1
    assert outcomes["ok"] > 0 and outcomes["error"] > 0


# ----------------------------------------------------------------------- atomic writes


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    points, _ = _cloud(10)

    def explode(fh, *args):
        fh.write(b"partial")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(pio, "_encode_points", explode)
    with pytest.raises(RuntimeError):
        pio.write_points(tmp_path / "out.ply", points)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_previous_file(tmp_path, monkeypatch):
    vertices, faces = _cube()
    target = tmp_path / "mesh.obj"
    pio.write_mesh(target, vertices, faces)
    before = target.read_bytes()
    from pcsnet.io import _write

    monkeypatch.setattr(_write, "_write_rows", lambda *a: (_ for _ in ()).throw(OSError("full")))
    with pytest.raises(OSError):
        pio.write_mesh(target, vertices, faces)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["mesh.obj"]


def test_write_replaces_existing_and_leaves_no_temp(tmp_path):
    points, _ = _cloud(10)
    target = tmp_path / "out.xyz"
    target.write_text("old")
    pio.write_points(target, points)
    assert [p.name for p in tmp_path.iterdir()] == ["out.xyz"]
    np.testing.assert_array_equal(pio.read_points(target).points, points)


# ------------------------------------------------------------------------- real data


@pytest.mark.data
@pytest.mark.skipif(not (DATA / "manifest.csv").exists(), reason="needs ../shared/data")
def test_real_mesh_counts_match_manifest():
    with open(DATA / "manifest.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["kind"] == "mesh"]
    row = min(rows, key=lambda r: int(r["n_vertices"]))
    vertices, faces = pio.read_mesh(DATA / row["file"])
    assert vertices.shape == (int(row["n_vertices"]), 3)
    assert faces.shape == (int(row["n_faces"]), 3)
    assert np.isfinite(vertices).all() and faces.min() >= 0 and faces.max() < len(vertices)


# ---------------------------------------------------------------------- attributes


def _attrs(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    out = {c: rng.integers(0, 256, n).astype(np.uint8) for c in ("red", "green", "blue")}
    out["intensity"] = rng.integers(0, 65535, n).astype(np.uint16)
    out["classification"] = rng.integers(0, 20, n).astype(np.uint8)
    out["gps_time"] = rng.uniform(0, 1e6, n)
    out["scan_angle"] = rng.integers(-90, 90, n).astype(np.int16)
    return out


@pytest.mark.parametrize("ascii", [False, True])
@pytest.mark.parametrize("fmt", ["ply", "pcd"])
def test_points_attributes_round_trip(fmt, ascii):
    if fmt == "pcd" and ascii:
        pytest.skip("PCD is written binary")
    points, normals = _cloud(50)
    attrs = _attrs(50)
    data = pio.points_to_bytes(points, fmt, normals=normals, attributes=attrs, ascii=ascii)
    cloud = pio.read_points_bytes(data, f"a.{fmt}")
    np.testing.assert_allclose(cloud.points, points, rtol=1e-6)
    np.testing.assert_allclose(cloud.normals, normals, atol=1e-6)
    assert set(cloud.attributes) == set(attrs)
    for name, values in attrs.items():
        np.testing.assert_array_equal(cloud.attributes[name], values, err_msg=name)
        assert cloud.attributes[name].dtype == values.dtype, name


def test_mesh_vertex_colours_and_normals():
    vertices, faces = _cube()
    normals = (vertices - 0.5) / np.linalg.norm(vertices - 0.5, axis=1)[:, None]
    rgb = {c: np.arange(8, dtype=np.uint16) * 8000 for c in ("red", "green", "blue")}  # 16-bit
    data = pio.mesh_to_bytes(vertices, faces, "ply", normals=normals, attributes=rgb)
    cloud = pio.read_points_bytes(data, "m.ply")
    assert cloud.attributes["red"].dtype == np.uint8  # PLY colour is 8-bit
    np.testing.assert_array_equal(cloud.attributes["red"], np.round(rgb["red"] / 257))
    np.testing.assert_array_equal(pio.read_mesh_bytes(data, "m.ply")[1], faces)
    obj = pio.mesh_to_bytes(vertices, faces, "obj", normals=normals, attributes=rgb).decode()
    assert obj.count("\nvn ") == 8 and "f 1//1" in obj
    np.testing.assert_array_equal(pio.read_mesh_bytes(obj.encode(), "m.obj")[1], faces)
    assert pio.attribute_support("obj", ["red", "green", "blue", "intensity", "normals"],
                                 mesh=True) == ["red", "green", "blue", "normals"]  # fmt: skip
    assert pio.attribute_support("xyz", ["red", "normals"]) == ["normals"]


def test_attributes_are_validated():
    points, _ = _cloud(5)
    _raises(ParameterError, pio.points_to_bytes, points, "ply", attributes={"a": np.zeros(4)})
    _raises(ParameterError, pio.points_to_bytes, points, "ply", attributes={"a": ["x"] * 5})


def test_nonfinite_rows_drop_their_attributes(tmp_path):
    points, _ = _cloud(6)
    points[2, 1] = np.nan
    table = np.empty(6, [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<u2")])
    table["x"], table["y"], table["z"] = points.T
    table["intensity"] = np.arange(6)
    head = "ply\nformat binary_little_endian 1.0\nelement vertex 6\n"
    head += "property double x\nproperty double y\nproperty double z\nproperty ushort intensity\n"
    (tmp_path / "n.ply").write_bytes((head + "end_header\n").encode() + table.tobytes())
    cloud = pio.read_points(tmp_path / "n.ply")
    np.testing.assert_array_equal(cloud.attributes["intensity"], [0, 1, 3, 4, 5])


def test_las_write_errors_are_one_line():
    pytest.importorskip("laspy")
    points, _ = _cloud(5)
    far = points.copy()
    far[0] = 1e300
    _raises(ParameterError, pio.points_to_bytes, far, "las")
