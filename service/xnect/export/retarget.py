"""Our motion on the user's own character: a GLB or VRM whose humanoid bones are driven by a
``PersonMotion``, written back as that character's own GLB (mesh, materials, skins as they
were, plus one animation on its own nodes).

The bone map: the VRM humanoid extension (1.0 ``VRMC_vrm``, 0.x ``VRM``), else the bone names
of a preset (``rigs.HUMANOID``: mixamo with any ``mixamorig`` prefix, unity, rigify / Blender's
meta-rig, also with ``DEF-``/``ORG-``, ue5, our own joint names), case-insensitive; a user's
map (humanoid or our joint name → their bone name) goes over it.

The pose, per mapped bone, in the world frame (glTF axes, as ``PersonMotion``): our rest is a
T-pose with identity rotations, so our posed world rotation Q(t) is the product of our local
rotations down the chain. The character's bone gets Q(t) · A · R, R its rest world rotation
and A the rest alignment: the rotation that turns the character's rest frame to face as ours
does (from its hips, head and thighs) followed by the shortest swing of its rest bone
direction onto ours. A-pose or T-pose, bone rolls and a character that faces −Z (VRM 0.x)
are all taken up by A; the twist about the bone is ours. Bones without a direction of their
own (hands, head) take their parent's A. Unmapped nodes keep their rest local pose. The hips
move so that the character's hip joints' midpoint follows ours times the legs' ratio (hip →
knee → ankle), and the whole clip is raised or lowered once so that the character's lowest
sole over the clip is on the floor.

Measured (Blender's human meta-rig, a tracked walker, ``tests/export/test_retarget.py``): the
bones point our way to 0.00°; the joints are 4.5 cm from ours after scaling on average (8.8
cm at most), the proportions' own mismatch (its thighs are 54 % of its legs, ours 49 %; its
hips narrower, its spine longer); with our proportions they land on ours to 0.00 mm (less the
clip's one height). Tried and dropped: the hips node following our pelvis (rather than the
hip joints' midpoint): the meta-rig's hips node sits 7 cm below its hip joints, so the clip
had to come down 6.4 cm to the floor and the joints were 6.2 cm off on average.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pygltflib
from scipy.spatial.transform import Rotation

from xnect.export.motion import PersonMotion, rest_world_positions
from xnect.export.rigs import HUMANOID, VRM_REQUIRED, Rig
from xnect.files import atomic_path
from xnect.skeleton import JOINT_NAMES, PARENTS

_VRM_TO_JOINT = {v: k for k, v in HUMANOID["vrm"].items()}
REQUIRED: tuple[str, ...] = tuple(_VRM_TO_JOINT[b] for b in VRM_REQUIRED)
"""Our joint names of the 15 bones VRM requires (the bone that starts at each joint)."""

NAME_PRESETS: tuple[Rig, ...] = ("mixamo", "unity", "rigify", "ue5", "xnect")
"""The rigs whose bone names are looked for, in this order (ties go to the first)."""

# The joint whose position gives each joint's bone its direction (the bone runs there).
_CHILD = {
    "pelvis": "spine", "spine": "chest", "chest": "neck", "neck": "head",
    "left_clavicle": "left_shoulder", "left_shoulder": "left_elbow",
    "left_elbow": "left_wrist", "left_wrist": "left_hand",
    "right_clavicle": "right_shoulder", "right_shoulder": "right_elbow",
    "right_elbow": "right_wrist", "right_wrist": "right_hand",
    "left_hip": "left_knee", "left_knee": "left_ankle", "left_ankle": "left_toe",
    "right_hip": "right_knee", "right_knee": "right_ankle", "right_ankle": "right_toe",
}  # fmt: skip
_PREFIX = re.compile(r"^(mixamorig\d*[:_]?|def[-_.]|org[-_.])")
_FEET = ("left_ankle", "right_ankle", "left_toe", "right_toe")
_STANDING = 0.25  # metres: rest foot joints this close above y = 0 stand on that floor


@dataclass(frozen=True)
class Character:
    """A character's node hierarchy at rest, from its GLB (glTF axes; the file's units,
    metres for every conforming file).

    name: the file's name (for messages). data: the file's bytes. node_names: (M,).
    parents: (M,) int, −1 for roots. rest_translations (M, 3), rest_rotations (M, 4) x, y, z,
    w, rest_scales (M, 3): each node's rest TRS in its parent's space. rest_world: (M, 4, 4)
    each node's rest transform in the scene. order: (M,) nodes, each after its parent.
    skin_joints: nodes that are joints of a skin. vrm_bones: VRM humanoid bone name → node,
    from the file's ``VRMC_vrm`` / ``VRM`` extension (empty when it has none)."""

    name: str
    data: bytes
    node_names: tuple[str, ...]
    parents: np.ndarray
    rest_translations: np.ndarray
    rest_rotations: np.ndarray
    rest_scales: np.ndarray
    rest_world: np.ndarray
    order: np.ndarray
    skin_joints: frozenset[int]
    vrm_bones: Mapping[str, int]

    def __post_init__(self) -> None:
        m = len(self.node_names)
        want = {
            "parents": (m,), "rest_translations": (m, 3), "rest_rotations": (m, 4),
            "rest_scales": (m, 3), "rest_world": (m, 4, 4), "order": (m,),
        }  # fmt: skip
        for field, shape in want.items():
            got = getattr(self, field).shape
            if got != shape:
                raise ValueError(f"Character.{field}: expected shape {shape}, got {got}")

    @property
    def nodes(self) -> int:
        return len(self.node_names)

    def rest_positions(self) -> np.ndarray:
        """(M, 3) each node's rest position in the scene."""
        return np.asarray(self.rest_world[:, :3, 3])


