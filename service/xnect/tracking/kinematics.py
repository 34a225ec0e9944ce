"""Kinematic skeleton on ``xnect.skeleton``: DOF layout, anatomical limits, forward kinematics
and closed-form Jacobians, vectorised over people.

Conventions
-----------
* Camera frame: x right, y down, z forward (metres). The rest pose is ``REST_OFFSETS`` (a
  T-pose of a person facing the camera; the subject's left side at +x).
* Every joint ``j`` carries a local rotation ``R_j`` that rotates the offsets of its children;
  ``G_j = G_parent(j) @ R_j`` is its rotation in the camera frame and a child ``c`` sits at
  ``p_c = p_j + G_j @ offset_c``. The root (pelvis) rotation is ``G_0 = R_0`` and its position
  is the root translation.
* Local rotations are Euler angles in the order ``ZXY``: ``R = Rz(z) @ Rx(x) @ Ry(y)`` (scipy's
  intrinsic "ZXY", BVH channels ``Zrotation Xrotation Yrotation``). Joints use a subset of the
  three axes (a hinge knee uses x only); absent axes are fixed at zero.
* θ (P, D): root position (3, metres) + root rotation (3, radians, unlimited) + limited joint
  angles (radians). ``DOF_LAYOUT`` names each entry.
* Quaternions are x, y, z, w.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, REST_OFFSETS, Skeleton
from xnect.tracking import kernels

ROTATION_ORDER = "ZXY"
_AXIS = {"x": 0, "y": 1, "z": 2}

# Limits (radians) per joint and axis for the subject's left side and the midline; the right
# side mirrors them (the mirror x -> -x keeps Rx and negates Ry, Rz: [lo, hi] -> [-hi, -lo]).
# Signs in the camera frame of the rest pose: spine/neck/head +x bends forward; left shoulder
# +z lowers the arm, +y swings it forward; elbow +y flexes (left); hip -x flexes (leg forward),
# left hip -z abducts; knee +x flexes; ankle +x points the toes down.
_LEFT_LIMITS: dict[str, dict[str, tuple[float, float]]] = {
    "spine": {"z": (-0.5, 0.5), "x": (-0.5, 1.2), "y": (-0.6, 0.6)},
    "chest": {"z": (-0.4, 0.4), "x": (-0.4, 0.6), "y": (-0.5, 0.5)},
    "neck": {"z": (-0.6, 0.6), "x": (-0.7, 0.9), "y": (-1.0, 1.0)},
    "head": {"z": (-0.4, 0.4), "x": (-0.5, 0.5), "y": (-0.6, 0.6)},
    "left_clavicle": {"z": (-0.5, 0.25), "y": (-0.35, 0.45)},
    "left_shoulder": {"z": (-1.8, 1.8), "x": (-1.6, 1.6), "y": (-1.0, 2.4)},
    "left_elbow": {"y": (-0.05, 2.6)},
    "left_wrist": {"z": (-1.3, 1.3), "y": (-0.6, 0.6)},
    "left_hip": {"z": (-0.9, 0.4), "x": (-2.3, 0.6), "y": (-0.8, 0.8)},
    "left_knee": {"x": (-0.05, 2.6)},
    "left_ankle": {"z": (-0.4, 0.4), "x": (-0.7, 0.9)},
}


@dataclass(frozen=True)
class DofLayout:
    """The D entries of θ. kind: 0 root translation (axis x/y/z, metres), 1 rotation (radians)
    about ``axis`` of ``joint``'s local ZXY Euler triple. lower/upper: limits (-inf/inf when
    unlimited), limited: (D,) bool."""

    names: tuple[str, ...]
    joint: np.ndarray  # (D,) int
    axis: np.ndarray  # (D,) int 0 x, 1 y, 2 z
    kind: np.ndarray  # (D,) int
    lower: np.ndarray  # (D,) float
    upper: np.ndarray  # (D,) float

    def __post_init__(self) -> None:
        d = len(self.names)
        for name in ("joint", "axis", "kind", "lower", "upper"):
            shape = getattr(self, name).shape
            if shape != (d,):
                raise ValueError(f"DofLayout.{name}: expected shape ({d},), got {shape}")

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def limited(self) -> np.ndarray:
        return np.isfinite(self.lower) | np.isfinite(self.upper)

    @property
    def rotational(self) -> np.ndarray:
        return self.kind == 1

    def index(self, name: str) -> int:
        return self.names.index(name)


def _mirror_name(name: str) -> str | None:
    return "right_" + name[5:] if name.startswith("left_") else None


def build_dof_layout() -> DofLayout:
    """Root position (3) + root rotation (3) + the limited joint angles, in joint order and
    within a joint in the Euler order z, x, y."""
    limits: dict[str, dict[str, tuple[float, float]]] = {}
    for name, axes in _LEFT_LIMITS.items():
        limits[name] = axes
        mirrored = _mirror_name(name)
        if mirrored is not None:
            limits[mirrored] = {
                a: ((lo, hi) if a == "x" else (-hi, -lo)) for a, (lo, hi) in axes.items()
            }
    names: list[str] = []
    joint: list[int] = []
    axis: list[int] = []
    kind: list[int] = []
    lower: list[float] = []
    upper: list[float] = []

    def add(name: str, j: int, a: str, k: int, lo: float, hi: float) -> None:
        names.append(name)
        joint.append(j)
        axis.append(_AXIS[a])
        kind.append(k)
        lower.append(lo)
        upper.append(hi)

    for a in "xyz":
        add(f"root_t{a}", 0, a, 0, -np.inf, np.inf)
    for a in "zxy":
        add(f"root_r{a}", 0, a, 1, -np.inf, np.inf)
    for j, jname in enumerate(JOINT_NAMES):
        for a in "zxy":
            if jname in limits and a in limits[jname]:
                lo, hi = limits[jname][a]
                add(f"{jname}_r{a}", j, a, 1, lo, hi)
    return DofLayout(
        names=tuple(names),
        joint=np.array(joint),
        axis=np.array(axis),
        kind=np.array(kind),
        lower=np.array(lower),
        upper=np.array(upper),
    )


DOF_LAYOUT = build_dof_layout()
NUM_DOFS = DOF_LAYOUT.size


def _descendants(parents: tuple[int, ...]) -> np.ndarray:
    """(J, J) bool: [a, b] True when b is a strict descendant of a."""
    n = len(parents)
    m = np.zeros((n, n), bool)
    for b in range(n):
        a = parents[b]
        while a >= 0:
            m[a, b] = True
            a = parents[a]
    return m


_PARENT_ARR = np.array(PARENTS, np.int64)
_DESC = _descendants(PARENTS)
_ROT_DOFS = np.flatnonzero(DOF_LAYOUT.kind == 1)
_ROT_FLAT = DOF_LAYOUT.joint[_ROT_DOFS] * 3 + DOF_LAYOUT.axis[_ROT_DOFS]
_pairs = [(d, t) for d in _ROT_DOFS for t in np.flatnonzero(_DESC[DOF_LAYOUT.joint[d]])]


def _joint_dofs() -> np.ndarray:
    """(J, M) per joint the rotation DOFs that move it (those of its strict ancestors),
    padded with −1."""
    rows = [[int(d) for d, t in _pairs if t == j] for j in range(NUM_JOINTS)]
    out = np.full((NUM_JOINTS, max(len(r) for r in rows)), -1, np.int64)
    for j, r in enumerate(rows):
        out[j, : len(r)] = r
    return out


JOINT_DOFS = _joint_dofs()
DOF_JOINT = DOF_LAYOUT.joint.astype(np.int64)
DOF_AXIS = DOF_LAYOUT.axis.astype(np.int64)


def euler_angles(theta: np.ndarray) -> np.ndarray:
    """θ (P, D) → per-joint local Euler angles (P, J, 3) indexed [x, y, z] (radians)."""
    p = theta.shape[0]
    flat = np.zeros((p, NUM_JOINTS * 3), theta.dtype)
    flat[:, _ROT_FLAT] = theta[:, _ROT_DOFS]
    return flat.reshape(p, NUM_JOINTS, 3)


def _elementary(angle: np.ndarray, axis: int) -> np.ndarray:
    """angle (...,) → rotation matrices (..., 3, 3) about the x/y/z axis."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros((*angle.shape, 3, 3), angle.dtype)
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i] = c
    m[..., k, k] = c
    m[..., i, k] = -s
    m[..., k, i] = s
    return m


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """angles (..., 3) [x, y, z] radians → Rz @ Rx @ Ry (..., 3, 3)."""
    return (
        _elementary(angles[..., 2], 2)
        @ _elementary(angles[..., 0], 0)
        @ _elementary(angles[..., 1], 1)
    )


