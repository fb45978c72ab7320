"""``pcsnet-client``: simplify many clouds against a running pcsnet service.

    pcsnet-client [--server URL] simplify INPUT... -o OUT_DIR [--points N | --ratio R]
                  [--mesh ply|obj] [--format ply|xyz|pcd|las|laz] [--attributes keep|drop]
                  [--project auto|jet|none] [--relax N] [--[no-]rim-hold] [--support-hold R]
                  [--[no-]refit] [--relax-step S]
                  [--fit-average auto|on|off] [--data-filter auto|on|off]
                  [--wedge on|off] [--rim-pull on|off] [--manifold on|off]
                  [--smooth-input on|off]
                  [--concurrency C] [--force]

INPUT may be files, directories (their point-cloud files) and glob patterns. Each file is
submitted as a job (POST /v1/jobs), polled and downloaded. Outputs are named
``<stem>-<first 8 hex of the input's SHA-256>.simplified.<fmt>`` (and ``.mesh.<fmt>`` with
``--mesh``, which writes the points too), so inputs of the same name from different
folders never share an output. Beside each points output, ``<output>.json`` records the
input's SHA-256, the request's parameters and the outputs' sizes: a rerun skips a file only
when that record matches (same content, same parameters, outputs intact), so a second run
resumes an interrupted one and a run with other parameters recomputes; ``--force``
recomputes everything. 429/503 answers and connection errors are retried with exponential
backoff (honouring Retry-After), one stderr line per retry. The exit code is 0 when every
file is done or skipped, 1 when any failed (each named with a one-line reason), 2 for usage
errors. ``--local`` runs the same pipeline in this process instead of on a server.

Only httpx and tqdm are needed to talk to a server; ``--local`` imports the core pipeline.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import hashlib
import json
import os
import random
import secrets
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from pcsnet.options import SUPPORT_HOLD, add_saliency_argument, add_stage_arguments

DEFAULT_SERVER = "http://127.0.0.1:8000"
# what pcsnet.io reads (kept here so that the client needs neither numpy nor the core)
POINT_FORMATS = (
    ".ply", ".xyz", ".txt", ".pts", ".csv", ".obj", ".off", ".pcd", ".npy", ".las", ".laz",
)  # fmt: skip
RETRY_STATUSES = (429, 502, 503, 504)
CHECK_RETRIES = 2  # connection retries of the start-up health check (about 1 s of waiting)
RECORD_VERSION = 1


def _stderr_line(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class ClientError(Exception):
    """A file could not be simplified; the message is one readable line."""

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class Options:
    """What to ask the server for (the form fields of POST /v1/jobs)."""

    points: int | None = None
    ratio: float | None = None
    mode: str = "uniform"
    saliency: str = "geometric"  # adaptive mode's ŝ; sent only when not the default
    method: str = "pcsnet"
    mesh: str | None = None  # "ply" | "obj": write a mesh as well as the points
    points_format: str = "ply"
    seed: int = 0
    attributes: str = "keep"
    # the classical stages after the network; sent only when not the server's defaults, so
    # the records of runs made with the defaults still match
    project: str = "auto"
    relax: int = 30
    rim_hold: bool = True
    support_hold: float = SUPPORT_HOLD
    refit: bool = True
    relax_step: float = 0.0
    fit_average: str = "auto"
    data_filter: str = "auto"
    wedge: str = "off"
    rim_pull: str = "off"
    manifold: str = "on"
    smooth_input: str = "off"

    @property
    def format(self) -> str:
        return self.points_format

    def form(self, output: str = "points") -> dict[str, str]:
        """The form fields of the job for ``output`` ("points", or "mesh" in self.mesh)."""
        data = {
            "mode": self.mode,
            "method": self.method,
            "output": output,
            "format": self.mesh if output == "mesh" else self.points_format,
            "seed": str(self.seed),
            "attributes": self.attributes,
        }
        if self.points is not None:
            data["points"] = str(self.points)
        else:
            data["ratio"] = repr(self.ratio)
        if self.saliency != "geometric":
            data["saliency"] = self.saliency
        if self.project != "auto":
            data["project"] = self.project
        if self.relax != 30:
            data["relax"] = str(self.relax)
        if not self.rim_hold:
            data["rim_hold"] = "false"
        if self.support_hold != SUPPORT_HOLD:
            data["support_hold"] = repr(self.support_hold)
        if not self.refit:
            data["refit"] = "false"
        if self.relax_step:
            data["relax_step"] = repr(self.relax_step)
        if self.fit_average != "auto":
            data["fit_average"] = self.fit_average
        if self.data_filter != "auto":
            data["data_filter"] = self.data_filter
        if self.wedge != "off":
            data["wedge"] = self.wedge
        if self.rim_pull != "off":
            data["rim_pull"] = self.rim_pull
        if self.manifold != "on":
            data["manifold"] = self.manifold
        if self.smooth_input != "off":
            data["smooth_input"] = self.smooth_input
        return data

    def key(self) -> dict[str, Any]:
        """Everything that decides the outputs' content, as recorded beside them."""
        return {**self.form(), "mesh": self.mesh}


