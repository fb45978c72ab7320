import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pcsnet.errors import InputError, ParameterError
from pcsnet.pipeline import SimplifyParams, simplify
from pcsnet.runtime import load_model

ROOT = Path(__file__).resolve().parents[1]


def torus_distance(p, major=1.0, minor=0.35):
    ring = np.hypot(p[:, 0], p[:, 1]) - major
    return np.abs(np.hypot(ring, p[:, 2]) - minor)


@pytest.fixture(scope="module")
def cloud(torus):
    rng = np.random.default_rng(0)
    return torus(6000, seed=1) + rng.normal(0, 0.003, (6000, 3))


def run(xyz, model, **kw):
    return simplify(xyz, SimplifyParams(model=str(model), threads=1, **kw))


@pytest.mark.parametrize("m", [1, 7, 100, 640, 999])
def test_exact_count(cloud, service_model, m):
    r = run(cloud, service_model, points=m)
    assert r.points.shape == (m, 3) and np.isfinite(r.points).all()


def test_huge_ratio_and_tiny_cloud(cloud, service_model, torus):
    assert run(cloud, service_model, ratio=1 / 50).points.shape == (120, 3)
    tiny = torus(100, seed=3)
    assert run(tiny, service_model, points=10).points.shape == (10, 3)
    assert run(tiny, service_model, points=99).points.shape == (99, 3)


def test_deterministic_for_a_seed(cloud, service_model):
    a = run(cloud, service_model, points=500, seed=4).points
    b = run(cloud, service_model, points=500, seed=4).points
    c = run(cloud, service_model, points=500, seed=5).points
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_original_frame_is_kept(cloud, service_model):
    moved = cloud * 250.0 + np.array([1e3, -40.0, 7.0])
    r = run(moved, service_model, points=400)
    back = (r.points - np.array([1e3, -40.0, 7.0])) / 250.0
    assert np.median(torus_distance(back)) < 0.05


def test_patched_run_agrees_with_one_patch_run(torus, service_model):
    m = load_model(service_model).m
    small = torus(1500, seed=7) + np.random.default_rng(1).normal(0, 0.003, (1500, 3))
    one = run(small, service_model, points=m, oversample=1.0)  # K = 1: a single patch
    many = run(small, service_model, points=4 * m, oversample=1.0)  # K = 4 patches
    assert one.meta["patches"] == 1 and many.meta["patches"] == 4
    d_one, d_many = torus_distance(one.points), torus_distance(many.points)
    # the patched run stays as close to the surface as the single-patch run
    assert np.mean(d_many) < 1.5 * np.mean(d_one) + 0.01


def test_seams_are_as_uniform_as_patch_interiors(cloud, service_model):
    r = run(cloud, service_model, points=1200)
    from scipy.spatial import cKDTree

    from pcsnet.patches import fps_seeds
    from pcsnet.sampling import unit_sphere_frame

    frame = unit_sphere_frame(cloud[np.unique(cloud, axis=0, return_index=True)[1]])
    unit = frame.forward(r.points)
    ref = frame.forward(cloud)
    k = r.meta["patches"]
    seeds = ref[fps_seeds(ref, k, 0)]
    d2 = cKDTree(seeds).query(unit, k=2)[0]
    spacing = cKDTree(unit).query(unit, k=2)[0][:, 1]
    # within about half a spacing of the bisector between the two nearest seeds
    border = (d2[:, 1] - d2[:, 0]) < np.median(spacing)
    assert 0.05 < border.mean() < 0.8
    ratio = spacing[border].mean() / spacing[~border].mean()
    assert 0.75 < ratio < 1.33, ratio


def test_duplicates_are_removed_and_counted(cloud, service_model):
    doubled = np.concatenate([cloud, cloud[:1000]])
    r = run(doubled, service_model, points=300)
    assert r.meta["duplicates_removed"] == 1000 and len(r.points) == 300


