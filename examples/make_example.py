"""Builds examples/torus_scan.ply: about 40K noisy, non-uniform samples of a torus, made in
code so the example is reproducible: ``python examples/make_example.py``."""

from pathlib import Path

import numpy as np
import trimesh

from pcsnet.io import write_points
from pcsnet.sampling import sample_surface


def main() -> None:
    torus = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.4, major_sections=96, minor_sections=48
    )
    pts, _ = sample_surface(torus.vertices, torus.faces, 120_000, seed=0)
    rng = np.random.default_rng(0)
    # non-uniform: keep points with a probability that varies around the ring, like a scan
    keep = rng.random(len(pts)) < 0.15 + 0.55 * (
        0.5 + 0.5 * np.cos(np.arctan2(pts[:, 1], pts[:, 0]))
    )
    pts = pts[keep][:40_000]
    pts = pts + rng.normal(0, 0.005 * 1.4, pts.shape)  # 0.5% of the radius
    out = Path(__file__).with_name("torus_scan.ply")
    write_points(out, pts.astype(np.float32))
    print(f"{len(pts)} points → {out}")


if __name__ == "__main__":
    main()
