"""Smoke tests of the HTTP service against real uvicorn processes (see conftest.py): every
endpoint, every error class, limits, concurrency, restarts, API key and job expiry."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from pcsnet.io import points_to_bytes, read_mesh_bytes, read_points_bytes

JOB_ID = re.compile(r"^[0-9a-f]{32}$")
STAGES = {
    "queued",
    "starting",
    "read",
    "saliency",
    "patch",
    "infer",
    "merge",
    "relax",
    "project",
    "mesh",
    "write",
    "done",
}


def npy_bytes(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(points, dtype=np.float64))
    return buf.getvalue()


def assert_error(response: httpx.Response, status: int, code: str | None = None) -> dict:
    """The status, and the one error shape: {"error": {"code", "message"}} and nothing else."""
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


def wait_job(client: httpx.Client, job_id: str, timeout: float = 60.0, until=("done", "failed")):
    """Poll GET /v1/jobs/{id} until its status is in ``until``; returns every record seen."""
    seen = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").raise_for_status().json()
        seen.append(job)
        if job["status"] in until:
            return seen
        time.sleep(0.03)
    raise AssertionError(f"job {job_id} still {seen[-1]['status']} after {timeout} s")


def tube_distance(points: np.ndarray, major: float = 1.0, minor: float = 0.35) -> np.ndarray:
    """Distance of each point to the surface of the ring torus of the ``torus`` fixture."""
    ring = np.hypot(points[:, 0], points[:, 1]) - major
    return np.abs(np.hypot(ring, points[:, 2]) - minor)


@pytest.fixture(scope="module")
def client(live_server):
    with httpx.Client(base_url=live_server.url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def cloud(torus) -> bytes:
    return points_to_bytes(torus(3000), "ply")


# ------------------------------------------------------------------------ happy paths


def test_health_and_model_card(client, service_model: Path):
    health = client.get("/healthz")
    assert health.status_code == 200 and health.json()["status"] == "ok"
    card = client.get("/v1/model").json()
    assert card["file"] == service_model.name
    assert re.fullmatch(r"[0-9a-f]{64}", card["sha256"])
    assert int(card["metadata"]["n"]) > 0 and int(card["metadata"]["m"]) > 0
    assert card["card"] is None or isinstance(card["card"], str)
    assert client.get("/docs").status_code == 200  # OpenAPI UI
    spec = client.get("/openapi.json").json()
    assert {"/v1/simplify", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/model", "/healthz"} <= set(
        spec["paths"]
    )
    # the JSON answers are documented by their models
    for path, method, status, model in (
        ("/v1/jobs", "post", "202", "JobStatus"),
        ("/v1/jobs/{job_id}", "get", "200", "JobStatus"),
        ("/v1/model", "get", "200", "ModelCard"),
        ("/healthz", "get", "200", "Health"),
    ):
        content = spec["paths"][path][method]["responses"][status]["content"]
        assert content["application/json"]["schema"] == {"$ref": f"#/components/schemas/{model}"}
    card_schema = spec["components"]["schemas"]["ModelCard"]
    assert set(card_schema["required"]) >= {"sha256", "metadata", "modes", "limits"}
    assert set(card) == set(card_schema["properties"])


def test_simplify_points_exact_count(client, cloud):
    r = client.post("/v1/simplify", files={"file": ("torus.ply", cloud)}, data={"points": "300"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-ply"
    assert 'filename="simplified.ply"' in r.headers["content-disposition"]
    assert r.headers["x-points"] == "300" and r.headers["x-input-points"] == "3000"
    assert "x-faces" not in r.headers
    timings = json.loads(r.headers["x-timings"])
    assert {"read", "infer", "total", "encode"} <= set(timings)
    assert "infer;dur=" in r.headers["server-timing"]
    pts = read_points_bytes(r.content, "out.ply").points
    assert pts.shape == (300, 3)
    # in the input's frame and near its surface (loosely: the smoke model is barely trained)
    assert np.median(tube_distance(pts)) < 0.15


def test_simplify_xyz_ratio_and_baseline(client, cloud):
    r = client.post(
        "/v1/simplify",
        files={"file": ("torus.ply", cloud)},
        data={"ratio": "0.1", "format": "xyz"},
    )
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    assert read_points_bytes(r.content, "out.xyz").points.shape == (300, 3)
    r = client.post(
        "/v1/simplify", files={"file": ("t.ply", cloud)}, data={"points": "250", "method": "fps"}
    )
    assert r.status_code == 200, r.text
    assert read_points_bytes(r.content, "out.ply").points.shape == (250, 3)


def test_classical_stages_are_switchable_over_http(client, cloud, torus, service_model):
    """``project``, ``relax``, ``rim_hold``, ``support_hold``, ``refit``, ``relax_step``,
    ``fit_average`` and ``data_filter`` reach the pipeline: each setting gives the library
    call's points with the same setting, and turning the stages off gives other points than
    the defaults."""
    from pcsnet.pipeline import SimplifyParams, simplify

    outs = {}
    for name, fields in (
        ("default", {}),
        ("off", {"project": "none", "relax": "0"}),
        ("loose", {"rim_hold": "false", "relax_step": "0.6", "relax": "10"}),
        ("unheld", {"support_hold": "0", "refit": "false"}),
        ("averaged", {"fit_average": "on"}),
        ("filtered", {"data_filter": "on"}),
    ):
        data = {"points": "300", **fields}
        r = client.post("/v1/simplify", files={"file": ("torus.ply", cloud)}, data=data)
        assert r.status_code == 200, r.text
        outs[name] = read_points_bytes(r.content, "out.ply").points
    assert not np.array_equal(outs["default"], outs["off"])
    assert not np.array_equal(outs["default"], outs["loose"])
    assert not np.array_equal(outs["default"], outs["unheld"])
    assert not np.array_equal(outs["default"], outs["averaged"])
    assert not np.array_equal(outs["default"], outs["filtered"])
    settings = {
        "off": {"project": "none", "relax": 0},
        "loose": {"rim_hold": False, "relax_step": 0.6, "relax": 10},
        "unheld": {"support_hold": 0.0, "refit": False},
        "averaged": {"fit_average": "on"},
        "filtered": {"data_filter": "on"},
    }
    for name, extra in settings.items():
        want = simplify(torus(3000), SimplifyParams(points=300, model=service_model, **extra))
        np.testing.assert_allclose(outs[name], want.points, atol=1e-9)


def _switch_reaches_the_pipeline(client, service_model, pts: np.ndarray, field: str) -> None:
    """POST /v1/simplify with ``FIELD=off`` and ``on`` on ``pts``: the two outputs differ,
    and ``on`` gives the library call's points with that setting."""
    from pcsnet.pipeline import SimplifyParams, simplify

    body = points_to_bytes(pts, "ply")
    outs = {}
    for setting in ("off", "on"):
        data = {"points": "800", field: setting}
        r = client.post("/v1/simplify", files={"file": ("cloud.ply", body)}, data=data)
        assert r.status_code == 200, r.text
        outs[setting] = read_points_bytes(r.content, "out.ply").points
    assert not np.array_equal(outs["off"], outs["on"])
    cloud = read_points_bytes(body, "cloud.ply").points
    want = simplify(cloud, SimplifyParams(points=800, model=service_model, **{field: "on"}))
    np.testing.assert_allclose(outs["on"], want.points, atol=1e-9)


