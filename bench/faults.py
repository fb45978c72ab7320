"""Fault scenarios against real service processes on 127.0.0.1, each checked and timed:

- crash_in_job     an exception inside a running job (the service runs jobs in threads, so
                   this is what "a worker dies mid-job" means here): the job ends failed
                   with a reason, a synchronous request gets a 500 in the error shape, the
                   server keeps serving
- kill_in_job      SIGKILL of the server while a job runs (injected at the network run),
                   with one finished and one queued job: after a restart the finished result
                   is byte-identical, the running job is failed "interrupted", the queued
                   one runs
- kill_in_write    SIGKILL while a result file is half written: nothing half-written is ever
                   served, the job is failed after the restart
- kill_in_upload   SIGKILL while an upload arrives (a raw socket sends half a body) and while
                   an upload is half copied into the data dir: after the restart no job row,
                   no job folder and no upload is left
- disk_full        a full data disk (a 2 MB tmpfs when mounting is permitted, else every file
                   under the data dir capped at a few bytes of free space): 507 with a clear
                   message and Retry-After, no corruption, the job whose result does not fit
                   fails "insufficient_storage", the server keeps serving
- bad_model        a missing, empty, garbage or truncated model at start-up: the process
                   exits with code 2 and one readable line on stderr (``pcsnet serve`` and
                   ``python -c 'from service.main import serve; serve(...)'``)
- nearly_full_disk the upload fits on the disk but its parsed copy does not: 507
- disk_fills_during_job  the disk fills while a job runs, its row included: the job is
                   failed at once and its row says so once space is free, without a restart
- slow_headers     300 connections that never finish their headers: beyond the connection
                   bound 503 at once, the others closed (408) after the header timeout

    .venv/bin/python bench/faults.py [--model PATH] [--only NAME ...] [--json OUT]

The test suite (tests/test_faults.py) runs the same functions.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import ROOT, Service, default_model, free_port  # noqa: E402

from pcsnet.io import points_to_bytes  # noqa: E402


def torus(n: int, seed: int, major: float = 1.0) -> np.ndarray:
    u, v = np.random.default_rng(seed).uniform(0, 2 * np.pi, (2, n))
    ring = major + 0.35 * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], axis=1)


def npy_bytes(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, points)
    return buf.getvalue()


def patch_outputs(model: Path) -> int:
    """m: points one patch of the model yields (K = ceil(M / m) patches for M points)."""
    from pcsnet.runtime import load_model

    return load_model(model).m


# the injected faults fire on the network run of a batch of exactly K patches; the warm-up
# run at start-up has one patch, and ordinary jobs here ask for 4·m points (K = 4)
SLOW, FAULTY, ORDINARY = 2, 3, 4


def points_for(k: int, m: int) -> int:
    """The largest target M for which the pipeline cuts exactly k patches (it cuts
    ceil(oversample·M / m) of them), so that a fault keyed on a batch of k patches hits only
    the request it is meant for."""
    import math

    from pcsnet.pipeline import SimplifyParams

    over = SimplifyParams().oversampling()
    target = int(k * m / over)
    while math.ceil(over * target / m) > k:
        target -= 1
    return target


def error_of(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:300])
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert "\n" not in body["error"]["message"], body
    return body["error"]


def wait_job(c: httpx.Client, job_id: str, until=("done", "failed"), timeout=120.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in until:
            return job
        time.sleep(0.03)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s")


def submit(c: httpx.Client, points: np.ndarray, m: int, name: str = "c.npy", **form) -> str:
    r = c.post("/v1/jobs", files={"file": (name, npy_bytes(points))}, data={"points": m, **form})
    assert r.status_code == 202, r.text[:300]
    return r.json()["id"]


def job_rows(data_dir: Path) -> dict[str, str]:
    with sqlite3.connect(f"file:{data_dir / 'jobs.sqlite3'}?mode=ro", uri=True) as db:
        return dict(db.execute("SELECT id, status FROM jobs").fetchall())


def leftovers(data_dir: Path) -> list[str]:
    """Files the service stored that no job row owns, plus anything in uploads/."""
    rows = job_rows(data_dir)
    found = [str(p.relative_to(data_dir)) for p in (data_dir / "uploads").rglob("*")]
    for folder in (data_dir / "jobs").iterdir():
        if folder.name not in rows:
            found.append(str(folder.relative_to(data_dir)))
    return found


# ------------------------------------------------------------------------ scenarios


def crash_in_job(model: Path, tmp: Path) -> dict:
    m = patch_outputs(model)
    k = FAULTY
    server = Service(tmp / "crash", model, fault=f"job_crash:{k}", workers=1).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            cloud = torus(6000, 1)
            t = time.perf_counter()
            crashed = submit(c, cloud, points_for(k, m))
            job = wait_job(c, crashed)
            seconds = time.perf_counter() - t
            assert job["status"] == "failed" and job["error"]["code"] == "internal", job
            assert "injected fault" in job["error"]["message"], job
            body = npy_bytes(cloud)
            r = c.post(
                "/v1/simplify", files={"file": ("c.npy", body)}, data={"points": points_for(k, m)}
            )
            sync = error_of(r, 500)
            assert sync["code"] == "internal" and "request id" in sync["message"], sync
            fine = submit(c, cloud, points_for(ORDINARY, m))
            assert wait_job(c, fine)["status"] == "done"
            r = c.post(
                "/v1/simplify",
                files={"file": ("c.npy", body)},
                data={"points": points_for(ORDINARY, m)},
            )
            assert r.status_code == 200 and r.headers["x-points"] == str(points_for(ORDINARY, m))
            assert c.get("/healthz").status_code == 200
        return {
            "job": job["error"],
            "sync_status": 500,
            "sync_error": sync,
            "seconds_to_failed": round(seconds, 3),
            "served_after": True,
        }
    finally:
        server.stop()


def kill_in_job(model: Path, tmp: Path) -> dict:
    m = patch_outputs(model)
    data = tmp / "killjob"
    fault = f"job_kill:{FAULTY},job_sleep:{SLOW}:1"
    server = Service(data, model, fault=fault, workers=1, max_queue=4).start()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        done_id = submit(c, torus(3000, 2), points_for(ORDINARY, m))
        assert wait_job(c, done_id)["status"] == "done"
        before = c.get(f"/v1/jobs/{done_id}/result").content
        blocker = submit(c, torus(3000, 3), points_for(SLOW, m))  # holds the one worker for 1 s
        killed = submit(c, torus(6000, 4), points_for(FAULTY, m))  # the server dies when this runs
        queued = submit(c, torus(3000, 5), points_for(ORDINARY, m) - 1)
        t = time.perf_counter()
        code = server.wait(timeout=120)
        died_after = time.perf_counter() - t
    assert code == -9, code
    rows_at_kill = job_rows(data)
    server = Service(data, model, workers=1).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            assert c.get(f"/v1/jobs/{done_id}/result").content == before
            job = c.get(f"/v1/jobs/{killed}").json()
            assert job["status"] == "failed" and job["error"]["code"] == "interrupted", job
            error_of(c.get(f"/v1/jobs/{killed}/result"), 409)
            rerun = wait_job(c, queued)
            assert (
                rerun["status"] == "done"
                and rerun["result"]["points"] == points_for(ORDINARY, m) - 1
            )
            assert c.get(f"/v1/jobs/{blocker}").json()["status"] == "done"
        return {
            "exit_code": code,
            "seconds_until_killed": round(died_after, 2),
            "rows_at_kill": sorted(rows_at_kill.values()),
            "after_restart": {"finished": "intact", "running": job["error"], "queued": "re-run"},
        }
    finally:
        server.stop()


def kill_in_write(model: Path, tmp: Path) -> dict:
    m = patch_outputs(model)
    data = tmp / "killwrite"
    server = Service(data, model, fault="result_kill").start()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        job_id = submit(c, torus(3000, 6), points_for(ORDINARY, m))
        code = server.wait(timeout=120)
    assert code == -9, code
    folder = data / "jobs" / job_id
    half = sorted(p.name for p in folder.iterdir())
    assert not any(name.startswith("result.") for name in half), half
    server = Service(data, model).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            job = c.get(f"/v1/jobs/{job_id}").json()
            assert job["status"] == "failed" and job["error"]["code"] == "interrupted", job
            error_of(c.get(f"/v1/jobs/{job_id}/result"), 409)
        assert not folder.exists() or not any(folder.iterdir())  # the half file is gone
        return {
            "files_at_kill": half,
            "after_restart": job["error"],
            "served_half_file": False,
            "files_after_restart": [],
        }
    finally:
        server.stop()


def _half_upload(port: int, route: str, body: bytes) -> socket.socket:
    """Send the headers and half the body of a multipart upload, then stop sending."""
    boundary = "b0undary"
    head = f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="x.npy"\r\n\r\n'
    tail = f'\r\n--{boundary}\r\nContent-Disposition: form-data; name="points"\r\n\r\n300'
    payload = head.encode() + body + (tail + f"\r\n--{boundary}--\r\n").encode()
    request = (
        f"POST {route} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: {len(payload)}\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n"
    ).encode()
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(request + payload[: len(payload) // 2])
    return sock


def kill_in_upload(
    model: Path, tmp: Path, routes: tuple[str, ...] = ("/v1/jobs", "/v1/simplify")
) -> dict:
    data = tmp / "killupload"
    body = npy_bytes(torus(60_000, 7))  # 1.4 MB
    found = {}
    # (1) the body is still arriving (the service has not seen the whole request yet)
    server = Service(data, model, max_upload_bytes=8_000_000).start()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        done_id = submit(c, torus(3000, 8), 100)
        assert wait_job(c, done_id)["status"] == "done"
        before = c.get(f"/v1/jobs/{done_id}/result").content
    socks = [_half_upload(server.port, route, body) for route in ("/v1/jobs", "/v1/simplify")]
    time.sleep(0.5)
    server.kill()
    for sock in socks:
        sock.close()
    found["while_arriving"] = {"rows": job_rows(data), "leftovers": leftovers(data)}
    # (2) the upload is half copied into the data dir (injected just before the copy ends)
    server = Service(data, model, fault="upload_kill", max_upload_bytes=8_000_000).start()
    for number, route in enumerate(routes):
        if number:  # the previous route's fault killed the server
            server = Service(data, model, fault="upload_kill", max_upload_bytes=8_000_000).start()
        with contextlib.suppress(httpx.TransportError):
            httpx.post(
                server.url + route,
                files={"file": ("x.npy", body)},
                data={"points": "300"},
                timeout=60,
            )
        if server.proc.poll() is None:
            server.wait(timeout=60)
        found[f"half_copied {route}"] = {"leftovers": leftovers(data)}
        assert found[f"half_copied {route}"]["leftovers"], "the fault did not leave a part file"
    server = Service(data, model, max_upload_bytes=8_000_000).start()
    try:
        rows = job_rows(data)
        assert list(rows) == [done_id], rows  # no row for any interrupted upload
        assert leftovers(data) == [], leftovers(data)
        with httpx.Client(base_url=server.url, timeout=120) as c:
            assert c.get(f"/v1/jobs/{done_id}/result").content == before
            r = c.post("/v1/simplify", files={"file": ("x.npy", body)}, data={"points": "300"})
            assert r.status_code == 200 and r.headers["x-points"] == "300"
        found["after_restart"] = {"rows": list(rows.values()), "leftovers": []}
        return found
    finally:
        server.stop()


@contextlib.contextmanager
def small_disk(path: Path, size: str = "2m") -> Iterator[bool]:
    """A tmpfs of ``size`` mounted at ``path`` (True), or a plain folder (False) when this
    process may not mount (not root, or no CAP_SYS_ADMIN in a container)."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = False
    if os.geteuid() == 0:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
            capture_output=True,
            timeout=30,
        )
        mounted = done.returncode == 0
    try:
        yield mounted
    finally:
        if mounted:
            done = subprocess.run(["umount", str(path)], capture_output=True, timeout=30)
            if done.returncode != 0:  # still busy: detach it now, the kernel frees it later
                subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


