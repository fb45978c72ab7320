"""``simplify(points, params) -> Result``: the one pure function that the CLI, the service,
the batch client, the benchmark and the tests call.

read/validate → unit sphere → seeds (K = ceil(oversample·M / m), FPS then Lloyd steps) →
Voronoi cells → n points per cell → onnxruntime → patch frame → unit sphere → merge
(own-cell filter, near-duplicate removal, exact M by weighted sample elimination / farthest
fill) → relaxation → optional mesh → original frame.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree

from pcsnet.errors import InputError, MeshError, ParameterError
from pcsnet.neighbours import Grid
from pcsnet.options import (
    DATA_FILTER,
    FIT_AVERAGE,
    MANIFOLD,
    MESHERS,
    METHODS,
    MODES,
    PROJECT,
    REFINE,
    RIM_PULL,
    SALIENCY_SOURCES,
    SMOOTH_INPUT,
    SUPPORT_HOLD,
    TRIMS,
    WEDGE,
    choices,
)
from pcsnet.patches import (
    PatchFrame,
    extract_patches,
    fps_seeds,
    lloyd_seeds,
    voronoi_assign,
    voronoi_assign_weighted,
)
from pcsnet.sampling import (
    SphereFrame,
    as_points,
    dedupe,
    eliminate,
    exact_count,
    scaled_trim,
    unit_sphere_frame,
)

if TYPE_CHECKING:
    from pcsnet.project import Fits, NoiseEstimate
    from pcsnet.simplifier import Simplifier

Progress = Callable[[str, float], None]
MIN_POINTS = 32
SALIENCY_POINTS = 5000  # scale of the geometric ŝ in adaptive mode (training's saliency_points)
# subsamples the geometric ŝ is averaged over: on val (σ = 1%, Spearman ρ against the clean
# coarse ŝ, bench/saliency_eval.py) one gives 0.479, the mean of 8 0.640, at 0.07 s per
# subsample per 150K points
SALIENCY_DRAWS = 8
# the merge's data filter: a candidate farther from the input than this many times the
# candidates' median distance to it lies off the data (val, 12 meshes: scan p2f -3 to -4%,
# 1% and 2% -1 to -2%; 3.5 keeps half of that, 2 costs triangles; the lab's data_filter.py)
DATA_FILTER_FACTOR = 2.5
# inputs up to this many points get their search tree and noise estimate built beside the
# patching (pcsnet.pipeline._network)
EARLY_SEARCH_POINTS = 2_000_000


# Default oversampling per mode (val-split figures: experiments/results-history.md). Uniform:
# 1.2 with the Lloyd seeds and the elimination trim gives the evenest network output of 1.1,
# 1.2 and 1.35; adaptive: 1.5 halves the share of thin triangles for a 10% rise in p2f.
OVERSAMPLE = {"uniform": 1.2, "adaptive": 1.5}
# Fewest patches at which the network's refinement steps are used (``refine="auto"``): with
# fewer, each patch covers over an eighth of the shape (training patches: about 1/235), and
# the steps, trained on such small patches, move points off a torus cut into two
# (experiments/results-history.md); Q' before the steps is used then
REFINE_MIN_PATCHES = 8


@dataclass
class SimplifyParams:
    """What to compute. Exactly one of ``points`` (target count M) and ``ratio``
    (M = round(ratio·N))."""

    points: int | None = None
    ratio: float | None = None
    method: str = "pcsnet"
    mode: str = "uniform"
    mesh: bool = False
    mesher: str = "co3ne"
    model: str | Path | None = None
    # adaptive mode's saliency ŝ: "geometric" (Eq. 14-15 on a 5K subsample of the input, the
    # adaptive model's training target) or "network" (the saliency network, paper Fig. 6; on
    # the val split it ranks points worse, see docs/results.md)
    saliency: str = "geometric"
    saliency_model: str | Path | None = None  # None: models/pcsnet-saliency.onnx
    seed: int = 0
    threads: int = 0  # inference lanes: one-thread onnxruntime runs at a time (0: one per core)
    keep_own_cell: bool = True
    # False: R' = S·P' of the simplification module alone, without the double-scale
    # resampling offsets (the ablation's baseline); the product always resamples
    resample: bool = True
    # tangential relaxation of the network's merged output (pcsnet.relax): iterations of a
    # push along the surface the output describes; 0 returns the network's points as merged.
    # 30: triangle quality at WLOP's level with p2f lower, on the val split
    # (experiments/results-history.md)
    relax: int = 30
    # the relaxation's rim hold (pcsnet.relax, ``edge``): on the projection's fits, a point
    # at the rim of the input's support (an open boundary, a scan's occlusion edge) is not
    # pushed past it; False lets every point move up to a spacing in any direction
    rim_hold: bool = True
    # the relaxation's support hold (pcsnet.relax, ``support_hold``): on the projection's
    # fits, no point ends farther from its start than this many radii of its fit's support,
    # beyond which the fit's quadratic is extrapolated (the end of a thin part); 0: off
    support_hold: float = SUPPORT_HOLD
    # the relaxation's refit (pipeline._refit): the relaxed points that left their fit's
    # support moved onto a fit of the input made where they are
    refit: bool = True
    # the relaxation's step in median spacings; 0: from the input's noise as the projection
    # measured it (pcsnet.relax.step_for_noise: 0.35 on clean input, 0.5 on noisy input),
    # 0.35 when nothing was projected and in adaptive mode
    relax_step: float = 0.0
    # patches = ceil(oversample·M / m); the merge removes the surplus. 0 picks the mode's
    # default (OVERSAMPLE)
    oversample: float = 0.0
    # uniform mode: Lloyd steps on the FPS seeds (pcsnet.patches.lloyd_seeds), so that every
    # cell, and with it the spacing of its m outputs, has about the same area
    lloyd: int = 3
    # how the merge removes the uniform-mode surplus: "elimination" (weighted sample
    # elimination: the most crowded points go, pcsnet.sampling.eliminate) or "fps"
    # (farthest-point trimming, which keeps the points covering holes)
    trim: str = "elimination"
    # the network's refinement steps (models that have them): "auto" uses them when the cloud
    # is cut into at least REFINE_MIN_PATCHES patches, "on" always, "off" never
    refine: str = "auto"
    # projection of the output onto local quadratic fits of the input points, the support
    # sized from the input's measured noise (pcsnet.project): "jet" always, "none" never,
    # "auto" for the network's output only (the baselines stay as their authors made them);
    # on the network's path it runs between the merge and the relaxation
    project: str = "auto"
    # after the projection, every point moved along its fit's normal to the mean height of
    # its neighbours' fits (pcsnet.project.average_heights): "auto" where the projection's
    # support reached its cap (noisy input: on the val meshes at 2% p2f -8%, on clean input
    # it would cost accuracy), "on" after every projection, "off" never
    fit_average: str = "auto"
    # the merge's data filter (merge_patches): the network's candidates farther from every
    # input point than DATA_FILTER_FACTOR times their median distance are dropped before the
    # trim (a scan's holes, beside thin parts: the projection cannot bring those back).
    # "auto" on noisy input (pcsnet.project.noisy: on clean input the points it drops are
    # ones the projection corrects, and dropping them costs D_h), "on", "off"
    data_filter: str = "auto"
    # on the network's path, after the relaxation, the points near a sharp edge moved from the
    # rounded fit onto the plane of their side of a two-plane wedge fitted to the input
    # (pcsnet.wedge): "on", or
    # "off" (the default: on the val meshes at 1% p2f -4%, but 2.2% of the triangles under
    # 30° against 0.37%; experiments/results-history.md)
    wedge: str = "off"
    # on the network's path, before the relaxation, the points past the edge of an open
    # surface (where the noisy input spreads beyond it) moved back onto the edge the input's
    # density gives (pcsnet.rim), on noisy input only: "on", or "off" (the default; figures
    # in docs/results.md)
    rim_pull: str = "off"
    # the mesh's manifold repair (pcsnet.manifold): "on" (the default: no edge of the mesh
    # with more than two faces, the vertices where two sheets cross copied after the points,
    # small holes closed), or "off" (the mesher's faces as they are)
    manifold: str = "on"
    # on noisy input (pcsnet.project.noisy), the projection's fits made to the input after jet
    # smoothing (pcsnet.project.smooth_points), with the support the raw input's noise asks
    # for: "on", or "off" (the default: on the val meshes p2f -4% to -5% at 0.5-2%, D_c -6%
    # at 2% but +2% at 0.5%, for a third more time at 150K and half as much again at 10M,
    # past the 10M target; docs/results.md, experiments/results-history.md)
    smooth_input: str = "off"

    def oversampling(self) -> float:
        """The oversampling factor in effect: ``oversample``, or the mode's default."""
        return self.oversample or OVERSAMPLE[self.mode]

    def target(self, n: int) -> int:
        """M for an input of n points; ParameterError when out of range."""
        if (self.points is None) == (self.ratio is None):
            raise ParameterError("give exactly one of points and ratio")
        if self.ratio is not None:
            if not 0 < self.ratio < 1:
                raise ParameterError(f"ratio must be in (0, 1), got {self.ratio}")
            m = max(1, int(round(self.ratio * n)))
        else:
            m = int(self.points)
        if m < 1:
            raise ParameterError(f"points must be at least 1, got {m}")
        if m >= n:
            raise ParameterError(f"points ({m}) must be fewer than the input's {n} distinct points")
        if self.mesh and m < 4:
            raise ParameterError(f"a mesh needs at least 4 output points, got {m}")
        return m

    def check(self) -> None:
        if self.method not in METHODS:
            raise ParameterError(
                f"unknown method {self.method!r}; choose from {', '.join(METHODS)}"
            )
        if self.mode not in MODES:
            raise ParameterError(f"mode must be {choices(MODES)}, got {self.mode!r}")
        if not 0 <= self.relax <= 100:
            raise ParameterError(f"relax must be in [0, 100] iterations, got {self.relax}")
        if not (0 <= self.support_hold <= 100 and math.isfinite(self.support_hold)):
            raise ParameterError(
                f"support_hold must be 0 (off) or in (0, 100] radii, got {self.support_hold}"
            )
        if not 0 <= self.relax_step <= 1:
            raise ParameterError(
                f"relax_step must be 0 (from the noise) or in (0, 1], got {self.relax_step}"
            )
        if self.oversample != 0 and not 1.0 <= self.oversample <= 4.0:
            raise ParameterError(
                f"oversample must be 0 (the default) or in [1, 4], got {self.oversample}"
            )
        if not 0 <= self.lloyd <= 20:
            raise ParameterError(f"lloyd must be in [0, 20] iterations, got {self.lloyd}")
        if self.project not in PROJECT:
            raise ParameterError(f"project must be {choices(PROJECT)}, got {self.project!r}")
        if self.fit_average not in FIT_AVERAGE:
            raise ParameterError(
                f"fit_average must be {choices(FIT_AVERAGE)}, got {self.fit_average!r}"
            )
        if self.data_filter not in DATA_FILTER:
            raise ParameterError(
                f"data_filter must be {choices(DATA_FILTER)}, got {self.data_filter!r}"
            )
        if self.wedge not in WEDGE:
            raise ParameterError(f"wedge must be {choices(WEDGE)}, got {self.wedge!r}")
        if self.rim_pull not in RIM_PULL:
            raise ParameterError(f"rim_pull must be {choices(RIM_PULL)}, got {self.rim_pull!r}")
        if self.manifold not in MANIFOLD:
            raise ParameterError(f"manifold must be {choices(MANIFOLD)}, got {self.manifold!r}")
        if self.smooth_input not in SMOOTH_INPUT:
            raise ParameterError(
                f"smooth_input must be {choices(SMOOTH_INPUT)}, got {self.smooth_input!r}"
            )
        if self.refine not in REFINE:
            raise ParameterError(f"refine must be {choices(REFINE)}, got {self.refine!r}")
        if self.trim not in TRIMS:
            raise ParameterError(f"trim must be {choices(TRIMS)}, got {self.trim!r}")
        if self.saliency not in SALIENCY_SOURCES:
            raise ParameterError(
                f"saliency must be {choices(SALIENCY_SOURCES)}, got {self.saliency!r}"
            )
        if self.mesher not in MESHERS:
            raise ParameterError(f"mesher must be {choices(MESHERS)}, got {self.mesher!r}")


