"""The public Python API (``pcsnet.simplify``, ``read``, ``write``, ``__version__``), the
model resolver, and the package's layering (no import circles; the product never imports
the lab or the training code)."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import pcsnet
from pcsnet.errors import InputError, ParameterError

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_the_package_version():
    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert pcsnet.__version__ == want
    res = subprocess.run(
        [sys.executable, "-m", "pcsnet.cli", "--version"], capture_output=True, text=True
    )
    assert res.returncode == 0 and res.stdout.strip() == f"pcsnet {want}"


def test_simplify_takes_arrays_and_clouds_alike(torus):
    pts = torus(6000, seed=3)
    res = pcsnet.simplify(pts, ratio=0.1, threads=1)
    assert isinstance(res, pcsnet.Result) and res.points.shape == (600, 3)
    assert res.meta["output_points"] == 600
    by_count = pcsnet.simplify(pts, points=600, threads=1)
    assert np.array_equal(by_count.points, res.points)
    o3d = pytest.importorskip("open3d")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert np.array_equal(pcsnet.simplify(cloud, ratio=0.1, threads=1).points, res.points)
    trimesh = pytest.importorskip("trimesh")
    tm = trimesh.PointCloud(pts)
    assert np.array_equal(pcsnet.simplify(tm, ratio=0.1, threads=1).points, res.points)


def test_simplify_refuses_what_it_cannot_read(torus):
    with pytest.raises(InputError, match=r"cannot read points from a str"):
        pcsnet.simplify("not a cloud", ratio=0.1)
    with pytest.raises(InputError, match=r"shape \(N, 3\), got \(10, 2\)"):
        pcsnet.simplify(np.zeros((10, 2)), ratio=0.1)
    with pytest.raises(ParameterError, match="exactly one of ratio and points"):
        pcsnet.simplify(torus(1000), ratio=0.1, points=10)
    with pytest.raises(ParameterError, match="exactly one of ratio and points"):
        pcsnet.simplify(torus(1000))


def test_read_simplify_write_with_a_mesh(tmp_path, torus):
    src = tmp_path / "in.ply"
    pcsnet.write(src, torus(5000, seed=1))
    cloud = pcsnet.read(src)
    assert cloud.points.shape == (5000, 3)
    res = pcsnet.simplify(cloud, points=500, mesh=True, threads=1)
    pcsnet.write(tmp_path / "out.ply", res, mesh=tmp_path / "mesh.ply")
    assert pcsnet.read(tmp_path / "out.ply").points.shape == (500, 3)
    from pcsnet.io import read_mesh

    vertices, faces = read_mesh(tmp_path / "mesh.ply")
    assert len(faces) > 0 and np.array_equal(vertices[:500], res.mesh_vertices[:500])
    plain = pcsnet.simplify(cloud, points=500, threads=1)
    with pytest.raises(ParameterError, match="no mesh"):
        pcsnet.write(tmp_path / "again.ply", plain, mesh=tmp_path / "m.ply")


def test_models_resolve_from_the_env_the_package_then_the_source_tree(tmp_path, monkeypatch):
    from pcsnet import models

    monkeypatch.delenv("PCSNET_MODELS_DIR", raising=False)
    expected = models.PACKAGE_MODELS if models.PACKAGE_MODELS.is_dir() else models.SOURCE_MODELS
    assert models.models_dir() == expected
    assert (models.models_dir() / "pcsnet-uniform.onnx").is_file()
    own = tmp_path / "mine"
    own.mkdir()
    (own / "pcsnet-uniform.onnx").write_bytes(b"x")
    monkeypatch.setenv("PCSNET_MODELS_DIR", str(own))
    assert models.models_dir() == own
    assert models.shipped_model("pcsnet-adaptive.onnx") == own / "pcsnet-adaptive.onnx"
    # a folder without the uniform model is named as it is, so the error says where it looked
    monkeypatch.setenv("PCSNET_MODELS_DIR", str(tmp_path / "empty"))
    assert models.models_dir() == tmp_path / "empty"


def test_shipped_model_list_names_files_that_exist():
    from pcsnet.models import SHIPPED

    for name in SHIPPED:
        assert (ROOT / "models" / name).is_file(), name


PRODUCT = ("pcsnet", "service")
LAB = ("experiments", "training", "model_export", "bench")


def _imports(path: Path, package: str) -> set[str]:
    """Absolute module names imported anywhere in ``path`` (relative imports resolved)."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                out.add(".".join([*base, node.module] if node.module else base))
            elif node.module:
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _product_graph() -> dict[str, set[str]]:
    modules = {}
    for top in PRODUCT:
        for path in (ROOT / top).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            package = name if rel.name == "__init__" else name.rsplit(".", 1)[0]
            modules[name] = _imports(path, package)
    return modules


