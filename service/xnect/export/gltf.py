"""GLB (glTF 2.0, binary) animation of tracked people: one file, each person an animated,
skinned armature standing on the floor.

What a file holds, per person (``person_<id>``; people in id order):

- a node ``person_<id>``, the armature's root, at the world origin with no transform; under it
  the rig's joint nodes (``xnect.skeleton`` order and hierarchy, named by ``bone_names(rig)``),
  each joint's rest translation its T-pose offset from its parent (``rest_offsets``), the
  hips' ``(0, h, 0)`` with h the rest height that puts the lowest rest joint on the floor;
  every rest rotation is the identity (the standard humanoid T-pose: facing +Z, left at +X);
- a skin ``person_<id>`` over those joints, inverse bind matrices from that rest pose;
- a node ``person_<id>_body`` with a small skinned mesh (a box along each bone, bound rigidly
  to the joint the bone leaves, and a head cube), so that a viewer shows the figure; it is a
  root node of the scene, as glTF wants of skinned meshes;
- in the file's one animation (``ANIMATION``), the person's channels: LINEAR samplers, keys at
  ``(first_frame + k) / fps`` seconds for k = 0 … N − 1 (the person's own frames in the clip:
  someone who enters later starts later), a translation channel on the hips
  (``root_positions``) and a rotation channel on every joint (``rotations``: the hips' in the
  world frame, the others parent-relative);
- the root node's extras: the person's id, first frame, frame count and, where measured, the
  feet's contact probabilities (``contacts``: lists ``left`` and ``right``, one value a frame).

One animation for everyone, not one per person: viewers play one animation at a time, and
Blender's importer makes only the first animation the armatures' action (the others go to
muted NLA tracks), so people in animations of their own would stand still there.

Axes and units are ``PersonMotion``'s: metres, Y up, the floor at y = 0. The scene's and the
animation's extras hold the clip's frame rate (``fps``), which glTF itself does not record.

``GltfBuilder`` is the part the writers share (``vrma.py`` uses it too): the binary chunk with
its buffer views and accessors, the joint hierarchy, an animation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pygltflib as gl

from xnect.export.motion import PersonMotion, rest_world_positions
from xnect.export.rigs import DEFAULT_RIG, Rig, bone_names
from xnect.files import atomic_path
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

BONE_WIDTH = 0.05  # metres: the side of each bone's box
HEAD_SIZE = 0.2  # metres: the side of the head's cube
ANIMATION = "motion"  # the name of the file's one animation
PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.90, 0.25, 0.20), (0.20, 0.55, 0.90), (0.25, 0.75, 0.30), (0.95, 0.65, 0.10),
    (0.65, 0.30, 0.85), (0.10, 0.75, 0.75), (0.90, 0.35, 0.65), (0.55, 0.55, 0.15),
)  # fmt: skip
"""Linear RGB base colours of the people's meshes, by position in the file (cycled)."""

_COMPONENT = {
    np.dtype(np.float32): gl.FLOAT,
    np.dtype(np.uint8): gl.UNSIGNED_BYTE,
    np.dtype(np.uint16): gl.UNSIGNED_SHORT,
    np.dtype(np.uint32): gl.UNSIGNED_INT,
}
_TYPE = {(): gl.SCALAR, (3,): gl.VEC3, (4,): gl.VEC4, (4, 4): gl.MAT4}


def animation_times(first_frame: int, frames: int, fps: float) -> np.ndarray:
    """Key times (frames,) in seconds: ``(first_frame + k) / fps``, k = 0 … frames − 1."""
    if not fps > 0:
        raise ValueError(f"fps: expected > 0, got {fps}")
    return (first_frame + np.arange(frames, dtype=np.float64)) / fps


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, ..., 4) x, y, z, w → the same rotations, normalised, each frame's
    sign chosen so that it is within 90° (in 4D) of the frame before: linear keys between them
    then take the short way round."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    dots = np.einsum("n...i,n...i->n...", q[1:], q[:-1])
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    out = q.copy()
    out[1:] *= flips[..., None]
    return out


