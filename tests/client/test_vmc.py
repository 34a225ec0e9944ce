"""VMC bridge: the camera→Unity conversion checked by forward kinematics on a Unity humanoid,
and real OSC bundles received by a python-osc server on 127.0.0.1."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_server import BlockingOSCUDPServer
from unity_fk import BONE_JOINT, UNITY_PARENT, quat_matrix, unity_fk
from xnect.skeleton import NUM_JOINTS, REST_OFFSETS
from xnect.tracking.kinematics import DOF_LAYOUT, NUM_DOFS, forward_kinematics, skeleton_json
from xnect_client.models import FrameResult, PersonResult, SkeletonInfo
from xnect_client.vmc import (
    BoneMap,
    VmcSender,
    parse_target,
    person_to_vmc,
    positions_to_unity,
    quaternions_to_unity,
    world_axes,
)

CAMERA_POSITION = (0.0, 1.2, 0.0)


def driver(joint: str, mirror: bool) -> str:
    """The joint that drives a bone named after ``joint`` (its other side when mirrored)."""
    if mirror and joint.startswith(("left_", "right_")):
        side, rest = joint.split("_", 1)
        return ("right_" if side == "left" else "left_") + rest
    return joint


@pytest.fixture(scope="module")
def skeleton() -> SkeletonInfo:
    return SkeletonInfo.model_validate(skeleton_json())


def make_person(theta: np.ndarray, pid: int = 1) -> PersonResult:
    pose = forward_kinematics(theta[None], REST_OFFSETS[None].copy())
    return PersonResult(
        id=pid,
        score=0.9,
        joints_2d=np.zeros((NUM_JOINTS, 2)).tolist(),
        confidence=np.ones(NUM_JOINTS).tolist(),
        joints_3d=pose.positions[0].tolist(),
        root_relative=False,
        rotations=pose.quaternions()[0].tolist(),
        root_position=theta[:3].tolist(),
    )


def pose_theta(**angles: float) -> np.ndarray:
    """θ with the root 3 m in front of the camera, 0.2 m below it, and named DOFs set."""
    theta = np.zeros(NUM_DOFS)
    theta[:3] = [0.1, 0.2, 3.0]
    for name, value in angles.items():
        theta[DOF_LAYOUT.index(name)] = value
    return theta


POSES = {
    "t_pose": {},
    "left_arm_forward": {"left_shoulder_ry": 1.2},
    "arms_down_knee_bent": {"left_shoulder_rz": 1.3, "right_shoulder_rz": -1.3,
                            "left_knee_rx": 1.0, "right_hip_rx": -0.8},
    "turned_and_leaning": {"root_ry": 0.7, "root_rx": 0.2, "spine_rx": 0.4, "neck_ry": 0.3,
                           "left_elbow_ry": 1.1, "right_ankle_rx": 0.3},
    "facing_away": {"root_ry": np.pi},
}  # fmt: skip


@pytest.mark.parametrize("rotations", ["sent", "from_joints"])
@pytest.mark.parametrize("mirror", [False, True])
@pytest.mark.parametrize("name", sorted(POSES))
def test_unity_fk_reproduces_the_person(
    skeleton: SkeletonInfo, name: str, mirror: bool, rotations: str
) -> None:
    """Driving a Unity T-pose humanoid with the sent local transforms puts every bone where the
    person's joint is, in Unity coordinates (mirrored: the other side's joint, reflected) —
    with the result's rotations, and with rotations solved from the joints when it has none."""
    person = make_person(pose_theta(**POSES[name]))
    if rotations == "from_joints":
        person.rotations = None
    bones = BoneMap.from_skeleton(skeleton, mirror=mirror)
    vmc = person_to_vmc(person, bones, camera_position=CAMERA_POSITION)
    assert np.allclose(np.linalg.norm(vmc.bone_rotations, axis=1), 1.0, atol=1e-9)
    sent = dict(zip(vmc.bone_names, zip(vmc.bone_positions, vmc.bone_rotations, strict=True),
                    strict=True))  # fmt: skip
    assert set(sent) == set(UNITY_PARENT)
    world = unity_fk(vmc.root_position, vmc.root_rotation, sent)
    joints = person.joints_3d_array()
    names = skeleton.names
    for bone, joint in BONE_JOINT.items():
        source = driver(joint, mirror)
        expected = np.array(CAMERA_POSITION) + positions_to_unity(
            joints[names.index(source)], mirror
        )
        assert np.allclose(world[bone], expected, atol=1e-6), (bone, world[bone], expected)


