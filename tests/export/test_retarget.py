"""Retargeting onto a character no one here made: Blender's own human meta-rig (the rigify
add-on), skinned and exported as GLB by Blender's glTF exporter, in its own rest (arms about
28° down, Blender's bone rolls), with its arms raised to a T-pose and lowered further; the
result imported back by Blender's glTF importer and its posed bones compared with ours. Also
the bone maps (rigify, Mixamo, VRM 1.0 / 0.x names), the Khronos validator on the output, and
the one-line error of a character without a humanoid."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib
import pytest
from _support.motions import walker_motions
from xnect.export.motion import PersonMotion, joint_positions, rest_world_positions
from xnect.export.retarget import (
    REQUIRED,
    Character,
    choose_person,
    humanoid_map,
    read_character,
    retarget,
    retarget_glb,
    write_retargeted,
)
from xnect.export.rigs import HUMANOID, VRM_REQUIRED, bone_names
from xnect.skeleton import JOINT_NAMES, PARENTS

HERE = Path(__file__).resolve().parent
JS = HERE.parent / "js"
BLENDER = shutil.which("blender") or ("/usr/bin/blender" if Path("/usr/bin/blender").is_file()
                                      else None)  # fmt: skip
needs_blender = pytest.mark.skipif(BLENDER is None, reason="Blender is not installed (apt)")
IX = {n: i for i, n in enumerate(JOINT_NAMES)}
COMPARED = ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
            "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
            "right_wrist", "head")  # fmt: skip
BONES = [(j, c) for j, c in (
    ("spine", "chest"), ("chest", "neck"), ("neck", "head"),
    *((f"{s}_{a}", f"{s}_{b}") for s in ("left", "right") for a, b in (
        ("clavicle", "shoulder"), ("shoulder", "elbow"), ("elbow", "wrist"),
        ("hip", "knee"), ("knee", "ankle"), ("ankle", "toe"))),
)]  # fmt: skip
FEET = ("left_ankle", "right_ankle", "left_toe", "right_toe")
VARIANTS = {"as made": 0.0, "T-pose": -28.0, "deep A-pose": 20.0}  # arms down, degrees


def _blender(script: str, *args: str) -> None:
    assert BLENDER is not None
    env = {**os.environ, "PATH": f"/usr/bin:{os.environ.get('PATH', '')}"}  # Debian's python
    subprocess.run(
        [BLENDER, "-b", "--factory-startup", "--python", str(HERE / script), "--", *args],
        check=True, capture_output=True, timeout=300, env=env,
    )  # fmt: skip


def _blender_pose(glb: Path, fps: float) -> dict[str, Any]:
    """Blender's import of ``glb``: bone names, moved bones, frame range, heads per frame."""
    out = glb.with_suffix(".json")
    _blender("retarget_blender_pose.py", str(glb), str(out), str(fps))
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def _gltf_axes(blender: np.ndarray) -> np.ndarray:
    """Blender's Z-up (x, y, z) → glTF's Y-up (x, z, −y)."""
    return np.stack([blender[..., 0], blender[..., 2], -blender[..., 1]], axis=-1)


@pytest.fixture(scope="module")
def walkers() -> list[PersonMotion]:
    return walker_motions()


@pytest.fixture(scope="module")
def metarigs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """Blender's human meta-rig as Blender exports it, per arm variant (``VARIANTS``)."""
    if BLENDER is None:
        pytest.skip("Blender is not installed (apt)")
    tmp = tmp_path_factory.mktemp("metarig")
    out = {}
    for name, down in VARIANTS.items():
        path = tmp / f"metarig_{down:+.0f}.glb"
        _blender("blender_metarig.py", str(path), "--arms-down", str(down))
        out[name] = path.read_bytes()
    return out


def _renamed(data: bytes, names: dict[str, str], extensions: dict[str, Any] | None = None,
             ) -> bytes:  # fmt: skip
    """The GLB with nodes renamed (old → new; the others kept) and top-level extensions
    added."""
    gltf = pygltflib.GLTF2.load_from_bytes(data)
    for node in gltf.nodes:
        node.name = names.get(node.name, node.name)
    if extensions:
        gltf.extensions = {**(gltf.extensions or {}), **extensions}
        gltf.extensionsUsed = [*(gltf.extensionsUsed or []), *extensions]
    return b"".join(gltf.save_to_bytes())


