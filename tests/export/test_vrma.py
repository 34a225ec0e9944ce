"""VRM animation (.vrma) export, read back by pygltflib (structure, forward kinematics), the
Khronos glTF-Validator and pixiv's three-vrm-animation in a real Chromium, which also plays it
on a VRM 1.0 avatar through three-vrm. The motion is real tracked walkers."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _browser import errors, missing, open_page
from _gltf_read import Glb
from _support.motions import walker_motions
from _vrm_avatar import avatar_vrm
from xnect.export.gltf import continuous_quaternions
from xnect.export.motion import PersonMotion, rest_world_positions
from xnect.export.rigs import HUMANOID, VRM_REQUIRED, bone_names
from xnect.export.vrma import EXTENSION, human_bones, pick_person, vrma_bytes, write_vrma
from xnect.files import partial_path
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS

JS = Path(__file__).resolve().parents[1] / "js"


@pytest.fixture(scope="module")
def people() -> list[PersonMotion]:
    return walker_motions()


@pytest.fixture(scope="module")
def person(people: list[PersonMotion]) -> PersonMotion:
    """Person 2 (unseen for 5 frames), as if it had entered at frame 12 of the input."""
    return dataclasses.replace(people[1], first_frame=12)


@pytest.fixture(scope="module")
def vrma_file(person: PersonMotion, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_vrma(person, tmp_path_factory.mktemp("vrma") / "person.vrma")


def test_pick_person(people: list[PersonMotion]) -> None:
    assert [int(p.seen.sum()) for p in people] == [45, 40]
    assert pick_person(people).id == 1  # seen longest
    assert pick_person(people[::-1]).id == 1
    assert pick_person(people, 2).id == 2
    with pytest.raises(ValueError, match="expected one of the tracked ids 1, 2, got 7"):
        pick_person(people, 7)
    with pytest.raises(ValueError, match="at least one tracked person"):
        pick_person([], None)
    tied = [dataclasses.replace(people[1], id=5, seen=np.ones(45, bool)), people[0]]
    assert pick_person(tied).id == 1  # a tie goes to the lower id


def test_extension_maps_the_humanoid_bones(person: PersonMotion) -> None:
    glb = Glb.parse(vrma_bytes(person))
    g = glb.gltf
    assert g.extensionsUsed == [EXTENSION] and not g.extensionsRequired
    ext = g.extensions[EXTENSION]
    assert ext["specVersion"] == "1.0" and set(ext) == {"specVersion", "humanoid"}
    bones = ext["humanoid"]["humanBones"]
    assert set(VRM_REQUIRED) <= set(bones)
    assert "leftEye" not in bones and "rightEye" not in bones  # lookAt's, not animatable
    vrm = HUMANOID["vrm"]
    for joint, bone in vrm.items():
        if bone in bones:
            assert g.nodes[bones[bone]["node"]].name == bone
            assert JOINT_NAMES[bones[bone]["node"]] == joint
    assert [n.name for n in g.nodes] == list(bone_names("vrm"))
    assert g.scenes[0].nodes == [bones["hips"]["node"]]


def test_animation_channels_times_and_rest(person: PersonMotion) -> None:
    """One animation: the hips' translation and the humanoid bones' rotations (no eyes, no
    scale, no other translation), keys from 0 s at the clip's fps; rest rotations identity,
    the hips above the floor at the T-pose height."""
    glb = Glb.parse(vrma_bytes(person))
    g = glb.gltf
    assert len(g.animations) == 1
    anim = g.animations[0]
    channels = [(g.nodes[c.target.node].name, c.target.path) for c in anim.channels]
    bones = human_bones()
    assert channels == [("hips", "translation")] + [(bones[j], "rotation") for j in sorted(bones)]
    times = glb.accessor(anim.samplers[0].input)
    np.testing.assert_allclose(times, np.arange(person.frames) / person.fps, atol=1e-6)
    assert anim.extras == {"person": person.id, "first_frame": 12}
    assert all(n.rotation is None and n.scale is None for n in g.nodes)
    hips = g.nodes[0].translation
    rest = rest_world_positions(person.rest_offsets) + hips
    assert hips[0] == hips[2] == 0.0 and hips[1] > 0.7
    assert rest[:, 1].min() == pytest.approx(0.0, abs=1e-9)


def test_the_written_trs_reproduce_the_world_joints(person: PersonMotion) -> None:
    glb = Glb.parse(vrma_bytes(person))
    err = 0.0
    for f in range(person.frames):
        pos = glb.animated_world_positions(list(range(NUM_JOINTS)), f / person.fps)
        err = max(err, float(np.abs(pos - person.world_joints[f]).max()))
    print(f"VRMA forward kinematics vs world_joints: max {err * 1e3:.4f} mm")
    assert err < 1e-5


def test_write_vrma_is_whole_or_nothing(person: PersonMotion, tmp_path: Path) -> None:
    path = write_vrma(person, tmp_path / "a" / "p.vrma")
    assert path.read_bytes() == vrma_bytes(person) and not partial_path(path).exists()


@pytest.mark.skipif(
    shutil.which("node") is None or not (JS / "node_modules" / "gltf-validator").is_dir(),
    reason="node or tests/js/node_modules (npm ci --prefix tests/js) missing",
)
def test_khronos_validator_finds_no_errors(vrma_file: Path) -> None:
    done = subprocess.run(["node", str(JS / "validate.mjs"), str(vrma_file)],
                          capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    issues = json.loads(done.stdout)["issues"]
    print(f"{vrma_file.name}: {issues['numErrors']} errors, {issues['numWarnings']} warnings, "
          f"{issues['numInfos']} infos, {issues['numHints']} hints")  # fmt: skip
    for m in issues["messages"]:
        print(f"  {m['severity']} {m['code']} {m.get('pointer', '')}: {m['message']}")
    assert issues["numErrors"] == 0, issues["messages"]


@pytest.mark.skipif(missing() is not None, reason=str(missing()))
def test_three_vrm_animation_loads_and_plays_it_on_an_avatar(
    person: PersonMotion, vrma_file: Path, tmp_path: Path
) -> None:
    """VRMAnimationLoaderPlugin finds one animation with the hips' translation and every
    humanoid bone's rotation, the file's values (rest rotations are the identity, so its
    normalised tracks are the file's own); createVRMAnimationClip on a VRM 1.0 avatar 1.1×
    our size (three-vrm's VRMLoaderPlugin) puts the avatar's bones at 1.1 × world_joints."""
    scale = 1.1
    avatar = tmp_path / "avatar.vrm"
    avatar.write_bytes(avatar_vrm(person.rest_offsets, scale))
    frames = [0, 19, person.frames - 1]
    times = [f / person.fps for f in frames]
    with open_page({"person.vrma": vrma_file, "avatar.vrm": avatar}) as (page, console):
        got = page.evaluate("async () => await window.xnectTest.loadVrma('/files/person.vrma')")
        posed = page.evaluate(
            "async (t) => await window.xnectTest.poseVrm('/files/avatar.vrm', "
            "'/files/person.vrma', t)",
            times,
        )
    assert not errors(console), console
    bones = human_bones()
    assert got["count"] == 1
    assert got["duration"] == pytest.approx(person.duration_s, abs=1e-5)
    assert sorted(got["translation"]) == ["hips"]
    assert sorted(got["rotation"]) == sorted(bones.values())
    assert got["expressions"] == 0 and not got["lookAt"]
    hips_y = -rest_world_positions(person.rest_offsets)[:, 1].min()
    assert got["restHipsPosition"] == pytest.approx([0.0, hips_y, 0.0], abs=1e-6)
    hips = got["translation"]["hips"]
    np.testing.assert_allclose(hips["times"], np.arange(person.frames) / person.fps, atol=1e-6)
    np.testing.assert_allclose(np.reshape(hips["values"], (-1, 3)), person.root_positions,
                               atol=1e-6)  # fmt: skip
    quats = continuous_quaternions(person.rotations)
    for j, name in bones.items():
        values = np.reshape(got["rotation"][name]["values"], (-1, 4))
        np.testing.assert_allclose(values, quats[:, j], atol=1e-6, err_msg=name)
    # On the avatar: every humanoid bone where the motion puts it, scaled with the avatar.
    assert posed["meta"] == "1" and posed["tracks"] == len(bones) + 1
    err = 0.0
    for f, pose in zip(frames, posed["poses"], strict=True):
        for joint, name in HUMANOID["vrm"].items():
            want = scale * person.world_joints[f, JOINT_NAMES.index(joint)]
            err = max(err, float(np.abs(np.array(pose[name]) - want).max()))
    print(f"three-vrm avatar ({scale}x) bones vs {scale} x world_joints: max {err * 1e3:.4f} mm")
    assert err < 1e-4
