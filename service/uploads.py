"""Upload limits: a request-body cap enforced while the body arrives, and the copy of an
uploaded file, in chunks, into a file under the data dir (never the whole file in memory)."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

import anyio
from fastapi import UploadFile
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from pcsnet.errors import TooLargeError, UnsupportedFormatError
from pcsnet.io import POINT_READ_FORMATS
from service.errors import error_response

CHUNK = 1 << 20
FORM_OVERHEAD = 1 << 20  # multipart boundaries, part headers and the small form fields


class _BodyTooLarge(Exception):
    pass


class BodyLimitMiddleware:
    """Answer 413 as soon as a request body exceeds ``limit`` bytes: up front from
    Content-Length, otherwise while counting the chunks (chunked transfer encoding), so an
    oversized upload is never spooled in full."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    def _reply(self) -> object:
        message = f"request body exceeds the limit of {self.limit} bytes"
        return error_response(413, "too_large", message, {"Connection": "close"})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.limit:
            await self._reply()(scope, receive, send)
            return
        seen = 0
        exceeded = False

        async def counting_receive() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    exceeded = True
                    raise _BodyTooLarge
            return message

        async def guarded_send(message: Message) -> None:
            if not exceeded:  # whatever the app answers to the aborted body is replaced
                await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except _BodyTooLarge:
            pass
        if exceeded:
            await self._reply()(scope, receive, send)


def point_extension(filename: str | None) -> str:
    """The upload's extension, as our own constant from POINT_READ_FORMATS (the name itself is
    never used in a path); UnsupportedFormatError (415) otherwise."""
    suffix = Path(filename or "").suffix.lower()
    for ext in POINT_READ_FORMATS:
        if ext == suffix:
            return ext
    shown = repr(suffix) if suffix else "no extension"
    raise UnsupportedFormatError(
        f"unsupported format ({shown}); supported: {', '.join(POINT_READ_FORMATS)}"
    )


async def save_upload(upload: UploadFile, dest: Path, max_bytes: int) -> int:
    """Copy ``upload`` to ``dest`` in chunks, atomically (a hidden sibling renamed when
    complete); TooLargeError (413) beyond ``max_bytes``. Returns the number of bytes."""
    tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(6)}.part")
    total = 0
    fh = await anyio.to_thread.run_sync(open, tmp, "xb")
    try:
        while chunk := await upload.read(CHUNK):
            total += len(chunk)
            if total > max_bytes:
                raise TooLargeError(f"upload exceeds the limit of {max_bytes} bytes")
            await anyio.to_thread.run_sync(fh.write, chunk)
        fh.close()
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):  # closing flushes, which fails again on a full disk
            fh.close()
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return total
