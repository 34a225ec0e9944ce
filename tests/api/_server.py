"""Helpers of the API tests: builders of sessions, frames and clips (the real server itself
is ``_support.server.LiveServer``, shared with the client and viewer tests)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np


def create_session(
    http: httpx.Client, width: int = 768, height: int = 576, **extra: Any
) -> dict[str, Any]:
    r = http.post("/v1/sessions", json={"camera": {"width": width, "height": height}, **extra})
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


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