@dataclass
class Result:
    """Simplified points (M, 3) float64 in the input frame, optional mesh faces (F, 3) int64
    indexing ``mesh_vertices``, seconds per stage and everything needed to reproduce it;
    ``normals`` (M, 3) float64: unit normals, unoriented, of the surfaces the projection
    stage fitted at the points (None when it did not run)."""

    points: np.ndarray
    faces: np.ndarray | None = None
    mesh_vertices: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    normals: np.ndarray | None = None


@dataclass(frozen=True)
class StageRecord:
    """What one stage reports: its name (the key in ``Result.timings``), its seconds and the
    entries it adds to ``Result.meta``. Stages return one; only :func:`simplify` writes them
    into the result, in the order the stages ran."""

    name: str
    seconds: float
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Patches:
    """The patch stage's output: ``seeds : (K,) int64`` indices into the unit cloud, their
    Poisson-disk ``radii : (K,)`` (adaptive mode; None in uniform mode), the network inputs
    ``batch : (K, n, 3) float32`` and each patch's frame."""

    seeds: np.ndarray
    radii: np.ndarray | None
    batch: np.ndarray
    frames: list[PatchFrame]


def _noop(stage: str, fraction: float) -> None:
    return None


def simplify(
    points: np.ndarray,
    params: SimplifyParams,
    progress: Progress | None = None,
    *,
    simplifier: Simplifier | None = None,
) -> Result:
    """Simplify ``points : (N, 3)`` (finite) to exactly M points, optionally meshed.

    Exact duplicates are removed first (and counted in ``meta``). The result is deterministic
    for a given ``params.seed``. The networks run on ``simplifier``'s sessions (None: the
    process's :data:`pcsnet.simplifier.DEFAULT`, which loads each model once).
    """
    if simplifier is None:
        from pcsnet.simplifier import DEFAULT

        simplifier = DEFAULT
    report = progress or _noop
    params.check()
    t0 = time.perf_counter()
    pts = as_points(points)
    if not np.isfinite(pts).all():
        raise InputError("points contain NaN or Inf coordinates")
    keep = dedupe(pts)
    dropped = len(pts) - len(keep)
    if dropped:
        pts = pts[keep]
    if len(pts) < MIN_POINTS:
        raise InputError(f"need at least {MIN_POINTS} distinct points, got {len(pts)}")
    m_target = params.target(len(pts))
    frame = unit_sphere_frame(pts)
    unit = frame.forward(pts)
    timings: dict[str, float] = {"validate": time.perf_counter() - t0}
    meta: dict[str, Any] = {
        "method": params.method,
        "mode": params.mode,
        "input_points": int(len(points)),
        "duplicates_removed": int(dropped),
        "output_points": m_target,
        "seed": params.seed,
    }

    def record(stage: StageRecord) -> None:
        timings[stage.name] = stage.seconds
        meta.update(stage.meta)

    # stages are reported in the order of pcsnet.options.STAGES
    normals = None
    if params.method == "pcsnet":
        out, normals, stages, run_meta = _network(unit, m_target, params, report, simplifier)
        for stage in stages:
            record(stage)
        meta.update(run_meta)
    else:
        report("simplify", 0.0)
        out, stage = _baseline(unit, m_target, params)
        record(stage)
        if params.project == "jet":  # the network's runs in _network
            report("project", 0.0)
            out, fits, stage = _project(out, unit, params)
            normals = None if fits is None else fits.normals_at(out)
            record(stage)
    if len(out) != m_target:  # every path promises exactly M; a miss is a bug, not an input error
        raise RuntimeError(f"produced {len(out)} points instead of {m_target}")
    # the unit-sphere frame only moves and scales: the normals carry over
    result = Result(points=frame.inverse(out), timings=timings, meta=meta, normals=normals)
    if params.mesh:
        report("mesh", 0.0)
        result.mesh_vertices, result.faces, stage = _mesh(out, frame, m_target, params)
        record(stage)
    timings["total"] = time.perf_counter() - t0
    report("done", 1.0)
    return result


