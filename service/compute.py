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

from pcsnet.errors import ParameterError, PcsnetError
from pcsnet.io import mesh_to_bytes, points_to_bytes, read_points, write_mesh, write_points
from pcsnet.pipeline import METHODS, Progress, Result, SimplifyParams, simplify
from service.settings import Settings

MEDIA_TYPES = {"ply": "application/x-ply", "obj": "model/obj", "xyz": "text/plain"}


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
        return SimplifyParams(
            points=self.points,
            ratio=self.ratio,
            method=self.method,
            mode=self.mode,
            mesh=self.output == "mesh",
            model=model,
            saliency_model=settings.saliency_model,
            seed=self.seed,
            threads=settings.onnx_threads,
        )


def simplify_form(
    points: Annotated[int | None, Form(ge=1, description="target point count M")] = None,
    ratio: Annotated[float | None, Form(gt=0, lt=1, description="M = round(ratio·N)")] = None,
    mode: Annotated[Literal["uniform", "adaptive"], Form()] = "uniform",
    output: Annotated[Literal["points", "mesh"], Form()] = "points",
    format: Annotated[
        Literal["ply", "obj", "xyz"] | None,
        Form(description="ply (default), xyz for points, obj for meshes"),
    ] = None,
    method: Annotated[Literal[METHODS], Form(description="pcsnet or a baseline")] = "pcsnet",
    seed: Annotated[int, Form(ge=0, le=2**32 - 1)] = 0,
) -> SimplifyRequest:
    """Form fields of POST /v1/simplify and /v1/jobs, checked together (422 otherwise)."""
    if (points is None) == (ratio is None):
        raise ParameterError("give exactly one of points and ratio")
    fmt = format or "ply"
    if fmt == "obj" and output != "mesh":
        raise ParameterError("format obj is for meshes: use output=mesh, or format ply or xyz")
    if fmt == "xyz" and output != "points":
        raise ParameterError("format xyz is for points: use output=points, or format ply or obj")
    return SimplifyRequest(points, ratio, mode, output, fmt, method, seed)


@dataclass
class Outcome:
    """A finished simplification: the core result plus the service's own stage timings."""

    result: Result
    timings: dict[str, float] = field(default_factory=dict)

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
        }


def read_upload(path: Path, settings: Settings) -> tuple[np.ndarray, float]:
    """Parse a stored upload: ``(points (N, 3) float64, seconds)``; 400/413/415 errors name
    it "uploaded file" (the stored name means nothing to the user)."""
    t = time.perf_counter()
    try:
        cloud = read_points(path, max_points=settings.max_points)
    except PcsnetError as exc:
        message = str(exc).removeprefix(f"{path.name}: ")
        raise type(exc)(f"uploaded file: {message}", code=exc.code) from exc
    return cloud.points, time.perf_counter() - t


def run_points(
    points: np.ndarray,
    req: SimplifyRequest,
    settings: Settings,
    progress: Progress | None = None,
    timings: dict[str, float] | None = None,
) -> Outcome:
    """``pipeline.simplify`` of ``points : (N, 3)`` (blocking; run in a worker)."""
    result = simplify(points, req.params(settings), progress)
    return Outcome(result, {**(timings or {}), **result.timings})


def run(path: Path, req: SimplifyRequest, settings: Settings) -> Outcome:
    """Read the stored upload at ``path`` and simplify it (blocking; run in a worker)."""
    req.params(settings)  # parameter errors before the parse
    points, read_s = read_upload(path, settings)
    return run_points(points, req, settings, timings={"read": read_s})


def encode(outcome: Outcome, req: SimplifyRequest) -> bytes:
    """The answer's file bytes in ``req.format``."""
    t = time.perf_counter()
    res = outcome.result
    if req.output == "mesh":
        data = mesh_to_bytes(res.mesh_vertices, res.faces, req.format)
    else:
        data = points_to_bytes(res.points, req.format)
    outcome.timings["encode"] = time.perf_counter() - t
    return data


def write(outcome: Outcome, req: SimplifyRequest, path: Path) -> None:
    """Write the answer to ``path`` (atomic: io writes a sibling and renames it)."""
    t = time.perf_counter()
    res = outcome.result
    if req.output == "mesh":
        write_mesh(path, res.mesh_vertices, res.faces)
    else:
        write_points(path, res.points)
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
    timings = summary.get("timings", {})
    headers["X-Timings"] = json.dumps(timings, separators=(",", ":"))
    headers["Server-Timing"] = ", ".join(f"{k};dur={v * 1000:.1f}" for k, v in timings.items())
    return headers
