"""Bounds below the app, in uvicorn's HTTP protocol (a request whose headers never end never
reaches the app): a connection gets ``header_timeout`` seconds to send a request's headers,
then 408 and close; beyond ``max_connections`` open connections a new one is answered 503
with Retry-After and closed at once. Both answers carry the service's error body."""

from __future__ import annotations

import asyncio
import json

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

_REASONS = {408: b"Request Timeout", 503: b"Service Unavailable"}


def raw_error(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> bytes:
    """A complete HTTP/1.1 error response that closes the connection."""
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    lines = [b"HTTP/1.1 %d %s" % (status, _REASONS[status])]
    fields = {"Content-Type": "application/json", "Content-Length": str(len(body))}
    for name, value in {**fields, **(headers or {}), "Connection": "close"}.items():
        lines.append(f"{name}: {value}".encode("latin-1"))
    return b"\r\n".join(lines) + b"\r\n\r\n" + body


class BoundedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header timeout and a bound on open connections (set the
    class attributes through ``bounded_protocol``)."""

    header_timeout = 10.0
    max_connections = 512
    retry_after = 5
    _header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            message = f"the server has {self.max_connections} connections open; retry later"
            headers = {"Retry-After": str(self.retry_after)}
            transport.write(raw_error(503, "too_many_connections", message, headers))
            transport.close()
            return
        self._arm()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        # waiting for (the rest of) a request's headers: the clock runs; otherwise it stops
        # (between requests uvicorn's own keep-alive timeout applies)
        if self.conn.their_state is h11.IDLE and data and not self.transport.is_closing():
            self._arm()
        else:
            self._disarm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout, self._timed_out)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _timed_out(self) -> None:
        self._header_timer = None
        busy = self.cycle is not None and not self.cycle.response_complete
        if self.transport.is_closing() or busy or self.conn.their_state is not h11.IDLE:
            return
        message = f"request headers not received within {self.header_timeout:g} s"
        self.transport.write(raw_error(408, "request_timeout", message))
        self.transport.close()


def bounded_protocol(header_timeout: float, max_connections: int, retry_after: int) -> type:
    """A BoundedH11Protocol class with these bounds, for ``uvicorn.run(http=...)``."""
    attrs = {
        "header_timeout": header_timeout,
        "max_connections": max_connections,
        "retry_after": retry_after,
    }
    return type("BoundedH11Protocol", (BoundedH11Protocol,), attrs)