def _baseline(
    unit: np.ndarray, m_target: int, params: SimplifyParams
) -> tuple[np.ndarray, StageRecord]:
    """A baseline method (pcsnet.baselines) on the unit-sphere cloud: its ``(M, 3) float64``
    points and the "simplify" stage's record."""
    from pcsnet.baselines import BASELINES

    t = time.perf_counter()
    out = np.asarray(BASELINES[params.method](unit, m_target, params.seed), dtype=np.float64)
    return out, StageRecord("simplify", time.perf_counter() - t)


def _project(
    out: np.ndarray,
    unit: np.ndarray,
    params: SimplifyParams,
    noise: NoiseEstimate | None = None,
    trees: list | None = None,
) -> tuple[np.ndarray, Fits | None, StageRecord]:
    """The projection stage (pcsnet.project) on ``out`` in the unit-sphere frame: the moved
    points, the :class:`pcsnet.project.Fits` they landed on (None when none) and the
    stage's record (its parameters under ``meta["project"]``). The fit averaging
    (``params.fit_average``) is part of this stage; its record is ``info["fit_average"]``:
    the neighbours averaged and the median shift, or None when it did not run. With
    ``params.smooth_input`` "on" and noisy input the fits are made to the jet-smoothed input
    (:func:`pcsnet.project.smooth_points`) with the support the raw input's noise gives;
    ``info["smooth_input"]``: its neighbours, or None when it did not run. ``noise`` and
    ``trees``: the input's noise estimate and search tree when the merge made them."""
    from pcsnet.project import (
        SMOOTH_K,
        estimate_noise,
        fit_average,
        noisy,
        project_auto,
        smooth_points,
        surface_tree,
    )

    t = time.perf_counter()
    surface, smoothed = unit, None
    if params.smooth_input == "on" and len(unit):
        trees = trees or [surface_tree(unit)]
        if noise is None:
            noise = estimate_noise(unit, seed=params.seed, tree=trees[0])
        if noisy(noise):
            # the raw input's tree is freed: the smoothing searches the points in its own
            # order, the projection builds a search of the smoothed points
            trees.pop()
            surface = smooth_points(unit)
            smoothed = {"k": SMOOTH_K}
    out, info, fits = project_auto(
        out, surface, seed=params.seed, with_fits=True, noise=noise, trees=trees or None
    )
    info["smooth_input"] = smoothed
    out, info["fit_average"] = fit_average(out, fits, info, params.fit_average)
    return out, fits, StageRecord("project", time.perf_counter() - t, {"project": info})


