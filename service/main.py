"""The FastAPI app: ``create_app(settings)``, the module-level ``app`` for uvicorn
(``uvicorn service.main:app``) and ``serve(host, port)`` behind ``pcsnet serve``."""

from __future__ import annotations

import sys
from functools import partial

import uvicorn
from fastapi import Depends, FastAPI

from pcsnet.errors import PcsnetError
from service.auth import ApiKeyMiddleware, require_api_key
from service.errors import ERROR_RESPONSES, install_error_handlers
from service.request_log import RequestLogMiddleware, configure_logging
from service.routes import health, jobs, model, simplify, viewer
from service.settings import Settings
from service.state import lifespan, load_service_model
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
    app.add_middleware(ApiKeyMiddleware, key=settings.api_key)  # before any body is read
    app.add_middleware(RequestLogMiddleware)  # added last, so outermost: sees every answer
    app.include_router(health.router, responses=ERROR_RESPONSES)
    app.include_router(viewer.router, responses=ERROR_RESPONSES)  # GET /: the viewer page
    for resource in (simplify, jobs, model):
        app.include_router(
            resource.router,
            prefix="/v1",
            dependencies=[Depends(require_api_key)],
            responses=ERROR_RESPONSES,
        )
    return app


def serve(host: str | None = None, port: int | None = None) -> None:
    """Run the service in this process (blocking); host/port override PCSNET_HOST/PORT.
    A missing or unusable model ends the process at once: one line on stderr, exit code 2."""
    given = {"host": host, "port": port}
    settings = Settings(**{k: v for k, v in given.items() if v is not None})
    try:
        load_service_model(settings)  # cached: the lifespan's own load is then free
    except PcsnetError as exc:
        print(f"pcsnet serve: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
    )


app = create_app()
