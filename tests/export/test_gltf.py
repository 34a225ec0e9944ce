"""GLB export, read back by the programs users open it with: the file's own structure and
forward kinematics (pygltflib + numpy, not our writer), the Khronos glTF-Validator, Blender's
glTF importer, and three.js in a real Chromium (the pixels). The motion is real: synthetic
walkers through the real Stage III tracker (``_support.motions``)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from _browser import errors, missing, open_page
from _gltf_read import Glb
from _support.motions import walker_motions
from xnect.export.gltf import (
    ANIMATION,
    continuous_quaternions,
    glb_bytes,
    rest_translations,
    write_glb,
)
from xnect.export.motion import PersonMotion, rest_world_positions
from xnect.export.rigs import DEFAULT_RIG, RIGS, bone_names
from xnect.files import partial_path
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

JS = Path(__file__).resolve().parents[1] / "js"
FEET = [JOINT_NAMES.index(n) for n in ("left_ankle", "right_ankle", "left_toe", "right_toe")]


@pytest.fixture(scope="module")
def people() -> list[PersonMotion]:
    """Two tracked walkers; person 2 enters the clip 7 frames late (its first frames cut),
    so that the per-person start time is tested."""
    one, two = walker_motions()
    late = 7
    two = dataclasses.replace(
        two, first_frame=two.first_frame + late, root_positions=two.root_positions[late:],
        rotations=two.rotations[late:], seen=two.seen[late:],
        world_joints=two.world_joints[late:],
        contacts=None if two.contacts is None else two.contacts[late:],
    )  # fmt: skip
    return [one, two]


@pytest.fixture(scope="module")
def glb_file(people: list[PersonMotion], tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_glb(people, tmp_path_factory.mktemp("glb") / "clip.glb")


def _joint_nodes(glb: Glb, person: int) -> list[int]:
    return list(glb.gltf.skins[person].joints)


def test_no_people_is_an_error() -> None:
    with pytest.raises(ValueError, match="at least one person"):
        glb_bytes([])


def test_unknown_rig_and_bad_fps_are_errors(people: list[PersonMotion]) -> None:
    with pytest.raises(ValueError, match="rig: expected one of"):
        glb_bytes(people, "blender")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fps: expected > 0"):
        glb_bytes(people, fps=0.0)
    other = dataclasses.replace(people[1], fps=25.0)
    with pytest.raises(ValueError, match="frame rates differ"):
        glb_bytes([people[0], other])


@pytest.mark.parametrize("rig", RIGS)
def test_structure_per_rig(people: list[PersonMotion], rig: str) -> None:
    """Per person a root node, the J joints named by the rig, a skin over them and a skinned
    mesh node; one animation with a hips translation and J rotations per person."""
    glb = Glb.parse(glb_bytes(people, rig))  # type: ignore[arg-type]
    g = glb.gltf
    assert len(g.nodes) == len(people) * (NUM_JOINTS + 2)
    assert len(g.skins) == len(g.meshes) == len(people)
    roots = [g.nodes[i].name for i in g.scenes[0].nodes]
    assert roots == ["person_1", "person_1_body", "person_2", "person_2_body"]
    for k, person in enumerate(people):
        joints = _joint_nodes(glb, k)
        assert [g.nodes[i].name for i in joints] == list(bone_names(rig))  # type: ignore[arg-type]
        root = next(n for n in g.nodes if n.name == f"person_{person.id}")
        assert root.children == [joints[0]] and root.extras["first_frame"] == person.first_frame
        for j in range(1, NUM_JOINTS):  # the hierarchy is the skeleton's
            assert joints[j] in g.nodes[joints[PARENTS[j]]].children
        body = next(n for n in g.nodes if n.name == f"person_{person.id}_body")
        assert body.skin == k and body.mesh == k
    assert [a.name for a in g.animations] == [ANIMATION]
    paths = [(g.nodes[c.target.node].name, c.target.path) for c in g.animations[0].channels]
    names = bone_names(rig)  # type: ignore[arg-type]
    assert len(paths) == len(people) * (NUM_JOINTS + 1)
    assert paths[: NUM_JOINTS + 1] == [(names[0], "translation")] + [(n, "rotation") for n in names]
    assert all(s.interpolation == "LINEAR" for s in g.animations[0].samplers)
    assert g.scenes[0].extras == {"fps": people[0].fps, "rig": rig}


def test_default_rig_is_the_humanoid_names_users_expect(people: list[PersonMotion]) -> None:
    glb = Glb.parse(glb_bytes(people[:1]))
    assert DEFAULT_RIG == "mixamo"
    assert glb.gltf.nodes[_joint_nodes(glb, 0)[0]].name == "mixamorig:Hips"


def test_times_start_at_each_persons_first_frame(people: list[PersonMotion]) -> None:
    for fps in (None, 60.0):
        glb = Glb.parse(glb_bytes(people, fps=fps))
        anim = glb.gltf.animations[0]
        rate = fps or people[0].fps
        per_person = NUM_JOINTS + 1
        for k, person in enumerate(people):
            sampler = anim.samplers[anim.channels[k * per_person].sampler]
            times = glb.accessor(sampler.input)
            want = (person.first_frame + np.arange(person.frames)) / rate
            np.testing.assert_allclose(times, want, atol=1e-6)
            acc = glb.gltf.accessors[sampler.input]
            assert acc.min == pytest.approx([want[0]]) and acc.max == pytest.approx([want[-1]])
    assert people[1].first_frame == 7  # the late entrant's keys start at 7 / fps


def test_rest_pose_is_the_t_pose_on_the_floor(people: list[PersonMotion]) -> None:
    """Identity rest rotations, rest translations = the T-pose offsets, the lowest rest joint
    at y = 0, and inverse bind matrices that undo exactly that rest pose."""
    glb = Glb.parse(glb_bytes(people))
    for k, person in enumerate(people):
        joints = _joint_nodes(glb, k)
        nodes = [glb.gltf.nodes[i] for i in joints]
        assert all(n.rotation is None and n.scale is None for n in nodes)
        trans = np.array([n.translation for n in nodes])
        np.testing.assert_allclose(trans[1:], person.rest_offsets[1:])
        rest = rest_world_positions(person.rest_offsets) + trans[0]
        assert rest[:, 1].min() == pytest.approx(0.0, abs=1e-9) and trans[0][1] > 0.7
        ibm = glb.accessor(glb.gltf.skins[k].inverseBindMatrices)
        homog = np.c_[rest, np.ones(NUM_JOINTS)]
        np.testing.assert_allclose(np.einsum("jab,jb->ja", ibm, homog)[:, :3], 0.0, atol=1e-6)
        np.testing.assert_allclose(rest_translations(person.rest_offsets), trans)


def test_the_written_trs_reproduce_the_world_joints(people: list[PersonMotion]) -> None:
    """Forward kinematics of the file's nodes at each of a person's key times (rest TRS,
    animated channels) is the person's world_joints, to float32 precision."""
    glb = Glb.parse(glb_bytes(people))
    err = 0.0
    for k, person in enumerate(people):
        for f in range(person.frames):
            t = (person.first_frame + f) / person.fps
            pos = glb.animated_world_positions(_joint_nodes(glb, k), t)
            err = max(err, float(np.abs(pos - person.world_joints[f]).max()))
    print(f"GLB forward kinematics vs world_joints: max {err * 1e3:.4f} mm")
    assert err < 1e-5


