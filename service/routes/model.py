"""GET /v1/model: the model card — the ONNX file's metadata plus the markdown card beside it
(``<model>.md``) when there is one."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends

from service.errors import ApiError
from service.state import ServiceState, get_state

router = APIRouter(tags=["model"])


@lru_cache(maxsize=4)
def _sha256(path: Path, size: int, mtime: float) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


@router.get("/model")
def model_card(state: Annotated[ServiceState, Depends(get_state)]) -> dict[str, Any]:
    model = state.model
    if model is None:
        raise ApiError(503, "model_unavailable", f"model not loaded: {state.model_error}")
    stat = model.path.stat()
    card_path = model.path.with_suffix(".md")
    return {
        "name": model.path.stem,
        "file": model.path.name,
        "size_bytes": stat.st_size,
        "sha256": _sha256(model.path, stat.st_size, stat.st_mtime),
        "metadata": model.meta,
        "card": card_path.read_text(encoding="utf-8") if card_path.is_file() else None,
        "adaptive_available": state.settings.adaptive_model.is_file(),
        "limits": {
            "max_upload_bytes": state.settings.max_upload_bytes,
            "max_points": state.settings.max_points,
            "workers": state.settings.workers,
            "max_queue": state.settings.max_queue,
            "onnx_threads": state.settings.onnx_threads,
            "job_ttl_s": state.settings.job_ttl,
        },
    }
