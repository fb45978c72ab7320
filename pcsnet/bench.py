"""``pcsnet bench``: the network and every baseline side by side on the same clouds.

Quality: for each mesh of a manifest split, the GT mesh is put in its unit sphere, 150K
i.i.d. surface samples get Gaussian noise of std σ (fraction of the radius), every method
simplifies them to 10% (15K), the result is meshed with Co3Ne (MS brings its own mesh) and
scored with :func:`pcsnet.metrics.evaluate`; ``saliency_ratio`` says where the points go: the
mean coarse saliency of the clean cloud at the output points over its mean over the clean
cloud (1: spread like the input; above 1: concentrated on detail, as adaptive mode wants).
Scan-like input (``scans``: noise levels of :func:`pcsnet.scanner.scan`) replaces the i.i.d.
samples by a virtual range scan of the same GT mesh; those rows carry ``input = "scan"``.
Real scans (no GT): :func:`real_scans` reports what can be measured without one. Speed: the
same methods on larger clouds, seconds per stage. Results go to ``OUT/results.md`` and raw
JSON beside it.

Methods: ``pcsnet`` (shipped model), ``pcsnet@PATH`` (another ONNX model), and the
baselines ``fps random voxel pdisk wlop jetwlop ms``; any of them followed by pipeline
settings such as ``,project=jet``.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.pipeline import SALIENCY_POINTS, SimplifyParams, simplify
from pcsnet.saliency import coarse_saliency
from pcsnet.sampling import sample_surface, spacing_cv, unit_sphere_frame

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEFAULT_METHODS = ["pcsnet", "fps", "random", "voxel", "pdisk", "wlop", "jetwlop", "ms"]
METRIC_KEYS = ["chamfer", "hausdorff", "p2f", "G", "theta_avg", "pct_under_30"]
HEALTH_KEYS = ["components", "holes", "boundary_edges", "non_manifold_edges"]
ANCHOR = "jetwlop"  # the classical pipeline every method is judged against


def _method_params(method: str, m: int, seed: int, mesh: bool, threads: int = 0) -> SimplifyParams:
    """``pcsnet`` or ``pcsnet@MODEL.onnx``, optionally followed by pipeline settings such as
    ``,oversample=1.5``, ``,resample=false`` or ``,mode=adaptive``; or a baseline name."""
    name, *options = method.split(",")
    extra: dict = {}
    for opt in options:
        key, value = opt.split("=", 1)
        kind = type(getattr(SimplifyParams(), key))
        if kind is bool:
            extra[key] = value.lower() == "true"
        elif kind in (int, float):
            extra[key] = kind(value)
        else:
            extra[key] = value
    if name.startswith("pcsnet"):
        model = name.split("@", 1)[1] if "@" in name else None
        extra.setdefault("threads", threads)
        return SimplifyParams(points=m, method="pcsnet", model=model, seed=seed, mesh=mesh, **extra)
    return SimplifyParams(points=m, method=name, seed=seed, mesh=mesh and name != "ms", **extra)


def run_method(
    method: str, cloud: np.ndarray, m: int, seed: int, mesh: bool = True, threads: int = 0
):
    """(points, mesh vertices, faces, timings) of one method on ``cloud : (N, 3)``."""
    t = time.perf_counter()
    if method == "ms" and mesh:
        from pcsnet.baselines import ms_reconstruct

        res = ms_reconstruct(cloud, m, seed)
        total = time.perf_counter() - t
        return res.points, res.vertices, res.faces, {"simplify+mesh": total, "total": total}
    r = simplify(cloud, _method_params(method, m, seed, mesh, threads))
    return r.points, r.mesh_vertices, r.faces, r.timings


def manifest_meshes(data: Path, split: str) -> list[Path]:
    with open(data / "manifest.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["split"] == split and r["kind"] == "mesh"]
    return sorted(data / r["file"] for r in rows)


def quality(
    data: Path,
    split: str,
    methods: list[str],
    noises: list[float],
    limit: int | None,
    n_input: int = 150_000,
    ratio: float = 0.1,
    log=print,
    on_row=None,
    threads: int = 0,
    scans: list[float] = (),
    only: list[str] | None = None,
    features: bool = False,
    feature_samples: int = 100_000,
) -> list[dict]:
    """One row per (mesh, input, noise, method) with the six metrics, health and seconds;
    ``noises`` are Gaussian noise levels on i.i.d. samples (``input = "iid"``), ``scans``
    the noise levels of :func:`pcsnet.scanner.scan` clouds of the same meshes (``input =
    "scan"``, seeded by the mesh's index). ``only``: the mesh names (file stems) to run, of
    the first ``limit``; each keeps its index, so its clouds do not change. ``features``
    adds the feature measures of :func:`pcsnet.feature_metrics.feature_measures` (error on
    the GT's detail region, normals along sharp edges, thin-part share; on
    ``feature_samples`` dense GT samples) to each row.
    ``on_row(rows)`` is called after each row (the CLI saves partial results with it)."""
    from pcsnet.io import read_mesh
    from pcsnet.metrics import evaluate, point_to_face

    files = manifest_meshes(data, split)[: limit or None]
    rows = []
    for fi, f in enumerate(files):
        if only is not None and f.stem not in only:
            continue
        v, fc = read_mesh(f)
        v = unit_sphere_frame(v).forward(v)
        clean, _ = sample_surface(v, fc, n_input, seed=fi)
        # where the points go: the clean cloud's coarse saliency (the adaptive target)
        truth_sal = coarse_saliency(clean, SALIENCY_POINTS, seed=fi)
        clean_tree = cKDTree(clean)
        for kind, noise in [("iid", x) for x in noises] + [("scan", x) for x in scans]:
            if kind == "scan":
                from pcsnet.scanner import ScanParams, scan

                cloud = scan(v, fc, n_input, ScanParams(noise=noise), seed=fi)[0]
            else:
                rng = np.random.default_rng(1000 + fi)
                cloud = clean + rng.normal(0.0, noise, clean.shape) if noise > 0 else clean
            input_p2f = float(point_to_face(cloud, v, fc))
            m = int(round(ratio * n_input))
            for method in methods:
                try:
                    pts, mv, mf, timings = run_method(method, cloud, m, 0, threads=threads)
                    ev = evaluate(pts, mv, mf, v, fc, seed=0)
                    row = {k: ev[k] for k in METRIC_KEYS + HEALTH_KEYS}
                    row["spacing_cv"] = spacing_cv(pts)
                    near = clean_tree.query(pts, k=1, workers=-1)[1]
                    row["saliency_ratio"] = float(truth_sal[near].mean() / truth_sal.mean())
                    if features:
                        from pcsnet.feature_metrics import feature_measures

                        dense = feature_samples
                        row.update(feature_measures(pts, mv, mf, v, fc, cloud, n_dense=dense))
                    row["seconds"] = timings.get("total", float("nan"))
                    row["timings"] = {k: round(v, 4) for k, v in timings.items()}
                    row["error"] = ""
                except Exception as err:  # a failing method is a result, not a crash
                    row = {k: float("nan") for k in METRIC_KEYS + HEALTH_KEYS}
                    row.update(spacing_cv=float("nan"), saliency_ratio=float("nan"))
                    row.update(seconds=float("nan"), error=str(err)[:200])
                row.update(mesh=f.stem, input=kind, noise=noise, method=method)
                row["input_p2f"] = input_p2f
                rows.append(row)
                if on_row is not None:
                    on_row(rows)
                log(
                    f"[{fi + 1}/{len(files)}] {f.stem} {kind} σ={noise:g} {method:>8}: "
                    f"p2f {row['p2f']:.5f} Dc {row['chamfer']:.3e} G {row['G']:.3f} "
                    f"<30° {row['pct_under_30']:.1f}% comps {row['components']} "
                    f"{row['seconds']:.2f}s {row['error']}"
                )
    return rows


def manifest_scans(data: Path) -> list[Path]:
    """The real scans of the manifest (``kind = scan``), sorted by file name."""
    with open(data / "manifest.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["kind"] == "scan"]
    return sorted(data / r["file"] for r in rows)


def fit_distance(points: np.ndarray, cloud: np.ndarray, k: int = 48) -> float:
    """Mean distance of ``points : (M, 3)`` to the surface ``cloud : (N, 3)`` describes
    without a GT: to the weighted quadratic fit (:func:`pcsnet.project.project`) of the ``k``
    input points nearest each, in the input's unit-sphere frame. The projection stage
    moves points onto fits of this kind (at its own, noise-sized support), so this measure
    leans its way."""
    from pcsnet.project import project

    frame = unit_sphere_frame(cloud)
    unit, pts = frame.forward(cloud), frame.forward(points)
    return float(np.linalg.norm(project(pts, unit, k) - pts, axis=1).mean())


def real_scans(
    data: Path,
    methods: list[str],
    ratio: float = 0.1,
    max_points: int = 200_000,
    log=print,
    threads: int = 0,
) -> list[dict]:
    """One row per (real scan of at most ``max_points`` points, method): what can be said
    without a GT mesh: the Co3Ne mesh's components, holes, non-manifold edges, the points'
    spacing CV and :func:`fit_distance` to the input, and seconds."""
    from pcsnet.io import read_points
    from pcsnet.metrics import mesh_health

    rows = []
    for f in manifest_scans(data):
        cloud = read_points(f).points
        if len(cloud) > max_points:
            continue
        m = max(4, int(round(ratio * len(cloud))))
        for method in methods:
            row: dict = {"scan": f.stem, "points": int(len(cloud)), "method": method}
            try:
                pts, mv, mf, timings = run_method(method, cloud, m, 0, threads=threads)
                health = mesh_health(mv, mf)
                row.update({k: health[k] for k in ("components", "holes", "non_manifold_edges")})
                row.update(spacing_cv=spacing_cv(pts), fit_distance=fit_distance(pts, cloud))
                row.update(seconds=timings.get("total", float("nan")), error="")
            except Exception as err:  # a failing method is a result, not a crash
                row.update(error=str(err)[:200])
            rows.append(row)
            log(f"{f.stem} {method}: {row}")
    return rows


def real_scan_table(rows: list[dict], methods: list[str]) -> str:
    """Markdown: the mean of each real-scan measure per method, and failures."""
    cols = ["components", "holes", "non_manifold_edges", "spacing_cv", "fit_distance", "seconds"]
    out = ["| method | scans | " + " | ".join(cols) + " | failed |", "|" + "---|" * (len(cols) + 3)]
    for method in methods:
        mr = [r for r in rows if r["method"] == method]
        ok = [r for r in mr if not r["error"]]
        vals = [_fmt(float(np.mean([r[c] for r in ok]))) if ok else "–" for c in cols]
        out.append(f"| {method} | {len(ok)} | " + " | ".join(vals) + f" | {len(mr) - len(ok)} |")
    return "\n".join(out)


def speed(
    sizes: list[int],
    methods: list[str],
    log=print,
    threads: int = 0,
    repeats: int = 1,
    repeat_up_to: int = 200_000,
) -> list[dict]:
    """Per-stage seconds for each method on a torus cloud of each size (→ 10%), read and
    write through real files included. Clouds of at most ``repeat_up_to`` points are run
    ``repeats`` times, the methods taking turns (rows carry ``repeat``): single runs on this
    machine spread by ±10%."""
    import trimesh

    from pcsnet.io import read_points, write_mesh, write_points

    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            pts, _ = sample_surface(torus.vertices, torus.faces, n, seed=0)
            pts += np.random.default_rng(0).normal(0, 0.005, pts.shape)
            src = Path(tmp) / f"in{n}.ply"
            write_points(src, pts)
            runs = [
                (rep, method)
                for rep in range(repeats if n <= repeat_up_to else 1)
                for method in methods
            ]
            for rep, method in runs:
                if method in ("wlop", "ms") and n > 1_000_000:
                    if rep == 0:
                        rows.append({"n": n, "method": method, "skipped": "slower than the budget"})
                    continue
                t = time.perf_counter()
                cloud = read_points(src).points
                read_s = time.perf_counter() - t
                try:
                    p, mv, mf, timings = run_method(method, cloud, n // 10, 0, threads=threads)
                except Exception as err:
                    rows.append({"n": n, "method": method, "skipped": str(err)[:200]})
                    continue
                t = time.perf_counter()
                write_points(Path(tmp) / "out.ply", p)
                if mf is not None:
                    write_mesh(Path(tmp) / "out_mesh.ply", mv, mf)
                write_s = time.perf_counter() - t
                row = {"n": n, "method": method, "repeat": rep, "read": read_s, "write": write_s}
                row.update(timings)
                row["end_to_end"] = read_s + timings["total"] + write_s
                rows.append(row)
                log(
                    f"speed n={n} {method}: {row['end_to_end']:.2f}s "
                    + json.dumps({k: round(v, 3) for k, v in timings.items()})
                )
    return rows


def matmul_peak(size: int = 1024, repeats: int = 10) -> float:
    """FLOP/s of one onnxruntime thread on a float32 ``size``³ MatMul (the engine and the
    core that run the model), best of ``repeats``: the compute-floor rate of
    :func:`patch_speed`."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("a", TensorProto.FLOAT, [size, size])
    y = helper.make_tensor_value_info("c", TensorProto.FLOAT, [size, size])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "a"], ["c"])], "peak", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    a = np.random.default_rng(0).random((size, size), dtype=np.float32)
    sess.run(None, {"a": a})
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, {"a": a})
        best = min(best, time.perf_counter() - t)
    return 2.0 * size**3 / best


