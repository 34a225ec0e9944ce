"""The real browser of the page tests: Debian's Chromium, headless, through playwright."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader",
]  # fmt: skip


@contextmanager
def chromium_page(pw: Any, width: int, height: int) -> Iterator[tuple[Any, list[str]]]:
    """A page of a fresh headless Chromium (``pw``: playwright's sync API) of width × height
    pixels, and the list its console messages and page errors go to ("type: text",
    "pageerror: ..."); the browser is closed after the block."""
    browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS,
                                 headless=True)  # fmt: skip
    try:
        page = browser.new_page(viewport={"width": width, "height": height})
        console: list[str] = []
        page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
        page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
        yield page, console
    finally:
        browser.close()
