"""Tracked people (Stage III) → wire models (``xnect.wire.PersonResult``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from xnect.tracking.contacts import STATE_NAMES
from xnect.tracking.floor import Floor
from xnect.tracking.tracker import TrackedPerson
from xnect.wire import FloorResult, FootContact, PersonResult, rounded


def tracked_to_wire(person: TrackedPerson) -> PersonResult:
    """One tracked person as ``people_to_wire`` gives it."""
    return people_to_wire([person])[0]


def people_to_wire(people: Sequence[TrackedPerson]) -> list[PersonResult]:
    """All fields filled: id, score, joints_2d (px, 2 decimals), confidence, joints_3d (metres,
    camera frame, absolute: root_relative False, 5 decimals = 0.01 mm), rotations (unit
    quaternions x, y, z, w), root_position, dofs (θ, see /v1/skeleton), tracking_state, and
    the world frame's joints, root position and rotation, root state and spread, and the
    feet's contacts.

    Each field of every person is stacked and rounded in one call (a frame's people cost
    little more than one), and the models are built without validation: every value is a
    Python int, float or list of them by construction (``test_wire`` checks that the result
    validates), and validating ~500 numbers a person cost 0.13 ms each on this CPU."""
    if not people:
        return []

    def field(name: str, nd: int) -> list[Any]:
        return rounded(np.stack([getattr(p, name) for p in people]), nd)

    q = np.stack([p.rotations for p in people]).astype(np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    rot = rounded(q, 6)
    j2d, j3d, world = field("joints_2d", 2), field("joints_3d", 5), field("world_joints", 5)
    conf, dofs = field("confidence", 4), field("dofs", 6)
    root, w_root = field("root_position", 5), field("world_root_position", 5)
    w_rot = field("world_root_rotation", 6)
    state = np.stack([p.tracking_state for p in people]).astype(int).tolist()
    prob = field("contacts", 3)
    feet = np.stack([p.contact_state for p in people]).astype(int).tolist()
    return [
        PersonResult.model_construct(
            id=int(p.id),
            score=round(float(p.score), 4),
            joints_2d=j2d[i],
            confidence=conf[i],
            joints_3d=j3d[i],
            root_relative=False,
            rotations=rot[i],
            root_position=root[i],
            dofs=dofs[i],
            tracking_state=state[i],
            world_joints_3d=world[i],
            world_root_position=w_root[i],
            world_root_rotation=w_rot[i],
            root_state=int(p.root_state),
            root_sd_m=round(float(p.root_sd), 4),
            contacts=[
                FootContact.model_construct(
                    foot=side, state=STATE_NAMES[feet[i][f]], probability=prob[i][f]
                )
                for f, side in enumerate(("left", "right"))
            ],
        )
        for i, p in enumerate(people)
    ]


def floor_to_wire(floor: Floor) -> FloorResult:
    """The tracker's floor → its wire form (angles in degrees, 4–6 decimals)."""
    plane = floor.plane
    q = plane.world_quaternion
    return FloorResult(
        normal=rounded(plane.up, 6),
        height_m=round(plane.camera_height, 4),
        pitch_deg=round(math.degrees(plane.pitch), 4),
        roll_deg=round(math.degrees(plane.roll), 4),
        confidence=round(floor.confidence, 4),
        source=floor.source,
        camera_position=rounded(plane.camera_position, 4),
        camera_rotation=rounded(q, 6),
    )