def patch_speed(
    model_path: str | None = None, batches: tuple[int, ...] = (1, 2, 4, 8, 16), repeats: int = 3
) -> dict:
    """Milliseconds per patch of the network on one onnxruntime thread, on 64 real patches of
    a noisy torus cut as the pipeline cuts them and run as it runs them (best of ``repeats``
    passes per batch size; the frame turns included),
    against the compute floor: the model's FLOPs per patch at :func:`matmul_peak`."""
    import trimesh

    from pcsnet.patches import extract_patches, fps_seeds, voronoi_assign
    from pcsnet.runtime import load_model

    model = load_model(model_path, threads=1)
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)
    pts, _ = sample_surface(torus.vertices, torus.faces, 40_000, seed=0)
    pts += np.random.default_rng(0).normal(0, 0.005, pts.shape)
    seeds = fps_seeds(pts, 64, 0)
    batch = extract_patches(pts, pts[seeds], voronoi_assign(pts, pts[seeds]), model.n, 0)[0]
    model.run(batch[:4])
    per: dict[int, float] = {}
    for b in batches:
        best = float("inf")
        for _ in range(repeats):
            # as the pipeline runs it (pcsnet.runtime.run_lanes): the frame turns once for
            # all patches, then the graph batch by batch, then the turns back
            t = time.perf_counter()
            x, rot = model.prepare(batch, "simplified")
            y = [model.run_prepared(x[lo : lo + b], "simplified") for lo in range(0, len(x), b)]
            model.finish(np.concatenate(y), rot)
            best = min(best, (time.perf_counter() - t) / len(batch))
        per[b] = best * 1e3
    # the floor takes the best rate this engine reaches on a square MatMul (512³ runs faster
    # than 1024³ here: it stays in cache): the highest rate gives the lowest, strictest floor
    try:
        peaks = {size: matmul_peak(size, repeats) for size, repeats in ((512, 40), (1024, 10))}
    except ImportError:  # the MatMul probe is built with the onnx package (train extra)
        peaks = {}
    peak = max(peaks.values()) if peaks else float("nan")
    flops = float(model.meta.get("flops_per_patch", 0))
    floor_ms = flops / peak * 1e3 if peaks else float("nan")
    best_ms = min(per.values())
    return {
        "model": model.path.name,
        "floor_note": None
        if peaks
        else "no compute floor: its MatMul probe needs the onnx package (pip install "
        "'pcsnet[train]')",
        "flops_per_patch": flops,
        "peak_gflops": peak / 1e9,
        "peak_gflops_by_size": {size: rate / 1e9 for size, rate in peaks.items()},
        "floor_ms": floor_ms,
        "ms_per_patch": per,
        "ratio_to_floor": best_ms / floor_ms if floor_ms > 0 else float("nan"),
    }


