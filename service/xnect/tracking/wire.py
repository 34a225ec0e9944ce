"""Tracked people (Stage III) → wire models (``xnect.wire.PersonResult``)."""

from __future__ import annotations

import numpy as np

from xnect.tracking.tracker import TrackedPerson
from xnect.wire import PersonResult, rounded


def tracked_to_wire(person: TrackedPerson) -> PersonResult:
    """All fields filled: id, score, joints_2d (px, 2 decimals), confidence, joints_3d (metres,
    camera frame, absolute: root_relative False, 5 decimals = 0.01 mm), rotations (unit
    quaternions x, y, z, w), root_position, dofs (θ, see /v1/skeleton), tracking_state."""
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
    )
