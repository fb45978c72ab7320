"""Where the shipped models are: one resolver for the CLI, the service and the library.

In order: ``$PCSNET_MODELS_DIR`` (a folder holding the shipped files), the copy inside the
installed package (``pcsnet/_models``, written by the build of a wheel or a non-editable
install), then the source tree's ``models/`` (an editable install or a checkout).
``$PCSNET_MODEL_PATH`` still names one uniform model file directly.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_MODELS = Path(__file__).resolve().parent / "_models"
SOURCE_MODELS = Path(__file__).resolve().parents[1] / "models"
# The files a non-editable install carries: one model per mode, the saliency network and
# their cards
SHIPPED = (
    "pcsnet-uniform.onnx",
    "pcsnet-uniform.md",
    "pcsnet-adaptive.onnx",
    "pcsnet-adaptive.md",
    "pcsnet-saliency.onnx",
    "pcsnet-saliency.md",
)


def models_dir() -> Path:
    """The folder of the shipped models (see the module docstring): ``$PCSNET_MODELS_DIR``
    whenever it is set (so that an error names it), else the first of the package's copy and
    the source tree's ``models/`` that holds the uniform model (the source tree's when
    neither does)."""
    env = os.environ.get("PCSNET_MODELS_DIR")
    if env:
        return Path(env)
    if (PACKAGE_MODELS / "pcsnet-uniform.onnx").is_file():
        return PACKAGE_MODELS
    return SOURCE_MODELS


def shipped_model(name: str) -> Path:
    """Path of the shipped file ``name`` (e.g. ``pcsnet-adaptive.onnx``)."""
    return models_dir() / name
