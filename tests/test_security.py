"""Security of the HTTP service against a real server with an API key: every /v1 route (found
from the app's routes and its OpenAPI schema, so that a new route cannot be forgotten) refuses
a missing or wrong key before any work; job ids are random UUID4s and malformed ids are not
found; upload file names never reach the file system; size and parameter limits hold."""

from __future__ import annotations

import re
import socket
import sqlite3
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest

from pcsnet.io import points_to_bytes, read_points_bytes

KEY = "k3y-for-tests"
AUTH = {"Authorization": f"Bearer {KEY}"}
JOB_ID = re.compile(r"^[0-9a-f]{32}$")
LIMIT = 1_000_000  # max_upload_bytes of the server below
SERVICE_DB_FILES = ("jobs.sqlite3", "jobs.sqlite3-wal", "jobs.sqlite3-shm")


def assert_error(response: httpx.Response, status: int | tuple[int, ...], code: str | None = None):
    statuses = (status,) if isinstance(status, int) else status
    assert response.status_code in statuses, (response.status_code, response.text[:300])
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    message = body["error"]["message"]
    assert isinstance(message, str) and message and "\n" not in message, body
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


def v1_routes() -> set[tuple[str, str]]:
    """(method, path) of every /v1 route: from the app's route table (walking included
    routers) and from its OpenAPI schema, which must agree."""
    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(api_key=KEY))
    from_routes: set[tuple[str, str]] = set()

    def walk(routes):
        for route in routes:
            contexts = getattr(route, "effective_route_contexts", None)
            if contexts is not None:  # FastAPI's included router: its effective routes
                for ctx in contexts():
                    methods = getattr(ctx.original_route, "methods", None) or ()
                    from_routes.update((m, ctx.path) for m in methods)
            elif hasattr(route, "routes"):
                walk(route.routes)
            else:
                from_routes.update((m, route.path) for m in getattr(route, "methods", None) or ())

    walk(app.routes)
    from_schema = {
        (method.upper(), path) for path, item in app.openapi()["paths"].items() for method in item
    }
    from_routes = {(m, p) for m, p in from_routes if m != "HEAD"}
    assert {r for r in from_routes if r[1].startswith("/v1")} == {
        r for r in from_schema if r[1].startswith("/v1")
    }, (from_routes, from_schema)
    return {r for r in from_routes | from_schema if r[1].startswith("/v1")}


V1_ROUTES = sorted(v1_routes())


@pytest.fixture(scope="module")
def server(start_server, tmp_path_factory):
    data = tmp_path_factory.mktemp("secure") / "data"
    return start_server(
        data_dir=data, api_key=KEY, max_upload_bytes=LIMIT, max_points=30_000, workers=2
    )


@pytest.fixture(scope="module")
def data_dir(server) -> Path:
    return Path(server.env["PCSNET_DATA_DIR"])


@pytest.fixture(scope="module")
def cloud(torus) -> bytes:
    return points_to_bytes(torus(2000, seed=11), "ply")


def job_rows(data_dir: Path) -> int:
    with sqlite3.connect(f"file:{data_dir / 'jobs.sqlite3'}?mode=ro", uri=True) as db:
        return db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]


def stored_files(data_dir: Path) -> list[str]:
    """Everything the service stored (jobs and uploads), not the database's own files."""
    return sorted(
        str(p.relative_to(data_dir))
        for sub in ("jobs", "uploads")
        for p in (data_dir / sub).rglob("*")
    )


def fill(path: str) -> str:
    return path.replace("{job_id}", uuid.uuid4().hex)


# ------------------------------------------------------------------------ API key


