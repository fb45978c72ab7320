"""A real service process for the bench scripts: ``python -c serve(...)`` on a free loopback
port, configured only through PCSNET_* variables (the test suite has its own twin in
tests/conftest.py)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
HOOKS = Path(__file__).resolve().parent / "hooks"  # sitecustomize.py: PCSNET_FAULT injection


def default_model() -> Path:
    """The shipped model when it exists, else /tmp/mid.onnx, else /tmp/smoke.onnx."""
    for candidate in (ROOT / "models" / "pcsnet-uniform.onnx", Path("/tmp/mid.onnx")):
        if candidate.is_file():
            return candidate
    return Path("/tmp/smoke.onnx")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """Start, stop (SIGTERM) or kill (SIGKILL) one service process."""

    def __init__(self, data_dir: Path, model: Path, fault: str | None = None, **settings) -> None:
        self.data_dir, self.model, self.fault, self.settings = data_dir, model, fault, settings
        self.port = 0
        self.proc: subprocess.Popen | None = None
        self.log_path = data_dir.parent / f"{data_dir.name}-server.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        env = {**os.environ, "PCSNET_MODEL_PATH": str(self.model), "PCSNET_API_KEY": ""}
        env |= {"PCSNET_DATA_DIR": str(self.data_dir), "PCSNET_THREADS": "1"}
        env |= {f"PCSNET_{k.upper()}": str(v) for k, v in self.settings.items()}
        if self.fault:
            env["PCSNET_FAULT"] = self.fault
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HOOKS), env.get("PYTHONPATH")]))
        return env

    def start(self, timeout: float = 60.0) -> Service:
        self.port = free_port()
        code = f"from service.main import serve; serve('127.0.0.1', {self.port})"
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", code], cwd=ROOT, env=self.env(), stdout=log, stderr=log
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"server exited with {self.proc.returncode}: {self.log()[-2000:]}"
                )
            try:
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"server not healthy after {timeout} s: {self.log()[-2000:]}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait(self, timeout: float = 30.0) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout=timeout)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.kill()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=15)