def test_bad_parameters_and_input(cloud, service_model):
    with pytest.raises(ParameterError, match="fewer than"):
        run(cloud, service_model, points=6000)
    with pytest.raises(ParameterError, match="exactly one"):
        run(cloud, service_model, points=10, ratio=0.1)
    with pytest.raises(ParameterError, match="ratio"):
        run(cloud, service_model, ratio=0.0)
    with pytest.raises(ParameterError, match="method"):
        run(cloud, service_model, points=10, method="magic")
    bad = cloud.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        run(bad, service_model, points=10)
    with pytest.raises(InputError, match="at least"):
        run(np.zeros((40, 3)), service_model, points=10)


def test_mesh_output_indexes_points(cloud, service_model):
    r = run(cloud, service_model, points=800, mesh=True)
    assert r.faces is not None and len(r.faces) > 0
    assert r.faces.max() < len(r.mesh_vertices)
    assert r.meta["mesh"]["method"] in ("co3ne", "bpa")
    assert "radius" in r.meta["mesh"]


@pytest.mark.parametrize("method", ["fps", "random", "voxel", "pdisk"])
def test_baseline_methods_through_the_pipeline(cloud, method):
    r = simplify(cloud, SimplifyParams(points=321, method=method))
    assert r.points.shape == (321, 3)


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "pcsnet.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_simplify_writes_points_and_mesh(tmp_path, service_model):
    out, mesh = tmp_path / "o.ply", tmp_path / "sub" / "m.obj"
    res = _cli(
        "simplify",
        "examples/torus_scan.ply",
        "-o",
        str(out),
        "--mesh",
        str(mesh),
        "--ratio",
        "0.05",
        "--model",
        str(service_model),
        "--threads",
        "1",
    )
    assert res.returncode == 0, res.stderr
    from pcsnet.io import read_mesh, read_points

    assert len(read_points(out).points) == round(0.05 * 37600)
    v, f = read_mesh(mesh)
    assert len(f) > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["missing.ply"], "cannot read"),
        (["examples/torus_scan.ply", "--points", "0"], "at least 1"),
        (["examples/torus_scan.ply", "--points", "999999"], "fewer than"),
        (["examples/torus_scan.ply", "--model", "/nonexistent.onnx"], "model file not found"),
    ],
)
def test_cli_errors_are_one_line_and_leave_no_file(tmp_path, args, message):
    out = tmp_path / "o.ply"
    res = _cli("simplify", *args, "-o", str(out))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_rejects_bad_file_contents(tmp_path):
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 3\nfoo bar baz\n")
    res = _cli("simplify", str(bad), "-o", str(tmp_path / "o.ply"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o.ply").exists()


def test_unmeshable_output_is_an_error_not_an_empty_mesh(tmp_path, service_model):
    from pcsnet.errors import MeshError

    line = np.c_[np.arange(300.0), np.zeros(300), np.zeros(300)]
    with pytest.raises(MeshError, match="no triangle"):
        simplify(line, SimplifyParams(points=40, method="fps", mesh=True))
    with pytest.raises(ParameterError, match="at least 4 output points"):
        run(np.random.default_rng(0).random((100, 3)), service_model, points=3, mesh=True)
    # the CLI: one line, exit 2, neither the points nor the mesh file left behind
    src = tmp_path / "line.xyz"
    np.savetxt(src, line)
    out, mesh = tmp_path / "o.ply", tmp_path / "m.ply"
    res = _cli(
        "simplify",
        str(src),
        "-o",
        str(out),
        "--points",
        "40",
        "--method",
        "fps",
        "--mesh",
        str(mesh),
    )
    assert res.returncode == 2 and "no triangle" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not out.exists() and not mesh.exists()


def test_ablation_without_resampling_uses_r_prime(cloud, service_model):
    # the shipped model and the smoke model built by the current exporter both have R'
    q = run(cloud, service_model, points=300)
    r = run(cloud, service_model, points=300, resample=False)
    assert q.points.shape == r.points.shape == (300, 3)
    assert not np.allclose(q.points, r.points)
