"""``pcsnet batch``: the per-file task without Ray, then a real local Ray (one ``ray.init``
for the module) running a few files through the CLI, with a bad file, resume and a
parameter change."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcsnet.batch import (
    REPORT_NAME,
    BatchItem,
    file_sha256,
    one_line,
    params_record,
    plan,
    process_file,
    summarize,
)
from pcsnet.cli import main
from pcsnet.errors import ParameterError
from pcsnet.io import read_points, write_points
from pcsnet.pipeline import SimplifyParams
from pcsnet.tiles import simplify_tiled

PARAMS = SimplifyParams(points=150, relax=5, threads=1)


def _clouds(folder: Path, torus, count: int = 3, n: int = 1500) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        path = folder / f"torus{i}.ply"
        write_points(path, torus(n, seed=i))
        paths.append(path)
    return paths


def _bad(folder: Path) -> Path:
    path = folder / "broken.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    return path


def test_plan_names_outputs_and_refuses_collisions(tmp_path: Path) -> None:
    items = plan(["a/x.las", "b/y.ply"], tmp_path, "ply", "obj")
    assert [i.output.name for i in items] == ["x.ply", "y.ply"]
    assert items[0].mesh == tmp_path / "x-mesh.obj"
    assert items[0].sidecar.name == "x.ply.json"
    with pytest.raises(ParameterError, match="both write x.ply"):
        plan(["a/x.las", "b/x.ply"], tmp_path)


def test_process_file_done_then_skipped_then_redone(tmp_path: Path, torus) -> None:
    (source,) = _clouds(tmp_path / "in", torus, count=1)
    item = BatchItem(source, tmp_path / "out" / "torus0.ply")
    record = params_record(PARAMS)
    first = process_file(item, record)
    assert first["status"] == "done", first
    assert first["points_out"] == 150 and len(read_points(item.output).points) == 150
    side = json.loads(item.sidecar.read_text())
    assert side["input_sha256"] == file_sha256(source) and side["params"] == record
    assert process_file(item, record)["status"] == "skipped"
    # other parameters, or other input bytes, run again
    assert process_file(item, params_record(SimplifyParams(points=120, relax=5)))["status"] == (
        "done"
    )
    write_points(source, torus(1500, seed=9))
    assert process_file(item, params_record(SimplifyParams(points=120, relax=5)))["status"] == (
        "done"
    )


def test_bad_file_is_an_entry_not_an_exception(tmp_path: Path) -> None:
    item = BatchItem(_bad(tmp_path), tmp_path / "out" / "broken.ply")
    entry = process_file(item, params_record(PARAMS))
    assert entry["status"] == "failed"
    assert "vertex" in entry["error"] and "\n" not in entry["error"]
    assert str(tmp_path) not in entry["error"]
    missing = process_file(BatchItem(tmp_path / "gone.ply", tmp_path / "o.ply"), {})
    assert missing["status"] == "failed" and str(tmp_path) not in missing["error"]


def test_tiled_file_refuses_a_mesh_and_a_size_over_the_limit(tmp_path: Path, torus) -> None:
    (source,) = _clouds(tmp_path / "in", torus, count=1)
    item = BatchItem(source, tmp_path / "out" / "torus0.ply", tmp_path / "out" / "m.ply")
    meshed = params_record(SimplifyParams(points=150, mesh=True))
    entry = process_file(item, meshed, tile_threshold=1000)
    assert entry["status"] == "failed" and "makes no mesh" in entry["error"]
    entry = process_file(item, params_record(PARAMS), tile_threshold=1000, max_points=1000)
    assert entry["status"] == "failed" and "--max-points" in entry["error"]


def test_one_line_drops_machine_paths() -> None:
    err = FileNotFoundError(2, "No such file or directory", "/some/secret/dir/scan.las")
    assert one_line(err) == "No such file or directory: scan.las"
    assert one_line(RuntimeError("first\nsecond")) == "RuntimeError: first"


def test_summarize_counts_and_rate() -> None:
    files = [{"status": "done"}, {"status": "skipped"}, {"status": "failed"}, {"status": "done"}]
    report = summarize(files, 30.0)
    assert (report["done"], report["skipped"], report["failed"]) == (2, 1, 1)
    assert report["files_per_minute"] == 4.0


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module: 2 CPUs, a small object store, no dashboard."""
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(
        num_cpus=2,
        object_store_memory=100 * 2**20,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
    )
    yield ray
    ray.shutdown()