@pytest.mark.parametrize("mirror", [False, True])
@pytest.mark.parametrize("name", ["t_pose", "turned_and_leaning"])
def test_world_frame_puts_the_avatar_upright_on_the_floor(
    skeleton: SkeletonInfo, name: str, mirror: bool
) -> None:
    """A person standing on the floor seen by a camera 3 m up, pitched down 25°: in the
    world frame (default) every Unity bone is at B @ the person's world joint, the avatar is
    upright (Head straight above Hips for the T-pose) and its feet are on Unity's floor; the
    camera frame keeps the camera's tilt."""
    from scipy.spatial.transform import Rotation
    from xnect.tracking.camera import GroundPlane

    ground = GroundPlane(3.0, np.radians(25.0))
    rot = ground.world_rotation
    theta = pose_theta(**{k: v for k, v in POSES[name].items() if not k.startswith("root")})
    body = Rotation.from_euler(
        "ZXY",
        [
            POSES[name].get("root_rz", 0.0),
            POSES[name].get("root_rx", 0.0),
            POSES[name].get("root_ry", 0.0),
        ],
    ).as_matrix()
    r_cam = rot.T @ np.diag([-1.0, -1.0, 1.0]) @ body  # upright in the world, then the pose
    order = [DOF_LAYOUT.index(n) for n in ("root_rz", "root_rx", "root_ry")]
    theta[order] = Rotation.from_matrix(r_cam).as_euler("ZXY")
    theta[:3] = (np.array([0.5, 0.0, 4.0]) - ground.camera_position) @ rot
    pose = forward_kinematics(theta[None], REST_OFFSETS[None].copy())
    lowest = ground.height_above(pose.positions[0]).min()
    theta[:3] -= lowest * ground.up  # feet on the floor
    person = make_person(theta)
    world_joints = ground.to_world(person.joints_3d_array())
    person.world_joints_3d = world_joints.tolist()
    person.world_root_position = world_joints[0].tolist()
    person.world_root_rotation = Rotation.from_matrix(rot @ r_cam).as_quat().tolist()
    bones = BoneMap.from_skeleton(skeleton, mirror=mirror)
    vmc = person_to_vmc(person, bones)
    sent = dict(zip(vmc.bone_names, zip(vmc.bone_positions, vmc.bone_rotations, strict=True),
                    strict=True))  # fmt: skip
    unity = unity_fk(vmc.root_position, vmc.root_rotation, sent)
    names = skeleton.names
    for bone, joint in BONE_JOINT.items():
        source = driver(joint, mirror)
        expected = world_axes(mirror) * world_joints[names.index(source)]
        assert np.allclose(unity[bone], expected, atol=1e-6), (bone, unity[bone], expected)
    feet = min(unity[b][1] for b in ("LeftFoot", "RightFoot", "LeftToes", "RightToes"))
    assert feet == pytest.approx(0.0, abs=0.1)
    if name == "t_pose":
        up = unity["Head"] - unity["Hips"]
        assert np.degrees(np.arccos(up[1] / np.linalg.norm(up))) < 1.0
        tilted = person_to_vmc(person, bones, frame="camera")
        cam_up = unity_fk(
            tilted.root_position,
            tilted.root_rotation,
            dict(
                zip(
                    tilted.bone_names,
                    zip(tilted.bone_positions, tilted.bone_rotations, strict=True),
                    strict=True,
                )
            ),
        )
        d = cam_up["Head"] - cam_up["Hips"]
        assert np.degrees(np.arccos(d[1] / np.linalg.norm(d))) == pytest.approx(25.0, abs=1.0)