def test_wedge_is_switchable_over_http(client, service_model):
    """``wedge=on`` reaches the pipeline: on a noisy cube it moves points near the edges."""
    import trimesh

    from pcsnet.sampling import sample_surface

    box = trimesh.creation.box()
    pts, _ = sample_surface(box.vertices, box.faces, 8000, seed=0)
    pts += np.random.default_rng(0).normal(0.0, 0.01, pts.shape)
    _switch_reaches_the_pipeline(client, service_model, pts, "wedge")


def test_rim_pull_is_switchable_over_http(client, service_model):
    """``rim_pull=on`` reaches the pipeline: on a noisy open sheet it moves the outer row."""
    rng = np.random.default_rng(0)
    sheet = np.c_[rng.uniform(-1, 1, (8000, 2)), np.zeros(8000)]
    sheet += rng.normal(0.0, 0.02, sheet.shape)
    _switch_reaches_the_pipeline(client, service_model, sheet, "rim_pull")


def test_smooth_input_is_switchable_over_http(client, service_model):
    """``smooth_input=on`` reaches the pipeline: on a noisy sphere the points move."""
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(8000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    sphere += rng.normal(0.0, 0.02, sphere.shape)
    _switch_reaches_the_pipeline(client, service_model, sphere, "smooth_input")


def test_manifold_repair_is_switchable_over_http(client):
    """``manifold=off`` gives the mesher's faces as they are (edges with three faces on a
    thin plate), the default the library's repaired mesh."""
    import trimesh

    from pcsnet.pipeline import SimplifyParams, simplify
    from pcsnet.sampling import sample_surface

    box = trimesh.creation.box(extents=[2.0, 2.0, 0.02])
    pts = sample_surface(box.vertices, box.faces, 20_000, seed=1)[0]
    body = points_to_bytes(pts, "ply")
    cloud = read_points_bytes(body, "cloud.ply").points
    crowded = {}
    for setting in ("off", "on"):
        data = {"points": "800", "method": "random", "output": "mesh", "manifold": setting}
        r = client.post("/v1/simplify", files={"file": ("plate.ply", body)}, data=data)
        assert r.status_code == 200, r.text
        _, faces = read_mesh_bytes(r.content, "mesh.ply")
        want = simplify(
            cloud, SimplifyParams(points=800, method="random", mesh=True, manifold=setting)
        )
        np.testing.assert_array_equal(faces, want.faces)
        e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
        crowded[setting] = int((np.unique(e, axis=0, return_counts=True)[1] > 2).sum())
    assert crowded["off"] > 0 and crowded["on"] == 0


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_simplify_mesh(client, cloud, fmt):
    r = client.post(
        "/v1/simplify",
        files={"file": ("torus.ply", cloud)},
        data={"points": "300", "output": "mesh", "format": fmt},
    )
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == {"ply": "application/x-ply", "obj": "model/obj"}[fmt]
    assert f'filename="simplified-mesh.{fmt}"' in r.headers["content-disposition"]
    vertices, faces = read_mesh_bytes(r.content, f"mesh.{fmt}")
    assert r.headers["x-points"] == "300"
    assert int(r.headers["x-faces"]) == len(faces) > 0
    assert int(r.headers["x-vertices"]) == len(vertices)
    assert "mesh" in json.loads(r.headers["x-timings"])


def test_request_id_is_echoed(client):
    r = client.get("/healthz", headers={"X-Request-ID": "trace-42"})
    assert r.headers["x-request-id"] == "trace-42"
    generated = client.get("/healthz").headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", generated)


def test_request_log_is_json_lines(client, live_server):
    client.get("/healthz", headers={"X-Request-ID": "log-probe"})
    deadline = time.monotonic() + 5
    probe = []
    while not probe and time.monotonic() < deadline:  # the line is written after the answer
        time.sleep(0.05)
        lines = live_server.log().splitlines()
        entries = [json.loads(line) for line in lines if line.startswith("{")]
        probe = [e for e in entries if e.get("request_id") == "log-probe"]
    assert probe and probe[0]["event"] == "request" and probe[0]["status"] == 200
    assert probe[0]["path"] == "/healthz" and "duration_ms" in probe[0]


# ------------------------------------------------------------------------ errors

TRUNCATED_PLY = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n" + (
    b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 100
)


