"""TrackedPerson → wire PersonResult: every optional field filled, JSON round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _synth import Observed, frame_poses, observe, person_lengths, render, walking_theta
from xnect.skeleton import NUM_JOINTS
from xnect.tracking.camera import Camera
from xnect.tracking.kinematics import NUM_DOFS
from xnect.tracking.tracker import Tracker
from xnect.tracking.wire import people_to_wire, tracked_to_wire
from xnect.wire import PersonResult


def test_tracked_to_wire_fills_every_field() -> None:
    cam = Camera.from_fov(640, 480)
    obs = observe([walking_theta(3, start=(0.0, 0.3, 4.0))], [person_lengths(1.0, 0)], cam)
    tracker = Tracker(cam)
    for t in range(3):
        img = render(640, 480, [obs.joints_2d[t, 0]], [(0, 0, 200)])
        people = tracker.update(img, frame_poses(obs, t, [0], 640, 480), 1 + t * 33_333)
    person = people[0]
    wire = tracked_to_wire(person)
    assert wire.id == person.id == 1 and wire.root_relative is False
    assert all(getattr(wire, f) is not None for f in PersonResult.model_fields)
    assert np.asarray(wire.joints_3d).shape == (NUM_JOINTS, 3)
    assert np.asarray(wire.joints_2d).shape == (NUM_JOINTS, 2)
    assert np.asarray(wire.rotations).shape == (NUM_JOINTS, 4)
    assert len(wire.dofs or []) == NUM_DOFS and len(wire.tracking_state or []) == NUM_JOINTS
    np.testing.assert_allclose(np.linalg.norm(np.asarray(wire.rotations), axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(wire.joints_3d, person.joints_3d, atol=1e-5)
    np.testing.assert_allclose(wire.root_position or [], person.joints_3d[0], atol=1e-5)
    back = PersonResult.model_validate_json(wire.model_dump_json())
    assert back == wire
    # built without validation: what it holds must pass strict validation as it is
    assert PersonResult.model_validate(wire.model_dump(), strict=True) == wire
    # Each field's shape is checked, by name.
    for name in ("joints_3d", "dofs", "world_root_rotation"):
        with pytest.raises(ValueError, match=rf"TrackedPerson\.{name}: expected shape"):
            dataclasses.replace(person, **{name: np.zeros(5)})


def test_people_to_wire_gives_each_person_its_own_rows_and_valid_models() -> None:
    cam = Camera.from_fov(640, 480)
    starts = [(-1.0, 0.3, 4.0), (1.0, 0.3, 6.0)]
    obs = observe([walking_theta(3, start=s) for s in starts],
                  [person_lengths(1.0, 0), person_lengths(1.1, 1)], cam)  # fmt: skip
    tracker = Tracker(cam)
    for t in range(3):
        img = render(640, 480, list(obs.joints_2d[t]), [(0, 0, 200), (200, 0, 0)])
        people = tracker.update(img, frame_poses(obs, t, [0, 1], 640, 480), 1 + t * 33_333)
    assert len(people) == 2
    wires = people_to_wire(people)
    for person, wire in zip(people, wires, strict=True):
        assert wire.id == person.id
        np.testing.assert_allclose(wire.joints_2d, person.joints_2d, atol=0.01)
        np.testing.assert_allclose(wire.world_joints_3d, person.world_joints, atol=1e-5)
        assert wire.tracking_state == person.tracking_state.tolist()
        assert PersonResult.model_validate(wire.model_dump(), strict=True) == wire


def test_tracking_state_per_joint() -> None:
    cam = Camera.from_fov(640, 480)
    obs = observe([walking_theta(1, start=(0.0, 0.3, 4.0))], [person_lengths(1.0, 0)], cam)
    conf = obs.confidence.copy()
    j3d = obs.joints_3d.copy()
    conf[0, 0, 12], conf[0, 0, 13], conf[0, 0, 14] = 0.9, 0.2, 0.0
    j3d[0, 0, 14] = np.nan  # no 3D either: not tracked
    obs = Observed(obs.theta, obs.positions, obs.joints_2d, j3d, conf, obs.offsets)
    img = render(640, 480, [obs.joints_2d[0, 0]], [(0, 0, 200)])
    person = Tracker(cam).update(img, frame_poses(obs, 0, [0], 640, 480), 1)[0]
    assert person.tracking_state[12] == 2  # confident 2D: tracked
    assert person.tracking_state[13] == 1  # weak 2D: inferred
    assert person.tracking_state[14] == 0  # nothing observed: not tracked
    assert np.all(np.isfinite(person.joints_3d))  # the skeleton still places it
