"""Batch throughput and the tiled path on a local Ray.

- Batch: ``pcsnet batch`` over F torus PLY files of n points each (made here, in a temporary
  folder) with 1 and 2 Ray worker processes (``--num-cpus``): files per minute once Ray is
  up, Ray's start-up, scaling efficiency (rate with w workers / (w · rate with 1)), each
  process's peak RSS (the driver's from ``os.wait4``, the workers' from the report).
- Tiled: one synthetic cloud (a waved 100 m × 100 m sheet, as a terrain scan would be) of N
  points written as LAZ, simplified through ``pcsnet batch --tile-threshold 1``: time per
  stage, tiles, every process's peak RSS, the spacing at tile faces over that inside the
  tiles (``pcsnet.tiles.seam_spacing_ratio``); optionally the single-process ``pcsnet simplify``
  of the same file for comparison (``--single``).

Run it by hand (minutes):

    .venv/bin/python bench/batch_throughput.py [--files 12] [--points 20000] [--workers 1 2]
        [--tiled-points 2000000] [--tile-points 500000] [--tiled-ratio R] [--single]
        [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pcsnet.io import read_points, write_points  # noqa: E402
from pcsnet.tiles import TilePlan, seam_spacing_ratio  # noqa: E402


def torus(n: int, seed: int) -> np.ndarray:
    u, v = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, (2, n))
    ring = 1.0 + 0.35 * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], axis=1)


def sheet(n: int, seed: int = 0) -> np.ndarray:
    xy = np.random.default_rng(seed).uniform(0.0, 100.0, (n, 2))
    z = 5.0 * np.sin(xy[:, 0] / 16.0) * np.cos(xy[:, 1] / 20.0)
    return np.c_[xy, z]


SHEET_CHUNK = 10_000_000  # larger sheets are made and written this many points at a time


def write_sheet(path: Path, n: int) -> None:
    """The sheet of ``n`` points at ``path``; above ``SHEET_CHUNK`` points a LAZ file is
    written chunk by chunk (each chunk its own seed), so no array of the whole cloud exists."""
    if n <= SHEET_CHUNK or path.suffix != ".laz":
        write_points(path, sheet(n))
        return
    import laspy

    header = laspy.LasHeader(version="1.4", point_format=6)
    header.scales = np.array([1e-4, 1e-4, 1e-4])
    header.offsets = np.zeros(3)
    with laspy.open(path, mode="w", header=header, do_compress=True) as writer:
        for i, start in enumerate(range(0, n, SHEET_CHUNK)):
            pts = sheet(min(SHEET_CHUNK, n - start), seed=i)
            record = laspy.ScaleAwarePointRecord.zeros(len(pts), header=header)
            record.x, record.y, record.z = pts[:, 0], pts[:, 1], pts[:, 2]
            writer.write_points(record)


def run_timed(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, float, str]:
    """(wall seconds, the child's peak RSS in MiB, stdout) of ``cmd``; fails loudly."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    out, err = proc.stdout.read().decode(), proc.stderr.read().decode()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(cmd[:4])}... exited {proc.returncode}: {err[-2000:]}")
    return wall, usage.ru_maxrss / 1024.0, out


def bench_batch(tmp: Path, files: int, points: int, ratio: float, workers: list[int]) -> dict:
    inputs = []
    for i in range(files):
        path = tmp / "in" / f"torus{i:03d}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_points(path, torus(points, seed=i))
        inputs.append(str(path))
    rows = []
    for w in workers:
        out = tmp / f"out-{w}"
        cmd = [sys.executable, "-m", "pcsnet.cli", "batch", *inputs, "-o", str(out)]
        cmd += ["--ratio", str(ratio), "--num-cpus", str(w), "--quiet"]
        wall, rss, _ = run_timed(cmd)
        report = json.loads((out / "batch-report.json").read_text())
        rows.append(
            {
                "workers": w,
                "files": files,
                "done": report["done"],
                "seconds": report["seconds"],
                "ray_start_seconds": report["ray_start_seconds"],
                "wall_seconds": round(wall, 2),
                "files_per_minute": report["files_per_minute"],
                "driver_peak_rss_mb": round(rss, 1),
                "worker_peak_rss_mb": max(e.get("peak_rss_mb", 0) for e in report["files"]),
                "seconds_per_file": round(
                    float(np.median([e["seconds"] for e in report["files"]])), 3
                ),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]["files_per_minute"] / rows[0]["workers"]
    for row in rows:
        row["scaling_efficiency"] = round(row["files_per_minute"] / (row["workers"] * base), 3)
    return {"points_per_file": points, "ratio": ratio, "rows": rows}


def bench_tiled(
    tmp: Path, n: int, ratio: float, tile_points: int, workers: int, single: bool
) -> dict:
    path = tmp / "sheet.laz"
    t = time.perf_counter()
    write_sheet(path, n)
    write_s = time.perf_counter() - t
    out = tmp / "tiled"
    cmd = [sys.executable, "-m", "pcsnet.cli", "batch", str(path), "-o", str(out)]
    cmd += ["--ratio", str(ratio), "--num-cpus", str(workers), "--quiet"]
    cmd += ["--tile-threshold", "1", "--tile-points", str(tile_points)]
    cmd += ["--max-points", str(max(n, 50_000_000))]
    wall, rss, _ = run_timed(cmd)
    report = json.loads((out / "batch-report.json").read_text())
    (entry,) = report["files"]
    if entry["status"] != "done":
        raise RuntimeError(f"tiled run failed: {entry.get('error')}")
    meta = json.loads((out / "sheet.ply.json").read_text())["meta"]
    row = {
        "input_points": n,
        "output_points": meta["output_points"],
        "laz_bytes": path.stat().st_size,
        "laz_write_seconds": round(write_s, 2),
        "workers": workers,
        "tiles": meta["tiles"],
        "tile_points": tile_points,
        "chunks": meta["chunks"],
        "seam_points_replaced": meta["seam_points_replaced"],
        "seconds": report["seconds"],
        "ray_start_seconds": report["ray_start_seconds"],
        "timings": {k: round(v, 2) for k, v in meta["timings"].items()},
        "driver_peak_rss_mb": round(rss, 1),
        "file_task_peak_rss_mb": entry["peak_rss_mb"],
        "tile_peak_rss_mb": meta["tile_peak_rss_mb"],
        "seam_spacing_ratio": round(
            seam_spacing_ratio(
                read_points(out / "sheet.ply").points, TilePlan.from_json(meta["tile_plan"])
            ),
            4,
        ),
    }
    print(json.dumps(row), flush=True)
    if single:
        cmd = [sys.executable, "-m", "pcsnet.cli", "simplify", str(path), "-o"]
        cmd += [str(tmp / "single.ply"), "--ratio", str(ratio), "--json", "--quiet"]
        cmd += ["--threads", str(workers), "--attributes", "drop"]
        wall, rss, stdout = run_timed(cmd)
        row["single_process"] = {"wall_seconds": round(wall, 2), "peak_rss_mb": round(rss, 1)}
        print(json.dumps(row["single_process"]), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=12)
    ap.add_argument("--points", type=int, default=20000, help="points per batch file")
    ap.add_argument("--ratio", type=float, default=0.1)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--tiled-points", type=int, default=2_000_000, help="0: skip")
    ap.add_argument("--tile-points", type=int, default=500_000)
    ap.add_argument("--tiled-ratio", type=float, help="the tiled run's ratio (default: --ratio)")
    ap.add_argument("--single", action="store_true", help="also the single-process run")
    ap.add_argument("--skip-batch", action="store_true")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    figures: dict = {"cpus": os.cpu_count(), "load_average": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="pcsnet-batch-bench") as tmp:
        if not args.skip_batch:
            figures["batch"] = bench_batch(
                Path(tmp), args.files, args.points, args.ratio, args.workers
            )
        if args.tiled_points:
            figures["tiled"] = bench_tiled(
                Path(tmp),
                args.tiled_points,
                args.tiled_ratio or args.ratio,
                args.tile_points,
                max(args.workers),
                args.single,
            )
    figures["load_average_after"] = os.getloadavg()
    text = json.dumps(figures, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
