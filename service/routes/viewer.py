"""The viewer page: GET / (``viewer/index.html``), its own script and style under
``/viewer/``, and three.js from ``viewer/node_modules/three`` under ``/viewer/three/`` (the
page's import map points there, so it loads nothing from another origin). The page uses only
the /v1 API. Like /healthz these routes need no API key (the page holds no data; the user
types the key into it for the /v1 calls). Without ``npm ci --prefix viewer`` they answer 503
with one line that says so."""

from __future__ import annotations

import os
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.errors import ApiError

# the viewer/ folder of the source tree; an image or an install that keeps it elsewhere sets
# PCSNET_VIEWER_DIR
VIEWER_DIR = Path(
    os.environ.get("PCSNET_VIEWER_DIR") or Path(__file__).resolve().parents[2] / "viewer"
)
PAGE_FILES = {
    "app.js": "text/javascript",
    "clouds.js": "text/javascript",
    "geometry.js": "text/javascript",
    "viewer.css": "text/css",
}
# the parts of the three package the page imports (three.module.js imports three.core.js)
THREE_PARTS = ("build", "examples/jsm")
# the page and its scripts change with the checkout: browsers revalidate them
_NO_CACHE = {"Cache-Control": "no-cache"}
NOT_BUILT = "the viewer's JavaScript is not installed: run `npm ci --prefix viewer`"


def make_router(root: Path = VIEWER_DIR) -> APIRouter:
    """The viewer's routes serving the files of ``root`` (the ``viewer/`` folder)."""
    router = APIRouter(tags=["viewer"], include_in_schema=False)
    three = root / "node_modules" / "three"

    def require_built() -> None:
        if not (three / "build" / "three.module.js").is_file():
            raise ApiError(503, "viewer_not_built", NOT_BUILT)

    @router.get("/")
    def page() -> FileResponse:
        require_built()
        return FileResponse(root / "index.html", media_type="text/html", headers=_NO_CACHE)

    @router.get("/viewer/{name}")
    def page_file(name: str) -> FileResponse:
        if name not in PAGE_FILES:
            raise ApiError(404, "not_found", f"no viewer file {name[:64]!r}")
        return FileResponse(root / name, media_type=PAGE_FILES[name], headers=_NO_CACHE)

    @router.get("/viewer/three/{path:path}")
    def three_file(path: str) -> FileResponse:
        require_built()
        base = three.resolve()
        target = (three / path).resolve()
        allowed = any(target.is_relative_to(base / part) for part in THREE_PARTS)
        if not (allowed and target.suffix == ".js" and target.is_file()):
            raise ApiError(404, "not_found", f"no three.js module {path[:64]!r}")
        return FileResponse(target, media_type="text/javascript")

    return router


router = make_router()
