"""The Stage I joint set of the native networks (numpy only, no torch).

Stage I predicts heatmaps, part affinity fields (one per bone) and location maps (3 channels per
joint) for ``NATIVE_JOINTS``: a tree rooted at the pelvis. Stage II outputs the full project
skeleton (``xnect.skeleton.JOINT_NAMES``, 28 joints), as the paper allows (Section 4.2).

Location-map channels ``3j:3j+3`` hold the bone vector of joint ``j``: its 3D position minus
its parent's, in metres, camera axes (x right, y down, z forward); the root's vector is zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xnect.skeleton import JOINT_NAMES

NATIVE_JOINTS: tuple[str, ...] = (
    "pelvis", "neck", "head", "nose",
    "right_shoulder", "right_elbow", "right_wrist",
    "left_shoulder", "left_elbow", "left_wrist",
    "right_hip", "right_knee", "right_ankle",
    "left_hip", "left_knee", "left_ankle",
)  # fmt: skip
_PARENT_NAMES: dict[str, str | None] = {
    "pelvis": None, "neck": "pelvis", "head": "neck", "nose": "head",
    "right_shoulder": "neck", "right_elbow": "right_shoulder", "right_wrist": "right_elbow",
    "left_shoulder": "neck", "left_elbow": "left_shoulder", "left_wrist": "left_elbow",
    "right_hip": "pelvis", "right_knee": "right_hip", "right_ankle": "right_knee",
    "left_hip": "pelvis", "left_knee": "left_hip", "left_ankle": "left_knee",
}  # fmt: skip


@dataclass(frozen=True)
class JointTree:
    """A kinematic tree over ``names`` (J joints) with ``parents`` (-1 for the root).

    bones: (B, 2) int, (joint, parent) per bone, B = J - 1, ordered breadth-first from ``neck``
           over the undirected tree so that greedy grouping grows people out from the neck;
           PAF channels ``2b:2b+2`` hold bone ``b``'s field (unit vector joint → parent).
    flip:  (J,) int, the joint index each joint becomes under a horizontal flip.
    """

    names: tuple[str, ...] = NATIVE_JOINTS
    parents: tuple[int, ...] = tuple(
        -1 if _PARENT_NAMES[n] is None else NATIVE_JOINTS.index(str(_PARENT_NAMES[n]))
        for n in NATIVE_JOINTS
    )
    bones: np.ndarray = field(init=False)
    flip: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        j = len(self.names)
        if len(self.parents) != j or sum(p < 0 for p in self.parents) != 1:
            raise ValueError(
                f"JointTree: expected {j} parents with exactly one root (-1), got {self.parents}"
            )
        if "neck" not in self.names:
            raise ValueError(f"JointTree: a 'neck' joint is required, got {self.names}")
        object.__setattr__(self, "bones", _bones_from_neck(self.parents, self.names.index("neck")))
        object.__setattr__(self, "flip", _flip_index(self.names))

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def neck(self) -> int:
        return self.names.index("neck")

    @property
    def root(self) -> int:
        return self.parents.index(-1)

    def children(self, j: int) -> list[int]:
        return [c for c, p in enumerate(self.parents) if p == j]

    def sparse_channels(self) -> np.ndarray:
        """(J, 3J) bool: the location-map channels supervised at joint j (paper Figure 4).

        Joint j's own bone (j relative to its parent) and the bones of its children (each child
        relative to j). The root's own bone is constant zero and is left out.
        """
        j = self.num_joints
        mask = np.zeros((j, 3 * j), dtype=bool)
        for k in range(j):
            owned = [c for c in self.children(k)] + ([k] if self.parents[k] >= 0 else [])
            for c in owned:
                mask[k, 3 * c : 3 * c + 3] = True
        return mask

    def to_json(self) -> dict[str, object]:
        return {"names": list(self.names), "parents": list(self.parents)}

    @classmethod
    def from_json(cls, data: dict[str, object]) -> JointTree:
        names = data.get("names")
        parents = data.get("parents")
        if not isinstance(names, list) or not isinstance(parents, list):
            raise ValueError(f"JointTree.from_json: expected names and parents lists, got {data}")
        return cls(names=tuple(str(n) for n in names), parents=tuple(int(p) for p in parents))


def _bones_from_neck(parents: tuple[int, ...], neck: int) -> np.ndarray:
    j = len(parents)
    adj: list[list[int]] = [[] for _ in range(j)]
    for c, p in enumerate(parents):
        if p >= 0:
            adj[c].append(p)
            adj[p].append(c)
    order, seen, queue = [], {neck}, [neck]
    while queue:
        a = queue.pop(0)
        for b in adj[a]:
            if b not in seen:
                seen.add(b)
                queue.append(b)
                order.append((b, a) if parents[b] == a else (a, b))
    return np.asarray(order, dtype=np.int64).reshape(-1, 2)


def _flip_index(names: tuple[str, ...]) -> np.ndarray:
    def swap(n: str) -> str:
        if n.startswith("left_"):
            return "right_" + n[5:]
        if n.startswith("right_"):
            return "left_" + n[6:]
        return n

    return np.asarray([names.index(swap(n)) if swap(n) in names else i
                       for i, n in enumerate(names)], dtype=np.int64)  # fmt: skip


def skeleton_index(names: tuple[str, ...]) -> np.ndarray:
    """(len(names),) int: where each named joint sits in ``xnect.skeleton.JOINT_NAMES``."""
    missing = [n for n in names if n not in JOINT_NAMES]
    if missing:
        raise ValueError(f"skeleton_index: joints {missing} are not in the project skeleton")
    return np.asarray([JOINT_NAMES.index(n) for n in names], dtype=np.int64)


def bone_vectors(joints_3d: np.ndarray, parents: tuple[int, ...]) -> np.ndarray:
    """(..., J, 3) joint positions in metres → (..., J, 3) bone vectors (joint − parent).

    The root's bone vector is zero.
    """
    par = np.asarray([max(p, 0) for p in parents])
    out = joints_3d - joints_3d[..., par, :]
    root = [i for i, p in enumerate(parents) if p < 0]
    out[..., root, :] = 0.0
    return out
