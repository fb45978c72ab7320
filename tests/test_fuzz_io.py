"""Property-based fuzzing of every reader in pcsnet.io: random bytes, truncated and bit-flipped
valid files of every format, absurd headers, huge lines and non-UTF-8 text. Every case must
end in a result or in one of the readers' own errors with a readable one-line message —
never another exception, a hang (a per-example alarm) or memory that grows with a count the
header merely declares (tracemalloc peak)."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcsnet import io as pio
from pcsnet.errors import DependencyError, InputError, TooLargeError, UnsupportedFormatError

READ_ERRORS = (InputError, UnsupportedFormatError, TooLargeError, DependencyError)
POINT_EXTS = pio.POINT_READ_FORMATS
MESH_EXTS = pio.MESH_READ_FORMATS
SECONDS_PER_CASE = 5.0  # generous on a busy machine; real cases take milliseconds
MAX_MESSAGE = 400  # characters: "one readable line"

FUZZ = settings(
    # a few hundred per property in CI (the file runs in seconds); raise it for a long hunt
    max_examples=int(os.environ.get("PCSNET_FUZZ_EXAMPLES", "300")),
    deadline=None,  # timing is bounded by the alarm below, not by hypothesis' deadline
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


class Hang(BaseException):
    """Raised by the alarm; a BaseException so that no reader's ``except Exception`` eats it."""