def disk_full(model: Path, tmp: Path, simulate: bool = False) -> dict:
    """The data dir on a 2 MB tmpfs, or (``simulate``, or mounting not permitted) every file
    under it capped at FREE bytes by the injected ``disk_full`` fault."""
    free = 1_200_000
    m = patch_outputs(model)
    with small_disk(tmp / "disk", "2m") if not simulate else contextlib.nullcontext(False) as real:
        data = (tmp / "disk" / "data") if real else (tmp / "simdisk" / "data")
        data.parent.mkdir(parents=True, exist_ok=True)
        fault = None if real else f"disk_full:{free}"
        server = Service(
            data, model, fault=fault, max_upload_bytes=8_000_000, max_points=100_000, workers=1
        ).start()
        try:
            out: dict = {"mode": "tmpfs 2 MB" if real else f"simulated: {free} bytes per file"}
            with httpx.Client(base_url=server.url, timeout=120) as c:
                done_id = submit(c, torus(3000, 9), points_for(ORDINARY, m))
                assert wait_job(c, done_id)["status"] == "done"
                before = c.get(f"/v1/jobs/{done_id}/result").content
                big = points_to_bytes(torus(60_000, 10), "xyz")  # ~3.5 MB of text
                assert len(big) > 2_000_000
                rows = job_rows(data)
                for route in ("/v1/simplify", "/v1/jobs"):
                    r = c.post(route, files={"file": ("big.xyz", big)}, data={"points": "500"})
                    err = error_of(r, 507)
                    assert err["code"] == "insufficient_storage" and r.headers["retry-after"]
                    out[f"upload {route}"] = {"status": 507, **err}
                assert job_rows(data) == rows and leftovers(data) == []
                small = points_to_bytes(torus(3000, 11), "ply")
                r = c.post("/v1/simplify", files={"file": ("s.ply", small)}, data={"points": "200"})
                assert r.status_code == 200 and r.headers["x-points"] == "200"
                out["small request after"] = 200
                # a job whose input fits but whose result (a text mesh) does not
                filler = data.parent / "filler.bin"
                if real:
                    room = os.statvfs(data).f_bavail * os.statvfs(data).f_frsize
                    filler.write_bytes(b"\0" * max(0, room - free))
                # (a baseline sampler: the point here is the write, not the network)
                form = {"output": "mesh", "format": "obj", "method": "fps"}
                job_id = submit(c, torus(20_000, 12), 15_000, **form)
                job = wait_job(c, job_id)
                filler.unlink(missing_ok=True)
                assert job["status"] == "failed", job
                assert job["error"]["code"] == "insufficient_storage", job
                assert not any((data / "jobs" / job_id).iterdir())  # no partial result, no input
                out["job whose result does not fit"] = job["error"]
                assert c.get(f"/v1/jobs/{done_id}/result").content == before
                r = c.post("/v1/simplify", files={"file": ("s.ply", small)}, data={"points": "200"})
                assert r.status_code == 200
                out["earlier result"] = "intact"
            return out
        finally:
            server.stop()


