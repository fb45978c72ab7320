"""Degenerate geometry ends cleanly, through ``pipeline.simplify`` (with the test model) and
through the live server: a correct result with exactly M points, or a project error with one
readable line (HTTP 4xx in the error shape) — never a 5xx, a traceback or a dead process.

Meshing degenerate output runs in a child process, so that a crash of the native mesher
would show as a failed test instead of taking pytest down."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import finished_job

from pcsnet.errors import PcsnetError
from pcsnet.io import read_mesh_bytes, read_points_bytes
from pcsnet.pipeline import SimplifyParams, simplify

ROOT = Path(__file__).resolve().parents[1]


def _torus(n: int, seed: int, major: float = 1.0, minor: float = 0.35) -> np.ndarray:
    u, v = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, (2, n))
    ring = major + minor * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), minor * np.sin(v)], axis=1)


def _line(n: int) -> np.ndarray:
    t = np.linspace(-1.0, 1.0, n)
    return np.stack([t, 2 * t + 1, -3 * t], axis=1)


def _plane(n: int, seed: int) -> np.ndarray:
    xy = np.random.default_rng(seed).uniform(-1, 1, (n, 2))
    return np.c_[xy, 0.5 * xy[:, 0] - 0.25 * xy[:, 1] + 3.0]  # a tilted plane


N = 1200  # points per cloud: big enough for several patches, small enough for CI
CLOUDS: dict[str, Callable[[], np.ndarray]] = {
    "identical": lambda: np.full((N, 3), 7.5),
    "collinear": lambda: _line(N),
    "coplanar": lambda: _plane(N, 1),
    "coplanar-grid": lambda: np.c_[
        np.stack(np.meshgrid(np.arange(40.0), np.arange(30.0)), -1).reshape(-1, 2), np.zeros(N)
    ],
    "two-far-clusters": lambda: np.r_[_torus(N // 2, 2), _torus(N // 2, 3) + 1e6],
    "huge-outlier": lambda: np.r_[_torus(N, 4), [[1e12, -1e12, 1e12]]],
    "overflowing-outlier": lambda: np.r_[_torus(N, 4), [[1e300, -1e300, 0.0]]],
    "scaled-by-1e200": lambda: _torus(N, 7) * 1e200,
    "scaled-by-1e-200": lambda: _torus(N, 8) * 1e-200,
    "few-distinct-many-duplicates": lambda: np.repeat(_torus(10, 5), 2000, axis=0),
    "duplicates-of-a-cloud": lambda: np.repeat(_torus(300, 6), 40, axis=0),
}
# (kind, value): the target forms of the issue
TARGETS = [("points", 1), ("points", 100), ("points", 10**6), ("ratio", 0.5)]


def check_outcome(run: Callable[[], object], m: int | None) -> str:
    """Either exactly M finite points, or a project error with one readable line."""
    try:
        result = run()
    except PcsnetError as exc:
        message = str(exc)
        assert message and "\n" not in message and "Traceback" not in message, message
        return "error"
    assert np.isfinite(result.points).all()
    if m is not None:
        assert result.points.shape == (m, 3)
    return "ok"


@pytest.mark.parametrize("name", sorted(CLOUDS))
@pytest.mark.parametrize("kind,value", TARGETS, ids=str)
def test_pipeline_edge_cases(service_model, name, kind, value):
    pts = CLOUDS[name]()
    params = SimplifyParams(model=str(service_model), threads=1, **{kind: value})
    distinct = len(np.unique(pts, axis=0))
    m = value if kind == "points" else max(1, round(value * distinct))
    outcome = check_outcome(lambda: simplify(pts, params), m)
    if name in ("identical", "few-distinct-many-duplicates") or value == 10**6:
        assert outcome == "error"  # under 32 distinct points, or a target ≥ the input
    else:
        assert outcome == "ok", (name, kind, value)


def test_pipeline_million_duplicates(service_model):
    """10^6 rows of 1000 distinct points: duplicates are dropped first, the count is exact."""
    pts = np.repeat(_torus(1000, 7), 1000, axis=0)
    result = simplify(pts, SimplifyParams(points=250, model=str(service_model), threads=1))
    assert result.points.shape == (250, 3)
    assert result.meta["duplicates_removed"] == 999_000


@pytest.mark.parametrize("params", [{"ratio": 0.0}, {"ratio": 1.0}, {"points": 0}, {"points": -3}])
def test_pipeline_out_of_range_targets(service_model, params):
    pts = _torus(2000, 8)
    assert (
        check_outcome(
            lambda: simplify(pts, SimplifyParams(model=str(service_model), threads=1, **params)),
            None,
        )
        == "error"
    )


MESH_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from pcsnet.errors import PcsnetError
    from pcsnet.pipeline import SimplifyParams, simplify
    model, path = sys.argv[1], sys.argv[2]
    clouds = np.load(path)
    out = {}
    for name in clouds.files:
        for m in (4, 60, 400):
            try:
                params = SimplifyParams(points=m, mesh=True, model=model, threads=1)
                r = simplify(clouds[name], params)
                assert r.points.shape == (m, 3) and r.faces is not None
                assert r.faces.size == 0 or r.faces.max() < len(r.mesh_vertices)
                out[f"{name}/{m}"] = f"ok {len(r.faces)} faces"
            except PcsnetError as exc:
                assert "\\n" not in str(exc)
                out[f"{name}/{m}"] = f"error {exc}"
    print(json.dumps(out))
    """
)