def _validate(path: Path) -> dict[str, Any]:
    if not (JS / "validate.mjs").is_file() or not (JS / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("tests/js is not installed (npm ci in tests/js)")
    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    out = subprocess.run(["node", str(JS / "validate.mjs"), str(path)], check=True,
                         capture_output=True, text=True, timeout=120).stdout  # fmt: skip
    report: dict[str, Any] = json.loads(out.splitlines()[0])
    return report


# --- the bone map -----------------------------------------------------------------------------


@needs_blender
def test_the_metarig_is_found_by_its_rigify_names(metarigs: dict[str, bytes]) -> None:
    character = read_character(metarigs["as made"], "metarig.glb")
    found = humanoid_map(character)
    named = {j: character.node_names[n] for j, n in found.items()}
    assert named == HUMANOID["rigify"]
    assert all(n in character.skin_joints for n in found.values())


@needs_blender
@pytest.mark.parametrize("prefix", ["mixamorig:", "mixamorig1:", "mixamorig_", ""])
def test_mixamo_names_with_any_prefix(metarigs: dict[str, bytes], prefix: str) -> None:
    rigify = read_character(metarigs["as made"], "metarig.glb")
    want = humanoid_map(rigify)
    renames = {HUMANOID["rigify"][j]: prefix + HUMANOID["mixamo"][j] for j in want}
    character = read_character(_renamed(metarigs["as made"], renames), "mixamo.glb")
    assert humanoid_map(character) == want


@needs_blender
@pytest.mark.parametrize("version", ["1.0", "0.x"])
def test_the_vrm_humanoid_extension(metarigs: dict[str, bytes], version: str) -> None:
    """Bone names no preset knows; the humanoid only in the VRM extension."""
    rigify = read_character(metarigs["as made"], "metarig.glb")
    want = humanoid_map(rigify)
    renames = {n: f"J_{i:03d}" for i, n in enumerate(rigify.node_names)}
    vrm = {j: HUMANOID["vrm"][j] for j in want}
    if version == "1.0":
        ext = {
            "VRMC_vrm": {
                "specVersion": "1.0",
                "meta": {"name": "metarig"},
                "humanoid": {"humanBones": {vrm[j]: {"node": n} for j, n in want.items()}},
            }
        }
    else:
        ext = {
            "VRM": {
                "specVersion": "0.0",
                "humanoid": {
                    "humanBones": [
                        {"bone": vrm[j], "node": n, "useDefaultValues": True}
                        for j, n in want.items()
                    ]
                },
            }
        }
    data = _renamed(metarigs["as made"], renames, ext)
    with pytest.raises(ValueError):  # the names alone say nothing
        humanoid_map(read_character(_renamed(metarigs["as made"], renames), "plain.glb"))
    assert humanoid_map(read_character(data, "avatar.vrm")) == want


@needs_blender
def test_no_humanoid_is_one_clear_line_and_a_bone_map_fixes_it(
    metarigs: dict[str, bytes], walkers: list[PersonMotion], tmp_path: Path
) -> None:
    rigify = read_character(metarigs["as made"], "metarig.glb")
    want = humanoid_map(rigify)
    renames = {n: f"bone_{i}" for i, n in enumerate(rigify.node_names)}
    data = _renamed(metarigs["as made"], renames)
    out = tmp_path / "out.glb"
    with pytest.raises(ValueError) as err:
        write_retargeted(out, walkers, data, "chain.glb")
    message = str(err.value)
    print(message)
    assert "\n" not in message and message.startswith("chain.glb: no humanoid")
    assert all(bone in message for bone in VRM_REQUIRED)
    assert "mixamo" in message and "rigify" in message and "bone map" in message
    assert list(tmp_path.iterdir()) == []  # nothing written, not even half
    bone_map = {HUMANOID["vrm"][j]: f"bone_{n}" for j, n in want.items() if j in REQUIRED}
    fixed = humanoid_map(read_character(data, "chain.glb"), bone_map)
    assert {j: fixed[j] for j in REQUIRED} == {j: want[j] for j in REQUIRED}
    write_retargeted(out, walkers, data, "chain.glb", bone_map)
    assert len(pygltflib.GLTF2.load_from_bytes(out.read_bytes()).animations) == 1
    with pytest.raises(ValueError, match="no such bone"):
        humanoid_map(read_character(data, "chain.glb"), {"hips": "nope"})
    with pytest.raises(ValueError, match="is no humanoid bone"):
        humanoid_map(read_character(data, "chain.glb"), {"tail": "bone_1"})


def test_a_single_cube_has_no_humanoid(walkers: list[PersonMotion]) -> None:
    """A GLB of one cube node (no skin, no bones): the error names all 15 bones."""
    gltf = pygltflib.GLTF2(
        scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(name="Cube")], scene=0
    )
    data = b"".join(gltf.save_to_bytes())
    with pytest.raises(ValueError, match=r"missing 15 of 15 required bones: hips, spine, head"):
        retarget_glb(walkers, data, "cube.glb")
    with pytest.raises(ValueError, match="expected a GLB or VRM file"):
        read_character(b'{"asset": {}}', "cube.gltf")


