"""VMC protocol bridge: xnect results to OSC over UDP, as VSeeFace, Warudo, EVMC4U (Unity) and
VMC4UE (Unreal) receive motion (default target 127.0.0.1:39539, the Marionette port).

One bundle per frame, for one chosen person (by id, or the nearest to the camera)::

    /VMC/Ext/OK       (int) loaded=1 (int) calibration state: 3 calibrated (the floor is
                      found or given), 2 calibrating (the floor is still the default: the
                      avatar is held on it meanwhile) (int) calibration mode=0 (normal)
                      (int) tracking status (1 ok, 0 lost)
    /VMC/Ext/T        (float) seconds since the bridge started
    /VMC/Ext/Root/Pos (string) "root" (float) p.x p.y p.z (float) q.x q.y q.z q.w
    /VMC/Ext/Bone/Pos (string) HumanBodyBones name (float) p.x p.y p.z (float) q.x q.y q.z q.w
    /XNect/Ext/Foot   (string) "LeftFoot" | "RightFoot" (int) 1 planted, 0 not
                      (float) contact probability (xnect's own address; VMC receivers ignore
                      what they do not know), one per foot when the server sent contacts

Bone positions and rotations are local (relative to the parent bone), as Unity's
``Transform.localPosition`` / ``localRotation`` of a humanoid whose rest pose is a T-pose with
identity local rotations (a normalised VRM avatar, facing +Z).

Frames
------
xnect results are in the camera frame: x right (in the image), y down, z forward (away from the
camera), right-handed. Rotations are parent-relative, ``R_global[j] = R_global[parent] @ R[j]``,
and rotate the rest offsets of the joint's children (``p_child = p_j + R_global[j] @
rest_offset[child]``); the rest pose is a T-pose of a person facing the camera.

Unity is left-handed, Y up, and an avatar's forward is +Z. A person facing the camera looks
along camera -z; we make that the avatar's +Z, so the avatar faces the viewer in an engine
whose camera looks at the avatar's front (the VSeeFace/EVMC4U set-up). Coordinates are mapped
by a diagonal matrix ``A`` (``p_unity = A @ p_camera``) and rotations by conjugation
(``R_unity = A @ R @ A.T``), which for a diagonal ``A`` on a quaternion (v, w) is
``(det(A) * A @ v, w)``:

- ``mirror=False`` (default, anatomical): ``A = diag(-1, -1, -1)`` (det -1: the change of
  handedness). Positions are negated and quaternions are passed through unchanged. The
  person's left arm drives the avatar's left arm; on screen the avatar looks like the camera
  image (raise your left hand, the hand on the right of the screen rises).
- ``mirror=True`` (a mirror, as VTubing apps often show): the pose is reflected left↔right
  first, so ``A = diag(1, -1, -1)``, quaternions become ``(x, -y, -z, w)`` and the left joints
  drive the right bones and vice versa (raise your left hand, the avatar raises its right one,
  on the same side of the screen as in a mirror).

Results without rotations (sessions without Stage III) get them from the joint positions
(`xnect_client.rotations.RotationSolver`: bones point at their children, limb twist unknown);
such root-relative people keep their root at the origin.

The root: ``Root/Pos`` is the avatar's floor point and ``Hips`` carries the pelvis height above
it (the skeleton's rest leg length), so root + hips = the pelvis. With ``root_translation``
the root follows the person, in one of two frames (``frame``):

- ``"world"`` (default, for results of Stage III): the floor's world frame the server found
  or was given (y up, floor at y = 0, z away from the camera, x to its left; see
  ``FloorResult``). ``B = A @ diag(-1, -1, 1)`` maps it to Unity (the floor is Unity's y = 0,
  the camera at the origin's floor point looking along -Z): root = ``B @
  world_root_position - (0, hips_height, 0)``, and the Hips rotation is the person's world
  rotation, ``B @ R_world @ A.T``, so the avatar stands upright on the floor however the
  camera is tilted.
- ``"camera"``: ``camera_position + A @ root_position - (0, hips_height, 0)``, where
  ``camera_position`` is the camera in the engine's world (default 1.2 m above the floor at
  the origin, so a person 3 m away stands at Z = -3); the Hips rotation is camera-relative.

Without root_translation the root stays at the origin.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import UDPClient

from xnect_client.models import FrameResult, PersonResult, SkeletonInfo
from xnect_client.rotations import RotationSolver, matrix_to_quaternion, quaternion_to_matrix

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 39539
CALIBRATED = 3
CALIBRATING = 2
FOOT_ADDRESS = "/XNect/Ext/Foot"
FOOT_BONES = {"left": "LeftFoot", "right": "RightFoot"}


def unity_axes(mirror: bool) -> np.ndarray:
    """(3,) diagonal of ``A`` mapping camera coordinates to Unity coordinates."""
    return np.array([1.0, -1.0, -1.0]) if mirror else np.array([-1.0, -1.0, -1.0])


def positions_to_unity(p: np.ndarray, mirror: bool = False) -> np.ndarray:
    """(..., 3) metres, camera frame -> (..., 3) metres, Unity frame (a copy)."""
    p = np.asarray(p, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"positions: expected shape (..., 3), got {p.shape}")
    return p * unity_axes(mirror)


def quaternions_to_unity(q: np.ndarray, mirror: bool = False) -> np.ndarray:
    """(..., 4) unit quaternions x, y, z, w, camera frame -> Unity frame, normalised (a copy).

    ``R_unity = A R A^T``: the vector part becomes ``det(A) * A @ v``; w is kept.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions: expected shape (..., 4) as x, y, z, w, got {q.shape}")
    a = unity_axes(mirror)
    sign = float(np.prod(a))
    out = np.concatenate([q[..., :3] * (sign * a), q[..., 3:]], axis=-1)
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError("quaternions: a zero quaternion cannot be a rotation")
    out = out / norm
    # One hemisphere (w >= 0) so receivers that interpolate do not flip.
    return np.where(out[..., 3:] < 0, -out, out)


