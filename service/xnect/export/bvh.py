"""BVH (Biovision Hierarchy) of each person's motion, on a rig preset's bone names.

Format: standard ``HIERARCHY`` / ``MOTION``; every joint of ``xnect.skeleton`` a ``JOINT`` named
by ``bone_names(rig)`` (default ``xnect``: our joint names, as files written before), the root
with 6 channels ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``, the others 3
rotation channels ``Zrotation Xrotation Yrotation`` (R = Rz·Rx·Ry, scipy's intrinsic "ZXY"),
leaves closed by an ``End Site`` 3 cm along their bone. Joint channels follow the hierarchy,
depth first.

Units and axes: centimetres and degrees (BVH has no field for units, nor comments: the
``index.json`` beside the files says ``"units": "cm"``), in the axes of ``PersonMotion``: the
floor's world frame, Y up, the floor at Y = 0. The rest pose (all channels zero) is the
person's T-pose (``PersonMotion.rest_offsets``), facing +Z.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from xnect.export.motion import PersonMotion
from xnect.export.rigs import Rig, bone_names
from xnect.files import atomic_path, atomic_text
from xnect.skeleton import NUM_JOINTS, PARENTS

BVH_RIG: Rig = "xnect"
"""The rig BVH files are written on unless one is chosen (our joint names: the files users'
pipelines already read)."""
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
END_SITE_CM = 3.0
UNITS = "cm"
INDEX_NAME = "index.json"
AXES = "Y up, the floor at Y = 0 (the floor's world frame), the rest pose facing +Z"

_CHILDREN = [[c for c in range(NUM_JOINTS) if PARENTS[c] == j] for j in range(NUM_JOINTS)]


def _depth_first() -> list[int]:
    order: list[int] = []

    def walk(j: int) -> None:
        order.append(j)
        for c in _CHILDREN[j]:
            walk(c)

    walk(0)
    return order


ORDER: tuple[int, ...] = tuple(_depth_first())
"""Joint indices in the order the hierarchy lists them (and their channels come)."""


def person_file(person_id: int) -> str:
    """The BVH file name of a person in a folder or zip: ``person_<id>.bvh``."""
    return f"person_{person_id}.bvh"


def _fmt(v: Iterable[float]) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def hierarchy_text(rest_offsets: np.ndarray, names: Sequence[str]) -> str:
    """rest_offsets (J, 3) metres in the file's axes, names (J,) → the HIERARCHY section (cm)."""
    if rest_offsets.shape != (NUM_JOINTS, 3) or len(names) != NUM_JOINTS:
        raise ValueError(
            f"hierarchy_text: expected ({NUM_JOINTS}, 3) offsets and {NUM_JOINTS} names, got "
            f"{rest_offsets.shape} and {len(names)}"
        )
    off = rest_offsets * 100.0
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        root = PARENTS[j] < 0
        chans = ROOT_CHANNELS if root else JOINT_CHANNELS
        lines.append(f"{ind}{'ROOT' if root else 'JOINT'} {names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {_fmt(np.zeros(3) if root else off[j])}")
        lines.append(f"{ind}  CHANNELS {len(chans)} {' '.join(chans)}")
        for c in _CHILDREN[j]:
            emit(c, depth + 1)
        if not _CHILDREN[j]:
            n = np.linalg.norm(off[j])
            end = off[j] / n * END_SITE_CM if n > 0 else np.array([0.0, END_SITE_CM, 0.0])
            lines.extend((f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {_fmt(end)}",
                          f"{ind}  }}"))  # fmt: skip
        lines.append(f"{ind}}}")

    emit(0, 0)
    return "\n".join(lines) + "\n"


