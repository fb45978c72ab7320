"""Optional API key: when PCSNET_API_KEY is set, every /v1 route wants
``Authorization: Bearer <key>`` (401 otherwise); /healthz stays open.

The key is checked twice: by ``ApiKeyMiddleware`` before the app reads anything (FastAPI
parses a multipart body before it resolves dependencies, so the dependency alone would let
an unauthenticated client make the server spool its upload), and by the ``require_api_key``
dependency on the /v1 routers."""

from __future__ import annotations

import hmac

from fastapi import Request
from pydantic import SecretStr
from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import ApiError, error_response

_MESSAGE = "missing or wrong API key: send Authorization: Bearer <key>"
_HEADERS = {"WWW-Authenticate": "Bearer"}


def _key_matches(header: str, key: SecretStr) -> bool:
    scheme, _, given = header.partition(" ")
    expected = key.get_secret_value().encode()
    return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), expected)


def require_api_key(request: Request) -> None:
    key = request.app.state.service.settings.api_key
    if key is not None and not _key_matches(request.headers.get("authorization", ""), key):
        raise ApiError(401, "unauthorized", _MESSAGE, _HEADERS)


def is_protected(path: str) -> bool:
    return path == "/v1" or path.startswith("/v1/")


class ApiKeyMiddleware:
    """Answer 401 to a /v1 request without the key before its body is read."""

    def __init__(self, app: ASGIApp, key: SecretStr | None) -> None:
        self.app, self.key = app, key

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.key is not None and scope["type"] == "http" and is_protected(scope["path"]):
            header = dict(scope["headers"]).get(b"authorization", b"").decode("latin-1")
            if not _key_matches(header, self.key):
                # the unread body stays on the connection: close it rather than drain it
                response = error_response(
                    401, "unauthorized", _MESSAGE, {**_HEADERS, "Connection": "close"}
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
