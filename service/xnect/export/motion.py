"""The motion of each tracked person, ready for an animation file.

Axes: the floor's world frame (``GroundPlane``): metres, Y up, the floor at Y = 0, Z away from
the camera along the floor, X to the camera's left; right-handed, as glTF, Blender's glTF
importer and BVH tools want. The skeleton's own axes (``xnect.skeleton``: a person facing the
camera, x right, y down, z forward) become the rig's through C = diag(1, −1, −1): a rest
offset o is C·o (the rest person stands up, faces +Z, its left at +X: glTF's and VRM's
humanoid convention), a parent-relative rotation R is C·R·C, and the root's world rotation W
(of the skeleton's axes) is W·C.

Rest pose: the skeleton's T-pose (``REST_OFFSETS`` directions) with the person's own bone
lengths (their last frame's, after the bone-length averaging and the size from the floor).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from xnect.skeleton import NUM_JOINTS, PARENTS
from xnect.tracking.tracker import TrackedPerson

C = np.diag([1.0, -1.0, -1.0])
_J = NUM_JOINTS
_PARENT_ARR = np.array(PARENTS)


@dataclass(frozen=True)
class PersonMotion:
    """One person's motion over N consecutive frames of the input, in the rig's axes (module
    doc).

    id: the track id. first_frame: index of the first frame in the input (0-based).
    fps: frames per second of the input. rest_offsets: (J, 3) metres from each joint's parent
    in the T-pose (the root's is zero). root_positions: (N, 3) metres, the pelvis in the
    world frame. rotations: (N, J, 4) unit quaternions x, y, z, w: the root's in the world
    frame, the others relative to their parent. seen: (N,) bool, frames in which the person was
    tracked (the others hold the pose before). world_joints: (N, J, 3) metres, the joints in the
    world frame (forward kinematics of the above). contacts: (N, 2) probability in [0, 1] that
    the left / right foot is planted, or None where nobody measured it."""

    id: int
    first_frame: int
    fps: float
    rest_offsets: np.ndarray
    root_positions: np.ndarray
    rotations: np.ndarray
    seen: np.ndarray
    world_joints: np.ndarray
    contacts: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.root_positions.shape[0]
        want = {
            "rest_offsets": (_J, 3), "root_positions": (n, 3), "rotations": (n, _J, 4),
            "seen": (n,), "world_joints": (n, _J, 3),
        }  # fmt: skip
        for name, shape in want.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"PersonMotion.{name}: expected shape {shape}, got {got}")
        if self.contacts is not None and self.contacts.shape != (n, 2):
            raise ValueError(
                f"PersonMotion.contacts: expected shape ({n}, 2), got {self.contacts.shape}"
            )
        if n == 0:
            raise ValueError("PersonMotion: expected at least one frame, got none")
        if not self.fps > 0:
            raise ValueError(f"PersonMotion.fps: expected > 0, got {self.fps}")

    @property
    def frames(self) -> int:
        return int(self.root_positions.shape[0])

    @property
    def duration_s(self) -> float:
        """Seconds from the first frame to the last."""
        return (self.frames - 1) / self.fps

    @property
    def leg_length(self) -> float:
        """Hip to ankle along the rest leg (thigh + shin), metres, mean of both sides."""
        from xnect.skeleton import JOINT_NAMES

        lengths = np.linalg.norm(self.rest_offsets, axis=-1)
        legs = [lengths[JOINT_NAMES.index(f"{s}_{j}")] for s in ("left", "right")
                for j in ("knee", "ankle")]  # fmt: skip
        return float(sum(legs) / 2.0)


def rest_world_positions(rest_offsets: np.ndarray) -> np.ndarray:
    """(J, 3) → the T-pose joints (J, 3), the root at the origin (rig axes, metres)."""
    out = np.zeros((_J, 3))
    for j in range(1, _J):
        out[j] = out[PARENTS[j]] + rest_offsets[j]
    return out


def joint_positions(
    rest_offsets: np.ndarray, root_positions: np.ndarray, rotations: np.ndarray
) -> np.ndarray:
    """Forward kinematics in the rig's axes: rest_offsets (J, 3), root_positions (N, 3),
    rotations (N, J, 4) x, y, z, w (root: world; others: parent-relative) → (N, J, 3)."""
    n = root_positions.shape[0]
    local = Rotation.from_quat(rotations.reshape(-1, 4)).as_matrix().reshape(n, _J, 3, 3)
    glob = np.empty_like(local)
    pos = np.empty((n, _J, 3))
    glob[:, 0], pos[:, 0] = local[:, 0], root_positions
    for j in range(1, _J):
        p = PARENTS[j]
        glob[:, j] = glob[:, p] @ local[:, j]
        pos[:, j] = pos[:, p] + glob[:, p] @ rest_offsets[j]
    return pos


def _person_motion(seq: Sequence[TrackedPerson | None], first: int, fps: float,
                   contacts: np.ndarray | None) -> PersonMotion:  # fmt: skip
    """Frames of one id (None where unseen, first and last seen) → PersonMotion (unseen
    frames hold the pose before)."""
    filled: list[TrackedPerson] = []
    last: TrackedPerson | None = None
    for p in seq:
        last = p if p is not None else last
        assert last is not None, "the first frame of a person's span is seen"
        filled.append(last)
    n = len(filled)
    local = np.stack([p.rotations for p in filled]).astype(np.float64)  # (N, J, 4) camera axes
    mats = Rotation.from_quat(local.reshape(-1, 4)).as_matrix().reshape(n, _J, 3, 3)
    mats = C @ mats @ C
    world = Rotation.from_quat(np.stack([p.world_root_rotation for p in filled])).as_matrix()
    mats[:, 0] = world @ C
    rotations = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_quat().reshape(n, _J, 4)
    rest = filled[-1].bone_offsets @ C  # C is its own transpose
    rest[0] = 0.0
    root = np.stack([p.world_root_position for p in filled]).astype(np.float64)
    return PersonMotion(
        id=int(filled[0].id),
        first_frame=first,
        fps=float(fps),
        rest_offsets=rest,
        root_positions=root,
        rotations=rotations,
        seen=np.array([p is not None for p in seq]),
        world_joints=joint_positions(rest, root, rotations),
        contacts=contacts,
    )


def people_motions(
    frames: Sequence[Sequence[TrackedPerson]],
    fps: float,
    min_seconds: float = 0.0,
    contacts: Sequence[dict[int, np.ndarray]] | None = None,
) -> list[PersonMotion]:
    """Tracked people of consecutive frames (as the tracker returns them) → one PersonMotion
    per id seen over at least ``min_seconds`` (first to last frame), by id. contacts: per
    frame, id → (2,) contact probabilities (left, right foot), if measured."""
    if not fps > 0:
        raise ValueError(f"fps: expected > 0, got {fps}")
    spans: dict[int, list[int]] = {}
    for i, f in enumerate(frames):
        for p in f:
            spans.setdefault(p.id, []).append(i)
    out = []
    for pid in sorted(spans):
        first, last = spans[pid][0], spans[pid][-1]
        if (last - first) / fps < min_seconds:
            continue
        seq = [next((p for p in frames[i] if p.id == pid), None) for i in range(first, last + 1)]
        con = None
        if contacts is not None:
            con = np.zeros((last - first + 1, 2))
            for k, i in enumerate(range(first, last + 1)):
                c = contacts[i].get(pid)
                con[k] = c if c is not None else (con[k - 1] if k else 0.0)
        out.append(_person_motion(seq, first, fps, con))
    return out
