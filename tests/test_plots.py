"""The benchmark's plots (``pcsnet.plots``) from rows made in code, and ``pcsnet bench``
writing them next to its tables."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from pcsnet import bench
from pcsnet.plots import quality_plot, speed_plot, write_bench_plots

pytest.importorskip("matplotlib", reason="pip install -e .[viz]")
from PIL import Image  # noqa: E402  (matplotlib brings Pillow)

METHODS = ["pcsnet", "fps", "wlop"]


def quality_rows() -> list[dict]:
    rows = []
    for mesh in ("a", "b"):
        for noise in (0.0, 0.01, 0.02):
            for i, method in enumerate(METHODS):
                row = {k: (1 + i) * (1 + 10 * noise) * 1e-4 for k in bench.METRIC_KEYS}
                row.update(G=0.8 - 0.05 * i, pct_under_30=5.0 * i, spacing_cv=0.1 * (i + 1))
                row.update(mesh=mesh, noise=noise, method=method, error="", input_p2f=1e-3)
                rows.append(row)
    rows[-1] |= {"error": "wlop: no output", "chamfer": float("nan")}  # a failed row
    return rows


def speed_rows() -> list[dict]:
    rows = [
        {"n": n, "method": m, "repeat": r, "end_to_end": n * 1e-5 * (i + 1) * (1 + 0.1 * r)}
        for n in (10_000, 100_000)
        for r in range(3)
        for i, m in enumerate(METHODS)
    ]
    return rows + [{"n": 1_000_000, "method": "wlop", "skipped": "slower than the budget"}]


def _inked(png: Path) -> float:
    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    return float(((255 - rgb).sum(axis=2) > 60).mean())


def test_quality_plot(tmp_path: Path) -> None:
    png = quality_plot(quality_rows(), tmp_path / "q.png")
    assert _inked(png) > 0.02
    width, height = Image.open(png).size
    assert width > height  # six panels in two rows, legend at the side


def test_speed_plot(tmp_path: Path) -> None:
    png = speed_plot(speed_rows(), tmp_path / "s.png")
    assert _inked(png) > 0.01


def test_write_bench_plots_names_and_skips(tmp_path: Path) -> None:
    lines: list[str] = []
    written = write_bench_plots(tmp_path, "val", quality_rows(), None, log=lines.append)
    assert written == [tmp_path / "bench-quality-val.png"]
    assert lines == [f"bench: plot → {tmp_path / 'bench-quality-val.png'}"]
    assert write_bench_plots(tmp_path, "val", None, speed_rows()[-1:], log=print) == []


def test_without_matplotlib_one_line_no_files(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    lines: list[str] = []
    assert write_bench_plots(tmp_path, "t", quality_rows(), speed_rows(), log=lines.append) == []
    assert lines == ["bench: plots left out: they need matplotlib (pip install -e .[viz])"]
    assert not list(tmp_path.iterdir())


def test_bench_writes_its_plot_next_to_its_table(tmp_path: Path) -> None:
    from pcsnet.cli import _parser

    saved = tmp_path / "rows.json"
    saved.write_text(json.dumps(quality_rows()))
    out = tmp_path / "out"
    args = _parser().parse_args(
        ["bench", "--out", str(out), "--split", "test", "--rows", str(saved)]
    )
    bench.run_bench(args)
    assert (out / "bench-test.md").is_file()
    assert _inked(out / "bench-quality-test.png") > 0.02
    assert not (out / "bench-speed.png").exists()  # --rows measures no speed
