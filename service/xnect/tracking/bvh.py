"""BVH (Biovision Hierarchy) export of tracked people, one file per person id.

Format: standard ``HIERARCHY`` / ``MOTION``, centimetres, every joint of ``xnect.skeleton`` a
``JOINT`` (the root ``pelvis`` with 6 channels ``Xposition Yposition Zposition Zrotation
Xrotation Yrotation``, the others 3 rotation channels ``Zrotation Xrotation Yrotation``, i.e.
R = Rz·Rx·Ry as in ``kinematics``), leaves closed by an ``End Site``.

Axes (``frame``): BVH tools (Blender, MotionBuilder) expect Y up.
- ``"world"`` (default): the floor's world frame (``GroundPlane``): Y up, the floor at Y = 0,
  Z away from the camera along the floor, X to the camera's left; the avatar stands on the
  floor. The root's rotation is its world rotation times C (below); the other joints as in
  the camera frame.
- ``"camera"``: the camera frame turned 180° about x: X = x (right), Y = −y (up), Z = −z
  (toward the camera).
With C = diag(1, −1, −1) the skeleton's offsets become C·o and a joint rotation R of the
camera frame C·R·C, whose ZXY Euler angles are (−z, x, −y).

Frames run from a person's first to last appearance; frames where the person was not seen
repeat the last pose. Offsets are the person's final bone offsets (after the bone-length
averaging of the first frames).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from xnect.files import atomic_text
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS
from xnect.tracking.kinematics import euler_angles
from xnect.tracking.tracker import TrackedPerson

_C = np.array([1.0, -1.0, -1.0])
_CHILDREN = [[c for c in range(NUM_JOINTS) if PARENTS[c] == j] for j in range(NUM_JOINTS)]
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
END_SITE_CM = 3.0


def _fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def hierarchy_text(offsets_m: np.ndarray) -> str:
    """offsets_m (J, 3) metres camera frame → the HIERARCHY section (BVH axes, cm)."""
    off = offsets_m * 100.0 * _C
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        kw = "ROOT" if PARENTS[j] < 0 else "JOINT"
        chans = ROOT_CHANNELS if PARENTS[j] < 0 else JOINT_CHANNELS
        lines.append(f"{ind}{kw} {JOINT_NAMES[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {_fmt(np.zeros(3) if PARENTS[j] < 0 else off[j])}")
        lines.append(f"{ind}  CHANNELS {len(chans)} {' '.join(chans)}")
        for c in _CHILDREN[j]:
            emit(c, depth + 1)
        if not _CHILDREN[j]:
            n = np.linalg.norm(off[j])
            end = off[j] / n * END_SITE_CM if n > 0 else np.array([0.0, END_SITE_CM, 0.0])
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET {_fmt(end)}")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    return "\n".join(lines) + "\n"


Frame = Literal["world", "camera"]
FRAMES: tuple[Frame, ...] = ("world", "camera")


def motion_rows(people: Sequence[TrackedPerson], frame: Frame = "world") -> np.ndarray:
    """Consecutive poses of one person → (N, 6 + 3(J−1)) channel values (cm, degrees) in
    skeleton order, in the given frame (module doc)."""
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, got {frame!r}")
    theta = np.stack([p.dofs for p in people])
    ang = euler_angles(theta)  # (N, J, 3) [x, y, z] radians, camera frame
    zxy = np.degrees(np.stack([-ang[..., 2], ang[..., 0], -ang[..., 1]], axis=-1))
    if frame == "camera":
        root = np.stack([p.root_position for p in people]) * 100.0 * _C
    else:
        root = np.stack([p.world_root_position for p in people]) * 100.0
        world = Rotation.from_quat(np.stack([p.world_root_rotation for p in people]))
        zxy[:, 0] = (world * Rotation.from_matrix(np.diag(_C))).as_euler("ZXY", degrees=True)
    return np.concatenate([root, zxy.reshape(len(people), -1)], axis=1)


def _depth_first() -> list[int]:
    order: list[int] = []

    def walk(j: int) -> None:
        order.append(j)
        for c in _CHILDREN[j]:
            walk(c)

    walk(0)
    return order


_ORDER = _depth_first()


def bvh_text(people: Sequence[TrackedPerson | None], fps: float, frame: Frame = "world") -> str:
    """One person's frames (None where not seen) → BVH text in ``frame`` (module doc).
    Leading/trailing None frames are dropped; inner ones repeat the previous pose."""
    if not fps > 0:
        raise ValueError(f"fps: expected > 0, got {fps}")
    idx = [i for i, p in enumerate(people) if p is not None]
    if not idx:
        raise ValueError("bvh_text: the person has no frame")
    filled: list[TrackedPerson] = []
    last: TrackedPerson | None = None
    for p in people[idx[0] : idx[-1] + 1]:
        last = p if p is not None else last
        assert last is not None
        filled.append(last)
    rows = motion_rows(filled, frame)
    # Reorder the joint channels depth-first as the hierarchy lists them.
    cols = list(range(6))
    for j in _ORDER[1:]:
        cols.extend(3 + 3 * j + k for k in range(3))
    root_rot = rows[:, 3:6]
    rows = np.concatenate([rows[:, 0:3], root_rot, rows[:, cols[6:]]], axis=1)
    body = "\n".join(_fmt(r) for r in rows)
    offsets = filled[-1].bone_offsets
    return (
        hierarchy_text(offsets)
        + f"MOTION\nFrames: {len(filled)}\nFrame Time: {1.0 / fps:.7f}\n"
        + body
        + "\n"
    )


INDEX_NAME = "index.json"


def write_bvh(
    frames: Sequence[Sequence[TrackedPerson]],
    fps: float,
    out_dir: Path | str,
    min_seconds: float = 0.0,
    frame: Frame = "world",
) -> dict[int, Path]:
    """Tracked people of consecutive frames → ``out_dir/person_<id>.bvh`` for each id seen
    for at least ``min_seconds``, and ``out_dir/index.json``: per person its file, first and
    last frame of the input (0-based) and their times in seconds, so the files can be lined
    up (e.g. Blender's BVH import "Start Frame" = first_frame + 1). ``frame``: "world" (on
    the floor, default) or "camera" (module doc). Returns id → path. Each file is written to
    a temporary name and renamed."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seen: dict[int, list[int]] = {}
    for i, f in enumerate(frames):
        for p in f:
            seen.setdefault(p.id, []).append(i)
    paths: dict[int, Path] = {}
    people = []
    for pid in sorted(seen):
        first, last = seen[pid][0], seen[pid][-1]
        if (last - first + 1) / fps < min_seconds:
            continue
        seq = [next((p for p in f if p.id == pid), None) for f in frames]
        path = out / f"person_{pid}.bvh"
        _write_text(path, bvh_text(seq, fps, frame))
        paths[pid] = path
        people.append({
            "id": pid, "file": path.name, "first_frame": first, "last_frame": last,
            "start_s": round(first / fps, 4), "end_s": round(last / fps, 4),
            "frames_seen": len(seen[pid]),
        })  # fmt: skip
    index = {"fps": fps, "frames": len(frames), "min_seconds": min_seconds, "frame": frame,
             "people": people}  # fmt: skip
    _write_text(out / INDEX_NAME, json.dumps(index, indent=1) + "\n")
    return paths


