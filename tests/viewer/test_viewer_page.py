"""The live viewer in a real headless Chromium, on a live session of a real server."""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from _support.browser import CHROMIUM, chromium_page
from _support.server import LiveServer, video_frames
from xnect_client import Client


def skeleton_pixels(png: bytes) -> int:
    """Saturated, bright pixels (the skeleton palette), not background or grid."""
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    return int(((hsv[..., 1] > 90) & (hsv[..., 2] > 90)).sum())


@pytest.fixture
def live_session(server: LiveServer, vtest_avi: Path) -> Iterator[tuple[Client, object]]:
    """A session fed with vtest.avi frames (looping) on a background thread."""
    frames = video_frames(vtest_avi, 40)
    client = Client(server.url)
    h, w = frames[0].shape[:2]
    session = client.create_session(camera=(w, h))
    stop = threading.Event()

    def feed() -> None:
        i = 0
        while not stop.is_set():
            session.send(frames[i % len(frames)])
            i += 1

    def drain() -> None:
        for _ in session:
            pass

    threads = [threading.Thread(target=f, daemon=True) for f in (feed, drain)]
    for t in threads:
        t.start()
    yield client, session
    stop.set()
    session.close()
    for t in threads:
        t.join(10)
    client.close()


def test_viewer_files_are_served_and_confined(server: LiveServer) -> None:
    page = httpx.get(f"{server.url}/viewer")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert 'type="importmap"' in page.text
    three = httpx.get(f"{server.url}/viewer/vendor/three.module.min.js")
    assert three.status_code == 200 and "javascript" in three.headers["content-type"]
    assert len(three.content) > 100_000
    for bad in ("/viewer/../routes/viewer.py", "/viewer/vendor/README.md", "/viewer/nope.js",
                "/viewer/%2e%2e/%2e%2e/settings.py"):  # fmt: skip
        assert httpx.get(f"{server.url}{bad}").status_code == 404, bad
    slash = httpx.get(f"{server.url}/viewer/?session=abc")
    assert slash.status_code == 308 and slash.headers["location"] == "/viewer?session=abc"