@dataclass
class Task:
    """One input file and what became of it."""

    source: Path
    output: Path
    status: str = "pending"  # pending | done | skipped | failed
    error: str | None = None
    points: int | None = None
    faces: int | None = None
    seconds: float | None = None
    mesh_output: Path | None = None  # with --mesh
    digest: str | None = None  # SHA-256 of the input's content

    @property
    def record(self) -> Path:
        """Where the input's hash and the request's parameters are recorded."""
        return self.output.with_name(self.output.name + ".json")

    def outputs(self) -> list[Path]:
        return [self.output, *([self.mesh_output] if self.mesh_output else [])]


@dataclass
class Backoff:
    """Exponential backoff with full jitter; a server's Retry-After wins when given."""

    retries: int = 6
    base: float = 0.5
    cap: float = 30.0
    sleep: Callable[[float], None] = time.sleep

    def delay(self, attempt: int, retry_after: str | None = None) -> float:
        """Seconds to wait before attempt ``attempt + 1``."""
        delay = self.base * 2**attempt * random.uniform(0.5, 1.0)
        if retry_after is not None:
            with contextlib.suppress(ValueError):
                delay = float(retry_after)
        return min(self.cap, max(0.0, delay))

    def wait(self, attempt: int, retry_after: str | None = None) -> None:
        self.sleep(self.delay(attempt, retry_after))


def _reason(response: httpx.Response) -> tuple[str, str | None]:
    """One line from an error response: the service's {"error": {code, message}} or text."""
    try:
        err = response.json()["error"]
        return f"HTTP {response.status_code} {err['code']}: {err['message']}", err["code"]
    except (ValueError, KeyError, TypeError):
        text = " ".join(response.text.split())[:200]
        return f"HTTP {response.status_code}: {text or response.reason_phrase}", None