def _fill(disk: Path, leave: int) -> Path:
    """Write a filler file on the tmpfs at ``disk`` until only ``leave`` bytes stay free
    (0: until the disk refuses more)."""
    filler = disk / "filler.bin"
    room = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    with contextlib.suppress(OSError), filler.open("wb") as fh:
        fh.write(b"\0" * max(0, room - leave))
        if leave == 0:
            while True:  # the last partial pages
                fh.write(b"\0" * 4096)
                fh.flush()
    return filler


def nearly_full_disk(model: Path, tmp: Path) -> dict:
    """The data dir on a 2 MB tmpfs with ~400 KB free: a 12K-point PLY upload fits, its parsed
    copy (points.npy) does not. numpy reports that short write without an errno; the answer
    must still be 507 with Retry-After, no row, nothing left behind."""
    with small_disk(tmp / "disk", "2m") as real:
        if not real:
            return {"skipped": "mounting a tmpfs is not permitted here"}
        data = tmp / "disk" / "data"
        server = Service(data, model, max_upload_bytes=8_000_000, workers=1).start()
        try:
            cloud = points_to_bytes(torus(12_000, 13), "ply")
            with httpx.Client(base_url=server.url, timeout=120) as c:
                rows = job_rows(data)
                filler = _fill(tmp / "disk", 400_000)
                free = os.statvfs(data).f_bavail * os.statvfs(data).f_frsize
                r = c.post("/v1/jobs", files={"file": ("c.ply", cloud)}, data={"points": "1000"})
                err = error_of(r, 507)
                assert err["code"] == "insufficient_storage" and r.headers["retry-after"], err
                assert job_rows(data) == rows and leftovers(data) == [], leftovers(data)
                filler.unlink()
                r = c.post("/v1/jobs", files={"file": ("c.ply", cloud)}, data={"points": "1000"})
                assert r.status_code == 202, r.text
                assert wait_job(c, r.json()["id"])["status"] == "done"
            return {
                "upload_bytes": len(cloud),
                "free_bytes": free,
                "status": 507,
                **err,
                "after_space_freed": "done",
            }
        finally:
            server.stop()


