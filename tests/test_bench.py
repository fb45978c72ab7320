import numpy as np
import pytest
import trimesh

from pcsnet import bench
from pcsnet.io import write_mesh


def fake_data(tmp_path):
    (tmp_path / "meshes").mkdir()
    rows = ["file,kind,split"]
    for name, mesh in [
        ("a__sphere", trimesh.creation.icosphere(3)),
        ("b__box", trimesh.creation.box()),
    ]:
        write_mesh(tmp_path / "meshes" / f"{name}.ply", mesh.vertices * 3 + 5, mesh.faces)
        rows.append(f"meshes/{name}.ply,mesh,test")
    (tmp_path / "manifest.csv").write_text("\n".join(rows) + "\n")
    return tmp_path


def test_quality_rows_tables_and_failures(tmp_path):
    data = fake_data(tmp_path)
    seen = []
    rows = bench.quality(
        data,
        "test",
        ["fps", "random", "nosuch"],
        [0.0, 0.01],
        None,
        n_input=4000,
        log=lambda m: None,
        on_row=lambda r: seen.append(len(r)),
    )
    assert len(rows) == 2 * 2 * 3 and seen == list(range(1, 13))  # saved after every row
    ok = [r for r in rows if r["method"] != "nosuch"]
    assert all(not r["error"] and np.isfinite(r["chamfer"]) for r in ok)
    # a method that fails is reported as failed, with its reason, not dropped
    bad = [r for r in rows if r["method"] == "nosuch"]
    assert all("unknown method" in r["error"] for r in bad)
    # noise raises the distance of the input to the surface
    p0 = [r["input_p2f"] for r in rows if r["noise"] == 0.0]
    p1 = [r["input_p2f"] for r in rows if r["noise"] == 0.01]
    assert max(p0) < 1e-3 < min(p1)
    # FPS is more regular than random subsampling
    cv = {m: np.mean([r["spacing_cv"] for r in ok if r["method"] == m]) for m in ("fps", "random")}
    assert cv["fps"] < cv["random"]
    # random points sit where the input points are: saliency ratio near 1
    ratios = [r["saliency_ratio"] for r in ok if r["method"] == "random"]
    assert all(0.7 < x < 1.3 for x in ratios)
    table = bench.quality_table(rows, ["fps", "random", "nosuch"])
    assert "| fps |" in table and "σ = 0.01" in table
    assert "| nosuch | – |" in table and table.count("| 2 |") >= 2  # failed count shown
    assert "fps better than random" in bench.wins_losses(rows, "fps", "random")


def test_speed_rows(tmp_path):
    rows = bench.speed([3000], ["fps", "random"], log=lambda m: None)
    assert [r["method"] for r in rows] == ["fps", "random"]
    for r in rows:
        assert r["end_to_end"] >= r["total"] > 0 and r["read"] > 0
    assert "3000 → 300" in bench.speed_table(rows)


def test_speed_repeats_take_turns_and_report_medians():
    rows = bench.speed(
        [3000, 4000], ["fps", "random"], log=lambda m: None, repeats=3, repeat_up_to=3500
    )
    assert [(r["n"], r["method"], r["repeat"]) for r in rows[:4]] == [
        (3000, "fps", 0),
        (3000, "random", 0),
        (3000, "fps", 1),
        (3000, "random", 1),
    ]
    assert len(rows) == 6 + 2  # three turns at 3000 points, one above repeat_up_to
    med = {(r["n"], r["method"]): r for r in bench.speed_medians(rows)}
    fps = [r["end_to_end"] for r in rows if (r["n"], r["method"]) == (3000, "fps")]
    assert med[(3000, "fps")]["runs"] == 3 and med[(4000, "fps")]["runs"] == 1
    assert med[(3000, "fps")]["end_to_end"] == pytest.approx(sorted(fps)[1])
    assert med[(3000, "fps")]["end_to_end_min"] == min(fps)
    table = bench.speed_table(rows)
    assert table.count("| 3000 → 300 | fps | 3 |") == 1
    ratio = med[(3000, "fps")]["end_to_end"] / med[(3000, "random")]["end_to_end"]
    assert f"random {ratio:.3f}" in bench.speed_ratios(rows, "fps")