def matrix_to_euler(r: np.ndarray) -> np.ndarray:
    """r (..., 3, 3) → Euler angles (..., 3) [x, y, z] with r = Rz @ Rx @ Ry."""
    zxy = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_euler(ROTATION_ORDER)
    return zxy[:, [1, 2, 0]].reshape(*r.shape[:-2], 3)


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """r (..., 3, 3) rotation matrices → unit quaternions (..., 4) x, y, z, w with w ≥ 0
    (scipy's ``Rotation``, canonical form)."""
    q = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat(canonical=True)
    return np.asarray(q).reshape(*r.shape[:-2], 4)


@dataclass(frozen=True)
class Pose:
    """Forward kinematics of P people.

    positions: (P, J, 3) metres, camera frame, absolute (root at the root translation).
    local:     (P, J, 3, 3) parent-relative rotations (root: camera-relative).
    world:     (P, J, 3, 3) rotations in the camera frame.
    axes:      (P, J, 3, 3) world-frame rotation axis of each joint's Euler angle [x, y, z]
               (axes[..., a, :] is the axis for angle a), used by the Jacobian.
    """

    positions: np.ndarray
    local: np.ndarray
    world: np.ndarray
    axes: np.ndarray
    angles: np.ndarray  # (P, J, 3) the local Euler angles [x, y, z]

    def quaternions(self) -> np.ndarray:
        """(P, J, 4) parent-relative unit quaternions x, y, z, w (w ≥ 0), from the Euler
        angles in closed form: q = q_z(z) ⊗ q_x(x) ⊗ q_y(y)."""
        a = self.angles
        q = kernels.zxy_quaternions(a.reshape(-1, 3).astype(np.float64))
        return q.reshape(*a.shape[:-1], 4)


