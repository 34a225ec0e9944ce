"""Scenes made of real people for the pipeline tests: Human3.6M people cut out, scaled and
pasted onto plain frames."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np


def paste(canvas: np.ndarray, person: np.ndarray, x: int, y: int) -> None:
    """Paste person (h, w, 3) into canvas (H, W, 3) with its top-left corner at (x, y) px,
    cut where it leaves the canvas at the left or right."""
    h, w = person.shape[:2]
    x0, x1 = max(x, 0), min(x + w, canvas.shape[1])
    if x1 > x0:
        canvas[y : y + h, x0:x1] = person[:, x0 - x : x1 - x]


def h36m_people(shared_data: Path, height: int) -> list[np.ndarray]:
    """The first two Human3.6M people, cropped with a margin and scaled to ``height`` px."""
    ann = json.loads((shared_data / "h36m" / "annotations.json").read_text())
    crops = []
    for f in ann["frames"][:2]:
        image = cv2.imread(str(shared_data / "h36m" / f["image"]))
        xy = np.asarray(f["joints_2d"], float)
        lo, hi = xy.min(0) - 60, xy.max(0) + 60
        crop = image[int(max(lo[1], 0)) : int(hi[1]), int(max(lo[0], 0)) : int(hi[0])]
        s = height / crop.shape[0]
        crops.append(cv2.resize(crop, (round(crop.shape[1] * s), height)))
    return crops