def _mesh(
    out: np.ndarray, frame: SphereFrame, m_target: int, params: SimplifyParams
) -> tuple[np.ndarray, np.ndarray, StageRecord]:
    """Mesh ``out : (M, 3)`` (unit-sphere frame): the vertices in the input frame, the faces
    ``(F, 3) int64`` and the stage's record (the mesher's parameters under ``meta["mesh"]``).
    MeshError when no triangle can be built."""
    from pcsnet.mesh import reconstruct

    t = time.perf_counter()
    # meshed in a frame set by the bulk of the points (median centre, 95th-percentile
    # extent): a far outlier would otherwise squeeze the body to a speck that the mesher
    # cannot resolve in float64
    centre = np.median(out, axis=0)
    extent = float(np.percentile(np.linalg.norm(out - centre, axis=1), 95))
    if not extent > 0:
        extent = 1.0
    manifold = params.manifold == "on"  # the manifold repair (pcsnet.manifold)
    mesh = reconstruct(
        (out - centre) / extent, method=params.mesher, seed=params.seed, manifold=manifold
    )
    vertices = mesh.vertices * extent + centre
    if mesh.method in ("co3ne", "bpa"):  # their first M vertices are the points, exactly
        vertices[: len(out)] = out
    seconds = time.perf_counter() - t
    if len(mesh.faces) == 0:
        raise MeshError(
            f"no triangle could be built on the {m_target} output points (they may be "
            "collinear, coplanar in a line, or too scattered); ask for points only"
        )
    info = {"method": mesh.method, "faces": int(len(mesh.faces)), **mesh.params}
    # mesh params are in the meshing frame; record the radius in input units too
    if mesh.params.get("radius") is not None:
        info["radius_input_units"] = float(mesh.params["radius"]) * extent * frame.scale
    faces = np.asarray(mesh.faces, dtype=np.int64)
    return frame.inverse(vertices), faces, StageRecord("mesh", seconds, {"mesh": info})


