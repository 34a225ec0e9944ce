"""A real `xnect serve` on 127.0.0.1 in a subprocess, restartable on the same ports."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from _support.net import free_port


class LiveServer:
    """`xnect serve` with its own data folder, HTTP port and zenoh listen endpoint."""

    def __init__(
        self, data_dir: Path, log_path: Path, extra_env: dict[str, str] | None = None
    ) -> None:
        self.port = free_port()
        self.zenoh_port = free_port()
        self.data_dir = data_dir
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.extra_env = dict(extra_env or {})

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def zenoh(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self, timeout: float = 600.0) -> None:
        env = dict(os.environ, XNECT_DATA_DIR=str(self.data_dir), XNECT_LOG_FORMAT="text",
                   OMP_NUM_THREADS="1", **self.extra_env)  # fmt: skip
        cmd = [sys.executable, "-m", "xnect.cli", "serve", "--host", "127.0.0.1",
               "--port", str(self.port), "--zenoh-listen", self.zenoh]  # fmt: skip
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        self.starts += 1
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"xnect serve exited with {self.proc.returncode}; log:\n"
                    + self.log_path.read_text()[-3000:]
                )
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        raise RuntimeError(f"xnect serve not ready in {timeout} s; log:\n"
                           + self.log_path.read_text()[-3000:])  # fmt: skip

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()


def video_frames(path: Path, count: int) -> list[np.ndarray]:
    """The first `count` frames of a video (BGR); fails when it has fewer."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while len(frames) < count:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert len(frames) == count, f"{path}: only {len(frames)} frames"
    return frames


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    """One real `xnect serve` per test module (re-exported by the conftests that use it)."""
    folder = tmp_path_factory.mktemp("server")
    srv = LiveServer(folder / "data", folder / "server.log")
    srv.start()
    yield srv
    srv.stop()