def test_t_pose_is_identity_and_faces_the_camera(skeleton: SkeletonInfo) -> None:
    """The rest T-pose facing the camera: identity local rotations; the avatar faces +Z (the
    camera at the origin, the person at -Z), its left hand at -X and its head up."""
    person = make_person(pose_theta())
    vmc = person_to_vmc(person, BoneMap.from_skeleton(skeleton), camera_position=CAMERA_POSITION)
    assert np.allclose(vmc.bone_rotations, [0, 0, 0, 1], atol=1e-9)
    sent = dict(zip(vmc.bone_names, zip(vmc.bone_positions, vmc.bone_rotations, strict=True),
                    strict=True))  # fmt: skip
    world = unity_fk(vmc.root_position, vmc.root_rotation, sent)
    assert world["LeftHand"][0] < world["Hips"][0] - 0.5  # avatar's left is -X when facing +Z
    assert world["Head"][1] > world["Hips"][1] + 0.5
    assert world["Hips"][2] == pytest.approx(-3.0)  # 3 m in front of the camera
    assert world["LeftToes"][2] > world["LeftFoot"][2]  # toes point forward, +Z
    assert vmc.root_position[1] == pytest.approx(1.2 - 0.2 - 0.89, abs=1e-6)  # floor under feet


def test_known_rotations_in_unity_frame(skeleton: SkeletonInfo) -> None:
    """The avatar's forward (+Z turned by Hips) is where the person's nose points; a rotation
    about camera y is one about Unity Y by the same quaternion (y and handedness both flip)."""
    bones = BoneMap.from_skeleton(skeleton)
    names = skeleton.names
    for ry in (0.5, -0.9, 2.0):
        person = make_person(pose_theta(root_ry=ry))
        vmc = person_to_vmc(person, bones)
        forward = quat_matrix(vmc.bone_rotations[vmc.bone_names.index("Hips")]) @ [0, 0, 1.0]
        j = person.joints_3d_array()
        nose = positions_to_unity(j[names.index("nose")] - j[names.index("head")])
        nose[1] = 0.0  # horizontal part: the rest nose points straight at the camera
        assert np.allclose(forward, nose / np.linalg.norm(nose), atol=1e-9)
    q = np.array([0.0, np.sin(0.25), 0.0, np.cos(0.25)])
    assert np.allclose(quaternions_to_unity(q), q)
    assert np.allclose(quaternions_to_unity(q, mirror=True), [0, -np.sin(0.25), 0, np.cos(0.25)])
    # Quaternions come back in the w >= 0 hemisphere, normalised.
    assert np.allclose(quaternions_to_unity(np.array([0.0, 0.0, 0.0, -2.0])), [0, 0, 0, 1])
    with pytest.raises(ValueError, match="zero quaternion"):
        quaternions_to_unity(np.zeros(4))


@dataclass
class Received:
    bundles: int = 0
    datagrams: int = 0
    messages: list[tuple[str, tuple[Any, ...]]] = field(default_factory=list)
    event: threading.Event = field(default_factory=threading.Event)


class RecordingDispatcher(Dispatcher):
    """A python-osc dispatcher that also counts which datagrams were bundles."""

    def __init__(self, received: Received, expected: int) -> None:
        super().__init__()
        self.received = received
        self.expected = expected
        self.set_default_handler(self._record)

    def _record(self, address: str, *args: Any) -> None:
        self.received.messages.append((address, args))

    def call_handlers_for_packet(self, data: bytes, client_address: tuple[str, int]) -> list:  # type: ignore[type-arg]
        if OscBundle.dgram_is_bundle(data):
            self.received.bundles += 1
        out = super().call_handlers_for_packet(data, client_address)
        self.received.datagrams += 1
        if self.received.datagrams >= self.expected:
            self.received.event.set()
        return out


@pytest.fixture
def osc_server() -> Iterator[tuple[int, Received]]:
    received = Received()
    server = BlockingOSCUDPServer(("127.0.0.1", 0), RecordingDispatcher(received, expected=3))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1], received
    server.shutdown()
    server.server_close()


