"""``pcsnet`` command line: simplify, serve, bench.

Errors a user can cause end in one line on stderr and exit code 2; nothing is left half
written (all writes are atomic).
"""

from __future__ import annotations

import argparse
import json
import os
import stat
import sys
import time
from pathlib import Path

from pcsnet.errors import PcsnetError
from pcsnet.options import (
    ATTRIBUTES,
    MESH_FORMATS,
    MESHERS,
    METHODS,
    MODES,
    POINT_FORMATS,
    add_saliency_argument,
    add_stage_arguments,
    overall_progress,
)
from pcsnet.pipeline import SimplifyParams

POINT_OUTPUTS = tuple(f".{f}" for f in POINT_FORMATS)
MESH_OUTPUTS = tuple(f".{f}" for f in MESH_FORMATS)


def _version() -> str:
    from pcsnet import __version__

    return __version__


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pcsnet", description="PCS-Net point-cloud simplification")
    p.add_argument("--version", action="version", version=f"pcsnet {_version()}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simplify", help="simplify a point cloud (and mesh it)")
    s.add_argument(
        "input", help="input cloud: .ply .xyz .txt .pts .csv .obj .off .pcd .npy .las .laz"
    )
    s.add_argument(
        "-o", "--output", required=True, help=f"output points ({' '.join(POINT_OUTPUTS)})"
    )
    size = s.add_mutually_exclusive_group()
    size.add_argument("--points", type=int, help="number of output points M")
    size.add_argument("--ratio", type=float, help="M / N (default 0.1)")
    s.add_argument("--mode", choices=MODES, default="uniform")
    add_saliency_argument(s)
    s.add_argument("--method", choices=METHODS, default="pcsnet", help="network or a baseline")
    s.add_argument(
        "--mesh", help=f"also write a mesh of the output points ({' or '.join(MESH_OUTPUTS)})"
    )
    s.add_argument("--mesher", choices=MESHERS, default="co3ne")
    s.add_argument("--model", help="ONNX model (default: the shipped models/pcsnet-uniform.onnx)")
    add_stage_arguments(s)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument(
        "--threads",
        type=int,
        default=0,
        help="parallel one-thread inference runs (0: one per core)",
    )
    s.add_argument("--max-points", type=int, default=50_000_000, help="refuse larger inputs")
    s.add_argument(
        "--strict", action="store_true", help="refuse NaN/Inf points instead of dropping"
    )
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true", help="print the result's metadata as JSON")
    s.add_argument("--preview", help="also draw input, output and mesh into a .png (.[viz] extra)")
    s.add_argument(
        "--attributes",
        choices=ATTRIBUTES,
        default="keep",
        help="keep (default): each output point takes the colour, intensity, classification "
        "and other fields of its nearest input point, plus an oriented normal; drop: x y z only",
    )

    v = sub.add_parser("serve", help="run the HTTP service")
    v.add_argument("--host", default=None, help="default $PCSNET_HOST or 127.0.0.1")
    v.add_argument("--port", type=int, default=None, help="default $PCSNET_PORT or 8000")

    b = sub.add_parser("bench", help="speed and quality benchmark against the baselines")
    b.add_argument("--data", help="shared data folder (default ../shared/data)")
    b.add_argument("--methods", nargs="+", default=None, help="methods to compare")
    b.add_argument(
        "--noise", nargs="+", type=float, default=None, help="noise levels (fraction of radius)"
    )
    b.add_argument("--out", default="docs", help="folder for results.md and raw JSON")
    b.add_argument("--split", default="test", help="manifest split for the quality table")
    b.add_argument("--limit", type=int, default=None, help="use only the first N meshes")
    b.add_argument("--speed-sizes", nargs="*", type=int, default=None, help="input sizes for speed")
    b.add_argument(
        "--speed-repeats",
        type=int,
        default=5,
        help="runs of each method on clouds of up to 200K points (medians are reported)",
    )
    b.add_argument("--skip-speed", action="store_true")
    b.add_argument(
        "--threads",
        type=int,
        default=0,
        help="parallel one-thread inference runs (0: one per core)",
    )
    b.add_argument("--skip-quality", action="store_true")
    b.add_argument(
        "--features",
        action="store_true",
        help="also measure the error on the GT's detail region, normals along sharp edges and "
        "the thin-part share (pcsnet.feature_metrics; about 20 s per row)",
    )
    b.add_argument(
        "--rows",
        nargs="+",
        default=None,
        help="build the quality table from saved bench-quality-*.json rows (several runs of the "
        "same split merged) instead of running it",
    )

    from pcsnet.batch import add_arguments as add_batch_arguments

    add_batch_arguments(sub.add_parser("batch", help="simplify many files as Ray tasks"))
    return p


