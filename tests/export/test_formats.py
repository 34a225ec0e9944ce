"""One way to write every motion format: ``format_for`` (the format an ``--out`` asks for,
table-driven) and ``write_motion`` on real tracked walkers (every format, every BVH
container, the person chosen), the one-line refusals that leave nothing behind, the motions a
clip job keeps (``save_motions``) reading back identically, and the client's own suffix table
agreeing with this one."""

from __future__ import annotations

import json
import zipfile
from dataclasses import fields
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from _support.motions import walker_motions
from xnect.export import bvh
from xnect.export.formats import (
    FORMATS,
    SUFFIXES,
    ExportError,
    format_for,
    load_motions,
    save_motions,
    write_motion,
)
from xnect.export.gltf import glb_bytes
from xnect.export.motion import PersonMotion
from xnect.export.rigs import bone_names


@pytest.fixture(scope="module")
def motions() -> list[PersonMotion]:
    return walker_motions()


@pytest.mark.parametrize(
    ("out", "fmt", "want"),
    [
        ("motion.jsonl", None, "jsonl"), ("motion.JSON", None, "jsonl"),
        ("motion.ndjson", "jsonl", "jsonl"), ("motion.bvh", None, "bvh"),
        ("motion.zip", None, "bvh"), ("bvh_out", None, "bvh"), ("out/", "bvh", "bvh"),
        ("{tmp}/clips.v2", None, "bvh"), ("motion.glb", None, "glb"),
        ("motion.glb", "glb", "glb"), ("a/b/motion.vrma", None, "vrma"),
        ("motion.FBX", None, "fbx"), (None, None, "jsonl"), ("-", "jsonl", "jsonl"),
    ],
)  # fmt: skip
def test_format_for_reads_the_suffix(out: str | None, fmt: str | None, want: str,
                                     tmp_path: Path) -> None:  # fmt: skip
    (tmp_path / "clips.v2").mkdir()  # an existing folder, whatever its name
    out = None if out is None else out.replace("{tmp}", str(tmp_path))
    assert format_for(out, fmt) == want


@pytest.mark.parametrize(
    ("out", "fmt", "words"),
    [
        ("motion.obj", None, "--out motion.obj: unknown suffix '.obj'; expected .jsonl, .json, "
         ".ndjson (JSON lines), .bvh, .zip or a folder (BVH), .glb, .vrma, .fbx"),
        ("x.fbx", "glb", "--format glb --out x.fbx: .fbx is fbx; give --out with a suffix for glb"),
        ("motion.jsonl", "bvh", ".jsonl is jsonl"),
        ("out/", "glb", "a folder is bvh"),
        ("motion.glb", "obj", "--format: expected one of jsonl, bvh, glb, vrma, fbx, got 'obj'"),
        (None, "fbx", "--format fbx writes a file: give --out"),
        ("-", "glb", "--format glb writes a file"),
    ],
)  # fmt: skip
def test_format_for_refuses_in_one_line(out: str | None, fmt: str | None, words: str) -> None:
    with pytest.raises(ExportError) as err:
        format_for(out, fmt)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_every_suffix_names_a_format() -> None:
    assert set(SUFFIXES.values()) == set(FORMATS)


def glb_doc(path: Path) -> pygltflib.GLTF2:
    data = path.read_bytes()
    assert data[:4] == b"glTF" and int.from_bytes(data[4:8], "little") == 2
    return pygltflib.GLTF2.load_from_bytes(data)


def test_every_format_and_bvh_container(motions: list[PersonMotion], tmp_path: Path) -> None:
    folder = write_motion("bvh", motions, tmp_path / "bvh")
    assert [p.name for p in folder] == ["person_1.bvh", "person_2.bvh", "index.json"]
    one = write_motion("bvh", motions, tmp_path / "two.bvh", person=2)
    assert one == [tmp_path / "two.bvh"]
    assert one[0].read_text() == folder[1].read_text()  # rig xnect: the folder's file
    split = write_motion("bvh", motions, tmp_path / "motion.bvh", rig="mixamo")
    assert [p.name for p in split] == ["motion_person_1.bvh", "motion_person_2.bvh"]
    assert bvh.read_bvh(split[0].read_text()).names[0] == "mixamorig:Hips"
    [zpath] = write_motion("bvh", motions, tmp_path / "motion.zip")
    with zipfile.ZipFile(zpath) as zf:
        assert sorted(zf.namelist()) == ["index.json", "person_1.bvh", "person_2.bvh"]
        assert json.loads(zf.read("index.json"))["units"] == "cm"

    [glb] = write_motion("glb", motions, tmp_path / "motion.glb", rig="unity")
    doc = glb_doc(glb)
    names = {n.name for n in doc.nodes}
    assert {"person_1", "person_2"} <= names and set(bone_names("unity")) <= names
    [solo] = write_motion("glb", motions, tmp_path / "solo.glb", person=2)
    assert "person_2" in {n.name for n in glb_doc(solo).nodes}
    assert "person_1" not in {n.name for n in glb_doc(solo).nodes}
    assert set(bone_names("mixamo")) <= {n.name for n in glb_doc(solo).nodes}  # the default

    [vrma] = write_motion("vrma", motions, tmp_path / "motion.vrma")
    assert "VRMC_vrm_animation" in glb_doc(vrma).extensionsUsed
    assert not list(tmp_path.rglob("*.partial"))