def patch_speed_table(r: dict) -> str:
    cols = " | ".join(f"batch {b}" for b in r["ms_per_patch"])
    vals = " | ".join(f"{v:.2f}" for v in r["ms_per_patch"].values())
    return (
        f"| model | MFLOP per patch | one-thread MatMul peak (GFLOP/s) | floor (ms) | {cols} "
        "| best / floor |\n"
        + "|"
        + "---|" * (5 + len(r["ms_per_patch"]))
        + "\n"
        + f"| {r['model']} | {r['flops_per_patch'] / 1e6:.1f} | {_fmt(r['peak_gflops'])} | "
        f"{_fmt(r['floor_ms'])} | {vals} | {_fmt(r['ratio_to_floor'])} |"
        + (f"\n\n{r['floor_note']}" if r.get("floor_note") else "")
    )


def _fmt(x) -> str:
    if isinstance(x, float):
        if math.isnan(x):
            return "–"
        if math.isinf(x):
            return "∞"
        if abs(x) >= 100:
            return f"{x:.1f}"
        if abs(x) < 1e-2:
            return f"{x:.2e}"
        return f"{x:.3f}"
    return str(x)


def _levels(rows: list[dict]) -> list[tuple[str, float]]:
    """The (input, noise) levels of ``rows``: i.i.d. first, then scans, by noise. Rows saved
    before scan input existed count as i.i.d."""
    return sorted(
        {(r.get("input", "iid"), r["noise"]) for r in rows}, key=lambda x: (x[0] != "iid", x)
    )


