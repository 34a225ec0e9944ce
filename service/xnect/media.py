"""Reading frames from images, folders of images and video files (OpenCV)."""

from __future__ import annotations

import os

# FFmpeg's own warnings ("moov atom not found") would precede our one-line error on stderr.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"})


class InputError(ValueError):
    """An input that cannot be read; the message says which file and why."""


@dataclass(frozen=True)
class Frame:
    """One decoded frame. image: (H, W, 3) uint8 BGR; timestamp_us: capture time in µs."""

    index: int
    timestamp_us: int
    image: np.ndarray
    source: str


@dataclass(frozen=True)
class MediaInfo:
    """kind: "image", "video", "folder" (same-size images: one sequence, 30 fps) or
    "photos" (a folder of images of different sizes: each photo on its own)."""

    kind: str
    frame_count: int | None
    fps: float | None


def decode_image(data: bytes) -> np.ndarray:
    """Decode JPEG/PNG bytes to (H, W, 3) uint8 BGR; raises InputError when it cannot."""
    if not data:
        raise InputError("empty image data")
    arr = np.frombuffer(data, dtype=np.uint8)
    image = cv2.imdecode(arr, cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"cannot decode image ({len(data)} bytes): not a valid JPEG/PNG")
    return image


def preview_jpeg(image: np.ndarray, max_width: int, quality: int = 75) -> bytes:
    """(H, W, 3) uint8 BGR → JPEG bytes, scaled down (never up, aspect kept) to at most
    ``max_width`` px wide."""
    if max_width < 1:
        raise ValueError(f"max_width: expected ≥ 1, got {max_width}")
    h, w = image.shape[:2]
    if w > max_width:
        size = (max_width, max(1, round(h * max_width / w)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"cannot encode a {w}x{h} image as JPEG")
    return buf.tobytes()


def read_image(path: Path) -> np.ndarray:
    """Read an image file to (H, W, 3) uint8 BGR; raises InputError when it cannot."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    try:
        return decode_image(data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from exc


def probe(path: Path) -> MediaInfo:
    """What kind of input `path` is, and how many frames it has when known."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        files = _folder_images(path)
        return MediaInfo("folder" if _same_size(files) else "photos", len(files), None)
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return MediaInfo("image", 1, None)
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(f"{path}: not an image or a video OpenCV can decode")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        return MediaInfo("video", count if count > 0 else None, fps if fps > 0 else None)
    finally:
        cap.release()


def _same_size(files: list[Path]) -> bool:
    """Whether every readable image of ``files`` has the same width and height."""
    sizes = set()
    for f in files:
        image = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if image is not None:
            sizes.add(image.shape[:2])
        if len(sizes) > 1:
            return False
    return True


def _folder_images(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def iter_frames(path: Path) -> Iterator[Frame]:
    """Frames of an image, a folder of images (sorted by name) or a video file.

    Images get timestamp 0 (folders: index × 1/30 s); videos use the container's timestamps.
    Raises InputError for missing, unreadable, corrupt or empty inputs.
    """
    info = probe(path)
    if info.kind == "image":
        yield Frame(0, 0, read_image(path), str(path))
        return
    if info.kind in ("folder", "photos"):
        files = _folder_images(path)
        if not files:
            kinds = ", ".join(sorted(IMAGE_SUFFIXES))
            raise InputError(f"{path}: folder holds no images ({kinds})")
        for i, f in enumerate(files):
            yield Frame(i, round(i * 1e6 / 30.0), read_image(f), str(f))
        return
    yield from _iter_video(path, info.fps or 30.0)


def _iter_video(path: Path, fps: float) -> Iterator[Frame]:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(f"{path}: cannot open video")
        index = 0
        while True:
            ok, image = cap.read()
            if not ok or image is None:
                break
            pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            ts = round(pos_ms * 1000) if pos_ms > 0 or index == 0 else round(index * 1e6 / fps)
            yield Frame(index, ts, image, str(path))
            index += 1
        if index == 0:
            raise InputError(f"{path}: video has no decodable frames (corrupt or empty)")
    finally:
        cap.release()
