"""What the meshes lose to distance and what to placement on thin parts: the shipped
output points moved onto their closest GT points (an oracle no method has) and meshed with
Co3Ne, beside the shipped output and jetwlop, with the mesh measures. Where the oracle's
mesh still splits or leaves holes, the points' tangential placement (how many lie on each
face of a thin part) is what fails, not their distance to the surface. The last row moves
the points onto the GT, relaxes them there (the shipped relaxation, on 12-point fits of a
dense clean sample of the GT) and moves them onto the GT again: points on the faces with
their spacing evened, the best the stages could do with a perfect surface.

.venv/bin/python experiments/stages/oracle_faces.py --split test --meshes casting chair \
    camel elk --noise 0 0.01 --cache /tmp/stage-cache-test
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import variants  # noqa: E402
from seek_stages import KEYS  # noqa: E402
from variants import cloud_parser, keep_row, mesh_row, network_clouds, parse_cloud_args  # noqa: E402

from pcsnet.project import project_auto  # noqa: E402
from pcsnet.relax import EDGE, relax, step_for_noise  # noqa: E402
from pcsnet.sampling import sample_surface  # noqa: E402


def closest_on_gt(points, v, fc):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(fc.astype(np.uint32))
    )
    found = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    return found["points"].numpy().astype(np.float64)


def relaxed_on_gt(points, v, fc, noise_ratio, dense_points=1_000_000):
    """``points`` moved onto the GT, relaxed on fits of a dense clean GT sample (30
    iterations, the step the pipeline takes at this σ / r), and moved onto the GT again."""
    dense, _ = sample_surface(v, fc, dense_points, seed=7)
    on = closest_on_gt(points, v, fc)
    _, _, fits = project_auto(on, dense, with_fits=True)
    step = step_for_noise(noise_ratio)
    out = relax(on, iterations=30, step=step, surfaces=fits.surfaces(), edge=EDGE)
    return closest_on_gt(out, v, fc)


def main():
    a = parse_cloud_args(cloud_parser("/tmp/oracle-faces.json", noise=[0.0, 0.01], scan=[]))
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        jw = variants.jetwlop(q, cloud)
        out, meta = variants.shipped_stages(q, cloud)
        for label, pts in (
            ("jetwlop", jw),
            ("shipped", out),
            ("shipped on the GT", None),
            ("jetwlop on the GT", None),
        ):
            if pts is None:
                pts = closest_on_gt(out if label.startswith("shipped") else jw, v, fc)
            keep_row(rows, mesh_row(pts, v, fc, KEYS, **base, method=label))
        ratio = meta["sigma"] / meta["radius"] if meta["radius"] > 0 else 0.0
        pts = relaxed_on_gt(out, v, fc, ratio)
        keep_row(
            rows, mesh_row(pts, v, fc, KEYS, **base, method="shipped on the GT, relaxed there")
        )
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
