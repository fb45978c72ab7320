"""The viewer page: its routes in process, its JavaScript against slow twins (node), and the
whole page in headless Chromium (the system's package, driven by Playwright) against a live
server: upload a torus, wait for "done", check the counts, the canvas and the network (every
request of the page goes to 127.0.0.1; the browser's proxy refuses and records the rest)."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import socketserver
import subprocess
import threading
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from pcsnet.io import read_mesh, read_points, write_points
from pcsnet.sampling import spacing_cv
from service.errors import install_error_handlers
from service.routes.viewer import VIEWER_DIR, make_router

ROOT = Path(__file__).resolve().parents[1]
BUILT = (VIEWER_DIR / "node_modules" / "three" / "build" / "three.module.js").is_file()
NOT_BUILT = "viewer/node_modules missing: run `npm ci --prefix viewer`"
# Debian's package: the browser itself, not /usr/bin/chromium, whose launcher adds Google API
# keys and remote extension updates (requests to Google that are the launcher's, not the page's)
CHROMIUM = os.environ.get("PCSNET_CHROMIUM") or "/usr/lib/chromium/chromium"
# headless Chromium without a GPU: WebGL through SwiftShader; no background traffic of its own
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--no-first-run",
    "--no-default-browser-check",
    # Playwright's own list (a second --disable-features replaces the first) plus autofill's
    # form-type queries, which Chromium sends for any page with a form
    "--disable-features=AvoidUnnecessaryBeforeUnloadCheckSync,DestroyProfileOnBrowserClose,"
    "HttpsUpgrades,HttpsFirstBalancedModeAutoEnable,LensOverlay,MediaRouter,PaintHolding,"
    "ThirdPartyStoragePartitioning,AvoidCorsURLLoaderRestartOnRedirect,OptimizationHints,"
    "NetworkTimeServiceQuerying,AimEnabled,PreconnectToSearch,AutofillServerCommunication",
]
# what Chromium asks for on its own, with no page open and whatever the flags (an on-demand
# component update, the Google-account cookie check, the push-messaging device check-in,
# which some runs send a few seconds after start-up): the proxy refuses these too, so they
# go nowhere; the page's own requests are checked apart (all loopback, below), and anything
# else the browser asks for fails the test
BROWSER_OWN_HOSTS = {"update.googleapis.com", "accounts.google.com", "android.clients.google.com"}
BACKGROUND = (244, 245, 247)  # the canvas clear colour of viewer/app.js
API_KEY = "viewer-test-key"
# .ci/run installs the browser and the viewer build: there a missing one fails, not skips
REQUIRED = os.environ.get("PCSNET_VIEWER_REQUIRED") == "1"


def _need(ok: bool, reason: str) -> None:
    if not ok:
        (pytest.fail if REQUIRED else pytest.skip)(reason)


class _RefusingProxy(socketserver.ThreadingTCPServer):
    """The browser's proxy for every host but loopback (which Chromium never proxies): it
    records the first line of each request (``CONNECT host:443 ...``) and refuses it, so a
    request for another machine, the page's or the browser's own, is seen and goes nowhere."""

    daemon_threads = True

    def __init__(self) -> None:
        self.seen: list[str] = []
        proxy = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                proxy.seen.append(self.rfile.readline(2048).decode("latin-1").strip())
                self.wfile.write(b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\n\r\n")

        super().__init__(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.serve_forever, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"


def _proxied_host(request_line: str) -> str:
    """``CONNECT host:443 HTTP/1.1`` or ``GET http://host/path HTTP/1.1`` → host."""
    target = request_line.split(" ")[1] if " " in request_line else request_line
    return urlsplit(target if "://" in target else f"//{target}").hostname or request_line


def _client(root: Path) -> TestClient:
    app = FastAPI()
    install_error_handlers(app)
    app.include_router(make_router(root))
    return TestClient(app)


def test_page_and_three_served_same_origin() -> None:
    _need(BUILT, NOT_BUILT)
    client = _client(VIEWER_DIR)
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page.text, re.S)[1])
    for url in imports["imports"].values():
        assert url.startswith("/viewer/three/"), url  # same origin, no CDN
    for path in (
        "/viewer/three/build/three.module.js",
        "/viewer/three/build/three.core.js",  # three.module.js imports it
        "/viewer/three/examples/jsm/controls/OrbitControls.js",
        "/viewer/app.js",
        "/viewer/clouds.js",
        "/viewer/geometry.js",
    ):
        r = client.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-type"].startswith("text/javascript"), path
    assert client.get("/viewer/viewer.css").headers["content-type"].startswith("text/css")
    # the page's own files name no other origin
    for name in ("index.html", "app.js", "clouds.js", "geometry.js", "viewer.css"):
        assert not re.search(r"https?://", (VIEWER_DIR / name).read_text()), name


