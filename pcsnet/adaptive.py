"""Adaptive mode (paper section 3.4): saliency → saliency-weighted Poisson-disk seeds →
multiplicatively weighted Voronoi cells, so that patches are small (and the m outputs of a
patch dense) where the surface has detail.

Radius law (one definition, shared by the training data and inference)::

    r_i = r0 · clip((ŝ_i / mean ŝ) ** (-RADIUS_GAMMA), *RADIUS_CLIP)

with ŝ the smoothed saliency of every point (Eq. 14-15: geometric on the clean training
cloud, predicted by the saliency network at inference), the mean taken over the whole cloud,
and r0 found by a search so that the Poisson-disk seed count is close to the wanted k. With
γ = 0.5 and the clip [0.5, 2], disks shrink to half size at 4× the mean saliency and grow
to twice the size at a quarter of it: seed density spans 16× between flat and salient parts.

NumPy, SciPy and onnxruntime only (no torch): the service and the CLI call this.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.errors import ModelError
from pcsnet.models import shipped_model
from pcsnet.patches import (
    extract_patches,
    fps_seeds,
    poisson_disk_seeds,
    voronoi_assign,
    voronoi_assign_weighted,
)
from pcsnet.runtime import open_session
from pcsnet.sampling import as_points

RADIUS_GAMMA = 0.5
RADIUS_CLIP = (0.5, 2.0)
# Poisson-disk placement is a Python loop over candidates: it runs on a random subsample of
# CANDIDATES_PER_SEED·k points (at least MIN_CANDIDATES, at most MAX_CANDIDATES); a seed
# needs only a few dozen candidates in its disk for the dart throwing to fill the surface.
CANDIDATES_PER_SEED = 64
MIN_CANDIDATES = 4096
MAX_CANDIDATES = 100_000
MAX_SEARCH_STEPS = 30
# Everything that changes where seeds go; the training data cache key includes it.
RADIUS_LAW = {
    "law": "r0*clip((s/mean s)^-gamma)",
    "gamma": RADIUS_GAMMA,
    "clip": list(RADIUS_CLIP),
    "candidates_per_seed": CANDIDATES_PER_SEED,
    "min_candidates": MIN_CANDIDATES,
    "max_candidates": MAX_CANDIDATES,
    "version": 1,
}

DEFAULT_SALIENCY_MODEL = shipped_model("pcsnet-saliency.onnx")
SALIENCY_BATCH = 32  # patches per onnxruntime call: the (B, n, n) kNN matrix stays ~70 MB
DESCRIPTOR_BATCH = 65536  # descriptor rows per onnxruntime call
DEFAULT_SALIENCY_PATCHES = 235  # the training patch scale when a model does not record it


def radius_factor(saliency: np.ndarray) -> np.ndarray:
    """Relative disk radius ``r_i / r0 : (N,) float64`` of ``saliency : (N,)`` (ŝ ≥ 0, any
    unit): ``clip((ŝ_i / mean ŝ) ** -RADIUS_GAMMA, *RADIUS_CLIP)``. Invariant to the scale of
    ŝ; a constant (or all-zero) saliency gives 1 everywhere."""
    s = np.asarray(saliency, dtype=np.float64)
    if s.ndim != 1 or not np.isfinite(s).all():
        raise ValueError(f"saliency must be a finite (N,) array, got shape {s.shape}")
    s = np.maximum(s, 0.0)
    mean = float(s.mean()) if len(s) else 0.0
    if mean <= 0.0:
        return np.ones(len(s))
    rel = np.maximum(s / mean, 1e-300)
    return np.clip(rel**-RADIUS_GAMMA, *RADIUS_CLIP)


def _candidates(n: int, k: int, seed: int) -> np.ndarray | None:
    """Sorted random subsample of the candidate points (None: use all n)."""
    c = min(n, max(CANDIDATES_PER_SEED * k, MIN_CANDIDATES), MAX_CANDIDATES)
    if c >= n:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, c, replace=False))


def adaptive_seeds(
    unit_points: np.ndarray, saliency: np.ndarray, k: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Saliency-weighted Poisson-disk seeds (paper section 3.4, "Adaptive patches").

    unit_points : (N, 3) float, the cloud in its unit-sphere frame; saliency : (N,) float ≥ 0
    (ŝ, any unit: only ŝ / mean ŝ matters); k : wanted seed count, 1 ≤ k ≤ N.

    Each point gets the disk radius ``r0 · radius_factor(ŝ)_i`` and
    :func:`pcsnet.patches.poisson_disk_seeds` places seeds on a random subsample of
    ``min(N, max(64·k, 4096), 100_000)`` points (seeded, so the result is deterministic for a
    ``seed``). r0 is searched in log space (Newton steps on count ∝ r0⁻², kept inside a
    bisection bracket). The count is a step function of r0 that can skip values, so the
    returned K' may differ from k by a few: the search stops at ``|K' − k| ≤ max(1, k//100)``
    or after 30 placements and returns the closest count seen. Callers that need exactly k
    patches must not assume K' == k.

    Returns ``seed_indices : (K',) int64`` into ``unit_points`` and ``radii : (K',) float64``,
    the disk radius at each seed (unit-sphere units; pass them to :func:`adaptive_cells`).
    """
    pts = as_points(unit_points, "unit_points")
    n = len(pts)
    if not 0 < k <= n:
        raise ValueError(f"number of seeds must be in [1, {n}], got {k}")
    factor = radius_factor(saliency)
    if factor.shape != (n,):
        raise ValueError(f"saliency must have shape ({n},), got {np.shape(saliency)}")
    sub = _candidates(n, k, seed)
    cand = pts if sub is None else pts[sub]
    fac = factor if sub is None else factor[sub]
    # start: random sequential packing covers ~0.70·A/r² seeds; A from the NN spacing
    spacing = float(np.mean(cKDTree(cand).query(cand, k=2)[0][:, 1])) if len(cand) > 1 else 1.0
    if k == len(cand):  # every point is a seed; its disk is about the point spacing
        return np.arange(n, dtype=np.int64), spacing * fac
    area = 4.0 * len(cand) * spacing**2
    r0 = max(float(np.sqrt(0.70 * area * float(np.mean(fac**-2.0)) / k)), 1e-9)
    cap = 2 * k + 8  # a placement that reaches the cap only says "r0 too small"
    tol = max(1, k // 100)
    lo, hi = 0.0, np.inf  # count(lo) > k > count(hi)
    best: tuple[int, float, np.ndarray] | None = None
    for _ in range(MAX_SEARCH_STEPS):
        idx = poisson_disk_seeds(cand, r0 * fac, seed, max_seeds=cap)
        got = len(idx)
        if best is None or abs(got - k) < best[0]:
            best = (abs(got - k), r0, idx)
        if abs(got - k) <= tol:
            break
        if got > k:
            lo = max(lo, r0)
        else:
            hi = min(hi, r0)
        guess = r0 * 2.0 if got >= cap else r0 * float(np.sqrt(got / k))
        if lo > 0 and np.isfinite(hi):
            if hi / lo < 1.0 + 1e-6:
                break
            if not lo < guess < hi:
                guess = float(np.sqrt(lo * hi))
        r0 = guess
    assert best is not None
    _, r0, idx = best
    radii = r0 * fac[idx]
    out = idx if sub is None else sub[idx]
    return out.astype(np.int64), radii.astype(np.float64)


def adaptive_cells(
    unit_points: np.ndarray, seed_points: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """Cell label ``(N,) int64`` of each point of ``unit_points : (N, 3)``: the weighted
    Voronoi cell argmin_j |p − s_j| / r_j of ``seed_points : (K, 3)`` with their Poisson-disk
    ``radii : (K,)`` (from :func:`adaptive_seeds`), so small disks get small cells. Some cells
    may be empty; :func:`pcsnet.patches.extract_patches` then uses the seed's nearest points."""
    return voronoi_assign_weighted(unit_points, seed_points, radii)


# --- saliency network (paper Fig. 6) -------------------------------------------------------


@dataclass
class SaliencyModel:
    """A loaded saliency network (onnxruntime session) and its metadata (n, s_ref, ...)."""

    path: Path
    session: object
    meta: dict

    def predict(self, unit_points: np.ndarray, seed: int) -> np.ndarray:
        """Predicted smoothed saliency ``ŝ : (N,) float64 ≥ 0`` of ``unit_points : (N, 3)``
        (the cloud in its unit-sphere frame), from the coordinates alone: by
        :meth:`_predict_descriptors` for a network on descriptors (the shipped one), by
        :meth:`_predict_patches` for a patch network."""
        pts = as_points(unit_points, "unit_points")
        if not np.isfinite(pts).all():
            raise ValueError("unit_points contain NaN or Inf coordinates")
        if self.meta.get("input") == "descriptors":
            return self._predict_descriptors(pts, seed)
        return self._predict_patches(pts, seed)

    def _predict_descriptors(self, pts: np.ndarray, seed: int) -> np.ndarray:
        """The network on :func:`pcsnet.saliency.descriptors` of the cloud (at their query
        points), each point taking the value of its nearest query point; ŝ = s_ref ·
        expm1(max(y, 0)). Deterministic for a ``seed``."""
        from pcsnet.saliency import descriptors

        x, query = descriptors(pts, seed)
        y = np.concatenate(
            [
                self.session.run(None, {"descriptors": x[lo : lo + DESCRIPTOR_BATCH]})[0]
                for lo in range(0, len(x), DESCRIPTOR_BATCH)
            ]
        ).astype(np.float64)
        nearest = cKDTree(pts[query]).query(pts, k=1, workers=-1)[1]
        return float(self.meta["s_ref"]) * np.expm1(np.maximum(y[nearest], 0.0))

    def _predict_patches(self, pts: np.ndarray, seed: int) -> np.ndarray:
        """A patch network's prediction (the paper's Fig. 6 layout).

        The cloud is cut like the saliency network's training data: K = min(K_train, max(1,
        N // n)) FPS seeds (K_train: the model's training patches per mesh, so the patch
        scale matches training) and Voronoi cells, n points drawn per cell
        (:func:`pcsnet.patches.extract_patches`). The network returns the normalized target
        y per patch point; ŝ = s_ref · expm1(max(y, 0)) undoes the ``log1p(ŝ / s_ref)``
        normalization (s_ref from the model metadata). Points drawn more than once get the
        mean of their predictions; every other point gets the value of its nearest predicted
        point. Deterministic for a ``seed``.
        """
        sess, meta = self.session, self.meta
        n = int(meta["n"])
        k_train = int(meta.get("patches_per_mesh", DEFAULT_SALIENCY_PATCHES))
        k = max(1, min(k_train, len(pts) // n, len(pts)))
        seeds = fps_seeds(pts, k, seed)
        labels = voronoi_assign(pts, pts[seeds])
        batch, frames, index = extract_patches(pts, pts[seeds], labels, n, seed)
        # a network with a "scale" input also sees each patch's radius (unit-sphere frame)
        radii = np.array([f.scale for f in frames], dtype=np.float32)
        scaled = any(i.name == "scale" for i in sess.get_inputs())
        ys = []
        for lo in range(0, k, SALIENCY_BATCH):
            feed = {"points": batch[lo : lo + SALIENCY_BATCH]}
            if scaled:
                feed["scale"] = radii[lo : lo + SALIENCY_BATCH]
            ys.append(sess.run(None, feed)[0])
        y = np.concatenate(ys).astype(np.float64).reshape(-1)
        flat = index.reshape(-1)
        total = np.bincount(flat, weights=y, minlength=len(pts))
        count = np.bincount(flat, minlength=len(pts))
        known = np.flatnonzero(count)
        value = total[known] / count[known]
        nearest = cKDTree(pts[known]).query(pts, k=1, workers=-1)[1]
        s_ref = float(meta["s_ref"])
        return s_ref * np.expm1(np.maximum(value[nearest], 0.0))


def load_saliency_model(path: str | Path | None = None, threads: int = 0) -> SaliencyModel:
    """Open the saliency network at ``path`` (None: ``models/pcsnet-saliency.onnx``) with
    ``threads`` intra-op threads (0: onnxruntime's default). Each call opens a new session:
    :class:`pcsnet.simplifier.Simplifier` holds the loaded ones. Raises ModelError with one
    readable line when the file is missing, corrupt or not a saliency model."""
    p = Path(path) if path else DEFAULT_SALIENCY_MODEL
    sess, meta = open_session(p, threads, what="saliency model")
    if meta.get("kind") != "saliency" or "s_ref" not in meta:
        raise ModelError(f"model {p.name} is not a PCS-Net saliency model (kind, s_ref)")
    if meta.get("input") == "descriptors":
        from pcsnet.saliency import DESCRIPTOR_SPEC

        if meta.get("descriptors") != DESCRIPTOR_SPEC:
            raise ModelError(
                f"model {p.name} was trained on other descriptors than this version computes"
            )
    elif "n" not in meta:
        raise ModelError(f"model {p.name} is not a PCS-Net saliency model (no patch size n)")
    return SaliencyModel(path=p, session=sess, meta=meta)


def predict_saliency(
    unit_points: np.ndarray, model_path: str | Path | None, seed: int, threads: int = 0
) -> np.ndarray:
    """:meth:`SaliencyModel.predict` with the network at ``model_path`` (None:
    ``models/pcsnet-saliency.onnx``), opened for this call with ``threads`` intra-op
    threads."""
    return load_saliency_model(model_path, threads).predict(unit_points, seed)
