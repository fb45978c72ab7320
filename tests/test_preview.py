"""Before/after pictures: ``pcsnet.preview.render_preview`` and ``pcsnet simplify --preview``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from pcsnet.cli import main
from pcsnet.io import write_points

pytest.importorskip("matplotlib", reason="pip install -e .[viz]")
from PIL import Image  # noqa: E402  (matplotlib brings Pillow)

from pcsnet.preview import render_preview  # noqa: E402


def _panel_ink(png: Path, panels: int) -> list[float]:
    """Share of non-white pixels in each vertical third (or half) of the picture."""
    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    ink = (255 - rgb).sum(axis=2) > 60
    return [float(part.mean()) for part in np.array_split(ink, panels, axis=1)]


def torus_mesh(nu: int = 48, nv: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A ring torus (R = 1, r = 0.35) as a grid of quads split into triangles."""
    u, v = np.meshgrid(
        np.linspace(0, 2 * np.pi, nu, endpoint=False),
        np.linspace(0, 2 * np.pi, nv, endpoint=False),
        indexing="ij",
    )
    ring = 1.0 + 0.35 * np.cos(v)
    verts = np.stack([ring * np.cos(u), ring * np.sin(u), 0.35 * np.sin(v)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a, b = i * nv + j, ((i + 1) % nu) * nv + j
    c, d = ((i + 1) % nu) * nv + (j + 1) % nv, i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return verts, faces


def test_three_panels_with_a_mesh(tmp_path: Path, torus) -> None:
    verts, faces = torus_mesh()
    png = render_preview(
        tmp_path / "p.png",
        torus(30_000, seed=1),
        torus(800, seed=2),
        faces,
        verts,
        max_input=5000,
    )
    assert png == tmp_path / "p.png"
    width, height = Image.open(png).size
    assert width > 2.5 * height  # three panels side by side
    assert all(ink > 0.01 for ink in _panel_ink(png, 3))
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary sibling is gone


def test_two_panels_without_a_mesh(tmp_path: Path, torus) -> None:
    png = render_preview(tmp_path / "p.png", torus(2000), torus(300, seed=5))
    width, height = Image.open(png).size
    assert 1.5 * height < width < 2.5 * height
    assert all(ink > 0.005 for ink in _panel_ink(png, 2))


def test_same_seed_same_picture(tmp_path: Path, torus) -> None:
    a = render_preview(tmp_path / "a.png", torus(9000), torus(300), max_input=1000, seed=4)
    b = render_preview(tmp_path / "b.png", torus(9000), torus(300), max_input=1000, seed=4)
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"input_points": np.zeros((5, 2))}, "input_points must have shape"),
        ({"output_points": np.zeros((0, 3))}, "output_points must have shape"),
        ({"faces": np.array([[0, 1, 9]]), "mesh_vertices": np.zeros((3, 3))}, "outside"),
        ({"faces": np.zeros((2, 3), float), "mesh_vertices": np.zeros((3, 3))}, "integers"),
    ],
)
def test_bad_arrays_are_named(tmp_path: Path, torus, kwargs: dict, message: str) -> None:
    args = {"input_points": torus(100), "output_points": torus(20)} | kwargs
    with pytest.raises(ValueError, match=message):
        render_preview(tmp_path / "p.png", **args)
    assert not list(tmp_path.iterdir())


def test_cli_writes_the_preview(tmp_path: Path, torus, service_model: Path, capsys) -> None:
    src = tmp_path / "torus.ply"
    write_points(src, torus(6000, seed=7))
    out, mesh, png = tmp_path / "o.ply", tmp_path / "m.ply", tmp_path / "pics" / "before.png"
    argv = ["simplify", str(src), "-o", str(out), "--mesh", str(mesh), "--preview", str(png)]
    assert main([*argv, "--points", "600", "--model", str(service_model), "--quiet"]) == 0
    assert out.is_file() and mesh.is_file()
    assert all(ink > 0.005 for ink in _panel_ink(png, 3))
    assert f"preview → {png}" in capsys.readouterr().out


def test_cli_preview_must_be_png(tmp_path: Path, torus, capsys) -> None:
    src = tmp_path / "torus.ply"
    write_points(src, torus(500))
    argv = ["simplify", str(src), "-o", str(tmp_path / "o.ply"), "--preview", "x.jpg"]
    assert main(argv) == 2
    assert "--preview must end in .png" in capsys.readouterr().err
    assert not (tmp_path / "o.ply").exists()


def test_cli_without_matplotlib_says_what_to_install(
    tmp_path: Path, torus, capsys, monkeypatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    src = tmp_path / "torus.ply"
    write_points(src, torus(500))
    argv = ["simplify", str(src), "-o", str(tmp_path / "o.ply"), "--preview", "p.png"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == "pcsnet: error: pictures need matplotlib: pip install -e .[viz]"
    assert not (tmp_path / "o.ply").exists()  # refused before any work
