"""What the meshes lose to distance and what to placement on thin parts: the shipped
output points moved onto their closest GT points (an oracle no method has) and meshed with
Co3Ne, beside the shipped output and jetwlop, with the mesh measures. Where the oracle's
mesh still splits or leaves holes, the points' tangential placement (how many lie on each
face of a thin part) is what fails, not their distance to the surface.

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
from seek_stages import KEYS, stages  # noqa: E402
from variants import cloud_parser, keep_row, mesh_row, network_clouds, parse_cloud_args  # noqa: E402


def closest_on_gt(points, v, fc):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(fc.astype(np.uint32))
    )
    found = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    return found["points"].numpy().astype(np.float64)


def main():
    a = parse_cloud_args(cloud_parser("/tmp/oracle-faces.json", noise=[0.0, 0.01], scan=[]))
    rows = []
    for kind, name, v, fc, cloud, noise, q in network_clouds(a.noise, a.scan, a.meshes, a.split):
        base = dict(mesh=name, input=kind, noise=noise)
        jw = variants.jetwlop(q, cloud)
        out = stages(q, cloud)
        for label, pts in (
            ("jetwlop", jw),
            ("shipped", out),
            ("shipped on the GT", None),
            ("jetwlop on the GT", None),
        ):
            if pts is None:
                pts = closest_on_gt(out if label.startswith("shipped") else jw, v, fc)
            keep_row(rows, mesh_row(pts, v, fc, KEYS, **base, method=label))
    Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