def _mirror_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[5:]
    if name.startswith("right_"):
        return "left_" + name[6:]
    return name


@dataclass(frozen=True)
class BoneMap:
    """Which joint drives which Unity bone, for one mirroring choice.

    ``joint_index[k]`` is the joint (in result order) whose local rotation drives
    ``bone_names[k]``; ``local_positions`` (K, 3) are the bones' rest local positions in metres,
    Unity frame; ``hips_height`` is the pelvis height above the floor at rest, metres.
    """

    bone_names: tuple[str, ...]
    joint_index: np.ndarray
    local_positions: np.ndarray
    hips_height: float
    root_index: int
    mirror: bool
    solver: RotationSolver

    def __post_init__(self) -> None:
        k = len(self.bone_names)
        if self.joint_index.shape != (k,) or self.local_positions.shape != (k, 3):
            raise ValueError(
                f"BoneMap: expected joint_index ({k},) and local_positions ({k}, 3), got "
                f"{self.joint_index.shape} and {self.local_positions.shape}"
            )

    @classmethod
    def from_skeleton(cls, skeleton: SkeletonInfo, mirror: bool = False) -> BoneMap:
        names = skeleton.names
        index = {n: i for i, n in enumerate(names)}
        offsets = skeleton.rest_offsets()
        parents = skeleton.parents()
        rest_global = np.zeros_like(offsets)
        for j, p in enumerate(parents):
            rest_global[j] = offsets[j] + (rest_global[p] if p >= 0 else 0.0)
        root = int(np.flatnonzero(parents < 0)[0])
        hips_height = float(rest_global[:, 1].max() - rest_global[root, 1])
        bones: list[str] = []
        drivers: list[int] = []
        local: list[np.ndarray] = []
        for j, joint in enumerate(skeleton.joints):
            if joint.unity_bone is None:
                continue
            driver = index.get(_mirror_name(joint.name), j) if mirror else j
            bones.append(joint.unity_bone)
            drivers.append(driver)
            if j == root:
                local.append(np.array([0.0, hips_height, 0.0]))
            else:
                local.append(positions_to_unity(offsets[driver], mirror))
        return cls(
            bone_names=tuple(bones),
            joint_index=np.array(drivers, dtype=np.int64),
            local_positions=np.array(local, dtype=np.float64).reshape(-1, 3),
            hips_height=hips_height,
            root_index=root,
            mirror=mirror,
            solver=RotationSolver.from_skeleton(skeleton),
        )


@dataclass(frozen=True)
class VmcPose:
    """One person's pose in VMC terms: root (3,) + (4,), bones (K, 3) + (K, 4), Unity frame."""

    root_position: np.ndarray
    root_rotation: np.ndarray
    bone_names: tuple[str, ...]
    bone_positions: np.ndarray
    bone_rotations: np.ndarray
    feet: tuple[tuple[str, bool, float], ...] = ()
    """(bone name, planted, probability) of each foot, avatar sides (mirrored with the pose)."""

    def __post_init__(self) -> None:
        k = len(self.bone_names)
        if self.bone_positions.shape != (k, 3) or self.bone_rotations.shape != (k, 4):
            raise ValueError(
                f"VmcPose: expected bone positions ({k}, 3) and rotations ({k}, 4), got "
                f"{self.bone_positions.shape} and {self.bone_rotations.shape}"
            )