@dataclass(frozen=True)
class RetargetedMotion:
    """A person's motion on a character's nodes.

    person: the track id. times: (N,) seconds from the clip's first frame. nodes: (K,) the
    animated nodes (the mapped ones). joints: (K,) our joint name of each. rotations:
    (N, K, 4) x, y, z, w, each node's rotation in its parent's space. hips: the node whose
    translation moves. translations: (N, 3) its translation in its parent's space (the file's
    units). positions: (N, K, 3) the animated nodes in the scene (glTF axes, the file's units).
    scale: the character's leg length / ours. floor_offset: metres added to the scaled root
    height so that the lowest sole of the clip is at y = 0."""

    person: int
    times: np.ndarray
    nodes: np.ndarray
    joints: tuple[str, ...]
    rotations: np.ndarray
    hips: int
    translations: np.ndarray
    positions: np.ndarray
    scale: float
    floor_offset: float

    def __post_init__(self) -> None:
        n, k = self.times.shape[0], self.nodes.shape[0]
        want = {"times": (n,), "nodes": (k,), "rotations": (n, k, 4), "translations": (n, 3),
                "positions": (n, k, 3)}  # fmt: skip
        for field, shape in want.items():
            got = getattr(self, field).shape
            if got != shape:
                raise ValueError(f"RetargetedMotion.{field}: expected shape {shape}, got {got}")
        if len(self.joints) != k:
            raise ValueError(f"RetargetedMotion.joints: expected {k} names, got {len(self.joints)}")


# --- reading ----------------------------------------------------------------------------------


