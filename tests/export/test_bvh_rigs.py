"""BVH on rig presets: every preset's bone names in the hierarchy, the T-pose rest as the
offsets (centimetres, left at +X, legs down), and joints that read back as the motion's world
joints through our reader, ``bvhio`` and Blender's own BVH importer (mixamo names with their
colon included); index.json says the units and the rig."""

from __future__ import annotations

import json
import subprocess
import zipfile
from pathlib import Path

import bvhio
import numpy as np
import pytest
from _support.motions import FPS, walker_motions
from xnect.export import bvh
from xnect.export.fbx import blender_env, blender_path
from xnect.export.motion import PersonMotion, rest_world_positions
from xnect.export.rigs import RIGS, Rig, bone_names
from xnect.skeleton import JOINT_NAMES

ORDER = list(bvh.ORDER)
BLENDER_BVH = Path(__file__).parents[1] / "tracking" / "blender_import.py"


@pytest.fixture(scope="module")
def motions() -> list[PersonMotion]:
    return walker_motions()


def joint(name: str) -> int:
    return JOINT_NAMES.index(name)


@pytest.mark.parametrize("rig", RIGS)
def test_every_preset_names_the_bones_and_reproduces_the_world_joints(
    motions: list[PersonMotion], rig: Rig
) -> None:
    for m in motions:
        data = bvh.read_bvh(bvh.bvh_text(m, rig))
        assert data.names == [bone_names(rig)[j] for j in ORDER]
        assert data.motion.shape == (m.frames, 6 + 3 * (len(ORDER) - 1))
        assert data.frame_time == pytest.approx(1 / FPS, abs=1e-6)
        np.testing.assert_allclose(data.offsets[1:], m.rest_offsets[ORDER[1:]] * 100, atol=1e-5)
        err = np.linalg.norm(data.positions() / 100 - m.world_joints[:, ORDER], axis=-1).max()
        assert err < 1e-3, f"{rig} person {m.id}: {err * 1e3:.3f} mm"


def test_the_rest_pose_is_the_t_pose_on_the_floor_axes(motions: list[PersonMotion]) -> None:
    """All channels zero: arms out along ±X (left at +X), legs straight down −Y, spine up."""
    data = bvh.read_bvh(bvh.bvh_text(motions[0], "mixamo"))
    off = {bone_names("xnect")[j]: data.offsets[k] for k, j in enumerate(ORDER)}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        arm = off[f"{side}_elbow"]  # the upper arm: shoulder → elbow
        assert sign * arm[0] > 0.99 * np.linalg.norm(arm), (side, arm)
        shin = off[f"{side}_ankle"]
        assert -shin[1] > 0.99 * np.linalg.norm(shin), (side, shin)
    assert off["chest"][1] > 0
    rest = rest_world_positions(motions[0].rest_offsets)
    height = np.ptp(rest[:, 1])
    print(f"rest joints {height:.3f} m tall")
    assert 1.4 < height < 1.9


def test_bvhio_reads_the_mixamo_file_as_the_world_joints(
    motions: list[PersonMotion], tmp_path: Path
) -> None:
    names = bone_names("mixamo")
    for m in motions:
        path = bvh.write_bvh_file(m, tmp_path / f"{m.id}.bvh", "mixamo")
        root = bvhio.readAsHierarchy(str(path))
        joints = {j.Name: j for j, _, _ in root.layout()}
        assert set(joints) == set(names)
        err = 0.0
        for f in range(0, m.frames, 4):
            root.loadPose(f)
            pos = np.array([[joints[n].PositionWorld.x, joints[n].PositionWorld.y,
                             joints[n].PositionWorld.z] for n in names]) / 100  # fmt: skip
            err = max(err, float(np.linalg.norm(pos - m.world_joints[f], axis=-1).max()))
        print(f"bvhio, mixamo, person {m.id}: max {err * 1e3:.4f} mm")
        assert err < 1e-3


@pytest.mark.skipif(blender_path() is None, reason="Blender is not installed")
def test_blender_imports_the_mixamo_file(motions: list[PersonMotion], tmp_path: Path) -> None:
    """Blender's BVH importer (Debian's 3.4, with the 'rU' mode patched in the script): bones
    named ``mixamorig:…``, the posed heads at the world joints (Blender: X, −Z, Y of the
    file, in the file's centimetres)."""
    m = motions[1]
    path = bvh.write_bvh_file(m, tmp_path / "mixamo.bvh", "mixamo")
    out = tmp_path / "blender.json"
    subprocess.run(
        ["blender", "-b", "--factory-startup", "--python", str(BLENDER_BVH), "--",
         str(path), str(out)],
        check=True, capture_output=True, timeout=300, env=blender_env(),
    )  # fmt: skip
    res = json.loads(out.read_text())
    names = bone_names("mixamo")
    assert sorted(res["bones"]) == sorted(names)
    assert len(res["frames"]) == m.frames
    err = 0.0
    for f, heads in res["frames"].items():
        p = np.array([heads[n] for n in names]) / 100
        ours = np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)
        err = max(err, float(np.linalg.norm(ours - m.world_joints[int(f)], axis=-1).max()))
    print(f"Blender BVH import, mixamo: {len(names)} bones, {m.frames} frames, max joint "
          f"error {err * 1e3:.4f} mm")  # fmt: skip
    assert err < 1e-3


def test_folder_and_zip_carry_an_index_with_units_and_rig(
    motions: list[PersonMotion], tmp_path: Path
) -> None:
    paths = bvh.write_bvh_folder(motions, tmp_path / "bvh", "rigify", min_seconds=1.0)
    index = json.loads((tmp_path / "bvh" / bvh.INDEX_NAME).read_text())
    assert (index["units"], index["rig"], index["rotation_order"]) == ("cm", "rigify", "ZXY")
    assert index["fps"] == FPS and index["min_seconds"] == 1.0 and index["frames"] == 45
    assert [p["file"] for p in index["people"]] == [p.name for p in paths.values()]
    assert [p["frames_seen"] for p in index["people"]] == [int(m.seen.sum()) for m in motions]
    assert index["people"][1]["frames_seen"] == 40  # person 2 unseen for 5 frames
    with zipfile.ZipFile(bvh.write_bvh_zip(motions, tmp_path / "m.zip", "rigify")) as zf:
        assert sorted(zf.namelist()) == ["index.json", "person_1.bvh", "person_2.bvh"]
        assert zf.read("person_1.bvh").decode() == paths[1].read_text()
    assert not list(tmp_path.rglob("*.partial"))