@pytest.mark.parametrize(
    ("name", "content", "data", "status", "code"),
    [
        ("bad.xyz", b"1 2 x\n3 4 5\n", {"points": "3"}, 400, "bad_input"),
        ("cut.ply", TRUNCATED_PLY, {"points": "3"}, 400, "bad_input"),
        ("empty.xyz", b"", {"points": "3"}, 400, "bad_input"),
        ("cloud.foo", b"1 2 3\n", {"points": "3"}, 415, "unsupported_format"),
        ("noextension", b"1 2 3\n", {"points": "3"}, 415, "unsupported_format"),
        ("t.ply", None, {"points": "300", "ratio": "0.1"}, 422, "bad_parameter"),
        ("t.ply", None, {}, 422, "bad_parameter"),
        ("t.ply", None, {"ratio": "0"}, 422, "bad_parameter"),
        ("t.ply", None, {"ratio": "1.5"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "0"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "many"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "5000"}, 422, "bad_parameter"),  # more than the input
        ("t.ply", None, {"points": "300", "format": "obj"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "output": "mesh", "format": "xyz"}, 422, None),
        ("t.ply", None, {"points": "300", "mode": "sideways"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "method": "magic"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "output": "voxels"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "3", "output": "mesh"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "project": "always"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "relax": "101"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "relax_step": "1.5"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "rim_hold": "maybe"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "fit_average": "always"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "data_filter": "always"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "wedge": "auto"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "rim_pull": "auto"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "smooth_input": "auto"}, 422, "bad_parameter"),
        ("t.ply", None, {"points": "300", "manifold": "auto"}, 422, "bad_parameter"),
    ],
)
@pytest.mark.parametrize("route", ["/v1/simplify", "/v1/jobs"])
def test_error_classes(client, cloud, route, name, content, data, status, code):
    files = {"file": (name, cloud if content is None else content)}
    assert_error(client.post(route, files=files, data=data), status, code)