def _trs(node: pygltflib.Node) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A node's rest translation (3,), rotation (4,) x, y, z, w and scale (3,), from its TRS
    or its (column-major) matrix."""
    if node.matrix is not None and len(node.matrix) == 16:
        m = np.array(node.matrix, dtype=np.float64).reshape(4, 4).T
        scale = np.linalg.norm(m[:3, :3], axis=0)
        if np.linalg.det(m[:3, :3]) < 0:
            scale[0] = -scale[0]
        rot = Rotation.from_matrix(m[:3, :3] / scale).as_quat()
        return m[:3, 3].copy(), rot, scale
    t = np.array(node.translation if node.translation is not None else [0, 0, 0], float)
    r = np.array(node.rotation if node.rotation is not None else [0, 0, 0, 1], float)
    s = np.array(node.scale if node.scale is not None else [1, 1, 1], float)
    return t, r / np.linalg.norm(r), s


def _matrices(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """TRS (M, 3), (M, 4), (M, 3) → (M, 4, 4) T · R · S."""
    out = np.zeros((t.shape[0], 4, 4))
    out[:, :3, :3] = Rotation.from_quat(r).as_matrix() * s[:, None, :]
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
    return out


def _vrm_bones(gltf: pygltflib.GLTF2, nodes: int) -> dict[str, int]:
    """VRM humanoid bone name → node from ``VRMC_vrm`` (1.0) or ``VRM`` (0.x); {} if none."""
    ext = gltf.extensions or {}
    out: dict[str, int] = {}
    if "VRMC_vrm" in ext:
        bones = ext["VRMC_vrm"].get("humanoid", {}).get("humanBones", {})
        out = {k: int(v["node"]) for k, v in bones.items() if isinstance(v, dict) and "node" in v}
    elif "VRM" in ext:
        bones = ext["VRM"].get("humanoid", {}).get("humanBones", [])
        out = {b["bone"]: int(b["node"]) for b in bones if "bone" in b and "node" in b}
    return {k: v for k, v in out.items() if 0 <= v < nodes}


def read_character(data: bytes, name: str) -> Character:
    """A GLB or VRM file's bytes → its rest hierarchy (``Character``); ValueError naming the
    file when it is no GLB or has no nodes."""
    if data[:4] != b"glTF":
        raise ValueError(f"{name}: expected a GLB or VRM file (binary glTF), got {data[:4]!r}")
    try:
        gltf = pygltflib.GLTF2.load_from_bytes(data)
    except Exception as exc:  # pygltflib raises whatever its parser meets
        raise ValueError(f"{name}: not a readable GLB: {exc}") from exc
    m = len(gltf.nodes)
    if m == 0:
        raise ValueError(f"{name}: expected a character with nodes, got none")
    parents = np.full(m, -1)
    for i, node in enumerate(gltf.nodes):
        for c in node.children or []:
            if not 0 <= c < m or parents[c] != -1:
                raise ValueError(f"{name}: node {i} has an invalid child {c}")
            parents[c] = i
    trs = [_trs(n) for n in gltf.nodes]
    t, r, s = (np.stack([x[i] for x in trs]) for i in range(3))
    local = _matrices(t, r, s)
    order: list[int] = []
    stack = [i for i in range(m) if parents[i] == -1][::-1]
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend((gltf.nodes[i].children or [])[::-1])
    if len(order) != m:
        raise ValueError(f"{name}: the node hierarchy has a cycle")
    world = local.copy()
    for i in order:
        if parents[i] >= 0:
            world[i] = world[parents[i]] @ local[i]
    skin_joints = frozenset(j for skin in gltf.skins for j in skin.joints)
    names = tuple(n.name or f"node{i}" for i, n in enumerate(gltf.nodes))
    return Character(
        name=name, data=bytes(data), node_names=names, parents=parents, rest_translations=t,
        rest_rotations=r, rest_scales=s, rest_world=world, order=np.array(order),
        skin_joints=skin_joints, vrm_bones=_vrm_bones(gltf, m),
    )  # fmt: skip


# --- the bone map -----------------------------------------------------------------------------


def _normal(name: str) -> str:
    """A bone name as compared: lower case, without a Mixamo / rigify DEF- / ORG- prefix."""
    return _PREFIX.sub("", name.strip().lower())


def _preset_map(character: Character, rig: Rig) -> dict[str, int]:
    """Our joint → node for the nodes named after a preset's humanoid bones. Where several
    nodes share a name, skin joints first, then the unprefixed (or ``DEF-``) one."""
    table = HUMANOID[rig] if rig != "xnect" else {j: j for j in JOINT_NAMES}
    by_name: dict[str, list[int]] = {}
    for i, n in enumerate(character.node_names):
        by_name.setdefault(_normal(n), []).append(i)

    def rank(i: int) -> tuple[int, int]:
        low = character.node_names[i].lower()
        return (i not in character.skin_joints, 2 if low.startswith("org") else 0)

    out = {}
    for joint, bone in table.items():
        found = by_name.get(bone.lower())
        if found:
            out[joint] = min(found, key=rank)
    return out


def _joint_of(key: str) -> str | None:
    """A bone-map key (our joint name, a VRM / Unity humanoid bone name; any case) → our
    joint, or None."""
    low = key.strip().lower()
    for j in JOINT_NAMES:
        if j == low:
            return j
    for vrm, j in _VRM_TO_JOINT.items():
        if vrm.lower() == low:
            return j
    return None


def parse_bone_map(text: str, source: str = "bone map") -> dict[str, str]:
    """A bone-map JSON (an object: humanoid bone or our joint name → the character's bone
    name) → dict; ValueError saying what was expected."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: expected JSON, got an error: {exc}") from exc
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in data.items()
    ):
        raise ValueError(f"{source}: expected a JSON object of bone name → bone name")
    return dict(data)


