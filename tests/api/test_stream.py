"""Live sessions end to end: real worker, real WebSocket client, real zenoh subscriber."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import msgpack
import numpy as np
from _server import create_session
from _support.server import LiveServer
from websockets.sync.client import connect

SUBSCRIBER = textwrap.dedent(
    """
    import json, sys, time, msgpack, zenoh
    endpoint, key, n, timeout = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    got = []
    with zenoh.open(conf) as session:
        on = lambda s: got.append(msgpack.unpackb(s.payload.to_bytes()))  # noqa: E731
        sub = session.declare_subscriber(key, on)
        time.sleep(1.0)
        print("ready", flush=True)
        end = time.monotonic() + timeout
        while len(got) < n and time.monotonic() < end:
            time.sleep(0.05)
    for g in got:
        print(json.dumps(g), flush=True)
    """
)


def ws_url(session: dict[str, Any], fmt: str = "msgpack") -> str:
    return f"{session['ws_url']}?token={session['token']}&format={fmt}"


def send_frame(ws: Any, seq: int, image: bytes) -> None:
    ws.send(msgpack.packb({"seq": seq, "timestamp_us": 1_000_000 + seq * 100_000, "image": image}))


def test_ws_stream_of_a_real_video_has_stable_ids_and_zenoh_sees_the_same_results(
    server: LiveServer, http: httpx.Client, vtest_jpegs: list[bytes]
) -> None:
    session = create_session(http)
    frames = vtest_jpegs[:20]
    sub = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, server.zenoh, session["zenoh"]["skeletons"],
         str(len(frames)), "90"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert sub.stdout is not None
    assert sub.stdout.readline().strip() == "ready"
    results: list[dict[str, Any]] = []
    with connect(ws_url(session), max_size=1 << 24) as ws:
        for seq, image in enumerate(frames):  # paced: one frame in flight, none dropped
            send_frame(ws, seq, image)
            msg = msgpack.unpackb(ws.recv(timeout=60))
            assert msg["type"] == "result", msg
            results.append(msg)
    out, _ = sub.communicate(timeout=120)
    bus = [json.loads(line) for line in out.splitlines() if line.strip()]

    assert [r["frame"] for r in results] == list(range(len(frames)))
    assert all(r["session_id"] == session["id"] for r in results)
    assert all((r["width"], r["height"]) == (768, 576) for r in results)
    assert all(r["received_us"] <= r["processed_us"] for r in results)
    ids = [[p["id"] for p in r["people"]] for r in results]
    assert sum(len(i) for i in ids) >= 2 * len(frames), f"too few people tracked: {ids}"
    # Stable ids: people seen in one frame are mostly seen under the same id in the next.
    kept = sum(len(set(a) & set(b)) for a, b in itertools.pairwise(ids[2:]))
    total = sum(len(a) for a in ids[2:-1])
    assert kept >= 0.7 * total, f"ids not stable: {ids}"
    most = max(len(i) for i in ids)
    assert len({i for f in ids for i in f}) <= most + 4, f"too many distinct ids: {ids}"
    person = results[-1]["people"][0]
    for key in ("joints_3d", "joints_2d", "confidence", "rotations", "root_position", "dofs"):
        assert key in person, f"result person lacks {key}"
    assert person["root_position"][2] > 0.5, "root should be in front of the camera (z > 0)"

    # The zenoh subscriber in another process got the very same results.
    assert [b["frame"] for b in bus] == [r["frame"] for r in results]
    for b, r in zip(bus, results, strict=True):
        assert b["people"] == r["people"]


def test_ws_json_format_and_drop_oldest_when_frames_come_too_fast(
    http: httpx.Client, vtest_jpegs: list[bytes]
) -> None:
    session = create_session(http)
    sent = 15
    with connect(ws_url(session, "json"), max_size=1 << 24) as ws:
        for seq in range(sent):  # as fast as the socket takes them
            send_frame(ws, seq, vtest_jpegs[seq])
        results: list[dict[str, Any]] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            info = http.get(f"/v1/sessions/{session['id']}").json()
            done = info["frames_processed"] + info["frames_dropped"]
            if done == sent and len(results) == info["frames_processed"]:
                break
            try:
                text = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            assert isinstance(text, str), "format=json answers text messages"
            results.append(json.loads(text))
    assert info["frames_received"] == sent
    assert info["frames_dropped"] > 0, "15 frames at once must overflow a 2-frame queue"
    assert len(results) + info["frames_dropped"] == sent
    seqs = [r["frame"] for r in results]
    assert seqs == sorted(seqs) and seqs[-1] == sent - 1, "the newest frame is never dropped"
    assert results[-1]["dropped"] == info["frames_dropped"]


def test_http_frame_returns_the_result_of_a_real_image(
    http: httpx.Client, shared_data: Path
) -> None:
    data = (shared_data / "coco" / "000000196141.jpg").read_bytes()
    session = create_session(http, width=640, height=429)
    r = http.post(
        f"/v1/sessions/{session['id']}/frames",
        content=data,
        params={"seq": 7, "timestamp_us": 123},
        headers={"Content-Type": "image/jpeg", "X-Session-Token": session["token"]},
    )
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["frame"] == 7 and result["timestamp_us"] == 123
    assert result["session_id"] == session["id"]
    assert len(result["people"]) >= 2, "this COCO image holds several people"
    for p in result["people"]:
        assert len(p["joints_2d"]) == len(p["joints_3d"]) == len(p["confidence"]) == 28
    info = http.get(f"/v1/sessions/{session['id']}").json()
    assert info["frames_processed"] == 1


def test_the_last_processed_frame_is_served_as_a_jpeg_to_the_token_holder(
    http: httpx.Client, shared_data: Path
) -> None:
    """The viewer's video: GET /v1/sessions/{id}/frame.jpg is the frame of the latest result,
    scaled to the asked width, for holders of the session's token only."""
    path = shared_data / "coco" / "000000196141.jpg"
    session = create_session(http, width=640, height=429)
    url, token = f"/v1/sessions/{session['id']}/frame.jpg", {"X-Session-Token": session["token"]}
    none_yet = http.get(url, headers=token)
    assert none_yet.status_code == 404 and "no frame yet" in none_yet.json()["detail"]
    r = http.post(
        f"/v1/sessions/{session['id']}/frames", content=path.read_bytes(),
        params={"seq": 41, "timestamp_us": 5},
        headers={"Content-Type": "image/jpeg", **token},
    )  # fmt: skip
    assert r.status_code == 200, r.text
    assert http.get(url).status_code == 403
    assert http.get(url, headers={"X-Session-Token": "wrong"}).status_code == 403
    assert http.get("/v1/sessions/nope/frame.jpg", headers=token).status_code == 404
    assert http.get(url, params={"width": 8}, headers=token).status_code == 422
    got = http.get(url, params={"width": 320, "token": session["token"]})
    assert got.status_code == 200 and got.headers["content-type"] == "image/jpeg"
    assert got.headers["x-xnect-frame"] == "41" and got.headers["cache-control"] == "no-store"
    image = cv2.imdecode(np.frombuffer(got.content, np.uint8), cv2.IMREAD_COLOR)
    frame = cv2.imread(str(path))
    assert image.shape == (round(429 * 320 / 640), 320, 3)
    expected = cv2.resize(frame, (320, image.shape[0]), interpolation=cv2.INTER_AREA)
    assert np.abs(image.astype(int) - expected).mean() < 6  # the same picture, JPEG-coded
    full = http.get(url, params={"width": 3840}, headers=token)  # never scaled up
    full_image = cv2.imdecode(np.frombuffer(full.content, np.uint8), cv2.IMREAD_COLOR)
    assert full_image.shape == frame.shape
    http.delete(f"/v1/sessions/{session['id']}", headers=token)