def test_skinned_mesh_is_bound_rigidly(people: list[PersonMotion]) -> None:
    glb = Glb.parse(glb_bytes(people[:1]))
    prim = glb.gltf.meshes[0].primitives[0]
    weights = glb.accessor(prim.attributes.WEIGHTS_0)
    joints = glb.accessor(prim.attributes.JOINTS_0)
    np.testing.assert_array_equal(weights, np.tile([1, 0, 0, 0], (len(weights), 1)))
    assert set(joints[:, 0]) <= set(range(NUM_JOINTS)) and not joints[:, 1:].any()
    normals = glb.accessor(prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert glb.accessor(prim.indices).max() < len(weights)


def test_quaternions_are_unit_and_continuous(people: list[PersonMotion]) -> None:
    q = people[0].rotations.copy()
    q[1::2] *= -1.0  # the same rotations, every other frame's sign flipped
    out = continuous_quaternions(q)
    np.testing.assert_allclose(np.abs(out), np.abs(people[0].rotations), atol=1e-12)
    assert (np.einsum("nji,nji->nj", out[1:], out[:-1]) >= 0).all()


def test_contacts_are_in_the_root_nodes_extras(people: list[PersonMotion]) -> None:
    glb = Glb.parse(glb_bytes(people))
    root = next(n for n in glb.gltf.nodes if n.name == "person_1")
    assert people[0].contacts is not None
    np.testing.assert_allclose(root.extras["contacts"]["left"], people[0].contacts[:, 0],
                               atol=5e-4)  # fmt: skip
    assert root.extras["person"] == 1 and root.extras["frames"] == people[0].frames


def test_write_glb_is_whole_or_nothing(people: list[PersonMotion], tmp_path: Path) -> None:
    path = write_glb(people, tmp_path / "sub" / "out.glb", "vrm")
    assert path.read_bytes() == glb_bytes(people, "vrm")
    assert not partial_path(path).exists()
    assert path.read_bytes()[:4] == b"glTF"


@pytest.mark.skipif(
    shutil.which("node") is None or not (JS / "node_modules" / "gltf-validator").is_dir(),
    reason="node or tests/js/node_modules (npm ci --prefix tests/js) missing",
)
def test_khronos_validator_finds_no_errors(
    people: list[PersonMotion], glb_file: Path, tmp_path: Path
) -> None:
    files = [glb_file]
    for rig in RIGS:
        files.append(tmp_path / f"{rig}.glb")
        write_glb(people, files[-1], rig)
    done = subprocess.run(["node", str(JS / "validate.mjs"), *map(str, files)],
                          capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    reports = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(reports) == len(files)
    for path, report in zip(files, reports, strict=True):
        issues = report["issues"]
        print(f"{path.name}: {issues['numErrors']} errors, {issues['numWarnings']} warnings, "
              f"{issues['numInfos']} infos, {issues['numHints']} hints")  # fmt: skip
        for m in issues["messages"]:
            print(f"  {m['severity']} {m['code']} {m.get('pointer', '')}: {m['message']}")
        assert issues["numErrors"] == 0, issues["messages"]
        assert report["info"]["animationCount"] == 1 and report["info"]["hasSkins"]


@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender is not installed")
def test_blender_imports_animated_armatures_on_the_floor(
    people: list[PersonMotion], glb_file: Path, tmp_path: Path
) -> None:
    """Blender's own glTF importer: one armature per person with the rig's bone names, an
    action over the person's frames (at the clip's fps), posed bone heads at world_joints
    (Blender axes: x, −z, y of glTF's), the lowest foot on the floor at every frame."""
    out = tmp_path / "blender.json"
    fps = people[0].fps
    done = subprocess.run(
        ["blender", "-b", "--factory-startup", "--python",
         str(Path(__file__).with_name("blender_gltf.py")), "--", str(glb_file), str(out),
         str(fps)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0 and out.exists(), done.stdout[-3000:] + done.stderr[-3000:]
    res = json.loads(out.read_text())
    assert sorted(res["armatures"]) == [f"person_{p.id}" for p in people]
    assert sorted(res["meshes"]) == [f"person_{p.id}_body" for p in people]
    names = bone_names(DEFAULT_RIG)
    err, lows = 0.0, []
    for person in people:
        arm = res["armatures"][f"person_{person.id}"]
        assert arm["bones"] == list(names)
        assert arm["action"] is not None, f"person {person.id}: no action"
        # glTF time t is Blender frame t · fps: the person's frames first … first + N − 1
        assert arm["range"] == [person.first_frame, person.first_frame + person.frames - 1]
        assert arm["extras"] == {"person": person.id, "first_frame": person.first_frame}
        for f, heads in arm["frames"].items():
            b = np.array([heads[n] for n in names])
            pos = np.stack([b[:, 0], b[:, 2], -b[:, 1]], axis=1)
            err = max(
                err, float(np.abs(pos - person.world_joints[int(f) - person.first_frame]).max())
            )
            lows.append(float(pos[FEET, 1].min()))
    print(
        f"Blender glTF import: {len(res['armatures'])} armatures, max joint error "
        f"{err * 100:.5f} cm, lowest foot per frame {min(lows):+.3f} to {max(lows):+.3f} m"
    )
    assert err < 1e-4
    assert all(-0.1 <= low <= 0.1 for low in lows)


def _figure_mask(png: bytes) -> np.ndarray:
    """Saturated, bright pixels (the people's colours), not the grey background."""
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a PNG"
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    return (hsv[..., 1] > 90) & (hsv[..., 2] > 90)


@pytest.mark.skipif(missing() is not None, reason=str(missing()))
def test_three_js_plays_the_animation_in_chromium(
    people: list[PersonMotion], glb_file: Path, tmp_path: Path
) -> None:
    """three.js (GLTFLoader, AnimationMixer, WebGL) in Chromium: the clip loads, its bones
    are at world_joints at key times, the figures are drawn and they move."""
    fps = people[0].fps
    t0, t1 = 10 / fps, 40 / fps
    with open_page({"clip.glb": glb_file}) as (page, console):
        info = page.evaluate("async () => await window.xnectTest.viewGltf('/files/clip.glb')")
        poses, shots = [], []
        for t in (t0, t1):
            poses.append(page.evaluate(f"window.xnectView.setTime({t})"))
            shots.append(page.locator("#view").screenshot())
    (tmp_path / "t0.png").write_bytes(shots[0])
    (tmp_path / "t1.png").write_bytes(shots[1])
    assert not errors(console), console
    assert [c["name"] for c in info["clips"]] == [ANIMATION]
    duration = max((p.first_frame + p.frames - 1) / fps for p in people)
    assert info["clips"][0]["duration"] == pytest.approx(duration, abs=1e-5)
    assert info["meshes"] == [f"person_{p.id}_body" for p in people]
    err = 0.0
    for t, pose in zip((t0, t1), poses, strict=True):
        for person, mesh in zip(people, pose, strict=True):
            frame = round(t * fps) - person.first_frame
            err = max(
                err, float(np.abs(np.array(mesh["bones"]) - person.world_joints[frame]).max())
            )
    masks = [_figure_mask(s) for s in shots]
    drawn = [int(m.sum()) for m in masks]
    moved = int((masks[0] ^ masks[1]).sum())
    print(f"three.js: bones vs world_joints max {err * 1e3:.3f} mm; figure pixels {drawn}, "
          f"changed between t = {t0:.2f} s and {t1:.2f} s: {moved}")  # fmt: skip
    assert err < 1e-4
    assert min(drawn) > 1500, f"the figures cover only {drawn} pixels"
    assert moved > 500, f"only {moved} pixels changed: the figures did not move"
