"""VRM animation (``.vrma``, the ``VRMC_vrm_animation`` 1.0 extension of glTF 2.0) of one
tracked person: the file VRM avatars load (three-vrm, VSeeFace, Warudo, VRoid).

What a file holds: the skeleton's joints as nodes named by the ``vrm`` preset (VRM 1.0
humanoid names), the hips a root node of the scene; the rest pose is the VRM T-pose (metres,
Y up, standing on the floor at the origin, facing +Z, left at +X, every rest rotation the
identity, the hips at the rest height that puts the lowest rest joint on the floor: readers
scale the hips' translation by the avatar's hips height over it). The extension maps each VRM
humanoid bone to its node (``humanoid.humanBones``); the eyes are left out, as the spec asks
(they belong to lookAt, which, like expressions, this file does not carry). One animation,
LINEAR keys at k / fps seconds from the person's first frame (k = 0 … N − 1: a clip of its
own, starting at zero, unlike the GLB's keys at the person's time in the input): the hips'
translation (``root_positions``, in the floor's world frame, which is the model space here)
and the rotation of every humanoid bone (the hips' in the world frame, the others relative to
their parent bone), no scale. The animation's extras hold the person's id and first frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from xnect.export.gltf import (
    GltfBuilder,
    animation_times,
    continuous_quaternions,
    rest_translations,
)
from xnect.export.motion import PersonMotion
from xnect.export.rigs import HUMANOID, VRM_REQUIRED, bone_names
from xnect.files import atomic_path
from xnect.skeleton import JOINT_NAMES

EXTENSION = "VRMC_vrm_animation"
SPEC_VERSION = "1.0"
LOOK_AT_BONES = ("leftEye", "rightEye")  # humanoid bones a VRMA may not animate (lookAt's)


def pick_person(people: Sequence[PersonMotion], person_id: int | None = None) -> PersonMotion:
    """The person with id ``person_id``, or by default the one seen in the most frames (the
    lowest id of those tied). ValueError for no people or an id that is not there (naming
    the ids there are)."""
    if not people:
        raise ValueError("people: expected at least one tracked person, got none")
    if person_id is None:
        return max(sorted(people, key=lambda p: p.id), key=lambda p: int(np.sum(p.seen)))
    for p in people:
        if p.id == person_id:
            return p
    ids = ", ".join(str(p.id) for p in sorted(people, key=lambda p: p.id))
    raise ValueError(f"--person: expected one of the tracked ids {ids}, got {person_id}")


def human_bones() -> dict[int, str]:
    """Joint index → VRM humanoid bone name, for the bones a VRMA maps (all of the ``vrm``
    preset's but the eyes); includes every bone VRM requires."""
    table = HUMANOID["vrm"]
    out = {JOINT_NAMES.index(j): bone for j, bone in table.items() if bone not in LOOK_AT_BONES}
    missing = set(VRM_REQUIRED) - set(out.values())
    if missing:  # a table edit that drops a required bone
        raise AssertionError(f"VRM humanoid: required bones without a joint: {sorted(missing)}")
    return out


def vrma_bytes(person: PersonMotion) -> bytes:
    """One person's motion (module doc) as a ``.vrma`` file's bytes."""
    b = GltfBuilder()
    nodes = b.joint_nodes(bone_names("vrm"), rest_translations(person.rest_offsets))
    bones = human_bones()
    rotations = continuous_quaternions(person.rotations)
    anim = b.animation(
        f"person_{person.id}", extras={"person": person.id, "first_frame": person.first_frame}
    )
    b.keys(
        anim,
        animation_times(0, person.frames, person.fps),
        (nodes[0], person.root_positions),
        [(nodes[j], rotations[:, j]) for j in sorted(bones)],
    )
    b.gltf.extensionsUsed = [EXTENSION]
    b.gltf.extensions = {
        EXTENSION: {
            "specVersion": SPEC_VERSION,
            "humanoid": {"humanBones": {bones[j]: {"node": nodes[j]} for j in sorted(bones)}},
        }
    }
    return b.to_bytes([nodes[0]])


def write_vrma(person: PersonMotion, path: Path) -> Path:
    """``vrma_bytes`` written to ``path`` whole or not at all (``atomic_path``) → path."""
    data = vrma_bytes(person)
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(data)
    return Path(path)