def test_sessions_crud_and_token(http: httpx.Client) -> None:
    k = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}
    s = create_session(
        http, width=640, height=480, ground_plane={"camera_height_m": 1.5, "pitch_deg": 10},
        options={"max_people": 3},
    )  # fmt: skip
    assert s["camera"]["source"] == "default_fov" and s["camera"]["fov_deg"] == 60.0
    t = http.post("/v1/sessions", json={"camera": {"width": 640, "height": 480, "intrinsics": k}})
    assert t.status_code == 201 and t.json()["camera"]["fx"] == 500.0
    listed = {x["id"] for x in http.get("/v1/sessions").json()["sessions"]}
    assert {s["id"], t.json()["id"]} <= listed
    assert all("token" not in x for x in http.get("/v1/sessions").json()["sessions"])
    got = http.get(f"/v1/sessions/{s['id']}").json()
    assert got["ground_plane"] == {"camera_height_m": 1.5, "pitch_deg": 10.0, "roll_deg": 0.0}
    # The given plane is the session's floor, and defines its world frame.
    assert got["floor"]["source"] == "given" and got["floor"]["confidence"] == 1.0
    assert got["floor"]["height_m"] == 1.5 and got["floor"]["pitch_deg"] == 10.0
    assert got["floor"]["camera_position"] == [0.0, 1.5, 0.0]
    assert got["zenoh"]["frames"] == f"xnect/v1/sessions/{s['id']}/frames"
    assert http.delete(f"/v1/sessions/{s['id']}").status_code == 403
    assert (
        http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": "x"}).status_code == 403
    )
    r = http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": s["token"]})
    assert r.status_code == 204
    assert http.get(f"/v1/sessions/{s['id']}").status_code == 404
    http.delete(f"/v1/sessions/{t.json()['id']}", headers={"X-Session-Token": t.json()["token"]})