def rest_translations(rest_offsets: np.ndarray) -> np.ndarray:
    """The joints' rest node translations (J, 3), metres: the T-pose offsets, the root's
    ``(0, h, 0)`` with h the height that puts the lowest rest joint (the toes) on the floor."""
    out = np.array(rest_offsets, dtype=np.float64, copy=True)
    out[0] = (0.0, -rest_world_positions(rest_offsets)[:, 1].min(), 0.0)
    return out


@dataclass(frozen=True)
class BoxMesh:
    """A triangle mesh of boxes, each bound rigidly to one joint. positions, normals: (V, 3)
    metres / unit vectors; joints: (V,) the joint each vertex follows; indices: (T·3,)."""

    positions: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    indices: np.ndarray


def _box(
    center: np.ndarray, axes: np.ndarray, half: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box: centre (3,), axes (3, 3) orthonormal rows a0, a1, a2 (a0 × a1 = a2), half sizes
    (3,) → positions (24, 3), normals (24, 3), indices (36,); faces counter-clockwise seen
    from outside."""
    pos: list[np.ndarray] = []
    nor: list[np.ndarray] = []
    idx: list[int] = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3  # a_i × a_j = a_k
        for sign in (1.0, -1.0):
            n = sign * axes[k]
            e1, e2 = (axes[i], axes[j]) if sign > 0 else (axes[j], axes[i])
            h1, h2 = (half[i], half[j]) if sign > 0 else (half[j], half[i])
            c = center + n * half[k]
            base = len(pos)
            pos += [
                c + s1 * h1 * e1 + s2 * h2 * e2 for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1))
            ]
            nor += [n] * 4
            idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return np.array(pos), np.array(nor), np.array(idx)


def bone_boxes(rest_world: np.ndarray, width: float = BONE_WIDTH,
               head: float = HEAD_SIZE) -> BoxMesh:  # fmt: skip
    """The figure's mesh in the rest pose: rest_world (J, 3) joint positions, metres → a box
    ``width`` thick along every bone (parent joint → joint, bound to the parent) and a cube of
    side ``head`` over the head joint (bound to it)."""
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        d = rest_world[j] - rest_world[p]
        length = float(np.linalg.norm(d))
        if length < 1e-6:
            continue
        d = d / length
        helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        u = np.cross(d, helper)
        u /= np.linalg.norm(u)
        axes = np.stack([d, u, np.cross(d, u)])
        half = np.array([length / 2, width / 2, width / 2])
        parts.append((*_box((rest_world[j] + rest_world[p]) / 2, axes, half), p))
    h = JOINT_NAMES.index("head")
    centre = rest_world[h] + np.array([0.0, head / 2 - 0.02, 0.01])
    parts.append((*_box(centre, np.eye(3), np.full(3, head / 2)), h))
    offsets = np.cumsum([0] + [len(pos) for pos, _, _, _ in parts])
    return BoxMesh(
        positions=np.concatenate([pos for pos, _, _, _ in parts]),
        normals=np.concatenate([nor for _, nor, _, _ in parts]),
        joints=np.concatenate([np.full(len(pos), j) for pos, _, _, j in parts]),
        indices=np.concatenate(
            [idx + o for (_, _, idx, _), o in zip(parts, offsets, strict=False)]
        ),
    )


@dataclass
class GltfBuilder:
    """A glTF document being built with pygltflib: the objects in ``gltf``, the binary chunk
    in ``blob`` (one buffer view per accessor, each 4-byte aligned)."""

    gltf: gl.GLTF2 = field(
        default_factory=lambda: gl.GLTF2(asset=gl.Asset(version="2.0", generator="xnect"))
    )
    blob: bytearray = field(default_factory=bytearray)

    def accessor(self, array: np.ndarray, *, target: int | None = None,
                 bounds: bool = False) -> int:  # fmt: skip
        """Append ``array`` (count, *element shape): float32 / uint8 / uint16 / uint32,
        element () SCALAR, (3,) VEC3, (4,) VEC4, (4, 4) MAT4 given row-major (written
        column-major, as glTF stores matrices) → the accessor's index. bounds: record min
        and max (glTF wants them on POSITION and animation inputs)."""
        array = np.ascontiguousarray(array)
        kind, component = _TYPE.get(array.shape[1:]), _COMPONENT.get(array.dtype)
        if kind is None or component is None:
            raise ValueError(
                f"accessor: expected (count,), (count, 3|4) or (count, 4, 4) of float32 or "
                f"uint8/16/32, got {array.shape} {array.dtype}"
            )
        data = array.transpose(0, 2, 1) if kind == gl.MAT4 else array
        self.blob += b"\0" * (-len(self.blob) % 4)
        view = gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=data.nbytes,
                             target=target)  # fmt: skip
        self.blob += np.ascontiguousarray(data).tobytes()
        self.gltf.bufferViews.append(view)
        acc = gl.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component,
                          count=int(array.shape[0]), type=kind)  # fmt: skip
        if bounds:
            flat = array.reshape(array.shape[0], -1)
            acc.min = [_number(v) for v in flat.min(axis=0)]
            acc.max = [_number(v) for v in flat.max(axis=0)]
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def node(self, node: gl.Node) -> int:
        self.gltf.nodes.append(node)
        return len(self.gltf.nodes) - 1

    def joint_nodes(self, names: Sequence[str], translations: np.ndarray) -> list[int]:
        """The skeleton's joints as nodes (J names, rest translations (J, 3) metres, identity
        rest rotations), children linked by ``PARENTS`` → their node indices, joint order;
        the root's (the first) is not anyone's child yet."""
        index = [
            self.node(gl.Node(name=name, translation=[float(v) for v in t]))
            for name, t in zip(names, translations, strict=True)
        ]
        for j in range(1, NUM_JOINTS):
            self.gltf.nodes[index[PARENTS[j]]].children.append(index[j])
        return index

    def animation(self, name: str, extras: dict[str, object] | None = None) -> gl.Animation:
        """A new, empty animation (appended to the document) for ``keys`` to fill."""
        anim = gl.Animation(name=name, extras=extras or {})
        self.gltf.animations.append(anim)
        return anim

    def keys(self, anim: gl.Animation, times: np.ndarray, translation: tuple[int, np.ndarray],
             rotations: Sequence[tuple[int, np.ndarray]]) -> None:  # fmt: skip
        """Channels of ``anim`` with LINEAR keys at ``times`` (N,) seconds: translation =
        (node, (N, 3) metres), rotations = [(node, (N, 4) x, y, z, w), ...]."""
        t = self.accessor(times.astype(np.float32), bounds=True)
        targets = [(translation[0], "translation", translation[1])]
        targets += [(node, "rotation", q) for node, q in rotations]
        for node, path, values in targets:
            out = self.accessor(values.astype(np.float32))
            anim.samplers.append(gl.AnimationSampler(input=t, output=out, interpolation="LINEAR"))
            target = gl.AnimationChannelTarget(node=node, path=path)
            anim.channels.append(gl.AnimationChannel(sampler=len(anim.samplers) - 1, target=target))

    def to_bytes(self, roots: Sequence[int], extras: dict[str, object] | None = None) -> bytes:
        """The GLB: one scene of the ``roots`` nodes, the blob as its binary chunk."""
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.gltf.scenes = [gl.Scene(nodes=list(roots), extras=extras or {})]
        self.gltf.scene = 0
        self.gltf.buffers = [gl.Buffer(byteLength=len(self.blob))]
        self.gltf.set_binary_blob(bytes(self.blob))
        return b"".join(self.gltf.save_to_bytes())


def _number(v: np.generic) -> float | int:
    return int(v) if np.issubdtype(type(v), np.integer) else float(v)


def clip_fps(people: Sequence[PersonMotion], fps: float | None = None) -> float:
    """The clip's frame rate: ``fps`` if given (> 0), else the people's (they must agree)."""
    if fps is not None:
        if not fps > 0:
            raise ValueError(f"fps: expected > 0, got {fps}")
        return float(fps)
    rates = sorted({p.fps for p in people})
    if len(rates) != 1:
        raise ValueError(f"fps: the people's frame rates differ ({rates}); pass fps")
    return rates[0]


def _add_person(b: GltfBuilder, person: PersonMotion, names: Sequence[str], fps: float,
                colour: tuple[float, float, float], anim: gl.Animation) -> list[int]:  # fmt: skip
    """One person's armature, skin, mesh and channels of ``anim`` → its scene root nodes."""
    tag = f"person_{person.id}"
    rest = rest_translations(person.rest_offsets)
    joints = b.joint_nodes(names, rest)
    extras: dict[str, object] = {"person": person.id, "first_frame": person.first_frame,
                                 "frames": person.frames}  # fmt: skip
    if person.contacts is not None:
        extras["contacts"] = {side: [round(float(c), 3) for c in person.contacts[:, k]]
                              for k, side in enumerate(("left", "right"))}  # fmt: skip
    root = b.node(gl.Node(name=tag, children=[joints[0]], extras=extras))
    rest_world = rest_world_positions(person.rest_offsets) + rest[0]
    ibm = np.tile(np.eye(4, dtype=np.float32), (NUM_JOINTS, 1, 1))
    ibm[:, :3, 3] = -rest_world
    b.gltf.skins.append(gl.Skin(name=tag, joints=joints, skeleton=joints[0],
                                inverseBindMatrices=b.accessor(ibm)))  # fmt: skip
    boxes = bone_boxes(rest_world)
    v = len(boxes.joints)
    attrs = gl.Attributes(
        POSITION=b.accessor(boxes.positions.astype(np.float32), target=gl.ARRAY_BUFFER,
                            bounds=True),
        NORMAL=b.accessor(boxes.normals.astype(np.float32), target=gl.ARRAY_BUFFER),
        JOINTS_0=b.accessor(np.pad(boxes.joints[:, None], ((0, 0), (0, 3))).astype(np.uint8),
                            target=gl.ARRAY_BUFFER),
        WEIGHTS_0=b.accessor(np.tile(np.array([1, 0, 0, 0], np.float32), (v, 1)),
                             target=gl.ARRAY_BUFFER),
    )  # fmt: skip
    b.gltf.materials.append(gl.Material(
        name=tag, pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorFactor=[*colour, 1.0], metallicFactor=0.0, roughnessFactor=0.7),
    ))  # fmt: skip
    indices = b.accessor(boxes.indices.astype(np.uint16), target=gl.ELEMENT_ARRAY_BUFFER)
    prim = gl.Primitive(attributes=attrs, indices=indices, material=len(b.gltf.materials) - 1)
    b.gltf.meshes.append(gl.Mesh(name=f"{tag}_body", primitives=[prim]))
    body = b.node(gl.Node(name=f"{tag}_body", mesh=len(b.gltf.meshes) - 1,
                          skin=len(b.gltf.skins) - 1))  # fmt: skip
    rotations = continuous_quaternions(person.rotations)
    b.keys(
        anim, animation_times(person.first_frame, person.frames, fps),
        (joints[0], person.root_positions),
        [(joints[j], rotations[:, j]) for j in range(NUM_JOINTS)],
    )  # fmt: skip
    return [root, body]


def glb_bytes(people: Sequence[PersonMotion], rig: Rig = DEFAULT_RIG, *,
              fps: float | None = None) -> bytes:  # fmt: skip
    """The people (module doc) as one GLB file's bytes, bones named by the ``rig`` preset.
    fps: the clip's frame rate for the key times (default the people's own, which must
    agree). ValueError for no people or an unknown rig."""
    if not people:
        raise ValueError("people: expected at least one person to write, got none")
    names = bone_names(rig)
    rate = clip_fps(people, fps)
    b = GltfBuilder()
    anim = b.animation(ANIMATION, extras={"fps": rate})
    roots: list[int] = []
    for k, person in enumerate(sorted(people, key=lambda p: p.id)):
        roots += _add_person(b, person, names, rate, PALETTE[k % len(PALETTE)], anim)
    return b.to_bytes(roots, extras={"fps": rate, "rig": rig})


def write_glb(people: Sequence[PersonMotion], path: Path, rig: Rig = DEFAULT_RIG, *,
              fps: float | None = None) -> Path:  # fmt: skip
    """``glb_bytes`` written to ``path`` whole or not at all (``atomic_path``) → path."""
    data = glb_bytes(people, rig, fps=fps)
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(data)
    return Path(path)
