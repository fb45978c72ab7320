"""The service image's recipe, checked without building it (no Docker engine in CI): what it
installs, what it carries, what it leaves out."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()


def image_requirements(extras: str | None) -> list[str]:
    """The image's install list: the requirements line's own script run against
    pyproject.toml with the build argument EXTRAS (None: the Dockerfile's default)."""
    line = next(ln for ln in DOCKERFILE.splitlines() if "> /tmp/requirements.txt" in ln)
    script = re.search(r'python -c "(.*)" > /tmp/requirements.txt', line).group(1)
    env = {k: v for k, v in os.environ.items() if k != "EXTRAS"}
    if extras is not None:
        env["EXTRAS"] = extras
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def test_default_image_is_lean():
    default = re.search(r"^ARG EXTRAS=(\S+)$", DOCKERFILE, re.M).group(1)
    assert default == "las"
    listed = image_requirements(default)
    assert any(r.startswith("onnxruntime==") for r in listed)
    assert any(r.startswith("laspy==") for r in listed)
    for heavy in ("open3d", "trimesh", "torch"):
        assert not any(r.startswith(heavy) for r in listed), (heavy, listed)
    with_open3d = image_requirements("las,open3d")
    assert any(r.startswith("open3d-cpu==") for r in with_open3d)


def test_image_carries_the_models_in_the_package_and_the_built_viewer():
    # the models come with the non-editable install (pcsnet/_models), checked in the build
    assert "COPY models/" not in DOCKERFILE and "PCSNET_MODEL_PATH" not in DOCKERFILE
    assert "pip install --no-deps ." in DOCKERFILE and "models_dir()" in DOCKERFILE
    # three.js from the lock file, in a node stage, served from PCSNET_VIEWER_DIR
    assert "npm ci" in DOCKERFILE and "COPY --from=viewer /viewer /app/viewer" in DOCKERFILE
    assert "PCSNET_VIEWER_DIR=/app/viewer" in DOCKERFILE
    ignore = (ROOT / "docker" / "Dockerfile.dockerignore").read_text().split()
    assert "experiments" in ignore and "viewer/node_modules" in ignore
