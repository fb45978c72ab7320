"""What one request asks for (validated form fields) and the blocking work it runs in a
worker thread: read the stored upload, ``pipeline.simplify``, encode the answer."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Form

from pcsnet.errors import DependencyError, InputError, ParameterError, PcsnetError
from pcsnet.io import (
    PointCloud,
    mesh_to_bytes,
    points_to_bytes,
    read_points,
    write_mesh,
    write_points,
)
from pcsnet.options import (
    ATTRIBUTES,
    DATA_FILTER,
    FIT_AVERAGE,
    MANIFOLD,
    MESH_FORMATS,
    METHODS,
    MODES,
    OUTPUT_FORMATS,
    OUTPUTS,
    POINT_FORMATS,
    PROJECT,
    RIM_PULL,
    SALIENCY_SOURCES,
    SMOOTH_INPUT,
    SUPPORT_HOLD,
    WEDGE,
    choices,
)
from pcsnet.pipeline import MIN_POINTS, Progress, Result, SimplifyParams, simplify
from pcsnet.sampling import dedupe
from pcsnet.simplifier import Simplifier
from service.settings import Settings

MEDIA_TYPES = {"ply": "application/x-ply", "obj": "model/obj", "xyz": "text/plain"}
MEDIA_TYPES |= {"pcd": "application/octet-stream", "las": "application/vnd.las"}
MEDIA_TYPES |= {"laz": "application/vnd.laszip"}
# the upload's attributes, normals and LAS header, kept beside a job's parsed points
EXTRAS = "attributes.npz"
_LAS_KEY = "__las_header__"
_NORMALS_KEY = "__normals__"


@dataclass(frozen=True)
class SimplifyRequest:
    """The parameters of one simplification, as accepted from the form."""

    points: int | None = None
    ratio: float | None = None
    mode: str = "uniform"
    output: str = "points"
    format: str = "ply"
    method: str = "pcsnet"
    seed: int = 0
    attributes: str = "keep"
    # the classical stages after the network (pcsnet.pipeline.SimplifyParams)
    project: str = "auto"
    relax: int = 30
    rim_hold: bool = True
    support_hold: float = SUPPORT_HOLD
    refit: bool = True
    relax_step: float = 0.0
    saliency: str = "geometric"  # adaptive mode's ŝ
    fit_average: str = "auto"
    data_filter: str = "auto"
    wedge: str = "off"
    rim_pull: str = "off"
    manifold: str = "on"
    smooth_input: str = "off"

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> SimplifyRequest:
        return cls(**json.loads(text))

    @property
    def media_type(self) -> str:
        return MEDIA_TYPES[self.format]

    def params(self, settings: Settings) -> SimplifyParams:
        """Core parameters; the model is the service's (uniform) or the adaptive one."""
        if self.points is not None and self.points > settings.max_points:
            raise ParameterError(f"points must be at most {settings.max_points}")
        model = settings.model_path
        if self.method == "pcsnet" and self.mode == "adaptive":
            model = settings.adaptive_model
            if missing := settings.adaptive_missing():
                raise ParameterError(f"mode=adaptive is not available: {missing}")
            if self.saliency == "network" and not settings.saliency_model.is_file():
                raise ParameterError(
                    f"saliency=network is not available: not installed: "
                    f"{settings.saliency_model.name}"
                )
        return SimplifyParams(
            points=self.points,
            ratio=self.ratio,
            method=self.method,
            mode=self.mode,
            saliency=self.saliency,
            mesh=self.output == "mesh",
            model=model,
            saliency_model=settings.saliency_model,
            seed=self.seed,
            threads=settings.onnx_threads,
            project=self.project,
            relax=self.relax,
            rim_hold=self.rim_hold,
            support_hold=self.support_hold,
            refit=self.refit,
            relax_step=self.relax_step,
            fit_average=self.fit_average,
            data_filter=self.data_filter,
            wedge=self.wedge,
            rim_pull=self.rim_pull,
            manifold=self.manifold,
            smooth_input=self.smooth_input,
        )


