"""Scale: how wall time per stage and peak memory grow with the input size.

- CLI: ``pcsnet simplify IN -o OUT --ratio 0.1 --json`` on torus PLY files of each size
  (generated here, in a temporary folder): stage timings from the ``--json`` output, wall
  time and the child's peak RSS (``os.wait4``'s rusage).
- HTTP: the same files through ``POST /v1/jobs`` → poll → ``GET /v1/jobs/{id}/result``
  against a fresh service process per size on 127.0.0.1 (its max_points raised to fit):
  time to the 202 (upload + parse), time to done, download, the job's own stage timings and
  the server's peak RSS (VmHWM).

It is heavy (the 10M-point run takes minutes and gigabytes); run it by hand:

    .venv/bin/python bench/scale.py [--sizes 150000 1000000 5000000 10000000]
        [--http-sizes 1000000 5000000] [--model PATH] [--threads 1] [--timeout 3600]
        [--json OUT.json] [--png docs/scale.png] [--before EARLIER.json]
    .venv/bin/python bench/scale.py --replot docs/bench-scale.json --png docs/scale.png

The model defaults to the shipped models/pcsnet-uniform.onnx, else /tmp/mid.onnx.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import ROOT, Service, default_model  # noqa: E402

from pcsnet.io import write_points  # noqa: E402

STAGES = ("read", "validate", "patch", "infer", "merge", "project", "relax", "write")


def torus_file(path: Path, n: int, seed: int = 0) -> Path:
    """A noisy ring torus of n points as binary PLY (doubles), written in one go."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0.0, 2.0 * np.pi, (2, n))
    ring = 1.0 + 0.35 * np.cos(v)
    pts = np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], axis=1)
    pts += rng.normal(0.0, 0.002, pts.shape)
    write_points(path, pts)
    return path


def run_cli(src: Path, out: Path, model: Path, threads: int, timeout: float) -> dict:
    """One ``pcsnet simplify`` child: wall time, peak RSS and its --json report."""
    script = Path(sys.executable).with_name("pcsnet")
    entry = [str(script)] if script.is_file() else [sys.executable, "-m", "pcsnet.cli"]
    cmd = [*entry, "simplify", str(src), "-o", str(out), "--ratio", "0.1", "--json", "--quiet"]
    cmd += ["--model", str(model), "--threads", str(threads)]
    report = out.with_suffix(".json")
    start = time.perf_counter()
    with report.open("wb") as stdout:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=stdout, stderr=subprocess.PIPE)
        watchdog = threading.Timer(timeout, proc.kill)
        watchdog.start()
        _, status, usage = os.wait4(proc.pid, 0)
        watchdog.cancel()
    wall = time.perf_counter() - start
    stderr = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    proc.returncode = os.waitstatus_to_exitcode(status)
    row = {
        "points": None,
        "exit": proc.returncode,
        "wall_s": round(wall, 2),
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),  # Linux: kilobytes
        "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
    }
    if proc.returncode != 0:
        row["error"] = stderr.strip().splitlines()[-1:] or ["killed"]
        return row
    data = json.loads(report.read_text())
    row["timings_s"] = {k: round(v, 2) for k, v in data["timings"].items()}
    row["output_points"] = data["meta"]["output_points"]
    row["patches"] = data["meta"].get("patches")
    return row


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def run_http(src: Path, n: int, model: Path, threads: int, timeout: float, tmp: Path) -> dict:
    """One file through /v1/jobs against its own fresh server."""
    server = Service(
        tmp / f"data-{n}",
        model,
        max_points=n + 1,
        max_upload_bytes=src.stat().st_size + (1 << 20),
        workers=1,
        threads=threads,
    ).start()
    try:
        base_rss = peak_rss_mb(server.proc.pid)
        m = round(0.1 * n)
        with httpx.Client(base_url=server.url, timeout=timeout) as c:
            t = time.perf_counter()
            with src.open("rb") as fh:
                r = c.post("/v1/jobs", files={"file": (src.name, fh)}, data={"ratio": "0.1"})
            submit_s = time.perf_counter() - t
            if r.status_code != 202:
                return {"points": n, "error": f"HTTP {r.status_code}: {r.text[:300]}"}
            job_id = r.json()["id"]
            t = time.perf_counter()
            deadline = time.monotonic() + timeout
            # each poll doubles as a liveness probe of the server: record the longest wait
            # between two answers, and retry (as pcsnet-client does) when a connection drops
            errors, longest, last = 0, 0.0, time.monotonic()
            while time.monotonic() < deadline:
                try:
                    job = c.get(f"/v1/jobs/{job_id}").json()
                except httpx.TransportError:
                    errors += 1
                    if errors > 20:
                        raise
                    time.sleep(0.5)
                    continue
                now = time.monotonic()
                longest, last = max(longest, now - last), now
                if job["status"] in ("done", "failed"):
                    break
                time.sleep(0.2)
            run_s = time.perf_counter() - t
            if job["status"] != "done":
                return {"points": n, "error": f"job {job['status']}: {job['error']}"}
            t = time.perf_counter()
            result = c.get(f"/v1/jobs/{job_id}/result")
            download_s = time.perf_counter() - t
        return {
            "points": n,
            "output_points": int(result.headers["x-points"]),
            "expected_points": m,
            "submit_s": round(submit_s, 2),
            "queued_to_done_s": round(run_s, 2),
            "download_s": round(download_s, 2),
            "poll_transport_errors": errors,
            "longest_poll_gap_s": round(longest, 2),
            "end_to_end_s": round(submit_s + run_s + download_s, 2),
            "job_timings_s": job["result"]["timings"],
            "server_peak_rss_mb": peak_rss_mb(server.proc.pid),
            "server_rss_after_start_mb": base_rss,
            "result_bytes": len(result.content),
        }
    finally:
        server.stop()


