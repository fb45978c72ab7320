"""The JSON bodies the service answers (other than errors, in service.errors): a job's
record (POST /v1/jobs, GET /v1/jobs/{id}), the model card (GET /v1/model) and the health
answer (GET /healthz), declared as the routes' ``response_model`` so that /openapi.json
documents them.

The routes build these bodies as dicts; FastAPI validates them against these models and
writes them with ``response_model_exclude_unset``, so a key the dict leaves out (a
summary's ``attributes``, the reason of an available mode) stays out of the answer."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Literal, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, create_model

from service.compute import SimplifyRequest
from service.store import STATUSES


class JobError(BaseModel):
    code: str = Field(description="machine-readable reason, as in the error bodies")
    message: str = Field(description="one readable line")


class JobResult(BaseModel):
    """Where the result is and what it holds (the job's summary)."""

    model_config = ConfigDict(extra="allow")

    url: str = Field(description="GET it for the result file")
    input_points: int | None = None
    points: int | None = Field(None, description="points in the result")
    faces: int | None = Field(None, description="triangles (output=mesh), else null")
    vertices: int | None = Field(None, description="mesh vertices (output=mesh), else null")
    timings: dict[str, float] = Field(default_factory=dict, description="seconds per stage")
    attributes: str | None = Field(None, description="the input attributes kept and dropped")


# the form fields the job was submitted with: the fields of service.compute.SimplifyRequest
JobRequest = create_model(
    "JobRequest",
    __config__=ConfigDict(extra="allow"),
    __doc__="The form fields the job was submitted with.",
    **{
        f.name: (get_type_hints(SimplifyRequest)[f.name], f.default)
        for f in fields(SimplifyRequest)
    },
)


class JobStatus(BaseModel):
    """A job's record: POST /v1/jobs answers it (202), GET /v1/jobs/{id} polls it."""

    id: str
    status: Literal[STATUSES]
    progress: float = Field(ge=0, le=1, description="overall, 0..1")
    stage: str = Field(description="the stage running now (pcsnet.options.STAGES)")
    error: JobError | None = Field(description="why it failed; null unless status is failed")
    result: JobResult | None = Field(description="null unless status is done")
    request: JobRequest
    created_at: str = Field(description="UTC, ISO 8601")
    updated_at: str = Field(description="UTC, ISO 8601")
    expires_at: str | None = Field(description="when a finished job is forgotten (UTC)")


class FileRef(BaseModel):
    file: str


class ModelFile(BaseModel):
    """One model file: its identity, the ONNX metadata and the markdown card beside it."""

    name: str = Field(description="the file's stem")
    file: str
    size_bytes: int
    sha256: str
    metadata: dict[str, Any] = Field(description="the ONNX file's metadata (n, m, mode, ...)")
    card: str | None = Field(description="the markdown card beside the file, if any")


class UniformMode(BaseModel):
    available: bool
    model: FileRef


class AdaptiveMode(BaseModel):
    """Whether mode=adaptive runs here: the reason when not; its saliency source, model
    and saliency network when it does."""

    available: bool
    reason: str | None = None
    saliency: str | None = None
    model: ModelFile | None = None
    saliency_model: ModelFile | None = None


class Modes(BaseModel):
    uniform: UniformMode
    adaptive: AdaptiveMode


class Limits(BaseModel):
    max_upload_bytes: int
    max_points: int
    workers: int
    max_queue: int
    onnx_threads: int
    job_ttl_s: float


class ModelCard(ModelFile):
    """The uniform model's card, the modes this server runs and its limits."""

    adaptive_available: bool
    modes: Modes
    limits: Limits


class Health(BaseModel):
    status: Literal["ok"]
    model: str = Field(description="the uniform model's file")
    in_flight: int = Field(description="simplifications running or queued")