def simplify_form(
    points: Annotated[int | None, Form(ge=1, description="target point count M")] = None,
    ratio: Annotated[float | None, Form(gt=0, lt=1, description="M = round(ratio·N)")] = None,
    mode: Annotated[Literal[MODES], Form()] = "uniform",
    output: Annotated[Literal[OUTPUTS], Form()] = "points",
    format: Annotated[
        Literal[OUTPUT_FORMATS] | None,
        Form(
            description=f"ply (default); {' '.join(POINT_FORMATS)} for points, "
            f"{' '.join(MESH_FORMATS)} for meshes"
        ),
    ] = None,
    method: Annotated[Literal[METHODS], Form(description="pcsnet or a baseline")] = "pcsnet",
    seed: Annotated[int, Form(ge=0, le=2**32 - 1)] = 0,
    attributes: Annotated[
        Literal[ATTRIBUTES],
        Form(description="keep: colour, intensity, classification... of the nearest input point"),
    ] = "keep",
    project: Annotated[
        Literal[PROJECT],
        Form(
            description="projection onto local fits of the input: auto (after the network), "
            "jet (after any method), none"
        ),
    ] = "auto",
    relax: Annotated[int, Form(ge=0, le=100, description="relaxation iterations (0: none)")] = 30,
    rim_hold: Annotated[
        bool, Form(description="the relaxation holds points at the rim of the input")
    ] = True,
    support_hold: Annotated[
        float,
        Form(
            ge=0,
            le=100,
            description="the relaxation keeps each point within this many radii of its "
            "fit's support (0: off)",
        ),
    ] = SUPPORT_HOLD,
    refit: Annotated[
        bool,
        Form(description="the relaxed points that left their fit's support are refitted"),
    ] = True,
    relax_step: Annotated[
        float,
        Form(ge=0, le=1, description="relaxation step in spacings (0: from the measured noise)"),
    ] = 0.0,
    saliency: Annotated[
        Literal[SALIENCY_SOURCES],
        Form(
            description="mode=adaptive: ŝ from the geometry of the upload (geometric) or from "
            "the saliency network (network)"
        ),
    ] = "geometric",
    fit_average: Annotated[
        Literal[FIT_AVERAGE],
        Form(
            description="after the projection, points moved to the mean height of their "
            "neighbours' fits: auto (on noisy input), on, off"
        ),
    ] = "auto",
    data_filter: Annotated[
        Literal[DATA_FILTER],
        Form(
            description="the merge drops the network's points far from every input point: "
            "auto (on noisy input), on, off"
        ),
    ] = "auto",
    wedge: Annotated[
        Literal[WEDGE],
        Form(
            description="after the relaxation, points near a sharp edge moved onto the plane "
            "of their side of a two-plane fit of the input: off (the default), on"
        ),
    ] = "off",
    rim_pull: Annotated[
        Literal[RIM_PULL],
        Form(
            description="before the relaxation, on noisy input, points past the edge of an "
            "open surface moved back onto it: off (the default), on"
        ),
    ] = "off",
    manifold: Annotated[
        Literal[MANIFOLD],
        Form(
            description="output=mesh: the manifold repair, no edge with more than two faces "
            "(the vertices where two sheets cross copied) and small holes closed: on (the "
            "default), off"
        ),
    ] = "on",
    smooth_input: Annotated[
        Literal[SMOOTH_INPUT],
        Form(
            description="on noisy input, the projection fits the input after jet smoothing "
            "(every input point moved onto a quadratic fit of 48 nearest input points): nearer "
            "the surface at high noise and on thin walls, about a third more run time: off "
            "(the default), on"
        ),
    ] = "off",
) -> SimplifyRequest:
    """Form fields of POST /v1/simplify and /v1/jobs, checked together (422 otherwise)."""
    if (points is None) == (ratio is None):
        raise ParameterError("give exactly one of points and ratio")
    fmt = format or "ply"
    allowed = MESH_FORMATS if output == "mesh" else POINT_FORMATS
    if fmt not in allowed:
        other, kind = ("points", "points") if output == "mesh" else ("mesh", "meshes")
        raise ParameterError(
            f"format {fmt} is for {kind}: use output={other}, or format {choices(allowed)}"
        )
    return SimplifyRequest(
        points,
        ratio,
        mode,
        output,
        fmt,
        method,
        seed,
        attributes,
        project=project,
        relax=relax,
        rim_hold=rim_hold,
        support_hold=support_hold,
        refit=refit,
        relax_step=relax_step,
        saliency=saliency,
        fit_average=fit_average,
        data_filter=data_filter,
        wedge=wedge,
        rim_pull=rim_pull,
        manifold=manifold,
        smooth_input=smooth_input,
    )


