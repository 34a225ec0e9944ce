"""Helpers of the API tests: a real `xnect serve` (uvicorn + zenoh) in a subprocess on free
loopback ports, and builders of frames and clips.

`ServerProcess` starts the worker exactly as a user does (`python -m xnect.cli serve`), waits
for `/readyz`, and can be killed (-9) and restarted on the same data folder.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from _support.net import free_port

REPO = Path(__file__).resolve().parents[2]


class ServerProcess:
    """One worker process; `url` is its HTTP base URL, `zenoh` its zenoh TCP endpoint."""

    def __init__(self, data_dir: Path, *extra: str, env: dict[str, str] | None = None) -> None:
        self.data_dir = data_dir
        self.extra = list(extra)
        self.env = env or {}
        self.port = free_port()
        self.zenoh = f"tcp/127.0.0.1:{free_port()}"
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = data_dir / "server.log"

    def command(self) -> list[str]:
        return [
            sys.executable, "-m", "xnect.cli", "serve", "--host", "127.0.0.1",
            "--port", str(self.port), "--zenoh-listen", self.zenoh,
            "--data-dir", str(self.data_dir), "--log-format", "json", *self.extra,
        ]  # fmt: skip

    def start(self, timeout: float = 120.0) -> ServerProcess:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(str(REPO / p) for p in ("service", "models", "client"))
        env.setdefault("OMP_NUM_THREADS", "2")
        env.update(self.env)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        fh = self.log.open("ab")
        self.proc = subprocess.Popen(self.command(), env=env, stdout=fh, stderr=fh, cwd=REPO)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.tail()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server not ready in {timeout} s:\n{self.tail()}")

    def tail(self, n: int = 4000) -> str:
        return self.log.read_text(errors="replace")[-n:] if self.log.exists() else ""

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)


def create_session(
    http: httpx.Client, width: int = 768, height: int = 576, **extra: Any
) -> dict[str, Any]:
    r = http.post("/v1/sessions", json={"camera": {"width": width, "height": height}, **extra})
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def video_frames(path: Path, n: int, start: int = 0) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        for i in range(start + n):
            ok, f = cap.read()
            assert ok, f"{path}: only {i} frames"
            if i >= start:
                frames.append(f)
    finally:
        cap.release()
    return frames


def jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def write_clip(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    """An MJPEG AVI of `frames` (OpenCV's built-in writer)."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path