def _saliency(
    unit: np.ndarray, params: SimplifyParams, simplifier: Simplifier
) -> tuple[np.ndarray, StageRecord]:
    """Adaptive mode's saliency ŝ ``(N,)`` of the unit cloud (``params.saliency`` picks the
    source) and the stage's record (source, mean and max under ``meta["saliency"]``)."""
    t = time.perf_counter()
    if params.saliency == "network":
        net = simplifier.saliency_model(params.saliency_model, params.threads)
        sal = net.predict(unit, params.seed)
    else:
        from pcsnet.saliency import coarse_saliency

        sal = coarse_saliency(unit, SALIENCY_POINTS, seed=params.seed, draws=SALIENCY_DRAWS)
    seconds = time.perf_counter() - t
    info = {"source": params.saliency, "mean": float(sal.mean()), "max": float(sal.max())}
    return sal, StageRecord("saliency", seconds, {"saliency": info})


def _patch(
    unit: np.ndarray, k: int, n: int, params: SimplifyParams, sal: np.ndarray | None
) -> tuple[Patches, StageRecord]:
    """Cut the unit cloud into about k patches of n points: Poisson-disk seeds and weighted
    cells from the saliency ``sal`` (adaptive mode), or FPS seeds moved by Lloyd steps and
    their Voronoi cells (uniform mode, ``sal`` None)."""
    t = time.perf_counter()
    radii = None
    if sal is not None:
        from pcsnet.adaptive import adaptive_cells, adaptive_seeds

        seeds, radii = adaptive_seeds(unit, sal, k, params.seed)
        labels = adaptive_cells(unit, unit[seeds], radii)
    else:
        seeds = lloyd_seeds(unit, fps_seeds(unit, k, params.seed), params.lloyd, params.seed)
        labels = voronoi_assign(unit, unit[seeds])
    batch, frames, _ = extract_patches(unit, unit[seeds], labels, n, params.seed)
    patches = Patches(seeds=seeds, radii=radii, batch=batch, frames=frames)
    return patches, StageRecord("patch", time.perf_counter() - t)


def _network(
    unit: np.ndarray,
    m_target: int,
    params: SimplifyParams,
    report: Progress,
    simplifier: Simplifier,
) -> tuple[np.ndarray, np.ndarray | None, list[StageRecord], dict[str, Any]]:
    """PCS-Net path in the unit-sphere frame: exactly ``m_target`` points, the normals of the
    projection's fits at them (None without the projection), the records of its stages in
    the order they ran, and the run's description (patches, model, merge counts) for
    ``Result.meta``."""
    # the input's search tree and noise estimate depend on the input alone: up to
    # EARLY_SEARCH_POINTS they are built on a second thread while the single-threaded
    # patching runs (the same calls, so the same results); above it, by the merge (the
    # tree would sit beside the patches and the network's buffers: at 10M points it raised
    # the peak by 380 MB)
    with ThreadPoolExecutor(1, thread_name_prefix="pcsnet-input") as side:
        if len(unit) > EARLY_SEARCH_POINTS:
            prepared = partial(_input_search, unit, params)
        else:
            prepared = side.submit(_input_search, unit, params).result
        return _network_stages(unit, m_target, params, report, simplifier, prepared)