def _user_map(character: Character, bone_map: Mapping[str, str]) -> dict[str, int]:
    """The user's map → our joint → node; ValueError naming an unknown key or bone."""
    exact = {n: i for i, n in enumerate(character.node_names)}
    folded = {n.lower(): i for i, n in enumerate(character.node_names)}
    out = {}
    for key, bone in bone_map.items():
        joint = _joint_of(key)
        if joint is None:
            raise ValueError(
                f"bone map: {key!r} is no humanoid bone: expected a VRM humanoid name "
                f"({', '.join(VRM_REQUIRED[:3])}, …) or one of our joints"
            )
        node = exact.get(bone, folded.get(bone.lower()))
        if node is None:
            raise ValueError(f"bone map: {key!r} → {bone!r}: {character.name} has no such bone")
        out[joint] = node
    return out


def _descends(parents: np.ndarray, node: int, ancestor: int) -> bool:
    while node >= 0:
        if node == ancestor:
            return True
        node = int(parents[node])
    return False


def humanoid_map(character: Character, bone_map: Mapping[str, str] | None = None) -> dict[str, int]:
    """Our joint name → the character's node for its humanoid bones (module doc): of the VRM
    extension and the presets' names, the one that covers the most required bones (the
    extension first); ``bone_map``'s entries (humanoid or our joint name → bone name) go over
    it. ValueError, one line,
    naming the required bones still missing and what was tried."""
    vrm = {_VRM_TO_JOINT[b]: n for b, n in character.vrm_bones.items() if b in _VRM_TO_JOINT}
    maps = [vrm, *(_preset_map(character, rig) for rig in NAME_PRESETS)]
    found = max(maps, key=lambda m: (sum(j in m for j in REQUIRED), len(m)))  # first of ties
    tried = f"the {', '.join(NAME_PRESETS)} bone names"
    if character.vrm_bones:
        tried = f"the VRM humanoid extension, {tried}"
    if bone_map:
        found = {**found, **_user_map(character, bone_map)}
        tried += " and the bone map"
    missing = [HUMANOID["vrm"][j] for j in REQUIRED if j not in found]
    if missing:
        raise ValueError(
            f"{character.name}: no humanoid skeleton: missing {len(missing)} of "
            f"{len(REQUIRED)} required bones: {', '.join(missing)} (tried {tried}; give a "
            "bone map JSON of humanoid bone → your bone name)"
        )
    twice = {n for n in found.values() if list(found.values()).count(n) > 1}
    if twice:
        names = sorted(character.node_names[n] for n in twice)
        raise ValueError(f"{character.name}: bones mapped to two humanoid bones: {names}")
    hips = found["pelvis"]
    outside = [character.node_names[n] for n in found.values()
               if not _descends(character.parents, n, hips)]  # fmt: skip
    if outside:
        raise ValueError(
            f"{character.name}: humanoid bones not below the hips "
            f"({character.node_names[hips]}): {', '.join(outside)}"
        )
    return {j: found[j] for j in JOINT_NAMES if j in found}


# --- the pose ---------------------------------------------------------------------------------