def _label(level: tuple[str, float]) -> str:
    kind, noise = level
    return f"σ = {noise:g}" if kind == "iid" else f"scan, σ = {noise:g}"


def quality_table(rows: list[dict], methods: list[str]) -> str:
    """Markdown: mean of each metric over meshes, per input, noise level and method."""
    out = []
    for level in _levels(rows):
        sel = [r for r in rows if (r.get("input", "iid"), r["noise"]) == level]
        n_mesh = len({r["mesh"] for r in sel})
        inp = np.mean([r["input_p2f"] for r in sel])
        out.append(
            f"\n#### {_label(level)} ({n_mesh} meshes; p2f of the input: {_fmt(float(inp))})\n"
        )
        cols = METRIC_KEYS + ["spacing_cv", "saliency_ratio", "components", "holes", "seconds"]
        cols.append("failed")
        out.append("| method | " + " | ".join(cols) + " |")
        out.append("|" + "---|" * (len(cols) + 1))
        for method in methods:
            mr = [r for r in sel if r["method"] == method]
            ok = [r for r in mr if not r["error"]]
            vals = []
            for c in cols[:-1]:
                xs = [r[c] for r in ok if c in r and np.isfinite(r[c])]
                vals.append(_fmt(float(np.mean(xs))) if xs else "–")
            vals.append(str(len(mr) - len(ok)))
            out.append(f"| {method} | " + " | ".join(vals) + " |")
    return "\n".join(out)