def test_method_names_carry_model_and_options():
    p = bench._method_params("pcsnet@/x/m.onnx,oversample=1.5,keep_own_cell=false", 100, 0, True)
    assert p.model == "/x/m.onnx" and p.oversample == 1.5 and p.keep_own_cell is False
    assert bench._method_params("ms", 100, 0, True).mesh is False  # MS brings its own mesh
    p = bench._method_params("pcsnet,mode=adaptive,resample=false,saliency=network", 9, 0, False)
    assert (p.mode, p.resample, p.saliency) == ("adaptive", False, "network")


def test_baseline_options_reach_the_pipeline():
    p = bench._method_params("fps,project=jet", 100, 0, True)
    assert (p.method, p.project, p.mesh) == ("fps", "jet", True)
    assert bench._method_params("jetwlop", 100, 0, True).method == "jetwlop"


def test_scan_input_rows_and_anchor_counts(tmp_path):
    pytest.importorskip("open3d")
    data = fake_data(tmp_path)
    rows = bench.quality(
        data,
        "test",
        ["fps", "fps,project=jet"],
        [0.0],
        None,
        n_input=4000,
        log=lambda m: None,
        scans=[0.005],
    )
    assert sorted({(r["input"], r["noise"]) for r in rows}) == [("iid", 0.0), ("scan", 0.005)]
    assert all(not r["error"] and "holes" in r for r in rows)
    scan_p2f = [r["input_p2f"] for r in rows if r["input"] == "scan"]
    assert min(scan_p2f) > max(r["input_p2f"] for r in rows if r["input"] == "iid")
    # the projection brings FPS's picks of the noisy scan closer to the surface
    p2f = {(r["mesh"], r["method"]): r["p2f"] for r in rows if r["input"] == "scan"}
    assert all(p2f[(m, "fps,project=jet")] < p2f[(m, "fps")] for m, _ in p2f)
    table = bench.quality_table(rows, ["fps", "fps,project=jet"])
    assert "scan, σ = 0.005" in table and "holes" in table
    text = "\n".join(bench.quality_sections(rows, ["fps", "fps,project=jet"], "test"))
    assert "fps,project=jet vs fps" not in text  # no anchor among these methods
    anchored = [dict(r, method="jetwlop") if r["method"] == "fps" else r for r in rows]
    text = "\n".join(bench.quality_sections(anchored, ["fps,project=jet", "jetwlop"], "test"))
    assert "fps,project=jet vs jetwlop" in text and "scan, σ = 0.005: " in text


def test_rows_of_separate_runs_merge_into_one_table(tmp_path):
    import json

    data = fake_data(tmp_path)
    kw = dict(n_input=3000, log=lambda m: None)
    a = bench.quality(data, "test", ["fps"], [0.01], None, **kw)
    b = bench.quality(data, "test", ["random"], [0.01], None, **kw)
    (tmp_path / "a.json").write_text(json.dumps(a, default=float))
    (tmp_path / "b.json").write_text(json.dumps(b, default=float))
    rows = bench.load_rows([tmp_path / "a.json", tmp_path / "b.json"])
    assert [r["method"] for r in rows] == ["fps", "fps", "random", "random"]
    # the merged rows are the rows of one run with both methods (same clouds, same seeds)
    both = bench.quality(data, "test", ["fps", "random"], [0.01], None, **kw)
    key = lambda r: (r["mesh"], r["method"])  # noqa: E731
    for r, s in zip(sorted(rows, key=key), sorted(both, key=key), strict=True):
        assert r["chamfer"] == s["chamfer"] and r["G"] == s["G"]
    text = "\n".join(bench.quality_sections(rows, ["fps", "random"], "test"))
    assert "| fps |" in text and "| random |" in text
    with pytest.raises(ValueError, match="already in an earlier file"):
        bench.load_rows([tmp_path / "a.json", tmp_path / "a.json"])