def test_bundles_arrive_at_a_real_osc_server(
    skeleton: SkeletonInfo, osc_server: tuple[int, Received]
) -> None:
    port, received = osc_server
    tpose = make_person(pose_theta(), pid=7)
    near = make_person(pose_theta(left_shoulder_ry=1.2), pid=3)
    near.root_position = [0.0, 0.2, 1.5]  # nearer than person 7
    frames = [
        FrameResult(frame=0, timestamp_us=0, width=640, height=480, people=[tpose]),
        FrameResult(frame=1, timestamp_us=33_000, width=640, height=480, people=[tpose, near]),
        FrameResult(frame=2, timestamp_us=66_000, width=640, height=480, people=[]),
    ]
    with VmcSender(skeleton, "127.0.0.1", port) as sender:
        for f in frames:
            sender.send(f)
    assert received.event.wait(5.0), f"only {received.datagrams} datagrams arrived"
    assert received.bundles == 3 == received.datagrams
    msgs = received.messages
    oks = [a for addr, a in msgs if addr == "/VMC/Ext/OK"]
    assert oks == [(1, 3, 0, 1), (1, 3, 0, 1), (1, 3, 0, 0)]  # tracking lost in frame 2
    times = [a for addr, a in msgs if addr == "/VMC/Ext/T"]
    assert len(times) == 3 and all(isinstance(t[0], float) for t in times)
    assert times[0][0] <= times[1][0] <= times[2][0]
    roots = [a for addr, a in msgs if addr == "/VMC/Ext/Root/Pos"]
    assert len(roots) == 2 and all(r[0] == "root" and len(r) == 8 for r in roots)
    bones = [a for addr, a in msgs if addr == "/VMC/Ext/Bone/Pos"]
    assert len(bones) == 2 * len(UNITY_PARENT)
    for args in bones:
        assert len(args) == 8 and isinstance(args[0], str)
        assert all(isinstance(v, float) for v in args[1:])
        assert np.linalg.norm(args[4:8]) == pytest.approx(1.0, abs=1e-5)
    first = {a[0]: a for a in bones[: len(UNITY_PARENT)]}
    assert set(first) == set(UNITY_PARENT)
    # Frame 0: the T-pose arrives as identity rotations.
    for args in first.values():
        assert np.allclose(args[4:8], [0, 0, 0, 1], atol=1e-6)
    # Frame 1: the sender keeps the person it locked onto (7) although 3 came nearer.
    second = {a[0]: a for a in bones[len(UNITY_PARENT) :]}
    assert np.allclose(second["LeftUpperArm"][4:8], [0, 0, 0, 1], atol=1e-6)


def test_feet_and_the_floor_state_reach_a_real_osc_server(
    skeleton: SkeletonInfo, osc_server: tuple[int, Received]
) -> None:
    """Each foot's contact goes as /XNect/Ext/Foot (avatar sides, mirrored with the pose), and
    /VMC/Ext/OK says 2 (calibrating) while the server's floor is still the default, 3 once
    it is found."""
    from xnect_client.models import FloorResult, FootContact

    port, received = osc_server
    person = make_person(pose_theta(), pid=1)
    person.contacts = [FootContact(foot="left", state="planted", probability=0.9),
                       FootContact(foot="right", state="swing", probability=0.2)]  # fmt: skip
    floor = {"normal": [0.0, -1.0, 0.0], "height_m": 1.5, "pitch_deg": 0.0, "roll_deg": 0.0,
             "confidence": 0.0, "camera_position": [0.0, 1.5, 0.0],
             "camera_rotation": [0.0, 0.0, 1.0, 0.0]}  # fmt: skip
    frames = [
        FrameResult(
            frame=i,
            timestamp_us=i * 33_000,
            width=640,
            height=480,
            people=[person],
            floor=FloorResult(**floor, source=source),
        )
        for i, source in enumerate(["default", "estimated"])
    ]
    with VmcSender(skeleton, "127.0.0.1", port) as sender:
        for f in frames:
            sender.send(f)
    with VmcSender(skeleton, "127.0.0.1", port, mirror=True) as sender:
        sender.send(frames[1])
    assert received.event.wait(5.0), f"only {received.datagrams} datagrams arrived"
    msgs = received.messages
    assert [a[1] for addr, a in msgs if addr == "/VMC/Ext/OK"] == [2, 3, 3]
    feet = [a for addr, a in msgs if addr == "/XNect/Ext/Foot"]
    assert [(f[0], f[1]) for f in feet] == [("LeftFoot", 1), ("RightFoot", 0)] * 2 + [
        ("RightFoot", 1), ("LeftFoot", 0)]  # fmt: skip
    assert feet[0][2] == pytest.approx(0.9) and feet[1][2] == pytest.approx(0.2)


