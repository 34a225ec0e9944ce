"""Joint rotations from joint positions, for results that carry none (per-frame sessions
without Stage III): parent-relative rotations in the skeleton's convention (camera frame; a
joint's rotation turns the rest offsets of its children, ``G_j = G_parent @ R_j``).

Each joint with children gets the rotation that points its bone at its (main) child; where a
second direction is known (the hips for the pelvis, the clavicles for the chest, the ears for
the head) it also fixes the twist, otherwise the swing is the smallest rotation from the
parent's frame. Limb twist is therefore not recovered (positions hold no twist).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xnect_client.models import SkeletonInfo

# joint: (main child, (from, to) joints of a second direction, or None)
_RULES: dict[str, tuple[str, tuple[str, str] | None]] = {
    "pelvis": ("spine", ("right_hip", "left_hip")),
    "chest": ("neck", ("right_clavicle", "left_clavicle")),
    "head": ("nose", ("right_ear", "left_ear")),
}


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions x, y, z, w (normalised here) → (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)  # fmt: skip


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 4) unit quaternions x, y, z, w with w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    for i, a in enumerate(m):  # Shepperd: divide by the largest of w, x, y, z
        k = int(np.argmax([tr[i], a[0, 0], a[1, 1], a[2, 2]]))
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q[i] = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s,
                    s / 4]  # fmt: skip
        else:
            x, y, z = (k - 1, k % 3, (k + 1) % 3)
            s = 2.0 * np.sqrt(1.0 + a[x, x] - a[y, y] - a[z, z])
            v = np.empty(4)
            v[x] = s / 4
            v[y] = (a[y, x] + a[x, y]) / s
            v[z] = (a[z, x] + a[x, z]) / s
            v[3] = (a[z, y] - a[y, z]) / s
            q[i] = v
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, 3:] < 0, -q, q)
    return q.reshape(*r.shape[:-2], 4)


def _swing(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) turning direction u onto direction v."""
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(u @ v)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        other = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
        axis = np.cross(u, other)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)  # half turn
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def _frame(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Orthonormal columns (e1 along a, e2 from b, e3 = e1 × e2), or None if degenerate."""
    na = np.linalg.norm(a)
    if na < 1e-9:
        return None
    e1 = a / na
    b = b - (b @ e1) * e1
    nb = np.linalg.norm(b)
    if nb < 1e-9:
        return None
    e2 = b / nb
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


@dataclass(frozen=True)
class RotationSolver:
    """Precomputed per skeleton: parents (J,), rest offsets (J, 3), rest positions (J, 3),
    and per joint its main child (-1: leaf) and second-direction pair (-1, -1: none)."""

    parents: np.ndarray
    rest_offsets: np.ndarray
    rest_positions: np.ndarray
    main_child: np.ndarray
    second: np.ndarray

    @classmethod
    def from_skeleton(cls, skeleton: SkeletonInfo) -> RotationSolver:
        names = skeleton.names
        index = {n: i for i, n in enumerate(names)}
        parents = skeleton.parents()
        offsets = skeleton.rest_offsets()
        rest = np.zeros_like(offsets)
        for j, p in enumerate(parents):
            rest[j] = offsets[j] + (rest[p] if p >= 0 else 0.0)
        main = np.full(len(names), -1)
        second = np.full((len(names), 2), -1)
        for j, name in enumerate(names):
            children = np.flatnonzero(parents == j)
            if len(children) == 0:
                continue
            rule = _RULES.get(name)
            if rule is not None and all(n in index for n in (rule[0], *(rule[1] or ()))):
                main[j] = index[rule[0]]
                if rule[1] is not None:
                    second[j] = [index[rule[1][0]], index[rule[1][1]]]
            else:
                main[j] = children[0]
        return cls(parents, offsets, rest, main, second)

    def rotations(self, joints: np.ndarray) -> np.ndarray:
        """joints (J, 3) metres, camera frame → (J, 4) parent-relative quaternions x, y, z, w."""
        joints = np.asarray(joints, dtype=np.float64)
        n = len(self.parents)
        if joints.shape != (n, 3):
            raise ValueError(f"joints: expected shape ({n}, 3), got {joints.shape}")
        world = np.tile(np.eye(3), (n, 1, 1))
        local = np.tile(np.eye(3), (n, 1, 1))
        for j, p in enumerate(self.parents):
            g_parent = world[p] if p >= 0 else np.eye(3)
            c = self.main_child[j]
            if c < 0:
                world[j] = g_parent
                continue
            seen = joints[c] - joints[j]
            g = None
            if self.second[j, 0] >= 0:
                a, b = self.second[j]
                observed = _frame(seen, joints[b] - joints[a])
                rest = _frame(self.rest_offsets[c], self.rest_positions[b] - self.rest_positions[a])
                if observed is not None and rest is not None:
                    g = observed @ rest.T
            if g is None:
                if np.linalg.norm(seen) < 1e-9:
                    g = g_parent
                else:
                    g = _swing(g_parent @ self.rest_offsets[c], seen) @ g_parent
            world[j] = g
            local[j] = g_parent.T @ g
        return matrix_to_quaternion(local)
