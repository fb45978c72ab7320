"""Accuracy across the noise range against the classical pipeline (jet smoothing + WLOP).

Runs :func:`pcsnet.bench.quality` on a split at i.i.d. noise levels and scan-like input,
saves the rows, and prints the headline table: per level, the mean of each metric for the
pipeline, the network alone (``project=none``) and the anchor (``jetwlop``), and the number
of meshes where the pipeline beats the anchor. ``--real N`` adds the real scans of at most N
points (no GT: mesh health, spacing, distance to a local fit of the input); ``--torus`` the
small-input case (a clean torus of 2,000 points → 150: median distance to the torus in tube
radii); ``--speed`` the 150K → 15K end-to-end times with the mesh; ``--rows`` rebuilds the
tables from saved rows.

    .venv/bin/python bench/noise_range.py --split val --meshes a b --out /tmp/nr
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcsnet import bench  # noqa: E402

PIPELINE, NETWORK, ANCHOR = "pcsnet", "pcsnet,project=none", "jetwlop"
SHOWN = [
    ("p2f", 1e-4, "p2f (1e-4)"),
    ("chamfer", 1e-5, "D_c (1e-5)"),
    ("hausdorff", 1e-3, "D_h (1e-3)"),
    ("G", 1.0, "G"),
    ("theta_avg", 1.0, "θ_avg (°)"),
    ("pct_under_30", 1.0, "% < 30°"),
    ("components", 1.0, "components"),
    ("holes", 1.0, "holes"),
]
HIGHER = {"G", "theta_avg"}


def headline(rows: list[dict], methods: list[str]) -> str:
    """Markdown: one block of lines per (input, noise) level."""
    head = ["level", "metric", *methods, f"{PIPELINE} better than {ANCHOR} on"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for level in bench._levels(rows):
        sel = [r for r in rows if (r.get("input", "iid"), r["noise"]) == level and not r["error"]]
        by = {m: {r["mesh"]: r for r in sel if r["method"] == m} for m in methods}
        common = sorted(set.intersection(*(set(v) for v in by.values() if v)))
        for key, unit, label in SHOWN:
            vals = []
            for m in methods:
                xs = [by[m][x][key] for x in common if x in by[m]]
                vals.append(f"{np.mean(xs) / unit:.3g}" if xs else "–")
            wins = ""
            if by.get(PIPELINE) and by.get(ANCHOR):
                a, b = by[PIPELINE], by[ANCHOR]
                if key in HIGHER:
                    n = sum(a[x][key] > b[x][key] for x in common)
                else:
                    n = sum(a[x][key] < b[x][key] for x in common)
                ties = sum(a[x][key] == b[x][key] for x in common)
                wins = f"{n} of {len(common)}" + (f" ({ties} equal)" if ties else "")
            name = f"{bench._label(level)} ({len(common)})"
            out.append(f"| {name} | {label} | " + " | ".join(vals) + f" | {wins} |")
    return "\n".join(out)


def small_torus(methods: list[str], n: int = 2000, m: int = 150, seed: int = 0) -> list[dict]:
    """Median and 90th-percentile distance to a clean torus (major 1, tube 0.35) of ``m``
    points simplified from ``n`` i.i.d. samples, in tube radii."""
    import trimesh

    from pcsnet.sampling import sample_surface

    major, tube = 1.0, 0.35
    torus = trimesh.creation.torus(
        major_radius=major, minor_radius=tube, major_sections=96, minor_sections=48
    )
    cloud, _ = sample_surface(torus.vertices, torus.faces, n, seed=seed)
    rows = []
    for method in methods:
        pts = bench.run_method(method, cloud, m, seed, mesh=False)[0]
        ring = np.hypot(np.hypot(pts[:, 0], pts[:, 1]) - major, pts[:, 2])
        d = np.abs(ring - tube) / tube
        rows.append(
            {"method": method, "median": float(np.median(d)), "p90": float(np.quantile(d, 0.9))}
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", default="test")
    ap.add_argument("--meshes", nargs="*", default=None, help="mesh names (default: all)")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--methods", nargs="+", default=[PIPELINE, NETWORK, ANCHOR, "wlop"])
    ap.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.005, 0.01, 0.02])
    ap.add_argument("--scan", nargs="*", type=float, default=[0.005, 0.01])
    ap.add_argument("--torus", action="store_true")
    ap.add_argument("--speed", type=int, default=0, help="repeats of the 150K speed run")
    ap.add_argument("--real", type=int, default=0, help="real scans of at most this many points")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rows", nargs="*", default=None, help="saved rows to rebuild from")
    ap.add_argument("--out", default="/tmp/noise_range")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = []
    if args.rows:
        rows = bench.load_rows([Path(p) for p in args.rows])
    elif args.noise or args.scan:
        raw = out / f"rows-{args.split}.json"
        rows = bench.quality(
            bench.DEFAULT_DATA,
            args.split,
            args.methods,
            args.noise,
            args.limit,
            log=lambda msg: print(msg, file=sys.stderr, flush=True),
            on_row=lambda r: raw.write_text(json.dumps(r, indent=1, default=float)),
            threads=args.threads,
            scans=args.scan,
            only=args.meshes,
        )
    else:
        rows = []
    if rows:
        methods = list(dict.fromkeys(r["method"] for r in rows))
        shown = [m for m in methods if m in args.methods] or methods
        text.append(f"### {args.split}: headline (means over meshes)\n")
        text.append(headline(rows, shown))
        text += bench.quality_sections(rows, methods, args.split)
    if args.real:
        real = bench.real_scans(
            bench.DEFAULT_DATA,
            args.methods,
            max_points=args.real,
            log=lambda msg: print(msg, file=sys.stderr, flush=True),
            threads=args.threads,
        )
        (out / "real.json").write_text(json.dumps(real, indent=1, default=float))
        n = len({r["scan"] for r in real})
        text.append(f"\n### Real scans of at most {args.real} points ({n}), 10%, no GT\n")
        text.append(bench.real_scan_table(real, args.methods))
    if args.torus:
        tr = small_torus(args.methods)
        (out / "torus.json").write_text(json.dumps(tr, indent=1))
        text.append("\n### Clean torus, 2,000 → 150: distance to the surface (tube radii)\n")
        text.append("| method | median | 90th percentile |\n|---|---|---|")
        text += [f"| {r['method']} | {r['median']:.4f} | {r['p90']:.4f} |" for r in tr]
    if args.speed:
        srows = bench.speed(
            [150_000],
            args.methods,
            threads=0,
            repeats=args.speed,
            log=lambda msg: print(msg, file=sys.stderr, flush=True),
        )
        (out / "speed.json").write_text(json.dumps(srows, indent=1, default=float))
        text.append("\n### Speed, 150K → 15K with the mesh (torus, medians)\n")
        text.append(bench.speed_table(srows))
        text.append("\n" + bench.speed_ratios(srows, PIPELINE))
    report = "\n".join(text) + "\n"
    (out / f"noise-range-{args.split}.md").write_text(report)
    print(report)


if __name__ == "__main__":
    main()
