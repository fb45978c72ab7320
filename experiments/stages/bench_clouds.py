"""The bench's i.i.d. clouds for the lab's diagnostics: each mesh of a split in its unit
sphere, 150K area-uniform samples (seed = the mesh's index) and Gaussian noise of each σ
(seed 1000 + the index), as ``pcsnet.bench.quality`` makes them."""

from __future__ import annotations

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
