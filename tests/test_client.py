"""The batch client: end to end against the live server (conftest.py), retry logic against
a scripted transport, and the command-line contract (exit codes, one-line reasons)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from pcsnet import client as pc
from pcsnet.io import POINT_READ_FORMATS, points_to_bytes, read_mesh, read_points


def test_client_formats_match_the_core():
    assert pc.POINT_FORMATS == POINT_READ_FORMATS


@pytest.fixture
def clouds(tmp_path: Path, torus) -> Path:
    """A folder of three small clouds in three formats, plus a file the client ignores."""
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "a.ply").write_bytes(points_to_bytes(torus(3000, seed=1), "ply"))
    np.savetxt(folder / "b.xyz", torus(3000, seed=2))
    np.save(folder / "c.npy", torus(3000, seed=3))
    (folder / "notes.md").write_text("not a cloud")
    return folder


def run_client(capsys, *argv: str) -> tuple[int, str, str]:
    code = pc.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_batch_end_to_end_and_resume(live_server, clouds, tmp_path, capsys):
    out_dir = tmp_path / "out"
    args = ["--server", live_server.url, "simplify", str(clouds), "-o", str(out_dir)]
    args += ["--points", "300", "--concurrency", "3"]
    code, out, err = run_client(capsys, *args)
    assert code == 0, err
    names = sorted(p.name for p in out_dir.glob("*.ply"))
    assert [n.split("-")[0] for n in names] == ["a", "b", "c"]
    assert all(n.endswith(".simplified.ply") for n in names)
    for name in names:
        assert read_points(out_dir / name).points.shape == (300, 3)
        assert (out_dir / f"{name}.json").is_file()  # the record the resume checks
    assert out.count(" done ") == 3 and "3 done, 0 skipped, 0 failed" in err
    mtimes = {p: p.stat().st_mtime_ns for p in out_dir.iterdir()}

    # a second run resumes: everything is there already
    code, out, err = run_client(capsys, *args)
    assert code == 0 and "0 done, 3 skipped, 0 failed" in err
    assert {p: p.stat().st_mtime_ns for p in out_dir.iterdir()} == mtimes

    # a bad file fails alone, named, with one line of reason and no trace
    (clouds / "broken.xyz").write_text("1 2 nope\n")
    code, out, err = run_client(capsys, *args)
    assert code == 1
    failed = [line for line in err.splitlines() if line.startswith("failed:")]
    assert len(failed) == 1 and "broken.xyz" in failed[0] and "HTTP 400 bad_input" in failed[0]
    assert "Traceback" not in err and "0 done, 3 skipped, 1 failed" in err
    assert not any(p.name.startswith(".") for p in out_dir.iterdir())  # no partial files


def test_glob_mesh_and_ratio(live_server, clouds, tmp_path, capsys):
    out_dir = tmp_path / "meshes"
    pattern = str(clouds / "*.xyz")
    args = ["--server", live_server.url, "simplify", pattern, str(clouds / "a.ply")]
    args += ["-o", str(out_dir), "--ratio", "0.1", "--mesh", "obj"]
    code, out, err = run_client(capsys, *args)
    assert code == 0, err
    meshes = sorted(p.name for p in out_dir.glob("*.mesh.obj"))
    assert [n.split("-")[0] for n in meshes] == ["a", "b"]
    assert len(list(out_dir.glob("*.simplified.ply"))) == 2  # --mesh writes the points too
    vertices, faces = read_mesh(out_dir / meshes[1])
    assert len(faces) > 0 and len(vertices) >= 300


def test_api_key_from_environment(start_server, clouds, tmp_path, capsys, monkeypatch):
    server = start_server(api_key="k3y")
    args = ["--server", server.url, "simplify", str(clouds / "a.ply"), "-o", str(tmp_path)]
    args += ["--points", "100", "--retries", "0"]
    code, _, err = run_client(capsys, *args)
    assert code == 1 and "401" in err
    monkeypatch.setenv("PCSNET_API_KEY", "k3y")
    code, _, err = run_client(capsys, *args)
    assert code == 0, err


def test_unreachable_server_is_one_line(tmp_path, clouds, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = ["--server", f"http://127.0.0.1:{port}", "simplify", str(clouds), "-o", str(tmp_path)]
    code, _, err = run_client(capsys, *args, "--points", "10", "--retries", "0")
    assert code == 1
    assert "cannot reach" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_missing_inputs_fail_by_name(tmp_path, capsys):
    missing = str(tmp_path / "nope.ply")
    code, _, err = run_client(capsys, "simplify", missing, "-o", str(tmp_path), "--points", "10")
    assert code == 1 and "nope.ply: no such file or directory" in err


def test_usage_errors_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        pc.main(["simplify", "x.ply", "-o", str(tmp_path), "--points", "3", "--ratio", "0.1"])
    assert info.value.code == 2
    assert pc.main(["simplify", "x.ply", "-o", str(tmp_path), "--ratio", "2"]) == 2


def test_local_mode(service_model, clouds, tmp_path, capsys):
    args = ["simplify", str(clouds / "c.npy"), "-o", str(tmp_path), "--points", "200"]
    code, _, err = run_client(capsys, *args, "--local", "--model", str(service_model))
    assert code == 0, err
    (out,) = tmp_path.glob("c-*.simplified.ply")
    assert read_points(out).points.shape == (200, 3)


def test_plan_names_are_unique_and_stable(tmp_path):
    files = [tmp_path / "x" / "cloud.ply", tmp_path / "y" / "cloud.xyz", tmp_path / "z.ply"]
    for i, f in enumerate(files):
        f.parent.mkdir(exist_ok=True)
        f.write_bytes(b"content %d" % i)
    tasks = pc.plan(files, tmp_path / "out", pc.Options(points=5, mesh="obj"))
    names = [t.mesh_output.name for t in tasks]
    assert len(set(names)) == 3 and all(n.endswith(".mesh.obj") for n in names)
    again = pc.plan(files, tmp_path / "out", pc.Options(ratio=0.5, mesh="obj"))
    assert names == [t.mesh_output.name for t in again]  # stable across runs and parameters
    assert [t.output.name.split(".")[1] for t in tasks] == ["simplified"] * 3


def test_console_script_is_installed():
    script = Path(sys.executable).with_name("pcsnet-client")
    if not script.exists():
        pytest.skip("pcsnet-client is not installed in this environment")
    done = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "simplify" in done.stdout


# ------------------------------------------------------------------ retries, scripted


class Script:
    """A fake service: each route answers from its own list of responses, in order."""

    def __init__(self, routes: dict[tuple[str, str], list]) -> None:
        self.routes, self.calls = routes, []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        key = (request.method, request.url.path)
        self.calls.append(key)
        answer = self.routes[key].pop(0) if len(self.routes[key]) > 1 else self.routes[key][0]
        if isinstance(answer, Exception):
            raise answer
        return answer


def _job(status: str, progress: float = 0.0, error=None) -> httpx.Response:
    body = {"id": "a" * 32, "status": status, "progress": progress, "stage": "infer"}
    return httpx.Response(200, json=body | {"error": error, "result": {"points": 5}})


def _busy(status: int = 429) -> httpx.Response:
    body = {"error": {"code": "queue_full", "message": "busy"}}
    return httpx.Response(status, json=body, headers={"Retry-After": "3"})


def test_retries_honour_retry_after_and_connection_errors(tmp_path):
    job = "/v1/jobs/" + "a" * 32
    script = Script(
        {
            ("POST", "/v1/jobs"): [_busy(), httpx.ConnectError("refused"), _job("queued")],
            ("GET", job): [_busy(503), _job("running", 0.5), _job("done", 1.0)],
            ("GET", job + "/result"): [httpx.Response(200, content=b"ply-bytes")],
            ("DELETE", job): [httpx.Response(204)],
        }
    )
    sleeps: list[float] = []
    client = pc.ServiceClient(
        "http://test", backoff=pc.Backoff(retries=3, sleep=sleeps.append), poll=0,
        transport=httpx.MockTransport(script),
    )  # fmt: skip
    src = tmp_path / "a.ply"
    src.write_bytes(b"whatever")
    task = pc.Task(src, tmp_path / "a.simplified.ply")
    seen = []
    pc.run_remote(task, client, pc.Options(points=5), lambda s, f: seen.append((s, f)))
    assert task.output.read_bytes() == b"ply-bytes" and task.points == 5
    assert sleeps[0] == 3.0 and sleeps[2] == 3.0  # Retry-After wins over the backoff
    assert 0 < sleeps[1] <= 1.0  # connection error: jittered exponential backoff
    assert ("infer", 0.5) in seen and script.calls[-1] == ("DELETE", job)


def test_retries_give_up_with_the_servers_reason(tmp_path):
    script = Script({("POST", "/v1/jobs"): [_busy()]})
    client = pc.ServiceClient(
        "http://test", backoff=pc.Backoff(retries=2, sleep=lambda s: None),
        transport=httpx.MockTransport(script),
    )  # fmt: skip
    src = tmp_path / "a.ply"
    src.write_bytes(b"x")
    with pytest.raises(pc.ClientError, match="HTTP 429 queue_full: busy"):
        client.submit(src, pc.Options(points=5))
    assert len(script.calls) == 3


def test_interrupted_job_is_submitted_again(tmp_path):
    job = "/v1/jobs/" + "a" * 32
    interrupted = {"code": "interrupted", "message": "the server stopped"}
    script = Script(
        {
            ("POST", "/v1/jobs"): [_job("queued")],
            ("GET", job): [_job("failed", error=interrupted), _job("done", 1.0)],
            ("GET", job + "/result"): [httpx.Response(200, content=b"ok")],
            ("DELETE", job): [httpx.Response(204)],
        }
    )
    client = pc.ServiceClient(
        "http://test", backoff=pc.Backoff(retries=2, sleep=lambda s: None), poll=0,
        transport=httpx.MockTransport(script),
    )  # fmt: skip
    src = tmp_path / "a.ply"
    src.write_bytes(b"x")
    task = pc.Task(src, tmp_path / "out.ply")
    pc.run_remote(task, client, pc.Options(points=5), lambda s, f: None)
    assert script.calls.count(("POST", "/v1/jobs")) == 2 and task.output.read_bytes() == b"ok"


def test_summary_table_lists_every_file():
    tasks = [
        pc.Task(Path("a.ply"), Path("o/a.simplified.ply"), "done", None, 300, None, 0.5),
        pc.Task(Path("b.xyz"), Path("o/b.simplified.ply"), "failed", "HTTP 400 bad_input: x"),
    ]
    table = pc.summary_table(tasks).splitlines()
    assert table[0].split() == ["file", "status", "points", "faces", "seconds", "output"]
    assert table[2].split() == ["a.ply", "done", "300", "0.50", "o/a.simplified.ply"]
    assert table[3].split() == ["b.xyz", "failed", "-"]
    assert "\x1b" not in "\n".join(table)  # plain text, no colour codes


# ------------------------------------------------------------------ resume, names, retries


def test_resume_is_keyed_by_parameters_and_force(live_server, clouds, tmp_path, capsys):
    """A rerun with other parameters once reported "skipped" and kept the old results."""
    out_dir = tmp_path / "out"
    base = ["--server", live_server.url, "simplify", str(clouds / "a.ply"), "-o", str(out_dir)]
    code, _, err = run_client(capsys, *base, "--ratio", "0.1")
    assert code == 0 and "1 done, 0 skipped" in err, err
    (out,) = out_dir.glob("*.simplified.ply")
    assert len(read_points(out)) == 300
    code, _, err = run_client(capsys, *base, "--ratio", "0.02")
    assert code == 0 and "1 done, 0 skipped" in err, err
    assert len(read_points(out)) == 60
    code, _, err = run_client(capsys, *base, "--ratio", "0.02")
    assert "0 done, 1 skipped" in err
    code, _, err = run_client(capsys, *base, "--ratio", "0.02", "--force")
    assert "1 done, 0 skipped" in err
    (clouds / "a.ply").write_bytes(
        points_to_bytes(np.random.default_rng(9).normal(size=(900, 3)), "ply")
    )
    code, _, err = run_client(capsys, *base, "--ratio", "0.02")
    assert "1 done, 0 skipped" in err  # new content: not the old result


def test_same_base_name_in_two_folders(live_server, tmp_path, capsys, torus):
    """a/scan.ply then b/scan.ply into one folder: the second was once "skipped"."""
    for i, folder in enumerate(("a", "b")):
        (tmp_path / folder).mkdir()
        data = points_to_bytes(torus(2000, seed=10 + i), "ply")
        (tmp_path / folder / "scan.ply").write_bytes(data)
    out_dir = tmp_path / "out"
    for folder in ("a", "b"):
        args = ["--server", live_server.url, "simplify", str(tmp_path / folder / "scan.ply")]
        code, _, err = run_client(capsys, *args, "-o", str(out_dir), "--points", "100")
        assert code == 0 and "1 done, 0 skipped" in err, err
    outputs = sorted(out_dir.glob("scan*.simplified.ply"))
    assert len(outputs) == 2
    firsts = {tuple(read_points(p).points[0]) for p in outputs}
    assert len(firsts) == 2


def test_each_retry_is_a_visible_line(tmp_path, clouds, capsys):
    """With the server down the client once retried silently for about 21 s."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = ["--server", f"http://127.0.0.1:{port}", "simplify", str(clouds), "-o", str(tmp_path)]
    t = time.monotonic()
    code, _, err = run_client(capsys, *args, "--points", "10")
    assert code == 1 and time.monotonic() - t < 8
    retries = [line for line in err.splitlines() if "retry" in line]
    assert retries and all("cannot reach" in line for line in retries)
    assert "Traceback" not in err