def test_batch_on_local_ray(tmp_path: Path, torus, local_ray, capsys) -> None:
    sources = _clouds(tmp_path / "in", torus)
    bad = _bad(tmp_path / "in")
    out = tmp_path / "out"
    args = ["batch", *map(str, [*sources, bad]), "-o", str(out), "--points", "150"]
    args += ["--relax", "5", "--quiet"]
    assert main(args) == 1  # one file failed; the others were still done
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("batch: 4 files: 3 done, 0 skipped, 1 failed")
    report = json.loads((out / REPORT_NAME).read_text())
    assert [e["input"] for e in report["files"]] == [p.name for p in [*sources, bad]]
    assert [e["status"] for e in report["files"]] == ["done"] * 3 + ["failed"]
    assert "vertex" in report["files"][3]["error"]
    assert report["cluster_cpus"] == 2 and report["address"] == "local"
    for source in sources:
        assert len(read_points(out / source.with_suffix(".ply").name).points) == 150
    # the same simplify as in this process: identical points for the same seed
    here = tmp_path / "here"
    entry = process_file(BatchItem(sources[0], here / "torus0.ply"), report["params"])
    assert entry["status"] == "done"
    np.testing.assert_array_equal(
        read_points(here / "torus0.ply").points, read_points(out / "torus0.ply").points
    )
    # resume: the finished files are skipped
    assert main(args) == 1
    report = json.loads((out / REPORT_NAME).read_text())
    assert [e["status"] for e in report["files"]] == ["skipped"] * 3 + ["failed"]
    assert main(["batch", *map(str, sources), "-o", str(out), "--points", "150", "--quiet"]) == 0


def _sheet(path: Path, n: int = 24000) -> Path:
    xy = np.random.default_rng(5).uniform(0.0, 1.0, (n, 2))
    np.save(path, np.c_[xy, 0.05 * np.sin(6 * xy[:, 0])])
    return path


def _tiled_result(path: Path, points: int):
    """The tiled path in this process, as the batch's tile flags below ask for it."""
    params = SimplifyParams(points=points, relax=5, threads=1)
    return simplify_tiled(path, params, tile_points=8000)


TILE_FLAGS = ["--tile-threshold", "10000", "--tile-points", "8000"]


def test_large_file_takes_the_tiled_path_on_local_ray(tmp_path: Path, local_ray) -> None:
    source = _sheet(tmp_path / "sheet.npy")
    out = tmp_path / "out"
    args = ["batch", str(source), "-o", str(out), "--points", "2400", "--relax", "5"]
    assert main([*args, "--quiet", *TILE_FLAGS]) == 0
    side = json.loads((out / "sheet.ply.json").read_text())
    assert side["meta"]["tiled"] and side["meta"]["tiles"] == 3
    got = read_points(out / "sheet.ply")
    assert got.points.shape == (2400, 3)
    here = _tiled_result(source, 2400)
    np.testing.assert_array_equal(got.points, here.points)
    # the normals fitted in the tiles, oriented over the whole output, are in the file
    np.testing.assert_array_equal(got.normals, here.normals)
    assert side["meta"]["attributes"] == "attributes kept: normals (fitted); dropped: none"