def test_viewer_draws_a_live_session(
    server: LiveServer, live_session: tuple[Client, object], tmp_path: Path, vtest_avi: Path
) -> None:
    assert CHROMIUM.exists(), f"{CHROMIUM} missing: apt-get install -y chromium (Debian's)"
    from playwright.sync_api import sync_playwright

    client, session = live_session
    url = client.viewer_url(session.id, session.token)  # type: ignore[attr-defined]
    with sync_playwright() as pw, chromium_page(pw, 1280, 800) as (page, console):
        page.goto(url)
        # vtest.avi has frames where nobody is detected, and results may arrive in bursts:
        # read the ids in the same evaluation that sees people, and take the 3D view when
        # the latest result holds people (a few tries).
        seen_people = (
            "() => { const t = document.getElementById('people-ids').textContent;"
            " return Number(document.getElementById('results-count').textContent) >= 8"
            " && Number(document.getElementById('people-count').textContent) >= 1"
            " && /[0-9]/.test(t) ? t : null; }"
        )
        ids = page.wait_for_function(seen_people, timeout=120_000).json_value()
        shot = tmp_path / "viewer.png"
        coloured = 0
        for _ in range(8):
            page.wait_for_function(seen_people, timeout=60_000)
            page.wait_for_timeout(100)  # a few animation frames after the result
            canvas = page.locator("#canvas3d").screenshot()
            page.screenshot(path=str(shot))
            coloured = skeleton_pixels(canvas)
            if coloured > 300:
                break
        # everyone on screen (vtest's walkers are 5-15 m away), and distinct colours
        visible = page.wait_for_function(
            "() => { const v = window.xnectViewer.visibleJoints();"
            " return v.total > 0 ? v : null; }", timeout=60_000,
        ).json_value()  # fmt: skip
        page.screenshot(path=str(tmp_path / "viewer_people.png"))
        palette = page.evaluate(
            "() => [...Array(40).keys()].map((i) => window.xnectViewer.colorOf(i))"
        )
        # Once the floor is found from the walkers' feet, the grid is that floor (y = 0 of
        # the world frame the skeletons are drawn in).
        floor = page.wait_for_function(
            "() => { const f = window.xnectViewer.floor();"
            " return f && f.confidence >= 0.5 ? f : null; }", timeout=120_000,
        ).json_value()  # fmt: skip
        page.wait_for_timeout(200)
        grid_y = page.evaluate("window.xnectViewer.grid.position.y")
        listed = page.locator("#sessions li").all_inner_texts()
        state = page.locator("#state").inner_text()
        before = page.evaluate("window.xnectViewer.camera.position.toArray()")
        box = page.locator("#canvas3d").bounding_box()
        assert box is not None
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(cx, cy)
        page.mouse.down()
        page.mouse.move(cx + 200, cy + 60, steps=8)
        page.mouse.up()
        page.wait_for_timeout(300)
        after = page.evaluate("window.xnectViewer.camera.position.toArray()")
        # The 2D view shows the session's video under the skeletons of the same frame:
        # the picture read back at a quarter of the canvas's resolution (grey levels).
        under = page.wait_for_function(
            """() => { const v = window.xnectViewer.video();
               if (v.drawn === null || v.result !== v.drawn) return null;
               const c = document.getElementById('view2d');
               const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
               const grey = [];
               for (let y = 0; y < c.height; y += 4) for (let x = 0; x < c.width; x += 4) {
                 const i = 4 * (y * c.width + x);
                 grey.push(0.299 * d[i] + 0.587 * d[i + 1] + 0.114 * d[i + 2]); }
               return { ...v, canvas: [c.width, c.height], grey }; }""",
            timeout=60_000,
        ).json_value()  # fmt: skip
        # Video off: the 2D view draws the skeletons alone again (counted below).
        page.uncheck("#video")
        page.wait_for_function(
            "() => { const v = window.xnectViewer.video();"
            " return v.drawn === null && v.frame === null && v.result !== null; }",
            timeout=60_000,
        )  # fmt: skip
        drawn_2d = page.evaluate(
            """() => { const c = document.getElementById('view2d');
               const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
               let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++;
               return n; }"""
        )
    keep = os.environ.get("XNECT_TEST_ARTIFACTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(keep) / "viewer.png")
        shutil.copy(tmp_path / "viewer_people.png", Path(keep) / "viewer_people.png")
    assert not [c for c in console if c.startswith(("pageerror", "error"))], console
    assert state == "live"
    assert floor["source"] == "estimated" and grid_y == 0, (floor, grid_y)
    assert visible["inside"] == visible["total"] > 0, visible
    assert len(set(palette)) == 40 and palette[14] != palette[22]
    assert any(session.id in text for text in listed), listed  # type: ignore[attr-defined]
    assert ids != "–"
    # The orbit camera turned with the drag.
    assert np.linalg.norm(np.subtract(after, before)) > 0.1, (before, after)
    # The 3D canvas shows skeletons: saturated palette colours, not just background and grid.
    assert coloured > 300, f"only {coloured} skeleton-coloured pixels in the 3D view"
    assert drawn_2d > 200, f"2D overlay drew only {drawn_2d} pixels"
    # The video under it is the frame the server reported (vtest.avi, fed in a loop), fetched
    # at the canvas's width.
    w, h = under["canvas"]
    assert (under["width"], under["height"]) == (w, h), under
    frame = video_frames(vtest_avi, 40)[under["drawn"] % 40]
    expected = cv2.cvtColor(cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA),
                            cv2.COLOR_BGR2GRAY)[::4, ::4].astype(float)  # fmt: skip
    drawn = np.array(under["grey"], float).reshape(expected.shape)
    similarity = np.corrcoef(drawn.ravel(), expected.ravel())[0, 1]
    assert similarity > 0.8, f"the 2D view's picture is not the video (correlation {similarity})"
