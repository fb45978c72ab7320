"""POST /v1/simplify: the synchronous path, for inputs small enough to wait for."""

from __future__ import annotations

import asyncio
import contextlib
import secrets
from typing import Annotated

from fastapi import APIRouter, Depends, File, Response, UploadFile

from service import compute
from service.compute import SimplifyRequest, simplify_form
from service.state import ServiceState, get_state
from service.uploads import point_extension, save_upload

router = APIRouter(tags=["simplify"])


def _work(state: ServiceState, path, req: SimplifyRequest) -> tuple[compute.Outcome, bytes]:
    outcome = compute.run(path, req, state.settings, state.simplifier)
    return outcome, compute.encode(outcome, req)


@router.post(
    "/simplify",
    response_class=Response,
    responses={200: {"content": {t: {} for t in compute.MEDIA_TYPES.values()}}},
)
async def simplify_file(
    file: Annotated[UploadFile, File(description="point cloud in any format the core reads")],
    req: Annotated[SimplifyRequest, Depends(simplify_form)],
    state: Annotated[ServiceState, Depends(get_state)],
) -> Response:
    """Simplify the uploaded cloud and answer the points (or mesh) file itself."""
    ext = point_extension(file.filename)
    state.pool.reserve()
    path = state.uploads / f"{secrets.token_hex(16)}{ext}"
    try:
        try:
            await save_upload(file, path, state.settings.max_upload_bytes)
        except BaseException:
            state.pool.release()
            raise
        future = state.pool.submit(_work, state, path, req)
        outcome, data = await asyncio.wrap_future(future)
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
    name = f"simplified{'-mesh' if req.output == 'mesh' else ''}.{req.format}"
    headers = compute.result_headers(outcome.summary(), name)
    return Response(data, media_type=req.media_type, headers=headers)