def test_tiled_laz_keeps_its_fields_and_header_on_local_ray(tmp_path: Path, local_ray) -> None:
    """A LAZ file above the tile threshold comes out as LAZ with its classification and
    intensity carried (each point's nearest input point's) and the input's scale kept."""
    pytest.importorskip("lazrs")
    rng = np.random.default_rng(7)
    xy = rng.uniform(0.0, 100.0, (24000, 2))
    pts = np.c_[xy, 5.0 * np.sin(0.06 * xy[:, 0])]
    fields = {
        "classification": rng.integers(1, 7, 24000).astype(np.uint8),
        "intensity": rng.integers(1, 60000, 24000).astype(np.uint16),
    }
    source = tmp_path / "survey.laz"
    write_points(source, pts, attributes=fields)
    out = tmp_path / "out"
    args = ["batch", str(source), "-o", str(out), "--points", "2400", "--relax", "5"]
    assert main([*args, "--format", "laz", "--quiet", *TILE_FLAGS]) == 0
    side = json.loads((out / "survey.laz.json").read_text())
    assert side["meta"]["tiled"]
    assert side["meta"]["attributes"] == (
        "attributes kept: classification, intensity, normals (fitted); dropped: none"
    )
    got, whole = read_points(out / "survey.laz"), read_points(source)
    assert got.points.shape == (2400, 3) and got.normals is not None
    nearest = cKDTree(whole.points).query(got.points, k=1)[1]
    for name in fields:
        np.testing.assert_array_equal(got.attributes[name], whole.attributes[name][nearest])
    import laspy

    with laspy.open(source) as a, laspy.open(out / "survey.laz") as b:
        np.testing.assert_array_equal(a.header.scales, b.header.scales)
        # the output's own extent would give other offsets: these are the input header's
        np.testing.assert_array_equal(a.header.offsets, b.header.offsets)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def two_node_cluster(tmp_path_factory: pytest.TempPathFactory):
    """A head and a worker node (``ray start``, one CPU each) on 127.0.0.1 with their own
    temp folder and token; yields (address, env). Each node runs in its own process group,
    stopped by that group's id at the end."""
    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).with_name("ray")
    temp = Path(tempfile.mkdtemp(prefix="pcsray", dir="/tmp"))  # short: socket paths
    port = _free_port()
    address = f"127.0.0.1:{port}"
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
    }
    env.pop("RAY_ADDRESS", None)
    common = ["--block", "--num-cpus", "1", "--node-ip-address", "127.0.0.1"]
    common += ["--object-store-memory", str(100 * 2**20)]
    head = [str(ray_bin), "start", "--head", "--port", str(port), *common]
    head += ["--include-dashboard", "false", "--temp-dir", str(temp)]
    worker = [str(ray_bin), "start", "--address", address, *common]
    logs = tmp_path_factory.mktemp("ray-logs")
    procs: list[subprocess.Popen] = []

    def start(cmd: list[str], name: str) -> None:
        log = open(logs / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=log, start_new_session=True))

    def started(name: str) -> bool:
        return "Ray runtime started" in (logs / f"{name}.log").read_text(errors="replace")

    try:
        start(head, "head")
        deadline = time.monotonic() + 120
        while not (len(procs) == 2 and started("worker")):
            if any(p.poll() is not None for p in procs):
                pytest.fail(f"a ray node exited: {(logs / 'head.log').read_text()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("the two-node Ray cluster did not come up in 120 s")
            if len(procs) == 1 and started("head"):
                start(worker, "worker")
            time.sleep(0.5)
        yield address, env
    finally:
        for proc in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in reversed(procs):
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
            # the node's daemons share its process group: none may outlive the test
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_batch_on_two_node_cluster(tmp_path: Path, torus, two_node_cluster) -> None:
    address, env = two_node_cluster
    sources = _clouds(tmp_path / "in", torus, count=4, n=3000)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pcsnet.cli", "batch", *map(str, sources), "-o", str(out)]
    cmd += ["--points", "300", "--relax", "5", "--quiet", "--address", address]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "4 files: 4 done" in run.stdout
    report = json.loads((out / REPORT_NAME).read_text())
    assert report["address"] == "cluster" and report["cluster_cpus"] == 2
    assert report["nodes"] == 2  # both nodes ran files
    for source in sources:
        assert len(read_points(out / source.name).points) == 300
    # one large cloud by tiles on both nodes, the cluster named by RAY_ADDRESS this time:
    # the same points as in this process
    big = _sheet(tmp_path / "in" / "sheet.npy")
    cmd = [sys.executable, "-m", "pcsnet.cli", "batch", str(big), "-o", str(out), *TILE_FLAGS]
    cmd += ["--points", "2400", "--relax", "5", "--quiet"]
    run = subprocess.run(
        cmd, env={**env, "RAY_ADDRESS": address}, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-2000:]
    side = json.loads((out / "sheet.ply.json").read_text())
    assert side["meta"]["tiles"] == 3
    assert json.loads((out / REPORT_NAME).read_text())["address"] == "cluster"
    got, here = read_points(out / "sheet.ply"), _tiled_result(big, 2400)
    np.testing.assert_array_equal(got.points, here.points)
    np.testing.assert_array_equal(got.normals, here.normals)


def test_simplify_on_ray_is_simplify(torus, local_ray) -> None:
    from pcsnet.distributed import simplify_on_ray
    from pcsnet.errors import ParameterError as BadParameter
    from pcsnet.pipeline import simplify

    points = torus(2000, seed=3)
    stages: list[str] = []
    got = simplify_on_ray(points, PARAMS, None, lambda stage, f: stages.append(stage))
    np.testing.assert_array_equal(got.points, simplify(points, PARAMS).points)
    assert stages == ["infer", "done"]
    with pytest.raises(BadParameter, match="fewer than"):
        simplify_on_ray(points, SimplifyParams(points=5000), None)


def test_unreachable_cluster_is_one_line_in_seconds(tmp_path: Path, torus, capsys) -> None:
    pytest.importorskip("ray")
    (source,) = _clouds(tmp_path / "in", torus, count=1)
    port = _free_port()  # nothing listens there
    args = ["batch", str(source), "-o", str(tmp_path / "out"), "--address", f"127.0.0.1:{port}"]
    t = time.monotonic()
    assert main([*args, "--quiet"]) == 2
    assert time.monotonic() - t < 30
    err = capsys.readouterr().err.strip()
    assert err == f"pcsnet: error: cannot reach the Ray cluster at 127.0.0.1:{port}: " + (
        "Connection refused"
    )


@pytest.mark.slow
def test_service_jobs_run_on_the_cluster(two_node_cluster, start_server, monkeypatch, torus):
    """PCSNET_RAY_ADDRESS: the service's jobs are simplified on the cluster, same answer."""
    import httpx

    from pcsnet.io import points_to_bytes, read_points_bytes
    from pcsnet.pipeline import simplify

    address, env = two_node_cluster
    for key in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED"):
        monkeypatch.setenv(key, env[key])
    server = start_server(ray_address=address)
    points = torus(3000, seed=4)
    upload = {"file": ("torus.ply", points_to_bytes(points, "ply"))}
    with httpx.Client(base_url=server.url, timeout=60) as client:
        job = client.post("/v1/jobs", files=upload, data={"points": "300"}).raise_for_status()
        job_id = job.json()["id"]
        deadline = time.monotonic() + 240
        while (state := client.get(f"/v1/jobs/{job_id}").json())["status"] not in (
            "done",
            "failed",
        ):
            assert time.monotonic() < deadline, state
            time.sleep(0.5)
        assert state["status"] == "done", state
        body = client.get(f"/v1/jobs/{job_id}/result").raise_for_status().content
    got = read_points_bytes(body, "out.ply").points
    want = simplify(points, SimplifyParams(points=300, threads=1)).points
    np.testing.assert_allclose(got, want, atol=1e-9)
