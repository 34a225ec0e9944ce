"""A minimal VRM 1.0 avatar for three-vrm to play our ``.vrma`` on: our own T-pose skeleton
(scaled) as nodes with the ``VRMC_vrm`` extension's meta and humanoid, nothing else (no mesh:
the test reads the bones)."""

from __future__ import annotations

import numpy as np
from xnect.export.gltf import GltfBuilder, rest_translations
from xnect.export.rigs import HUMANOID, bone_names
from xnect.skeleton import JOINT_NAMES


def avatar_vrm(rest_offsets: np.ndarray, scale: float) -> bytes:
    """A VRM 1.0 file (bytes) of the skeleton with rest offsets (J, 3) metres × ``scale``,
    standing on the floor, identity rest rotations, every ``vrm`` preset bone mapped."""
    b = GltfBuilder()
    nodes = b.joint_nodes(bone_names("vrm"), rest_translations(rest_offsets * scale))
    bones = {bone: {"node": nodes[JOINT_NAMES.index(j)]} for j, bone in HUMANOID["vrm"].items()}
    b.gltf.extensionsUsed = ["VRMC_vrm"]
    b.gltf.extensions = {
        "VRMC_vrm": {
            "specVersion": "1.0",
            "meta": {
                "name": "xnect test avatar",
                "authors": ["xnect tests"],
                "licenseUrl": "https://vrm.dev/licenses/1.0/",
            },
            "humanoid": {"humanBones": bones},
        }
    }
    return b.to_bytes([nodes[0]])