def test_the_product_never_imports_the_lab_or_the_training_code():
    bad = {
        (mod, imp)
        for mod, imports in _product_graph().items()
        for imp in imports
        if imp.split(".")[0] in LAB or imp.split(".")[0] == "torch"
    }
    assert not bad, sorted(bad)


def test_the_product_has_no_import_circles():
    """Module-level imports only (a function-level import that breaks a cycle at run time
    is allowed): a depth-first search finds no cycle."""
    graph = {}
    for top in PRODUCT:
        for path in (ROOT / top).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            tree = ast.parse(path.read_text())
            deps = set()
            for node in tree.body:  # top level only
                if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    deps.add(node.module)
                    deps.update(f"{node.module}.{a.name}" for a in node.names)
                elif isinstance(node, ast.Import):
                    deps.update(a.name for a in node.names)
            graph[name] = deps
    known = set(graph)
    edges = {m: {d for d in deps if d in known and d != m} for m, deps in graph.items()}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m: str, stack: list[str]) -> bool:
        state[m] = 1
        for d in edges[m]:
            if state.get(d) == 1:
                cycle.extend([*stack, m, d])
                return True
            if d not in state and visit(d, [*stack, m]):
                return True
        state[m] = 2
        return False

    for m in sorted(edges):
        if m not in state and visit(m, []):
            break
    assert not cycle, " -> ".join(cycle)


def test_cli_projection_switch_reaches_the_pipeline(tmp_path, torus):
    """``--project none`` gives the network's points without the projection stage; the
    default (auto) runs it, so the two outputs differ."""
    from pcsnet.cli import main

    src = tmp_path / "in.ply"
    pcsnet.write(src, torus(4000, seed=5))
    outs = {}
    for mode in ("auto", "none"):
        out = tmp_path / f"{mode}.ply"
        assert (
            main(
                [
                    "simplify",
                    str(src),
                    "-o",
                    str(out),
                    "--points",
                    "400",
                    "--project",
                    mode,
                    "--quiet",
                ]
            )
            == 0
        )
        outs[mode] = pcsnet.read(out).points
    assert outs["auto"].shape == outs["none"].shape == (400, 3)
    assert not np.array_equal(outs["auto"], outs["none"])
    want = pcsnet.simplify(torus(4000, seed=5), points=400)
    np.testing.assert_allclose(outs["auto"], want.points, atol=1e-9)


def test_cli_rim_hold_switch_reaches_the_pipeline(tmp_path):
    """On an open patch, ``--no-rim-hold`` lets the relaxation push rim points outwards, so
    its output differs from the default's; each equals the library call with that setting."""
    from pcsnet.cli import main

    rng = np.random.default_rng(2)
    r, t = np.sqrt(rng.random(6000)), rng.random(6000) * 2 * np.pi
    x, y = r * np.cos(t), r * np.sin(t)
    cloud = np.c_[x, y, 0.3 * (x * x + y * y)]
    src = tmp_path / "in.ply"
    pcsnet.write(src, cloud)
    outs = {}
    for flag in ("--rim-hold", "--no-rim-hold"):
        out = tmp_path / f"{flag}.ply"
        assert main(["simplify", str(src), "-o", str(out), "--points", "600", flag, "--quiet"]) == 0
        outs[flag] = pcsnet.read(out).points
    assert not np.array_equal(outs["--rim-hold"], outs["--no-rim-hold"])
    from pcsnet.pipeline import SimplifyParams, simplify

    for flag, hold in (("--rim-hold", True), ("--no-rim-hold", False)):
        want = simplify(cloud, SimplifyParams(points=600, rim_hold=hold))
        np.testing.assert_allclose(outs[flag], want.points, atol=1e-9)


def test_cli_support_hold_and_refit_reach_the_pipeline(tmp_path):
    """``--support-hold R`` and ``--[no-]refit`` set the relaxation's hold and refit: on a
    clean cone (a thin part's end) each setting gives the library call's points, and turning
    both off gives other points; a negative hold is refused with exit 2."""
    import trimesh

    from pcsnet.cli import main
    from pcsnet.pipeline import SimplifyParams, simplify
    from pcsnet.sampling import sample_surface

    cone = trimesh.creation.cone(radius=0.05, height=1.0, sections=64)
    cloud = sample_surface(np.asarray(cone.vertices), np.asarray(cone.faces), 8000, seed=1)[0]
    src = tmp_path / "in.ply"
    pcsnet.write(src, cloud)
    cases = {"default": ([], {}), "off": (["--support-hold", "0", "--no-refit"], {})}
    cases["off"][1].update(support_hold=0.0, refit=False)
    outs = {}
    for name, (flags, kw) in cases.items():
        out = tmp_path / f"{name}.ply"
        argv = ["simplify", str(src), "-o", str(out), "--points", "800", "--quiet", *flags]
        assert main(argv) == 0
        outs[name] = pcsnet.read(out).points
        want = simplify(cloud, SimplifyParams(points=800, **kw))
        np.testing.assert_allclose(outs[name], want.points, atol=1e-9)
    assert not np.array_equal(outs["default"], outs["off"])
    bad = ["simplify", str(src), "-o", str(tmp_path / "x.ply"), "--support-hold", "-1"]
    assert main([*bad, "--quiet"]) == 2
    assert not (tmp_path / "x.ply").exists()