def test_patch_speed_reports_the_floor_ratio():
    from pcsnet.bench import patch_speed, patch_speed_table

    r = patch_speed(batches=(4,), repeats=1)
    assert r["flops_per_patch"] > 1e6 and r["peak_gflops"] > 1
    assert r["floor_ms"] == pytest.approx(r["flops_per_patch"] / (r["peak_gflops"] * 1e9) * 1e3)
    assert r["ratio_to_floor"] == pytest.approx(r["ms_per_patch"][4] / r["floor_ms"])
    assert "best / floor" in patch_speed_table(r)


def test_rows_only_rebuild_tables_and_measure_nothing(tmp_path, monkeypatch):
    import json

    data = fake_data(tmp_path)
    rows = bench.quality(data, "test", ["fps"], [0.01], None, n_input=3000, log=lambda m: None)
    (tmp_path / "a.json").write_text(json.dumps(rows, default=float))

    def no_speed(*a, **k):
        raise AssertionError("--rows must not run the speed benchmark")

    monkeypatch.setattr(bench, "speed", no_speed)
    monkeypatch.setattr(bench, "patch_speed", no_speed)
    from pcsnet.cli import _parser

    out = tmp_path / "out"
    args = _parser().parse_args(
        [
            "bench",
            "--data",
            str(data),
            "--out",
            str(out),
            "--split",
            "test",
            "--rows",
            str(tmp_path / "a.json"),
        ]
    )
    bench.run_bench(args)
    assert "| fps |" in (out / "bench-test.md").read_text()
    assert not (out / "bench-speed.json").exists()


def test_real_scans_rows_without_gt(tmp_path):
    from pcsnet.io import write_points

    (tmp_path / "scans").mkdir()
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(3000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    write_points(tmp_path / "scans" / "s__ball.ply", sphere + rng.normal(0, 0.01, sphere.shape))
    write_points(tmp_path / "scans" / "s__big.ply", rng.normal(size=(5000, 3)))
    (tmp_path / "manifest.csv").write_text(
        "file,kind,split\nscans/s__ball.ply,scan,scan\nscans/s__big.ply,scan,scan\n"
    )
    rows = bench.real_scans(tmp_path, ["fps", "fps,project=jet"], max_points=4000, log=print)
    assert [(r["scan"], r["method"]) for r in rows] == [
        ("s__ball", "fps"),
        ("s__ball", "fps,project=jet"),
    ]
    assert all(not r["error"] and r["components"] >= 1 for r in rows)
    # FPS keeps the noisy input points; the projection moves them onto the fits
    assert rows[1]["fit_distance"] < 0.7 * rows[0]["fit_distance"]
    table = bench.real_scan_table(rows, ["fps", "fps,project=jet"])
    assert "| fps | 1 |" in table and "fit_distance" in table


def test_quality_rows_carry_the_feature_measures_when_asked(tmp_path):
    """``features=True`` adds the measures of pcsnet.feature_metrics to each row, the input's
    thin share beside the output's; without it the rows are as before."""
    data = fake_data(tmp_path)
    kw = dict(n_input=3000, log=lambda m: None, limit=1)
    plain = bench.quality(data, "test", ["fps"], [0.0], **kw)
    rows = bench.quality(data, "test", ["fps"], [0.0], features=True, feature_samples=5000, **kw)
    assert "thin_share" not in plain[0]
    assert not rows[0]["error"]
    for key in ("spacing", "thin_share", "thin_share_input", "thin_non_manifold_edges"):
        assert key in rows[0], key
    assert 0.0 <= rows[0]["thin_share"] <= 1.0 and rows[0]["spacing"] > 0