def test_the_person_chosen(walkers: list[PersonMotion]) -> None:
    longest = max(walkers, key=lambda p: int(p.seen.sum()))
    assert choose_person(walkers) is longest
    assert choose_person(walkers, walkers[1].id) is walkers[1]
    with pytest.raises(ValueError, match=r"person: expected one of the ids \[1, 2\], got 7"):
        choose_person(walkers, 7)


# --- the motion on the character --------------------------------------------------------------


def _compare(character: Character, person: PersonMotion, pose: dict[str, Any],
             ) -> dict[str, np.ndarray]:  # fmt: skip
    """Blender's posed joints of the character (glTF axes) against ours scaled by the legs'
    ratio: position errors (N, C) metres of ``COMPARED``, bone-direction errors (N, B)
    degrees of ``BONES``, the lowest sole (N,) metres (foot joints' height above their rest
    height)."""
    found = humanoid_map(character)
    motion = retarget(person, character, found)
    name = {j: character.node_names[n] for j, n in found.items()}
    frames = [pose["frames"][str(f)] for f in range(len(pose["frames"]))]
    at = {j: _gltf_axes(np.array([f[name[j]] for f in frames])) for j in name}
    ours = person.world_joints * motion.scale
    diff = np.stack([at[j] - ours[:, IX[j]] for j in COMPARED], axis=1)  # (N, C, 3)
    pos_err = np.linalg.norm(diff, axis=-1)
    level = diff - [0.0, np.median(diff[..., 1]), 0.0]  # less one height for the whole clip
    angles = []
    for j, c in BONES:
        a, b = at[c] - at[j], ours[:, IX[c]] - ours[:, IX[j]]
        cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    rest = character.rest_positions()
    soles = np.min([at[f][:, 1] - rest[found[f], 1] for f in FEET], axis=0)
    python = np.stack([at[j] for j in motion.joints], axis=1)
    return {
        "pos": pos_err,
        "level": np.linalg.norm(level, axis=-1),
        "dy": diff[..., 1],
        "angle": np.stack(angles, 1),
        "soles": soles,
        "python": np.abs(python - motion.positions).max(keepdims=True),
        "scale": np.array([motion.scale]),
        "lowest": np.min([at[f][:, 1] for f in FEET], 0),
    }


def _rest_mismatch(character: Character, person: PersonMotion) -> np.ndarray:
    """(C,) metres: the proportions' own mismatch, ours standing in our T-pose retargeted,
    each compared joint against ours scaled, both from the hip joints' midpoint."""
    rest = np.zeros((1, len(JOINT_NAMES), 4))
    rest[..., 3] = 1.0
    root = np.array([[0.0, 1.0, 0.0]])
    still = PersonMotion(
        id=0,
        first_frame=0,
        fps=30.0,
        rest_offsets=person.rest_offsets,
        root_positions=root,
        rotations=rest,
        seen=np.array([True]),
        world_joints=joint_positions(person.rest_offsets, root, rest),
    )
    motion = retarget(still, character)
    theirs = {j: motion.positions[0, motion.joints.index(j)] for j in motion.joints}
    ours = still.world_joints[0] * motion.scale
    mid_t = (theirs["left_hip"] + theirs["right_hip"]) / 2
    mid_o = (ours[IX["left_hip"]] + ours[IX["right_hip"]]) / 2
    return np.array([np.linalg.norm(theirs[j] - mid_t - ours[IX[j]] + mid_o) for j in COMPARED])


