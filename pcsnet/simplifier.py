"""``Simplifier``: the loaded onnxruntime sessions (uniform and adaptive per-patch networks,
saliency network) and :meth:`Simplifier.simplify`, the pipeline run on them.

A session is opened the first time a run needs its file and kept for the Simplifier's life;
``run`` is thread-safe, so one Simplifier serves every thread of a process. The service holds
one for its app; :func:`pcsnet.pipeline.simplify` runs on :data:`DEFAULT`, the process's
own, so the CLI, the batch client and the library load each model once.

>>> from pcsnet import Simplifier, SimplifyParams
>>> simplifier = Simplifier()  # the shipped models; nothing is loaded yet
>>> result = simplifier.simplify(points, SimplifyParams(ratio=0.1))  # doctest: +SKIP
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from pcsnet.adaptive import DEFAULT_SALIENCY_MODEL, SaliencyModel, load_saliency_model
from pcsnet.errors import ParameterError
from pcsnet.pipeline import Progress, Result, SimplifyParams
from pcsnet.pipeline import simplify as run_pipeline
from pcsnet.runtime import DEFAULT_MODEL, PatchModel, load_model


class Simplifier:
    """Holds the sessions of the models it has run, keyed by file and thread count.

    ``model``: the uniform network (default: :data:`pcsnet.runtime.DEFAULT_MODEL`);
    ``adaptive_model``: the adaptive one (default: ``pcsnet-adaptive.onnx`` beside
    ``model``); ``saliency_model``: the saliency network (default: the shipped
    ``pcsnet-saliency.onnx``). A run whose :class:`~pcsnet.pipeline.SimplifyParams` names a
    ``model`` or ``saliency_model`` uses that file instead, loaded and kept the same way.
    """

    def __init__(
        self,
        model: str | Path | None = None,
        adaptive_model: str | Path | None = None,
        saliency_model: str | Path | None = None,
    ) -> None:
        self.model_path = Path(model) if model else DEFAULT_MODEL
        self.adaptive_model_path = (
            Path(adaptive_model)
            if adaptive_model
            else self.model_path.with_name("pcsnet-adaptive.onnx")
        )
        self.saliency_model_path = (
            Path(saliency_model) if saliency_model else DEFAULT_SALIENCY_MODEL
        )
        self._sessions: dict[tuple[str, str, int], PatchModel | SaliencyModel] = {}
        self._lock = threading.Lock()

    def _get(self, kind: str, path: Path, threads: int, load):
        key = (kind, str(path.resolve()), threads)
        loaded = self._sessions.get(key)
        if loaded is None:
            with self._lock:  # one load per key, even when two threads ask at once
                loaded = self._sessions.get(key)
                if loaded is None:
                    loaded = self._sessions[key] = load(path, threads)
        return loaded

    def model(self, path: str | Path | None = None, threads: int = 1) -> PatchModel:
        """The per-patch network at ``path`` (None: the uniform model) with ``threads``
        intra-op threads (1: the pipeline's lanes run one-thread sessions side by side),
        loaded on first use. ModelError when the file is missing or not a PCS-Net model."""
        return self._get("patch", Path(path) if path else self.model_path, threads, load_model)

    def model_for(self, mode: str, path: str | Path | None = None) -> PatchModel:
        """The network the pipeline runs in ``mode`` ("uniform" or "adaptive"): ``path``, or
        the mode's model. ParameterError when the mode has no model installed or the file
        is a model of the other mode."""
        if path is None and mode == "adaptive":
            path = self.adaptive_model_path
            if not path.is_file():
                raise ParameterError(
                    "adaptive mode is not available: no adaptive model is installed"
                )
        model = self.model(path)
        if (model.meta.get("mode") or "uniform") != mode:
            raise ParameterError(
                f"model {model.path.name} is a {model.meta.get('mode') or 'uniform'} model; "
                f"mode={mode} needs a {mode} model"
            )
        return model

    def saliency_model(self, path: str | Path | None = None, threads: int = 0) -> SaliencyModel:
        """The saliency network at ``path`` (None: this Simplifier's) with ``threads``
        intra-op threads (0: onnxruntime's default), loaded on first use. ModelError when
        the file is missing or not a saliency model."""
        p = Path(path) if path else self.saliency_model_path
        return self._get("saliency", p, threads, load_saliency_model)

    def simplify(
        self, points: np.ndarray, params: SimplifyParams, progress: Progress | None = None
    ) -> Result:
        """:func:`pcsnet.pipeline.simplify` of ``points : (N, 3)`` on this Simplifier's
        sessions."""
        return run_pipeline(points, params, progress, simplifier=self)

    def clear(self) -> None:
        """Drop every loaded session (the next run loads its models again)."""
        with self._lock:
            self._sessions.clear()


# The process's Simplifier: pcsnet.pipeline.simplify runs on it
DEFAULT = Simplifier()
