"""Error types a user can hit. Each carries a short machine code and a one-line message.

The CLI prints ``str(err)`` and exits non-zero; the service maps ``code`` to an HTTP status.
"""

from __future__ import annotations


class PcsnetError(Exception):
    """Base class of every error the project raises on purpose."""

    code = "error"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code


class InputError(PcsnetError):
    """The input cloud or file is malformed (HTTP 400)."""

    code = "bad_input"


class UnsupportedFormatError(PcsnetError):
    """The file extension or format is not one we read or write (HTTP 415)."""

    code = "unsupported_format"


class TooLargeError(PcsnetError):
    """The input exceeds a configured limit (HTTP 413)."""

    code = "too_large"


class ParameterError(PcsnetError, ValueError):
    """A parameter is out of range or inconsistent (HTTP 422)."""

    code = "bad_parameter"


class MeshError(PcsnetError):
    """The output points admit no mesh (e.g. collinear or scattered far apart) (HTTP 422)."""

    code = "mesh_failed"


class ModelError(PcsnetError):
    """The model file is missing, corrupt or incompatible."""

    code = "model_error"


class DependencyError(PcsnetError):
    """An optional dependency needed for the requested method is not installed."""

    code = "missing_dependency"
