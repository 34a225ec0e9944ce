"""Bone-name presets: the name each skeleton joint's node (or bone) takes on a rig.

A joint's node sits at the joint; its bone runs from there to the child (the humanoid bone
that *starts* at the joint: ``left_shoulder`` → Unity ``LeftUpperArm``). Joints no humanoid
standard names (the face points, the hands' and toes' ends) keep a preset-styled name of their
own, so every preset names all ``NUM_JOINTS`` joints, uniquely.

Presets: ``xnect`` (our joint names), ``mixamo`` (``mixamorig:Hips``…, the names Mixamo,
Unity's and Unreal's retargeters and most Blender tools recognise), ``unity`` (Unity
HumanBodyBones), ``vrm`` (VRM 1.0 humanoid, camelCase), ``rigify`` (Blender's human meta-rig:
``thigh.L``…), ``ue5`` (UE5 Manny / Mannequin: ``thigh_l``…).
"""

from __future__ import annotations

from typing import Literal

from xnect.skeleton import JOINT_NAMES, UNITY_BONES

Rig = Literal["xnect", "mixamo", "unity", "vrm", "rigify", "ue5"]
RIGS: tuple[Rig, ...] = ("xnect", "mixamo", "unity", "vrm", "rigify", "ue5")
DEFAULT_RIG: Rig = "mixamo"

# Humanoid bones by our joint name (the bone starting at that joint). Left/right are the
# person's own sides.
_MIXAMO = {
    "pelvis": "Hips", "spine": "Spine", "chest": "Spine1", "neck": "Neck", "head": "Head",
    "left_eye": "LeftEye", "right_eye": "RightEye",
    "left_clavicle": "LeftShoulder", "left_shoulder": "LeftArm", "left_elbow": "LeftForeArm",
    "left_wrist": "LeftHand", "right_clavicle": "RightShoulder", "right_shoulder": "RightArm",
    "right_elbow": "RightForeArm", "right_wrist": "RightHand",
    "left_hip": "LeftUpLeg", "left_knee": "LeftLeg", "left_ankle": "LeftFoot",
    "left_toe": "LeftToeBase", "right_hip": "RightUpLeg", "right_knee": "RightLeg",
    "right_ankle": "RightFoot", "right_toe": "RightToeBase",
}  # fmt: skip
_UNITY = {**UNITY_BONES, "left_eye": "LeftEye", "right_eye": "RightEye"}
_VRM = {k: v[0].lower() + v[1:] for k, v in _UNITY.items()}  # VRM 1.0: camelCase of Unity's
_RIGIFY = {
    "pelvis": "spine", "spine": "spine.001", "chest": "spine.002", "neck": "spine.004",
    "head": "spine.006", "left_eye": "eye.L", "right_eye": "eye.R",
    "left_clavicle": "shoulder.L", "left_shoulder": "upper_arm.L", "left_elbow": "forearm.L",
    "left_wrist": "hand.L", "right_clavicle": "shoulder.R", "right_shoulder": "upper_arm.R",
    "right_elbow": "forearm.R", "right_wrist": "hand.R",
    "left_hip": "thigh.L", "left_knee": "shin.L", "left_ankle": "foot.L", "left_toe": "toe.L",
    "right_hip": "thigh.R", "right_knee": "shin.R", "right_ankle": "foot.R", "right_toe": "toe.R",
}  # fmt: skip
_UE5 = {
    "pelvis": "pelvis", "spine": "spine_01", "chest": "spine_03", "neck": "neck_01",
    "head": "head", "left_clavicle": "clavicle_l", "left_shoulder": "upperarm_l",
    "left_elbow": "lowerarm_l", "left_wrist": "hand_l", "right_clavicle": "clavicle_r",
    "right_shoulder": "upperarm_r", "right_elbow": "lowerarm_r", "right_wrist": "hand_r",
    "left_hip": "thigh_l", "left_knee": "calf_l", "left_ankle": "foot_l", "left_toe": "ball_l",
    "right_hip": "thigh_r", "right_knee": "calf_r", "right_ankle": "foot_r", "right_toe": "ball_r",
}  # fmt: skip

HUMANOID: dict[Rig, dict[str, str]] = {
    "xnect": {},
    "mixamo": _MIXAMO,
    "unity": _UNITY,
    "vrm": _VRM,
    "rigify": _RIGIFY,
    "ue5": _UE5,
}
"""rig → {our joint name: the rig's humanoid bone name}; joints not listed are not humanoid
bones of that rig (``bone_names`` still names them)."""

VRM_REQUIRED: tuple[str, ...] = (
    "hips", "spine", "head", "leftUpperArm", "leftLowerArm", "leftHand", "rightUpperArm",
    "rightLowerArm", "rightHand", "leftUpperLeg", "leftLowerLeg", "leftFoot", "rightUpperLeg",
    "rightLowerLeg", "rightFoot",
)  # fmt: skip
"""The 15 bones VRM 1.0 requires of every humanoid."""


def _other_name(rig: Rig, joint: str) -> str:
    """The name of a joint the rig's standard does not name, in the rig's style."""
    camel = "".join(w.capitalize() for w in joint.split("_"))  # left_hand → LeftHand
    if rig == "mixamo":
        return {"left_hand": "LeftHandEnd", "right_hand": "RightHandEnd"}.get(joint, camel)
    if rig == "unity":
        return {"left_hand": "LeftHandEnd", "right_hand": "RightHandEnd"}.get(joint, camel)
    if rig == "vrm":
        other = {"left_hand": "LeftHandEnd", "right_hand": "RightHandEnd"}.get(joint, camel)
        return other[0].lower() + other[1:]
    if rig == "rigify":
        side = {"left": ".L", "right": ".R"}
        first, _, rest = joint.partition("_")
        if first in side and rest:
            return f"{rest}_end{side[first]}" if rest == "hand" else f"{rest}{side[first]}"
        return joint
    if rig == "ue5":
        first, _, rest = joint.partition("_")
        side = {"left": "_l", "right": "_r"}
        if first in side and rest:
            return f"{rest}_end{side[first]}" if rest == "hand" else f"{rest}{side[first]}"
        return joint
    return joint


def bone_names(rig: Rig) -> tuple[str, ...]:
    """The rig's name for every skeleton joint (J,), in joint order: its humanoid bone where
    it has one, else a name of the rig's style (module doc); mixamo's carry ``mixamorig:``."""
    if rig not in RIGS:
        raise ValueError(f"rig: expected one of {', '.join(RIGS)}, got {rig!r}")
    table = HUMANOID[rig]
    names = [table.get(j) or _other_name(rig, j) for j in JOINT_NAMES]
    if rig == "mixamo":
        names = ["mixamorig:" + n for n in names]
    if len(set(names)) != len(names):  # a table edit that reuses a name
        raise AssertionError(f"rig {rig}: bone names are not unique: {names}")
    return tuple(names)


def parse_rig(text: str) -> Rig:
    """A preset's name (case-insensitive) → Rig; ValueError naming the presets."""
    low = text.strip().lower()
    for rig in RIGS:
        if rig == low:
            return rig
    raise ValueError(f"--rig: expected one of {', '.join(RIGS)}, got {text!r}")
