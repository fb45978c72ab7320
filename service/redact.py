"""Machine paths out of what a client sees: the server's folders (data dir, model dir, a
training machine's data path in a model's metadata) mean nothing to a client and tell an
attacker where things are."""

from __future__ import annotations

import os
import re
from typing import Any

# an absolute POSIX path of two components or more, or one under the home directory
_ABSOLUTE = re.compile(r"(?<![\w.:/])(?:~|/(?:[\w.+-]+/)+)[\w.+-]*")
_ROUTE = re.compile(r"^/v1(?:/|$)")  # the API's own routes are not machine paths


def _last_component(text: str) -> str:
    return os.path.basename(os.path.normpath(text)) or "<path>"


def redact_paths(text: str, relative: bool = False) -> str:
    """``text`` with each absolute path replaced by its last component
    (``/srv/data/jobs/ab/points.npy`` → ``points.npy``), or (``relative``) by
    ``relative_path`` of it."""
    shorten = relative_path if relative else _last_component
    return _ABSOLUTE.sub(
        lambda m: m.group(0) if _ROUTE.match(m.group(0)) else shorten(m.group(0)), text
    )


def relative_path(text: str) -> str:
    """A path value of metadata: absolute ones become relative to the folder that holds the
    repository (``/work/main/../shared/data`` → ``shared/data``) or, outside it, their last
    component; relative ones stay."""
    if not (text.startswith("/") or text.startswith("~")):
        return text
    norm = os.path.normpath(text)
    base = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if norm.startswith(base + os.sep):
        return os.path.relpath(norm, base)
    return _last_component(norm)


def redact(value: Any) -> Any:
    """A JSON-like value with every machine path in its strings made relative
    (``relative_path``), whether the string is a path or holds one."""
    if isinstance(value, dict):
        return {k: redact(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [redact(v) for v in value]
    if isinstance(value, str):
        if re.fullmatch(r"[~/]\S*", value) and not _ROUTE.match(value):
            return relative_path(value)
        return redact_paths(value, relative=True)
    return value


def public_reason(exc: BaseException, limit: int = 200) -> str:
    """A one-line reason for an unexpected exception that a client may see: an OSError's
    strerror without its file names, any other message with its paths shortened."""
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
    else:
        text = redact_paths(" ".join(str(exc).split()))
    return text[:limit] or type(exc).__name__