def test_unmeshable_points_are_reported_not_returned_empty(client):
    # points on a line: a valid input, simplified fine, but no triangle can be built on them
    line = b"".join(b"%d 0 0\n" % i for i in range(200))
    data = {"points": "50", "output": "mesh", "method": "fps"}
    err = assert_error(
        client.post("/v1/simplify", files={"file": ("line.xyz", line)}, data=data),
        422,
        "mesh_failed",
    )
    assert "no triangle" in err["message"]
    r = client.post("/v1/jobs", files={"file": ("line.xyz", line)}, data=data)
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["id"])[-1]
    assert job["status"] == "failed" and "no triangle" in str(job["error"])
    assert client.get(f"/v1/jobs/{job['id']}/result").status_code >= 400


def test_missing_file_and_not_multipart(client):
    err = assert_error(client.post("/v1/simplify", data={"points": "3"}), 422, "bad_parameter")
    assert "file" in err["message"]
    assert_error(client.post("/v1/jobs", json={"points": 3}), 422)


def test_too_many_points_is_413(client, torus):
    body = npy_bytes(torus(40_000))  # 960 KB: under the upload limit, over max_points
    r = client.post("/v1/simplify", files={"file": ("big.npy", body)}, data={"points": "100"})
    assert "30000" in assert_error(r, 413, "too_large")["message"]


def test_not_found_and_method_errors(client):
    unknown = "0" * 32
    assert_error(client.get(f"/v1/jobs/{unknown}"), 404, "not_found")
    assert_error(client.get(f"/v1/jobs/{unknown}/result"), 404, "not_found")
    assert_error(client.delete(f"/v1/jobs/{unknown}"), 404, "not_found")
    assert_error(client.get("/v1/jobs/..%2F..%2Fetc"), 404, "not_found")
    assert_error(client.get("/v1/jobs/NOT-A-UUID"), 404, "not_found")
    assert_error(client.get("/v1/nothing-here"), 404, "not_found")
    assert_error(client.get("/v1/simplify"), 405, "method_not_allowed")


