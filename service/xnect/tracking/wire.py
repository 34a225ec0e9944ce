"""Tracked people (Stage III) → wire models (``xnect.wire.PersonResult``)."""

from __future__ import annotations

import math

import numpy as np

from xnect.tracking.floor import Floor
from xnect.tracking.tracker import TrackedPerson
from xnect.wire import FloorResult, PersonResult, rounded


def tracked_to_wire(person: TrackedPerson) -> PersonResult:
    """All fields filled: id, score, joints_2d (px, 2 decimals), confidence, joints_3d (metres,
    camera frame, absolute: root_relative False, 5 decimals = 0.01 mm), rotations (unit
    quaternions x, y, z, w), root_position, dofs (θ, see /v1/skeleton), tracking_state, and
    the world frame's joints, root position and rotation, root state and spread."""
    q = np.asarray(person.rotations, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return PersonResult(
        id=int(person.id),
        score=round(float(person.score), 4),
        joints_2d=rounded(person.joints_2d, 2),
        confidence=rounded(np.ravel(person.confidence), 4),
        joints_3d=rounded(person.joints_3d, 5),
        root_relative=False,
        rotations=rounded(q, 6),
        root_position=rounded(np.ravel(person.root_position), 5),
        dofs=rounded(np.ravel(person.dofs), 6),
        tracking_state=[int(v) for v in person.tracking_state],
        world_joints_3d=rounded(person.world_joints, 5),
        world_root_position=rounded(person.world_root_position, 5),
        world_root_rotation=rounded(person.world_root_rotation, 6),
        root_state=int(person.root_state),
        root_sd_m=round(float(person.root_sd), 4),
    )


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
