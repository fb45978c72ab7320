"""``pcsnet batch``: many files simplified as Ray tasks, resumable, one failure never stops
the rest.

Every input file is one task that runs the same :func:`pcsnet.pipeline.simplify` as
``pcsnet simplify`` (read, simplify, write with the input's attributes carried). Ray is the
engine: a local ``ray.init`` with this machine's cores by default, or an existing cluster
by address (``--address`` or ``RAY_ADDRESS``). Beside each output a sidecar
``<output>.json`` records the input's sha256 and the parameters; a later run with the same
input bytes and parameters skips that file. At the end a JSON report lists every file
(done, skipped or failed, with a one-line reason) and the batch's throughput.

Inputs above ``tile_threshold`` points go through the tiled path (:mod:`pcsnet.tiles`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pcsnet.errors import DependencyError, ParameterError, PcsnetError, TooLargeError
from pcsnet.options import (
    ATTRIBUTES,
    MESH_FORMATS,
    MODES,
    POINT_FORMATS,
    add_saliency_argument,
    add_stage_arguments,
)
from pcsnet.pipeline import SimplifyParams
from pcsnet.tiles import TILE_POINTS, count_points, peak_rss_mb

REPORT_NAME = "batch-report.json"
SIDECAR_SUFFIX = ".json"
# local Ray's shared-memory store: the tasks pass file names and small summaries, and the
# tiled path's pieces spill to disk past this
OBJECT_STORE_BYTES = 256 * 2**20
TILE_THRESHOLD = 20_000_000  # inputs with more points than this are simplified by tiles


@dataclass(frozen=True)
class BatchItem:
    """One input file and where its outputs go."""

    source: Path
    output: Path
    mesh: Path | None = None

    @property
    def sidecar(self) -> Path:
        return self.output.with_name(self.output.name + SIDECAR_SUFFIX)


def plan(
    inputs: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    fmt: str = "ply",
    mesh_format: str | None = None,
) -> list[BatchItem]:
    """Outputs ``OUT_DIR/<stem>.<fmt>`` (and ``<stem>-mesh.<mesh_format>``) for each input;
    ParameterError when two inputs would write the same output."""
    out = Path(out_dir)
    items: list[BatchItem] = []
    seen: dict[str, str] = {}
    for raw in inputs:
        source = Path(raw)
        name = f"{source.stem}.{fmt}"
        if name in seen:
            raise ParameterError(
                f"inputs {seen[name]} and {source.name} would both write {name}; "
                "give them different names"
            )
        seen[name] = source.name
        mesh = out / f"{source.stem}-mesh.{mesh_format}" if mesh_format else None
        items.append(BatchItem(source, out / name, mesh))
    return items


def params_record(params: SimplifyParams, **extra: Any) -> dict[str, Any]:
    """The parameters as JSON-able values (what the sidecar compares)."""
    record = dataclasses.asdict(params)
    for key in ("model", "saliency_model"):
        if record[key] is not None:
            record[key] = str(record[key])
    record.update(extra)
    return record


def file_sha256(path: str | os.PathLike[str], block: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def is_finished(item: BatchItem, sha256: str, record: dict[str, Any]) -> bool:
    """True when the item's outputs exist and its sidecar names the same input bytes and
    parameters."""
    try:
        side = json.loads(item.sidecar.read_text())
    except (OSError, ValueError):
        return False
    outputs = [item.output, *([item.mesh] if item.mesh else [])]
    return (
        side.get("input_sha256") == sha256
        and side.get("params") == record
        and all(p.is_file() for p in outputs)
    )


def one_line(err: BaseException) -> str:
    """A user-facing one-line reason, without machine paths."""
    if isinstance(err, PcsnetError):
        text = str(err)
    elif isinstance(err, OSError):
        name = Path(err.filename).name if err.filename else ""
        text = f"{err.strerror or err}{': ' + name if name else ''}"
    else:
        text = f"{type(err).__name__}: {err}"
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return first[:300]


def process_file(
    item: BatchItem,
    record: dict[str, Any],
    attributes: str = "keep",
    max_points: int = 50_000_000,
    tile_threshold: int = TILE_THRESHOLD,
    tile_points: int = TILE_POINTS,
) -> dict[str, Any]:
    """Simplify one file as ``pcsnet simplify`` does and write its outputs and sidecar.

    ``record`` is :func:`params_record` of the SimplifyParams. Returns the report entry:
    ``{"input", "status": done|skipped|failed, "output", "points_in", "points_out",
    "seconds", "error"}``; never raises for a bad file."""
    t = time.perf_counter()
    entry: dict[str, Any] = {"input": item.source.name, "output": item.output.name}
    try:
        sha = file_sha256(item.source)
        if is_finished(item, sha, record):
            side = json.loads(item.sidecar.read_text())
            entry.update(status="skipped", points_in=side.get("points_in"))
            entry.update(points_out=side.get("points_out"))
            return entry
        fields = {f.name for f in dataclasses.fields(SimplifyParams)}
        params = SimplifyParams(**{k: v for k, v in record.items() if k in fields})
        params.check()
        n_in, n_out, meta = _simplify_file(
            item, params, attributes, max_points, tile_threshold, tile_points
        )
        side = {
            "input": item.source.name,
            "input_sha256": sha,
            "params": record,
            "points_in": n_in,
            "points_out": n_out,
            "meta": meta,
        }
        tmp = item.sidecar.with_name(item.sidecar.name + ".tmp")
        tmp.write_text(json.dumps(side, indent=1, default=str))
        tmp.replace(item.sidecar)
        entry.update(status="done", points_in=n_in, points_out=n_out)
    except Exception as err:  # one file's failure is its entry, never the batch's end
        entry.update(status="failed", error=one_line(err))
    finally:
        entry["seconds"] = round(time.perf_counter() - t, 3)
        entry["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return entry


def _simplify_file(
    item: BatchItem,
    params: SimplifyParams,
    attributes: str,
    max_points: int,
    tile_threshold: int,
    tile_points: int,
) -> tuple[int, int, dict[str, Any]]:
    from pcsnet.attributes import write_outputs
    from pcsnet.io import read_points
    from pcsnet.pipeline import simplify

    item.output.parent.mkdir(parents=True, exist_ok=True)
    n = count_points(item.source)
    if n is not None and n > tile_threshold:
        return _simplify_tiled_file(item, params, attributes, n, max_points, tile_points)
    cloud = read_points(item.source, max_points=max_points, min_points=1)
    result = simplify(cloud.points, params)
    write_outputs(cloud, result, attributes, item.output, item.mesh)
    return len(cloud.points), len(result.points), result.meta


def _simplify_tiled_file(
    item: BatchItem,
    params: SimplifyParams,
    attributes: str,
    n: int,
    max_points: int,
    tile_points: int,
) -> tuple[int, int, dict[str, Any]]:
    """The tiled path, on the Ray this task runs in (or in this process without one); the
    output holds the points with the input's fields and normals carried, where its format
    can hold them."""
    from pcsnet.attributes import Carried, carried_line, describe, select
    from pcsnet.io import write_points
    from pcsnet.tiles import simplify_tiled

    if params.mesh:
        raise ParameterError(f"{n} points take the tiled path, which makes no mesh; drop --mesh")
    if n > max_points:
        raise TooLargeError(f"{item.source.name}: {n} points, more than --max-points {max_points}")
    try:
        import ray
    except ImportError:
        ray = None
    on_ray = ray if ray is not None and ray.is_initialized() else None
    keep = attributes == "keep"
    result = simplify_tiled(item.source, params, tile_points=tile_points, ray=on_ray, carry=keep)
    normals, fields = None, None
    if keep:  # the line names what this output's format holds, as for one process
        carried = Carried(result.normals, result.attributes, result.normal_source)
        result.meta["attributes"] = carried_line(carried, [(item.output.suffix.lower(), False)])
        normals, fields = select(carried, carried.names())
    else:
        present = [*[f for f in result.fields if f != "normals"], "normals"]
        result.meta["attributes"] = describe([], present, "attributes=drop")
    las = result.las_header if item.output.suffix.lower() in (".las", ".laz") else None
    write_points(item.output, result.points, normals=normals, attributes=fields, las_header=las)
    result.meta["timings"] = result.timings
    return result.meta["input_points"], len(result.points), result.meta


# --------------------------------------------------------------------------- Ray


def require_ray():
    """The ``ray`` module, or DependencyError naming the extra to install."""
    try:
        import ray
    except ImportError as err:
        raise DependencyError(
            'pcsnet batch needs Ray: pip install "pcsnet[ray]"', code="missing_dependency"
        ) from err
    return ray


def connect(address: str | None = None, num_cpus: int | None = None):
    """``ray.init`` on a cluster at ``address`` (or ``$RAY_ADDRESS``), else a local Ray with
    ``num_cpus`` cores (default: all). No dashboard, no usage statistics, no worker logs on
    the driver's terminal. Returns the ray module; the caller shuts it down."""
    ray = require_ray()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _probe(address)
    if ray.is_initialized():
        return ray
    common = {"log_to_driver": False, "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **common)
        else:
            ray.init(
                num_cpus=num_cpus or os.cpu_count() or 1,
                object_store_memory=OBJECT_STORE_BYTES,
                include_dashboard=False,
                **common,
            )
    except ConnectionError as err:
        raise PcsnetError(f"cannot reach the Ray cluster at {address}: {one_line(err)}") from err
    return ray


def _probe(address: str, timeout: float = 5.0) -> None:
    """Fail in seconds, not minutes, when nothing listens at a ``host:port`` address (Ray's
    own connection retries take minutes)."""
    match = re.fullmatch(r"(?:ray://)?\[?([^\]/]+?)\]?:(\d+)", address.strip())
    if match is None:
        return  # "auto" and other forms: Ray resolves them itself
    try:
        socket.create_connection((match[1], int(match[2])), timeout=timeout).close()
    except OSError as err:
        raise PcsnetError(f"cannot reach the Ray cluster at {address}: {one_line(err)}") from err


def cluster_cpus(ray) -> int:
    """CPUs the connected Ray cluster offers."""
    return int(ray.cluster_resources().get("CPU", 0))


def run_batch(
    items: Sequence[BatchItem],
    params: SimplifyParams,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    attributes: str = "keep",
    max_points: int = 50_000_000,
    tile_threshold: int = TILE_THRESHOLD,
    tile_points: int = TILE_POINTS,
    report_path: str | os.PathLike[str] | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run every item as a Ray task (one CPU each) and write the JSON report.

    ``progress`` is called with each finished entry, in finishing order. Returns the
    report: ``{"files": [entries in input order], "done", "skipped", "failed", "seconds",
    "files_per_minute", "ray_start_seconds", "cluster_cpus", "address", "params"}``; the
    seconds and the rate count from the moment Ray is up."""
    params.check()
    # what changes an output: a rerun with any of it changed recomputes the file
    record = params_record(
        params, attributes=attributes, tile_threshold=tile_threshold, tile_points=tile_points
    )
    t = time.perf_counter()
    ray = require_ray()
    owned = not ray.is_initialized()  # a caller's Ray stays up; one started here stops here
    ray = connect(address, num_cpus)
    started = time.perf_counter()
    try:
        # SPREAD: files go round the nodes rather than filling the first one
        task = ray.remote(num_cpus=1, max_retries=0, scheduling_strategy="SPREAD")(_ray_task)
        pending = {
            task.remote(item, record, attributes, max_points, tile_threshold, tile_points): i
            for i, item in enumerate(items)
        }
        entries: list[dict[str, Any] | None] = [None] * len(items)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    entry = ray.get(ref)
                except Exception as err:  # the worker itself died (killed, out of memory)
                    entry = {
                        "input": items[i].source.name,
                        "output": items[i].output.name,
                        "status": "failed",
                        "error": f"task failed: {one_line(err)}",
                    }
                entries[i] = entry
                if progress is not None:
                    progress(entry)
        cpus = cluster_cpus(ray)
    finally:
        if owned:
            ray.shutdown()  # stops a local Ray; on a cluster only this driver disconnects
    report = summarize([e for e in entries if e is not None], time.perf_counter() - started)
    report.update(
        ray_start_seconds=round(started - t, 3),
        cluster_cpus=cpus,
        address="cluster" if address or os.environ.get("RAY_ADDRESS") else "local",
        params=record,
    )
    if report_path is not None:
        path = Path(report_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(report, indent=1))
        tmp.replace(path)
    return report


def _ray_task(*args: Any) -> dict[str, Any]:
    """:func:`process_file` in a Ray worker; the entry also names the node that ran it."""
    import ray

    entry = process_file(*args)
    entry["node"] = ray.get_runtime_context().get_node_id()[:12]
    return entry


def summarize(entries: Iterable[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """Counts by status and throughput (files per minute of those done)."""
    files = list(entries)
    count = {s: sum(e["status"] == s for e in files) for s in ("done", "skipped", "failed")}
    rate = 60.0 * count["done"] / seconds if seconds > 0 else 0.0
    return {
        "files": files,
        **count,
        "nodes": len({e["node"] for e in files if e.get("node")}),
        "seconds": round(seconds, 3),
        "files_per_minute": round(rate, 2),
    }


def summary_line(report: dict[str, Any], report_path: str | os.PathLike[str]) -> str:
    """``batch: N files: D done, S skipped, F failed in T s (R files/min) → report``."""
    n = len(report["files"])
    return (
        f"batch: {n} files: {report['done']} done, {report['skipped']} skipped, "
        f"{report['failed']} failed in {report['seconds']:.1f} s "
        f"(+{report.get('ray_start_seconds', 0):.1f} s to start Ray) "
        f"({report['files_per_minute']:.1f} files/min) → {report_path}"
    )


# --------------------------------------------------------------------------- command line


def add_arguments(b) -> None:
    """The ``pcsnet batch`` arguments on the argparse (sub)parser ``b``."""
    b.add_argument("inputs", nargs="+", help="input clouds (any format pcsnet simplify reads)")
    b.add_argument("-o", "--out-dir", required=True, help="folder for outputs and the report")
    size = b.add_mutually_exclusive_group()
    size.add_argument("--points", type=int, help="output points M of every file")
    size.add_argument("--ratio", type=float, help="M / N (default 0.1)")
    b.add_argument("--mode", choices=MODES, default="uniform")
    add_saliency_argument(b)
    b.add_argument("--format", choices=POINT_FORMATS, default="ply")
    b.add_argument("--mesh", choices=MESH_FORMATS, help="also write <stem>-mesh.<ext>")
    b.add_argument("--model", help="ONNX model (default: the shipped uniform model)")
    add_stage_arguments(b, project=False)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument(
        "--address",
        default=None,
        help="Ray cluster address (default $RAY_ADDRESS; none: a local Ray on this machine)",
    )
    b.add_argument("--num-cpus", type=int, default=0, help="local Ray's cores (0: all)")
    b.add_argument("--max-points", type=int, default=50_000_000, help="refuse larger inputs")
    b.add_argument("--attributes", choices=ATTRIBUTES, default="keep")
    b.add_argument(
        "--tile-threshold",
        type=int,
        default=TILE_THRESHOLD,
        help="inputs with more points are simplified as spatial tiles",
    )
    b.add_argument("--tile-points", type=int, default=TILE_POINTS, help="core points per tile")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--json", action="store_true", help="print the report as JSON")


def cmd_batch(args) -> int:
    """Run ``pcsnet batch``; exit code 0 when no file failed, 1 otherwise."""
    import sys

    if not 0 <= args.seed < 2**32:
        raise ParameterError(f"--seed must be in [0, 2^32 - 1], got {args.seed}")
    if args.points is not None and args.points < 1:
        raise ParameterError(f"--points must be at least 1, got {args.points}")
    if args.ratio is not None and not 0 < args.ratio < 1:
        raise ParameterError(f"--ratio must be in (0, 1), got {args.ratio}")
    if args.num_cpus < 0:
        raise ParameterError(f"--num-cpus must be 0 (all) or more, got {args.num_cpus}")
    if args.tile_points < 1000:
        raise ParameterError(f"--tile-points must be at least 1000, got {args.tile_points}")
    if args.tile_threshold < 1:
        raise ParameterError(f"--tile-threshold must be at least 1, got {args.tile_threshold}")
    ratio = args.ratio if args.points is None else None
    if args.points is None and ratio is None:
        ratio = 0.1
    params = SimplifyParams(
        points=args.points,
        ratio=ratio,
        mode=args.mode,
        saliency=args.saliency,
        mesh=args.mesh is not None,
        model=str(Path(args.model).resolve()) if args.model else None,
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
        seed=args.seed,
        threads=1,  # one core per task: Ray runs one task per core
    )
    params.check()
    items = plan(args.inputs, args.out_dir, args.format, args.mesh)
    items = [
        BatchItem(i.source.resolve(), i.output.resolve(), i.mesh and i.mesh.resolve())
        for i in items
    ]
    report_path = Path(args.out_dir) / REPORT_NAME
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(items), file=sys.stderr, unit="file", desc="batch")

    def progress(entry: dict[str, Any]) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{entry['input']}: {entry['status']}")
        if entry["status"] == "failed":
            print(f"pcsnet: {entry['input']}: failed: {entry['error']}", file=sys.stderr)

    try:
        report = run_batch(
            items,
            params,
            address=args.address,
            num_cpus=args.num_cpus or None,
            attributes=args.attributes,
            max_points=args.max_points,
            tile_threshold=args.tile_threshold,
            tile_points=args.tile_points,
            report_path=report_path,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(report, indent=1))
    print(summary_line(report, report_path))
    return 1 if report["failed"] else 0