@needs_blender
def test_retargeted_onto_blenders_metarig(
    metarigs: dict[str, bytes], walkers: list[PersonMotion], tmp_path: Path
) -> None:
    """Each rest variant of the meta-rig: its own bones animated (Blender's action moves
    every mapped bone, one key per frame), Blender's posed bones where our forward
    kinematics puts them, the bones pointing our way, the joints where ours are after
    scaling up to the proportions' own mismatch, the feet on the floor; and the three rest
    variants give the same pose (the arms' rest angle is taken up)."""
    person = choose_person(walkers)
    positions = {}
    for variant, data in metarigs.items():
        path = tmp_path / f"{variant.replace(' ', '_')}.glb"
        write_retargeted(path, walkers, data, "metarig.glb")
        character = read_character(data, "metarig.glb")
        pose = _blender_pose(path, person.fps)
        found = humanoid_map(character)
        assert pose["range"] == [0, person.frames - 1]
        assert set(pose["moved"]) == {character.node_names[n] for n in found.values()}
        assert pose["keys"] == [person.frames]
        res = _compare(character, person, pose)
        mismatch = _rest_mismatch(character, person)
        pos, angle = res["pos"] * 100, res["angle"]
        print(f"\n{variant}: scale {res['scale'][0]:.3f}, Blender vs our FK "
              f"{res['python'].max() * 1e3:.3f} mm; joint error after scaling mean "
              f"{pos.mean():.1f} cm, max {pos.max():.1f} cm (the proportions' own mismatch, "
              f"standing: mean {mismatch.mean() * 100:.1f} cm, max {mismatch.max() * 100:.1f} "
              f"cm); bone directions mean {angle.mean():.2f}°, max {angle.max():.2f}°; "
              f"lowest sole over the clip {res['soles'].min() * 100:+.2f} cm, per frame up to "
              f"{res['soles'].max() * 100:.1f} cm; lowest foot joint {res['lowest'].min():.3f}"
              " m")  # fmt: skip
        for j, e, m in zip(COMPARED, pos.mean(0), mismatch, strict=True):
            print(f"  {j:15s} mean {e:5.1f} cm  (standing mismatch {m * 100:4.1f} cm)")
        assert res["python"].max() < 1e-3  # Blender's pose is the one we computed
        assert angle.mean() < 0.5 and angle.max() < 2.0
        # The joints differ from ours by the character's proportions (its thigh is 54 % of
        # its leg, ours 49 %; its hips narrower, its spine longer): no more than that
        # mismatch, standing, plus what the motion swings it by (≤ 3 cm on average).
        assert pos.mean() < mismatch.mean() * 100 + 3.0
        assert pos.max() < 20.0
        assert abs(res["soles"].min()) < 0.005  # the lowest sole of the clip on the floor
        assert res["soles"].max() < 0.10  # and a foot within 10 cm of it in every frame
        positions[variant] = res
    base = positions["as made"]
    for variant, res in positions.items():
        assert np.abs(res["pos"] - base["pos"]).max() < 0.005, variant


@needs_blender
def test_exact_on_our_own_proportions_in_an_a_pose(
    walkers: list[PersonMotion], tmp_path: Path
) -> None:
    """A character with our person's proportions (1.25 times as tall), built in Blender with
    its arms 40° down and random bone rolls: the joints land on ours, scaled, to float
    precision (any error would be the retargeting's own)."""
    person = choose_person(walkers)
    k = 1.25
    rest = rest_world_positions(person.rest_offsets) * k
    rest[:, 1] -= rest[:, 1].min() - 0.03  # the toes 3 cm above the floor
    names = bone_names("rigify")
    rng = np.random.default_rng(3)
    child = {j: c for j, c in BONES} | {"pelvis": "spine", "left_wrist": "left_hand",
                                         "right_wrist": "right_hand"}  # fmt: skip
    listed = []
    for j, name in enumerate(JOINT_NAMES):
        head = rest[j]
        if name in child:
            tail = head + 0.6 * (rest[IX[child[name]]] - head)
        else:
            up = head - rest[PARENTS[j]] if PARENTS[j] >= 0 else np.array([0.0, 0.1, 0.0])
            tail = head + 0.05 * up / np.linalg.norm(up)
        parent = names[PARENTS[j]] if PARENTS[j] >= 0 else None
        blender = [[float(p[0]), float(-p[2]), float(p[1])] for p in (head, tail)]
        listed.append([names[j], parent, *blender, float(rng.uniform(-np.pi, np.pi))])
    spec = tmp_path / "bones.json"
    spec.write_text(json.dumps(listed))
    glb = tmp_path / "ours.glb"
    _blender("blender_metarig.py", str(glb), "--bones", str(spec), "--arms-down", "40")
    character = read_character(glb.read_bytes(), "ours.glb")
    out = tmp_path / "ours_moved.glb"
    write_retargeted(out, person, glb.read_bytes(), "ours.glb")
    res = _compare(character, person, _blender_pose(out, person.fps))
    pos, level, dy = res["pos"], res["level"], res["dy"]
    print(f"\nour proportions, A-pose, random rolls: scale {res['scale'][0]:.4f}; joint error "
          f"mean {pos.mean() * 1e3:.2f} mm, max {pos.max() * 1e3:.2f} mm, of which one height "
          f"for the clip {np.median(dy) * 1e3:+.2f} mm (the feet put on the floor), the rest "
          f"max {level.max() * 1e3:.2f} mm; bone directions max {res['angle'].max():.3f}°; "
          f"lowest sole {res['soles'].min() * 100:+.2f} cm")  # fmt: skip
    assert abs(res["scale"][0] - k) < 1e-6
    assert res["angle"].max() < 0.1
    assert level.max() < 0.002  # to float precision, less the clip's one height
    assert abs(res["soles"].min()) < 0.005


