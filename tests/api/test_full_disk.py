"""A disk that fills during an upload: a real worker whose data folder is a 2 MB tmpfs gets a
4 MB clip. The upload is answered 507 with a one-line message (never a 500), the partial file
is gone, and the worker goes on: it answers a frame of a live session and takes a small
clip. Then the disk is filled to within a few pages of a small clip's size, page by page: the
upload itself, the flush when the file is closed, or the clip table's write may be the one that
finds the disk full — each is a 507 (or the clip fits and is taken), never a 500; a clip
taken on that disk ends, done or failed with a reason. Needs to mount a tmpfs (root, as in
the project's CI container); skipped otherwise."""

from __future__ import annotations

import errno
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from _server import create_session, jpeg, write_clip
from _support.server import LiveServer


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    mount = tmp_path / "tiny"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a 2 MB tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)],
                          capture_output=True, text=True)  # fmt: skip
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_disk_that_fills_during_an_upload_is_a_507_and_the_worker_goes_on(
    tiny_disk: Path, tmp_path: Path
) -> None:
    srv = LiveServer(tiny_disk / "data").start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            body = np.random.default_rng(0).integers(0, 255, 4 * 1024 * 1024, np.uint8)
            r = http.post("/v1/clips", content=body.tobytes(),
                          headers={"Content-Type": "video/x-msvideo"})  # fmt: skip
            assert r.status_code == 507, r.text
            detail = r.json()["detail"]
            assert "disk is full" in detail and "\n" not in detail
            clips = tiny_disk / "data" / "clips"
            assert not any(clips.rglob("*.partial")), "the partial upload was left behind"
            assert http.get("/v1/clips").json()["clips"] == []
            session = create_session(http, 640, 480)
            frame = jpeg(np.full((480, 640, 3), 90, np.uint8))
            r = http.post(
                f"/v1/sessions/{session['id']}/frames", content=frame,
                headers={"Content-Type": "image/jpeg", "X-Session-Token": session["token"]},
            )  # fmt: skip
            assert r.status_code == 200, r.text
            clip = _small_clip(tmp_path)
            r = _upload(http, clip)
            assert r.status_code == 201, r.text
            assert srv.proc is not None and srv.proc.poll() is None
    finally:
        srv.stop()


def _small_clip(tmp_path: Path) -> bytes:
    frames = [np.full((120, 160, 3), 40 * i, np.uint8) for i in range(5)]
    return write_clip(tmp_path / "small.avi", frames).read_bytes()


def _upload(http: httpx.Client, body: bytes) -> httpx.Response:
    return http.post("/v1/clips", content=body, headers={"Content-Type": "video/x-msvideo"})


def _wait_ended(http: httpx.Client, clip_id: str, timeout: float = 60.0) -> None:
    """Until the clip's job is done or failed with a reason (a full disk may fail it; before,
    a job whose failure could not be written stayed "running" until a restart)."""
    deadline = time.monotonic() + timeout
    while (info := http.get(f"/v1/clips/{clip_id}").json())["state"] in ("queued", "running"):
        assert time.monotonic() < deadline, info
        time.sleep(0.05)
    assert info["state"] == "done" or info["reason"], info


def _fill(path: Path, leave: int) -> None:
    """Fill the file system of ``path`` (a new file there) until at most ``leave`` bytes are
    free."""
    with path.open("wb", buffering=0) as fh:
        try:
            while (free := os.statvfs(path).f_bavail * os.statvfs(path).f_frsize) > leave:
                fh.write(b"\0" * min(free - leave, 1 << 16))
        except OSError as exc:
            assert exc.errno == errno.ENOSPC


def test_a_disk_that_is_full_by_a_few_pages_gives_507s_never_a_500(
    tiny_disk: Path, tmp_path: Path
) -> None:
    srv = LiveServer(tiny_disk / "data").start()
    body = _small_clip(tmp_path)
    page = os.statvfs(tiny_disk).f_frsize
    answers = []
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            filler = tiny_disk / "filler"
            for pages in range(-2, 12):
                _fill(filler, max(len(body) + pages * page, 0))
                r = _upload(http, body)
                answers.append(r.status_code)
                assert r.status_code in (201, 507), (pages, r.status_code, r.text)
                if r.status_code == 507:
                    assert "disk is full" in r.json()["detail"], r.text
                    assert not any((tiny_disk / "data" / "clips").rglob("*.partial"))
                else:  # its job writes a result.partial until it ends: let it end first
                    _wait_ended(http, r.json()["id"])
                filler.unlink()
            assert 507 in answers, answers
            assert srv.proc is not None and srv.proc.poll() is None
            assert _upload(http, body).status_code == 201
            assert http.get("/healthz").status_code == 200
    finally:
        srv.stop()
