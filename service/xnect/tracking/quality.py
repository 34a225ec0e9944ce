"""How good a tracked clip's motion is, in the figures research systems report (WHAM, GVHMR
on EMDB/RICH) and animators see: foot sliding, jitter, frames with an uncertain root.

- **Foot sliding** (FS): how far a toe moves between consecutive frames while it is on the
  floor (within ``CONTACT_HEIGHT`` in both, or a given contact), in mm per 30 fps frame
  (the distance × fps / 30).
- **Jitter**: the joints' third difference, |p(t+1) − 3p(t) + 3p(t−1) − p(t−2)| × fps³, m/s³.

``clip_summary`` gives them per person and over the clip, with each person's span, the seconds
they were seen and the floor, as clip jobs report them (``ClipPublic.summary``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from xnect.skeleton import JOINT_NAMES
from xnect.tracking.floor import Floor
from xnect.tracking.tracker import TrackedPerson

TOES = np.array([JOINT_NAMES.index("left_toe"), JOINT_NAMES.index("right_toe")])
CONTACT_HEIGHT = 0.05  # metres: a toe this near the floor is on it


def foot_sliding(
    world: np.ndarray, frames: np.ndarray, fps: float, touch: np.ndarray | None = None
) -> np.ndarray:
    """One person's world joints (N, J, 3) at frame numbers (N,) → each toe's move (mm per
    30 fps frame) between consecutive frames where it is on the floor in both (touch (N, 2):
    given contacts; default: within ``CONTACT_HEIGHT`` of the floor)."""
    toes = world[:, TOES]  # (N, 2, 3)
    on = toes[..., 1] <= CONTACT_HEIGHT if touch is None else touch
    pairs = on[1:] & on[:-1] & (np.diff(frames) == 1)[:, None]
    moved = np.linalg.norm(np.diff(toes, axis=0), axis=-1)
    return np.asarray(moved[pairs] * 1000.0 * fps / 30.0)


def jitter(world: np.ndarray, frames: np.ndarray, fps: float) -> np.ndarray:
    """One person's world joints (N, J, 3) at frame numbers (N,) → the third difference's
    magnitude (m/s³) of every joint over every four consecutive frames."""
    if len(frames) < 4:
        return np.zeros(0)
    run = (frames[3:] - frames[:-3]) == 3
    third = world[3:] - 3 * world[2:-1] + 3 * world[1:-2] - world[:-3]
    return np.asarray(np.linalg.norm(third, axis=-1)[run].ravel() * fps**3)


def _r(x: float, nd: int) -> float | None:
    return round(float(x), nd) if math.isfinite(x) else None


def clip_summary(
    history: Sequence[Sequence[TrackedPerson]], fps: float, floor: Floor | None
) -> dict[str, Any]:
    """A clip's tracked people frame by frame → its summary (module doc): per person its id,
    first and last frame, seconds from first to last, frames seen, FS (mm, mean), jitter
    (m/s³, mean), frames with an uncertain root (``root_state`` 1); the clip's FS and jitter
    over everyone; the floor (source, camera height, pitch, roll, confidence)."""
    tracks: dict[int, list[tuple[int, TrackedPerson]]] = {}
    for i, frame in enumerate(history):
        for p in frame:
            tracks.setdefault(p.id, []).append((i, p))
    people: list[dict[str, Any]] = []
    slides, shakes = [], []
    for pid in sorted(tracks):
        seq = tracks[pid]
        frames = np.array([i for i, _ in seq])
        world = np.stack([p.world_joints for _, p in seq])
        fs, jit = foot_sliding(world, frames, fps), jitter(world, frames, fps)
        slides.append(fs)
        shakes.append(jit)
        people.append({
            "id": pid, "first_frame": int(frames[0]), "last_frame": int(frames[-1]),
            "seconds": round((frames[-1] - frames[0]) / fps, 3), "frames_seen": len(seq),
            "fs_mm": _r(fs.mean(), 1) if fs.size else None,
            "jitter_m_s3": _r(jit.mean(), 1) if jit.size else None,
            "uncertain_root_frames": int(sum(p.root_state == 1 for _, p in seq)),
        })  # fmt: skip
    fs_all = np.concatenate(slides) if slides else np.zeros(0)
    jit_all = np.concatenate(shakes) if shakes else np.zeros(0)
    out: dict[str, Any] = {
        "frames": len(history), "fps": fps, "people": people,
        "fs_mm": _r(fs_all.mean(), 1) if fs_all.size else None,
        "jitter_m_s3": _r(jit_all.mean(), 1) if jit_all.size else None,
        "floor": None,
    }  # fmt: skip
    if floor is not None:
        plane = floor.plane
        out["floor"] = {
            "source": floor.source, "camera_height_m": round(plane.camera_height, 3),
            "pitch_deg": round(math.degrees(plane.pitch), 2),
            "roll_deg": round(math.degrees(plane.roll), 2),
            "confidence": round(floor.confidence, 3),
        }  # fmt: skip
    return out