def test_upload_over_limit(client, live_server):
    # over max_upload_bytes, under the body cap: stopped while copying the file
    r = client.post(
        "/v1/simplify", files={"file": ("big.xyz", b"0" * 1_200_000)}, data={"points": "3"}
    )
    assert_error(r, 413, "too_large")
    # far over: refused from Content-Length before the body is read
    r = client.post("/v1/jobs", files={"file": ("big.xyz", b"0" * 4_000_000)}, data={"points": "3"})
    assert_error(r, 413, "too_large")

    # far over without Content-Length (chunked): refused while the body arrives
    def chunked():
        yield b'--b\r\nContent-Disposition: form-data; name="file"; filename="x.xyz"\r\n\r\n'
        for _ in range(40):
            yield b"0" * 100_000

    r = client.post(
        "/v1/simplify",
        content=chunked(),
        headers={"Content-Type": "multipart/form-data; boundary=b"},
    )
    assert_error(r, 413, "too_large")
    assert client.get("/healthz").status_code == 200
    uploads = Path(live_server.env["PCSNET_DATA_DIR"]) / "uploads"
    assert list(uploads.iterdir()) == []  # nothing half-written left behind


# ------------------------------------------------------------------------ jobs


def test_job_flow_with_progress(client, live_server, torus):
    body = npy_bytes(torus(20_000, seed=3))
    r = client.post(
        "/v1/jobs",
        files={"file": ("ring.npy", body)},
        data={"points": "2000", "output": "mesh", "format": "obj"},
    )
    assert r.status_code == 202, r.text
    job = r.json()
    assert JOB_ID.match(job["id"]) and r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert {"id", "status", "progress", "stage", "error"} <= set(job)
    assert job["status"] in ("queued", "running") and job["error"] is None
    seen = wait_job(client, job["id"])
    final = seen[-1]
    assert final["status"] == "done", final
    assert final["progress"] == 1 and final["stage"] == "done"
    progress = [j["progress"] for j in seen]
    assert progress == sorted(progress) and all(0 <= p <= 1 for p in progress)
    assert {j["stage"] for j in seen} <= STAGES
    assert any(j["status"] == "running" and j["stage"] != "starting" for j in seen)
    assert final["result"]["points"] == 2000

    res = client.get(f"/v1/jobs/{job['id']}/result")
    assert res.status_code == 200
    assert res.headers["content-type"] == "model/obj"
    assert f'filename="{job["id"]}.obj"' in res.headers["content-disposition"]
    vertices, faces = read_mesh_bytes(res.content, "r.obj")
    assert res.headers["x-points"] == "2000" and int(res.headers["x-faces"]) == len(faces) > 0

    folder = Path(live_server.env["PCSNET_DATA_DIR"]) / "jobs" / job["id"]
    assert sorted(p.name for p in folder.iterdir()) == ["result.obj"]  # input dropped
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert_error(client.get(f"/v1/jobs/{job['id']}"), 404, "not_found")
    assert_error(client.delete(f"/v1/jobs/{job['id']}"), 404, "not_found")
    assert not folder.exists()


def test_delete_while_running(client, live_server, torus):
    body = npy_bytes(torus(20_000, seed=4))
    job = client.post("/v1/jobs", files={"file": ("r.npy", body)}, data={"points": "2000"})
    job_id = job.json()["id"]
    assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
    assert_error(client.get(f"/v1/jobs/{job_id}"), 404)
    deadline = time.monotonic() + 30
    while client.get("/healthz").json()["in_flight"] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not (Path(live_server.env["PCSNET_DATA_DIR"]) / "jobs" / job_id).exists()


