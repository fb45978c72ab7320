"""The benchmark's pictures, written next to its tables: quality against noise for every
method (``bench-quality-SPLIT.png``) and end-to-end time against input size
(``bench-speed.png``). They read the rows of :func:`pcsnet.bench.quality` and
:func:`pcsnet.bench.speed` as saved in the bench's JSON files.

matplotlib is optional (``pip install -e .[viz]``): without it the bench writes its tables
and says in one line that the plots were left out."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

# (row key, axis label, log scale); lower is better except G
QUALITY_PANELS = [
    ("chamfer", "Chamfer distance D_c", True),
    ("hausdorff", "Hausdorff distance D_h", True),
    ("p2f", "point-to-surface p2f", True),
    ("G", "triangle quality G (1 = equilateral)", False),
    ("pct_under_30", "% triangles with min angle < 30°", False),
    ("spacing_cv", "spacing CV (0 = regular)", False),
]


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=110, layout="constrained")


def _save(fig, path: Path) -> Path:
    """Atomic write: a sibling file, then a rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _styles(methods: Sequence[str]) -> dict[str, dict]:
    """One colour per method; the network's variants drawn solid, baselines dashed."""
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(methods) <= 10 else "tab20"]
    return {
        m: {
            "color": cmap(i % cmap.N),
            "linestyle": "-" if m.startswith("pcsnet") else "--",
            "marker": "o",
            "markersize": 4,
        }
        for i, m in enumerate(methods)
    }


def quality_plot(rows: list[dict], path: str | Path, methods: Sequence[str] | None = None) -> Path:
    """Six panels (Chamfer, Hausdorff, p2f, G, % < 30°, spacing CV), each the mean over meshes
    at every noise level σ, one line per method of ``methods`` (default: every method in
    ``rows``, first seen first). Failed rows are left out of the means and counted in the
    legend."""
    path = Path(path)
    methods = list(methods or dict.fromkeys(r["method"] for r in rows))
    noises = sorted({r["noise"] for r in rows})
    styles = _styles(methods)
    fig = _figure(14.0, 7.4)
    axes = fig.subplots(2, 3).ravel()
    for ax, (key, label, log) in zip(axes, QUALITY_PANELS, strict=True):
        for m in methods:
            ys = []
            for noise in noises:
                vals = [
                    r[key]
                    for r in rows
                    if r["method"] == m
                    and r["noise"] == noise
                    and not r.get("error")
                    and isinstance(r.get(key), int | float)
                    and math.isfinite(r[key])
                ]
                ys.append(float(np.mean(vals)) if vals else np.nan)
            ax.plot([100 * n for n in noises], ys, **styles[m])
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("noise σ (% of the radius)")
        ax.set_xticks([100 * n for n in noises])
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    labels = []
    for m in methods:
        failed = sum(1 for r in rows if r["method"] == m and r.get("error"))
        labels.append(f"{m} ({failed} failed)" if failed else m)
    handles = [axes[0].lines[i] for i in range(len(methods))]
    n_mesh = len({r["mesh"] for r in rows})
    fig.legend(handles, labels, loc="outside right upper", fontsize=8, frameon=False)
    fig.suptitle(f"Quality against noise: mean over {n_mesh} meshes", fontsize=12)
    return _save(fig, path)


def speed_plot(rows: list[dict], path: str | Path) -> Path:
    """End-to-end seconds (median over repeats) against input points N, log–log, one line
    per method; sizes where a method was skipped have no point."""
    path = Path(path)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    styles = _styles(methods)
    fig = _figure(7.6, 5.0)
    ax = fig.subplots()
    for m in methods:
        sizes = sorted({r["n"] for r in rows if r["method"] == m and "skipped" not in r})
        med = [
            float(np.median([r["end_to_end"] for r in rows if r["method"] == m and r["n"] == n]))
            for n in sizes
        ]
        ax.plot(sizes, med, label=m, **styles[m])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("input points N (output 10%)")
    ax.set_ylabel("end-to-end seconds (read, simplify, mesh, write)")
    ax.set_title("Time against N (torus clouds; medians)", fontsize=11)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, frameon=False)
    return _save(fig, path)


def write_bench_plots(
    out: str | Path,
    split: str,
    quality_rows: list[dict] | None,
    speed_rows: list[dict] | None,
    methods: Sequence[str] | None = None,
    log: Callable[[str], None] = print,
) -> list[Path]:
    """Write ``OUT/bench-quality-SPLIT.png`` and ``OUT/bench-speed.png`` for the rows given
    (None or empty: that plot is not drawn); return the paths written. Without matplotlib it
    logs one line and writes nothing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        log("bench: plots left out: they need matplotlib (pip install -e .[viz])")
        return []
    out = Path(out)
    written = []
    if quality_rows:
        written.append(quality_plot(quality_rows, out / f"bench-quality-{split}.png", methods))
    if speed_rows and any("skipped" not in r for r in speed_rows):
        written.append(speed_plot(speed_rows, out / "bench-speed.png"))
    for p in written:
        log(f"bench: plot → {p}")
    return written
