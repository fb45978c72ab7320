"""The library's front door: ``pcsnet.simplify``, ``pcsnet.read`` and ``pcsnet.write``.

``simplify`` takes what a user holds — a NumPy array, an Open3D ``PointCloud``, a trimesh
``PointCloud`` or ``Trimesh``, a cloud read by :func:`read`, or anything with an
``(N, 3)`` ``__array__`` — and runs the same pipeline as the CLI and the service
(:func:`pcsnet.pipeline.simplify`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pcsnet.errors import InputError, ParameterError


def as_xyz(cloud: Any) -> np.ndarray:
    """``(N, 3) float64`` coordinates of ``cloud``: an array-like, an Open3D point cloud
    (``.points``), a trimesh point cloud or mesh (``.vertices``), or a cloud of
    :func:`read` (``.points``). InputError naming the type when none applies."""
    for attr in ("points", "vertices"):
        inner = getattr(cloud, attr, None)
        if inner is not None and not callable(inner):
            cloud = inner
            break
    try:
        arr = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(
            f"cannot read points from a {type(cloud).__name__}: give an (N, 3) array, an "
            "Open3D or trimesh cloud"
        ) from err
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(
            f"points must have shape (N, 3), got {arr.shape} from a {type(cloud).__name__}"
        )
    return arr


def simplify(
    cloud: Any,
    ratio: float | None = None,
    *,
    points: int | None = None,
    mesh: bool = False,
    mode: str = "uniform",
    method: str = "pcsnet",
    seed: int = 0,
    threads: int = 0,
    model: str | Path | None = None,
    progress=None,
):
    """Simplify ``cloud`` (see :func:`as_xyz`) to exactly M points: ``ratio`` (M =
    round(ratio·N)) or ``points`` (M), one of the two. ``mesh=True`` also triangulates the
    output (Co3Ne). ``mode``: "uniform" or "adaptive"; ``method``: "pcsnet" (the network) or
    a baseline ("fps", "wlop", ...). Returns :class:`pcsnet.pipeline.Result`: ``points``
    ``(M, 3) float64``, ``faces`` and ``mesh_vertices`` when meshed, ``timings``, ``meta``.

    >>> import numpy as np, pcsnet
    >>> pts = np.random.default_rng(0).normal(size=(20000, 3))
    >>> res = pcsnet.simplify(pts / np.linalg.norm(pts, axis=1, keepdims=True), ratio=0.1)
    >>> res.points.shape
    (2000, 3)
    """
    from pcsnet.pipeline import SimplifyParams
    from pcsnet.pipeline import simplify as run

    if (ratio is None) == (points is None):
        raise ParameterError("give exactly one of ratio and points")
    params = SimplifyParams(
        points=points,
        ratio=ratio,
        mesh=mesh,
        mode=mode,
        method=method,
        seed=seed,
        threads=threads,
        model=model,
    )
    return run(as_xyz(cloud), params, progress)


def read(path: str | Path):
    """Read a point cloud file (PLY, XYZ/TXT/PTS/CSV, OBJ/OFF vertices, PCD, NPY, LAS/LAZ) →
    a cloud with ``points : (N, 3) float64`` (and ``normals`` where the file has them)."""
    from pcsnet.io import read_points

    return read_points(path)


def write(path: str | Path, result: Any, mesh: str | Path | None = None) -> None:
    """Write the points of ``result`` (a :func:`simplify` result, a cloud or an ``(N, 3)``
    array) to ``path`` atomically, the format from its extension; with ``mesh``, also the
    result's mesh there (a result made with ``mesh=True``)."""
    from pcsnet.io import write_mesh, write_points

    write_points(path, as_xyz(result))
    if mesh is not None:
        faces = getattr(result, "faces", None)
        vertices = getattr(result, "mesh_vertices", None)
        if faces is None or vertices is None:
            raise ParameterError("this result has no mesh: simplify(..., mesh=True) makes one")
        write_mesh(mesh, vertices, faces)
