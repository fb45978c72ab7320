"""Reliability of the service and the CLI at their edges: a disk that is nearly full or fills
while a job runs, two servers on one data dir, job folders a database does not know, work
refused at submit time rather than failed later, API keys no client could send, a corrupt
job database, CLI inputs that are not regular files or bad numbers, connections that never
finish their headers, offline API docs and a model card without machine paths.

The tmpfs scenarios and the slow-header one live in bench/faults.py (run here in small sizes);
they skip when this process may not mount a tmpfs."""

from __future__ import annotations

import json
import os
import re
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import bench_script

from pcsnet.io import points_to_bytes

ROOT = Path(__file__).resolve().parents[1]
# an absolute POSIX path of at least two components, as it would appear in a message
MACHINE_PATH = re.compile(r"(?<![\w.])/(?:[\w.-]+/)+[\w.-]*")


faults = bench_script("faults")


def npy_bytes(points: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(points, dtype=np.float64))
    return buf.getvalue()


def error_of(r: httpx.Response, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:300])
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    message = body["error"]["message"]
    assert "\n" not in message and not MACHINE_PATH.search(message), message
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


def serve_once(env: dict[str, str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``pcsnet serve`` on a free port with ``env`` added; a server that does start is
    stopped after ``timeout`` s (and the test then fails on its exit code)."""
    port = faults.free_port()
    script = Path(sys.executable).with_name("pcsnet")
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "pcsnet.cli"]
    cmd += ["serve", "--host", "127.0.0.1", "--port", str(port)]
    try:
        return subprocess.run(
            cmd,
            cwd=ROOT,
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired as exc:
        stderr = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
        return subprocess.CompletedProcess(cmd, -1, "", stderr or "(still running)")


def assert_one_line_refusal(done: subprocess.CompletedProcess, *words: str) -> str:
    """Exit code 2, exactly one stderr line, no traceback, no machine path."""
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, (done.returncode, done.stderr[-1500:])
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-1500:]
    assert lines[0].startswith("pcsnet"), lines
    assert not MACHINE_PATH.search(lines[0]), lines[0]
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def log_events(log: str) -> list[dict]:
    out = []
    for line in log.splitlines():
        with_json = line[line.find("{") :] if "{" in line else ""
        try:
            out.append(json.loads(with_json))
        except ValueError:
            continue
    return out


# ------------------------------------------------------------------- 1, 2: full disk


def test_nearly_full_disk_is_507(service_model, tmp_path):
    """The upload fits, its parsed copy does not (a short write without an errno)."""
    result = faults.nearly_full_disk(service_model, tmp_path)
    if "skipped" in result:
        pytest.skip(result["skipped"])
    assert result["status"] == 507 and result["code"] == "insufficient_storage"


def test_disk_filling_during_a_job_fails_the_job(service_model, tmp_path):
    """Even the job's row cannot be written while the disk is full: the job reads failed at
    once, and its row says so as soon as space is free again (no restart)."""
    result = faults.disk_fills_during_job(service_model, tmp_path)
    if "skipped" in result:
        pytest.skip(result["skipped"])
    assert result["job"]["code"] == "insufficient_storage"


# ------------------------------------------------------------------- 3: two servers


def test_second_server_on_the_same_data_dir_refuses_to_start(start_server, tmp_path, torus):
    data = tmp_path / "data"
    first = start_server(data_dir=data)
    with httpx.Client(base_url=first.url, timeout=60) as c:
        cloud = points_to_bytes(torus(3000), "ply")
        job_id = c.post("/v1/jobs", files={"file": ("t.ply", cloud)}, data={"points": "300"})
        job_id = job_id.json()["id"]
        env = {k: v for k, v in first.env.items()}
        done = serve_once(env)
        assert_one_line_refusal(done, "in use")
        deadline = time.monotonic() + 60
        while c.get(f"/v1/jobs/{job_id}").json()["status"] not in ("done", "failed"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert c.get(f"/v1/jobs/{job_id}").json()["status"] == "done"
        assert c.get(f"/v1/jobs/{job_id}/result").status_code == 200
    first.stop()
    assert start_server(data_dir=data).proc.poll() is None  # the lock goes with its process


def test_internal_errors_show_no_machine_path():
    """What a job or the log's client-facing reason says of an exception names no path."""
    from service.redact import public_reason

    missing = FileNotFoundError(2, "No such file or directory", "/srv/data/jobs/ab/points.npy")
    assert public_reason(missing) == "No such file or directory"
    text = public_reason(RuntimeError("cannot open /srv/data/jobs/ab/points.npy for reading"))
    assert "/srv" not in text and "points.npy" in text
    assert public_reason(RuntimeError("injected fault in the network run")) == (
        "injected fault in the network run"
    )


# ------------------------------------------------------------------- 4: unknown folders


@pytest.mark.parametrize("how", ["empty database", "new database path"])
def test_results_a_database_does_not_know_are_kept_and_logged(start_server, tmp_path, torus, how):
    data = tmp_path / "data"
    server = start_server(data_dir=data)
    with httpx.Client(base_url=server.url, timeout=60) as c:
        cloud = points_to_bytes(torus(3000), "ply")
        job_id = c.post("/v1/jobs", files={"file": ("t.ply", cloud)}, data={"points": "300"})
        job_id = job_id.json()["id"]
        deadline = time.monotonic() + 60
        while c.get(f"/v1/jobs/{job_id}").json()["status"] != "done":
            assert time.monotonic() < deadline
            time.sleep(0.05)
    server.stop()
    result = data / "jobs" / job_id / "result.ply"
    assert result.is_file()
    settings = {}
    if how == "empty database":
        for suffix in ("", "-wal", "-shm"):
            path = data / f"jobs.sqlite3{suffix}"
            if suffix:
                path.unlink(missing_ok=True)
            else:
                path.write_bytes(b"")
    else:
        settings["db_path"] = tmp_path / "other.sqlite3"
    server = start_server(data_dir=data, **settings)
    server.stop()
    assert result.is_file(), "a result the database does not know was deleted"
    kept = [e for e in log_events(server.log()) if e.get("event") == "job_folder_unknown"]
    assert kept and job_id in json.dumps(kept[-1]), server.log()[-3000:]
    assert not MACHINE_PATH.search(json.dumps(kept[-1]))


# ------------------------------------------------------------------- 5: submit time


@pytest.fixture(scope="module")
def client(live_server):
    with httpx.Client(base_url=live_server.url, timeout=60) as c:
        yield c


def _both_routes(client: httpx.Client, body: bytes, name: str, form: dict) -> list[dict]:
    out = []
    for route in ("/v1/simplify", "/v1/jobs"):
        r = client.post(route, files={"file": (name, body)}, data=form)
        out.append({"route": route, "status": r.status_code, "body": r.json()})
    return out


@pytest.mark.parametrize(
    "case",
    ["3000 identical points", "20 distinct points", "points above the distinct count"],
)
def test_jobs_refuse_at_submit_what_simplify_refuses(client, torus, case):
    if case == "3000 identical points":
        points, form = np.ones((3000, 3)), {"points": "10"}
    elif case == "20 distinct points":
        points, form = np.repeat(torus(20, seed=3), 50, axis=0), {"points": "10"}
    else:
        points, form = np.repeat(torus(500, seed=4), 4, axis=0), {"points": "800"}
    answers = _both_routes(client, npy_bytes(points), "c.npy", form)
    assert answers[0]["status"] in (400, 422), answers
    assert answers[1]["status"] == answers[0]["status"], answers
    assert answers[1]["body"] == answers[0]["body"], answers


def test_missing_baseline_dependency_is_refused_at_submit(
    start_server, tmp_path, monkeypatch, torus
):
    """method=wlop on a server without the cgal bindings: 422 missing_dependency on both
    routes, before any job exists."""
    hooks = tmp_path / "hooks"
    hooks.mkdir()
    (hooks / "sitecustomize.py").write_text("import sys\nsys.modules['CGAL'] = None\n")
    monkeypatch.setenv("PYTHONPATH", str(hooks))
    server = start_server(data_dir=tmp_path / "data")
    with httpx.Client(base_url=server.url, timeout=60) as c:
        body = points_to_bytes(torus(3000), "ply")
        answers = _both_routes(c, body, "t.ply", {"points": "300", "method": "wlop"})
    for answer in answers:
        assert answer["status"] == 422, answers
        assert answer["body"]["error"]["code"] == "missing_dependency", answers
    assert answers[0]["body"] == answers[1]["body"]
    rows = sqlite3.connect(tmp_path / "data" / "jobs.sqlite3").execute("SELECT * FROM jobs")
    assert rows.fetchall() == []


# ------------------------------------------------------------------- 6, 7: start-up


@pytest.mark.parametrize("key", ["clé-secrète", " padded-key ", "two words", "tab\tkey"])
def test_api_key_no_client_can_send_is_refused_at_start(service_model, tmp_path, key):
    env = {"PCSNET_MODEL_PATH": str(service_model), "PCSNET_DATA_DIR": str(tmp_path / "d")}
    line = assert_one_line_refusal(serve_once(env | {"PCSNET_API_KEY": key}), "PCSNET_API_KEY")
    assert key.strip() not in line  # the secret itself is not printed


def test_corrupt_database_is_one_line(service_model, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "jobs.sqlite3").write_bytes(b"this is not a database\n" * 400)
    env = {"PCSNET_MODEL_PATH": str(service_model), "PCSNET_DATA_DIR": str(data)}
    assert_one_line_refusal(serve_once(env), "database")


# ------------------------------------------------------------------- 8: CLI


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pcsnet.cli", *args]

    def cap_memory() -> None:  # a reader that slurps an endless device must not eat the host
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    try:
        return subprocess.run(
            cmd,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout,
            preexec_fn=cap_memory,
        )
    except subprocess.TimeoutExpired:
        return subprocess.CompletedProcess(cmd, -1, "", "(hung)")


@pytest.fixture
def small_cloud(tmp_path, torus) -> Path:
    path = tmp_path / "in.ply"
    path.write_bytes(points_to_bytes(torus(2000), "ply"))
    return path


@pytest.mark.parametrize(
    "flags, word",
    [
        (["--seed", "-1"], "--seed"),
        (["--seed", str(2**32)], "--seed"),
        (["--threads", "-1"], "--threads"),
        (["--points", "0"], "--points"),
        (["--ratio", "1.5"], "--ratio"),
        (["--relax", "-3"], "--relax"),
        (["--max-points", "0"], "--max-points"),
    ],
)
def test_cli_bad_numbers_are_one_line(small_cloud, tmp_path, flags, word):
    done = _cli("simplify", str(small_cloud), "-o", str(tmp_path / "out.ply"), *flags)
    assert_one_line_refusal(done, word)
    assert not (tmp_path / "out.ply").exists()


@pytest.mark.parametrize("kind", ["symlink to /dev/zero", "fifo", "directory"])
def test_cli_input_that_is_not_a_regular_file(tmp_path, kind):
    path = tmp_path / "in.ply"
    if kind == "symlink to /dev/zero":
        path.symlink_to("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(path)
    else:
        path.mkdir()
    done = _cli("simplify", str(path), "-o", str(tmp_path / "out.ply"), timeout=30)
    assert_one_line_refusal(done, "in.ply")


def test_cli_output_equal_to_input_is_refused(small_cloud, tmp_path):
    before = small_cloud.read_bytes()
    for other in (str(small_cloud), str(tmp_path / "." / "in.ply")):
        assert_one_line_refusal(_cli("simplify", str(small_cloud), "-o", other), "input")
    link = tmp_path / "link.ply"
    link.symlink_to(small_cloud)
    assert_one_line_refusal(_cli("simplify", str(small_cloud), "-o", str(link)), "input")
    mesh = ["-o", str(tmp_path / "o.ply"), "--mesh", str(small_cloud)]
    assert_one_line_refusal(_cli("simplify", str(small_cloud), *mesh), "input")
    assert small_cloud.read_bytes() == before


def test_cli_os_error_names_no_path(small_cloud, tmp_path):
    """An output folder that cannot be made (a file is in the way): one line, the name only."""
    (tmp_path / "taken").write_text("a file, not a folder")
    done = _cli("simplify", str(small_cloud), "-o", str(tmp_path / "taken" / "out.ply"))
    assert_one_line_refusal(done, "taken")


# ------------------------------------------------------------------- 9: slow headers


def test_slow_headers_are_bounded(service_model, tmp_path):
    """30 connections that never finish their headers against a bound of 20 and a 1 s header
    timeout (bench/faults.py runs 300 against the defaults)."""
    result = faults.slow_headers(
        service_model, tmp_path, connections=30, header_timeout=1.0, max_connections=20
    )
    refused, timed_out = result["refused_503_at_once"], result["closed_408_after_timeout"]
    assert 10 <= refused <= 12 and refused + timed_out == 30 and result["healthz_after"] == 200


# ------------------------------------------------------------------- docs and model card


def test_docs_are_served_from_the_app(client):
    page = client.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", page.text)
    urls += re.findall(r"""url\s*:\s*["']([^"']+)["']""", page.text)
    assets = [u for u in urls if not u.startswith("#")]
    assert assets, page.text
    for url in assets:
        assert url.startswith("/") and not url.startswith("//"), url  # same origin
        assert client.get(url).status_code == 200, url
    assert any(u.endswith(".js") for u in assets) and any(u.endswith(".css") for u in assets)


def test_model_card_shows_no_machine_path(client):
    card = client.get("/v1/model").json()
    text = json.dumps(card)
    assert not MACHINE_PATH.search(text.replace("\\/", "/")), MACHINE_PATH.search(text)
    data_dir = card["metadata"].get("training_config", {}).get("data", {}).get("data_dir")
    if data_dir is not None:
        assert not data_dir.startswith("/")