def world_axes(mirror: bool) -> np.ndarray:
    """(3,) diagonal of ``B`` mapping world (floor) coordinates to Unity coordinates."""
    return unity_axes(mirror) * np.array([-1.0, -1.0, 1.0])


def person_to_vmc(
    person: PersonResult,
    bones: BoneMap,
    camera_position: Sequence[float] = (0.0, 1.2, 0.0),
    root_translation: bool = True,
    frame: str = "world",
) -> VmcPose:
    """A result person to a `VmcPose` (Unity frame, local bone transforms), its root in the
    world frame on the floor (default; people without world fields fall back to the camera
    frame) or the camera frame (module doc). People without rotations (sessions without
    Stage III) get them from their joints (`RotationSolver`: bone directions exact, limb twist
    unknown)."""
    if frame not in ("world", "camera"):
        raise ValueError(f"frame: expected 'world' or 'camera', got {frame!r}")
    rotations = person.rotations_array()
    if rotations is None:
        rotations = bones.solver.rotations(person.joints_3d_array())
    if rotations.shape[0] <= int(bones.joint_index.max()):
        raise ValueError(
            f"person {person.id}: {rotations.shape[0]} rotations, expected one per skeleton "
            f"joint (at least {int(bones.joint_index.max()) + 1})"
        )
    local_q = quaternions_to_unity(rotations[bones.joint_index], bones.mirror)
    placed = person.root_position is not None or not person.root_relative
    world = (
        frame == "world"
        and person.world_root_position is not None
        and person.world_root_rotation is not None
    )
    if world:
        a, b = unity_axes(bones.mirror), world_axes(bones.mirror)
        r_world = quaternion_to_matrix(np.asarray(person.world_root_rotation, np.float64))
        hips = int(np.flatnonzero(bones.joint_index == bones.root_index)[0])
        local_q[hips] = matrix_to_quaternion(b[:, None] * r_world * a[None, :])
    if root_translation and world:
        pelvis_w = np.asarray(person.world_root_position, dtype=np.float64)
        root = b * pelvis_w - np.array([0.0, bones.hips_height, 0.0])
    elif root_translation and placed:
        pelvis = (
            np.asarray(person.root_position, dtype=np.float64)
            if person.root_position is not None
            else person.joints_3d_array()[bones.root_index]
        )
        root = (
            np.asarray(camera_position, dtype=np.float64)
            + positions_to_unity(pelvis, bones.mirror)
            - np.array([0.0, bones.hips_height, 0.0])
        )
    else:
        root = np.zeros(3)
    sides = {"left": "RightFoot", "right": "LeftFoot"} if bones.mirror else FOOT_BONES
    feet = tuple((sides[c.foot], c.state == "planted", c.probability)
                 for c in person.contacts or ())  # fmt: skip
    return VmcPose(
        root_position=root,
        root_rotation=np.array([0.0, 0.0, 0.0, 1.0]),
        bone_names=bones.bone_names,
        bone_positions=bones.local_positions.copy(),
        bone_rotations=local_q,
        feet=feet,
    )


@dataclass
class PersonSelector:
    """Picks one person per frame: a fixed id, or the nearest one, held while it is tracked.

    The held person is kept through gaps: while it has been unseen for at most ``hold_s``
    seconds (capture time) the selector answers None (the avatar shows "tracking lost")
    instead of jumping to someone else; after that the nearest person is taken and
    ``on_switch(new_id, old_id)`` is called.
    """

    person_id: int | None = None
    hold_s: float = 2.0
    on_switch: Callable[[int | None, int | None], None] | None = None
    _locked: int | None = field(default=None, init=False)
    _seen_us: int = field(default=0, init=False)

    def reset(self) -> None:
        self._locked = None

    def choose(self, result: FrameResult) -> PersonResult | None:
        people = list(result.people)
        if self.person_id is not None:
            return next((p for p in people if p.id == self.person_id), None)
        if self._locked is not None:
            same = next((p for p in people if p.id == self._locked), None)
            if same is not None:
                self._seen_us = result.timestamp_us
                return same
            if (result.timestamp_us - self._seen_us) * 1e-6 <= self.hold_s:
                return None
        if not people:
            return None
        nearest = min(people, key=_distance)
        old, self._locked = self._locked, nearest.id
        self._seen_us = result.timestamp_us
        if self.on_switch is not None:
            self.on_switch(nearest.id, old)
        return nearest


def _distance(person: PersonResult) -> tuple[float, float]:
    """Nearest first (camera distance of the root); without one, the highest score."""
    if person.root_position is not None:
        return float(np.linalg.norm(person.root_position)), -person.score
    return float("inf"), -person.score


