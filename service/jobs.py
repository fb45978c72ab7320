"""Asynchronous jobs: accept (input stored, row written, work queued), run in the worker
pool with stage/progress written to the store, delete, recover after a restart, expire."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import shutil
import threading
import time
from concurrent.futures import Future
from pathlib import Path

import numpy as np
from fastapi import UploadFile

from pcsnet.errors import PcsnetError
from pcsnet.options import overall_progress
from pcsnet.simplifier import Simplifier
from service import compute
from service.compute import SimplifyRequest
from service.errors import is_disk_full
from service.pool import WorkerPool
from service.redact import public_reason, redact_paths
from service.settings import Settings
from service.store import JOB_ID, Job, JobStore, new_job_id
from service.uploads import point_extension, save_upload

log = logging.getLogger("pcsnet.service")

INPUT = "points.npy"  # the parsed upload, kept until the job ends
INTERRUPTED = "the server stopped while this job was running; submit it again"
DISK_FULL_JOB = "the server ran out of disk space while running this job; submit it again later"
RETRY_SECONDS = 1.0  # how often a job failure the full disk kept out of the store is retried


class _Writer:
    """A file seen by numpy as a plain stream: ``np.save`` then writes through ``write``, whose
    short write raises ENOSPC, instead of ``ndarray.tofile``, whose short write raises an
    OSError without an errno."""

    def __init__(self, fh) -> None:
        self.write = fh.write


def _save_points(path: Path, points: np.ndarray) -> None:
    """``points : (N, 3) float64`` to .npy (no pickle), atomically and durably."""
    tmp = path.with_name(f".{path.name}.part")
    try:
        with tmp.open("wb") as fh:
            array = np.ascontiguousarray(points, dtype=np.float64)
            np.save(_Writer(fh), array, allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


class _Cancelled(Exception):
    """The job was deleted while it ran."""


class _Stopping(Exception):
    """The server is shutting down; the job goes back to the queue."""


class JobManager:
    """Owns ``DATA_DIR/jobs/`` and the job rows; work runs in the shared WorkerPool, on
    ``simplifier``'s sessions (None: the process's)."""

    def __init__(
        self,
        settings: Settings,
        store: JobStore,
        pool: WorkerPool,
        simplifier: Simplifier | None = None,
    ) -> None:
        self.settings, self.store, self.pool = settings, store, pool
        self.simplifier = simplifier
        self.root = settings.data_dir / "jobs"
        self.root.mkdir(parents=True, exist_ok=True)
        self._futures: dict[str, Future] = {}
        self._cancelled: set[str] = set()
        self._stopping = threading.Event()
        # job id → (code, message) of a failure the store could not record (disk full);
        # shown by get() at once, written by record_unrecorded() once there is room
        self._unrecorded: dict[str, tuple[str, str]] = {}

    def job_dir(self, job_id: str) -> Path:
        if not JOB_ID.match(job_id):  # ids reach here validated; this guards the path anyway
            raise ValueError(f"not a job id: {job_id!r}")
        return self.root / job_id

    def result_path(self, job: Job) -> Path:
        return self.job_dir(job.id) / f"result.{SimplifyRequest.from_json(job.request).format}"

    def get(self, job_id: str) -> Job | None:
        """The job as a client sees it: its row, or ``failed`` when it failed and the full
        disk has kept that out of the row so far."""
        job = self.store.get(job_id)
        failure = self._unrecorded.get(job_id)
        if job is None or failure is None or job.status in ("done", "failed"):
            return job
        return dataclasses.replace(
            job, status="failed", error_code=failure[0], error_message=failure[1]
        )

    # ------------------------------------------------------------------ requests

    async def create(self, upload: UploadFile, req: SimplifyRequest) -> Job:
        """Store and parse the upload, then queue the job. Everything a client can get wrong
        is answered now (415, 413, 400, 422, or 429 when full), not as a failed job later."""
        ext = point_extension(upload.filename)
        req.params(self.settings)  # parameter errors before the upload is stored
        self.pool.reserve()
        job_id = new_job_id()
        folder = self.job_dir(job_id)
        try:
            folder.mkdir()
            raw = folder / f"upload{ext}"
            await save_upload(upload, raw, self.settings.max_upload_bytes)
            parse = self.pool.prepare(compute.read_upload, raw, self.settings)
            points, read_s = await asyncio.wrap_future(parse)
            await asyncio.wrap_future(
                self.pool.prepare(compute.check_points, points, req, self.settings)
            )
            await asyncio.wrap_future(self.pool.prepare(_save_points, folder / INPUT, points))
            raw.unlink()
            self.store.create(job_id, req.to_json(), ext.lstrip("."), read_s)
        except BaseException:
            self.pool.release()
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self._submit(job_id)
        log.info("job queued", extra={"event": "job_queued", "job_id": job_id})
        return self.get(job_id)

    def delete(self, job_id: str) -> bool:
        """Forget a job in any state; a running one stops at its next progress report."""
        if self.store.get(job_id) is None or not self.store.delete(job_id):
            return False
        self._unrecorded.pop(job_id, None)
        self._cancelled.add(job_id)
        future = self._futures.get(job_id)
        if future is not None and future.cancel():
            self._cancelled.discard(job_id)
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
        log.info("job deleted", extra={"event": "job_deleted", "job_id": job_id})
        return True

    # ------------------------------------------------------------------ work

    def _submit(self, job_id: str) -> None:
        future = self.pool.submit(self._run, job_id)
        self._futures[job_id] = future
        future.add_done_callback(lambda _: self._futures.pop(job_id, None))

    def _fail(self, job_id: str, code: str, message: str) -> None:
        """Record a failure; on a full disk keep it for record_unrecorded() to write later
        (a job whose failure cannot be written must not read ``running`` forever)."""
        try:
            self.store.fail(job_id, code, message, self.settings.job_ttl)
        except Exception as exc:
            if not is_disk_full(exc):
                raise
            self._unrecorded[job_id] = (code, message)
            extra = {"event": "job_failed", "job_id": job_id, "error": "disk full"}
            log.error(
                "job failure not recorded yet: disk full; retried until there is room", extra=extra
            )

    def record_unrecorded(self) -> int:
        """Write the failures that a full disk kept out of the store; returns how many are
        still waiting."""
        for job_id, (code, message) in list(self._unrecorded.items()):
            try:
                self.store.fail(job_id, code, message, self.settings.job_ttl)
            except Exception as exc:
                if not is_disk_full(exc):
                    raise
                break  # still full: the next round tries again
            self._unrecorded.pop(job_id, None)
            log.info("job failure recorded", extra={"event": "job_failed", "job_id": job_id})
        return len(self._unrecorded)

    async def record_forever(self) -> None:
        while True:
            await asyncio.sleep(RETRY_SECONDS)
            if not self._unrecorded:
                continue
            try:
                await asyncio.to_thread(self.record_unrecorded)
            except Exception:  # a failed round must not end the loop; the next one retries
                log.exception("recording job failures failed", extra={"event": "error"})

    def _run(self, job_id: str) -> None:
        """Worker thread: one job from queued to done or failed."""
        try:
            started = self.store.start(job_id)
        except Exception as exc:
            if not is_disk_full(exc):
                raise
            log.error("disk full", extra={"event": "job_failed", "job_id": job_id})
            self._fail(job_id, "insufficient_storage", DISK_FULL_JOB)
            return
        if not started:
            self._cancelled.discard(job_id)
            return
        job = self.store.get(job_id)
        if job is None:
            return
        folder = self.job_dir(job_id)
        try:
            req = SimplifyRequest.from_json(job.request)
            report = self._reporter(job_id, req.method, req.mode)
            report("read", 0.0)
            t = time.perf_counter()
            points = np.load(folder / INPUT, allow_pickle=False)
            timings = {"read": job.read_seconds, "load": time.perf_counter() - t}
            outcome = compute.run_points(
                points, req, self.settings, report, timings, self.simplifier
            )
            report("write", 0.0)
            compute.write(outcome, req, self.result_path(job))
            summary = outcome.summary()
            self.store.finish(job_id, summary, self.settings.job_ttl)
            log.info("job done", extra={"event": "job_done", "job_id": job_id, **summary})
        except _Cancelled:
            return
        except _Stopping:
            with contextlib.suppress(Exception):  # a row left running is interrupted at start
                self.store.requeue(job_id)
            return
        except PcsnetError as exc:
            self._fail(job_id, exc.code, redact_paths(str(exc)))
            extra = {"event": "job_failed", "job_id": job_id, "error": str(exc)}
            log.info("job failed", extra=extra)
        except Exception as exc:  # a bug: keep the trace in the log, a short reason in the job
            if job_id in self._cancelled:  # deleted meanwhile: its folder vanished under us
                return
            if is_disk_full(exc):  # not a bug, and the server's paths stay out of the reason
                log.error("disk full", extra={"event": "job_failed", "job_id": job_id})
                code, message = "insufficient_storage", DISK_FULL_JOB
            else:
                log.exception("job crashed", extra={"event": "job_failed", "job_id": job_id})
                code, message = "internal", f"internal error: {public_reason(exc)}"
            self._fail(job_id, code, message)
        finally:
            self._cancelled.discard(job_id)
        with contextlib.suppress(OSError):  # the input is no longer needed once finished
            os.unlink(folder / INPUT)

    def _reporter(self, job_id: str, method: str, mode: str):
        """The pipeline's progress callback: overall progress in [0, 1] (the stages and
        weights of pcsnet.options.STAGES; the pipeline's "done" is the start of "write"),
        written when the stage changes or the progress moved by a percent; aborts a deleted
        job."""
        last = {"stage": "", "progress": -1.0}

        def report(stage: str, fraction: float) -> None:
            if job_id in self._cancelled:
                raise _Cancelled
            if self._stopping.is_set():
                raise _Stopping
            at = overall_progress(method, mode, stage, fraction)
            stage = "write" if stage == "done" else stage
            overall = last["progress"] if at is None else max(last["progress"], at)
            if stage != last["stage"] or overall - last["progress"] >= 0.01:
                self.store.progress(job_id, stage, overall)
                last.update(stage=stage, progress=overall)

        return report

    # ------------------------------------------------------------------ lifecycle

    def recover(self) -> None:
        """At start-up: jobs that were running are failed with a reason (a job that brought
        the process down must not run again) and their files removed, queued ones are queued
        again, folders without a row are removed."""
        ttl = self.settings.job_ttl
        for job_id in self.store.ids_with_status("running"):
            self.store.fail(job_id, "interrupted", INTERRUPTED, ttl)
            # its input, and any temporary file of a result that was being written
            shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
            log.warning("job interrupted", extra={"event": "job_failed", "job_id": job_id})
        for job_id in self.store.ids_with_status("queued"):
            job = self.store.get(job_id)
            if job is None or not (self.job_dir(job_id) / INPUT).is_file():
                self.store.fail(job_id, "interrupted", "the job's input was lost", ttl)
                continue
            self.pool.reserve(force=True)
            self._submit(job_id)
            log.info("job requeued", extra={"event": "job_requeued", "job_id": job_id})
        self._unknown_folders(self.store.all_ids())

    def _unknown_folders(self, known: set[str]) -> None:
        """Job folders without a row: one with a result is kept (the database may be new or
        emptied; the result is not served, an operator decides), one without (an upload cut
        off by a stop, an input whose row is gone) is removed; both are logged."""
        kept, removed = [], []
        for entry in sorted(self.root.iterdir()):
            if entry.name in known:
                continue
            if entry.is_dir() and any(p.name.startswith("result.") for p in entry.iterdir()):
                kept.append(entry.name)
                continue
            removed.append(entry.name)
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    entry.unlink()
        database = self.settings.database.name
        if kept:
            log.warning(
                f"kept {len(kept)} job folders with results that the job database "
                f"{database} does not know (a new or emptied database?); they are not served "
                "or expired: move them back with their database, or delete them",
                extra={"event": "job_folder_unknown", "count": len(kept), "job_ids": kept},
            )
        if removed:
            log.warning(
                f"removed {len(removed)} job folders without a result that the job database "
                f"{database} does not know (uploads cut off by a stop, or inputs of jobs the "
                "database lost)",
                extra={"event": "job_folder_removed", "count": len(removed), "job_ids": removed},
            )

    def sweep(self, now: float | None = None) -> int:
        """Delete expired jobs (rows, then files); returns how many."""
        ids = self.store.pop_expired(time.time() if now is None else now)
        for job_id in ids:
            shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
        if ids:
            log.info("jobs expired", extra={"event": "jobs_expired", "count": len(ids)})
        return len(ids)

    async def sweep_forever(self) -> None:
        while True:
            await asyncio.sleep(self.settings.cleanup_interval)
            try:
                await asyncio.to_thread(self.sweep)
            except Exception:  # a failed sweep must not end the loop; the next one retries
                log.exception("sweep failed", extra={"event": "error"})

    def stop(self) -> None:
        """Shutdown: waiting jobs stay queued, running ones go back to the queue at their
        next progress report; both run after the next start."""
        self._stopping.set()
        self.pool.shutdown()
