"""Kinematic skeleton: DOF layout, limits, FK against scipy's Euler convention, quaternions,
and the served definition (the closed-form Jacobians are checked in test_fitting)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, REST_OFFSETS
from xnect.tracking.kinematics import (
    DOF_LAYOUT,
    NUM_DOFS,
    clip_to_limits,
    euler_angles,
    euler_to_matrix,
    forward_kinematics,
    matrix_to_euler,
    matrix_to_quaternion,
    skeleton_json,
    within_limits,
)


def _random_theta(p: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(DOF_LAYOUT.lower), DOF_LAYOUT.lower, -np.pi)
    hi = np.where(np.isfinite(DOF_LAYOUT.upper), DOF_LAYOUT.upper, np.pi)
    th = rng.uniform(lo, hi, (p, NUM_DOFS))
    th[:, 0:3] = rng.uniform(-1, 1, (p, 3)) + np.array([0.0, 0.0, 4.0])
    return th


def test_layout_has_the_papers_dofs_and_limits() -> None:
    lay = DOF_LAYOUT
    assert lay.size >= 29
    assert lay.names[:6] == ("root_tx", "root_ty", "root_tz", "root_rz", "root_rx", "root_ry")
    assert not lay.limited[:6].any() and lay.limited[6:].all()
    assert np.all(lay.lower[6:] < lay.upper[6:])
    # Hinges: knees and elbows have exactly one DOF; shoulders and hips three.
    for joint, n in (("left_knee", 1), ("right_elbow", 1), ("left_shoulder", 3), ("right_hip", 3)):
        assert int(np.sum(lay.joint == JOINT_NAMES.index(joint))) == n
    # The right side mirrors the left: x limits equal, y/z limits negated and swapped.
    for i, name in enumerate(lay.names):
        if name.startswith("left_"):
            k = lay.index("right_" + name[5:])
            if name.endswith("_rx"):
                assert (lay.lower[k], lay.upper[k]) == (lay.lower[i], lay.upper[i])
            else:
                assert (lay.lower[k], lay.upper[k]) == (-lay.upper[i], -lay.lower[i])


def test_rest_pose_reproduces_rest_offsets() -> None:
    th = np.zeros((1, NUM_DOFS))
    th[0, :3] = [0.1, -0.2, 3.0]
    pose = forward_kinematics(th, REST_OFFSETS[None].copy())
    expect = np.zeros((NUM_JOINTS, 3))
    for j, p in enumerate(PARENTS):
        expect[j] = REST_OFFSETS[j] + (expect[p] if p >= 0 else 0.0)
    np.testing.assert_allclose(pose.positions[0], expect + th[0, :3], atol=1e-12)
    np.testing.assert_allclose(pose.quaternions()[0], np.tile([0, 0, 0, 1.0], (NUM_JOINTS, 1)))


def test_local_rotations_follow_scipy_intrinsic_zxy() -> None:
    th = _random_theta(4, 1)
    pose = forward_kinematics(th, np.broadcast_to(REST_OFFSETS, (4, NUM_JOINTS, 3)).copy())
    ang = euler_angles(th)
    ref = Rotation.from_euler("ZXY", ang[..., [2, 0, 1]].reshape(-1, 3)).as_matrix()
    np.testing.assert_allclose(pose.local.reshape(-1, 3, 3), ref, atol=1e-12)
    # Euler angles are unique only up to the ZXY ambiguity: compare the matrices they give.
    back = euler_to_matrix(matrix_to_euler(pose.local))
    np.testing.assert_allclose(back, pose.local, atol=1e-9)
    small = np.abs(ang[..., 0]) < np.pi / 2 - 1e-3
    np.testing.assert_allclose(matrix_to_euler(pose.local)[small], ang[small], atol=1e-9)
    q = matrix_to_quaternion(pose.local).reshape(-1, 4)
    qs = Rotation.from_matrix(ref).as_quat()
    qs *= np.where(qs[:, 3:4] < 0, -1, 1)
    np.testing.assert_allclose(q, qs, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    # The closed-form quaternions from the Euler angles are the matrices' rotations.
    np.testing.assert_allclose(pose.quaternions().reshape(-1, 4), qs, atol=1e-12)
    # Child positions: p_c = p_parent + G_parent @ offset_c.
    for j, p in enumerate(PARENTS[1:], start=1):
        d = pose.positions[:, j] - pose.positions[:, p]
        np.testing.assert_allclose(
            d, np.einsum("pab,b->pa", pose.world[:, p], REST_OFFSETS[j]), atol=1e-12
        )


def test_clip_and_within_limits() -> None:
    th = _random_theta(5, 3) * 3
    clipped = clip_to_limits(th)
    assert within_limits(clipped).all()
    assert not within_limits(th).all()
    np.testing.assert_array_equal(clipped[:, :6], th[:, :6])


def test_forward_kinematics_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="forward_kinematics: expected theta"):
        forward_kinematics(np.zeros((2, NUM_DOFS - 1)), np.zeros((2, NUM_JOINTS, 3)))


def test_skeleton_json_and_cli() -> None:
    js = skeleton_json()
    assert [j["name"] for j in js["joints"]] == list(JOINT_NAMES)  # type: ignore[union-attr]
    assert js["num_dofs"] == NUM_DOFS and js["rotation_order"] == "ZXY"
    dofs = js["dofs"]
    assert isinstance(dofs, list) and len(dofs) == NUM_DOFS
    knee = next(d for d in dofs if d["name"] == "left_knee_rx")
    assert knee["units"] == "radians" and knee["lower"] < 0.0 < 2.0 < knee["upper"]
    out = subprocess.run(
        [sys.executable, "-m", "xnect.cli", "skeleton"], capture_output=True, text=True, check=True
    )
    served = json.loads(out.stdout)
    assert served == json.loads(json.dumps(js))
