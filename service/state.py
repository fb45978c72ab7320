"""What the app holds while it runs, built and torn down by the lifespan: the settings, the
job store, the worker pool, the job manager and the one Simplifier (the onnxruntime
sessions)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import shutil
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
from fastapi import FastAPI, Request

from pcsnet.errors import ModelError, PcsnetError
from pcsnet.runtime import PatchModel
from pcsnet.simplifier import Simplifier
from service.jobs import JobManager
from service.lock import lock_data_dir
from service.pool import WorkerPool
from service.settings import Settings
from service.store import JobStore

log = logging.getLogger("pcsnet.service")


@dataclass
class ServiceState:
    settings: Settings
    store: JobStore
    pool: WorkerPool
    jobs: JobManager
    simplifier: Simplifier
    # the uniform model, loaded by the lifespan before the app serves; a start-up without
    # it fails
    model: PatchModel | None = None

    @property
    def uploads(self):
        return self.settings.data_dir / "uploads"


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


def service_simplifier(settings: Settings) -> Simplifier:
    """The Simplifier of the configured models (nothing is loaded yet)."""
    return Simplifier(settings.model_path, settings.adaptive_model, settings.saliency_model)


def load_service_model(settings: Settings, simplifier: Simplifier) -> PatchModel:
    """Load the uniform model into ``simplifier`` and run one patch through it, so the first
    request does not pay for onnxruntime's allocations (and a model that cannot run is
    caught now)."""
    model = simplifier.model(settings.model_path)
    patch = np.random.default_rng(0).normal(size=(1, model.n, 3)).astype(np.float32)
    try:
        model.run(patch)
    except Exception as exc:  # onnxruntime raises its own untyped errors
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ModelError(f"model {model.path.name} does not run: {first}") from exc
    return model


@contextlib.asynccontextmanager
async def lifespan(
    app: FastAPI, settings: Settings, simplifier: Simplifier | None = None
) -> AsyncIterator[None]:
    try:  # before anything in the data dir is touched: it may be another server's
        lock_data_dir(settings.data_dir)
        store = JobStore(settings.database)
    except PcsnetError as exc:  # one clear line (uvicorn adds its own trace)
        log.error("cannot start", extra={"event": "start_error", "error": str(exc)})
        raise
    uploads = settings.data_dir / "uploads"
    shutil.rmtree(uploads, ignore_errors=True)  # synchronous uploads never outlive a process
    uploads.mkdir()
    pool = WorkerPool(settings.workers, settings.max_queue, settings.retry_after)
    simplifier = simplifier or service_simplifier(settings)
    jobs = JobManager(settings, store, pool, simplifier)
    state = ServiceState(settings, store, pool, jobs, simplifier)
    try:
        state.model = await asyncio.to_thread(load_service_model, settings, simplifier)
    except PcsnetError as exc:  # no model, no service: the start-up fails (serve() says why)
        log.error("model not loaded", extra={"event": "model_error", "error": str(exc)})
        store.close()
        raise
    log.info("model loaded", extra={"event": "model_loaded", "model": str(settings.model_path)})
    state.jobs.recover()
    state.jobs.sweep()
    app.state.service = state
    sweeper = asyncio.create_task(state.jobs.sweep_forever())
    recorder = asyncio.create_task(state.jobs.record_forever())
    try:
        yield
    finally:
        sweeper.cancel()
        recorder.cancel()
        await asyncio.to_thread(state.jobs.stop)
        store.close()
