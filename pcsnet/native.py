"""The optional C build ``pcsnet._fits`` (the projection's fits, the grid neighbour search,
the cell ranks, the elimination's rounds, the relaxation's steps), loaded once for the
modules that use it."""

from __future__ import annotations

import os
from types import ModuleType


def fits_module(needs: str | None = None) -> ModuleType | None:
    """``pcsnet._fits``, or None when it is not built, lacks the function ``needs`` (a build
    older than the source) or ``PCSNET_FITS=numpy`` asks for the NumPy/SciPy arithmetic."""
    if os.environ.get("PCSNET_FITS", "").lower() == "numpy":
        return None
    try:
        from pcsnet import _fits
    except ImportError:
        return None
    return _fits if needs is None or hasattr(_fits, needs) else None
