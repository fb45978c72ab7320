"""The job machinery driven directly, without a server: JobStore (SQLite rows), WorkerPool
(bounded threads and places) and JobManager (submit, run, fail, delete, recover, stop).

Jobs run the real pipeline on a tiny torus with the service model; where a test needs a job
held mid-run, ``compute.run_points`` is replaced by a gate that keeps reporting progress (so
that deletion and shutdown can reach it) until the test opens it."""

from __future__ import annotations

import asyncio
import io
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from starlette.datastructures import UploadFile

from pcsnet.errors import ParameterError
from pcsnet.io import read_points
from service import compute, jobs
from service.compute import SimplifyRequest
from service.errors import ApiError, StartError
from service.jobs import INPUT, JobManager
from service.pool import WorkerPool
from service.settings import Settings
from service.store import JobStore, new_job_id

WAIT = 60.0  # seconds a job may take to reach a state


@pytest.fixture(scope="module")
def cloud_bytes(torus) -> bytes:
    """A 2000-point torus as .npy bytes."""
    buf = io.BytesIO()
    np.save(buf, torus(2000, seed=5))
    return buf.getvalue()


@pytest.fixture()
def make_manager(
    tmp_path: Path, service_model: Path
) -> Iterator[Callable[..., tuple[JobManager, JobStore]]]:
    """``make_manager(workers=1, max_queue=4, data_dir=tmp_path)``: a JobManager over a
    fresh store and pool; every one made is stopped at the end."""
    made: list[tuple[JobManager, JobStore]] = []

    def make(workers: int = 1, max_queue: int = 4, data_dir: Path | None = None):
        settings = Settings(
            model_path=service_model,
            data_dir=data_dir or tmp_path,
            workers=workers,
            max_queue=max_queue,
            threads=1,
            retry_after=3,
        )
        store = JobStore(settings.database)
        manager = JobManager(settings, store, WorkerPool(workers, max_queue, 3))
        made.append((manager, store))
        return manager, store

    yield make
    for manager, store in made:
        manager.stop()
        store.close()


class Gate:
    """Stands in for ``compute.run_points``: reports progress until opened, then runs the
    real thing; counts how many run at once."""

    def __init__(self) -> None:
        self.open = threading.Event()
        self.entered = threading.Semaphore(0)
        self.running = self.peak = self.calls = 0
        self._lock = threading.Lock()
        self._real = compute.run_points

    def __call__(self, points, req, settings, progress=None, timings=None, simplifier=None):
        with self._lock:
            self.running += 1
            self.calls += 1
            self.peak = max(self.peak, self.running)
        self.entered.release()
        try:
            while not self.open.wait(0.01):
                progress("infer", 0.5)  # where a deleted or stopping job is stopped
            return self._real(points, req, settings, progress, timings, simplifier)
        finally:
            with self._lock:
                self.running -= 1

    def wait_entered(self) -> None:
        assert self.entered.acquire(timeout=WAIT), "the job never started"


def submit(manager: JobManager, data: bytes, **fields) -> str:
    req = SimplifyRequest(**({"points": 200} | fields))
    upload = UploadFile(file=io.BytesIO(data), filename="cloud.npy")
    return asyncio.run(manager.create(upload, req)).id


def wait_status(manager: JobManager, job_id: str, *statuses: str):
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        job = manager.get(job_id)
        if job is not None and job.status in statuses:
            return job
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} is {manager.get(job_id)}, not {statuses}")


def wait_idle(manager: JobManager) -> None:
    deadline = time.monotonic() + WAIT
    while manager.pool.in_flight and time.monotonic() < deadline:
        time.sleep(0.02)
    assert manager.pool.in_flight == 0


# --- JobStore -------------------------------------------------------------------------------


