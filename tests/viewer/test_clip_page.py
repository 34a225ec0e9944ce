"""The clip page and the clip's video and frame routes, on a real worker with an API key: real
uploads (a WebM Chromium plays, an MJPEG AVI it cannot), processed by the real models, then
the page in a real headless Chromium (the GLB through GLTFLoader beside the picture)."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from _support.browser import CHROMIUM, chromium_page
from _support.server import REPO, LiveServer, video_frames
from test_viewer_page import skeleton_pixels
from xnect.api.routes.clips import video_media_type

KEY = "clip-page-key-0123456789"
FRAMES = 30  # vtest.avi's frames 540 … 569, where 2–5 people walk
VENDOR = REPO / "service" / "xnect" / "api" / "viewer" / "vendor"
NPM_THREE = REPO / "tests" / "js" / "node_modules" / "three"


def write_video(path: Path, frames: list[np.ndarray], fourcc: str, fps: float = 10.0) -> Path:
    """`frames` as a video through OpenCV's writer (``VP80``: WebM/VP8, ``MJPG``: AVI/MJPEG)."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} to {path.name}"
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def imdecode(data: bytes) -> np.ndarray:
    """An encoded image (JPEG, PNG) → (H, W, 3) uint8 BGR; fails when it does not decode."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, f"{len(data)} bytes that do not decode as an image"
    return image


def decoded(path: Path) -> list[np.ndarray]:
    """Every frame of a video, read in order (what the clip's frame n must be)."""
    return video_frames(path, FRAMES)


@pytest.fixture(scope="module")
def guarded(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    srv = LiveServer(tmp_path_factory.mktemp("clip-page") / "data", "--api-key", KEY)
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def http(guarded: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(
        base_url=guarded.url, timeout=60.0, headers={"Authorization": f"Bearer {KEY}"}
    ) as c:
        yield c


@pytest.fixture(scope="module")
def clips(
    http: httpx.Client, vtest_avi: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, dict[str, Any]]:
    """The same 30 frames uploaded as a WebM and as an MJPEG AVI, both processed: kind →
    {id, token, path (the upload), info (its finished status)}."""
    folder = tmp_path_factory.mktemp("clip-videos")
    frames = video_frames(vtest_avi, FRAMES, start=540)
    made = {}
    for kind, name, fourcc, ctype in (("webm", "walk.webm", "VP80", "video/webm"),
                                      ("avi", "walk.avi", "MJPG", "video/x-msvideo")):  # fmt: skip
        path = write_video(folder / name, frames, fourcc)
        r = http.post(
            "/v1/clips", content=path.read_bytes(), params={"filename": name},
            headers={"Content-Type": ctype},
        )  # fmt: skip
        assert r.status_code == 201, r.text
        made[kind] = {"id": r.json()["id"], "token": r.json()["token"], "path": path}
    deadline = time.monotonic() + 600
    for clip in made.values():
        while True:
            info = http.get(f"/v1/clips/{clip['id']}").json()
            assert info["state"] != "failed", info
            if info["state"] == "done":
                clip["info"] = info
                break
            assert time.monotonic() < deadline, f"clip not done in time: {info}"
            time.sleep(0.25)
    return made


@pytest.mark.parametrize(
    ("head", "media"),
    [
        (b"RIFF\x2c\x47\x17\x00AVI LIST", "video/x-msvideo"),
        (b"\x00\x00\x00\x1cftypisom\x00\x00\x02\x00", "video/mp4"),
        (b"\x00\x00\x00\x14ftypqt  \x00\x00\x00\x00", "video/quicktime"),
        (b"\x1aE\xdf\xa3\x9fB\x86\x81\x01B\xf7\x81\x01B\xf2\x81\x04B\xf3\x81\x08B\x82\x84webm",
         "video/webm"),
        (b"\x1aE\xdf\xa3\xa3B\x86\x81\x01B\xf7\x81\x01B\xf2\x81\x04B\x82\x88matroska",
         "video/x-matroska"),
        (b"OggS\x00\x02\x00\x00", "video/ogg"),
        (b"RIFF\x00\x00\x00\x00WAVEfmt ", "application/octet-stream"),
        (b"", "application/octet-stream"),
    ],
)  # fmt: skip
def test_video_media_type(head: bytes, media: str) -> None:
    assert video_media_type(head) == media


@pytest.mark.parametrize("route", ["video", "frame/0.jpg"])
def test_clip_picture_routes_need_the_key_and_the_token(
    guarded: LiveServer, http: httpx.Client, clips: dict[str, dict[str, Any]], route: str
) -> None:
    clip = clips["avi"]
    url = f"/v1/clips/{clip['id']}/{route}"
    anon = httpx.get(guarded.url + url, headers={"X-Clip-Token": clip["token"]})
    assert anon.status_code == 401, anon.text
    wrong_key = httpx.get(
        guarded.url + url, headers={"X-Clip-Token": clip["token"], "Authorization": "Bearer x"}
    )
    assert wrong_key.status_code == 401
    assert http.get(url).status_code == 403  # no token
    assert http.get(url, headers={"X-Clip-Token": "wrong"}).status_code == 403
    assert http.get(url, headers={"X-Clip-Token": clips["webm"]["token"]}).status_code == 403
    unknown = http.get(f"/v1/clips/nope/{route}", headers={"X-Clip-Token": clip["token"]})
    assert unknown.status_code == 404 and "not found" in unknown.json()["detail"]
    assert http.get(url, params={"token": clip["token"]}).status_code == 200


@pytest.mark.parametrize(("kind", "media"), [("webm", "video/webm"), ("avi", "video/x-msvideo")])
def test_clip_video_is_the_upload_with_ranges(
    http: httpx.Client, clips: dict[str, dict[str, Any]], kind: str, media: str
) -> None:
    clip = clips[kind]
    data = clip["path"].read_bytes()
    token = {"X-Clip-Token": clip["token"]}
    whole = http.get(f"/v1/clips/{clip['id']}/video", headers=token)
    assert whole.status_code == 200 and whole.headers["content-type"] == media
    assert whole.content == data and whole.headers["accept-ranges"] == "bytes"
    assert whole.headers["content-disposition"].startswith("inline")
    part = http.get(f"/v1/clips/{clip['id']}/video", headers={**token, "Range": "bytes=100-1099"})
    assert part.status_code == 206, part.text
    assert part.headers["content-range"] == f"bytes 100-1099/{len(data)}"
    assert part.content == data[100:1100]
    tail = http.get(f"/v1/clips/{clip['id']}/video", headers={**token, "Range": "bytes=-64"})
    assert tail.status_code == 206 and tail.content == data[-64:]
    past = http.get(
        f"/v1/clips/{clip['id']}/video", headers={**token, "Range": f"bytes={len(data)}-"}
    )
    assert past.status_code == 416 and past.headers["content-range"] == f"bytes */{len(data)}"


@pytest.mark.parametrize("kind", ["webm", "avi"])
def test_clip_frame_is_that_frame_of_the_video(
    http: httpx.Client, clips: dict[str, dict[str, Any]], kind: str
) -> None:
    clip = clips[kind]
    token = {"X-Clip-Token": clip["token"]}
    frames = decoded(clip["path"])
    for n in (0, 7, 29, 12):  # out of order: each a seek
        r = http.get(f"/v1/clips/{clip['id']}/frame/{n}.jpg", headers=token)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.headers["x-xnect-frame"] == str(n)
        got = imdecode(r.content)
        assert got.shape == (360, 480, 3)  # 768×576 at most 480 wide (the default)
        small = [cv2.resize(f, (480, 360), interpolation=cv2.INTER_AREA) for f in frames]
        errors = [np.abs(got.astype(float) - f).mean() for f in small]
        assert int(np.argmin(errors)) == n, (n, errors)
        assert errors[n] < 4.0, errors[n]
    wide = http.get(f"/v1/clips/{clip['id']}/frame/3.jpg", params={"width": 1000}, headers=token)
    assert imdecode(wide.content).shape == (576, 768, 3)
    past = http.get(f"/v1/clips/{clip['id']}/frame/{FRAMES}.jpg", headers=token)
    assert past.status_code == 404 and f"expected 0 … {FRAMES - 1}" in past.json()["detail"]
    assert http.get(f"/v1/clips/{clip['id']}/frame/-1.jpg", headers=token).status_code == 422


def test_clip_page_files_are_served_and_confined(guarded: LiveServer) -> None:
    page = httpx.get(f"{guarded.url}/viewer/clip")  # static: no key needed for the page itself
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert '"three/addons/": "./vendor/"' in page.text
    for name in ("clip.js", "clip.css", "vendor/loaders/GLTFLoader.js",
                 "vendor/utils/BufferGeometryUtils.js"):  # fmt: skip
        r = httpx.get(f"{guarded.url}/viewer/{name}")
        assert r.status_code == 200, name
        if name.startswith("vendor/") and NPM_THREE.is_dir():  # unmodified from three@0.170.0
            npm = NPM_THREE / "examples" / "jsm" / name.removeprefix("vendor/")
            assert hashlib.sha256(r.content).digest() == hashlib.sha256(npm.read_bytes()).digest()
    readme = (VENDOR / "README.md").read_text()
    for name in ("loaders/GLTFLoader.js", "utils/BufferGeometryUtils.js"):
        digest = hashlib.sha256((VENDOR / name).read_bytes()).hexdigest()
        assert f"`{name}` {digest}" in readme, name
    for bad in ("/viewer/clip/../../routes/clips.py", "/viewer/vendor/LICENSE.three",
                "/viewer/vendor/loaders/../../../routes/viewer.py", "/viewer/clip.py",
                "/viewer/%2e%2e/routes/clips.py"):  # fmt: skip
        assert httpx.get(f"{guarded.url}{bad}").status_code == 404, bad


# ---- the page in Chromium ------------------------------------------------------------------

GREY = """() => {
  const el = window.xnectClip.mode() === 'video' ? document.getElementById('video')
                                                  : document.getElementById('frame');
  const c = document.createElement('canvas'); c.width = 192; c.height = 144;
  const g = c.getContext('2d'); g.drawImage(el, 0, 0, c.width, c.height);
  const d = g.getImageData(0, 0, c.width, c.height).data, grey = [];
  for (let i = 0; i < d.length; i += 4)
    grey.push(0.299 * d[i] + 0.587 * d[i + 1] + 0.114 * d[i + 2]);
  return grey; }"""


def grey_of(frame: np.ndarray) -> np.ndarray:
    small = cv2.resize(frame, (192, 144), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(float).ravel()


def changed_pixels(a: bytes, b: bytes) -> int:
    x = imdecode(a).astype(int)
    y = imdecode(b).astype(int)
    return int((np.abs(x - y).max(axis=2) > 24).sum())


def at_frame(page: Any, n: int) -> tuple[bytes, np.ndarray]:
    """Move the timeline to frame n (as a user's drag does: value, then an input event); wait
    for the picture of that frame; the 3D canvas's screenshot and the picture's grey levels."""
    page.evaluate(
        "(n) => { const s = document.getElementById('seek'); s.value = String(n);"
        " s.dispatchEvent(new Event('input', { bubbles: true })); }",
        n,
    )
    page.wait_for_function(
        "(n) => window.xnectClip.frame() === n && window.xnectClip.pictureFrame() === n",
        arg=n, timeout=30_000,
    )  # fmt: skip
    page.wait_for_timeout(150)  # a few animation frames at that pose
    return page.locator("#canvas3d").screenshot(), np.array(page.evaluate(GREY), float)


@pytest.mark.parametrize(("kind", "mode"), [("webm", "video"), ("avi", "frames")])
def test_clip_page_plays_the_motion_beside_the_video(
    guarded: LiveServer, clips: dict[str, dict[str, Any]], kind: str, mode: str, tmp_path: Path
) -> None:
    assert CHROMIUM.exists(), f"{CHROMIUM} missing: apt-get install -y chromium (Debian's)"
    from playwright.sync_api import sync_playwright

    clip = clips[kind]
    frames = decoded(clip["path"])
    summary = {"floor": {"source": "estimated", "height_m": 6.1}, "people": [
        {"id": 1, "seconds": 2.9, "fs": 0.012, "jitter": 0.4, "uncertain_frames": 3},
        {"id": 4, "seconds": 1.5, "fs": 0.02, "jitter": 0.7, "uncertain_frames": 0}]}  # fmt: skip
    with sync_playwright() as pw, chromium_page(pw, 1400, 800) as (page, console):
        if kind == "webm":
            # the secrets in the URL (as a client prints it); a quality summary added to
            # the clip's status, as the worker will give one
            def with_summary(route: Any) -> None:
                response = route.fetch()
                route.fulfill(response=response, json={**response.json(), "summary": summary})

            page.route(re.compile(rf".*/v1/clips/{clip['id']}$"), with_summary)
            page.goto(f"{guarded.url}/viewer/clip?clip={clip['id']}&token={clip['token']}"
                      f"&api_key={KEY}")  # fmt: skip
        else:  # the key and the token pasted into the fields
            page.goto(f"{guarded.url}/viewer/clip?clip={clip['id']}")
            page.wait_for_function(
                "() => /HTTP 401/.test(document.getElementById('message').textContent)"
            )
            page.fill("#api-key", KEY)
            page.fill("#clip-token", clip["token"])
            page.click("#open")
        page.wait_for_function("() => window.xnectClip.ready()", timeout=60_000)
        assert page.evaluate("window.xnectClip.mode()") == mode
        search = page.evaluate("location.search")
        stored = page.evaluate(
            f"[sessionStorage.getItem('xnect.api_key'),"
            f" sessionStorage.getItem('xnect.clip_token.{clip['id']}')]"
        )
        people = page.evaluate("window.xnectClip.people()")
        listed = page.locator("#people li").all_inner_texts()
        note = page.locator("#picture-note").inner_text()
        clips_listed = page.locator("#clips li").all_inner_texts()
        quality = page.locator("#quality").is_visible()
        table = page.locator("#summary table").all_inner_texts() if quality else []

        # two frames where the same people are in the clip
        both = [p for p in people if p["first"] <= 4 and p["first"] + p["frames"] > 26]
        assert both, people
        canvas_a, grey_a = at_frame(page, 4)
        canvas_b, grey_b = at_frame(page, 26)
        page.screenshot(path=str(tmp_path / f"clip_{kind}.png"))
        # hide the person seen longest: the picture changes, the others stay
        hidden = max(both, key=lambda p: p["frames"])
        page.uncheck(f"#person-{hidden['id']}")
        page.wait_for_function(
            f"() => !window.xnectClip.people().find((p) => p.id === {hidden['id']}).visible"
        )
        page.wait_for_timeout(150)
        canvas_hidden = page.locator("#canvas3d").screenshot()
        page.check(f"#person-{hidden['id']}")
        # play: the time runs, the picture follows
        page.click("#play")
        page.wait_for_timeout(600)
        page.wait_for_function(
            "() => window.xnectClip.frame() < 26 || window.xnectClip.frame() >= 29"
        )  # from 26: to the end, or again from 0
        page.click("#play")
    keep = os.environ.get("XNECT_TEST_ARTIFACTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(tmp_path / f"clip_{kind}.png", Path(keep) / f"clip_{kind}.png")
    # (the AVI's page was first opened without the key: the worker's two 401s, and no other)
    errors = [c for c in console if c.startswith(("pageerror", "error"))]
    expected = [c for c in errors if kind == "avi" and "status of 401 (Unauthorized)" in c]
    assert errors == expected and len(expected) <= 2, console
    assert search == f"?clip={clip['id']}" and stored == [KEY, clip["token"]], (search, stored)
    assert clip["id"] in " ".join(clips_listed)
    # the GLB's people, with their materials' colours
    assert len(people) == clip["info"]["people"] == len(listed) >= 2, people
    assert all(re.fullmatch(r"#[0-9a-f]{6}", p["color"]) for p in people)
    assert len({p["color"] for p in people}) == min(len(people), 8)
    assert (note == "") == (mode == "video"), note
    if kind == "webm":  # the summary put in its place by the test
        assert quality and "uncertain frames" in table[0] and "0.012" in table[0], table
    else:  # the worker's own (tracking.quality.clip_summary): a row a person
        assert quality and "uncertain root frames" in table[0] and "fs mm" in table[0], table
    # figures in the 3D view, posed differently at the two frames
    coloured = skeleton_pixels(canvas_a), skeleton_pixels(canvas_b)
    assert min(coloured) > 300, coloured
    moved = changed_pixels(canvas_a, canvas_b)
    assert moved > 100, moved
    gone = skeleton_pixels(canvas_b) - skeleton_pixels(canvas_hidden)
    assert gone > 50 and changed_pixels(canvas_b, canvas_hidden) > 50, gone
    # the picture is the clip's frame the timeline is at (and not the other one)
    want_a, want_b = grey_of(frames[4]), grey_of(frames[26])
    for got, right, other in ((grey_a, want_a, want_b), (grey_b, want_b, want_a)):
        assert np.corrcoef(got, right)[0, 1] > 0.9
        assert np.abs(got - right).mean() < np.abs(got - other).mean()
    print(f"{kind}: coloured {coloured}, moved {moved}, hidden {gone}")