def disk_fills_during_job(model: Path, tmp: Path) -> dict:
    """The disk fills while a job runs (so that even the job's row cannot be updated): the job
    must end ``failed`` "insufficient_storage" at once, and its row must say so once space is
    free again, without a restart."""
    m = patch_outputs(model)
    with small_disk(tmp / "disk", "2m") as real:
        if not real:
            return {"skipped": "mounting a tmpfs is not permitted here"}
        data = tmp / "disk" / "data"
        fault = f"job_sleep:{SLOW}:2"
        server = Service(data, model, fault=fault, workers=1).start()
        try:
            with httpx.Client(base_url=server.url, timeout=120) as c:
                job_id = submit(c, torus(3000, 14), points_for(SLOW, m))
                wait_job(c, job_id, until=("running",))
                time.sleep(0.3)  # inside the network run, which sleeps 2 s
                filler = _fill(tmp / "disk", 0)
                t = time.perf_counter()
                job = wait_job(c, job_id, timeout=30)
                seconds_to_failed = time.perf_counter() - t
                assert job["status"] == "failed", job
                assert job["error"]["code"] == "insufficient_storage", job
                row_while_full = job_rows(data)[job_id]
                filler.unlink()
                t = time.perf_counter()
                deadline = time.monotonic() + 30
                while job_rows(data)[job_id] != "failed" and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert job_rows(data)[job_id] == "failed", job_rows(data)
                seconds_to_row = time.perf_counter() - t
                after = submit(c, torus(3000, 15), points_for(ORDINARY, m))
                assert wait_job(c, after)["status"] == "done"
            return {
                "job": job["error"],
                "seconds_to_failed": round(seconds_to_failed, 2),
                "row_while_full": row_while_full,
                "seconds_to_row_after_space_freed": round(seconds_to_row, 2),
                "next_job": "done",
            }
        finally:
            server.stop()