def test_every_v1_route_is_listed():
    paths = {p for _, p in V1_ROUTES}
    assert {"/v1/simplify", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/result"} <= paths
    assert "/v1/model" in paths and len(V1_ROUTES) >= 6


@pytest.mark.parametrize("method,path", V1_ROUTES)
@pytest.mark.parametrize(
    "header",
    [None, "Bearer wrong", f"Basic {KEY}", KEY, f"Bearer {KEY}x", "Bearer", f"bearer{KEY}"],
    ids=["missing", "wrong", "basic", "no-scheme", "longer", "empty", "no-space"],
)
def test_v1_refuses_missing_or_wrong_key(server, data_dir, cloud, method, path, header):
    rows, files = job_rows(data_dir), stored_files(data_dir)
    headers = {} if header is None else {"Authorization": header}
    kwargs = {}
    if method == "POST":
        kwargs = {"files": {"file": ("t.ply", cloud)}, "data": {"points": "100"}}
    r = httpx.request(method, server.url + fill(path), headers=headers, timeout=30, **kwargs)
    assert_error(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert job_rows(data_dir) == rows and stored_files(data_dir) == files  # no work done


def test_key_is_checked_before_the_body_is_read(server):
    """A request that announces a body (within the size limit) and sends none is answered 401
    at once: the server never waits for (or spools) an unauthenticated upload."""
    host, port = "127.0.0.1", server.port
    head = (
        "POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Content-Type: multipart/form-data; boundary=b\r\nContent-Length: {LIMIT // 2}\r\n\r\n"
    )
    with socket.create_connection((host, port), timeout=5) as sock:
        sock.sendall(head.encode())
        started = time.monotonic()
        answer = sock.recv(4096).decode("latin-1")
    assert answer.startswith("HTTP/1.1 401"), answer[:200]
    assert time.monotonic() - started < 5


def test_right_key_works_and_open_routes_stay_open(server, cloud):
    assert httpx.get(f"{server.url}/healthz").status_code == 200
    assert httpx.get(f"{server.url}/openapi.json").status_code == 200
    r = httpx.post(
        f"{server.url}/v1/simplify",
        files={"file": ("t.ply", cloud)},
        data={"points": "100"},
        headers=AUTH,
        timeout=60,
    )
    assert r.status_code == 200 and r.headers["x-points"] == "100"
    # unknown /v1 paths need the key too, so they reveal nothing without it
    assert_error(httpx.get(f"{server.url}/v1/nothing"), 401)
    assert_error(httpx.get(f"{server.url}/v1/nothing", headers=AUTH), 404, "not_found")


# ------------------------------------------------------------------------ job ids


def wait_done(client: httpx.Client, job_id: str, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("done", "failed"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} not finished")


def test_job_ids_are_uuid4_and_only_reach_their_own_job(server, torus):
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=60) as c:
        ids, sizes = [], {}
        for i, m in enumerate((120, 150, 180)):
            body = points_to_bytes(torus(1500, seed=20 + i, major=1 + i), "ply")
            r = c.post("/v1/jobs", files={"file": ("t.ply", body)}, data={"points": str(m)})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
            sizes[ids[-1]] = (m, 1 + i)
        assert len(set(ids)) == 3
        for job_id in ids:
            assert JOB_ID.match(job_id) and uuid.UUID(hex=job_id).version == 4
        for job_id in ids:
            assert wait_done(c, job_id)["status"] == "done"
            pts = read_points_bytes(c.get(f"/v1/jobs/{job_id}/result").content, "r.ply").points
            m, major = sizes[job_id]
            assert len(pts) == m and abs(np.median(np.hypot(pts[:, 0], pts[:, 1])) - major) < 0.2
        a, b = ids[0], ids[1]
        # ids that are almost right, or that try to walk out of the jobs folder
        for bad in (
            a.upper(),
            a[:-1],
            a + "0",
            a[:31] + "g",
            str(uuid.UUID(hex=a)),  # dashed form
            "..",
            ".",
            "%2e%2e",
            "%2e%2e%2fjobs.sqlite3",
            f"..%2F{b}",
            f"{a}%2F..%2F{b}",
            f"{a}%00",
            "jobs.sqlite3",
            "%2e%2e%2f%2e%2e%2fetc%2fpasswd",
            "0" * 32,
            "x" * 5000,
        ):
            # 405: the client folds "." and ".." segments, landing on /v1/jobs or /v1
            for suffix in ("", "/result"):
                r = c.get(f"/v1/jobs/{bad}{suffix}")
                assert_error(r, (404, 405, 422))
            assert_error(c.delete(f"/v1/jobs/{bad}"), (404, 405, 422))
        for job_id in ids:  # nothing above deleted a real job
            assert c.get(f"/v1/jobs/{job_id}").json()["status"] == "done"


# ------------------------------------------------------------------------ file names

EVIL_NAMES = [
    "../../etc/passwd.ply",
    "a/../../x.xyz",
    "..\\..\\windows\\evil.ply",
    "/tmp/absolute-evil.xyz",
    "~/.ssh/authorized_keys.ply",
    "x\x00.ply",
    "x.ply\x00.sh",
    "%2e%2e%2fescape.ply",
    "CON.ply",
    ".ply",
    "a" * 10_000 + ".ply",
    "ünïcødé-☃.ply",
    'quote".ply',
    "new\r\nline.ply",
]


@pytest.mark.parametrize("route", ["/v1/simplify", "/v1/jobs"])
def test_upload_names_never_reach_the_file_system(server, data_dir, cloud, route):
    root = data_dir.parent  # a private temporary folder; the data dir is inside it
    before = {p for p in root.rglob("*") if not p.is_relative_to(data_dir)}
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=60) as c:
        for name in EVIL_NAMES:
            try:
                r = c.post(route, files={"file": (name, cloud)}, data={"points": "100"})
            except httpx.LocalProtocolError:  # the client itself refuses to send the name
                continue
            assert r.status_code < 500, (name, r.text[:200])
            if r.status_code >= 400:
                assert_error(r, (400, 413, 415, 422))
            if r.status_code == 202:
                assert wait_done(c, r.json()["id"])["status"] == "done"
    after = {p for p in root.rglob("*") if not p.is_relative_to(data_dir)}
    assert after - before <= {root / f"{data_dir.name}-server.log"}, after - before
    for p in data_dir.rglob("*"):  # only the service's own names inside the data dir
        rel = p.relative_to(data_dir).parts
        assert rel[0] in ("jobs", "uploads", "server.lock", *SERVICE_DB_FILES)
        if rel[0] == "jobs" and len(rel) > 1:
            assert JOB_ID.match(rel[1]) and (len(rel) == 2 or rel[2].startswith("result."))
    assert not list((data_dir / "uploads").iterdir())
    for leaked in ("passwd.ply", "x.xyz", "evil.ply", "absolute-evil.xyz", "escape.ply"):
        assert not list(root.rglob(leaked))
        assert not Path("/tmp", leaked).exists() and not Path("/etc", leaked).exists()


# ------------------------------------------------------------------------ limits


def test_oversized_bodies(server, data_dir):
    rows = job_rows(data_dir)
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=60) as c:
        # with Content-Length: refused before the body is read
        r = c.post(
            "/v1/jobs", files={"file": ("big.xyz", b"0" * (4 * LIMIT))}, data={"points": "3"}
        )
        assert_error(r, 413, "too_large")

        # without Content-Length (chunked): refused while the body arrives
        def chunked():
            yield b'--b\r\nContent-Disposition: form-data; name="file"; filename="x.xyz"\r\n\r\n'
            for _ in range(30):
                yield b"1 2 3\n" * 20_000

        r = c.post(
            "/v1/simplify",
            content=chunked(),
            headers={"Content-Type": "multipart/form-data; boundary=b"},
        )
        assert_error(r, 413, "too_large")
        # just over the file limit, under the body cap: refused while the file is copied
        r = c.post(
            "/v1/jobs",
            files={"file": ("big.xyz", b"1 2 3\n" * (LIMIT // 6 + 10))},
            data={"points": "3"},
        )
        assert_error(r, 413, "too_large")
        assert c.get("/healthz").status_code == 200
    assert job_rows(data_dir) == rows
    assert not list((data_dir / "uploads").iterdir())


ABSURD_FORMS = [
    {"points": str(10**30)},
    {"points": "9" * 5000},
    {"points": "-1"},
    {"points": "0"},
    {"points": "1e3"},
    {"points": "0x10"},
    {"points": "NaN"},
    {"points": "100", "seed": "-1"},
    {"points": "100", "seed": str(2**64)},
    {"ratio": "nan"},
    {"ratio": "inf"},
    {"ratio": "-inf"},
    {"ratio": "1"},
    {"ratio": "0"},
    {"ratio": "-0.5"},
    {"ratio": "1e308"},
    {"ratio": "0." + "0" * 5000 + "1"},
    {"points": "100", "mode": "x" * 100_000},
    {"points": "100", "method": "__import__('os')"},
    {"points": "100", "format": "../../etc/passwd"},
    {"points": "100", "output": "mesh", "format": "xyz"},
]


@pytest.mark.parametrize("form", ABSURD_FORMS, ids=lambda f: ",".join(f)[:40])
def test_absurd_parameters_are_422(server, cloud, form):
    r = httpx.post(
        f"{server.url}/v1/simplify",
        files={"file": ("t.ply", cloud)},
        data=form,
        headers=AUTH,
        timeout=60,
    )
    error = assert_error(r, 422, "bad_parameter")
    assert len(error["message"]) < 500


def test_tiny_ratio_is_one_point(server, cloud):
    r = httpx.post(
        f"{server.url}/v1/simplify",
        files={"file": ("t.ply", cloud)},
        data={"ratio": "1e-300"},
        headers=AUTH,
        timeout=60,
    )
    assert r.status_code == 200 and r.headers["x-points"] == "1"


def test_too_many_form_fields(server, cloud):
    data = {f"f{i}": "x" for i in range(2000)} | {"points": "100"}
    r = httpx.post(
        f"{server.url}/v1/simplify",
        files={"file": ("t.ply", cloud)},
        data=data,
        headers=AUTH,
        timeout=60,
    )
    assert_error(r, (400, 413, 422))