class ServiceClient:
    """The job protocol of the service over one shared (thread-safe) httpx.Client."""

    def __init__(
        self,
        server: str,
        *,
        api_key: str | None = None,
        backoff: Backoff | None = None,
        timeout: float = 60.0,
        poll: float = 0.25,
        transport: httpx.BaseTransport | None = None,
        notify: Callable[[str], None] | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.server = server.rstrip("/")
        self.backoff = backoff or Backoff()
        self.poll = poll
        self.notify = notify or _stderr_line
        self.http = httpx.Client(
            base_url=self.server,
            headers=headers,
            timeout=httpx.Timeout(timeout, connect=min(timeout, 10.0)),
            transport=transport,
        )

    def close(self) -> None:
        self.http.close()

    def _retry(self, attempt: int, nth: str, reason: str, retry_after: str | None = None) -> None:
        """Wait before attempt ``attempt + 1`` (the ``nth`` retry, e.g. "2/6"), saying so."""
        delay = self.backoff.delay(attempt, retry_after)
        self.notify(f"pcsnet-client: retry {nth} in {delay:.1f} s: {reason}")
        self.backoff.sleep(delay)

    def request(
        self, method: str, path: str, *, connect_retries: int | None = None, **kwargs: Any
    ) -> httpx.Response:
        """Send with retries (one line each) on 429/502/503/504 answers (the backoff's count)
        and on transport errors (``connect_retries``, default the same count); any other
        error status raises ClientError. ``files`` may be a callable, re-invoked for every
        attempt."""
        files = kwargs.pop("files", None)
        busy_left = self.backoff.retries
        connect = self.backoff.retries if connect_retries is None else connect_retries
        connect_left, attempt = connect, 0
        while True:
            try:
                with contextlib.ExitStack() as stack:
                    sent = files(stack) if callable(files) else files
                    response = self.http.request(method, path, files=sent, **kwargs)
            except httpx.TransportError as exc:
                reason = f"cannot reach {self.server}: {_transport_reason(exc)}"
                if connect_left == 0:
                    raise ClientError(reason) from exc
                connect_left -= 1
                self._retry(attempt, f"{connect - connect_left}/{connect}", reason)
                attempt += 1
                continue
            if response.status_code in RETRY_STATUSES and busy_left > 0:
                reason, code = _reason(response)
                if code != "model_unavailable":  # a missing model does not come back by waiting
                    busy_left -= 1
                    nth = f"{self.backoff.retries - busy_left}/{self.backoff.retries}"
                    self._retry(attempt, nth, reason, response.headers.get("retry-after"))
                    attempt += 1
                    continue
            if response.is_error:
                reason, code = _reason(response)
                raise ClientError(reason, code=code)
            return response

    def submit(self, source: Path, options: Options, output: str = "points") -> str:
        def files(stack: contextlib.ExitStack) -> dict[str, Any]:
            fh = stack.enter_context(source.open("rb"))
            return {"file": (source.name, fh, "application/octet-stream")}

        form = options.form(output)
        return self.request("POST", "/v1/jobs", files=files, data=form).json()["id"]

    def wait(self, job_id: str, on_progress: Callable[[dict], None]) -> dict:
        """Poll until the job is done (returns its record) or failed (raises ClientError)."""
        delay = self.poll
        while True:
            job = self.request("GET", f"/v1/jobs/{job_id}").json()
            on_progress(job)
            if job["status"] == "done":
                return job
            if job["status"] == "failed":
                err = job.get("error") or {}
                raise ClientError(err.get("message") or "job failed", code=err.get("code"))
            time.sleep(delay)
            delay = min(2.0, delay * 1.25)

    def download(self, job_id: str, dest: Path) -> httpx.Headers:
        """Stream the result to ``dest`` atomically (a hidden sibling renamed when complete)."""
        for attempt in range(self.backoff.retries + 1):
            tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(6)}.part")
            try:
                with self.http.stream("GET", f"/v1/jobs/{job_id}/result") as response:
                    if response.status_code in RETRY_STATUSES and attempt < self.backoff.retries:
                        reason = f"download: HTTP {response.status_code}"
                        retry_after = response.headers.get("retry-after")
                        nth = f"{attempt + 1}/{self.backoff.retries}"
                        self._retry(attempt, nth, reason, retry_after)
                        continue
                    if response.is_error:
                        response.read()
                        raise ClientError(_reason(response)[0])
                    with tmp.open("wb") as fh:
                        for chunk in response.iter_bytes(1 << 20):
                            fh.write(chunk)
                os.replace(tmp, dest)
                return response.headers
            except httpx.TransportError as exc:
                if attempt == self.backoff.retries:
                    raise ClientError(f"download failed: {_transport_reason(exc)}") from exc
                nth = f"{attempt + 1}/{self.backoff.retries}"
                self._retry(attempt, nth, f"download: {_transport_reason(exc)}")
            finally:
                with contextlib.suppress(OSError):
                    tmp.unlink()
        raise ClientError("download failed: the server stayed busy")

    def check(self, method: str) -> None:
        """Fail early, in one line, when the server cannot be reached or cannot serve."""
        try:  # a server that is down says so in a few seconds; a busy or starting one waits
            connect = min(self.backoff.retries, CHECK_RETRIES)
            self.request("GET", "/healthz", connect_retries=connect)
        except ClientError as exc:
            if exc.code == "model_unavailable" and method != "pcsnet":
                return  # baselines do not need the network
            raise ClientError(f"server {self.server} is not ready: {exc}") from exc

    def delete(self, job_id: str) -> None:
        with contextlib.suppress(ClientError):
            self.request("DELETE", f"/v1/jobs/{job_id}")