@pytest.mark.parametrize(
    "path",
    [
        "/viewer/three/package.json",
        "/viewer/three/../../package.json",
        "/viewer/three/build/../../../index.html",
        "/viewer/three/%2e%2e/%2e%2e/package-lock.json",
        "/viewer/three/src/Three.js",
        "/viewer/package.json",
        "/viewer/index.html",
    ],
)
def test_only_the_page_and_three_modules_are_served(path: str) -> None:
    _need(BUILT, NOT_BUILT)
    r = _client(VIEWER_DIR).get(path)
    assert r.status_code == 404, path
    assert r.json()["error"]["code"] == "not_found"


def test_unbuilt_viewer_says_how_to_build_it(tmp_path: Path) -> None:
    shutil.copy(VIEWER_DIR / "index.html", tmp_path / "index.html")
    client = _client(tmp_path)
    for path in ("/", "/viewer/three/build/three.module.js"):
        r = client.get(path)
        assert r.status_code == 503
        error = r.json()["error"]
        assert error["code"] == "viewer_not_built"
        assert "npm ci --prefix viewer" in error["message"] and "\n" not in error["message"]


def test_page_geometry_and_ply_match_slow_twins() -> None:
    """viewer/test/: grid kNN vs brute force, spacing CV, plane distance, PLY ascii vs binary."""
    _need(shutil.which("node") is not None, "node is not installed")
    run = subprocess.run(
        ["node", "--test", "test/"], cwd=VIEWER_DIR, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]


def _changed_fraction(png: bytes) -> float:
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return float((np.abs(rgb - BACKGROUND).sum(axis=2) > 40).mean())


def _canvas_png(page) -> bytes:
    """The WebGL canvas as PNG bytes (the page keeps its drawing buffer)."""
    url = page.evaluate("document.querySelector('#view').toDataURL('image/png')")
    return base64.b64decode(url.split(",", 1)[1])


def _drop_file(page, path: Path) -> None:
    """Drop ``path`` on the drop zone as a user would: a drop event carrying the file."""
    data = base64.b64encode(path.read_bytes()).decode()
    transfer = page.evaluate_handle(
        """([name, b64]) => {
            const bin = atob(b64);
            const bytes = new Uint8Array(bin.length);
            for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
            const dt = new DataTransfer();
            dt.items.add(new File([bytes], name));
            return dt;
        }""",
        [path.name, data],
    )
    page.dispatch_event("#drop", "dragover", {"dataTransfer": transfer})
    page.dispatch_event("#drop", "drop", {"dataTransfer": transfer})


