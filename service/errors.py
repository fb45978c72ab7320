"""Every error leaves the service as ``{"error": {"code": ..., "message": ...}}``.

Core errors (pcsnet.errors) map to a status by class; FastAPI's own validation errors and
Starlette's HTTP errors (404, 405, body parse errors) are rewritten into the same shape; a bug
(any other exception) becomes a 500 in service.request_log, which knows the request id.
"""

from __future__ import annotations

import errno
import sqlite3

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException

from pcsnet.errors import (
    DependencyError,
    InputError,
    MeshError,
    ModelError,
    ParameterError,
    PcsnetError,
    TooLargeError,
    UnsupportedFormatError,
)
from service.redact import redact_paths

STATUS_OF = {
    InputError: 400,
    UnsupportedFormatError: 415,
    TooLargeError: 413,
    ParameterError: 422,
    DependencyError: 422,
    MeshError: 422,
    ModelError: 503,
}
_CODE_OF_STATUS = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    408: "request_timeout",
    409: "conflict",
    413: "too_large",
    415: "unsupported_format",
    422: "bad_parameter",
    429: "queue_full",
    503: "unavailable",
    507: "insufficient_storage",
}
DISK_FULL_MESSAGE = "the server is out of disk space and could not store the request; retry later"


class StartError(PcsnetError):
    """The server cannot start: its data dir is taken, its database unreadable, a setting
    unusable (``serve()`` prints it as one line and exits with code 2)."""

    code = "start_error"


class ErrorDetail(BaseModel):
    model_config = ConfigDict(extra="forbid")
    code: str
    message: str


class ErrorBody(BaseModel):
    """The one error shape: ``{"error": {"code": ..., "message": ...}}``."""

    model_config = ConfigDict(extra="forbid")
    error: ErrorDetail


# documented on every route (FastAPI's default 422 schema is not what the service answers)
ERROR_RESPONSES: dict[int | str, dict] = {
    "4XX": {"model": ErrorBody, "description": "client error"},
    "5XX": {"model": ErrorBody, "description": "server error or overload"},
}


class ApiError(Exception):
    """An error the service answers itself, with its status, code and optional headers."""

    def __init__(
        self, status: int, code: str, message: str, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers


def error_response(
    status: int, code: str, message: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    body = {"error": {"code": code, "message": message}}
    return JSONResponse(body, status_code=status, headers=headers)


def status_of(exc: PcsnetError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS_OF:
            return STATUS_OF[cls]
    return 500


def is_disk_full(exc: BaseException) -> bool:
    """ENOSPC/EDQUOT from a write, or SQLite's "database or disk is full"."""
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    if isinstance(exc, sqlite3.OperationalError):
        return getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
    return False


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = [str(x) for x in err.get("loc", ()) if x not in ("body", "query", "path", "header")]
        parts.append(f"{'.'.join(loc) or 'request'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    return error_response(exc.status, exc.code, exc.message, exc.headers)


async def _pcsnet_error(request: Request, exc: PcsnetError) -> JSONResponse:
    # the server's folders mean nothing to a client
    return error_response(status_of(exc), exc.code, redact_paths(str(exc)))


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    return error_response(422, "bad_parameter", _validation_message(exc))


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = _CODE_OF_STATUS.get(exc.status_code, "error")
    message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    if exc.status_code == 404 and message == "Not Found":
        message = f"no route {request.method} {request.url.path}"
    return error_response(exc.status_code, code, message, getattr(exc, "headers", None))


async def _storage_error(request: Request, exc: Exception) -> JSONResponse:
    if not is_disk_full(exc):
        raise exc  # any other I/O error is a bug: request_log answers 500 with the request id
    retry = str(request.app.state.service.settings.retry_after)
    return error_response(507, "insufficient_storage", DISK_FULL_MESSAGE, {"Retry-After": retry})


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(PcsnetError, _pcsnet_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(OSError, _storage_error)
    app.add_exception_handler(sqlite3.OperationalError, _storage_error)