def plot(
    rows: list[dict], http: list[dict], path: Path, title: str, before: list[dict] | None = None
) -> None:
    """Two panels: seconds per stage and peak RSS against the input size (log-log); with
    ``before`` (the CLI rows of an earlier run), its curves dotted in the same colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def ok(rs):
        rs = [r for r in rs or [] if r.get("exit") == 0]
        return rs, np.array([r["points"] for r in rs], dtype=float)

    now, n = ok(rows)
    old, n_old = ok(before)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.plot(n, [r["wall_s"] for r in now], "k-o", label="CLI wall (incl. start-up)")
    if old:
        ax1.plot(n_old, [r["wall_s"] for r in old], "k:o", alpha=0.5, label="before")
    for i, stage in enumerate(STAGES):
        colour = f"C{i}"
        ys = [r["timings_s"].get(stage, np.nan) for r in now]
        ax1.plot(n, ys, "-.", color=colour, label=stage)
        if old:
            ys = [r["timings_s"].get(stage, np.nan) for r in old]
            ax1.plot(n_old, ys, ":", color=colour, alpha=0.6)
    good = [h for h in http if "error" not in h]
    if good:
        ax1.plot(
            [h["points"] for h in good],
            [h["end_to_end_s"] for h in good],
            "r-s",
            label="/v1/jobs end to end",
        )
    ax1.set(xscale="log", yscale="log", xlabel="input points", ylabel="seconds", title="time")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=7, loc="lower right", ncol=2)
    ax2.plot(n, [r["peak_rss_mb"] for r in now], "k-o", label="CLI peak RSS")
    if old:
        ax2.plot(n_old, [r["peak_rss_mb"] for r in old], "k:o", alpha=0.5, label="before")
    if good:
        ax2.plot(
            [h["points"] for h in good],
            [h["server_peak_rss_mb"] for h in good],
            "r-s",
            label="server peak RSS (/v1/jobs)",
        )
    ax2.axhline(4096, color="grey", ls=":", label="4 GB")
    ax2.set(xscale="log", yscale="log", xlabel="input points", ylabel="MB", title="memory")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7)
    fig.suptitle(title + (" (dotted: before)" if old else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--sizes", nargs="*", type=int, default=[150_000, 1_000_000, 5_000_000, 10_000_000]
    )
    p.add_argument("--http-sizes", nargs="*", type=int, default=[1_000_000, 5_000_000])
    p.add_argument("--model", type=Path, default=None, help="default: shipped, else /tmp/mid.onnx")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (CLI and server)")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per run at most")
    p.add_argument("--json", type=Path, help="write the report here too")
    p.add_argument("--png", type=Path, help="plot the cost curve here (needs matplotlib)")
    p.add_argument("--workdir", type=Path, help="keep the generated files here (default: temp)")
    p.add_argument(
        "--before", type=Path, help="an earlier report: kept in this one and dotted in the plot"
    )
    p.add_argument("--replot", type=Path, help="plot this report (--png) instead of running")
    args = p.parse_args(argv)
    if args.replot:
        report = json.loads(args.replot.read_text())
        title = f"pcsnet simplify --ratio 0.1, {report.get('threads', 1)} onnxruntime thread(s)"
        before = (report.get("before") or {}).get("cli")
        plot(report["cli"], report.get("http_jobs", []), args.png, title, before)
        return 0
    model = args.model or default_model()
    report: dict = {"model": str(model), "threads": args.threads, "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="pcsnet-scale-") as tmp_name:
        tmp = args.workdir or Path(tmp_name)
        tmp.mkdir(parents=True, exist_ok=True)
        files = {}
        # the clouds are made in a child process: a child of this one starts with its memory
        # (the runs below are forked from it), and os.wait4's peak RSS would count it
        spawn = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as maker:
            for n in sorted(set(args.sizes) | set(args.http_sizes)):
                t = time.perf_counter()
                files[n] = maker.submit(torus_file, tmp / f"torus-{n}.ply", n, n % 997).result()
                print(f"generated {n} points in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        rows = []
        for n in args.sizes:
            row = run_cli(files[n], tmp / f"out-{n}.ply", model, args.threads, args.timeout)
            row["points"], row["file_mb"] = n, round(files[n].stat().st_size / 2**20, 1)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
        http = []
        for n in args.http_sizes:
            row = run_http(files[n], n, model, args.threads, args.timeout, tmp)
            http.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    report |= {"cli": rows, "http_jobs": http}
    before = json.loads(args.before.read_text()) if args.before else None
    if before is not None:
        report["before"] = before
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    if args.png:
        title = (
            f"pcsnet simplify --ratio 0.1, model {model.name}, {args.threads} onnxruntime thread(s)"
        )
        plot(rows, http, args.png, title, (before or {}).get("cli"))
    return 0 if all(r.get("exit") == 0 for r in rows) and all("error" not in h for h in http) else 1


if __name__ == "__main__":
    sys.exit(main())
