"""Shared fixtures of the service and client tests: the model to serve, tiny clouds made in
code, and real uvicorn servers in subprocesses on free loopback ports."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def finished_job(client: httpx.Client, job_id: str, timeout: float = 60.0) -> dict:
    """Poll GET /v1/jobs/{id} until the job is done or failed; its last record."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").raise_for_status().json()
        if job["status"] in ("done", "failed"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s")


def bench_script(name: str):
    """Import ``bench/<name>.py`` (a script folder, not a package) once per session."""
    import importlib.util

    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


SHIPPED_MODEL = ROOT / "models" / "pcsnet-uniform.onnx"
SMOKE_MODEL = Path("/tmp/smoke.onnx")


def _build_smoke_model(out_dir: Path) -> Path:
    """Train the smoke config for its few steps and export it (a fresh CI machine)."""
    out = out_dir / "smoke.onnx"
    py = sys.executable
    train = [py, "-m", "training", "train", "--config", "training/configs/smoke.toml", "--quiet"]
    subprocess.run(train, cwd=ROOT, check=True, timeout=900)
    export = [py, "-m", "model_export", "--checkpoint", "training/checkpoints/smoke/last.pt"]
    subprocess.run([*export, "--out", str(out)], cwd=ROOT, check=True, timeout=900)
    return out


@pytest.fixture(scope="session")
def service_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """$PCSNET_TEST_MODEL, else the shipped model, else /tmp/smoke.onnx, else a fresh
    smoke model built into a temporary folder."""
    if os.environ.get("PCSNET_TEST_MODEL"):
        return Path(os.environ["PCSNET_TEST_MODEL"])
    for candidate in (SHIPPED_MODEL, SMOKE_MODEL):
        if candidate.is_file():
            return candidate
    return _build_smoke_model(tmp_path_factory.mktemp("model"))


@pytest.fixture(scope="session")
def torus() -> Callable[..., np.ndarray]:
    """``torus(n, seed)``: (n, 3) float64 points uniform in the angles of a ring torus."""

    def make(n: int, seed: int = 0, major: float = 1.0, minor: float = 0.35) -> np.ndarray:
        u, v = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, (2, n))
        ring = major + minor * np.cos(v)
        return np.stack([ring * np.cos(u), ring * np.sin(u), minor * np.sin(v)], axis=1)

    return make


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """A real service process: ``python -c serve(...)`` or ``python -m uvicorn
    service.main:app``, configured only through PCSNET_* variables."""

    def __init__(self, env: dict[str, str], log_path: Path, via_uvicorn: bool = False) -> None:
        self.env, self.log_path, self.via_uvicorn = env, log_path, via_uvicorn
        self.port = 0
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0, healthy: bool = True) -> ServerProcess:
        """Start and wait until /healthz answers 200 (``healthy=False``: answers at all)."""
        self.port = _free_port()
        if self.via_uvicorn:
            cmd = ["-m", "uvicorn", "service.main:app", "--host", "127.0.0.1"]
            cmd += ["--port", str(self.port), "--no-access-log"]
        else:
            cmd = ["-c", f"from service.main import serve; serve('127.0.0.1', {self.port})"]
        env = {**os.environ, **self.env}
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, *cmd], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
        )
        log.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                status = httpx.get(f"{self.url}/healthz", timeout=2).status_code
                if status == 200 or not healthy:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"server not healthy after {timeout} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self) -> None:
        """SIGTERM (graceful), then SIGKILL if it lingers."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def kill(self) -> None:
        """SIGKILL: the process dies mid-work, as in a crash or an OOM kill."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)


@pytest.fixture(scope="session")
def start_server(
    service_model: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Callable[..., ServerProcess]]:
    """``start_server(data_dir=None, via_uvicorn=False, healthy=True, **settings)``: a
    started server, healthy unless told otherwise; settings are given by name
    (``max_queue=0`` sets PCSNET_MAX_QUEUE). All are stopped at the end."""
    servers: list[ServerProcess] = []

    def start(
        data_dir: Path | None = None,
        via_uvicorn: bool = False,
        healthy: bool = True,
        **settings: object,
    ) -> ServerProcess:
        data_dir = data_dir or tmp_path_factory.mktemp("data")
        env = {
            "PCSNET_MODEL_PATH": str(service_model),
            "PCSNET_DATA_DIR": str(data_dir),
            "PCSNET_THREADS": "1",
            "PCSNET_API_KEY": "",
        }
        env |= {f"PCSNET_{k.upper()}": str(v) for k, v in settings.items()}
        log_path = data_dir.parent / f"{data_dir.name}-server.log"
        server = ServerProcess(env, log_path, via_uvicorn)
        servers.append(server)
        return server.start(healthy=healthy)

    yield start
    for server in servers:
        server.stop()


@pytest.fixture(scope="session")
def live_server(start_server: Callable[..., ServerProcess]) -> ServerProcess:
    """The shared server of the smoke tests: small limits so that the limit tests stay cheap
    (1 MB uploads, 30K points), two workers and room for eight more requests."""
    return start_server(max_upload_bytes=1_000_000, max_points=30_000, workers=2, max_queue=8)
