"""What a default install (no train, bench or open3d extras) still does, and what it says
when a part needs an extra."""

from __future__ import annotations

import sys

import numpy as np
import pytest


def test_patch_speed_without_onnx_skips_only_the_floor(monkeypatch):
    from pcsnet.bench import patch_speed, patch_speed_table

    pytest.importorskip("trimesh")
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    r = patch_speed(batches=(4,), repeats=1)
    assert r["ms_per_patch"][4] > 0
    assert np.isnan(r["floor_ms"]) and "pip install 'pcsnet[train]'" in r["floor_note"]
    table = patch_speed_table(r)
    assert "no compute floor" in table and "| – |" in table


def test_bench_without_trimesh_says_what_to_install(monkeypatch, capsys):
    from pcsnet.cli import main

    monkeypatch.setitem(sys.modules, "trimesh", None)
    assert main(["bench", "--out", "/nonexistent-bench-out"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pcsnet bench needs the bench extra: pip install 'pcsnet[bench]'"]


def test_meshers_that_need_open3d_say_so(monkeypatch, torus):
    from pcsnet.errors import DependencyError
    from pcsnet.mesh import reconstruct

    monkeypatch.setitem(sys.modules, "open3d", None)
    for method in ("bpa", "poisson"):
        with pytest.raises(DependencyError, match="needs open3d"):
            reconstruct(torus(2000), method)
    # p2f falls back to its exact NumPy path
    from pcsnet.metrics import point_to_surface_distances

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    d = point_to_surface_distances(np.array([[0.2, 0.2, 0.5]]), v, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(d, [0.5])
