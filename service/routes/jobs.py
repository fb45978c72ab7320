"""Asynchronous jobs: POST /v1/jobs, GET /v1/jobs/{id}, GET /v1/jobs/{id}/result,
DELETE /v1/jobs/{id}."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, File, Response, UploadFile
from fastapi.responses import FileResponse, JSONResponse

from service import compute
from service.compute import SimplifyRequest, simplify_form
from service.errors import ApiError
from service.schemas import JobStatus
from service.state import ServiceState, get_state
from service.store import JOB_ID, Job

router = APIRouter(prefix="/jobs", tags=["jobs"])


def _job(state: ServiceState, job_id: str) -> Job:
    job = state.jobs.get(job_id) if JOB_ID.match(job_id) else None
    if job is None:
        raise ApiError(404, "not_found", f"no job {job_id[:64]!r} (unknown, deleted or expired)")
    return job


@router.post("", status_code=202, response_model=JobStatus)
async def submit_job(
    file: Annotated[UploadFile, File(description="point cloud in any format the core reads")],
    req: Annotated[SimplifyRequest, Depends(simplify_form)],
    state: Annotated[ServiceState, Depends(get_state)],
) -> JSONResponse:
    """Queue a simplification; poll GET /v1/jobs/{id}, then download its result."""
    job = await state.jobs.create(file, req)
    return JSONResponse(job.public(), 202, headers={"Location": f"/v1/jobs/{job.id}"})


@router.get("/{job_id}", response_model=JobStatus, response_model_exclude_unset=True)
def job_status(job_id: str, state: Annotated[ServiceState, Depends(get_state)]) -> dict[str, Any]:
    """{"id", "status": queued|running|done|failed, "progress" (0..1), "stage", "error"}."""
    return _job(state, job_id).public()


@router.get(
    "/{job_id}/result",
    response_class=FileResponse,
    responses={200: {"content": {t: {} for t in compute.MEDIA_TYPES.values()}}},
)
def job_result(job_id: str, state: Annotated[ServiceState, Depends(get_state)]) -> Response:
    """The result file of a finished job (409 while it is not done)."""
    job = _job(state, job_id)
    if job.status == "failed":
        raise ApiError(409, "job_failed", f"job failed: {job.error_message}")
    if job.status != "done":
        raise ApiError(409, "not_ready", f"job is {job.status} ({job.stage}); no result yet")
    req = SimplifyRequest.from_json(job.request)
    path = state.jobs.result_path(job)
    if not path.is_file():
        raise ApiError(404, "not_found", "the job's result is gone")
    headers = compute.result_headers(json.loads(job.summary or "{}"), f"{job.id}.{req.format}")
    return FileResponse(path, media_type=req.media_type, headers=headers)


@router.delete("/{job_id}", status_code=204)
def delete_job(job_id: str, state: Annotated[ServiceState, Depends(get_state)]) -> Response:
    """Forget the job and its files; a running job stops at its next stage."""
    job = _job(state, job_id)
    if not state.jobs.delete(job.id):
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return Response(status_code=204)
