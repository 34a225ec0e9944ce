"""BVH export of tracked people straight from the tracker's per-frame lists, one file per id.

The writer is ``xnect.export.bvh`` (from ``PersonMotion``; bone names of a rig preset, the
T-pose rest, centimetres, channels ``Zrotation Xrotation Yrotation``); this module turns the
tracker's ``TrackedPerson`` lists into that motion and keeps the frame choice:

Axes (``frame``): BVH tools (Blender, MotionBuilder) expect Y up.
- ``"world"`` (default): the floor's world frame (``GroundPlane``): Y up, the floor at Y = 0,
  Z away from the camera along the floor, X to the camera's left; the avatar stands on the
  floor (``PersonMotion`` as every writer gets it).
- ``"camera"``: the camera frame turned 180° about x: X = x (right), Y = −y (up), Z = −z
  (toward the camera); the root's position and rotation are the camera-frame ones.
With C = diag(1, −1, −1) the skeleton's offsets become C·o and a joint rotation R of the
camera frame C·R·C.

Frames run from a person's first to last appearance; frames where the person was not seen
repeat the last pose. Offsets are the person's final bone offsets (after the bone-length
averaging of the first frames).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from xnect.export.bvh import (
    INDEX_NAME,
    JOINT_CHANNELS,
    ROOT_CHANNELS,
    BvhData,
    read_bvh,
    write_bvh_folder,
)
from xnect.export.bvh import bvh_text as motion_bvh_text
from xnect.export.motion import C, PersonMotion, joint_positions, people_motions
from xnect.export.rigs import Rig
from xnect.tracking.tracker import TrackedPerson

__all__ = [
    "FRAMES", "INDEX_NAME", "JOINT_CHANNELS", "ROOT_CHANNELS", "BvhData", "Frame", "bvh_text",
    "read_bvh", "to_camera_frame", "write_bvh",
]  # fmt: skip

_C = np.diag(C)

Frame = Literal["world", "camera"]
FRAMES: tuple[Frame, ...] = ("world", "camera")


def _in_frame(motion: PersonMotion, seq: Sequence[TrackedPerson], frame: Frame) -> PersonMotion:
    """The world-frame motion of one person, or (``"camera"``) the same with the root in the
    turned camera frame; seq: the person's TrackedPerson of each of its frames (held)."""
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, got {frame!r}")
    if frame == "world":
        return motion
    rot = motion.rotations.copy()
    r0 = Rotation.from_quat(np.stack([p.rotations[0] for p in seq])).as_matrix()
    rot[:, 0] = Rotation.from_matrix(C @ r0 @ C).as_quat()
    root = np.stack([p.root_position for p in seq]).astype(np.float64) * _C
    joints = joint_positions(motion.rest_offsets, root, rot)
    return replace(motion, root_positions=root, rotations=rot, world_joints=joints)


def _held(frames: Sequence[Sequence[TrackedPerson | None]], motion: PersonMotion
          ) -> list[TrackedPerson]:  # fmt: skip
    """The person's TrackedPerson in each frame of its span, the last one where unseen."""
    out: list[TrackedPerson] = []
    for f in frames[motion.first_frame : motion.first_frame + motion.frames]:
        p = next((q for q in f if q is not None and q.id == motion.id), None)
        out.append(p if p is not None else out[-1])
    return out


def bvh_text(
    people: Sequence[TrackedPerson | None], fps: float, frame: Frame = "world", rig: Rig = "xnect"
) -> str:
    """One person's frames (None where not seen) → BVH text in ``frame`` (module doc).
    Leading/trailing None frames are dropped; inner ones repeat the previous pose."""
    frames = [[p] if p is not None else [] for p in people]
    motions = people_motions(frames, fps)
    if not motions:
        raise ValueError("bvh_text: the person has no frame")
    if len(motions) > 1:
        raise ValueError(
            f"bvh_text: expected one person's frames, got ids {[m.id for m in motions]}"
        )
    return motion_bvh_text(_in_frame(motions[0], _held(frames, motions[0]), frame), rig)


def write_bvh(
    frames: Sequence[Sequence[TrackedPerson]],
    fps: float,
    out_dir: Path | str,
    min_seconds: float = 0.0,
    frame: Frame = "world",
    rig: Rig = "xnect",
) -> dict[int, Path]:
    """Tracked people of consecutive frames → ``out_dir/person_<id>.bvh`` for each id seen
    for at least ``min_seconds`` (its frame count over fps), and ``out_dir/index.json`` (units,
    axes, rig, and per person its file, first and last frame of the input (0-based) and their
    times in seconds, so the files can be lined up: Blender's BVH import "Start Frame" =
    first_frame + 1). ``frame``: "world" (on the floor, default) or "camera" (module doc);
    ``rig``: the bone names (``xnect.export.rigs``). Returns id → path. Each file is written to
    a temporary name and renamed."""
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, got {frame!r}")
    motions = [
        _in_frame(m, _held(frames, m), frame)
        for m in people_motions(frames, fps)
        if m.frames / fps >= min_seconds
    ]
    return write_bvh_folder(motions, Path(out_dir), rig, min_seconds=min_seconds,
                            frames=len(frames), frame=frame)  # fmt: skip


def to_camera_frame(positions_cm: np.ndarray) -> np.ndarray:
    """Positions (..., 3) cm of a ``frame="camera"`` file → camera frame metres."""
    return np.asarray(positions_cm * _C / 100.0)