def wins_losses(rows: list[dict], a: str, b: str) -> str:
    """Per-level count of meshes where method a beats b on each metric (lower is better,
    except G and theta_avg)."""
    lines = []
    higher = {"G", "theta_avg"}
    for level in _levels(rows):

        def of(method: str, level: tuple[str, float] = level) -> dict:
            return {
                r["mesh"]: r
                for r in rows
                if r["method"] == method
                and (r.get("input", "iid"), r["noise"]) == level
                and not r["error"]
            }

        ra, rb = of(a), of(b)
        common = sorted(set(ra) & set(rb))
        if not common:
            continue
        parts = []
        for k in METRIC_KEYS:
            wins = sum(
                (ra[m][k] > rb[m][k]) if k in higher else (ra[m][k] < rb[m][k]) for m in common
            )
            parts.append(f"{k} {wins}/{len(common)}")
        lines.append(f"- {_label(level)}: {a} better than {b} on " + ", ".join(parts))
    return "\n".join(lines)


def speed_table(rows: list[dict]) -> str:
    stages = [
        "read",
        "validate",
        "patch",
        "saliency",
        "infer",
        "merge",
        "relax",
        "simplify",
        "simplify+mesh",
        "mesh",
        "write",
        "end_to_end",
    ]
    out = [
        "| N → M | method | runs | " + " | ".join(stages) + " | end_to_end min–max |",
        "|" + "---|" * (len(stages) + 4),
    ]
    for r in speed_medians(rows):
        if "skipped" in r:
            out.append(f"| {r['n']} → {r['n'] // 10} | {r['method']} | skipped: {r['skipped']} |")
            continue
        out.append(
            f"| {r['n']} → {r['n'] // 10} | {r['method']} | {r['runs']} | "
            + " | ".join(_fmt(float(r[s])) if s in r else "" for s in stages)
            + f" | {_fmt(r['end_to_end_min'])}–{_fmt(r['end_to_end_max'])} |"
        )
    return "\n".join(out)