def _message(address: str, *args: tuple[str | int | float, str]) -> OscMessageBuilder:
    msg = OscMessageBuilder(address=address)
    for value, kind in args:
        msg.add_arg(value, kind)
    return msg


def build_bundle(pose: VmcPose | None, t: float, calibrated: bool = True) -> OscBundle:
    """The OSC bundle of one frame (OK, T, then Root/Pos, Bone/Pos and the feet when a pose
    is given); calibrated False: the floor is still the server's default (state 2)."""
    bundle = OscBundleBuilder(IMMEDIATELY)
    tracking = 1 if pose is not None else 0
    state = CALIBRATED if calibrated else CALIBRATING
    bundle.add_content(
        _message("/VMC/Ext/OK", (1, "i"), (state, "i"), (0, "i"), (tracking, "i")).build()
    )
    bundle.add_content(_message("/VMC/Ext/T", (float(t), "f")).build())
    if pose is not None:
        bundle.add_content(_transform("/VMC/Ext/Root/Pos", "root", pose.root_position,
                                      pose.root_rotation).build())  # fmt: skip
        for name, p, q in zip(
            pose.bone_names, pose.bone_positions, pose.bone_rotations, strict=True
        ):
            bundle.add_content(_transform("/VMC/Ext/Bone/Pos", name, p, q).build())
        for name, planted, probability in pose.feet:
            foot: list[tuple[str | int | float, str]] = [
                (name, "s"), (int(planted), "i"), (float(probability), "f"),
            ]  # fmt: skip
            bundle.add_content(_message(FOOT_ADDRESS, *foot).build())
    return bundle.build()


def _transform(address: str, name: str, p: np.ndarray, q: np.ndarray) -> OscMessageBuilder:
    args: list[tuple[str | int | float, str]] = [(name, "s")]
    args += [(float(v), "f") for v in p]
    args += [(float(v), "f") for v in q]
    return _message(address, *args)


class VmcSender:
    """Sends one person of each `FrameResult` to a VMC receiver over UDP.

    >>> sender = VmcSender(skeleton)            # doctest: +SKIP
    >>> for result in session: sender.send(result)
    """

    def __init__(
        self,
        skeleton: SkeletonInfo,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        person_id: int | None = None,
        mirror: bool = False,
        camera_position: Sequence[float] = (0.0, 1.2, 0.0),
        root_translation: bool = True,
        hold_s: float = 2.0,
        on_switch: Callable[[int | None, int | None], None] | None = None,
        frame: str = "world",
    ) -> None:
        """hold_s / on_switch: see `PersonSelector` (the nearest person is held through gaps
        of up to hold_s seconds; each switch is reported). frame: "world" (the avatar on the
        floor the server found) or "camera" (see `person_to_vmc`)."""
        if not 0 < port < 65536:
            raise ValueError(f"VMC port {port}: expected 1..65535")
        self.bones = BoneMap.from_skeleton(skeleton, mirror=mirror)
        self.selector = PersonSelector(person_id, hold_s, on_switch)
        self.camera_position = tuple(float(v) for v in camera_position)
        self.root_translation = root_translation
        self.frame = frame
        self._udp = UDPClient(host, port)
        self._t0 = time.monotonic()
        self.sent = 0

    def pose_of(self, result: FrameResult) -> VmcPose | None:
        person = self.selector.choose(result)
        if person is None:
            return None
        return person_to_vmc(person, self.bones, self.camera_position, self.root_translation,
                             self.frame)  # fmt: skip

    def send(self, result: FrameResult) -> VmcPose | None:
        """Send the chosen person of `result` (or a 'tracking lost' OK); returns its pose."""
        pose = self.pose_of(result)
        calibrated = result.floor is None or result.floor.source != "default"
        self._udp.send(build_bundle(pose, time.monotonic() - self._t0, calibrated))  # one datagram
        self.sent += 1
        return pose

    def close(self) -> None:
        self._udp.close()

    def __enter__(self) -> VmcSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def parse_target(text: str) -> tuple[str, int]:
    """'HOST:PORT' (or 'HOST', or ':PORT') to (host, port); defaults 127.0.0.1:39539."""
    host, _, port = text.rpartition(":") if ":" in text else (text, "", "")
    host = host.strip("[]") or DEFAULT_HOST
    try:
        number = int(port) if port else DEFAULT_PORT
    except ValueError:
        raise ValueError(f"VMC target {text!r}: expected HOST:PORT, e.g. 127.0.0.1:39539") from None
    if not 0 < number < 65536:
        raise ValueError(f"VMC target {text!r}: port {number} outside 1..65535")
    return host, number
