"""Foot contact and locking (``tracking.contacts``) and the clip refinement
(``tracking.refine``): the maths on its own (IK reaches what it can reach, the ankle's aim,
the swing path, the gait template), then on the real Stage III tracker's walkers: planted
feet stay put, the pose stays one pose (θ, joints and rotations agree), contacts reach the
wire, the floor is held while unknown, root jumps are spread, and the clip refinement keeps
feet still, on the floor, and smooths the motion."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from _support.motions import FPS, tracked_walkers
from scipy.spatial.transform import Rotation
from xnect.tracking.camera import GroundPlane
from xnect.tracking.contacts import (
    _TOE_REST,
    ANKLE,
    ANKLE_HEIGHT,
    PLANTED,
    SWING,
    TOE,
    FootLock,
    FootLockOptions,
    aim_ankle,
    quaternion_matrix,
    smoothstep,
    sole_heights,
    swing_point,
    two_bone_ik,
)
from xnect.tracking.kinematics import euler_to_matrix, forward_kinematics
from xnect.tracking.refine import (
    RefineOptions,
    despike,
    gait_states,
    gait_template,
    ground_shift,
    own_stances,
    refine_clip,
    stride_length,
)
from xnect.tracking.tracker import TrackedPerson
from xnect.tracking.wire import people_to_wire
from xnect.wire import PersonResult

PLANE = GroundPlane(camera_height=1.2, pitch=0.0, roll=0.0)  # tracked_walkers' floor


@pytest.fixture(scope="module")
def walkers() -> list[list[TrackedPerson]]:
    return tracked_walkers(60)


def run_lock(frames: list[list[TrackedPerson]], **options: object) -> list[list[TrackedPerson]]:
    lock = FootLock(FootLockOptions(**options))  # type: ignore[arg-type]
    return [lock.apply(list(f), 1 + i * 33_333, PLANE) for i, f in enumerate(frames)]


# ---- the maths ---------------------------------------------------------------------------


def test_two_bone_ik_reaches_every_target_in_reach_with_the_knee_bending_forward() -> None:
    rng = np.random.default_rng(0)
    f = 200
    hip = rng.normal(0, 0.2, (f, 3)) + np.array([0, 0.9, 0])
    thigh, shin = rng.uniform(0.35, 0.45, f), rng.uniform(0.35, 0.45, f)
    direction = rng.normal(size=(f, 3))
    direction[:, 1] = -np.abs(direction[:, 1]) - 0.5  # below the hip
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    reach = rng.uniform(0.3, 0.99, f) * (thigh + shin)
    target = hip + direction * reach[:, None]
    hinge = np.tile([1.0, 0.0, 0.0], (f, 1))
    frame, bend, reached = two_bone_ik(hip, hinge, target, thigh, shin)
    np.testing.assert_allclose(reached, target, atol=1e-9)
    gram = np.einsum("fab,fac->fbc", frame, frame)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-9)
    assert np.allclose(np.linalg.det(frame), 1.0)
    assert np.all((bend >= 0) & (bend <= np.pi))
    # The chain the frame and the bend make ends at the target: thigh along the frame's y,
    # the shin turned by the bend toward the frame's z (θ's knee angle, Rx).
    knee = hip + thigh[:, None] * frame[:, :, 1]
    shin_dir = np.cos(bend)[:, None] * frame[:, :, 1] + np.sin(bend)[:, None] * frame[:, :, 2]
    np.testing.assert_allclose(knee + shin[:, None] * shin_dir, target, atol=1e-9)
    # Out of reach: the nearest point along the same line.
    far = hip + direction * (thigh + shin)[:, None] * 1.5
    _, _, got = two_bone_ik(hip, hinge, far, thigh, shin)
    np.testing.assert_allclose(np.linalg.norm(got - hip, axis=1), thigh + shin, atol=1e-5)


@pytest.mark.parametrize("x, z", [(0.0, 0.0), (0.1, 0.2), (-0.3, 0.35), (0.85, 0.1), (-0.65, -0.2)])
def test_aim_ankle_inverts_the_ankles_two_angles(x: float, z: float) -> None:
    rotated = euler_to_matrix(np.array([x, 0.0, z])) @ _TOE_REST
    np.testing.assert_allclose(aim_ankle(rotated[None])[0], [x, z], atol=1e-9)


def test_swing_path_starts_and_ends_still_on_its_ends_and_lifts_between() -> None:
    start, end = np.array([[0.0, 0.08, 0.0]]), np.array([[0.5, 0.08, 0.2]])
    lift = np.array([0.1])
    s = np.linspace(0, 1, 101)
    path = np.concatenate([swing_point(start, end, np.array([v]), lift) for v in s])
    np.testing.assert_allclose(path[0], start[0])
    np.testing.assert_allclose(path[-1], end[0])
    assert path[50, 1] == pytest.approx(0.18)
    assert np.all(path[1:-1, 1] > 0.08)
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert speed[0] < 0.1 * speed.max() and speed[-1] < 0.1 * speed.max()
    assert smoothstep(np.array([0.0, 0.5, 1.0])).tolist() == [0.0, 0.5, 1.0]


def test_quaternion_matrix_is_scipys() -> None:
    q = Rotation.random(20, random_state=1).as_quat()
    got = np.stack([quaternion_matrix(v) for v in q])
    np.testing.assert_allclose(got, Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_sole_heights_of_a_flat_foot_on_the_floor_are_zero() -> None:
    ankles = np.array([[0.0, ANKLE_HEIGHT, 0.0], [0.0, ANKLE_HEIGHT + 0.1, 0.0]])
    toes = ankles + np.array([0.0, -0.06, 0.14])
    np.testing.assert_allclose(sole_heights(ankles, toes, np.ones(2)), [0.0, 0.1], atol=1e-12)


def test_gait_template_and_stride() -> None:
    p = np.array([0.0, 0.3, 0.6, 0.8])
    np.testing.assert_allclose(gait_template(p, 0.6), [1.0, 0.0, -1.0, 0.0], atol=1e-12)
    assert stride_length(np.array([1.2]), 1.0)[0] == pytest.approx(1.39)
    assert stride_length(np.array([5.0]), 1.0)[0] == pytest.approx(1.6)


def test_despike_takes_out_brief_jumps_and_keeps_lasting_changes() -> None:
    x = np.full(60, 0.9)
    x[10:13] = 1.4  # a three-frame glitch
    x[40:] = 0.5  # sitting down
    out = despike(x, 5, 0.2)
    assert np.all(out[10:13] == 0.9)
    assert np.all(out[46:] == 0.5) and out[39] == 0.9
    gaps = np.concatenate([np.arange(30), np.arange(35, 60)])  # frames missing: same rule
    assert np.all(despike(x[gaps], 5, 0.2, gaps)[10:13] == 0.9)


def test_ground_shift_lifts_sunken_bodies_and_lowers_floating_ones_but_not_jumps() -> None:
    lowest = np.zeros(40)
    lowest[5:8] = -0.2  # into the floor
    lowest[15:18] = 0.3  # a jump: 3 frames
    lowest[25:35] = 0.3  # floating: 10 frames
    root = np.full(40, 0.9)
    root[5:8] = 0.7
    shift = ground_shift(lowest, root, jump=5, tolerance=0.05)
    np.testing.assert_allclose(shift[5:8], 0.2)
    assert np.all(shift[15:18] == 0.0)
    np.testing.assert_allclose(shift[25:35], -0.3)


# ---- on the real tracker's walkers -------------------------------------------------------


def _by_id(frames: list[list[TrackedPerson]]) -> dict[int, list[tuple[int, TrackedPerson]]]:
    out: dict[int, list[tuple[int, TrackedPerson]]] = {}
    for i, people in enumerate(frames):
        for p in people:
            out.setdefault(p.id, []).append((i, p))
    return out


def assert_one_pose(p: TrackedPerson) -> None:
    """θ, the camera-frame joints, the rotations and the world joints are one pose."""
    pose = forward_kinematics(p.dofs[None], p.bone_offsets[None])
    np.testing.assert_allclose(pose.positions[0], p.joints_3d, atol=1e-6)
    q = pose.quaternions()[0]
    assert np.allclose(np.abs(np.sum(q * p.rotations, axis=1)), 1.0, atol=1e-6)
    w = PLANE.to_world(p.joints_3d)
    np.testing.assert_allclose(w, p.world_joints, atol=1e-6)
    world_root = Rotation.from_quat(p.world_root_rotation).as_matrix()
    np.testing.assert_allclose(world_root, PLANE.world_rotation @ pose.local[0, 0], atol=1e-6)


def test_planted_feet_stay_put_and_the_pose_stays_one_pose(walkers) -> None:
    out = run_lock(walkers)
    still, planted = [], 0
    for seq in _by_id(out).values():
        for (i, a), (j, b) in itertools.pairwise(seq):
            assert_one_pose(b)
            for f in (0, 1):
                if j == i + 1 and a.contact_state[f] == PLANTED == b.contact_state[f]:
                    still.append(
                        np.linalg.norm(b.world_joints[ANKLE[f]] - a.world_joints[ANKLE[f]])
                    )
                    planted += 1
                    assert b.world_joints[ANKLE[f], 1] == pytest.approx(
                        ANKLE_HEIGHT * 1.0, abs=0.03
                    )
    print(f"planted foot frame pairs {planted}, ankle moves: max {max(still) * 1000:.2f} mm")
    assert planted > 40
    assert max(still) < 0.002  # metres: a planted ankle holds within 2 mm


def test_mode_off_reports_contacts_and_leaves_the_motion_as_fitted(walkers) -> None:
    out = run_lock(walkers, mode="off")
    for before, after in zip(walkers, out, strict=True):
        for a, b in zip(before, after, strict=True):
            np.testing.assert_array_equal(a.world_joints, b.world_joints)
            np.testing.assert_array_equal(a.dofs, b.dofs)
            assert b.contacts.shape == (2,) and np.all((b.contacts >= 0) & (b.contacts <= 1))


def test_contacts_reach_the_wire(walkers) -> None:
    frame = run_lock(walkers)[30]
    wire = people_to_wire(frame)
    for w, p in zip(wire, frame, strict=True):
        valid = PersonResult.model_validate(w.model_dump())
        assert valid.contacts is not None and [c.foot for c in valid.contacts] == ["left", "right"]
        names = ["free", "swing", "planted"]
        assert [c.state for c in valid.contacts] == [names[s] for s in p.contact_state]


def test_an_unknown_floor_holds_each_body_on_it(walkers) -> None:
    up = np.array([0.0, 2.0, 0.0])
    lifted = [[replace(p, world_joints=p.world_joints + up) for p in f] for f in walkers]
    lock = FootLock(FootLockOptions())
    out = [lock.apply(list(f), 1 + i * 33_333, PLANE, floor_known=False)
           for i, f in enumerate(lifted)]  # fmt: skip
    for people in out:
        for p in people:
            lowest = sole_heights(p.world_joints[ANKLE], p.world_joints[TOE], np.ones(2)).min()
            assert lowest == pytest.approx(0.0, abs=0.08)


def test_a_root_jump_is_spread_over_frames(walkers) -> None:
    jumped = [[replace(p, world_joints=p.world_joints + ([1.5, 0, 0] if i >= 30 else 0))
               for p in f] for i, f in enumerate(walkers)]  # fmt: skip
    lock = FootLock(FootLockOptions())
    out = [lock.apply(list(f), 1 + i * 33_333, PLANE) for i, f in enumerate(jumped)]
    assert lock.replacements >= 1
    for seq in _by_id(out).values():
        roots = np.stack([p.world_joints[0] for _, p in seq])
        steps = np.linalg.norm(np.diff(roots, axis=0), axis=1)
        assert steps.max() < 0.4  # FootLockOptions.max_root_step


def test_the_clip_refinement_keeps_feet_still_on_the_floor_and_smooths(walkers) -> None:
    live = run_lock(walkers)
    out = refine_clip(walkers, live, FPS, [PLANE] * len(walkers))
    assert [[p.id for p in f] for f in out] == [[p.id for p in f] for f in walkers]

    def jitter(frames: list[list[TrackedPerson]]) -> float:
        values = []
        for seq in _by_id(frames).values():
            idx = np.array([i for i, _ in seq])
            w = np.stack([p.world_joints for _, p in seq])
            run4 = (idx[3:] - idx[:-3]) == 3
            third = w[3:] - 3 * w[2:-1] + 3 * w[1:-2] - w[:-3]
            values += list(np.linalg.norm(third, axis=-1)[run4].ravel())
        return float(np.mean(values)) * FPS**3

    moves = []
    for seq in _by_id(out).values():
        for (i, a), (j, b) in itertools.pairwise(seq):
            assert_one_pose(b)
            for f in (0, 1):
                if j == i + 1 and a.contact_state[f] == PLANTED == b.contact_state[f]:
                    moves.append(
                        np.linalg.norm(b.world_joints[ANKLE[f]] - a.world_joints[ANKLE[f]])
                    )
                    assert b.world_joints[ANKLE[f], 1] == pytest.approx(ANKLE_HEIGHT, abs=0.03)
    print(
        f"jitter: fitted {jitter(walkers):.0f}, live lock {jitter(live):.0f}, clip "
        f"{jitter(out):.0f} m/s^3; planted ankle moves max {max(moves) * 1000:.2f} mm"
    )
    assert len(moves) > 40 and max(moves) < 0.002
    assert jitter(out) < jitter(live)


def test_gait_states_alternate_the_feet_of_a_walker() -> None:
    fps, n = 30.0, 150
    t = np.arange(n) / fps
    root = np.stack([np.zeros(n), np.full(n, 0.9), 1.2 * t], axis=1)  # 1.2 m/s along z
    hips = root[:, None] + np.array([[0.09, 0, 0], [-0.09, 0, 0]])
    stride = stride_length(np.array([1.2]), 1.0)[0]
    phase = 1.2 * t / stride
    ahead = np.stack([gait_template(phase + 0.3, 0.6), gait_template(phase + 0.8, 0.6)], 1)
    ankles = hips.copy()
    ankles[..., 2] += 0.35 * ahead  # feet ahead of their hips as a walker's are
    ankles[..., 1] = ANKLE_HEIGHT
    states = gait_states(root, hips, ankles, np.zeros((n, 2)), fps, 1.0, RefineOptions())
    planted = states == PLANTED
    assert np.all(planted.any(axis=1))  # someone stands at every frame
    assert np.mean(planted) == pytest.approx(0.6, abs=0.05)
    assert np.all((states == PLANTED) | (states == SWING))
    # each foot stands while it is ahead of its hip going back: where the template says
    truth = np.stack([np.mod(phase + 0.3, 1) < 0.6, np.mod(phase + 0.8, 1) < 0.6], 1)
    assert np.mean(planted == truth) > 0.95


def test_own_stances_follow_feet_that_walk_and_leave_feet_that_only_follow_the_body() -> None:
    fps, n = 30.0, 120
    t = np.arange(n) / fps
    root = np.stack([np.zeros(n), np.full(n, 0.9), 1.2 * t], axis=1)
    phase = np.mod(t, 1.0)  # one stride a second: each foot stands 0.6 s of it
    stands = np.stack([phase < 0.6, np.mod(phase + 0.5, 1.0) < 0.6], axis=1)
    ankles = np.zeros((n, 2, 3))
    z = np.zeros((n, 2))
    for f in (0, 1):  # still while it stands, three times the body's speed while it swings
        step = np.where(stands[:, f], 0.0, 3.0 * 1.2 / fps)
        z[:, f] = np.cumsum(step)
    ankles[..., 2] = z
    gait = np.where(np.mod(phase[:, None] + [0.3, 0.8], 1.0) < 0.6, PLANTED, SWING)
    own = own_stances(gait, ankles, root, fps)
    assert np.mean((own == PLANTED) == stands) > 0.9
    # feet that move with the body (a fit whose legs do not walk): the gait's states stay
    follow = root[:, None, :] + np.array([[0.1, -0.8, 0.0], [-0.1, -0.8, 0.0]])
    np.testing.assert_array_equal(own_stances(gait, follow, root, fps), gait)
