"""GET /v1/model: the model card — the ONNX file's metadata plus the markdown card beside it
(``<model>.md``) when there is one — and ``modes``: for each of uniform and adaptive, whether
it is available and the card of each file it runs on. Machine paths (a training machine's
data dir in the metadata, say) are made relative or cut to their last component."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends

from service.redact import redact, redact_paths
from service.schemas import ModelCard
from service.state import ServiceState, get_state

router = APIRouter(tags=["model"])


@lru_cache(maxsize=4)
def _sha256(path: Path, size: int, mtime: float) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _file_card(path: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """Name, size, sha256, ONNX metadata and markdown card of one model file."""
    stat = path.stat()
    card_path = path.with_suffix(".md")
    return {
        "name": path.stem,
        "file": path.name,
        "size_bytes": stat.st_size,
        "sha256": _sha256(path, stat.st_size, stat.st_mtime),
        "metadata": meta,
        "card": card_path.read_text(encoding="utf-8") if card_path.is_file() else None,
    }


def _adaptive_mode(state: ServiceState) -> dict[str, Any]:
    settings = state.settings
    missing = settings.adaptive_missing()
    if missing:
        return {"available": False, "reason": missing}
    try:  # held by the app's Simplifier; the jobs of mode=adaptive use the same session
        model = state.simplifier.model(settings.adaptive_model)
        out = {
            "available": True,
            "saliency": "geometric (Eq. 14-15 on 5K subsamples of the upload) by default; "
            "saliency=network runs the saliency network",
            "model": _file_card(model.path, model.meta),
            "saliency_model": None,
        }
        if settings.saliency_model.is_file():  # shipped beside it, for the CLI's --saliency
            saliency = state.simplifier.saliency_model(
                settings.saliency_model, settings.onnx_threads
            )
            out["saliency_model"] = _file_card(settings.saliency_model, saliency.meta)
        return out
    except Exception as err:  # an unreadable file is reported, not a 500
        return {"available": False, "reason": f"unreadable: {redact_paths(str(err))[:200]}"}


@router.get("/model", response_model=ModelCard, response_model_exclude_unset=True)
def model_card(state: Annotated[ServiceState, Depends(get_state)]) -> dict[str, Any]:
    model = state.model
    stat = model.path.stat()
    card_path = model.path.with_suffix(".md")
    card = {
        "name": model.path.stem,
        "file": model.path.name,
        "size_bytes": stat.st_size,
        "sha256": _sha256(model.path, stat.st_size, stat.st_mtime),
        "metadata": model.meta,
        "card": card_path.read_text(encoding="utf-8") if card_path.is_file() else None,
        "adaptive_available": not state.settings.adaptive_missing(),
        "modes": {
            "uniform": {"available": True, "model": {"file": model.path.name}},
            "adaptive": _adaptive_mode(state),
        },
        "limits": {
            "max_upload_bytes": state.settings.max_upload_bytes,
            "max_points": state.settings.max_points,
            "workers": state.settings.workers,
            "max_queue": state.settings.max_queue,
            "onnx_threads": state.settings.onnx_threads,
            "job_ttl_s": state.settings.job_ttl,
        },
    }
    return redact(card)
