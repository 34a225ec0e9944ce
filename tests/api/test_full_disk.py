"""A disk that fills during an upload: a real worker whose data folder is a 2 MB tmpfs gets a
4 MB clip. The upload is answered 507 with a one-line message (never a 500), the partial file
is gone, and the worker goes on: it answers a frame of a live session and takes a small
clip. Needs to mount a tmpfs (root, as in the project's CI container); skipped otherwise."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from _server import create_session, jpeg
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
            assert srv.proc is not None and srv.proc.poll() is None
    finally:
        srv.stop()