@needs_blender
def test_the_output_passes_the_khronos_validator(
    metarigs: dict[str, bytes], walkers: list[PersonMotion], tmp_path: Path
) -> None:
    """The meta-rig and a VRM 1.0 of it: 0 errors, and no issue the input had not."""
    rigify = read_character(metarigs["as made"], "metarig.glb")
    want = humanoid_map(rigify)
    ext = {
        "VRMC_vrm": {
            "specVersion": "1.0",
            "meta": {"name": "metarig"},
            "humanoid": {"humanBones": {HUMANOID["vrm"][j]: {"node": n} for j, n in want.items()}},
        }
    }
    for name, data in (("metarig.glb", metarigs["T-pose"]),
                       ("avatar.vrm", _renamed(metarigs["as made"], {}, ext))):  # fmt: skip
        src, out = tmp_path / f"in_{name}", tmp_path / f"out_{name}"
        src.write_bytes(data)
        write_retargeted(out, walkers, data, name)
        before, after = _validate(src), _validate(out)
        codes = sorted({m["code"] for m in after["issues"]["messages"]})
        print(f"{name}: validator {after['issues']['numErrors']} errors, "
              f"{after['issues']['numWarnings']} warnings {codes}")  # fmt: skip
        assert after["issues"]["numErrors"] == 0
        assert codes == sorted({m["code"] for m in before["issues"]["messages"]})
        assert after["info"]["animationCount"] == 1
        gltf = pygltflib.GLTF2.load_from_bytes(out.read_bytes())
        assert (gltf.extensions or {}).keys() == (ext if name.endswith(".vrm") else {}).keys()


@needs_blender
def test_a_character_in_centimetres_under_a_scaled_node(
    metarigs: dict[str, bytes], walkers: list[PersonMotion]
) -> None:
    """The meta-rig with its armature node scaled 0.01 (a matrix) and its bones in
    centimetres (as FBX conversions make them): the same pose in the scene, the hips'
    translation in centimetres."""
    gltf = pygltflib.GLTF2.load_from_bytes(metarigs["as made"])
    top = next(i for i, n in enumerate(gltf.nodes) if n.name == "metarig")
    gltf.nodes[top].matrix = [0.01, 0, 0, 0, 0, 0.01, 0, 0, 0, 0, 0.01, 0, 0, 0, 0, 1]
    stack = list(gltf.nodes[top].children)
    while stack:
        node = gltf.nodes[stack.pop()]
        node.translation = [100.0 * v for v in node.translation or [0, 0, 0]]
        stack.extend(node.children or [])
    cm = read_character(b"".join(gltf.save_to_bytes()), "cm.glb")
    m = read_character(metarigs["as made"], "metarig.glb")
    np.testing.assert_allclose(cm.rest_positions(), m.rest_positions(), atol=1e-6)
    person = choose_person(walkers)
    a, b = retarget(person, m), retarget(person, cm)
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-6)
    np.testing.assert_allclose(b.rotations, a.rotations, atol=1e-6)
    np.testing.assert_allclose(b.translations, 100.0 * a.translations, atol=1e-4)


@needs_blender
def test_a_character_facing_minus_z(
    metarigs: dict[str, bytes], walkers: list[PersonMotion]
) -> None:
    """The meta-rig turned half round at rest (facing −Z, as VRM 0.x avatars stand): it is
    turned to face as we do, so its joints land where the unturned one's do."""
    gltf = pygltflib.GLTF2.load_from_bytes(metarigs["as made"])
    top = next(n for n in gltf.nodes if n.name == "metarig")
    top.rotation = [0.0, 1.0, 0.0, 0.0]
    turned = read_character(b"".join(gltf.save_to_bytes()), "turned.glb")
    person = choose_person(walkers)
    a = retarget(person, read_character(metarigs["as made"], "metarig.glb"))
    b = retarget(person, turned)
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-6)