def speed_medians(rows: list[dict]) -> list[dict]:
    """One row per (size, method) of :func:`speed`'s rows: the median of each stage over the
    repeats, the run count and the end-to-end range, in first-seen order."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["n"], r["method"]), []).append(r)
    out = []
    for (n, method), rs in groups.items():
        ok = [r for r in rs if "skipped" not in r]
        if not ok:
            out.append(rs[0])
            continue
        keys = [k for k in ok[0] if isinstance(ok[0][k], float)]
        med = {k: float(np.median([r[k] for r in ok if k in r])) for k in keys}
        ends = [r["end_to_end"] for r in ok]
        out.append(
            {"n": n, "method": method, "runs": len(ok), **med}
            | {"end_to_end_min": min(ends), "end_to_end_max": max(ends)}
        )
    return out


def speed_ratios(rows: list[dict], method: str = "pcsnet") -> str:
    """Lines with ``method``'s median end-to-end time over each other method's, per size."""
    med = {(r["n"], r["method"]): r for r in speed_medians(rows) if "skipped" not in r}
    lines = []
    for n in dict.fromkeys(r["n"] for r in rows):
        if (n, method) not in med:
            continue
        mine = med[(n, method)]["end_to_end"]
        parts = [
            f"{m} {mine / r['end_to_end']:.3f}"
            for (nn, m), r in med.items()
            if nn == n and m != method
        ]
        lines.append(f"- {n} → {n // 10}: {method} {_fmt(mine)} s; ratio to " + ", ".join(parts))
    return "\n".join(lines)


def load_rows(paths: list[Path]) -> list[dict]:
    """Rows of several saved ``bench-quality-*.json`` files, in order. A (mesh, noise,
    method) found twice is an error: runs to merge must not overlap."""
    rows: list[dict] = []
    seen: set[tuple] = set()
    for p in paths:
        for r in json.loads(Path(p).read_text()):
            key = (r["mesh"], r.get("input", "iid"), r["noise"], r["method"])
            if key in seen:
                raise ValueError(f"{p}: row {key} is already in an earlier file")
            seen.add(key)
            rows.append(r)
    return rows


def quality_sections(rows: list[dict], methods: list[str], split: str) -> list[str]:
    """The quality table and each network's mesh-by-mesh count against the anchor
    (``jetwlop``) when it is there, else against WLOP."""
    out = [f"### Quality on the `{split}` split (150K → 15K, Co3Ne meshes)\n"]
    out.append(quality_table(rows, methods))
    present = {r["method"] for r in rows}
    anchor = ANCHOR if ANCHOR in present else "wlop" if "wlop" in present else None
    if anchor:
        for m in methods:
            if m != anchor and (m.startswith("pcsnet") or "project=" in m):
                out.append(
                    f"\n**{m} vs {anchor}, mesh by mesh**\n\n" + wins_losses(rows, m, anchor)
                )
    return out


def run_bench(args) -> None:
    """Entry of ``pcsnet bench`` (see the CLI for the arguments)."""
    from pcsnet.baselines import available_baselines

    data = Path(args.data) if args.data else DEFAULT_DATA
    methods = args.methods or [
        m for m in DEFAULT_METHODS if m.startswith("pcsnet") or m in available_baselines()
    ]
    noises = args.noise if args.noise is not None else [0.0, 0.01, 0.02]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    sections = []
    rows, srows = None, None  # plotted next to the tables at the end
    if getattr(args, "rows", None):
        rows = load_rows([Path(r) for r in args.rows])
        methods = args.methods or list(dict.fromkeys(r["method"] for r in rows))
        sections.extend(quality_sections(rows, methods, args.split))
    elif not args.skip_quality:
        if not (data / "manifest.csv").is_file():
            raise FileNotFoundError(f"no manifest.csv in {data}")
        raw = out / f"bench-quality-{args.split}.json"

        def save(rows: list[dict]) -> None:
            raw.write_text(json.dumps(rows, indent=1, default=float))

        rows = quality(
            data,
            args.split,
            methods,
            noises,
            args.limit,
            log=log,
            on_row=save,
            threads=args.threads,
            features=getattr(args, "features", False),
        )
        sections.extend(quality_sections(rows, methods, args.split))
    # --rows only rebuilds tables from saved rows: it measures nothing
    if not args.skip_speed and not getattr(args, "rows", None):
        sizes = args.speed_sizes or [150_000, 1_000_000]
        model_path = next(
            (m.split("@", 1)[1].split(",")[0] for m in methods if m.startswith("pcsnet@")), None
        )
        # per patch first, in a fresh process state: after the baselines have run in this
        # process the one-thread MatMul peak measured lower (96 against 130 GFLOP/s)
        per = patch_speed(model_path)
        (out / "bench-patch-speed.json").write_text(json.dumps(per, indent=1, default=float))
        srows = speed(sizes, methods, log=log, threads=args.threads, repeats=args.speed_repeats)
        (out / "bench-speed.json").write_text(json.dumps(srows, indent=1, default=float))
        sections.append("\n### Speed (seconds per stage, torus clouds, 10%; medians)\n")
        sections.append(speed_table(srows))
        network = next((m for m in methods if m.split("@")[0].split(",")[0] == "pcsnet"), None)
        if network:
            sections.append("\n" + speed_ratios(srows, network))
        sections.append("\n### Inference per patch (one thread) against the compute floor\n")
        sections.append(patch_speed_table(per))
    text = "\n".join(sections) + "\n"
    target = out / f"bench-{args.split}.md"
    target.write_text(text)
    from pcsnet.plots import write_bench_plots

    write_bench_plots(out, args.split, rows, srows, methods, log=log)
    print(text)
