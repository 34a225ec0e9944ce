"""Clip jobs on a real worker: upload a real video, progress, its results in every motion
format (JSONL, BVH, GLB, VRMA, FBX; on a rig, of one person; refusals in one line), deletion,
and a kill -9 in the middle of a job followed by a restart that completes it."""

from __future__ import annotations

import io
import json
import shutil
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
import pygltflib
import pytest
from _server import write_clip
from _support.server import LiveServer, video_frames
from xnect.export.rigs import bone_names


@pytest.fixture(scope="module")
def clip_frames(vtest_avi: Path) -> list[Any]:
    return video_frames(vtest_avi, 40, start=540)


def upload(http: httpx.Client, path: Path, **params: Any) -> dict[str, Any]:
    r = http.post(
        "/v1/clips", content=path.read_bytes(), params={"filename": path.name, **params},
        headers={"Content-Type": "video/x-msvideo"},
    )  # fmt: skip
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def wait_state(
    http: httpx.Client, clip_id: str, done: Any, timeout: float = 240.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        info: dict[str, Any] = http.get(f"/v1/clips/{clip_id}").json()
        assert info["state"] != "failed", info
        if done(info):
            return info
        time.sleep(0.1)
    raise AssertionError(f"clip {clip_id} did not get there in {timeout} s: {info}")


def disposition(response: httpx.Response) -> str:
    """The file name the answer is to be saved as."""
    return response.headers["content-disposition"].split("filename=")[1].strip('"')


def bvh_files(response: httpx.Response) -> dict[str, str]:
    """name → BVH text, from either a zip of BVH files (and its index.json) or one BVH."""
    if response.headers["content-type"].startswith("application/zip"):
        with zipfile.ZipFile(io.BytesIO(response.content)) as zf:
            index = json.loads(zf.read("index.json"))
            assert index["units"] == "cm" and index["rig"] == "xnect"
            return {n: zf.read(n).decode() for n in zf.namelist() if n != "index.json"}
    return {disposition(response): response.text}


def check_bvh(files: dict[str, str], ids: set[int]) -> None:
    assert set(files) == {f"person_{i}.bvh" for i in ids}
    for name, text in files.items():
        assert text.startswith("HIERARCHY"), name
        assert "\nMOTION\n" in text and "Frames:" in text, name


def test_clip_upload_progress_results_and_delete(
    http: httpx.Client, server: LiveServer, clip_frames: list[Any], tmp_path: Path
) -> None:
    path = write_clip(tmp_path / "walk.avi", clip_frames[:30])
    clip = upload(http, path, ground_plane="6,25")  # the floor given: it wins
    assert clip["state"] in ("queued", "running")
    assert (clip["width"], clip["height"], clip["frames_total"]) == (768, 576, 30)
    assert clip["video_fps"] == pytest.approx(10.0)
    token = {"X-Clip-Token": clip["token"]}
    r = http.get(f"/v1/clips/{clip['id']}/result", headers=token)
    detail = r.json()["detail"]
    assert r.status_code == 409 and ("is queued" in detail or "is running" in detail), detail
    folder = Path(server.data_dir) / "clips" / clip["id"]
    seen_running = wait_state(
        http, clip["id"], lambda c: c["frames_done"] > 0 or c["state"] == "done"
    )
    if seen_running["state"] == "running":
        assert not (folder / "result.jsonl").exists(), "result visible before the job is done"
    info = wait_state(http, clip["id"], lambda c: c["state"] == "done")
    assert info["progress"] == 1.0 and info["frames_done"] == 30 and info["fps"] > 0

    assert http.get(f"/v1/clips/{clip['id']}/result").status_code == 403
    assert (
        http.get(f"/v1/clips/{clip['id']}/result", headers={"X-Clip-Token": "x"}).status_code == 403
    )
    r = http.get(f"/v1/clips/{clip['id']}/result", params={"format": "jsonl"}, headers=token)
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    lines = [json.loads(line) for line in r.text.splitlines()]
    assert [x["frame"] for x in lines] == list(range(30))
    assert all((x["width"], x["height"]) == (768, 576) for x in lines)
    ts = [x["timestamp_us"] for x in lines]
    assert ts == sorted(ts) and ts[1] - ts[0] == pytest.approx(100_000, abs=1000)
    ids = {p["id"] for x in lines for p in x["people"]}
    assert ids and info["people"] == len(ids)
    assert all(x["floor"]["source"] == "given" and x["floor"]["height_m"] == 6.0 for x in lines)
    assert all(len(p["world_joints_3d"]) == 28 for x in lines for p in x["people"])

    r = http.get(f"/v1/clips/{clip['id']}/result", params={"format": "bvh"}, headers=token)
    assert r.status_code == 200, r.text
    check_bvh(bvh_files(r), ids)
    check_motion_formats(http, clip["id"], token, ids, folder)

    assert http.delete(f"/v1/clips/{clip['id']}").status_code == 403
    assert http.delete(f"/v1/clips/{clip['id']}", headers=token).status_code == 204
    assert http.get(f"/v1/clips/{clip['id']}").status_code == 404
    assert not folder.exists()


def glb_nodes(response: httpx.Response) -> set[str]:
    assert response.content[:4] == b"glTF", response.content[:40]
    doc = pygltflib.GLTF2.load_from_bytes(response.content)
    return {n.name for n in doc.nodes}


def check_motion_formats(
    http: httpx.Client, clip_id: str, token: dict[str, str], ids: set[int], folder: Path
) -> None:
    """GLB (all people, and one on a rig), one person's BVH, VRMA, FBX (or 501 without
    Blender), the refusals, the exports kept for the next request, and a clip finished by an
    older worker (BVH zip only)."""
    url = f"/v1/clips/{clip_id}/result"

    def get(**params: Any) -> httpx.Response:
        return http.get(url, params=params, headers=token, timeout=300)

    r = get(format="glb")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    assert disposition(r) == f"{clip_id}.glb"
    people = {int(n.split("_")[1]) for n in glb_nodes(r) if n.count("_") == 1
              and n.startswith("person_")}  # fmt: skip
    assert people and people <= ids
    assert set(bone_names("mixamo")) <= glb_nodes(r)
    assert get(format="glb").content == r.content  # kept, not built again
    assert (folder / "export_glb_default_all.glb").is_file()
    pid = min(people)
    r = get(format="glb", rig="ue5", person=pid)
    assert r.status_code == 200 and disposition(r) == f"{clip_id}_person_{pid}.glb"
    nodes = glb_nodes(r)
    assert f"person_{pid}" in nodes and set(bone_names("ue5")) <= nodes
    assert not any(f"person_{other}" in nodes for other in people - {pid})
    r = get(format="bvh", person=pid, rig="mixamo")
    assert r.status_code == 200 and disposition(r) == f"person_{pid}.bvh"
    assert "ROOT mixamorig:Hips" in r.text
    r = get(format="vrma")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    assert r.content[:4] == b"glTF" and disposition(r) == f"{clip_id}.vrma"
    r = get(format="fbx")
    if shutil.which("blender", path="/usr/bin") or shutil.which("blender"):
        assert r.status_code == 200, r.text
        assert r.content[:18] == b"Kaydara FBX Binary" and disposition(r) == f"{clip_id}.fbx"
    else:
        assert r.status_code == 501 and "apt-get install blender python3-numpy" in r.text

    for params, words in (
        ({"format": "obj"}, "Input should be 'jsonl', 'bvh', 'glb', 'vrma' or 'fbx'"),
        ({"format": "glb", "rig": "bones"}, "Input should be 'xnect', 'mixamo'"),
        ({"format": "glb", "person": 999}, f"clip {clip_id}: person 999: not tracked"),
        ({"format": "vrma", "rig": "mixamo"}, "a VRMA names VRM humanoid bones"),
        ({"format": "jsonl", "rig": "mixamo"}, "rig and person are for the motion formats"),
    ):
        r = get(**params)
        assert r.status_code == 422 and words in r.text, (params, r.text)
    assert not list(folder.glob("*.partial"))

    # A clip an older worker finished: its BVH zip, no motion file.
    (folder / "result_motion.npz").rename(folder / "motion.npz.bak")
    with zipfile.ZipFile(folder / "result_bvh.zip", "w") as zf:
        zf.writestr(f"person_{pid}.bvh", "HIERARCHY\n")
    r = get(format="bvh")
    assert r.status_code == 200 and r.text == "HIERARCHY\n"
    r = get(format="glb", rig="ue5")
    assert r.status_code == 409 and "older worker" in r.json()["detail"]
    (folder / "result_bvh.zip").unlink()
    (folder / "motion.npz.bak").rename(folder / "result_motion.npz")


def test_kill9_during_a_clip_job_then_restart_completes_it(
    tmp_path: Path, clip_frames: list[Any], model_cache: Path | None
) -> None:
    data = tmp_path / "worker"
    short = write_clip(tmp_path / "short.avi", clip_frames[:5])
    long = write_clip(tmp_path / "long.avi", clip_frames)
    srv = LiveServer(data).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            first = upload(http, short)
            wait_state(http, first["id"], lambda c: c["state"] == "done")
            before = http.get(
                f"/v1/clips/{first['id']}/result", headers={"X-Clip-Token": first["token"]}
            ).content
            clip = upload(http, long)
            wait_state(
                http, clip["id"], lambda c: c["state"] == "running" and c["frames_done"] >= 4
            )
        srv.kill9()
    finally:
        srv.stop()
    folder = data / "clips" / clip["id"]
    assert not (folder / "result.jsonl").exists(), "killed mid-job: no final result may exist"
    assert not (folder / "result_motion.npz").exists()

    srv2 = LiveServer(data).start()
    try:
        with httpx.Client(base_url=srv2.url, timeout=60) as http:
            # The finished clip is still served, byte for byte.
            again = http.get(
                f"/v1/clips/{first['id']}/result", headers={"X-Clip-Token": first["token"]}
            )
            assert again.status_code == 200 and again.content == before
            info = wait_state(http, clip["id"], lambda c: c["state"] == "done")
            assert info["frames_done"] == 40
            token = {"X-Clip-Token": clip["token"]}
            lines = http.get(f"/v1/clips/{clip['id']}/result", headers=token).text.splitlines()
            frames = [json.loads(x)["frame"] for x in lines]
            assert frames == list(range(40)), "the job ran again from the start, once"
            ids = {p["id"] for x in lines for p in json.loads(x)["people"]}
            r = http.get(f"/v1/clips/{clip['id']}/result", params={"format": "bvh"}, headers=token)
            assert r.status_code == 200, r.text
            check_bvh(bvh_files(r), ids)
    finally:
        assert srv2.stop() == 0, srv2.tail()


def test_clip_without_tracking_gives_per_frame_jsonl_and_no_bvh(
    http: httpx.Client, clip_frames: list[Any], tmp_path: Path
) -> None:
    path = write_clip(tmp_path / "few.avi", clip_frames[:4])
    clip = upload(http, path, tracking="false", fov_deg=70)
    wait_state(http, clip["id"], lambda c: c["state"] == "done")
    token = {"X-Clip-Token": clip["token"]}
    lines = [
        json.loads(x)
        for x in http.get(f"/v1/clips/{clip['id']}/result", headers=token).text.splitlines()
    ]
    assert len(lines) == 4 and any(x["people"] for x in lines)
    assert all(p.get("id") is None and p["root_relative"] for x in lines for p in x["people"])
    r = http.get(f"/v1/clips/{clip['id']}/result", params={"format": "bvh"}, headers=token)
    assert r.status_code == 409 and "tracking=false" in r.json()["detail"]
    r = http.post(
        "/v1/clips", content=path.read_bytes(), params={"fov_deg": 70, "intrinsics": "1,1,1,1"}
    )
    assert r.status_code == 422 and "not both" in r.json()["detail"]
    r = http.post("/v1/clips", content=path.read_bytes(), params={"intrinsics": "1,2"})
    assert r.status_code == 422 and "fx,fy,cx,cy" in r.json()["detail"]
    for bad in ("6", "6,95", "nan,10", "x"):
        r = http.post("/v1/clips", content=path.read_bytes(), params={"ground_plane": bad})
        assert r.status_code == 422 and "HEIGHT,PITCH[,ROLL]" in r.json()["detail"], r.text
    http.delete(f"/v1/clips/{clip['id']}", headers=token)


def test_a_clip_without_its_floor_stands_on_the_floor_it_finds_from_the_first_frame(
    http: httpx.Client, server: LiveServer, vtest_avi: Path, tmp_path: Path
) -> None:
    """The worker reads the clip twice (the first pass finds the floor over the whole clip):
    every result, the first included, is on that floor; every person has contacts; the done
    clip carries its quality summary (people, seconds, the floor, foot sliding, jitter)."""
    path = write_clip(tmp_path / "walkers.avi", video_frames(vtest_avi, 80))
    clip = upload(http, path)
    info = wait_state(http, clip["id"], lambda c: c["state"] == "done", timeout=400)
    result = http.get(f"/v1/clips/{clip['id']}/result", headers={"X-Clip-Token": clip["token"]})
    rows = [json.loads(line) for line in result.text.splitlines()]
    assert len(rows) == 80
    assert {r["floor"]["source"] for r in rows} == {"estimated"}
    assert all(r["floor"] == rows[0]["floor"] for r in rows)
    people = [p for r in rows for p in r["people"]]
    assert people and all(len(p["contacts"]) == 2 for p in people)
    summary = info["summary"]
    assert summary["frames"] == 80 and summary["floor"]["source"] == "estimated"
    assert summary["floor"]["camera_height_m"] == pytest.approx(
        rows[0]["floor"]["height_m"], abs=1e-3
    )
    ids = {p["id"] for p in people}
    assert {p["id"] for p in summary["people"]} == ids
    for p in summary["people"]:
        seen = [r["frame"] for r in rows for q in r["people"] if q["id"] == p["id"]]
        assert (p["first_frame"], p["last_frame"], p["frames_seen"]) == (
            seen[0],
            seen[-1],
            len(seen),
        )
    print(f"summary: {len(ids)} people, FS {summary['fs_mm']} mm, jitter "
          f"{summary['jitter_m_s3']} m/s^3, floor {summary['floor']}")  # fmt: skip
    assert summary["fs_mm"] is not None and summary["fs_mm"] < 20