def test_cli_relax_step_reaches_the_pipeline(tmp_path, torus):
    """``--relax-step`` sets the relaxation's step: a fixed step gives other points than the
    noise-chosen default, and each equals the library call with that setting."""
    from pcsnet.cli import main
    from pcsnet.pipeline import SimplifyParams, simplify

    cloud = torus(4000, seed=6)
    src = tmp_path / "in.ply"
    pcsnet.write(src, cloud)
    outs = {}
    for step in (0.0, 0.6):
        out = tmp_path / f"{step}.ply"
        argv = ["simplify", str(src), "-o", str(out), "--points", "400", "--quiet"]
        assert main([*argv, "--relax-step", str(step)]) == 0
        outs[step] = pcsnet.read(out).points
    assert not np.array_equal(outs[0.0], outs[0.6])
    for step, points in outs.items():
        want = simplify(cloud, SimplifyParams(points=400, relax_step=step))
        np.testing.assert_allclose(points, want.points, atol=1e-9)


@pytest.mark.parametrize("flag", ["--fit-average", "--data-filter"])
def test_cli_auto_on_switches_reach_the_pipeline(tmp_path, torus, flag):
    """``--fit-average`` and ``--data-filter``: on a clean torus auto leaves the fits alone
    (does not filter) and on averages them (filters), so the two give other points; each
    equals the library call with that setting."""
    from pcsnet.cli import main
    from pcsnet.pipeline import SimplifyParams, simplify

    field = flag.removeprefix("--").replace("-", "_")
    cloud = torus(4000, seed=7)
    src = tmp_path / "in.ply"
    pcsnet.write(src, cloud)
    outs = {}
    for setting in ("auto", "on"):
        out = tmp_path / f"{setting}.ply"
        argv = ["simplify", str(src), "-o", str(out), "--points", "400", "--quiet"]
        assert main([*argv, flag, setting]) == 0
        outs[setting] = pcsnet.read(out).points
    assert not np.array_equal(outs["auto"], outs["on"])
    for setting, points in outs.items():
        want = simplify(cloud, SimplifyParams(points=400, **{field: setting}))
        np.testing.assert_allclose(points, want.points, atol=1e-9)


def _cli_switch_reaches_the_pipeline(tmp_path, cloud: np.ndarray, flag: str) -> None:
    """``pcsnet simplify`` with ``--FLAG off`` and ``on`` on ``cloud``: the two outputs
    differ, and ``on`` gives the library call's points with that setting."""
    from pcsnet.cli import main
    from pcsnet.pipeline import SimplifyParams, simplify

    src = tmp_path / "cloud.ply"
    pcsnet.write(src, cloud)
    cloud = pcsnet.read(src).points
    outs = {}
    for setting in ("off", "on"):
        out = tmp_path / f"{setting}.ply"
        argv = ["simplify", str(src), "-o", str(out), "--points", "800", "--quiet"]
        assert main([*argv, f"--{flag}", setting]) == 0
        outs[setting] = pcsnet.read(out).points
    assert not np.array_equal(outs["off"], outs["on"])
    field = flag.replace("-", "_")
    want = simplify(cloud, SimplifyParams(points=800, **{field: "on"}))
    np.testing.assert_allclose(outs["on"], want.points, atol=1e-9)


def test_cli_wedge_reaches_the_pipeline(tmp_path):
    """``--wedge on`` on a noisy cube moves points near its edges."""
    import trimesh

    from pcsnet.sampling import sample_surface

    box = trimesh.creation.box()
    cloud, _ = sample_surface(box.vertices, box.faces, 8000, seed=0)
    cloud += np.random.default_rng(0).normal(0.0, 0.01, cloud.shape)
    _cli_switch_reaches_the_pipeline(tmp_path, cloud, "wedge")


def test_cli_rim_pull_reaches_the_pipeline(tmp_path):
    """``--rim-pull on`` on a noisy open sheet moves its outer row."""
    rng = np.random.default_rng(0)
    cloud = np.c_[rng.uniform(-1, 1, (8000, 2)), np.zeros(8000)]
    cloud += rng.normal(0.0, 0.02, cloud.shape)
    _cli_switch_reaches_the_pipeline(tmp_path, cloud, "rim-pull")


def test_cli_smooth_input_reaches_the_pipeline(tmp_path):
    """``--smooth-input on`` on a noisy sphere moves the projection's points."""
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(8000, 3))
    cloud /= np.linalg.norm(cloud, axis=1, keepdims=True)
    cloud += rng.normal(0.0, 0.02, cloud.shape)
    _cli_switch_reaches_the_pipeline(tmp_path, cloud, "smooth-input")