@dataclass
class Outcome:
    """A finished simplification: the core result plus the service's own stage timings."""

    result: Result
    timings: dict[str, float] = field(default_factory=dict)
    source: np.ndarray | None = None  # the input points, where attributes are looked up
    cloud: PointCloud | None = None  # the parsed upload (synchronous path)
    attributes: str | None = None  # the line naming the attributes kept and dropped

    @property
    def n_faces(self) -> int | None:
        return None if self.result.faces is None else int(len(self.result.faces))

    def summary(self) -> dict[str, Any]:
        """Counts and timings, for the job record and the response headers."""
        res = self.result
        return {
            "input_points": res.meta.get("input_points"),
            "points": int(len(res.points)),
            "faces": self.n_faces,
            "vertices": None if res.mesh_vertices is None else int(len(res.mesh_vertices)),
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            **({"attributes": self.attributes} if self.attributes else {}),
        }


def read_upload(path: Path, settings: Settings) -> tuple[np.ndarray, float]:
    """Parse a stored upload: ``(points (N, 3) float64, seconds)``; 400/413/415 errors name
    it "uploaded file" (the stored name means nothing to the user)."""
    cloud, seconds = read_cloud(path, settings)
    _save_extras(path.parent / EXTRAS, cloud)  # a job's folder: read back by write()
    return cloud.points, seconds


def read_cloud(path: Path, settings: Settings) -> tuple[PointCloud, float]:
    """Parse a stored upload: ``(PointCloud, seconds)``, errors as read_upload's."""
    t = time.perf_counter()
    try:
        cloud = read_points(path, max_points=settings.max_points)
    except PcsnetError as exc:
        message = str(exc).removeprefix(f"{path.name}: ")
        raise type(exc)(f"uploaded file: {message}", code=exc.code) from exc
    return cloud, time.perf_counter() - t


def _save_extras(path: Path, cloud: PointCloud) -> None:
    """The cloud's attributes, normals and LAS header to .npz (no pickle), if it has any."""
    arrays = dict(cloud.attributes)
    if cloud.normals is not None:
        arrays[_NORMALS_KEY] = cloud.normals
    if cloud.las_header is not None:
        arrays[_LAS_KEY] = np.frombuffer(cloud.las_header, np.uint8)
    if arrays:
        with path.open("wb") as fh:
            np.savez(fh, **arrays)


def _load_extras(path: Path, points: np.ndarray) -> PointCloud:
    """The stored upload as a PointCloud again: ``points`` plus what _save_extras kept."""
    arrays: dict[str, np.ndarray] = {}
    if path.is_file():
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    las = arrays.pop(_LAS_KEY, None)
    normals = arrays.pop(_NORMALS_KEY, None)
    las_header = None if las is None else las.tobytes()
    return PointCloud(points, normals, 0, "", arrays, las_header)


def check_points(points: np.ndarray, req: SimplifyRequest, settings: Settings) -> None:
    """What ``pipeline.simplify`` would refuse about ``points : (N, 3)`` and ``req``, found
    before any work (both routes call this, so a job is refused at submit time exactly as
    /v1/simplify refuses): the parameters, a baseline whose optional dependency is missing,
    non-finite or too few distinct points, a target out of range for the distinct count."""
    params = req.params(settings)
    params.check()
    if params.method != "pcsnet":
        from pcsnet.baselines import available_baselines

        if params.method not in available_baselines():
            needs = {"wlop": "the cgal bindings", "ms": "open3d"}.get(params.method, "a package")
            raise DependencyError(
                f"method {params.method} is not available on this server: it needs {needs}, "
                "which is not installed"
            )
    if not np.isfinite(points).all():
        raise InputError("points contain NaN or Inf coordinates")
    distinct = len(dedupe(points))
    if distinct < MIN_POINTS:
        raise InputError(f"need at least {MIN_POINTS} distinct points, got {distinct}")
    params.target(distinct)