def test_scripted_retries_are_reported(tmp_path):
    lines: list[str] = []
    script = Script({("POST", "/v1/jobs"): [_busy(), _busy(), _job("queued")]})
    client = pc.ServiceClient(
        "http://test", backoff=pc.Backoff(retries=3, sleep=lambda s: None),
        transport=httpx.MockTransport(script), notify=lines.append,
    )  # fmt: skip
    src = tmp_path / "a.ply"
    src.write_bytes(b"x")
    client.submit(src, pc.Options(points=5))
    assert len(lines) == 2 and "retry 1/3" in lines[0] and "HTTP 429 queue_full" in lines[0]


def test_local_mesh_writes_points_and_mesh(service_model, clouds, tmp_path, capsys):
    args = ["simplify", str(clouds / "a.ply"), "-o", str(tmp_path), "--points", "300"]
    code, _, err = run_client(
        capsys, *args, "--mesh", "ply", "--local", "--model", str(service_model)
    )
    assert code == 0, err
    (points,) = tmp_path.glob("a-*.simplified.ply")
    (mesh,) = tmp_path.glob("a-*.mesh.ply")
    assert len(read_points(points)) == 300 and len(read_mesh(mesh)[1]) > 0


def test_start_up_check_waits_for_a_busy_server_not_for_a_dead_one(tmp_path):
    """A 503 while the model loads is retried the full count; a refused connection twice."""
    lines: list[str] = []
    script = Script({("GET", "/healthz"): [_busy(503)] * 4 + [httpx.Response(200, json={})]})
    client = pc.ServiceClient(
        "http://test", backoff=pc.Backoff(retries=6, sleep=lambda s: None),
        transport=httpx.MockTransport(script), notify=lines.append,
    )  # fmt: skip
    client.check("pcsnet")
    assert len(lines) == 4 and "retry 4/6" in lines[-1]
    lines.clear()
    script = Script({("GET", "/healthz"): [httpx.ConnectError("refused")]})
    client = pc.ServiceClient(
        "http://test", backoff=pc.Backoff(retries=6, sleep=lambda s: None),
        transport=httpx.MockTransport(script), notify=lines.append,
    )  # fmt: skip
    with pytest.raises(pc.ClientError, match="cannot reach"):
        client.check("pcsnet")
    assert len(lines) == 2 and "retry 2/2" in lines[-1]