def _network_stages(
    unit: np.ndarray,
    m_target: int,
    params: SimplifyParams,
    report: Progress,
    simplifier: Simplifier,
    prepared: Callable[[], tuple],
) -> tuple[np.ndarray, np.ndarray | None, list[StageRecord], dict[str, Any]]:
    """The body of :func:`_network`; ``prepared()`` gives :func:`_input_search`'s result."""
    from pcsnet.runtime import run_lanes

    stages: list[StageRecord] = []
    # inference lanes: one single-threaded onnxruntime run per core at a time
    lanes = params.threads or os.cpu_count() or 1
    model = simplifier.model_for(params.mode, params.model)
    n, m = model.n, model.m
    k = min(math.ceil(params.oversampling() * m_target / m), len(unit))
    sal = None
    if params.mode == "adaptive":
        report("saliency", 0.0)
        sal, stage = _saliency(unit, params, simplifier)
        stages.append(stage)
    report("patch", 0.0)
    patches, stage = _patch(unit, k, n, params, sal)
    stages.append(stage)
    seeds, radii, k = patches.seeds, patches.radii, len(patches.seeds)
    t = time.perf_counter()
    refinable = "resampled" in model.outputs
    refined = (
        params.resample
        and refinable
        and (params.refine == "on" or (params.refine == "auto" and k >= REFINE_MIN_PATCHES))
    )
    if not params.resample:
        output = "sampled"
    else:
        output = "simplified" if refined or not refinable else "resampled"
    batch = patches.batch
    q = run_lanes(model, batch, lanes, output, lambda f: report("infer", f)).astype(np.float64)
    stages.append(StageRecord("infer", time.perf_counter() - t))
    t = time.perf_counter()
    scale = np.array([f.scale for f in patches.frames])[:, None, None]
    center = np.stack([f.center for f in patches.frames])[:, None, :]
    cand = (q * scale + center).reshape(-1, 3)
    owner = np.repeat(np.arange(k), m)
    report("merge", 0.0)
    distance, trees, estimate = _data_distance(cand, params, prepared())
    merged, stats = merge_patches(
        unit, cand, owner, unit[seeds], m_target, params, radii, data_distance=distance
    )
    stages.append(StageRecord("merge", time.perf_counter() - t))
    fits = noise = None
    if params.project in ("auto", "jet"):
        # before the relaxation, which then keeps every point on the fit it was projected
        # onto: the points stay on the input's surface while their spacing is evened out
        report("project", 0.0)
        merged, fits, stage = _project(merged, unit, params, estimate, trees)
        stages.append(stage)
        noise = stage.meta["project"]
    del trees  # the input's search tree, where no projection freed it, before the relaxation
    step = relax_step(params, noise)
    if fits is not None and params.rim_pull == "on":
        report("rim_pull", 0.0)
        merged, stage = _rim_pull(merged, unit, fits, noise)
        stages.append(stage)
    if params.relax:
        report("relax", 0.0)
        merged, stage = _relax(merged, unit, unit[seeds], radii, fits, params, step, noise)
        stages.append(stage)
    wedged = None
    if fits is not None and params.wedge == "on":
        report("wedge", 0.0)
        merged, wedged, stage = _wedge(merged, unit, noise, params)
        stages.append(stage)
    run_meta = {
        "patches": int(k),
        "patch_points": n,
        "patch_outputs": m,
        "model": {
            k2: model.meta.get(k2) for k2 in ("mode", "n", "m", "temperature", "hard_selection")
        },
        "model_file": model.path.name,
        "providers": model.meta.get("providers"),
        "merge": stats,
        "data_filter": distance is not None,
        "relax_iterations": params.relax,
        "relax_step": step,
        "rim_hold": params.rim_hold,
        "support_hold": params.support_hold,
        **({"refined": bool(refined)} if refinable else {}),
        "oversample": params.oversampling(),
        **({"lloyd": params.lloyd, "trim": params.trim} if radii is None else {}),
    }
    normals = None if fits is None else fits.normals_at(merged)
    if wedged is not None:  # the moved points take their planes' normals
        moved, plane_normals = wedged
        normals[moved] = plane_normals[moved]
    return merged, normals, stages, run_meta


