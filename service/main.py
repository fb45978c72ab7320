"""The FastAPI app: ``create_app(settings)``, the module-level ``app`` for uvicorn
(``uvicorn service.main:app``, built on first use) and ``serve(host, port)`` behind
``pcsnet serve``."""

from __future__ import annotations

import sys
from functools import partial

import uvicorn
from fastapi import Depends, FastAPI
from pydantic import ValidationError

from pcsnet.errors import PcsnetError
from pcsnet.simplifier import Simplifier
from service.auth import ApiKeyMiddleware, require_api_key
from service.connections import bounded_protocol
from service.docs import install_docs
from service.errors import ERROR_RESPONSES, install_error_handlers
from service.lock import lock_data_dir
from service.redact import redact_paths
from service.request_log import RequestLogMiddleware, configure_logging
from service.routes import health, jobs, model, simplify, viewer
from service.settings import Settings
from service.state import lifespan, load_service_model, service_simplifier
from service.store import JobStore
from service.uploads import FORM_OVERHEAD, BodyLimitMiddleware


def create_app(settings: Settings | None = None, simplifier: Simplifier | None = None) -> FastAPI:
    """The app of ``settings`` (default: read from the environment), running on
    ``simplifier`` (default: a new one of the configured models, loaded at start-up)."""
    settings = settings or Settings()
    configure_logging(settings.log_level)
    app = FastAPI(
        title="PCS-Net point-cloud simplification",
        version="1",
        lifespan=partial(lifespan, settings=settings, simplifier=simplifier),
        docs_url=None,  # served by install_docs, assets included
        redoc_url=None,
    )
    install_docs(app)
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


def _settings_error(exc: ValidationError) -> str:
    """One line naming each bad PCSNET_* variable (never its value: it may be the key)."""
    parts = []
    for err in exc.errors():
        name = "PCSNET_" + "_".join(str(x) for x in err.get("loc", ())).upper()
        parts.append(f"{name}: {err.get('msg', 'invalid').removeprefix('Value error, ')}")
    return "; ".join(parts) or "invalid settings"


def serve(host: str | None = None, port: int | None = None) -> None:
    """Run the service in this process (blocking); host/port override PCSNET_HOST/PORT.
    What would stop the start-up ends the process at once, with one line on stderr and exit
    code 2: a bad setting, a data dir another server holds, an unusable job database, a
    missing or unusable model. Connections get a header timeout and a bound (connections)."""
    given = {"host": host, "port": port}
    try:
        settings = Settings(**{k: v for k, v in given.items() if v is not None})
        lock_data_dir(settings.data_dir)  # held by this process from now on
        JobStore(settings.database).close()
        simplifier = service_simplifier(settings)
        load_service_model(settings, simplifier)  # held: the lifespan's own load is then free
    except ValidationError as exc:
        print(f"pcsnet serve: error: {_settings_error(exc)}", file=sys.stderr)
        raise SystemExit(2) from None
    except PcsnetError as exc:  # the configured paths are the operator's: names suffice
        print(f"pcsnet serve: error: {redact_paths(str(exc))}", file=sys.stderr)
        raise SystemExit(2) from None
    uvicorn.run(
        create_app(settings, simplifier),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        http=bounded_protocol(
            settings.header_timeout, settings.max_connections, settings.retry_after
        ),
    )


def __getattr__(name: str) -> FastAPI:
    # ``app`` is built on first access (uvicorn service.main:app), not at import, so that
    # importing serve() reads no setting: serve() reports a bad one in one line
    if name == "app":
        globals()["app"] = create_app()
        return globals()["app"]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
