"""The user's own character over REST and the client, on a real worker: Blender's human
meta-rig (exported to GLB by Blender itself) uploaded to a real clip, checked at once, and the
clip's motion given back on the character's own bones (GLB; the Khronos validator reads it);
a character without a humanoid refused in one line naming the bones it misses."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pygltflib
import pytest
from _server import write_clip
from _support.server import LiveServer, video_frames

EXPORT_TESTS = Path(__file__).resolve().parents[1] / "export"
JS = Path(__file__).resolve().parents[1] / "js"

needs_blender = pytest.mark.skipif(shutil.which("blender") is None,
                                   reason="Blender is not installed")  # fmt: skip


@pytest.fixture(scope="module")
def metarig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Blender's human meta-rig, skinned to boxes, exported by Blender's glTF exporter."""
    out = tmp_path_factory.mktemp("character") / "metarig.glb"
    done = subprocess.run(
        ["blender", "-b", "--factory-startup", "--python",
         str(EXPORT_TESTS / "blender_metarig.py"), "--", str(out)],
        capture_output=True, text=True, timeout=300,
        env={"PATH": "/usr/bin:/bin", "HOME": str(out.parent)},
    )  # fmt: skip
    assert done.returncode == 0 and out.is_file(), done.stdout[-2000:] + done.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def done_clip(
    server: LiveServer, vtest_avi: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    path = write_clip(tmp_path_factory.mktemp("clip") / "walkers.avi",
                      video_frames(vtest_avi, 40, start=540))  # fmt: skip
    with httpx.Client(base_url=server.url, timeout=60.0) as http:
        r = http.post("/v1/clips", content=path.read_bytes(), params={"filename": path.name},
                      headers={"Content-Type": "video/x-msvideo"})  # fmt: skip
        assert r.status_code == 201, r.text
        clip: dict[str, Any] = r.json()
        deadline = time.monotonic() + 400
        while http.get(f"/v1/clips/{clip['id']}").json()["state"] != "done":
            assert time.monotonic() < deadline, "the clip did not finish"
            time.sleep(0.2)
    return clip


def no_humanoid() -> bytes:
    """A GLB of a three-bone chain with names no preset knows."""
    gltf = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(name="root", children=[1]), pygltflib.Node(name="a", children=[2],
               translation=[0, 1, 0]), pygltflib.Node(name="b", translation=[0, 1, 0])],
    )  # fmt: skip
    data: bytes = b"".join(gltf.save_to_bytes())
    return data


@needs_blender
def test_a_character_over_rest_gets_the_clips_motion_on_its_own_bones(
    http: httpx.Client, server: LiveServer, done_clip: dict[str, Any], metarig: Path, tmp_path: Path
) -> None:
    clip, token = done_clip["id"], {"X-Clip-Token": done_clip["token"]}
    url = f"/v1/clips/{clip}"
    # no character yet: a clear 409; a character asked of a format that cannot hold one: 422
    r = http.get(f"{url}/result", params={"format": "glb", "character": "true"}, headers=token)
    assert r.status_code == 409 and "PUT" in r.json()["detail"]
    r = http.get(f"{url}/result", params={"format": "vrma", "character": "true"}, headers=token)
    assert r.status_code == 422
    # a character without a humanoid: one line naming what it misses, nothing kept
    r = http.put(f"{url}/character", content=no_humanoid(), params={"filename": "chain.glb"},
                 headers=token)  # fmt: skip
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "\n" not in detail and "hips" in detail and "chain.glb" in detail
    assert http.put(f"{url}/character", content=b"", headers=token).status_code == 411
    assert http.put(f"{url}/character", content=metarig.read_bytes()).status_code in (401, 403)
    # Blender's meta-rig: found by its Rigify names
    r = http.put(f"{url}/character", content=metarig.read_bytes(),
                 params={"filename": metarig.name}, headers=token)  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.json()["bones"] >= 15 and r.json()["name"] == "metarig.glb"
    r = http.get(f"{url}/result", params={"format": "glb", "character": "true"}, headers=token,
                 timeout=300)  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("model/gltf-binary")
    out = tmp_path / "driven.glb"
    out.write_bytes(r.content)
    ours = pygltflib.GLTF2().load_binary(str(out))
    theirs = pygltflib.GLTF2().load_binary(str(metarig))
    assert [n.name for n in ours.nodes] == [n.name for n in theirs.nodes]  # its own bones
    assert len(ours.meshes) == len(theirs.meshes) and ours.skins
    animated = {ch.target.node for a in ours.animations for ch in a.channels}
    names = {ours.nodes[i].name for i in animated}
    assert {"thigh.L", "shin.R", "upper_arm.L", "spine"} <= names, sorted(names)
    if shutil.which("node") and (JS / "node_modules" / "gltf-validator").is_dir():
        done = subprocess.run(["node", str(JS / "validate.mjs"), str(out)], capture_output=True,
                              text=True, timeout=120, check=True)  # fmt: skip
        issues = json.loads(done.stdout.splitlines()[0])["issues"]
        print(f"validator: {issues['numErrors']} errors, {issues['numWarnings']} warnings")
        assert issues["numErrors"] == 0, issues["messages"]


@needs_blender
def test_the_client_uploads_a_character_and_writes_it_driven(
    server: LiveServer, vtest_avi: Path, metarig: Path, tmp_path: Path
) -> None:
    from xnect_client.cli import main as cli_main

    clip = write_clip(tmp_path / "walkers.avi", video_frames(vtest_avi, 30, start=540))
    out = tmp_path / "mine.glb"
    assert cli_main(["--url", server.url, "upload", str(clip), "--out", str(out),
                     "--character", str(metarig), "--quiet"]) == 0  # fmt: skip
    driven = pygltflib.GLTF2().load_binary(str(out))
    assert any(n.name == "thigh.L" for n in driven.nodes) and driven.animations
    # refused before anything is uploaded: a character asked of a format that has no place
    bad = tmp_path / "mine.vrma"
    assert cli_main(["--url", server.url, "upload", str(clip), "--out", str(bad),
                     "--character", str(metarig), "--quiet"]) == 2  # fmt: skip
    assert not bad.exists()