def _write_text(path: Path, text: str) -> None:
    with atomic_text(path) as fh:
        fh.write(text)


@dataclass(frozen=True)
class BvhData:
    """A parsed BVH: joints in file order, parents (-1 root), offsets (J, 3) file units,
    channels per joint, motion (N, C), frame_time (s)."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[list[str]]
    motion: np.ndarray
    frame_time: float

    def positions(self) -> np.ndarray:
        """(N, J, 3) joint positions in file units and axes by forward kinematics."""
        n = self.motion.shape[0]
        out = np.zeros((n, len(self.names), 3))
        rot = np.zeros((n, len(self.names), 3, 3))
        col = 0
        for j, chans in enumerate(self.channels):
            r = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
            pos = np.broadcast_to(self.offsets[j], (n, 3)).copy()
            for c in chans:
                v = self.motion[:, col]
                col += 1
                if c.endswith("position"):
                    pos[:, "XYZ".index(c[0])] += v
                else:
                    a = np.radians(v)
                    ca, sa = np.cos(a), np.sin(a)
                    m = np.zeros((n, 3, 3))
                    k = "XYZ".index(c[0])
                    i, q = [(1, 2), (2, 0), (0, 1)][k]
                    m[:, k, k] = 1
                    m[:, i, i] = ca
                    m[:, q, q] = ca
                    m[:, i, q] = -sa
                    m[:, q, i] = sa
                    r = r @ m
            p = self.parents[j]
            if p < 0:
                out[:, j] = pos
                rot[:, j] = r
            else:
                out[:, j] = out[:, p] + np.einsum("nab,nb->na", rot[:, p], pos)
                rot[:, j] = rot[:, p] @ r
        return out


def read_bvh(text: str) -> BvhData:
    """Parse BVH text (HIERARCHY with ROOT/JOINT/End Site, MOTION). Raises ValueError on a
    malformed file, saying where."""
    tok = text.split()
    i = 0
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []

    def expect(word: str) -> None:
        nonlocal i
        if i >= len(tok) or tok[i] != word:
            got = tok[i] if i < len(tok) else "end of file"
            raise ValueError(f"read_bvh: expected {word!r} at token {i}, got {got!r}")
        i += 1

    expect("HIERARCHY")
    end_site_depth = 0
    while i < len(tok) and tok[i] != "MOTION":
        w = tok[i]
        if w in ("ROOT", "JOINT"):
            names.append(tok[i + 1])
            parents.append(stack[-1] if stack else -1)
            i += 2
            expect("{")
            stack.append(len(names) - 1)
            expect("OFFSET")
            offsets.append([float(v) for v in tok[i : i + 3]])
            i += 3
            expect("CHANNELS")
            k = int(tok[i])
            channels.append(tok[i + 1 : i + 1 + k])
            i += 1 + k
        elif w == "End":
            i += 1
            expect("Site")
            expect("{")
            expect("OFFSET")
            i += 3
            end_site_depth += 1
            expect("}")
            end_site_depth -= 1
        elif w == "}":
            if not stack:
                raise ValueError(f"read_bvh: unbalanced '}}' at token {i}")
            stack.pop()
            i += 1
        else:
            raise ValueError(f"read_bvh: unexpected token {w!r} at {i}")
    if stack:
        raise ValueError("read_bvh: unclosed joint block before MOTION")
    expect("MOTION")
    expect("Frames:")
    n = int(tok[i])
    i += 1
    expect("Frame")
    expect("Time:")
    ft = float(tok[i])
    i += 1
    nc = sum(len(c) for c in channels)
    vals = np.array([float(v) for v in tok[i:]])
    if vals.size != n * nc:
        raise ValueError(
            f"read_bvh: expected {n} frames × {nc} channels = {n * nc} values, got {vals.size}"
        )
    return BvhData(names, parents, np.array(offsets), channels, vals.reshape(n, nc), ft)


def to_camera_frame(positions_cm: np.ndarray) -> np.ndarray:
    """Positions (..., 3) cm of a ``frame="camera"`` file → camera frame metres."""
    return np.asarray(positions_cm * _C / 100.0)