def motion_rows(root_positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """root_positions (N, 3) metres, rotations (N, J, 4) x, y, z, w (root: in the file's
    axes; others: parent-relative) → (N, 6 + 3(J − 1)) channel values, cm and degrees, in the
    hierarchy's order. Each channel is unwrapped over time (no 360° jumps between frames)."""
    n = root_positions.shape[0]
    if rotations.shape != (n, NUM_JOINTS, 4):
        raise ValueError(
            f"motion_rows: expected rotations ({n}, {NUM_JOINTS}, 4), got {rotations.shape}"
        )
    zxy = Rotation.from_quat(rotations.reshape(-1, 4)).as_euler("ZXY", degrees=True)
    zxy = np.unwrap(zxy.reshape(n, NUM_JOINTS, 3), period=360.0, axis=0)
    return np.concatenate([root_positions * 100.0, zxy[:, list(ORDER)].reshape(n, -1)], axis=1)


def bvh_text(motion: PersonMotion, rig: Rig = BVH_RIG) -> str:
    """One person's motion → BVH text on ``rig``'s bone names (module doc)."""
    rows = motion_rows(motion.root_positions, motion.rotations)
    body = "\n".join(_fmt(r) for r in rows)
    return (
        hierarchy_text(motion.rest_offsets, bone_names(rig))
        + f"MOTION\nFrames: {motion.frames}\nFrame Time: {1.0 / motion.fps:.7f}\n{body}\n"
    )


def bvh_index(
    motions: Sequence[PersonMotion],
    rig: Rig = BVH_RIG,
    min_seconds: float = 0.0,
    frames: int | None = None,
    frame: str = "world",
) -> dict[str, Any]:
    """What ``index.json`` says of a set of BVH files: units, axes, rig, the input's fps and
    frame count (``frames``; default: up to the last person's last frame) and per person its
    file, first and last frame of the input (0-based) and their times in seconds, so the files
    can be lined up (Blender's BVH import "Start Frame" = first_frame + 1)."""
    fps = motions[0].fps if motions else 0.0
    people: list[dict[str, Any]] = []
    for m in motions:
        last = m.first_frame + m.frames - 1
        people.append({
            "id": m.id, "file": person_file(m.id), "first_frame": m.first_frame,
            "last_frame": last, "start_s": round(m.first_frame / m.fps, 4),
            "end_s": round(last / m.fps, 4), "frames_seen": int(m.seen.sum()),
        })  # fmt: skip
    if frames is None:
        frames = max((p["last_frame"] + 1 for p in people), default=0)
    return {"fps": fps, "frames": frames, "min_seconds": min_seconds, "frame": frame,
            "units": UNITS, "axes": AXES, "rig": rig, "rotation_order": "ZXY",
            "people": people}  # fmt: skip


def _index_text(index: dict[str, Any]) -> str:
    return json.dumps(index, indent=1) + "\n"


def write_bvh_file(motion: PersonMotion, path: Path, rig: Rig = BVH_RIG) -> Path:
    """One person's BVH at ``path`` (written to ``path.partial`` and renamed)."""
    with atomic_text(path) as fh:
        fh.write(bvh_text(motion, rig))
    return path


def write_bvh_folder(
    motions: Sequence[PersonMotion], out_dir: Path, rig: Rig = BVH_RIG, **index: Any
) -> dict[int, Path]:
    """``out_dir/person_<id>.bvh`` per person and ``out_dir/index.json`` (``bvh_index``; its
    keyword arguments in ``index``), each written atomically. Returns id → path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {m.id: write_bvh_file(m, out_dir / person_file(m.id), rig) for m in motions}
    with atomic_text(out_dir / INDEX_NAME) as fh:
        fh.write(_index_text(bvh_index(motions, rig, **index)))
    return paths


def bvh_zip_bytes(motions: Sequence[PersonMotion], rig: Rig = BVH_RIG, **index: Any) -> bytes:
    """A zip of ``person_<id>.bvh`` per person and ``index.json`` (``bvh_index``)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for m in motions:
            zf.writestr(person_file(m.id), bvh_text(m, rig))
        zf.writestr(INDEX_NAME, _index_text(bvh_index(motions, rig, **index)))
    return buf.getvalue()


def write_bvh_zip(
    motions: Sequence[PersonMotion], path: Path, rig: Rig = BVH_RIG, **index: Any
) -> Path:
    """``bvh_zip_bytes`` at ``path``, written atomically."""
    with atomic_path(path) as part:
        part.write_bytes(bvh_zip_bytes(motions, rig, **index))
    return path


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
                    r = r @ _axis_rotation("XYZ".index(c[0]), np.radians(v))
            p = self.parents[j]
            if p < 0:
                out[:, j], rot[:, j] = pos, r
            else:
                out[:, j] = out[:, p] + np.einsum("nab,nb->na", rot[:, p], pos)
                rot[:, j] = rot[:, p] @ r
        return out


def _axis_rotation(k: int, a: np.ndarray) -> np.ndarray:
    """(N,) radians about axis k (0 x, 1 y, 2 z) → (N, 3, 3)."""
    ca, sa = np.cos(a), np.sin(a)
    m = np.zeros((a.shape[0], 3, 3))
    i, q = [(1, 2), (2, 0), (0, 1)][k]
    m[:, k, k] = 1
    m[:, i, i] = ca
    m[:, q, q] = ca
    m[:, i, q] = -sa
    m[:, q, i] = sa
    return m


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
            for word in ("Site", "{", "OFFSET"):
                expect(word)
            i += 3
            expect("}")
        elif w == "}":
            if not stack:
                raise ValueError(f"read_bvh: unbalanced '}}' at token {i}")
            stack.pop()
            i += 1
        else:
            raise ValueError(f"read_bvh: unexpected token {w!r} at {i}")
    if stack:
        raise ValueError("read_bvh: unclosed joint block before MOTION")
    for word in ("MOTION", "Frames:"):
        expect(word)
    n = int(tok[i])
    i += 1
    for word in ("Frame", "Time:"):
        expect(word)
    ft = float(tok[i])
    i += 1
    nc = sum(len(c) for c in channels)
    vals = np.array([float(v) for v in tok[i:]])
    if vals.size != n * nc:
        raise ValueError(
            f"read_bvh: expected {n} frames × {nc} channels = {n * nc} values, got {vals.size}"
        )
    return BvhData(names, parents, np.array(offsets), channels, vals.reshape(n, nc), ft)
