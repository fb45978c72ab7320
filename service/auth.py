"""Optional API key: when PCSNET_API_KEY is set, every /v1 route wants
``Authorization: Bearer <key>`` (401 otherwise); /healthz stays open."""

from __future__ import annotations

import hmac

from fastapi import Request

from service.errors import ApiError


def require_api_key(request: Request) -> None:
    key = request.app.state.service.settings.api_key
    if key is None:
        return
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    expected = key.get_secret_value().encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), expected):
        raise ApiError(
            401,
            "unauthorized",
            "missing or wrong API key: send Authorization: Bearer <key>",
            {"WWW-Authenticate": "Bearer"},
        )
