"""onnxruntime session of the per-patch network (``run`` is thread-safe, so one session
serves every thread; :class:`pcsnet.simplifier.Simplifier` holds the loaded ones), CUDA
provider when onnxruntime-gpu provides it, CPU otherwise."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pcsnet.errors import DependencyError, ModelError
from pcsnet.models import models_dir
from pcsnet.patches import canonical_rotations, from_canonical, to_canonical

MODELS_DIR = models_dir()
# PCSNET_MODEL_PATH points an installed copy (e.g. a container) at its model
DEFAULT_MODEL = Path(os.environ.get("PCSNET_MODEL_PATH") or MODELS_DIR / "pcsnet-uniform.onnx")

# The network's kNN holds a (B, n, n) distance matrix and (B, n, k, C) edge tensors; batches
# are capped so that these stay near this many bytes.
BATCH_BYTES = 256 * 2**20


@dataclass
class PatchModel:
    """A loaded ONNX model and its metadata (n, m, mode, ...)."""

    path: Path
    session: object
    meta: dict

    @property
    def n(self) -> int:
        return int(self.meta["n"])

    @property
    def m(self) -> int:
        return int(self.meta["m"])

    @property
    def outputs(self) -> list[str]:
        """Names of the graph's outputs (``simplified``, ``selected``, ``sampled``, and
        ``resampled`` for a model with refinement steps)."""
        return [o.name for o in self.session.get_outputs()]

    def batch_size(self) -> int:
        """Patches per run call so that the n×n and n×k×C intermediates stay ~BATCH_BYTES."""
        cfg = self.meta.get("model_config", {})
        k, width = int(cfg.get("k", 16)), 64
        per_patch = 4 * self.n * (self.n + k * width) * 2
        return max(1, min(64, BATCH_BYTES // per_patch))

    def run(self, patches: np.ndarray, output: str = "simplified") -> np.ndarray:
        """``patches : (B, n, 3)`` float32 in patch frames → ``(B, m, 3) float32``, run in
        bounded batches: Q' (``output="simplified"``), or R' = S·P' before the resampling
        offsets (``"sampled"``, for the ablation; models exported before it lack it), or Q'
        before the refinement steps (``"resampled"``, models with such steps). A model
        with ``frame = principal`` in its metadata gets each patch turned into its principal
        frame, and its outputs turned back.
        """
        x, rot = self.prepare(patches, output)
        return self.finish(self.run_prepared(x, output), rot)

    def prepare(self, patches: np.ndarray, output: str) -> tuple[np.ndarray, np.ndarray | None]:
        """Checked float32 copy of ``patches`` in the frame the graph wants, and the rotations
        that :meth:`finish` undoes (None for a seed-frame model)."""
        if patches.ndim != 3 or patches.shape[1:] != (self.n, 3):
            raise ValueError(f"patches must be (B, {self.n}, 3), got {patches.shape}")
        names = self.outputs
        if output not in names:
            raise ModelError(
                f"model {self.path.name} has no output {output!r} ({', '.join(names)})"
            )
        x = patches.astype(np.float32)
        if self.meta.get("frame") != "principal" or not len(x):
            return x, None
        rot = canonical_rotations(x)
        return to_canonical(x, rot).astype(np.float32), rot

    def run_prepared(self, x: np.ndarray, output: str) -> np.ndarray:
        """The graph alone on prepared patches, in batches of :meth:`batch_size`."""
        step = self.batch_size()
        outs = [
            self.session.run([output], {"points": x[lo : lo + step]})[0]
            for lo in range(0, len(x), step)
        ]
        return np.concatenate(outs) if outs else np.empty((0, self.m, 3), np.float32)

    @staticmethod
    def finish(y: np.ndarray, rot: np.ndarray | None) -> np.ndarray:
        return y if rot is None else from_canonical(y, rot).astype(np.float32)


# Patches per run call when several lanes share the cores: on this network a one-thread run
# of a few patches is faster per patch than a large batch split over threads
LANE_BATCH = 4


def run_lanes(
    model: PatchModel,
    patches: np.ndarray,
    lanes: int,
    output: str = "simplified",
    progress=None,
) -> np.ndarray:
    """``model.run`` over ``patches : (B, n, 3)`` in batches of ``LANE_BATCH``, ``lanes`` of
    them at a time from a thread pool (onnxruntime releases the GIL while it runs; open the
    session with one intra-op thread so that each lane is one core). Output order is the
    input order; ``progress(done_fraction)`` is called as batches finish."""
    from concurrent.futures import ThreadPoolExecutor

    # the frame turns are done once for all patches: the lanes run the graph alone
    x, rot = model.prepare(patches, output)
    chunks = [x[lo : lo + LANE_BATCH] for lo in range(0, len(x), LANE_BATCH)]
    outs = []
    if lanes <= 1 or len(chunks) <= 1:
        for i, c in enumerate(chunks):
            outs.append(model.run_prepared(c, output))
            if progress:
                progress((i + 1) / len(chunks))
    else:
        with ThreadPoolExecutor(lanes, thread_name_prefix="pcsnet-lane") as pool:
            futures = [pool.submit(model.run_prepared, c, output) for c in chunks]
            for i, f in enumerate(futures):
                outs.append(f.result())
                if progress:
                    progress((i + 1) / len(chunks))
    y = np.concatenate(outs) if outs else np.empty((0, model.m, 3), np.float32)
    return model.finish(y, rot)


def open_session(path: Path, threads: int = 0, what: str = "model") -> tuple[object, dict]:
    """onnxruntime session and decoded metadata of the ONNX file ``path``; ``threads`` =
    intra-op threads (0: onnxruntime's default). Raises ModelError with one readable line when
    the file is missing or corrupt."""
    try:
        import onnxruntime as ort
    except ImportError as err:  # pragma: no cover - runtime dependency
        raise DependencyError("onnxruntime is not installed: pip install onnxruntime") from err
    if not path.is_file():
        raise ModelError(f"{what} file not found: {path}")
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # idle intra-op threads sleep instead of spinning: on a shared or busy CPU spinning
    # threads steal the cores the other workers need
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    providers = [
        pr
        for pr in ("CUDAExecutionProvider", "CPUExecutionProvider")
        if pr in ort.get_available_providers()
    ]
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    except Exception as err:  # onnxruntime raises its own untyped errors on a bad file
        raise ModelError(f"cannot load model {path.name}: {str(err).splitlines()[0]}") from err
    meta = {k: _decode(v) for k, v in sess.get_modelmeta().custom_metadata_map.items()}
    meta["providers"] = sess.get_providers()
    return sess, meta


def load_model(path: str | Path | None = None, threads: int = 0) -> PatchModel:
    """Open the PCS-Net ONNX model at ``path`` (None: :data:`DEFAULT_MODEL`); see
    :func:`open_session`. Each call opens a new session: :class:`pcsnet.simplifier.Simplifier`
    holds the loaded ones. Raises ModelError when the file lacks the PCS-Net metadata."""
    p = Path(path) if path else DEFAULT_MODEL
    sess, meta = open_session(p, threads)
    try:
        int(meta["n"]), int(meta["m"])
    except (KeyError, ValueError, TypeError) as err:
        raise ModelError(f"model {p.name} lacks PCS-Net metadata (n, m)") from err
    return PatchModel(path=p, session=sess, meta=meta)


def _decode(value: str):
    try:
        return json.loads(value)
    except ValueError:
        return value