def test_stage_switches_reach_the_server_and_the_local_run(
    live_server, service_model, clouds, tmp_path, capsys, torus
):
    """``--project none --relax 0`` gives the library call's points with those settings,
    through the server and with ``--local``; the defaults send no stage fields, so the
    records of earlier runs with the defaults still match."""
    from pcsnet.pipeline import SimplifyParams, simplify

    sent = set(pc.Options(points=3).form())
    assert sent == {"mode", "method", "output", "format", "seed", "attributes", "points"}
    want = simplify(
        torus(3000, seed=3),
        SimplifyParams(points=200, model=service_model, project="none", relax=0),
    ).points
    src = str(clouds / "c.npy")
    for where, extra in (
        ("server", ["--server", live_server.url]),
        ("local", ["--local", "--model", str(service_model)]),
    ):
        out_dir = tmp_path / where
        argv = ["simplify", src, "-o", str(out_dir), "--points", "200"]
        argv += ["--project", "none", "--relax", "0", "--no-progress"]
        if where == "server":
            argv = extra + argv
        else:
            argv += extra
        code, _, err = run_client(capsys, *argv)
        assert code == 0, err
        (out,) = out_dir.glob("c-*.simplified.ply")
        np.testing.assert_allclose(read_points(out).points, want, atol=1e-9)
    assert pc.main(["simplify", src, "-o", str(tmp_path), "--points", "3", "--relax", "200"]) == 2


