"""Where a stream's frame changed outside the people it follows: small pure functions over a
frame's thumbnail (no models). The proposal schedule looks for new people there
(``schedule.PersonStream``): someone who walks in, or out from behind another, moves.

A thumbnail is the frame in grey, area-averaged to a long side of ``THUMB_SIDE`` px (an 8 × 8
average on a 1280 × 720 frame, so sensor and compression noise average out; a person 60 px
tall is still 7 thumbnail pixels tall).
"""

from __future__ import annotations

import cv2
import numpy as np

THUMB_SIDE = 160  # px, the thumbnail's long side
MOTION_LEVEL = 12  # grey levels (of 255) a thumbnail pixel must change by to count as moving
REGION_MARGIN = 0.15  # a followed region, grown by this share of its side, explains motion
MIN_PIXELS = 3  # thumbnail pixels a moving blob needs to be a place worth a look
# The camera moved when motion is everywhere: in this share of a 4 × 4 grid's cells (2 moving
# pixels or more), or in this many blobs, one of them at least this many thumbnail pixels. A
# panned and zoomed person: 19 % of the cells at the 10th percentile, 4–18 blobs, the
# largest 40 px or more in 90 % of its frames (85 % of them pass); vtest.avi's still camera:
# 12.5 % at the 90th, 0–1 blobs. 16 walkers, most not found yet: 4–8 blobs in 14 % of the
# frames, but small ones, the edges of people walking (the largest 43 px at the 95th).
CAMERA_CELLS, CAMERA_SHARE, CAMERA_BLOBS, CAMERA_BLOB_PIXELS = 4, 0.4, 4, 60


def thumbnail(frame_bgr: np.ndarray) -> np.ndarray:
    """(h, w) uint8 grey thumbnail of a BGR uint8 (H, W, 3) frame, long side ``THUMB_SIDE``
    (frames smaller than that keep their size)."""
    h, w = frame_bgr.shape[:2]
    scale = min(1.0, THUMB_SIDE / max(h, w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    grey = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY)
    return np.asarray(cv2.resize(grey, size, interpolation=cv2.INTER_AREA))


def unexplained_motion(
    previous: np.ndarray,
    current: np.ndarray,
    regions: np.ndarray | None,
    frame_size: tuple[int, int],
) -> np.ndarray:
    """(h, w) bool: thumbnail pixels that changed by ``MOTION_LEVEL`` or more between two
    thumbnails of the same size, outside every followed region (regions (Q, ≥ 3): centre x,
    centre y, side in frame px, as ``FramePoses.regions``; each grown by ``REGION_MARGIN``).
    frame_size: the frame's (width, height) px."""
    if previous.shape != current.shape:
        return np.zeros(current.shape, bool)
    moving = cv2.absdiff(previous, current) >= MOTION_LEVEL
    if regions is None or len(regions) == 0 or not moving.any():
        return np.asarray(moving, bool)
    h, w = current.shape
    sx, sy = w / frame_size[0], h / frame_size[1]
    r = np.asarray(regions, np.float64)
    half = r[:, 2] * (0.5 + REGION_MARGIN)
    x0 = np.floor((r[:, 0] - half) * sx).clip(0, w).astype(np.int64)
    x1 = np.ceil((r[:, 0] + half) * sx).clip(0, w).astype(np.int64)
    y0 = np.floor((r[:, 1] - half) * sy).clip(0, h).astype(np.int64)
    y1 = np.ceil((r[:, 1] + half) * sy).clip(0, h).astype(np.int64)
    for a, b, c, d in zip(x0, x1, y0, y1, strict=True):
        moving[c:d, a:b] = False
    return np.asarray(moving, bool)


def blobs(motion: np.ndarray) -> np.ndarray:
    """(B, 5) int stats (``cv2.CC_STAT_*`` order: left, top, width, height, area; thumbnail
    px) of the 8-connected moving blobs of a thumbnail's motion mask (h, w) bool, any size."""
    if not motion.any():
        return np.zeros((0, 5), np.int64)
    count, _, stats, _ = cv2.connectedComponentsWithStats(motion.astype(np.uint8), connectivity=8)
    return np.asarray(stats[1:count], np.int64)


def moving_places(
    found: np.ndarray, mask_shape: tuple[int, int], frame_size: tuple[int, int]
) -> np.ndarray:
    """(K, 3) places (centre x, centre y, side; frame px) of the moving blobs (``blobs``:
    found, (B, 5), of a mask of mask_shape (h, w)) with at least ``MIN_PIXELS`` pixels,
    largest first; side: the blob's longer box side."""
    big = found[found[:, cv2.CC_STAT_AREA] >= MIN_PIXELS]
    if len(big) == 0:
        return np.zeros((0, 3))
    big = big[np.argsort(-big[:, cv2.CC_STAT_AREA], kind="stable")]
    h, w = mask_shape
    sx, sy = frame_size[0] / w, frame_size[1] / h
    x, y = big[:, cv2.CC_STAT_LEFT], big[:, cv2.CC_STAT_TOP]
    bw, bh = big[:, cv2.CC_STAT_WIDTH], big[:, cv2.CC_STAT_HEIGHT]
    centre_x, centre_y = (x + bw / 2) * sx, (y + bh / 2) * sy
    side = np.maximum(bw * sx, bh * sy)
    return np.stack([centre_x, centre_y, side], axis=1).astype(np.float64)


def camera_moved(motion: np.ndarray, found: np.ndarray) -> bool:
    """Whether a motion mask (h, w) bool and its blobs (``blobs``, (B, 5)) look like a camera
    that moves (motion all over the frame) rather than people who do (``CAMERA_SHARE``, or
    ``CAMERA_BLOBS`` places with one of ``CAMERA_BLOB_PIXELS``)."""
    area = found[:, cv2.CC_STAT_AREA]
    if (area >= MIN_PIXELS).sum() >= CAMERA_BLOBS and area.max() >= CAMERA_BLOB_PIXELS:
        return True
    h, w = motion.shape
    ys = np.linspace(0, h, CAMERA_CELLS + 1).astype(np.int64)
    xs = np.linspace(0, w, CAMERA_CELLS + 1).astype(np.int64)
    cells = np.add.reduceat(
        np.add.reduceat(motion.astype(np.int64), ys[:-1], axis=0), xs[:-1], axis=1
    )
    return bool((cells >= 2).mean() >= CAMERA_SHARE)
