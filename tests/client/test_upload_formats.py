"""`xnect-client upload clip --out motion.<suffix>` against a real worker: the file is in the
format its suffix names (a GLB is a GLB, a .zip a zip, a .bvh a BVH per person), `--rig` and
`--person` reach the server; an unknown suffix, or `--rig` with JSON lines, is one line and
exit 2 before anything is uploaded, and nothing is written."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import cv2
import httpx
import pygltflib
import pytest
from _support.server import LiveServer, video_frames
from xnect_client.cli import main as cli_main

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def clip(vtest_avi: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 frames of vtest.avi (from 540, where several people walk) as an MJPG AVI."""
    frames = video_frames(vtest_avi, 12, start=540)
    path = tmp_path_factory.mktemp("clip") / "walk.avi"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def upload(server: LiveServer, clip: Path, *args: str) -> int:
    return cli_main(["--url", server.url, "upload", str(clip), "--quiet", *args])


def clip_count(server: LiveServer) -> int:
    return len(httpx.get(server.url + "/v1/clips", timeout=30).json()["clips"])


def test_the_suffix_names_the_format(server: LiveServer, clip: Path, tmp_path: Path) -> None:
    glb = tmp_path / "motion.glb"
    assert upload(server, clip, "--out", str(glb), "--rig", "unity") == 0
    data = glb.read_bytes()
    assert data[:4] == b"glTF"
    doc = pygltflib.GLTF2.load_from_bytes(data)
    names = {n.name for n in doc.nodes}
    people = sorted(int(n[7:]) for n in names if n.startswith("person_") and n[7:].isdigit())
    assert people and "Hips" in names and doc.animations

    one = tmp_path / "one.glb"
    assert upload(server, clip, "--out", str(one), "--person", str(people[0])) == 0
    solo = {n.name for n in pygltflib.GLTF2.load_from_bytes(one.read_bytes()).nodes}
    assert f"person_{people[0]}" in solo and "mixamorig:Hips" in solo
    assert not any(f"person_{p}" in solo for p in people[1:])

    zpath = tmp_path / "motion.zip"
    assert upload(server, clip, "--out", str(zpath)) == 0
    with zipfile.ZipFile(io.BytesIO(zpath.read_bytes())) as zf:
        assert "index.json" in zf.namelist()
        assert {f"person_{p}.bvh" for p in people} <= set(zf.namelist())

    bvh = tmp_path / "motion.bvh"
    assert upload(server, clip, "--out", str(bvh), "--rig", "rigify") == 0
    written = sorted(tmp_path.glob("motion*.bvh"))
    assert written and all(p.read_text().startswith("HIERARCHY\nROOT spine\n") for p in written)
    assert not list(tmp_path.glob("*index*")) and not list(tmp_path.glob("*.partial"))


@pytest.mark.parametrize(
    ("out", "extra", "words"),
    [
        ("motion.obj", (), "--out {out}: unknown suffix '.obj'; expected .jsonl, .json, .ndjson"),
        ("motion", (), "unknown suffix '(none)'"),
        ("motion.jsonl", ("--rig", "mixamo"), "--rig and --person are for the motion files"),
    ],
)  # fmt: skip
def test_a_bad_out_is_refused_before_uploading(
    server: LiveServer, clip: Path, tmp_path: Path, out: str, extra: tuple[str, ...], words: str
) -> None:
    before = clip_count(server)
    target = tmp_path / out
    env = dict(os.environ, PYTHONPATH=str(REPO / "client"))
    done = subprocess.run(
        [sys.executable, "-m", "xnect_client.cli", "--url", server.url, "upload", str(clip),
         "--quiet", "--out", str(target), *extra],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and words.format(out=target) in lines[0], done.stderr
    assert not any(tmp_path.iterdir())
    assert clip_count(server) == before