def _transport_reason(exc: httpx.TransportError) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ---------------------------------------------------------------------------- planning


def expand_inputs(args: list[str]) -> tuple[list[Path], list[str]]:
    """Files named, the point-cloud files of directories named, and glob matches (sorted,
    deduplicated); plus one line per argument that matched nothing."""
    files: list[Path] = []
    problems: list[str] = []
    for arg in args:
        path = Path(arg)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and _is_cloud(p))
        elif path.is_file():
            found = [path]
        elif glob.has_magic(arg):
            found = sorted(Path(p) for p in glob.glob(arg, recursive=True) if Path(p).is_file())
            found = [p for p in found if _is_cloud(p)]
        else:
            problems.append(f"{arg}: no such file or directory")
            continue
        if not found:
            problems.append(f"{arg}: no point-cloud files found")
        files.extend(found)
    unique: dict[Path, None] = {}
    for f in files:
        unique.setdefault(f.resolve(), None)
    return list(unique), problems


def _is_cloud(path: Path) -> bool:
    return path.suffix.lower() in POINT_FORMATS and not path.name.startswith(".")


def file_digest(path: Path) -> str:
    """SHA-256 of a file's content (hex), read in 1 MiB chunks."""
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def plan(files: list[Path], out_dir: Path, options: Options) -> list[Task]:
    """Output paths per input: ``<stem>-<hash8>.simplified.<fmt>`` (plus
    ``<stem>-<hash8>.mesh.<fmt>`` with a mesh), where hash8 is the start of the input's
    SHA-256: inputs of one name in different folders never meet, and a rerun finds its
    outputs again. Inputs of identical content get ``-2``, ``-3``... in input order. An
    input that cannot be read is a failed task."""
    taken: set[str] = set()
    tasks = []
    for src in files:
        try:
            digest = file_digest(src)
        except OSError as exc:
            task = Task(src, out_dir / f"{src.stem}.simplified.{options.format}", "failed")
            task.error = f"cannot read: {exc.strerror or exc}"
            tasks.append(task)
            continue
        base, n = f"{src.stem}-{digest[:8]}", 1
        while base in taken:
            n += 1
            base = f"{src.stem}-{digest[:8]}-{n}"
        taken.add(base)
        task = Task(src, out_dir / f"{base}.simplified.{options.format}", digest=digest)
        if options.mesh:
            task.mesh_output = out_dir / f"{base}.mesh.{options.mesh}"
        tasks.append(task)
    return tasks