def test_meshing_degenerate_output_does_not_crash(service_model, tmp_path):
    clouds = {
        "collinear": _line(N),
        "coplanar": _plane(N, 9),
        "coplanar-grid": CLOUDS["coplanar-grid"](),
        "two-far-clusters": CLOUDS["two-far-clusters"](),
        "huge-outlier": CLOUDS["huge-outlier"](),
        "tiny": _torus(N, 10) * 1e-200,
        "huge": _torus(N, 11) * 1e200,
    }
    path = tmp_path / "clouds.npz"
    np.savez(path, **clouds)
    done = subprocess.run(
        [sys.executable, "-c", MESH_SCRIPT, str(service_model), str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]  # a signal (negative code) = a crash
    outcomes = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(outcomes) == 3 * len(clouds)
    assert outcomes["coplanar/400"].startswith("ok")
    for name in ("tiny", "huge"):  # a torus at any scale meshes like the unit torus
        assert outcomes[f"{name}/400"].startswith("ok") and outcomes[f"{name}/400"] != "ok 0 faces"


# ------------------------------------------------------------------------ live server


def npy_bytes(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(points, dtype=np.float64))
    return buf.getvalue()


def assert_clean(r: httpx.Response, m: int | None, mesh: bool = False) -> str:
    assert r.status_code < 500, r.text[:300]
    if r.status_code >= 400:
        body = r.json()
        assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
        assert "\n" not in body["error"]["message"]
        return "error"
    assert r.status_code == 200
    if mesh:
        # a mesh that comes back has triangles: an unmeshable output is a 422, not empty
        assert int(r.headers["x-faces"]) > 0 and r.headers["x-points"] == str(m)
        assert len(read_mesh_bytes(r.content, "m.ply")[1]) == int(r.headers["x-faces"])
        return "ok"
    pts = read_points_bytes(r.content, "o.ply").points
    assert np.isfinite(pts).all()
    if m is not None:
        assert pts.shape == (m, 3)
    return "ok"


@pytest.fixture(scope="module")
def client(live_server):
    with httpx.Client(base_url=live_server.url, timeout=120) as c:
        yield c


@pytest.mark.parametrize("name", sorted(CLOUDS))
@pytest.mark.parametrize("output", ["points", "mesh"])
def test_server_edge_cases(client, name, output):
    pts = CLOUDS[name]()
    body = npy_bytes(pts)
    outcomes = {}
    for kind, value in TARGETS:
        distinct = len(np.unique(pts, axis=0))
        m = value if kind == "points" else max(1, round(value * distinct))
        r = client.post(
            "/v1/simplify",
            files={"file": (f"{name}.npy", body)},
            data={kind: str(value), "output": output},
        )
        outcomes[(kind, value)] = assert_clean(r, m, mesh=output == "mesh")
    # ±1e300 squeezes the rest of the cloud below float64's resolution in any frame that
    # holds both: points come back, a mesh is refused with a 422 rather than returned empty
    unmeshable = output == "mesh" and name == "overflowing-outlier"
    if name not in ("identical", "few-distinct-many-duplicates") and not unmeshable:
        assert outcomes[("points", 100)] == "ok" and outcomes[("ratio", 0.5)] == "ok", outcomes
    assert outcomes[("points", 10**6)] == "error"
    assert client.get("/healthz").status_code == 200  # the process survived


def test_server_job_with_an_overflowing_outlier(client):
    """Coordinates of ±1e300 (their squares overflow float64) through the job route."""
    body = npy_bytes(CLOUDS["overflowing-outlier"]())
    r = client.post("/v1/jobs", files={"file": ("o.npy", body)}, data={"points": "100"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    job = finished_job(client, job_id)
    assert job["status"] == "done" and job["result"]["points"] == 100, job
    pts = read_points_bytes(client.get(f"/v1/jobs/{job_id}/result").content, "r.ply").points
    assert pts.shape == (100, 3) and np.isfinite(pts).all()


@pytest.mark.parametrize(
    "form", [{"ratio": "0"}, {"points": "0"}, {"points": "1201"}, {"ratio": "1"}], ids=str
)
def test_server_out_of_range_targets(client, form):
    body = npy_bytes(_torus(N, 11))
    r = client.post("/v1/simplify", files={"file": ("t.npy", body)}, data=form)
    assert assert_clean(r, None) == "error" and r.status_code == 422


def test_server_million_duplicates(start_server):
    """10^6 rows (24 MB of .npy) of 2000 distinct points through a server whose limits allow
    them: the answer has exactly M points."""
    server = start_server(max_points=1_100_000, max_upload_bytes=32_000_000, workers=1)
    pts = np.repeat(_torus(2000, 12), 500, axis=0)
    r = httpx.post(
        f"{server.url}/v1/simplify",
        files={"file": ("dups.npy", npy_bytes(pts))},
        data={"points": "300"},
        timeout=120,
    )
    assert assert_clean(r, 300) == "ok"
    assert r.headers["x-input-points"] == "1000000"
    server.stop()