def test_nearest_person_is_chosen_and_ids_are_honoured(skeleton: SkeletonInfo) -> None:
    far = make_person(pose_theta(), pid=7)
    near = make_person(pose_theta(left_shoulder_ry=1.2), pid=3)
    near.root_position = [0.0, 0.2, 1.5]
    frame = FrameResult(frame=0, timestamp_us=0, width=640, height=480, people=[far, near])
    with (
        VmcSender(skeleton, "127.0.0.1", 9) as nearest,
        VmcSender(skeleton, "127.0.0.1", 9, person_id=7) as by_id,
    ):
        q_near = nearest.pose_of(frame)
        q_id = by_id.pose_of(frame)
    assert q_near is not None and q_id is not None
    arm = q_near.bone_names.index("LeftUpperArm")
    expected = quaternions_to_unity(
        np.asarray(near.rotations)[skeleton.names.index("left_shoulder")]
    )
    assert np.allclose(q_near.bone_rotations[arm], expected)
    assert np.allclose(q_id.bone_rotations[arm], [0, 0, 0, 1])


@pytest.mark.parametrize(
    ("text", "expected"),
    [("127.0.0.1:39539", ("127.0.0.1", 39539)), ("10.0.0.5", ("10.0.0.5", 39539)),
     (":40000", ("127.0.0.1", 40000)), ("[::1]:39540", ("::1", 39540))],
)  # fmt: skip
def test_parse_target(text: str, expected: tuple[str, int]) -> None:
    assert parse_target(text) == expected


@pytest.mark.parametrize("text", ["host:port", "host:70000"])
def test_parse_target_rejects(text: str) -> None:
    with pytest.raises(ValueError, match="VMC target"):
        parse_target(text)


def test_the_followed_person_is_held_through_gaps_and_switches_are_reported() -> None:
    """Person 1 (nearest) is followed; it vanishes for 1 s (None: tracking lost, no jump to
    person 4), then for 3 s: after the 2 s hold the selector switches to person 4, once, and
    says so."""
    from xnect_client.vmc import PersonSelector

    one = make_person(pose_theta(), pid=1)
    one.root_position = [0.0, 0.0, 2.0]
    four = make_person(pose_theta(), pid=4)
    four.root_position = [3.0, 0.0, 9.0]
    switches: list[tuple[int | None, int | None]] = []
    sel = PersonSelector(hold_s=2.0, on_switch=lambda new, old: switches.append((new, old)))

    def frame(t_s: float, people: list[Any]) -> FrameResult:
        return FrameResult(frame=0, timestamp_us=round(t_s * 1e6), width=640, height=480,
                           people=people)  # fmt: skip

    chosen = [sel.choose(frame(t, [one, four])) for t in (0.0, 0.1)]
    assert [p.id for p in chosen if p] == [1, 1]
    assert [sel.choose(frame(0.1 + k * 0.1, [four])) for k in range(1, 11)] == [None] * 10
    assert sel.choose(frame(1.2, [one, four])).id == 1  # back within the hold
    gap = [sel.choose(frame(1.2 + k * 0.5, [four])) for k in range(1, 7)]  # 0.5 … 3.0 s
    assert [p.id if p else None for p in gap] == [None, None, None, None, 4, 4]
    assert switches == [(1, None), (4, 1)]
