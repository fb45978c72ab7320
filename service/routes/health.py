"""GET /healthz: 200 only once the model is loaded (no API key needed)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends

from service.errors import ApiError
from service.state import ServiceState, get_state

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(state: Annotated[ServiceState, Depends(get_state)]) -> dict[str, Any]:
    if state.model is None:
        raise ApiError(503, "model_unavailable", f"model not loaded: {state.model_error}")
    return {"status": "ok", "model": state.model.path.name, "in_flight": state.pool.in_flight}