def test_eight_concurrent_requests(client, torus):
    """Eight requests at once, each a torus of its own size and its own target count; every
    answer must match its own request."""
    results: dict[int, httpx.Response] = {}

    def one(i: int) -> None:
        pts = torus(3000, seed=10 + i, major=1.0 + i, minor=0.3)
        body = points_to_bytes(pts, "ply")
        results[i] = client.post(
            "/v1/simplify", files={"file": (f"t{i}.ply", body)}, data={"points": str(200 + 25 * i)}
        )

    threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert sorted(results) == list(range(8))
    for i, r in results.items():
        assert r.status_code == 200, r.text
        pts = read_points_bytes(r.content, "o.ply").points
        assert r.headers["x-points"] == str(200 + 25 * i) and len(pts) == 200 + 25 * i
        radius = np.hypot(pts[:, 0], pts[:, 1])
        assert abs(np.median(radius) - (1.0 + i)) < 0.2  # its own torus, not a neighbour's


# ------------------------------------------------------------------------ restarts


def test_restart_keeps_results_and_fails_interrupted_jobs(start_server, tmp_path, torus):
    data = tmp_path / "data"
    limits = {"workers": 1, "max_queue": 0, "max_upload_bytes": 8_000_000, "retry_after": 7}
    server = start_server(data_dir=data, **limits)
    with httpx.Client(base_url=server.url, timeout=60) as c:
        small = points_to_bytes(torus(3000), "ply")
        done_id = c.post("/v1/jobs", files={"file": ("a.ply", small)}, data={"points": "300"})
        done_id = done_id.json()["id"]
        assert wait_job(c, done_id)[-1]["status"] == "done"
        before = c.get(f"/v1/jobs/{done_id}/result").content

        big = npy_bytes(torus(100_000, seed=5))
        r = c.post(
            "/v1/jobs", files={"file": ("b.npy", big)}, data={"points": "10000", "output": "mesh"}
        )
        long_id = r.json()["id"]
        seen = wait_job(c, long_id, until=("running", "done", "failed"))
        assert seen[-1]["status"] == "running", "the long job finished too soon to interrupt"

        # the one worker is busy and no queue is allowed: 429 with Retry-After
        for route in ("/v1/jobs", "/v1/simplify"):
            r = c.post(route, files={"file": ("c.ply", small)}, data={"points": "300"})
            assert_error(r, 429, "queue_full")
            assert r.headers["retry-after"] == "7"
        assert_error(c.get(f"/v1/jobs/{long_id}/result"), 409, "not_ready")
    server.kill()

    server = start_server(data_dir=data, **limits)
    with httpx.Client(base_url=server.url, timeout=60) as c:
        assert c.get(f"/v1/jobs/{done_id}").json()["status"] == "done"
        assert c.get(f"/v1/jobs/{done_id}/result").content == before
        job = c.get(f"/v1/jobs/{long_id}").json()
        assert job["status"] == "failed" and job["error"]["code"] == "interrupted"
        assert "stopped" in job["error"]["message"]
        assert_error(c.get(f"/v1/jobs/{long_id}/result"), 409, "job_failed")
        # the worker is free again
        r = c.post("/v1/simplify", files={"file": ("c.ply", small)}, data={"points": "300"})
        assert r.status_code == 200, r.text
    server.stop()


# ------------------------------------------------------------------------ API key, expiry


@pytest.fixture(scope="module")
def keyed_server(start_server, service_model, tmp_path_factory):
    """Started as ``uvicorn service.main:app`` (the module-level app), with an API key, a
    model card beside a copy of the model and a short job TTL."""
    models = tmp_path_factory.mktemp("models")
    model = models / "pcsnet-test.onnx"
    model.write_bytes(service_model.read_bytes())
    model.with_suffix(".md").write_text("# PCS-Net test card\n\nSmoke model.\n", encoding="utf-8")
    return start_server(
        via_uvicorn=True,
        model_path=model,
        api_key="s3cret",
        job_ttl=1.0,
        cleanup_interval=0.2,
    )


