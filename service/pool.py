"""A bounded worker pool: ``workers`` threads run simplifications (numpy, scipy and
onnxruntime release the GIL), at most ``max_queue`` more wait; beyond that a request is
refused at once with 429 and Retry-After instead of piling up."""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from service.errors import ApiError


class WorkerPool:
    """``reserve()`` a place (or 429), then ``submit()`` the work in it; the place is freed
    when the work ends or is cancelled before it started."""

    def __init__(self, workers: int, max_queue: int, retry_after: int) -> None:
        self.workers, self.capacity, self.retry_after = workers, workers + max_queue, retry_after
        self._executor = ThreadPoolExecutor(workers, thread_name_prefix="pcsnet-worker")
        # parsing uploads of accepted jobs: off the event loop, not behind the queue
        self._prepare = ThreadPoolExecutor(workers, thread_name_prefix="pcsnet-prepare")
        self._lock = threading.Lock()
        self._reserved = 0

    @property
    def in_flight(self) -> int:
        """Requests running or waiting."""
        return self._reserved

    def reserve(self, *, force: bool = False) -> None:
        """Take a place, or raise a 429 ApiError when all ``workers + max_queue`` are taken
        (``force``: take one regardless, for jobs recovered at start-up)."""
        with self._lock:
            if self._reserved >= self.capacity and not force:
                raise ApiError(
                    429,
                    "queue_full",
                    f"the server is busy ({self._reserved} requests in progress); retry later",
                    {"Retry-After": str(self.retry_after)},
                )
            self._reserved += 1

    def release(self) -> None:
        with self._lock:
            self._reserved -= 1

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Run ``fn(*args)`` in a reserved place (reserve first)."""
        try:
            future = self._executor.submit(fn, *args)
        except BaseException:
            self.release()
            raise
        future.add_done_callback(lambda _: self.release())
        return future

    def prepare(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Run ``fn(*args)`` (an upload's parse) in the bounded preparation threads, within a
        place already reserved."""
        return self._prepare.submit(fn, *args)

    def shutdown(self) -> None:
        """Drop work that has not started; wait for the running work."""
        self._prepare.shutdown(wait=True, cancel_futures=True)
        self._executor.shutdown(wait=True, cancel_futures=True)