def test_store_walks_a_job_through_its_states(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    job_id = new_job_id()
    store.create(job_id, SimplifyRequest(points=10).to_json(), "ply", 0.25)
    job = store.get(job_id)
    assert (job.status, job.stage, job.progress, job.read_seconds) == ("queued", "queued", 0, 0.25)
    store.progress(job_id, "infer", 0.5)  # only a running job moves
    assert store.get(job_id).progress == 0
    assert store.start(job_id) and not store.start(job_id)
    store.progress(job_id, "infer", 0.5)
    job = store.get(job_id)
    assert (job.status, job.stage, job.progress) == ("running", "infer", 0.5)
    assert store.ids_with_status("running") == [job_id] and store.ids_with_status("queued") == []
    store.requeue(job_id)
    assert (store.get(job_id).status, store.get(job_id).progress) == ("queued", 0)
    assert store.start(job_id)
    store.finish(job_id, {"points": 10}, ttl=100.0)
    job = store.get(job_id)
    public = job.public()
    assert public["status"] == "done" and public["progress"] == 1
    assert public["result"] == {"url": f"/v1/jobs/{job_id}/result", "points": 10}
    assert public["request"]["points"] == 10 and public["error"] is None
    # expired: gone for readers at once, its row removed by the sweep
    assert store.get(job_id, now=job.expires_at + 1) is None
    assert store.pop_expired(job.expires_at - 1) == []
    assert store.pop_expired(job.expires_at + 1) == [job_id]
    assert store.all_ids() == set()
    store.close()


def test_store_records_failures_and_deletes(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    a, b = new_job_id(), new_job_id()
    for job_id in (a, b):
        store.create(job_id, SimplifyRequest(points=10).to_json(), "npy", 0.0)
    store.fail(a, "bad_input", "no points", ttl=60.0)
    assert store.get(a).public()["error"] == {"code": "bad_input", "message": "no points"}
    assert store.delete(b) and not store.delete(b)
    assert not store.start(b)  # a deleted job is not started
    assert store.all_ids() == {a}
    store.close()
    # rows outlive the process
    again = JobStore(tmp_path / "jobs.sqlite3")
    assert again.get(a).status == "failed"
    again.close()


def test_store_refuses_a_file_that_is_not_a_database(tmp_path):
    path = tmp_path / "jobs.sqlite3"
    path.write_bytes(b"not a database" * 100)
    with pytest.raises(StartError, match="cannot be used"):
        JobStore(path)


# --- WorkerPool ------------------------------------------------------------------------------


def test_pool_refuses_beyond_workers_plus_queue_and_frees_places():
    pool = WorkerPool(workers=1, max_queue=1, retry_after=7)
    try:
        pool.reserve()
        pool.reserve()
        with pytest.raises(ApiError) as err:
            pool.reserve()
        assert err.value.status == 429 and err.value.headers == {"Retry-After": "7"}
        pool.reserve(force=True)  # recovered jobs are taken regardless
        assert pool.in_flight == 3
        for _ in range(3):
            pool.release()
        # a place is freed when its work ends, or when it is cancelled before it started
        gate = threading.Event()
        started = threading.Semaphore(0)
        running, peak, lock = [0], [0], threading.Lock()

        def work():
            with lock:
                running[0] += 1
                peak[0] = max(peak[0], running[0])
            started.release()
            gate.wait(WAIT)
            with lock:
                running[0] -= 1

        pool.reserve()
        first = pool.submit(work)
        pool.reserve()
        second = pool.submit(work)
        assert started.acquire(timeout=WAIT)
        with pytest.raises(ApiError):
            pool.reserve()
        assert second.cancel() and pool.in_flight == 1
        pool.reserve()
        third = pool.submit(work)
        gate.set()
        first.result(WAIT), third.result(WAIT)
        assert peak[0] == 1  # one worker: one at a time
        deadline = time.monotonic() + WAIT
        while pool.in_flight and time.monotonic() < deadline:
            time.sleep(0.01)
        assert pool.in_flight == 0
    finally:
        pool.shutdown()


# --- JobManager ------------------------------------------------------------------------------


def test_job_runs_from_queued_to_done(make_manager, cloud_bytes, monkeypatch):
    manager, store = make_manager()
    seen: list[tuple[str, float]] = []
    real_progress = store.progress
    monkeypatch.setattr(
        store, "progress", lambda i, s, p: (seen.append((s, p)), real_progress(i, s, p))
    )
    job_id = submit(manager, cloud_bytes, output="mesh", format="obj")
    job = wait_status(manager, job_id, "done", "failed")
    assert job.status == "done", job.error_message
    summary = json.loads(job.summary)
    assert summary["points"] == 200 and summary["faces"] > 0
    path = manager.result_path(job)
    assert path.name == "result.obj" and path.is_file()
    assert len(read_points(path).points) >= 200
    wait_idle(manager)  # the run has returned
    assert not (manager.job_dir(job_id) / INPUT).exists()  # the input goes once finished
    progress = [p for _, p in seen]
    assert progress == sorted(progress) and 0 <= progress[0] and progress[-1] <= 1
    stages = [s for s, _ in seen]
    assert stages[0] == "read" and "infer" in stages and stages[-1] == "write"


def test_failures_are_recorded_with_their_code(make_manager, cloud_bytes, monkeypatch):
    manager, _ = make_manager()

    def refuse(*args, **kwargs):
        raise ParameterError("the pipeline refused")

    monkeypatch.setattr(compute, "run_points", refuse)
    job = wait_status(manager, submit(manager, cloud_bytes), "done", "failed")
    assert (job.status, job.error_code) == ("failed", "bad_parameter")
    assert job.error_message == "the pipeline refused"
    wait_idle(manager)
    assert not (manager.job_dir(job.id) / INPUT).exists()

    def crash(*args, **kwargs):
        raise RuntimeError("index out of range in /srv/secret/path.py")

    monkeypatch.setattr(compute, "run_points", crash)
    job = wait_status(manager, submit(manager, cloud_bytes), "done", "failed")
    assert job.error_code == "internal" and job.error_message.startswith("internal error")
    assert "/srv/secret" not in job.error_message
    wait_idle(manager)


def test_bad_requests_are_refused_at_submit_and_leave_nothing(make_manager, cloud_bytes):
    manager, store = make_manager()
    with pytest.raises(ParameterError, match="fewer than"):
        submit(manager, cloud_bytes, points=5000)
    assert store.all_ids() == set() and list(manager.root.iterdir()) == []
    assert manager.pool.in_flight == 0


def test_delete_stops_a_running_job(make_manager, cloud_bytes, monkeypatch):
    manager, store = make_manager()
    gate = Gate()
    monkeypatch.setattr(compute, "run_points", gate)
    job_id = submit(manager, cloud_bytes)
    gate.wait_entered()
    assert manager.get(job_id).status == "running"
    assert manager.delete(job_id)
    assert manager.get(job_id) is None and not manager.job_dir(job_id).exists()
    wait_idle(manager)  # the run ended at its next progress report
    assert store.all_ids() == set() and not manager.delete(job_id)


def test_delete_cancels_a_queued_job(make_manager, cloud_bytes, monkeypatch):
    manager, _ = make_manager(workers=1)
    gate = Gate()
    monkeypatch.setattr(compute, "run_points", gate)
    first = submit(manager, cloud_bytes)
    gate.wait_entered()
    second = submit(manager, cloud_bytes)
    assert manager.get(second).status == "queued" and manager.pool.in_flight == 2
    assert manager.delete(second)
    assert manager.pool.in_flight == 1  # its place is free at once
    gate.open.set()
    assert wait_status(manager, first, "done", "failed").status == "done"
    wait_idle(manager)
    assert gate.calls == 1 and manager.get(second) is None


def test_workers_and_queue_bound_the_jobs(make_manager, cloud_bytes, monkeypatch):
    manager, store = make_manager(workers=2, max_queue=1)
    gate = Gate()
    monkeypatch.setattr(compute, "run_points", gate)
    ids = [submit(manager, cloud_bytes) for _ in range(3)]
    gate.wait_entered()
    gate.wait_entered()
    with pytest.raises(ApiError) as err:
        submit(manager, cloud_bytes)
    assert err.value.status == 429 and err.value.headers == {"Retry-After": "3"}
    assert store.all_ids() == set(ids) and len(list(manager.root.iterdir())) == 3
    assert sorted(manager.get(i).status for i in ids) == ["queued", "running", "running"]
    gate.open.set()
    for job_id in ids:
        assert wait_status(manager, job_id, "done", "failed").status == "done"
    assert gate.peak == 2 and gate.calls == 3


def _stored_job(manager: JobManager, store: JobStore, points: np.ndarray | None) -> str:
    """A row and folder as a submit leaves them (``points`` None: the input is lost)."""
    job_id = new_job_id()
    folder = manager.job_dir(job_id)
    folder.mkdir(parents=True)
    if points is not None:
        jobs._save_points(folder / INPUT, points)
    store.create(job_id, SimplifyRequest(points=200).to_json(), "npy", 0.1)
    return job_id


def test_restart_fails_running_jobs_and_runs_queued_ones(
    make_manager, torus, tmp_path, monkeypatch
):
    data = tmp_path / "data"
    before, store = make_manager(data_dir=data)
    pts = torus(2000, seed=6)
    running = _stored_job(before, store, pts)
    assert store.start(running)
    (before.job_dir(running) / "result.ply.part").write_bytes(b"half")
    queued = _stored_job(before, store, pts)
    lost = _stored_job(before, store, None)
    (before.root / ("a" * 32)).mkdir()  # a folder without a row: an upload cut off
    (before.root / ("b" * 32)).mkdir()
    (before.root / ("b" * 32) / "result.ply").write_bytes(b"ply")  # kept for an operator
    store.close()

    after, store = make_manager(data_dir=data)
    after.recover()
    job = after.get(running)
    assert (job.status, job.error_code) == ("failed", "interrupted")
    assert not after.job_dir(running).exists()
    job = after.get(lost)
    assert (job.status, job.error_code) == ("failed", "interrupted")
    assert "lost" in job.error_message
    assert wait_status(after, queued, "done", "failed").status == "done"
    assert after.result_path(after.get(queued)).is_file()
    assert not (after.root / ("a" * 32)).exists() and (after.root / ("b" * 32)).exists()
    wait_idle(after)


def test_stop_puts_a_running_job_back_in_the_queue(make_manager, cloud_bytes, monkeypatch):
    manager, store = make_manager()
    gate = Gate()
    monkeypatch.setattr(compute, "run_points", gate)
    job_id = submit(manager, cloud_bytes)
    gate.wait_entered()
    manager.stop()  # returns once the running job has stopped at a progress report
    job = store.get(job_id)
    assert (job.status, job.progress) == ("queued", 0)
    assert (manager.job_dir(job_id) / INPUT).is_file()
    monkeypatch.undo()
    again = JobManager(manager.settings, store, WorkerPool(1, 4, 3))  # the next start
    again.recover()
    assert wait_status(again, job_id, "done", "failed").status == "done"
    again.stop()
