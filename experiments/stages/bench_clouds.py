"""The bench's i.i.d. clouds for the lab's diagnostics: each mesh of a split in its unit
sphere, 150K area-uniform samples (seed = the mesh's index) and Gaussian noise of each σ
(seed 1000 + the index), as ``pcsnet.bench.quality`` makes them."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pcsnet import bench  # noqa: E402
from pcsnet.io import read_mesh  # noqa: E402
from pcsnet.sampling import sample_surface, unit_sphere_frame  # noqa: E402


def meshes(split: str) -> Iterator[tuple[int, Path, np.ndarray, np.ndarray, np.ndarray]]:
    """``(index, path, vertices, faces, clean samples)`` of each mesh of ``split``."""
    for fi, path in enumerate(bench.manifest_meshes(bench.DEFAULT_DATA, split)):
        v, f = read_mesh(path)
        v = unit_sphere_frame(v).forward(v)
        yield fi, path, v, f, sample_surface(v, f, 150_000, seed=fi)[0]


def noisy(clean: np.ndarray, index: int, noise: float) -> np.ndarray:
    """The bench's cloud of mesh ``index`` at σ = ``noise``."""
    if not noise > 0:
        return clean
    return clean + np.random.default_rng(1000 + index).normal(0.0, noise, clean.shape)


def dense_clouds(
    split: str, n: int, noises: list[float], only: list[str] | None = None
) -> Iterator[tuple[Path, np.ndarray, np.ndarray, float, np.ndarray]]:
    """``(path, vertices, faces, σ, cloud)``: each mesh of ``split`` (those whose path holds
    one of ``only``, when given) in its unit sphere, ``n`` area-uniform samples (seed = the
    mesh's index) and Gaussian noise of each σ (seed 1000 + the index), as the bench makes
    its 150K clouds."""
    for fi, path in enumerate(bench.manifest_meshes(bench.DEFAULT_DATA, split)):
        if only and not any(m in str(path) for m in only):
            continue
        v, f = read_mesh(path)
        v = unit_sphere_frame(v).forward(v)
        clean = sample_surface(v, f, n, seed=fi)[0]
        for sigma in noises:
            yield path, v, f, sigma, noisy(clean, fi, sigma)


def p2f_row(path: Path, vertices, faces, n: int, sigma: float, points, seconds: float) -> dict:
    """A row of the output ``points``' distances to the GT mesh, for a cloud of ``n`` points
    of ``dense_clouds``."""
    from pcsnet.metrics import point_to_surface_distances

    d = point_to_surface_distances(points, vertices, faces)
    return {
        "mesh": str(path),
        "n": n,
        "noise": sigma,
        "p2f": float(d.mean()),
        "p2f_sq": float((d**2).mean()),
        "seconds": seconds,
    }


def quality_rows(split: str, method: str, noises, scans, only, name: str, out: str) -> None:
    """``pcsnet.bench.quality`` of ``method`` on the bench's clouds (one thread), its rows
    renamed ``name`` and written to ``out``: the lab's variants, run through the product's
    bench with a stage swapped in."""
    rows = bench.quality(
        bench.DEFAULT_DATA, split, [method], noises, None, threads=1, scans=scans, only=only
    )
    for r in rows:
        r["method"] = name
    Path(out).write_text(json.dumps(rows, indent=1))
