"""The projection's blend against the guard it replaced, on the val meshes: p2f of the
network's merged output projected and then relaxed on the fits (30 iterations), for

- ``guard``: the projection at commit 6b0ad31 (the large fit refused where it landed beyond
  the median gap plus 3 robust deviations from the small one), loaded from git;
- ``blend1``: the blend in one pass (``REPASS_SCALE`` = inf);
- ``blend``: the shipped projection (a second pass where the first one's variance scale
  exceeds ``REPASS_SCALE``).

.venv/bin/python experiments/stages/blend.py --noise 0.005 0.01 0.02 [--meshes fish ...]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from variants import val_clouds  # noqa: E402

import pcsnet.project as pj  # noqa: E402
from pcsnet.metrics import point_to_surface_distances  # noqa: E402
from pcsnet.relax import relax  # noqa: E402

GUARD_COMMIT = "6b0ad31"


def guard_module():
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{GUARD_COMMIT}:pcsnet/project.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp()) / "project_guard.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("project_guard", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["project_guard"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--noise", nargs="+", type=float, default=[0.005, 0.01, 0.02])
    ap.add_argument("--out", default="/tmp/blend.json")
    a = ap.parse_args()
    guard = guard_module()
    rows = []
    for name, v, fc, cloud, noise, q in val_clouds(a.meshes, a.noise):
        row = {"mesh": name, "noise": noise}
        for label in ("guard", "blend1", "blend"):
            if label == "guard":
                out, meta, fits = guard.project_auto(q, cloud, with_fits=True)
            else:
                repass = pj.REPASS_SCALE
                pj.REPASS_SCALE = float("inf") if label == "blend1" else repass
                try:
                    out, meta, fits = pj.project_auto(q, cloud, with_fits=True)
                finally:
                    pj.REPASS_SCALE = repass
                row[f"{label}_scale"] = meta["blend_scale"]
                row[f"{label}_passes"] = meta["passes"]
            relaxed = relax(out, iterations=30, surfaces=fits.surfaces())
            row[f"{label}_projected"] = float(point_to_surface_distances(out, v, fc).mean())
            row[label] = float(point_to_surface_distances(relaxed, v, fc).mean())
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps(rows, indent=1))
    for noise in a.noise:
        sel = [r for r in rows if r["noise"] == noise]
        g, b1, b = (np.array([r[k] for r in sel]) for k in ("guard", "blend1", "blend"))
        print(
            f"σ = {noise:g}: {len(sel)} meshes, mean p2f (1e-4) guard {g.mean() * 1e4:.2f}, "
            f"blend one pass {b1.mean() * 1e4:.2f} (better on {(b1 < g).sum()}), "
            f"blend {b.mean() * 1e4:.2f} (better on {(b < g).sum()})"
        )


if __name__ == "__main__":
    main()