@contextlib.contextmanager
def time_limit(seconds: float = SECONDS_PER_CASE):
    def on_alarm(signum, frame):
        raise Hang(f"reader still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def check_message(exc: BaseException, filename: str) -> None:
    message = str(exc)
    assert message, type(exc)
    assert "\n" not in message and "\r" not in message, message
    assert "Traceback" not in message, message
    assert message.isprintable(), message  # no raw control bytes from the file
    assert len(message) <= MAX_MESSAGE + len(filename), message
    assert message.startswith(filename), message  # every read error names the file


def read_any(data: bytes, filename: str, mesh: bool = False) -> str:
    """Run one reader under the time limit; "ok" or "error" (only project errors pass)."""
    reader = pio.read_mesh_bytes if mesh else pio.read_points_bytes
    with time_limit():
        try:
            result = reader(data, filename)
        except READ_ERRORS as exc:
            check_message(exc, filename)
            return "error"
    if mesh:
        vertices, faces = result
        assert vertices.ndim == 2 and vertices.shape[1] == 3 and vertices.dtype == np.float64
        assert faces.ndim == 2 and faces.shape[1] == 3 and faces.dtype == np.int64
        assert faces.size == 0 or (faces.min() >= 0 and faces.max() < len(vertices))
    else:
        assert result.points.ndim == 2 and result.points.shape[1] == 3
        assert np.isfinite(result.points).all()
    return "ok"


def peak_memory(data: bytes, filename: str, mesh: bool = False) -> int:
    """tracemalloc peak (bytes) of one read, beyond the input itself."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        read_any(data, filename, mesh)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def memory_bound(data: bytes) -> int:
    """A small multiple of the file, plus the fixed cost of parsing a header."""
    return (1 << 20) + 16 * len(data)


# ------------------------------------------------------------------- valid samples


def _cloud(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(n, 3))
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    return pts, nrm.astype(np.float32)


def _npy(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, points)
    return buf.getvalue()


def _pcd(points: np.ndarray, binary: bool) -> bytes:
    n = len(points)
    head = "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
    head += f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    if binary:
        return head.encode() + points.astype("<f4").tobytes()
    return (head + "".join(f"{x} {y} {z}\n" for x, y, z in points)).encode()


def _las(points: np.ndarray) -> bytes | None:
    try:
        import laspy
    except ImportError:
        return None
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x, las.y, las.z = points.T
    buf = io.BytesIO()
    las.write(buf)
    return buf.getvalue()


def _samples() -> dict[str, bytes]:
    """One or more valid files of every readable extension (name → bytes)."""
    pts, nrm = _cloud()
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    xyz = pio.points_to_bytes(pts, "xyz", normals=nrm)
    out = {
        "bin.ply": pio.points_to_bytes(pts, "ply", normals=nrm),
        "ascii.ply": pio.points_to_bytes(pts, "ply", ascii=True),
        "meshbin.ply": pio.mesh_to_bytes(verts, faces, "ply"),
        "meshascii.ply": pio.mesh_to_bytes(verts, faces, "ply", ascii=True),
        "big_endian.ply": b"ply\nformat binary_big_endian 1.0\nelement vertex 5\n"
        b"property float x\nproperty float y\nproperty float z\nelement face 2\n"
        b"property list uchar int vertex_indices\nend_header\n"
        + verts.astype(">f4").tobytes()
        + b"".join(b"\x03" + np.asarray(f, ">i4").tobytes() for f in faces[:2]),
        "a.xyz": xyz,
        "a.txt": xyz,
        "a.pts": f"{len(pts)}\n".encode() + pio.points_to_bytes(pts, "xyz"),
        "a.csv": b"x,y,z\n" + b"".join(f"{x},{y},{z}\n".encode() for x, y, z in pts),
        "a.obj": pio.mesh_to_bytes(verts, faces, "obj"),
        "a.off": b"OFF\n5 2 0\n"
        + b"".join(f"{x} {y} {z}\n".encode() for x, y, z in verts)
        + b"3 0 1 2\n4 0 1 2 3\n",
        "ascii.pcd": _pcd(pts, binary=False),
        "bin.pcd": _pcd(pts, binary=True),
        "a.npy": _npy(pts),
        "f4.npy": _npy(pts.astype(np.float32)),
    }
    las = _las(pts * 10 + 100)
    if las is not None:
        out["a.las"] = las
    return out


SAMPLES = _samples()
SAMPLE_NAMES = sorted(SAMPLES)


def test_samples_are_valid():
    """The seeds of the mutations below read cleanly (else the fuzzing proves little)."""
    for name, data in SAMPLES.items():
        assert read_any(data, name) == "ok", name
    for name in ("meshbin.ply", "meshascii.ply", "big_endian.ply", "a.obj", "a.off"):
        assert read_any(SAMPLES[name], name, mesh=True) == "ok", name


# ----------------------------------------------------------------------- fuzzing

extensions = st.sampled_from(POINT_EXTS)


@FUZZ
@given(data=st.binary(max_size=4096), ext=extensions, mesh=st.booleans())
def test_random_bytes(data, ext, mesh):
    if mesh and ext not in MESH_EXTS:
        mesh = False
    read_any(data, f"random{ext}", mesh)


MAGIC = [
    b"ply\n",
    b"ply\nformat ascii 1.0\n",
    b"ply\nformat binary_little_endian 1.0\n",
    b"OFF\n",
    b"\x93NUMPY\x01\x00",
    b"LASF",
    b"VERSION .7\nFIELDS x y z\n",
    b"v ",
    b"f ",
]


@FUZZ
@given(magic=st.sampled_from(MAGIC), rest=st.binary(max_size=2048), ext=extensions)
def test_random_bytes_after_a_magic(magic, rest, ext):
    """Random bodies behind a real signature get past the first check of each reader."""
    read_any(magic + rest, f"magic{ext}")
    if ext in MESH_EXTS:
        read_any(magic + rest, f"magic{ext}", mesh=True)


@FUZZ
@given(name=st.sampled_from(SAMPLE_NAMES), cut=st.floats(0, 1, exclude_max=True))
def test_truncated_valid_files(name, cut):
    data = SAMPLES[name]
    short = data[: int(len(data) * cut)]
    read_any(short, name)
    if name.endswith(MESH_EXTS):
        read_any(short, name, mesh=True)


@FUZZ
@given(
    name=st.sampled_from(SAMPLE_NAMES),
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7)), max_size=12),
    overwrite=st.lists(
        st.tuples(st.floats(0, 1, exclude_max=True), st.binary(min_size=1, max_size=8)), max_size=3
    ),
)
def test_bit_flipped_valid_files(name, flips, overwrite):
    buf = bytearray(SAMPLES[name])
    for where, bit in flips:
        buf[int(where * len(buf))] ^= 1 << bit
    for where, chunk in overwrite:
        at = int(where * len(buf))
        buf[at : at + len(chunk)] = chunk
    read_any(bytes(buf), name)
    if name.endswith(MESH_EXTS):
        read_any(bytes(buf), name, mesh=True)


# ------------------------------------------------------------------ absurd headers

huge_counts = st.one_of(
    st.sampled_from([10**12, -1, -(10**12), 2**31, 2**32 - 1, 2**32, 2**63 - 1, 2**63, 2**64]),
    st.integers(-(10**15), 10**15),
)
ply_types = st.one_of(
    st.sampled_from(["float", "double", "uchar", "int", "uint", "char", "int64", "float128"]),
    st.text(max_size=10),
)


def ply_header(fmt: str, n_vertex: int, n_face: int, vtype: str, list_types: tuple[str, str]):
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {n_vertex}"]
    lines += [f"property {vtype} {a}" for a in "xyz"]
    lines += [f"element face {n_face}", f"property list {list_types[0]} {list_types[1]} vi"]
    return ("\n".join([*lines, "end_header"]) + "\n").encode("utf-8", "surrogatepass")


@FUZZ
@given(
    fmt=st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]),
    n_vertex=huge_counts,
    n_face=huge_counts,
    vtype=ply_types,
    list_types=st.tuples(ply_types, ply_types),
    body=st.binary(max_size=256),
)
def test_ply_absurd_headers(fmt, n_vertex, n_face, vtype, list_types, body):
    data = ply_header(fmt, n_vertex, n_face, vtype, list_types) + body
    for mesh in (False, True):
        assert peak_memory(data, "absurd.ply", mesh) < memory_bound(data)


@FUZZ
@given(
    points=huge_counts,
    width=huge_counts,
    count=huge_counts,
    size=st.sampled_from(["0", "1", "4", "8", "16", "-4", "99999999999"]),
    kind=st.sampled_from(["F", "I", "U", "Q", "\x1b"]),
    mode=st.sampled_from(["ascii", "binary", "binary_compressed", "weird"]),
    body=st.binary(max_size=256),
)
def test_pcd_absurd_headers(points, width, count, size, kind, mode, body):
    head = (
        f"VERSION .7\nFIELDS x y z w\nSIZE 4 4 4 {size}\nTYPE F F F {kind}\n"
        f"COUNT 1 1 1 {count}\nWIDTH {width}\nHEIGHT 1\nPOINTS {points}\nDATA {mode}\n"
    )
    data = head.encode() + body
    assert peak_memory(data, "absurd.pcd") < memory_bound(data)


@FUZZ
@given(
    shape=st.tuples(huge_counts, huge_counts) | st.lists(huge_counts, max_size=4).map(tuple),
    descr=st.sampled_from(["<f8", ">f4", "<i8", "|u1", "<f2", "|O", "<U8", "<c16", "V12"]),
    body=st.binary(max_size=256),
)
def test_npy_absurd_headers(shape, descr, body):
    header = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    data = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + body
    assert peak_memory(data, "absurd.npy") < memory_bound(data)


@FUZZ
@given(nv=huge_counts, nf=huge_counts, body=st.binary(max_size=128))
def test_off_and_pts_absurd_counts(nv, nf, body):
    off = f"OFF\n{nv} {nf} 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".encode() + body
    for mesh in (False, True):
        assert peak_memory(off, "absurd.off", mesh) < memory_bound(off)
    pts = f"{abs(nv)}\n0 0 0\n1 1 1\n".encode() + body
    assert peak_memory(pts, "absurd.pts") < memory_bound(pts)


def _las_with(**fields: int) -> bytes | None:
    data = SAMPLES.get("a.las")
    if data is None:
        return None
    buf = bytearray(data)
    offsets = {"n_vlrs": (100, "<I"), "legacy_count": (107, "<I"), "offset": (96, "<I")}
    offsets |= {"header_size": (94, "<H"), "record_len": (105, "<H")}
    for key, value in fields.items():
        at, fmt = offsets[key]
        struct.pack_into(fmt, buf, at, value % (1 << (8 * struct.calcsize(fmt))))
    return bytes(buf)


@pytest.mark.parametrize(
    "fields",
    [
        {"legacy_count": 2**32 - 1},
        {"n_vlrs": 2**32 - 1},
        {"offset": 2**32 - 1},
        {"header_size": 65535},
        {"header_size": 0},
        {"record_len": 65535},
        {"record_len": 0},
    ],
)
def test_las_absurd_headers(fields):
    data = _las_with(**fields)
    if data is None:  # without laspy every LAS read is a DependencyError
        assert read_any(SAMPLES["a.xyz"], "a.las") == "error"
        return
    assert peak_memory(data, "absurd.las") < memory_bound(data)


# --------------------------------------------------------- huge lines, bad encodings


@pytest.mark.parametrize("ext", [".xyz", ".txt", ".pts", ".csv", ".obj", ".off", ".ply", ".pcd"])
@pytest.mark.parametrize(
    "content",
    [
        pytest.param(b"1 2 3 " * 200_000 + b"\n", id="one-1MB-line"),
        pytest.param(b"9" * 1_000_000 + b" 1 2\n", id="one-1MB-number"),
        pytest.param(b"#" + b"x" * 2_000_000 + b"\n1 2 3\n", id="2MB-comment"),
        pytest.param(b"x" * 2_000_000, id="2MB-no-newline"),
        pytest.param(b"\n" * 200_000, id="200K-empty-lines"),
        pytest.param(
            b"ply\nformat ascii 1.0\ncomment " + b"c" * 2_000_000 + b"\n", id="huge-header"
        ),
    ],
)
def test_huge_lines(ext, content):
    read_any(content, f"huge{ext}")
    if ext in MESH_EXTS:
        read_any(content, f"huge{ext}", mesh=True)
    assert peak_memory(content, f"huge{ext}") < memory_bound(content) + 64 * len(content)


TEXTS = st.one_of(
    st.text(max_size=300).map(lambda s: s.encode("utf-8", "surrogatepass")),
    st.text(alphabet="0123456789 .-e\n\t,#éß€", max_size=300).map(
        lambda s: s.encode("latin-1", "replace")
    ),
    st.text(max_size=200).map(lambda s: s.encode("utf-16", "surrogatepass")),
    st.binary(max_size=300).map(lambda b: b"1 2 3\n" + b.replace(b"\x00", b"\xff") + b"\n4 5 6\n"),
)


@FUZZ
@given(
    data=TEXTS,
    ext=st.sampled_from([".xyz", ".txt", ".pts", ".csv", ".obj", ".off", ".ply", ".pcd"]),
)
def test_non_utf8_text(data, ext):
    read_any(data, f"text{ext}")
    if ext in MESH_EXTS:
        read_any(data, f"text{ext}", mesh=True)


def test_non_utf8_text_is_a_readable_input_error():
    for ext in (".xyz", ".obj", ".off"):
        message = str(
            pytest.raises(
                InputError, pio.read_points_bytes, b"1 2 3\n\xff\xfe 4\n", f"a{ext}"
            ).value
        )
        assert "UTF-8" in message and message.isprintable()


def test_negative_or_long_npy_shape_is_rejected():
    for shape in ((-1, 3), (-2, 3), (2, -3), (1,) * 2000):
        header = repr({"descr": "<f8", "fortran_order": False, "shape": shape}).encode()
        header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
        data = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\0" * 48
        with pytest.raises(InputError, match="shape") as info:
            pio.read_points_bytes(data, "neg.npy")
        check_message(info.value, "neg.npy")


def test_control_characters_in_headers_are_escaped():
    pcd = (
        b"FIELDS x y z\nSIZE 4 4 4\nTYPE \x1b[2J F F\nWIDTH 1\nPOINTS 1\nDATA binary\n" + b"\0" * 12
    )
    message = str(pytest.raises(InputError, pio.read_points_bytes, pcd, "esc.pcd").value)
    assert "\x1b" not in message and message.isprintable()