def is_current(task: Task, options: Options) -> bool:
    """Whether the record beside the task's output says it was made from this content with
    these parameters, and every output it lists is still there at its recorded size."""
    try:
        record = json.loads(task.record.read_text())
        if record.get("input_sha256") != task.digest or record.get("params") != options.key():
            return False
        for name, size in record["outputs"].items():
            path = task.output.with_name(name)
            if not path.is_file() or path.stat().st_size != size:
                return False
        return set(record["outputs"]) == {p.name for p in task.outputs()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


def write_record(task: Task, options: Options) -> None:
    """The record beside the output: input hash, parameters, outputs' sizes (atomic)."""
    record = {
        "version": RECORD_VERSION,
        "input": task.source.name,
        "input_sha256": task.digest,
        "params": options.key(),
        "outputs": {p.name: p.stat().st_size for p in task.outputs()},
        "points": task.points,
        "faces": task.faces,
    }
    tmp = task.record.with_name(f".{task.record.name}.{secrets.token_hex(6)}.part")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(tmp, task.record)


# ---------------------------------------------------------------------------- running


class _Bars:
    """One overall bar and one bar per file in flight (tqdm, stderr)."""

    def __init__(self, total: int, slots: int, enabled: bool) -> None:
        self.enabled = enabled
        self.overall = tqdm(
            total=total, desc="total", unit="file", position=0, file=sys.stderr, disable=not enabled
        )
        self._free = list(range(slots, 0, -1))
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def file(self, name: str) -> Iterator[Callable[[str, float], None]]:
        with self._lock:
            position = self._free.pop() if self._free else 1
        label = name if len(name) <= 28 else name[:27] + "…"
        bar = tqdm(
            total=100,
            desc=f"{label:<28} {'':>8}",
            position=position,
            leave=False,
            file=sys.stderr,
            disable=not self.enabled,
            bar_format="{desc} {percentage:3.0f}%|{bar}|",
        )

        def update(stage: str, fraction: float) -> None:
            bar.n = round(100 * min(max(fraction, 0.0), 1.0), 1)
            bar.set_description_str(f"{label:<28} {stage[:8]:>8}", refresh=False)
            bar.refresh()

        try:
            yield update
        finally:
            bar.close()
            with self._lock:
                self._free.append(position)
            self.overall.update(1)

    def close(self) -> None:
        self.overall.close()


def run_remote(task: Task, client: ServiceClient, options: Options, update) -> None:
    """The points job (and, with a mesh, the mesh job: the same seed gives the same
    points), each submitted, polled, downloaded and deleted."""
    start = time.perf_counter()
    headers = _remote_job(task, client, options, "points", task.output, update)
    task.points = _int(headers.get("x-points")) or task.points
    if task.mesh_output is not None:
        headers = _remote_job(task, client, options, "mesh", task.mesh_output, update)
        task.faces = _int(headers.get("x-faces")) or task.faces
    task.seconds = time.perf_counter() - start


def _remote_job(
    task: Task, client: ServiceClient, options: Options, output: str, dest: Path, update
) -> httpx.Headers:
    """One job to ``dest``; a job interrupted by a server restart is submitted again (up
    to the retry count)."""
    for attempt in range(client.backoff.retries + 1):
        update("upload", 0.0)
        job_id = client.submit(task.source, options, output)
        try:
            job = client.wait(job_id, lambda j: update(j["stage"], j["progress"]))
        except ClientError as exc:
            if exc.code == "interrupted" and attempt < client.backoff.retries:
                continue
            raise
        update("download", 1.0)
        headers = client.download(job_id, dest)
        client.delete(job_id)
        result = job.get("result") or {}
        task.points = result.get("points") or task.points
        task.faces = result.get("faces") or task.faces
        return headers
    raise ClientError("the job was interrupted on every try")


def _int(value: str | None) -> int | None:
    return int(value) if value and value.isdigit() else None


def run_local(task: Task, options: Options, model: str | None, update) -> None:
    """The same work in this process: read, pipeline.simplify, write (atomic)."""
    from pcsnet.attributes import write_outputs
    from pcsnet.errors import PcsnetError
    from pcsnet.io import read_points
    from pcsnet.pipeline import SimplifyParams, simplify

    start = time.perf_counter()
    params = SimplifyParams(
        points=options.points,
        ratio=options.ratio,
        method=options.method,
        mode=options.mode,
        saliency=options.saliency,
        mesh=options.mesh is not None,
        model=model,
        seed=options.seed,
        project=options.project,
        relax=options.relax,
        rim_hold=options.rim_hold,
        support_hold=options.support_hold,
        refit=options.refit,
        relax_step=options.relax_step,
        fit_average=options.fit_average,
        data_filter=options.data_filter,
        wedge=options.wedge,
        rim_pull=options.rim_pull,
        manifold=options.manifold,
        smooth_input=options.smooth_input,
    )
    try:
        cloud = read_points(task.source)
        result = simplify(cloud.points, params, update)
        write_outputs(cloud, result, options.attributes, task.output, task.mesh_output)
    except PcsnetError as exc:
        raise ClientError(str(exc), code=exc.code) from exc
    task.points = len(result.points)
    task.faces = None if result.faces is None else len(result.faces)
    task.seconds = time.perf_counter() - start


def process(
    tasks: list[Task],
    work: Callable[[Task, Callable], None],
    concurrency: int,
    progress: bool,
    options: Options | None = None,
    force: bool = False,
) -> None:
    """Run ``work`` over the pending tasks, ``concurrency`` at a time; marks each task. A
    task whose record matches (is_current) is skipped unless ``force``; a finished task
    gets its record written."""
    options = options or Options()
    pending = []
    for task in tasks:
        if task.status == "failed":
            continue
        if not force and is_current(task, options):
            task.status = "skipped"
        else:
            pending.append(task)
    bars = _Bars(len(pending), concurrency, progress)

    def one(task: Task) -> None:
        with bars.file(task.source.name) as update:
            try:
                work(task, update)
                write_record(task, options)
                task.status = "done"
            except ClientError as exc:
                task.status, task.error = "failed", str(exc)
            except OSError as exc:  # local files: unreadable input, unwritable output
                task.status, task.error = "failed", f"{exc.strerror or exc}: {exc.filename}"

    pool = ThreadPoolExecutor(max(1, concurrency), thread_name_prefix="pcsnet-client")
    try:
        for future in [pool.submit(one, task) for task in pending]:
            future.result()
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)  # files in flight still finish
        raise
    finally:
        pool.shutdown()
        bars.close()