def _slow_socket(port: int) -> socket.socket:
    """A connection that sends the start of a request and never finishes its headers."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
    sock.setblocking(False)
    return sock


def _closed_or_answer(sock: socket.socket) -> bytes | None:
    """What the server sent before closing (b"" when it closed silently), or None while the
    connection is still open with nothing sent."""
    got = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except BlockingIOError:
            return got or None
        except OSError:
            return got
        if not chunk:
            return got
        got += chunk


def slow_headers(
    model: Path,
    tmp: Path,
    connections: int = 300,
    header_timeout: float = 10.0,
    max_connections: int = 256,
) -> dict:
    """``connections`` clients open a request and never finish its headers: beyond
    ``max_connections`` they are answered 503 at once, the others are closed (408) once
    ``header_timeout`` has passed, and the server answers throughout (503 while it is at its
    bound, 200 after)."""
    server = Service(
        tmp / "slow", model, header_timeout=header_timeout, max_connections=max_connections
    ).start()
    socks: list[socket.socket] = []
    try:
        t0 = time.monotonic()
        for _ in range(connections):
            socks.append(_slow_socket(server.port))
        time.sleep(0.5)
        during = httpx.get(f"{server.url}/healthz", timeout=10).status_code
        states = [_closed_or_answer(s) for s in socks]
        refused = sum(1 for s in states if s is not None and s.startswith(b"HTTP/1.1 503"))
        # a connection the start-up's health check closed may not be counted out yet
        beyond = max(0, connections - max_connections)
        assert beyond <= refused <= beyond + 2, (refused, connections)
        deadline = t0 + header_timeout + 10
        while time.monotonic() < deadline and any(s is None for s in states):
            time.sleep(0.2)  # a socket read to its end once reads b"" after: keep what it sent
            states = [
                _closed_or_answer(k) if s is None else s for k, s in zip(socks, states, strict=True)
            ]
        closed_after = time.monotonic() - t0
        still_open = sum(1 for s in states if s is None)
        timed_out = sum(1 for s in states if s is not None and s.startswith(b"HTTP/1.1 408"))
        assert still_open == 0, f"{still_open} of {connections} still open after {closed_after} s"
        assert timed_out + refused == connections, (timed_out, refused)
        after = httpx.get(f"{server.url}/healthz", timeout=10).status_code
        assert after == 200 and during in (200, 503), (during, after)
        return {
            "connections": connections,
            "max_connections": max_connections,
            "header_timeout_s": header_timeout,
            "refused_503_at_once": refused,
            "closed_408_after_timeout": timed_out,
            "all_closed_after_s": round(closed_after, 1),
            "healthz_while_held": during,
            "healthz_after": after,
        }
    finally:
        for sock in socks:
            sock.close()
        server.stop()


MODEL_CASES: dict[str, Callable[[Path, Path], Path]] = {
    "missing": lambda good, d: d / "missing.onnx",
    "empty": lambda good, d: (d / "empty.onnx", (d / "empty.onnx").write_bytes(b""))[0],
    "garbage": lambda good, d: (
        d / "garbage.onnx",
        (d / "garbage.onnx").write_bytes(os.urandom(4096)),
    )[0],
    "truncated": lambda good, d: (
        d / "cut.onnx",
        (d / "cut.onnx").write_bytes(good.read_bytes()[: good.stat().st_size // 2]),
    )[0],
    "directory": lambda good, d: d,
    "no-metadata": lambda good, d: _onnx_model(d / "nometa.onnx", with_metadata=False),
    "does-not-run": lambda good, d: _onnx_model(d / "norun.onnx", with_metadata=True),
}


def _onnx_model(path: Path, with_metadata: bool) -> Path:
    """A valid ONNX file that is not a PCS-Net: an Identity on an input named "x", with or
    without the n/m metadata (so that it loads and then fails its warm-up run)."""
    try:
        import onnx
        from onnx import TensorProto, helper
    except ImportError:  # the onnx package comes with the train extra
        return MODEL_CASES["garbage"](path, path.parent)
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 3])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "not-pcsnet", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if with_metadata:
        for key, value in (("n", "128"), ("m", "16")):
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
    onnx.save(model, path)
    return path


def bad_model(
    model: Path,
    tmp: Path,
    cases: list[str] | None = None,
    via: tuple[str, ...] = ("serve()", "pcsnet serve"),
) -> dict:
    out = {}
    folder = tmp / "models"
    folder.mkdir(parents=True, exist_ok=True)
    script = Path(sys.executable).with_name("pcsnet")  # the installed console script
    entry = [str(script)] if script.is_file() else [sys.executable, "-m", "pcsnet.cli"]
    commands = {
        "serve()": [sys.executable, "-c", "from service.main import serve; serve()"],
        "pcsnet serve": [*entry, "serve"],
    }
    for name in cases or list(MODEL_CASES):
        path = MODEL_CASES[name](model, folder)
        env = {**os.environ, "PCSNET_MODEL_PATH": str(path), "PCSNET_DATA_DIR": str(tmp / "bm")}
        for label in via:
            cmd = commands[label]
            env["PCSNET_PORT"] = str(free_port())
            t = time.perf_counter()
            done = subprocess.run(
                cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
            )
            seconds = time.perf_counter() - t
            lines = done.stderr.strip().splitlines()
            assert done.returncode == 2, (name, label, done.returncode, done.stderr[-2000:])
            assert len(lines) == 1 and "Traceback" not in done.stderr, (name, label, done.stderr)
            assert lines[0].startswith("pcsnet serve: error: "), lines
            out[f"{name} / {label}"] = {
                "exit": done.returncode,
                "stderr": lines[0],
                "seconds": round(seconds, 2),
            }
    return out


SCENARIOS = {
    "crash_in_job": crash_in_job,
    "kill_in_job": kill_in_job,
    "kill_in_write": kill_in_write,
    "kill_in_upload": kill_in_upload,
    "disk_full": disk_full,
    "disk_full_simulated": lambda model, tmp: disk_full(model, tmp, simulate=True),
    "bad_model": bad_model,
    "nearly_full_disk": nearly_full_disk,
    "disk_fills_during_job": disk_fills_during_job,
    "slow_headers": slow_headers,
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=None, help="default: shipped, else /tmp/mid.onnx")
    p.add_argument("--only", nargs="+", choices=sorted(SCENARIOS), default=None)
    p.add_argument("--json", type=Path, help="write the report here too")
    args = p.parse_args(argv)
    model = args.model or default_model()
    report: dict = {"model": str(model)}
    failed = 0
    for name in args.only or list(SCENARIOS):
        with tempfile.TemporaryDirectory(prefix=f"pcsnet-{name}-") as tmp:
            t = time.perf_counter()
            try:
                result = SCENARIOS[name](model, Path(tmp))
                report[name] = {"ok": True, "seconds": round(time.perf_counter() - t, 1), **result}
            except AssertionError as exc:
                failed += 1
                report[name] = {"ok": False, "problem": str(exc)[:2000]}
        print(f"{name}: {'ok' if report[name]['ok'] else 'FAILED'}", file=sys.stderr, flush=True)
    text = json.dumps(report, indent=1, default=str)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
