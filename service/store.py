"""Job records in SQLite, so that jobs outlive the process; their files live beside it under
``DATA_DIR/jobs/<id>/``: ``points.npy`` (the parsed input, until the job ends) and
``result.<fmt>``."""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.errors import StartError

JOB_ID = re.compile(r"^[0-9a-f]{32}$")
STATUSES = ("queued", "running", "done", "failed")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    status TEXT NOT NULL,
    stage TEXT NOT NULL,
    progress REAL NOT NULL,
    request TEXT NOT NULL,
    input_ext TEXT NOT NULL,
    read_seconds REAL NOT NULL,
    error_code TEXT,
    error_message TEXT,
    summary TEXT,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    finished_at REAL,
    expires_at REAL
);
CREATE INDEX IF NOT EXISTS jobs_expires ON jobs (expires_at);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status);
"""


def new_job_id() -> str:
    """A random UUID4 in hex (32 characters, matches JOB_ID)."""
    return uuid.uuid4().hex


@dataclass
class Job:
    """One row of the jobs table."""

    id: str
    status: str
    stage: str
    progress: float
    request: str
    input_ext: str
    read_seconds: float
    error_code: str | None
    error_message: str | None
    summary: str | None
    created_at: float
    updated_at: float
    finished_at: float | None
    expires_at: float | None

    def public(self) -> dict[str, Any]:
        """The JSON shape of GET /v1/jobs/{id}."""
        error = None
        if self.error_code is not None:
            error = {"code": self.error_code, "message": self.error_message}
        summary = json.loads(self.summary) if self.summary else None
        return {
            "id": self.id,
            "status": self.status,
            "progress": round(self.progress, 4),
            "stage": self.stage,
            "error": error,
            "result": None
            if self.status != "done"
            else {"url": f"/v1/jobs/{self.id}/result"} | (summary or {}),
            "request": json.loads(self.request),
            "created_at": _iso(self.created_at),
            "updated_at": _iso(self.updated_at),
            "expires_at": _iso(self.expires_at) if self.expires_at else None,
        }


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


class JobStore:
    """Thread-safe access to the jobs table (one connection, one lock; WAL journal)."""

    def __init__(self, path: Path) -> None:
        """Open (or create) the database; StartError when it cannot be used."""
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
            self._db.execute("SELECT id, status, request, summary FROM jobs LIMIT 1").fetchall()
        except sqlite3.DatabaseError as exc:  # not a database, malformed, unreadable, full
            if hasattr(self, "_db"):
                self._db.close()
            reason = " ".join(str(exc).split())[:120]
            raise StartError(
                f"job database {path.name} cannot be used ({reason}): move it away to start "
                "with an empty one (its jobs are then lost), or set PCSNET_DB_PATH"
            ) from None

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _exec(self, sql: str, args: tuple = ()) -> sqlite3.Cursor:
        with self._lock:
            return self._db.execute(sql, args)

    def create(self, job_id: str, request: str, input_ext: str, read_seconds: float) -> None:
        now = time.time()
        self._exec(
            "INSERT INTO jobs (id, status, stage, progress, request, input_ext, read_seconds,"
            " created_at, updated_at) VALUES (?, 'queued', 'queued', 0, ?, ?, ?, ?, ?)",
            (job_id, request, input_ext, read_seconds, now, now),
        )

    def get(self, job_id: str, now: float | None = None) -> Job | None:
        """The job, or None when unknown or expired (an expired job is as good as gone)."""
        rows = self._exec("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchall()
        if not rows:
            return None
        job = Job(**dict(rows[0]))
        if job.expires_at is not None and job.expires_at <= (now or time.time()):
            return None
        return job

    def start(self, job_id: str) -> bool:
        """queued → running; False when the job is gone (deleted meanwhile)."""
        cur = self._exec(
            "UPDATE jobs SET status = 'running', stage = 'starting', updated_at = ?"
            " WHERE id = ? AND status = 'queued'",
            (time.time(), job_id),
        )
        return cur.rowcount == 1

    def progress(self, job_id: str, stage: str, progress: float) -> None:
        self._exec(
            "UPDATE jobs SET stage = ?, progress = ?, updated_at = ? WHERE id = ?"
            " AND status = 'running'",
            (stage, progress, time.time(), job_id),
        )

    def finish(self, job_id: str, summary: dict[str, Any], ttl: float) -> None:
        now = time.time()
        self._exec(
            "UPDATE jobs SET status = 'done', stage = 'done', progress = 1, summary = ?,"
            " updated_at = ?, finished_at = ?, expires_at = ? WHERE id = ?",
            (json.dumps(summary), now, now, now + ttl, job_id),
        )

    def fail(self, job_id: str, code: str, message: str, ttl: float) -> None:
        now = time.time()
        self._exec(
            "UPDATE jobs SET status = 'failed', error_code = ?, error_message = ?,"
            " updated_at = ?, finished_at = ?, expires_at = ? WHERE id = ?",
            (code, message, now, now, now + ttl, job_id),
        )

    def requeue(self, job_id: str) -> None:
        self._exec(
            "UPDATE jobs SET status = 'queued', stage = 'queued', progress = 0, updated_at = ?"
            " WHERE id = ? AND status = 'running'",
            (time.time(), job_id),
        )

    def delete(self, job_id: str) -> bool:
        return self._exec("DELETE FROM jobs WHERE id = ?", (job_id,)).rowcount == 1

    def ids_with_status(self, status: str) -> list[str]:
        rows = self._exec(
            "SELECT id FROM jobs WHERE status = ? ORDER BY created_at", (status,)
        ).fetchall()
        return [r["id"] for r in rows]

    def all_ids(self) -> set[str]:
        return {r["id"] for r in self._exec("SELECT id FROM jobs").fetchall()}

    def pop_expired(self, now: float) -> list[str]:
        """Delete the rows of expired jobs; returns their ids (their files go next)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id FROM jobs WHERE expires_at IS NOT NULL AND expires_at <= ?", (now,)
            ).fetchall()
            ids = [r["id"] for r in rows]
            self._db.executemany("DELETE FROM jobs WHERE id = ?", [(i,) for i in ids])
        return ids