def summary_table(tasks: list[Task]) -> str:
    """A plain-text table: file, status, points, faces, seconds, output."""
    rows = [("file", "status", "points", "faces", "seconds", "output")]
    for t in tasks:
        rows.append(
            (
                str(t.source),
                t.status,
                "" if t.points is None else str(t.points),
                "" if t.faces is None else str(t.faces),
                "" if t.seconds is None else f"{t.seconds:.2f}",
                str(t.output) if t.status in ("done", "skipped") else "-",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(line.rstrip() for line in lines)


# ---------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pcsnet-client", description="Batch point-cloud simplification via a pcsnet server"
    )
    p.add_argument(
        "--server",
        default=os.environ.get("PCSNET_SERVER", DEFAULT_SERVER),
        help=f"service URL (default: $PCSNET_SERVER or {DEFAULT_SERVER})",
    )
    p.add_argument(
        "--api-key",
        default=os.environ.get("PCSNET_API_KEY"),
        help="API key sent as a Bearer token (default: $PCSNET_API_KEY)",
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simplify", help="simplify files, directories and globs into OUT_DIR")
    s.add_argument("inputs", nargs="+", metavar="INPUT", help="files, directories or globs")
    s.add_argument("-o", "--out", required=True, type=Path, metavar="OUT_DIR")
    size = s.add_mutually_exclusive_group(required=True)
    size.add_argument("--points", type=int, help="output points M per file")
    size.add_argument("--ratio", type=float, help="M / N per file, in (0, 1)")
    s.add_argument(
        "--mesh", choices=["ply", "obj"], help="also write a mesh in this format (and the points)"
    )
    s.add_argument(
        "--format", choices=["ply", "xyz", "pcd", "las", "laz"], default="ply", help="points format"
    )
    s.add_argument(
        "--attributes",
        choices=["keep", "drop"],
        default="keep",
        help="carry colour, intensity, classification... and normals onto the outputs",
    )
    s.add_argument(
        "--force", action="store_true", help="recompute even where a matching result exists"
    )
    s.add_argument("--mode", choices=["uniform", "adaptive"], default="uniform")
    add_saliency_argument(s)
    s.add_argument("--method", default="pcsnet", help="pcsnet (default) or a baseline name")
    s.add_argument("--seed", type=int, default=0)
    add_stage_arguments(s)
    s.add_argument("--concurrency", type=int, default=4, help="files in flight (default 4)")
    s.add_argument("--retries", type=int, default=6, help="retries on 429/503/network errors")
    s.add_argument("--timeout", type=float, default=120.0, help="seconds per HTTP request")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.add_argument("--local", action="store_true", help="run the pipeline here, no server")
    s.add_argument("--model", help="ONNX model for --local (default: the shipped one)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.points is not None and args.points < 1:
        print("pcsnet-client: error: --points must be at least 1", file=sys.stderr)
        return 2
    if args.ratio is not None and not 0 < args.ratio < 1:
        print("pcsnet-client: error: --ratio must be in (0, 1)", file=sys.stderr)
        return 2
    if args.concurrency < 1:
        print("pcsnet-client: error: --concurrency must be at least 1", file=sys.stderr)
        return 2
    if not 0 <= args.relax <= 100:
        print("pcsnet-client: error: --relax must be in [0, 100]", file=sys.stderr)
        return 2
    if not 0 <= args.relax_step <= 1:
        print("pcsnet-client: error: --relax-step must be in [0, 1]", file=sys.stderr)
        return 2
    if not 0 <= args.support_hold <= 100:
        print("pcsnet-client: error: --support-hold must be in [0, 100]", file=sys.stderr)
        return 2
    options = Options(
        points=args.points,
        ratio=args.ratio,
        mode=args.mode,
        saliency=args.saliency,
        method=args.method,
        mesh=args.mesh,
        points_format=args.format,
        seed=args.seed,
        attributes=args.attributes,
        project=args.project,
        relax=args.relax,
        rim_hold=args.rim_hold,
        support_hold=args.support_hold,
        refit=args.refit,
        relax_step=args.relax_step,
        fit_average=args.fit_average,
        data_filter=args.data_filter,
        wedge=args.wedge,
        rim_pull=args.rim_pull,
        manifold=args.manifold,
        smooth_input=args.smooth_input,
    )
    files, problems = expand_inputs(args.inputs)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"pcsnet-client: error: cannot create {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    tasks = plan(files, args.out, options)
    progress = not args.no_progress and sys.stderr.isatty()
    client = None
    if args.local:
        work = lambda task, update: run_local(task, options, args.model, update)  # noqa: E731
    else:
        client = ServiceClient(
            args.server,
            api_key=args.api_key,
            backoff=Backoff(retries=max(0, args.retries)),
            timeout=args.timeout,
        )
        work = lambda task, update: run_remote(task, client, options, update)  # noqa: E731
    try:
        todo = [
            t for t in tasks if t.status != "failed" and (args.force or not is_current(t, options))
        ]
        if client is not None and todo:
            client.check(options.method)
        process(tasks, work, args.concurrency, progress, options, args.force)
    except ClientError as exc:
        print(f"pcsnet-client: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("pcsnet-client: interrupted; finished outputs are kept", file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
    if tasks:
        print(summary_table(tasks))
    failed = [t for t in tasks if t.status == "failed"]
    done = sum(t.status == "done" for t in tasks)
    skipped = sum(t.status == "skipped" for t in tasks)
    print(f"{done} done, {skipped} skipped, {len(failed) + len(problems)} failed", file=sys.stderr)
    for line in problems:
        print(f"failed: {line}", file=sys.stderr)
    for t in failed:
        print(f"failed: {t.source}: {t.error}", file=sys.stderr)
    return 1 if failed or problems else 0


if __name__ == "__main__":
    sys.exit(main())