def run_points(
    points: np.ndarray,
    req: SimplifyRequest,
    settings: Settings,
    progress: Progress | None = None,
    timings: dict[str, float] | None = None,
    simplifier: Simplifier | None = None,
) -> Outcome:
    """``pipeline.simplify`` of ``points : (N, 3)`` (blocking; run in a worker) on
    ``simplifier``'s sessions (None: the process's), or on the Ray cluster at
    ``settings.ray_address`` when one is set."""
    params = req.params(settings)
    if settings.ray_address:  # the work runs on the cluster; the job store stays here
        from pcsnet.distributed import simplify_on_ray

        result = simplify_on_ray(points, params, settings.ray_address, progress)
    else:
        result = simplify(points, params, progress, simplifier=simplifier)
    return Outcome(result, {**(timings or {}), **result.timings}, source=points)


def run(
    path: Path, req: SimplifyRequest, settings: Settings, simplifier: Simplifier | None = None
) -> Outcome:
    """Read the stored upload at ``path`` and simplify it (blocking; run in a worker)."""
    req.params(settings)  # parameter errors before the parse
    cloud, read_s = read_cloud(path, settings)
    points = cloud.points
    check_points(points, req, settings)
    outcome = run_points(points, req, settings, timings={"read": read_s}, simplifier=simplifier)
    outcome.cloud = cloud
    return outcome


def _carried(outcome: Outcome, req: SimplifyRequest, cloud: PointCloud | None) -> dict[str, Any]:
    """The writer's keyword arguments with the input's attributes carried onto the answer
    (pcsnet.attributes: nearest input point, oriented normals), and the line that names
    what was kept and dropped set on the outcome (the X-Attributes header)."""
    from pcsnet.attributes import for_outputs, select

    res = outcome.result
    source = cloud.points if cloud is not None else outcome.source
    if source is None:
        return {}
    t = time.perf_counter()
    mesh = req.output == "mesh"
    on_points, on_mesh, line = for_outputs(
        source,
        cloud.attributes if cloud is not None else {},
        cloud.normals if cloud is not None else None,
        res.points,
        res.mesh_vertices if mesh else None,
        req.attributes,
        [(req.format, mesh)],
        res.normals,
    )
    outcome.attributes = line
    outcome.timings["attributes"] = time.perf_counter() - t
    carried = on_mesh if mesh else on_points
    if carried is None:
        return {}
    normals, attrs = select(carried, carried.names())
    extra = {} if mesh else {"las_header": cloud.las_header if cloud is not None else None}
    return {"normals": normals, "attributes": attrs, **extra}


def encode(outcome: Outcome, req: SimplifyRequest) -> bytes:
    """The answer's file bytes in ``req.format``."""
    kwargs = _carried(outcome, req, outcome.cloud)
    t = time.perf_counter()
    res = outcome.result
    if req.output == "mesh":
        data = mesh_to_bytes(res.mesh_vertices, res.faces, req.format, **kwargs)
    else:
        data = points_to_bytes(res.points, req.format, **kwargs)
    outcome.timings["encode"] = time.perf_counter() - t
    return data


def write(outcome: Outcome, req: SimplifyRequest, path: Path) -> None:
    """Write the answer to ``path`` (atomic: io writes a sibling and renames it)."""
    if outcome.source is not None and outcome.cloud is None:  # a job: extras in its folder
        outcome.cloud = _load_extras(path.parent / EXTRAS, outcome.source)
    kwargs = _carried(outcome, req, outcome.cloud)
    t = time.perf_counter()
    res = outcome.result
    if req.output == "mesh":
        write_mesh(path, res.mesh_vertices, res.faces, **kwargs)
    else:
        write_points(path, res.points, **kwargs)
    outcome.timings["encode"] = time.perf_counter() - t


def result_headers(summary: dict[str, Any], filename: str) -> dict[str, str]:
    """Content-Disposition, X-Points / X-Faces / X-Vertices / X-Input-Points, X-Timings
    (JSON, seconds) and Server-Timing (milliseconds) for a result download."""
    headers = {"Content-Disposition": f'attachment; filename="{filename}"'}
    for key, name in (
        ("points", "X-Points"),
        ("faces", "X-Faces"),
        ("vertices", "X-Vertices"),
        ("input_points", "X-Input-Points"),
    ):
        if summary.get(key) is not None:
            headers[name] = str(summary[key])
    if summary.get("attributes"):
        headers["X-Attributes"] = summary["attributes"].encode("ascii", "replace").decode()
    timings = summary.get("timings", {})
    headers["X-Timings"] = json.dumps(timings, separators=(",", ":"))
    headers["Server-Timing"] = ", ".join(f"{k};dur={v * 1000:.1f}" for k, v in timings.items())
    return headers
