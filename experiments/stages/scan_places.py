"""Where jetwlop's lower p2f on scan-like clouds comes from: its error measured where the
shipped pipeline's points are (the mean over the 8 jetwlop points nearest each of ours)
beside its own mean and ours, on the scan-like clouds of a split's meshes. jetwlop's points follow
the scan's density, highest at near range where the noise is lowest; ours are even.

.venv/bin/python experiments/stages/scan_places.py --scan 0.005 0.01 [--split test]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from seek_stages import stages  # noqa: E402
from variants import keep_row, scan_clouds  # noqa: E402

from pcsnet.metrics import point_to_surface_distances  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scan", nargs="+", type=float, default=[0.005, 0.01])
    ap.add_argument("--split", default="val")
    ap.add_argument("--cache", default="/tmp/stage-cache-current")
    ap.add_argument("--out", default="/tmp/scan-places-val.json")
    a = ap.parse_args()
    variants.CACHE = Path(a.cache)
    rows = []
    for name, v, fc, cloud, noise, q in scan_clouds(a.scan, split=a.split):
        ours, jw = stages(q, cloud), variants.jetwlop(q, cloud)
        do, dj = (point_to_surface_distances(x, v, fc) for x in (ours, jw))
        local = dj[cKDTree(jw).query(ours, k=8, workers=-1)[1]].mean(axis=1)
        row = {"mesh": name, "noise": noise, "ours": do.mean(), "jetwlop": dj.mean()}
        row["jetwlop_at_ours"] = float(local.mean())
        keep_row(rows, row)
    Path(a.out).write_text(json.dumps(rows, indent=1))
    for noise in a.scan:
        r = [x for x in rows if x["noise"] == noise]
        mean = {k: 1e4 * np.mean([x[k] for x in r]) for k in ("ours", "jetwlop", "jetwlop_at_ours")}
        wins = sum(x["ours"] < x["jetwlop"] for x in r)
        wins_at = sum(x["ours"] < x["jetwlop_at_ours"] for x in r)
        at = f"at the same places {wins_at}"
        print(f"scan {noise:g}: {mean}, ours better on {wins} ({at}) of {len(r)}")


if __name__ == "__main__":
    main()