def test_viewer_in_headless_chromium(start_server, torus, tmp_path: Path) -> None:
    _need(BUILT, NOT_BUILT)
    _need(Path(CHROMIUM).is_file(), f"no Chromium at {CHROMIUM}: apt-get install chromium")
    try:
        from playwright import sync_api
    except ImportError:
        _need(False, "playwright missing: pip install -e .[dev]")
    server = start_server(api_key=API_KEY, max_points=30_000, workers=2, max_queue=8)
    n_input, n_output = 8000, 1500
    cloud = tmp_path / "torus.ply"
    write_points(cloud, torus(n_input, seed=3))

    requests: list[str] = []
    problems: list[str] = []
    with sync_api.sync_playwright() as pw:
        proxy = _RefusingProxy()
        # Chromium's own flag (Playwright's proxy option would proxy loopback too)
        args = [*CHROMIUM_ARGS, f"--proxy-server={proxy.url}"]
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=args)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1060})
            page.on("request", lambda req: requests.append(req.url))
            page.on("pageerror", lambda err: problems.append(f"page error: {err}"))
            page.on(
                "console",
                lambda msg: problems.append(f"console: {msg.text}") if msg.type == "error" else 0,
            )
            page.goto(f"{server.url}/")
            page.wait_for_function("window.pcsnetViewer !== undefined")
            assert page.text_content("#message") == "this service wants an API key"
            problems.remove(
                "console: Failed to load resource: the server responded with a status of 401 "
                "(Unauthorized)"
            )  # the browser's own line for the model card asked without the key
            page.fill("#key", API_KEY)
            page.press("#key", "Tab")  # change: the page reads the model card with the key
            page.wait_for_function("document.querySelector('#model-name').textContent !== ''")

            _drop_file(page, cloud)
            page.wait_for_selector('body[data-status="ready"]')
            assert "8,000 points" in page.text_content("#file-name")
            page.fill("#points", str(n_output))
            assert page.is_checked("#mesh")
            page.click("#run")
            page.wait_for_selector(
                'body[data-status="done"], body[data-status="failed"]', timeout=180_000
            )
            assert page.get_attribute("body", "data-status") == "done", page.text_content(
                "#message"
            )
            assert page.text_content("#message") == "done"

            # the counts shown are the request's
            assert page.text_content("#n-input") == f"{n_input:,}"
            assert page.text_content("#n-output") == f"{n_output:,}"
            assert int(page.text_content("#n-faces").replace(",", "")) > n_output
            # the page's spacing CV is pcsnet.sampling.spacing_cv of the points it drew
            drawn = np.array(page.evaluate("Array.from(window.pcsnetViewer.state.output.drawn)"))
            assert len(drawn) == 3 * n_output
            page_cv = float(page.text_content("#cv-output"))
            assert page_cv == pytest.approx(spacing_cv(drawn.reshape(-1, 3)), abs=1.5e-3)
            assert page.locator("#timings tr").count() >= 3
            assert page.locator("#downloads a").count() == 2

            # the WebGL canvas's own pixels (not the overlays): the layers, then nothing
            shown = _changed_fraction(_canvas_png(page))
            assert shown > 0.03, f"canvas nearly blank: {shown:.4f} of its pixels drawn"
            for layer in ("input", "output", "mesh"):
                page.uncheck(f"#show-{layer}")
            hidden = _changed_fraction(_canvas_png(page))
            assert hidden < 0.001, f"hidden layers still drawn: {hidden:.4f}"
            for layer in ("input", "output", "mesh"):
                page.check(f"#show-{layer}")

            # orbit (drag) and zoom (wheel) move the camera
            def camera() -> np.ndarray:
                js = "window.pcsnetViewer.camera.position.toArray()"
                return np.array(page.evaluate(js))

            start = camera()
            box = page.locator("#view").bounding_box()
            centre = (box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.mouse.move(*centre)
            page.mouse.down()
            page.mouse.move(centre[0] + 160, centre[1] + 40, steps=8)
            page.mouse.up()
            orbited = camera()
            assert np.linalg.norm(orbited - start) > 0.05
            assert np.linalg.norm(orbited) == pytest.approx(np.linalg.norm(start), rel=1e-3)
            page.mouse.wheel(0, -600)
            page.wait_for_timeout(200)
            assert np.linalg.norm(camera()) < 0.95 * np.linalg.norm(orbited)
            page.click("#reset-view")

            # saliency colouring redraws the output points
            page.select_option("#colour", "saliency")
            assert "saliency" in page.text_content("#legend")
            assert _changed_fraction(_canvas_png(page)) > 0.03

            # the download buttons give the result files
            links = page.locator("#downloads a")
            saved = []
            for i in range(2):
                with page.expect_download() as got:
                    links.nth(i).click()
                saved.append(tmp_path / got.value.suggested_filename)
                got.value.save_as(saved[-1])
            assert [p.name for p in saved] == ["torus-points.ply", "torus-mesh.ply"]
            assert len(read_points(saved[0]).points) == n_output
            _, faces = read_mesh(saved[1])
            assert f"{len(faces):,}" == page.text_content("#n-faces")
            page.select_option("#colour", "spacing")
            page.uncheck("#show-input")  # the picture in docs/: output points on the mesh edges
            page.check("#show-edges")
            page.evaluate("document.querySelector('aside').scrollTop = 0")
            page.screenshot(path=str(ROOT / "docs" / "viewer.png"))

            # a refused request is one readable line on the page
            page.fill("#points", "40000")
            page.click("#run")
            page.wait_for_selector('body[data-status="failed"]', timeout=60_000)
            assert "at most 30000" in page.text_content("#message")
            problems[:] = [p for p in problems if "status of 422" not in p]
        finally:
            browser.close()
            proxy.shutdown()
            proxy.server_close()

    assert not problems, problems
    asked = {_proxied_host(line) for line in proxy.seen}
    assert asked <= BROWSER_OWN_HOSTS, f"the browser asked for other machines: {proxy.seen}"
    assert requests, "no request recorded"
    for url in requests:
        parts = urlsplit(url)
        if parts.scheme in ("http", "https", "ws", "wss"):
            assert parts.hostname == "127.0.0.1", f"request left the machine: {url}"
        else:
            assert parts.scheme in ("data", "blob"), url