@pytest.mark.parametrize("field", ["fit_average", "data_filter"])
def test_auto_on_off_stage_is_sent_only_when_not_the_default(field):
    flag = "--" + field.replace("_", "-")
    assert field not in pc.Options(points=3).form()
    assert pc.Options(points=3, **{field: "off"}).form()[field] == "off"
    base = ["simplify", "a.ply", "-o", "out", "--points", "9"]
    assert getattr(pc._parser().parse_args([*base, flag, "on"]), field) == "on"
    with pytest.raises(SystemExit):
        pc._parser().parse_args([*base, flag, "always"])


def test_the_manifold_repair_is_sent_only_when_off():
    assert "manifold" not in pc.Options(points=3).form()
    assert pc.Options(points=3, manifold="off").form()["manifold"] == "off"
    base = ["simplify", "a.ply", "-o", "out", "--points", "9"]
    assert pc._parser().parse_args([*base, "--manifold", "off"]).manifold == "off"
    with pytest.raises(SystemExit):
        pc._parser().parse_args([*base, "--manifold", "auto"])


@pytest.mark.parametrize("field", ["wedge", "rim_pull", "smooth_input"])
def test_an_off_by_default_stage_is_sent_only_when_on(field):
    assert field not in pc.Options(points=3).form()
    assert pc.Options(points=3, **{field: "on"}).form()[field] == "on"
    base = ["simplify", "a.ply", "-o", "out", "--points", "9"]
    flag = "--" + field.replace("_", "-")
    assert getattr(pc._parser().parse_args([*base, flag, "on"]), field) == "on"
    with pytest.raises(SystemExit):
        pc._parser().parse_args([*base, flag, "auto"])


def test_saliency_source_is_sent_only_when_asked():
    assert "saliency" not in pc.Options(points=3, mode="adaptive").form()
    form = pc.Options(points=3, mode="adaptive", saliency="network").form()
    assert form["saliency"] == "network" and form["mode"] == "adaptive"
    base = ["simplify", "a.ply", "-o", "out", "--points", "9"]
    args = pc._parser().parse_args([*base, "--saliency", "network"])
    assert args.saliency == "network"
    with pytest.raises(SystemExit) as exc:
        pc._parser().parse_args([*base, "--saliency", "magic"])
    assert exc.value.code == 2