def _unit_directions(rest_offsets: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(rest_offsets, axis=-1)
    return np.divide(rest_offsets, norm[:, None], out=np.zeros_like(rest_offsets),
                     where=norm[:, None] > 0)  # fmt: skip


_REST_UNIT = _unit_directions(REST_OFFSETS)


def bone_offsets(lengths: np.ndarray, rest_offsets: np.ndarray = REST_OFFSETS) -> np.ndarray:
    """lengths (P, J) metres (bone from the parent to each joint; the root's is ignored) →
    offsets (P, J, 3) along the rest directions."""
    unit = _REST_UNIT if rest_offsets is REST_OFFSETS else _unit_directions(rest_offsets)
    return unit[None] * lengths[..., None]


def rest_lengths(rest_offsets: np.ndarray = REST_OFFSETS) -> np.ndarray:
    """(J,) bone lengths of the rest skeleton in metres."""
    return np.asarray(np.linalg.norm(rest_offsets, axis=-1))


def forward_kinematics(
    theta: np.ndarray, offsets: np.ndarray, scale: np.ndarray | None = None
) -> Pose:
    """θ (P, D), offsets (P, J, 3) metres, scale (P,) (size factor h, default 1) → Pose.

    positions = root translation + scale × (root-relative posed skeleton).
    """
    p = theta.shape[0]
    if theta.shape != (p, NUM_DOFS) or offsets.shape != (p, NUM_JOINTS, 3):
        raise ValueError(
            f"forward_kinematics: expected theta ({p}, {NUM_DOFS}) and offsets "
            f"({p}, {NUM_JOINTS}, 3), got {theta.shape} and {offsets.shape}"
        )
    # One compiled loop over people and joints (kernels.py): R = Rz(z) @ Rx(x) @ Ry(y) per
    # joint, G_child = G_parent @ R_child, p_child = p_parent + G_parent @ offset_child, and
    # the world axis of each Euler angle (z: column z of G_parent, x: G_parent Rz e_x,
    # y: G_parent Rz Rx e_y; the root's parent frame is the camera).
    angles = euler_angles(theta).astype(np.float64)
    local, world, rel, axes = kernels.forward_kinematics(
        angles, np.ascontiguousarray(offsets, np.float64), _PARENT_ARR
    )
    s = np.ones(p) if scale is None else scale
    positions = theta[:, None, 0:3] + s[:, None, None] * rel
    return Pose(positions=positions, local=local, world=world, axes=axes, angles=angles)


def clip_to_limits(theta: np.ndarray) -> np.ndarray:
    """θ (P, D) with every limited angle clipped into [lower, upper] (a copy)."""
    # np.minimum/np.maximum: np.clip with infinite bounds is far slower on small arrays.
    return np.minimum(np.maximum(theta, DOF_LAYOUT.lower), DOF_LAYOUT.upper)


def within_limits(theta: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(P,) bool: all limited angles inside their limits (± tol radians)."""
    lo = theta >= DOF_LAYOUT.lower - tol
    hi = theta <= DOF_LAYOUT.upper + tol
    return np.asarray(np.all(lo & hi, axis=-1))


def skeleton_json(skeleton: Skeleton | None = None) -> dict[str, object]:
    """The full skeleton definition (as ``xnect skeleton`` and ``GET /v1/skeleton`` serve it):
    joints with names, parents, rest offsets and Unity bones, plus the DOF layout of θ with
    limits in radians and the Euler rotation order."""
    sk = skeleton or Skeleton()
    out = sk.to_json()
    lay = DOF_LAYOUT
    out["dofs"] = [
        {
            "index": i,
            "name": n,
            "joint": JOINT_NAMES[int(lay.joint[i])],
            "type": "translation" if lay.kind[i] == 0 else "rotation",
            "axis": "xyz"[int(lay.axis[i])],
            "units": "metres" if lay.kind[i] == 0 else "radians",
            "lower": None if not np.isfinite(lay.lower[i]) else round(float(lay.lower[i]), 6),
            "upper": None if not np.isfinite(lay.upper[i]) else round(float(lay.upper[i]), 6),
        }
        for i, n in enumerate(lay.names)
    ]
    out["num_dofs"] = lay.size
    out["rotation_order"] = ROTATION_ORDER
    out["rotation_convention"] = (
        "local rotation R = Rz(z) @ Rx(x) @ Ry(y) in the parent's frame (intrinsic ZXY); "
        "a child sits at p_parent + G_parent @ R @ offset; rotations in results are "
        "parent-relative unit quaternions x, y, z, w; absent axes of a joint are fixed at 0"
    )
    out["root_dofs"] = "root position (metres, camera frame) then root rotation (radians)"
    return out