def faceless_character(motions: list[PersonMotion]) -> bytes:
    """A skinned GLB whose bones are called bone_0 … (no humanoid names to find)."""
    doc = pygltflib.GLTF2.load_from_bytes(glb_bytes(motions[:1], "xnect"))
    for i, node in enumerate(doc.nodes):
        node.name = f"bone_{i}"
    return b"".join(doc.save_to_bytes())


def test_a_character_is_driven_or_refused_by_name(motions: list[PersonMotion],
                                                  tmp_path: Path) -> None:  # fmt: skip
    character = glb_bytes(motions[:1], "unity")  # a humanoid: Unity's bone names
    [out] = write_motion("glb", motions, tmp_path / "hero.glb", character=character,
                         character_name="hero.glb", person=2)  # fmt: skip
    doc = glb_doc(out)
    assert doc.animations and set(bone_names("unity")) <= {n.name for n in doc.nodes}
    with pytest.raises(ExportError, match=r"robot\.glb: no humanoid skeleton: missing 15 of 15"):
        write_motion("glb", motions, tmp_path / "robot_motion.glb",
                     character=faceless_character(motions), character_name="robot.glb")  # fmt: skip
    assert not (tmp_path / "robot_motion.glb").exists()


@pytest.mark.parametrize(
    ("fmt", "out", "kwargs", "words"),
    [
        ("jsonl", "m.jsonl", {}, "JSON lines are written frame by frame"),
        ("glb", "m.glb", {"person": 9}, "person 9: not tracked (people: 1, 2)"),
        ("bvh", "m.bvh", {"character": b"glTF"}, "a character is written as .glb or .fbx"),
        ("vrma", "m.vrma", {"rig": "mixamo"}, "a VRMA names VRM humanoid bones"),
        ("bvh", "m.obj", {}, "BVH is written to a .bvh, a .zip or a folder"),
        ("obj", "m.obj", {}, "format: expected one of jsonl, bvh, glb, vrma, fbx"),
    ],
)  # fmt: skip
def test_refusals_are_one_line_and_write_nothing(
    motions: list[PersonMotion], tmp_path: Path, fmt: str, out: str, kwargs: dict, words: str
) -> None:
    with pytest.raises(ExportError) as err:
        write_motion(fmt, motions, tmp_path / out, **kwargs)
    assert words in str(err.value) and "\n" not in str(err.value)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(("min_seconds", "words"), [
    (0.0, "no person was tracked"), (2.0, "no person was tracked for at least 2 s"),
])  # fmt: skip
def test_nobody_tracked(tmp_path: Path, min_seconds: float, words: str) -> None:
    with pytest.raises(ExportError, match=f"^{words}$"):
        write_motion("glb", [], tmp_path / "m.glb", min_seconds=min_seconds)
    assert not any(tmp_path.iterdir())


def test_saved_motions_read_back_identically(motions: list[PersonMotion], tmp_path: Path) -> None:
    no_contacts = PersonMotion(**{**motions[1].__dict__, "id": 7, "contacts": None})
    saved = [*motions, no_contacts]
    back = load_motions(save_motions(saved, tmp_path / "motion.npz"))
    assert [m.id for m in back] == [1, 2, 7] and back[2].contacts is None
    for a, b in zip(saved, back, strict=True):
        for f in fields(PersonMotion):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb)
            else:
                assert va == vb, f.name


def test_the_clients_suffixes_are_these() -> None:
    from xnect_client.formats import FORMATS as CLIENT_FORMATS
    from xnect_client.formats import SUFFIXES as CLIENT_SUFFIXES

    assert CLIENT_SUFFIXES == SUFFIXES and CLIENT_FORMATS == FORMATS
