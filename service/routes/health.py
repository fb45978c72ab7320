"""GET /healthz: 200 (no API key needed). The app serves only once the lifespan has loaded
the model and recovered the jobs, so an answer means ready."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends

from service.schemas import Health
from service.state import ServiceState, get_state

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
def healthz(state: Annotated[ServiceState, Depends(get_state)]) -> dict[str, Any]:
    return {"status": "ok", "model": state.model.path.name, "in_flight": state.pool.in_flight}
