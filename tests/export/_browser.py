"""A real headless Chromium (Debian's, through playwright) on ``tests/js/page.html``: the page
and node_modules served from tests/js, the files under test from ``/files/NAME``, all by
playwright's request routing (no server, no network)."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from _support.browser import CHROMIUM, chromium_page

JS = Path(__file__).resolve().parents[1] / "js"
ORIGIN = "http://xnect.test"
_TYPES = {".html": "text/html", ".js": "text/javascript", ".mjs": "text/javascript",
          ".json": "application/json", ".glb": "model/gltf-binary",
          ".vrma": "model/gltf-binary", ".vrm": "model/gltf-binary"}  # fmt: skip


def missing() -> str | None:
    """Why the browser tests cannot run here, or None."""
    if not CHROMIUM.exists():
        return f"{CHROMIUM} is not installed (apt-get install -y chromium)"
    if not (JS / "node_modules" / "three").is_dir():
        return "tests/js/node_modules is missing (npm ci --prefix tests/js)"
    if shutil.which("node") is None:
        return "node is not installed"
    return None


@contextmanager
def open_page(files: dict[str, Path]) -> Iterator[tuple[Any, list[str]]]:
    """The test page, loaded, and the console's messages (``type: text``, page errors as
    ``pageerror: ...``) as they come."""
    from playwright.sync_api import Route, sync_playwright

    def serve(route: Route) -> None:
        path = urlparse(route.request.url).path
        if path.startswith("/files/"):
            file = files.get(path.removeprefix("/files/"))
        else:
            file = (JS / path.lstrip("/")).resolve()
            file = file if file.is_relative_to(JS) and file.is_file() else None
        if file is None:
            route.fulfill(status=404, body="not found")
        else:
            kind = _TYPES.get(file.suffix, "application/octet-stream")
            route.fulfill(body=file.read_bytes(), content_type=kind)

    with sync_playwright() as pw, chromium_page(pw, 800, 600) as (page, console):
        page.route(f"{ORIGIN}/**", serve)
        page.goto(f"{ORIGIN}/page.html")
        page.wait_for_function("() => window.xnectTest && window.xnectTest.ready",
                               timeout=60_000)  # fmt: skip
        yield page, console


def errors(console: list[str]) -> list[str]:
    return [c for c in console if c.startswith(("pageerror", "error"))]
