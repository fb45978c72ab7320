"""The FastAPI app: ``create_app(settings)``, the module-level ``app`` for uvicorn
(``uvicorn service.main:app``) and ``serve(host, port)`` behind ``pcsnet serve``."""

from __future__ import annotations

from functools import partial

import uvicorn
from fastapi import Depends, FastAPI

from service.auth import require_api_key
from service.errors import install_error_handlers
from service.request_log import RequestLogMiddleware, configure_logging
from service.routes import health, jobs, model, simplify
from service.settings import Settings
from service.state import lifespan
from service.uploads import FORM_OVERHEAD, BodyLimitMiddleware


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    configure_logging(settings.log_level)
    app = FastAPI(
        title="PCS-Net point-cloud simplification",
        version="1",
        lifespan=partial(lifespan, settings=settings),
    )
    install_error_handlers(app)
    app.add_middleware(BodyLimitMiddleware, limit=settings.max_upload_bytes + FORM_OVERHEAD)
    app.add_middleware(RequestLogMiddleware)  # added last, so outermost: sees every answer
    app.include_router(health.router)
    for resource in (simplify, jobs, model):
        app.include_router(resource.router, prefix="/v1", dependencies=[Depends(require_api_key)])
    return app


def serve(host: str | None = None, port: int | None = None) -> None:
    """Run the service in this process (blocking); host/port override PCSNET_HOST/PORT."""
    given = {"host": host, "port": port}
    settings = Settings(**{k: v for k, v in given.items() if v is not None})
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
    )


app = create_app()