def test_api_key_required_on_v1(keyed_server, cloud):
    url = keyed_server.url
    assert httpx.get(f"{url}/healthz").status_code == 200  # open
    r = httpx.get(f"{url}/v1/model")
    assert_error(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert_error(httpx.get(f"{url}/v1/model", headers={"Authorization": "Bearer nope"}), 401)
    assert_error(httpx.get(f"{url}/v1/model", headers={"Authorization": "s3cret"}), 401)
    assert_error(httpx.get(f"{url}/v1/jobs/{'0' * 32}"), 401)
    r = httpx.post(f"{url}/v1/simplify", files={"file": ("t.ply", cloud)}, data={"points": "3"})
    assert_error(r, 401)
    card = httpx.get(f"{url}/v1/model", headers={"Authorization": "Bearer s3cret"}).json()
    assert card["file"] == "pcsnet-test.onnx" and card["card"].startswith("# PCS-Net test card")


def test_finished_jobs_expire(keyed_server, cloud):
    auth = {"Authorization": "Bearer s3cret"}
    with httpx.Client(base_url=keyed_server.url, headers=auth, timeout=60) as c:
        job_id = c.post(
            "/v1/jobs", files={"file": ("t.ply", cloud)}, data={"points": "300"}
        ).json()["id"]
        assert wait_job(c, job_id)[-1]["status"] == "done"
        assert c.get(f"/v1/jobs/{job_id}/result").status_code == 200
        folder = Path(keyed_server.env["PCSNET_DATA_DIR"]) / "jobs" / job_id
        deadline = time.monotonic() + 10
        while folder.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not folder.exists()
        assert_error(c.get(f"/v1/jobs/{job_id}"), 404, "not_found")
        assert_error(c.get(f"/v1/jobs/{job_id}/result"), 404, "not_found")


def test_graceful_stop_requeues_jobs(start_server, tmp_path, torus):
    """SIGTERM: the running job stops at its next stage and goes back to the queue, the
    waiting one stays queued; after the restart both finish."""
    data = tmp_path / "data"
    limits = {"workers": 1, "max_queue": 1, "max_upload_bytes": 8_000_000}
    server = start_server(data_dir=data, **limits)
    with httpx.Client(base_url=server.url, timeout=60) as c:
        big = npy_bytes(torus(60_000, seed=6))
        long_id = c.post("/v1/jobs", files={"file": ("b.npy", big)}, data={"points": "6000"})
        long_id = long_id.json()["id"]
        assert wait_job(c, long_id, until=("running", "done"))[-1]["status"] == "running"
        small = points_to_bytes(torus(3000), "ply")
        r = c.post("/v1/jobs", files={"file": ("a.ply", small)}, data={"points": "300"})
        waiting_id = r.json()["id"]
        assert r.json()["status"] == "queued"
    server.stop()
    assert server.proc.returncode in (0, -15)  # uvicorn re-raises SIGTERM; -9 would be a kill

    server = start_server(data_dir=data, **limits)
    with httpx.Client(base_url=server.url, timeout=60) as c:
        for job_id, count in ((long_id, 6000), (waiting_id, 300)):
            final = wait_job(c, job_id)[-1]
            assert final["status"] == "done", final
            assert final["result"]["points"] == count
    server.stop()


def test_without_a_model_the_server_does_not_start(tmp_path):
    """No model, no service: ``serve()`` exits at once with one readable line (the fault tests
    cover garbage files and ``pcsnet serve``)."""
    env = {**os.environ, "PCSNET_MODEL_PATH": str(tmp_path / "missing.onnx")}
    env["PCSNET_DATA_DIR"] = str(tmp_path / "data")
    code = "from service.main import serve; serve('127.0.0.1', 0)"
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "missing.onnx" in lines[0] and "Traceback" not in done.stderr
