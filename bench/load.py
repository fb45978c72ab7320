"""Load test: N requests from C concurrent clients against a service process this script
starts itself on 127.0.0.1 (or ``--url`` for one already running on loopback).

Each request sends its own cloud (a torus of its own major radius and size) and asks for its
own point count, through ``POST /v1/simplify`` or the ``/v1/jobs`` flow; every answer is
checked against its own request (count, input count, radius), so lost or mixed-up results
show. Queue-full answers (429/503) must carry Retry-After; the client waits that long (capped)
and retries. Reports p50/p95/p99 latency, throughput and every status seen.

    .venv/bin/python bench/load.py [--requests 200] [--clients 16] [--jobs-share 0.25]
                                   [--model PATH] [--workers 2] [--max-queue 8] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import Service, default_model  # noqa: E402

from pcsnet.io import points_to_bytes, read_points_bytes  # noqa: E402

RETRY_STATUSES = (429, 503)


@dataclass
class Outcome:
    """What became of one logical request (after any retries)."""

    index: int
    route: str
    ok: bool = False
    status: int = 0
    seconds: float = 0.0
    attempts: int = 0
    queue_full: int = 0
    retry_after_missing: int = 0
    problem: str | None = None
    statuses: list[int] = field(default_factory=list)


def request_spec(i: int) -> tuple[np.ndarray, float, int]:
    """Request i's cloud (a torus whose major radius and size depend on i), that radius and
    the point count it asks for (unique per request)."""
    major = 1.0 + 0.5 * (i % 9)
    n = 2000 + 53 * (i % 13)
    u, v = np.random.default_rng(1000 + i).uniform(0, 2 * np.pi, (2, n))
    ring = major + 0.3 * np.cos(v)
    pts = np.stack([ring * np.cos(u), ring * np.sin(u), 0.3 * np.sin(v)], axis=1)
    return pts, major, 100 + 3 * i


def check_answer(content: bytes, headers: httpx.Headers, i: int) -> str | None:
    """None when the answer is request i's own result, else what is wrong with it."""
    pts, major, m = request_spec(i)
    if headers.get("x-points") != str(m) or headers.get("x-input-points") != str(len(pts)):
        return f"headers say {headers.get('x-points')}/{headers.get('x-input-points')}"
    out = read_points_bytes(content, "answer.ply").points
    if out.shape != (m, 3):
        return f"{len(out)} points instead of {m}"
    radius = float(np.median(np.hypot(out[:, 0], out[:, 1])))
    if abs(radius - major) > 0.25:  # another request's torus
        return f"median radius {radius:.2f}, expected {major:.2f}"
    return None


def _send(client: httpx.Client, outcome: Outcome, deadline: float, call) -> httpx.Response:
    """One call, retried on 429/503 after its Retry-After (at most 2 s) until the deadline."""
    while True:
        outcome.attempts += 1
        r = call()
        outcome.statuses.append(r.status_code)
        if r.status_code not in RETRY_STATUSES or time.monotonic() > deadline:
            return r
        outcome.queue_full += 1
        retry = r.headers.get("retry-after")
        if retry is None or not retry.isdigit():
            outcome.retry_after_missing += 1
            retry = "1"
        time.sleep(min(2.0, float(retry)))