def world_rotations(rotations: np.ndarray) -> np.ndarray:
    """(N, J, 4) x, y, z, w (root: world; others: parent-relative) → (N, J, 3, 3) each
    joint's world rotation (our rest rotations are the identity)."""
    n, j = rotations.shape[:2]
    local = Rotation.from_quat(rotations.reshape(-1, 4)).as_matrix().reshape(n, j, 3, 3)
    glob = local.copy()
    for k in range(1, j):
        glob[:, k] = glob[:, PARENTS[k]] @ local[:, k]
    return glob


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation (3, 3) taking direction ``a`` (3,) onto direction ``b`` (3,)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return np.asarray(Rotation.from_rotvec(np.pi * axis / np.linalg.norm(axis)).as_matrix())
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _frame(up: np.ndarray, left: np.ndarray) -> np.ndarray:
    """(3, 3) columns left, up, forward from an up and a roughly-left direction."""
    y = up / np.linalg.norm(up)
    x = left - (left @ y) * y
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def rest_alignment(
    ours: np.ndarray, theirs: np.ndarray, joints: Mapping[str, int]
) -> dict[str, np.ndarray]:
    """Our rest joints (J, 3) and the character's rest node positions (M, 3), with the map
    (our joint → node) → our joint → A (3, 3), the world rotation that takes the character's
    rest bone onto ours (module doc)."""
    ix = {n: i for i, n in enumerate(JOINT_NAMES)}

    def left_up(p: np.ndarray, at: Mapping[str, int]) -> np.ndarray:
        return _frame(p[at["head"]] - p[at["pelvis"]], p[at["left_hip"]] - p[at["right_hip"]])

    base = left_up(ours, ix) @ left_up(theirs, joints).T
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(JOINT_NAMES):
        if name not in joints:
            continue
        parent = PARENTS[j]
        while parent >= 0 and JOINT_NAMES[parent] not in out:
            parent = PARENTS[parent]
        align = out[JOINT_NAMES[parent]] if parent >= 0 else base
        child = _CHILD.get(name) if name != "pelvis" else None
        while child is not None and child not in joints:
            child = _CHILD.get(child)
        if child is not None:
            d_ours = ours[ix[child]] - ours[j]
            d_theirs = base @ (theirs[joints[child]] - theirs[joints[name]])
            if min(np.linalg.norm(d_ours), np.linalg.norm(d_theirs)) > 1e-6:
                align = swing(d_theirs, d_ours) @ base
        out[name] = align
    return out


def _leg(p: np.ndarray, at: Mapping[str, int]) -> float:
    """Hip → knee → ankle length, mean of both sides, of positions p (·, 3)."""
    sides = [
        np.linalg.norm(p[at[f"{s}_knee"]] - p[at[f"{s}_hip"]])
        + np.linalg.norm(p[at[f"{s}_ankle"]] - p[at[f"{s}_knee"]])
        for s in ("left", "right")
    ]
    return float(sum(sides) / 2.0)


def _pose(
    character: Character, targets: Mapping[int, np.ndarray], hips: int, hips_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward kinematics of the character over N frames: ``targets`` node → (N, 3, 3) world
    rotation, the hips node at ``hips_world`` (N, 3); every other node keeps its rest local
    transform. → world rotations (N, M, 3, 3), world positions (N, M, 3) and the hips'
    translation in its parent's space (N, 3)."""
    n, m = hips_world.shape[0], character.nodes
    local_r = Rotation.from_quat(character.rest_rotations).as_matrix()
    rest_lin = character.rest_world[:, :3, :3]
    scale = np.linalg.norm(rest_lin, axis=1)  # (M, 3) world scale of each axis
    rot = np.empty((n, m, 3, 3))
    pos = np.empty((n, m, 3))
    hips_local = np.zeros((n, 3))
    for i in character.order:
        p = int(character.parents[i])
        if p < 0:
            rot[:, i] = rest_lin[i] / scale[i]
            pos[:, i] = character.rest_world[i, :3, 3]
        else:
            rot[:, i] = rot[:, p] @ local_r[i]
            lin = rot[:, p] * scale[p]
            pos[:, i] = pos[:, p] + lin @ character.rest_translations[i]
        if i in targets:
            rot[:, i] = targets[i]
        if i == hips:
            pos[:, i] = hips_world
            if p >= 0:
                inv = np.linalg.inv(rot[:, p] * scale[p])
                hips_local = np.einsum("nij,nj->ni", inv, hips_world - pos[:, p])
            else:
                hips_local = hips_world.copy()
    return rot, pos, hips_local


def _rest_floor(character: Character, joints: Mapping[str, int]) -> float:
    """The floor's height under the character at rest: y = 0 where its foot joints stand
    just above it (every avatar format's convention), else its lowest foot joint."""
    low = min(character.rest_positions()[joints[f], 1] for f in _FEET if f in joints)
    return 0.0 if 0.0 <= low <= _STANDING else float(low)


def _continuous(q: np.ndarray) -> np.ndarray:
    """(N, K, 4) quaternions, signs flipped so each is in the previous one's hemisphere."""
    step = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)  # (N-1, K)
    signs = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(step, axis=0)])
    return q * signs[..., None]