def _refit(
    merged: np.ndarray, projected: np.ndarray, fits: Fits, unit: np.ndarray, noise: dict
) -> tuple[np.ndarray, dict]:
    """The relaxation's refit: the relaxed points that ended farther from where the
    projection put them than their fit's support radius (past the end of a thin part, where
    the quadratic they were kept on is extrapolated) moved onto a fit of the input made
    where they are now, with the projection's support (``noise``: its record; a plain fit
    of the raw input, without the projection's band and blend); their rows of ``fits``
    replaced by those fits, in place. Returns the points and the count moved."""
    from pcsnet.project import NoiseEstimate, fit_support

    far = np.flatnonzero(np.linalg.norm(merged - projected, axis=1) > fits.reach)
    if len(far) == 0 or min(int(noise["k"]), len(unit)) < 6:
        return merged, {"moved": 0}
    radius = NoiseEstimate.from_record(noise).cloud_radius()
    new = fit_support(merged[far], unit, int(noise["k"]), radius)
    merged = merged.copy()
    merged[far] = new.apply(merged[far])
    for name in ("centroid", "tangents", "normal", "coef", "reach", "spread"):
        mine, theirs = getattr(fits, name), getattr(new, name)
        if mine is not None and theirs is not None:
            mine[far] = theirs
    return merged, {"moved": int(len(far))}


def _rim_pull(
    merged: np.ndarray, unit: np.ndarray, fits: Fits, noise: dict
) -> tuple[np.ndarray, StageRecord]:
    """The rim pull (pcsnet.rim) on the projected points, ``noise`` the projection's record;
    on noisy input only (its record: the points moved under ``meta["rim_pull"]``)."""
    from pcsnet.project import NoiseEstimate, noisy
    from pcsnet.rim import rim_pull

    t = time.perf_counter()
    estimate = NoiseEstimate.from_record(noise)
    on_noise = noisy(estimate)
    moved = 0
    if on_noise:
        merged, moved = rim_pull(merged, fits, unit, estimate.calibrated_sigma())
    info = {"moved": int(moved), "noisy": bool(on_noise)}
    return merged, StageRecord("rim_pull", time.perf_counter() - t, {"rim_pull": info})


def _wedge(
    merged: np.ndarray, unit: np.ndarray, noise: dict, params: SimplifyParams
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], StageRecord]:
    """The wedge stage (pcsnet.wedge) on the relaxed points, ``noise`` the projection's
    record: the points, (which moved, their planes' normals) and the stage's record (the
    support, σ and the points moved under ``meta["wedge"]``)."""
    from pcsnet.project import NoiseEstimate
    from pcsnet.wedge import support, wedge_fits

    t = time.perf_counter()
    sigma = NoiseEstimate.from_record(noise).calibrated_sigma()
    k = support(int(noise["k"]))
    out, moved, normals = wedge_fits(merged, unit, k, sigma, workers=params.threads or -1)
    info = {"k": k, "sigma": sigma, "moved": int(moved.sum())}
    return out, (moved, normals), StageRecord("wedge", time.perf_counter() - t, {"wedge": info})


def _input_search(unit: np.ndarray, params: SimplifyParams) -> tuple[Grid | None, Any]:
    """The input's search tree for the merge's data filter and the projection (None when the
    filter is off) and, when the filter is "auto", the input's noise estimate (else None)."""
    from pcsnet.project import estimate_noise, surface_tree

    if params.data_filter == "off":
        return None, None
    tree = surface_tree(unit)
    estimate = None
    if params.data_filter == "auto":
        estimate = estimate_noise(unit, seed=params.seed, tree=tree)
    return tree, estimate


def _data_distance(cand: np.ndarray, params: SimplifyParams, prepared: tuple):
    """The merge's data filter (``params.data_filter``): the distance ``(C,)`` of each
    candidate in ``cand : (C, 3)`` to its nearest point of the unit cloud, or None where the
    filter does not run; the search tree of :func:`_input_search` (``prepared``), in a list
    the projection empties as it frees the tree (empty when none was built); and the input's
    noise estimate when "auto" measured it (the projection's own: the same function, seed
    and tree)."""
    from pcsnet.project import noisy

    tree, estimate = prepared
    if tree is None:
        return None, [], None
    if estimate is not None and not noisy(estimate):
        return None, [tree], estimate
    if len(cand) == 0:
        return None, [tree], estimate
    distance = tree.query(cand, k=1, workers=-1)[0]
    return distance, [tree], estimate


def relax_step(params: SimplifyParams, noise: dict | None) -> float:
    """The relaxation's step: ``params.relax_step``, or when that is 0 the one
    :func:`pcsnet.relax.step_for_noise` gives for the projection's noise estimate ``noise``
    (its ``sigma`` and ``radius``; None: nothing was projected, the clean-input step).
    Adaptive mode keeps the clean-input step: on the val meshes at 1% the longer one raised
    its θ_avg by 0.2° only and left more thin parts with non-manifold edges (6 of 11 meshes
    against 4; experiments/results-history.md)."""
    from pcsnet.relax import STEP, step_for_noise

    if params.relax_step:
        return float(params.relax_step)
    if params.mode == "adaptive" or not noise or not noise.get("radius", 0) > 0:
        return STEP
    return step_for_noise(noise["sigma"] / noise["radius"])