def one_request(client: httpx.Client, i: int, via_jobs: bool, budget: float) -> Outcome:
    outcome = Outcome(index=i, route="/v1/jobs" if via_jobs else "/v1/simplify")
    pts, _, m = request_spec(i)
    body = points_to_bytes(pts, "ply")
    files = {"file": (f"cloud-{i}.ply", body)}
    start = time.perf_counter()
    deadline = time.monotonic() + budget
    try:
        if not via_jobs:
            r = _send(
                client,
                outcome,
                deadline,
                lambda: client.post("/v1/simplify", files=files, data={"points": str(m)}),
            )
        else:
            r = _send(
                client,
                outcome,
                deadline,
                lambda: client.post("/v1/jobs", files=files, data={"points": str(m)}),
            )
            if r.status_code == 202:
                job_id = r.json()["id"]
                while time.monotonic() < deadline:
                    job = client.get(f"/v1/jobs/{job_id}").json()
                    if job["status"] in ("done", "failed"):
                        break
                    time.sleep(0.05)
                else:
                    raise TimeoutError(f"job {job_id} not finished within {budget} s")
                if job["status"] != "done":
                    outcome.status, outcome.problem = 200, f"job failed: {job['error']}"
                    return outcome
                r = client.get(f"/v1/jobs/{job_id}/result")
                client.delete(f"/v1/jobs/{job_id}")
        outcome.status = r.status_code
        if r.status_code == 200:
            outcome.problem = check_answer(r.content, r.headers, i)
            outcome.ok = outcome.problem is None
        else:
            outcome.problem = f"HTTP {r.status_code}: {r.text[:200]}"
    except (httpx.HTTPError, TimeoutError, ValueError) as exc:
        outcome.problem = f"{type(exc).__name__}: {exc}"
    finally:
        outcome.seconds = time.perf_counter() - start
    return outcome


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_load(
    url: str,
    requests: int = 200,
    clients: int = 16,
    jobs_share: float = 0.25,
    budget: float = 120.0,
) -> dict:
    """Send ``requests`` requests from ``clients`` threads; returns the report (a dict)."""
    every = max(1, round(1 / jobs_share)) if jobs_share > 0 else 0
    lock = threading.Lock()
    outcomes: list[Outcome] = []
    local = threading.local()
    opened: list[httpx.Client] = []

    def work(i: int) -> None:
        if not hasattr(local, "client"):  # one connection pool per client thread
            local.client = httpx.Client(base_url=url, timeout=budget)
            with lock:
                opened.append(local.client)
        outcome = one_request(local.client, i, bool(every) and i % every == every - 1, budget)
        with lock:
            outcomes.append(outcome)

    start = time.perf_counter()
    with ThreadPoolExecutor(clients, thread_name_prefix="load-client") as pool:
        list(pool.map(work, range(requests)))
    wall = time.perf_counter() - start
    for client in opened:
        client.close()
    latencies = sorted(o.seconds for o in outcomes if o.ok)
    statuses = Counter(s for o in outcomes for s in o.statuses)
    return {
        "url": url,
        "requests": requests,
        "clients": clients,
        "jobs_share": jobs_share,
        "wall_s": round(wall, 2),
        "throughput_rps": round(len(latencies) / wall, 2),
        "ok": len(latencies),
        "failed": [asdict(o) for o in outcomes if not o.ok],
        "latency_s": {
            "p50": round(percentile(latencies, 50), 3),
            "p95": round(percentile(latencies, 95), 3),
            "p99": round(percentile(latencies, 99), 3),
            "max": round(max(latencies, default=float("nan")), 3),
        },
        "by_route": {
            route: {
                "ok": sum(o.ok for o in outcomes if o.route == route),
                "p50_s": round(
                    percentile([o.seconds for o in outcomes if o.route == route], 50), 3
                ),
            }
            for route in ("/v1/simplify", "/v1/jobs")
        },
        "statuses": dict(sorted(statuses.items())),  # of the submissions (POSTs)
        "server_errors": sum(n for s, n in statuses.items() if s >= 500 and s != 503),
        "queue_full_answers": sum(o.queue_full for o in outcomes),
        "queue_full_without_retry_after": sum(o.retry_after_missing for o in outcomes),
        # a 200 whose content is not its own request's result
        "mixed_up": sum(1 for o in outcomes if o.status == 200 and not o.ok),
        # no answer at all: a transport error or a timeout
        "lost": sum(1 for o in outcomes if o.status == 0),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--jobs-share", type=float, default=0.25, help="share sent through /v1/jobs")
    p.add_argument("--model", type=Path, default=None, help="default: shipped, else /tmp/mid.onnx")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-queue", type=int, default=8, help="small, so that 429s happen")
    p.add_argument("--url", help="a server already running on 127.0.0.1 (else one is started)")
    p.add_argument("--budget", type=float, default=120.0, help="seconds per request at most")
    p.add_argument("--json", type=Path, help="write the report here too")
    args = p.parse_args(argv)
    if args.url and not args.url.startswith(("http://127.0.0.1", "http://localhost")):
        p.error("--url must be a loopback address")
    model = args.model or default_model()
    with tempfile.TemporaryDirectory(prefix="pcsnet-load-") as tmp:
        server = None
        if not args.url:
            server = Service(
                Path(tmp) / "data",
                model,
                workers=args.workers,
                max_queue=args.max_queue,
                retry_after=1,
                max_points=50_000,
            ).start()
        try:
            report = run_load(
                args.url or server.url, args.requests, args.clients, args.jobs_share, args.budget
            )
        finally:
            if server is not None:
                server.stop()
    report |= {"model": str(model), "workers": args.workers, "max_queue": args.max_queue}
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    bad = report["server_errors"] or report["failed"] or report["queue_full_without_retry_after"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