def retarget(
    person: PersonMotion, character: Character, humanoid: Mapping[str, int] | None = None
) -> RetargetedMotion:
    """A person's motion on the character's mapped nodes (module doc). ``humanoid``: our
    joint → node (``humanoid_map``'s; found from the character when None)."""
    joints = dict(humanoid) if humanoid is not None else humanoid_map(character)
    missing = [j for j in REQUIRED if j not in joints]
    if missing:
        raise ValueError(f"retarget: the humanoid map lacks {', '.join(missing)}")
    ix = {n: i for i, n in enumerate(JOINT_NAMES)}
    ours_rest = rest_world_positions(person.rest_offsets)
    theirs_rest = character.rest_positions()
    align = rest_alignment(ours_rest, theirs_rest, joints)
    q_ours = world_rotations(person.rotations)
    rest_rot = character.rest_world[:, :3, :3] / np.linalg.norm(
        character.rest_world[:, :3, :3], axis=1, keepdims=True
    )
    targets = {node: q_ours[:, ix[j]] @ (align[j] @ rest_rot[node]) for j, node in joints.items()}
    scale = _leg(theirs_rest, joints) / person.leg_length
    hips = joints["pelvis"]
    # The legs' pivot (the hip joints' midpoint) follows ours, scaled; the hips node sits
    # where the character's own pelvis puts it from there.
    ours_mid = rest_world_positions(person.rest_offsets)[[ix["left_hip"], ix["right_hip"]]]
    ours_mid = person.root_positions + q_ours[:, 0] @ ours_mid.mean(axis=0)
    theirs_mid = theirs_rest[[joints["left_hip"], joints["right_hip"]]].mean(axis=0)
    root = scale * ours_mid - q_ours[:, 0] @ (align["pelvis"] @ (theirs_mid - theirs_rest[hips]))
    _, pos, _ = _pose(character, targets, hips, root)
    floor = _rest_floor(character, joints)
    soles = np.stack(
        [pos[:, joints[f], 1] - (theirs_rest[joints[f], 1] - floor) for f in _FEET if f in joints]
    )
    offset = -float(soles.min())
    root = root + np.array([0.0, offset, 0.0])
    rot, pos, hips_local = _pose(character, targets, hips, root)
    nodes = np.array(list(joints.values()))
    parents = character.parents[nodes]
    local = rot[:, nodes]
    has_parent = parents >= 0
    local[:, has_parent] = np.swapaxes(rot[:, parents[has_parent]], -1, -2) @ local[:, has_parent]
    quats = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_quat().reshape(-1, nodes.size, 4)
    return RetargetedMotion(
        person=person.id, times=np.arange(person.frames) / person.fps, nodes=nodes,
        joints=tuple(joints), rotations=_continuous(quats), hips=hips,
        translations=hips_local, positions=pos[:, nodes], scale=float(scale),
        floor_offset=offset,
    )  # fmt: skip


# --- writing ----------------------------------------------------------------------------------


def choose_person(people: Sequence[PersonMotion] | PersonMotion, person: int | None = None
                  ) -> PersonMotion:  # fmt: skip
    """The person to put on the character: the one with id ``person``, or by default the one
    seen in the most frames. ValueError naming the ids there are."""
    group = [people] if isinstance(people, PersonMotion) else list(people)
    if not group:
        raise ValueError("retarget: expected at least one person's motion, got none")
    if person is None:
        return max(group, key=lambda p: int(p.seen.sum()))
    for p in group:
        if p.id == person:
            return p
    raise ValueError(f"person: expected one of the ids {[p.id for p in group]}, got {person}")