def _relax(
    merged: np.ndarray,
    unit: np.ndarray,
    seed_points: np.ndarray,
    radii: np.ndarray | None,
    fits: Fits | None,
    params: SimplifyParams,
    step: float,
    noise: dict | None,
) -> tuple[np.ndarray, StageRecord]:
    """Tangential relaxation (pcsnet.relax) of the merged points by ``step`` median spacings
    per iteration, on the projection's fits when there are any (``noise``: the projection's
    record), then their refit (:func:`_refit`, ``params.refit``; its record under
    ``meta["refit"]``, None when it did not run); adaptive mode (``radii`` given) keeps
    each patch's wanted spacing."""
    from pcsnet.relax import EDGE, relax

    t = time.perf_counter()
    scale = None
    if radii is not None:
        cell = voronoi_assign_weighted(merged, seed_points, radii)
        scale = radii[cell] / float(np.median(radii))
    surfaces = fits.surfaces() if fits is not None else None
    projected = merged
    merged = relax(
        merged,
        iterations=params.relax,
        step=step,
        scale=scale,
        workers=params.threads,
        surfaces=surfaces,
        edge=EDGE if params.rim_hold else None,
        support_hold=params.support_hold or None,
    )
    meta: dict[str, Any] = {"refit": None}
    if fits is not None and params.refit and noise is not None:
        merged, meta["refit"] = _refit(merged, projected, fits, unit, noise)
    return merged, StageRecord("relax", time.perf_counter() - t, meta)


def merge_patches(
    unit: np.ndarray,
    cand: np.ndarray,
    owner: np.ndarray,
    seed_points: np.ndarray,
    m_target: int,
    params: SimplifyParams,
    radii: np.ndarray | None = None,
    data_distance: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, int]]:
    """Merge per-patch outputs ``cand : (K·m, 3)`` (``owner`` = patch of each) into exactly
    ``m_target`` points: with ``data_distance : (K·m,)``, each candidate's distance to its
    nearest input point, drop the candidates farther than ``DATA_FILTER_FACTOR`` times the
    median of it (the data filter; never below ``m_target`` candidates: the nearest stay);
    drop points that left their own cell (a neighbouring patch covers that ground), drop
    near-duplicates (closer than 0.25× the median output spacing), then remove the surplus
    (``params.trim``: weighted sample elimination or FPS) or fill by farthest input points.

    Adaptive mode passes the seeds' Poisson-disk ``radii : (K,)``: cells are then the weighted
    Voronoi cells (argmin |p − s_j| / r_j), the near-duplicate distance shrinks with the
    smallest radius, and the trim is :func:`pcsnet.sampling.scaled_trim` with each point's
    patch radius as its wanted spacing, which keeps the denser sampling of salient patches
    (FPS would even it out). Returns the points and counts."""
    stats: dict[str, int] = {"candidates": int(len(cand))}
    rel = None if radii is None else radii / float(np.median(radii))
    if data_distance is not None and len(cand) > m_target:
        keep = data_distance <= DATA_FILTER_FACTOR * float(np.median(data_distance))
        if keep.sum() < m_target:
            keep = np.zeros(len(cand), dtype=bool)
            keep[np.argsort(data_distance, kind="stable")[:m_target]] = True
        stats["off_data"] = int((~keep).sum())
        cand, owner = cand[keep], owner[keep]
    if params.keep_own_cell and len(seed_points) > 1:
        if radii is None:
            nearest = cKDTree(seed_points).query(cand, k=1, workers=-1)[1]
        else:
            nearest = voronoi_assign_weighted(cand, seed_points, radii)
        inside = nearest == owner
        stats["outside_own_cell"] = int((~inside).sum())
        cand, owner = cand[inside], owner[inside]
    if len(cand) > 1:
        spacing = float(np.median(Grid(cand).query(cand, k=2, workers=-1)[0][:, 1]))
        tol = 0.25 * spacing * (1.0 if rel is None else min(1.0, float(rel.min())))
        keep = dedupe(cand, tol=tol)
        stats["near_duplicates"] = int(len(cand) - len(keep))
        cand, owner = cand[keep], owner[keep]
    stats["after_filter"] = int(len(cand))
    if rel is not None and len(cand) > m_target:
        out = cand[scaled_trim(cand, rel[owner], m_target)]
    elif params.trim == "elimination" and len(cand) > m_target:
        out = cand[eliminate(cand, m_target)]
    else:
        out = exact_count(unit, cand, m_target, params.seed)
    stats["trimmed"] = max(0, int(len(cand) - m_target))
    stats["filled"] = max(0, int(m_target - len(cand)))
    return out, stats
