"""A real `xnect serve` (uvicorn + zenoh) in a subprocess on free loopback ports, for every
test folder that needs one, and the frame helpers that feed it.

`LiveServer` starts the worker exactly as a user does (`python -m xnect.cli serve`), waits for
`/readyz`, and can be stopped gracefully (SIGINT), killed (-9) and restarted on the same ports
and data folder. Its log (JSON lines) is `log`, next to the data folder unless given.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from _support.net import free_port

REPO = Path(__file__).resolve().parents[2]


class LiveServer:
    """One worker process. ``url``: its HTTP base URL; ``zenoh``: its zenoh TCP endpoint;
    ``extra``: more `serve` arguments; ``env``: more environment (``XNECT_*``)."""

    def __init__(
        self,
        data_dir: Path,
        *extra: str,
        env: dict[str, str] | None = None,
        log: Path | None = None,
    ) -> None:
        self.data_dir = data_dir
        self.extra = list(extra)
        self.env = dict(env or {})
        self.port = free_port()
        self.zenoh = f"tcp/127.0.0.1:{free_port()}"
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log or data_dir.parent / f"{data_dir.name}-server.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def command(self) -> list[str]:
        return [
            sys.executable, "-m", "xnect.cli", "serve", "--host", "127.0.0.1",
            "--port", str(self.port), "--zenoh-listen", self.zenoh,
            "--data-dir", str(self.data_dir), "--log-format", "json", *self.extra,
        ]  # fmt: skip

    def start(self, timeout: float = 600.0) -> LiveServer:
        """Start and wait until ready (the first start may build the models)."""
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(str(REPO / p) for p in ("service", "models", "client"))
        env.setdefault("OMP_NUM_THREADS", "2")
        env.update(self.env)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        with self.log.open("ab") as fh:
            self.proc = subprocess.Popen(self.command(), env=env, stdout=fh, stderr=fh, cwd=REPO)
        self.starts += 1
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
        """Graceful stop (SIGINT, then SIGKILL after 30 s); the exit status."""
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)

    def restart(self) -> LiveServer:
        self.stop()
        return self.start()


def post_frame(http: httpx.Client, session: dict[str, Any], jpeg: bytes, seq: int) -> None:
    """POST one JPEG frame to a live session (timestamps 0.1 s apart by seq); asserts 200."""
    r = http.post(
        f"/v1/sessions/{session['id']}/frames", content=jpeg,
        headers={"Content-Type": "image/jpeg", "X-Session-Token": session["token"]},
        params={"seq": seq, "timestamp_us": 1000 + seq * 100_000},
    )  # fmt: skip
    assert r.status_code == 200, r.text


def video_frames(path: Path, count: int, start: int = 0) -> list[np.ndarray]:
    """Frames ``start`` … ``start + count − 1`` of a video (BGR); fails when it has fewer."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        for i in range(start + count):
            ok, f = cap.read()
            assert ok, f"{path}: only {i} frames"
            if i >= start:
                frames.append(f)
    finally:
        cap.release()
    return frames


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    """One real `xnect serve` per test module (imported by the conftests that use it; the
    API tests keep one for the whole session instead)."""
    srv = LiveServer(tmp_path_factory.mktemp("server") / "data")
    srv.start()
    yield srv
    srv.stop()