def _add_accessor(gltf: pygltflib.GLTF2, blob: bytearray, data: np.ndarray, kind: str,
                  bounds: bool = False) -> int:  # fmt: skip
    """Append float32 ``data`` to the blob in a bufferView of its own → the accessor's index."""
    blob.extend(b"\0" * (-len(blob) % 4))
    raw = np.ascontiguousarray(data, dtype="<f4")
    gltf.bufferViews.append(
        pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=raw.nbytes)
    )
    blob.extend(raw.tobytes())
    flat = raw.reshape(raw.shape[0], -1)
    gltf.accessors.append(
        pygltflib.Accessor(
            bufferView=len(gltf.bufferViews) - 1, componentType=pygltflib.FLOAT,
            count=int(raw.shape[0]), type=kind,
            min=flat.min(axis=0).tolist() if bounds else None,
            max=flat.max(axis=0).tolist() if bounds else None,
        )
    )  # fmt: skip
    return len(gltf.accessors) - 1


def motion_glb(character: Character, motion: RetargetedMotion) -> bytes:
    """The character's GLB with ``motion`` as its first animation (its other animations
    after it; everything else as it was)."""
    gltf = pygltflib.GLTF2.load_from_bytes(character.data)
    blob = bytearray(gltf.binary_blob() or b"")
    if not gltf.buffers:
        gltf.buffers.append(pygltflib.Buffer(byteLength=0))
    elif gltf.buffers[0].uri is not None:
        raise ValueError(f"{character.name}: expected a GLB whose first buffer is its own")
    for k in [*motion.nodes.tolist(), motion.hips]:
        node = gltf.nodes[k]
        if node.matrix is not None:  # animated nodes carry TRS only
            node.translation = character.rest_translations[k].tolist()
            node.rotation = character.rest_rotations[k].tolist()
            node.scale = character.rest_scales[k].tolist()
            node.matrix = None
    times = _add_accessor(gltf, blob, motion.times, pygltflib.SCALAR, bounds=True)
    samplers, channels = [], []
    for k, node in enumerate(motion.nodes.tolist()):
        out = _add_accessor(gltf, blob, motion.rotations[:, k], pygltflib.VEC4)
        samplers.append(pygltflib.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
        target = pygltflib.AnimationChannelTarget(node=node, path="rotation")
        channels.append(pygltflib.AnimationChannel(sampler=len(samplers) - 1, target=target))
    out = _add_accessor(gltf, blob, motion.translations, pygltflib.VEC3)
    samplers.append(pygltflib.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
    target = pygltflib.AnimationChannelTarget(node=motion.hips, path="translation")
    channels.append(pygltflib.AnimationChannel(sampler=len(samplers) - 1, target=target))
    blob.extend(b"\0" * (-len(blob) % 4))
    gltf.buffers[0].byteLength = len(blob)
    gltf.set_binary_blob(bytes(blob))
    anim = pygltflib.Animation(name=f"xnect person {motion.person}", samplers=samplers,
                               channels=channels)  # fmt: skip
    gltf.animations = [anim, *gltf.animations]
    return b"".join(gltf.save_to_bytes())


def retarget_glb(
    people: Sequence[PersonMotion] | PersonMotion,
    character_bytes: bytes,
    name: str,
    bone_map: Mapping[str, str] | None = None,
    person: int | None = None,
) -> bytes:
    """The character file (GLB / VRM bytes, ``name`` for messages) with one person's motion
    (``choose_person``) on its own bones, as GLB bytes. ValueError (one line) for a file
    that is no GLB, has no humanoid, or a bad bone map."""
    character = read_character(character_bytes, name)
    chosen = choose_person(people, person)
    return motion_glb(character, retarget(chosen, character, humanoid_map(character, bone_map)))


def write_retargeted(
    path: Path,
    people: Sequence[PersonMotion] | PersonMotion,
    character_bytes: bytes,
    name: str,
    bone_map: Mapping[str, str] | None = None,
    person: int | None = None,
) -> Path:
    """``retarget_glb`` written to ``path`` atomically (nothing is written when it fails)."""
    data = retarget_glb(people, character_bytes, name, bone_map, person)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path