class _Bar:
    """tqdm bar over pipeline stages (stage name + fraction), on stderr; the stages' order
    and weights are those of ``method`` in ``mode`` (pcsnet.options.STAGES)."""

    def __init__(self, enabled: bool, method: str = "pcsnet", mode: str = "uniform") -> None:
        self.bar = None
        self.method, self.mode = method, mode
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=100, file=sys.stderr, unit="%", leave=False, desc="read")

    def __call__(self, stage: str, fraction: float) -> None:
        if self.bar is None:
            return
        overall = overall_progress(self.method, self.mode, stage, fraction)
        self.bar.set_description(stage)
        if overall is not None:  # an unnamed stage keeps the bar where it is
            self.bar.n = round(100 * overall, 1)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _check_output(path: str, allowed: tuple[str, ...], what: str) -> Path:
    p = Path(path)
    if p.suffix.lower() not in allowed:
        raise PcsnetError(f"{what} must end in {' or '.join(allowed)}: {p.name}")
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def _check_simplify_args(args: argparse.Namespace) -> None:
    """Numbers in range, and an input that is a regular file other than the outputs: a FIFO
    would block the read, a device (``/dev/zero``) never ends, an output equal to the input
    would overwrite it."""
    if not 0 <= args.seed < 2**32:
        raise PcsnetError(f"--seed must be in [0, 2^32 - 1], got {args.seed}")
    if args.threads < 0:
        raise PcsnetError(f"--threads must be 0 (one per core) or more, got {args.threads}")
    if args.points is not None and args.points < 1:
        raise PcsnetError(f"--points must be at least 1, got {args.points}")
    if args.ratio is not None and not 0 < args.ratio < 1:
        raise PcsnetError(f"--ratio must be in (0, 1), got {args.ratio}")
    if not 0 <= args.relax <= 100:
        raise PcsnetError(f"--relax must be in [0, 100] iterations, got {args.relax}")
    if args.max_points < 1:
        raise PcsnetError(f"--max-points must be at least 1, got {args.max_points}")
    source = Path(args.input)
    if not source.exists():
        return  # the reader says "not found" in its own words
    mode = source.stat().st_mode
    if not stat.S_ISREG(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else None
        kind = kind or ("a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "special")
        raise PcsnetError(f"input {source.name} is not a regular file ({kind})")
    outputs = [("-o", args.output), ("--mesh", args.mesh)]
    for flag, out in outputs:
        if out and Path(out).exists() and os.path.samefile(source, out):
            raise PcsnetError(f"{flag} {Path(out).name} is the input file; choose another output")
    if args.mesh and Path(args.mesh).resolve() == Path(args.output).resolve():
        raise PcsnetError(f"--mesh and -o are the same file: {Path(args.output).name}")


def cmd_simplify(args: argparse.Namespace) -> int:
    from pcsnet.allocator import keep_freed_memory
    from pcsnet.io import read_points
    from pcsnet.pipeline import simplify

    _check_simplify_args(args)
    keep_freed_memory()  # one job in a process of its own: reuse freed memory
    out = _check_output(args.output, POINT_OUTPUTS, "output")
    mesh_out = _check_output(args.mesh, MESH_OUTPUTS, "--mesh") if args.mesh else None
    preview = _check_output(args.preview, (".png",), "--preview") if args.preview else None
    if preview is not None:
        from pcsnet.preview import require_matplotlib

        require_matplotlib()  # say what is missing before the work, not after it
    ratio = args.ratio if args.points is None and args.ratio is not None else None
    if args.points is None and args.ratio is None:
        ratio = 0.1
    params = SimplifyParams(
        points=args.points,
        ratio=ratio,
        method=args.method,
        mode=args.mode,
        saliency=args.saliency,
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
        project=args.project,
        mesh=mesh_out is not None,
        mesher=args.mesher,
        model=args.model,
        seed=args.seed,
        threads=args.threads,
    )
    params.check()
    show = not args.quiet and sys.stderr.isatty()
    bar = _Bar(show, params.method, params.mode)
    t = time.perf_counter()
    cloud = read_points(
        args.input,
        max_points=args.max_points,
        min_points=1,
        on_nonfinite="error" if args.strict else "drop",
    )
    read_s = time.perf_counter() - t
    try:
        result = simplify(cloud.points, params, bar)
    finally:
        bar.close()
    result.timings["read"] = read_s
    result.meta["nonfinite_dropped"] = cloud.dropped_nonfinite
    t = time.perf_counter()
    _write_outputs(args.attributes, cloud, result, out, mesh_out)
    result.timings["write"] = time.perf_counter() - t
    if preview is not None:
        from pcsnet.preview import render_preview

        render_preview(preview, cloud.points, result.points, result.faces, result.mesh_vertices)
    if args.json:
        print(json.dumps({"meta": result.meta, "timings": result.timings}, indent=1, default=str))
    else:
        extra = f", {len(result.faces)} faces → {mesh_out}" if mesh_out is not None else ""
        extra += f", preview → {preview}" if preview is not None else ""
        notes = []
        if cloud.dropped_nonfinite:
            notes.append(f"{cloud.dropped_nonfinite} NaN/Inf points dropped")
        if result.meta.get("duplicates_removed"):
            notes.append(f"{result.meta['duplicates_removed']} duplicate points removed")
        note = f" ({'; '.join(notes)})" if notes else ""
        print(
            f"{len(cloud.points)} → {len(result.points)} points → {out}{extra} "
            f"in {result.timings['total'] + read_s + result.timings['write']:.2f} s{note}"
        )
    return 0


def _write_outputs(mode: str, cloud, result, out: Path, mesh_out: Path | None) -> None:
    """Write the points (and mesh) with the input's attributes carried; one stderr line
    names what was kept and what was dropped."""
    from pcsnet.attributes import write_outputs

    line = write_outputs(cloud, result, mode, out, mesh_out)
    print(f"pcsnet: {line}", file=sys.stderr)


def cmd_serve(args: argparse.Namespace) -> int:
    from service.main import serve

    serve(args.host, args.port)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from pcsnet.bench import run_bench

    try:
        import trimesh  # noqa: F401 - the bench loads its meshes with it
    except ImportError:
        print("pcsnet bench needs the bench extra: pip install 'pcsnet[bench]'", file=sys.stderr)
        return 2
    run_bench(args)
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from pcsnet.batch import cmd_batch as run

    return run(args)


def _name(path: object) -> str:
    return Path(str(path)).name if path else ""


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    handlers = {
        "simplify": cmd_simplify,
        "serve": cmd_serve,
        "bench": cmd_bench,
        "batch": cmd_batch,
    }
    try:
        return handlers[args.command](args)
    except PcsnetError as err:
        print(f"pcsnet: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(
            # the file's name: where it lies is the user's own argument, not news to them
            f"pcsnet: error: {err.strerror or err}: {_name(err.filename)}".rstrip(": "),
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("pcsnet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
