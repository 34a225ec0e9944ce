"""Worker lifecycle: idle expiry, live frames served while a clip runs, graceful shutdown
re-queues the running clip, structured JSON logs."""

from __future__ import annotations

import json
import signal
import sqlite3
import time
from pathlib import Path

import httpx
from _server import create_session, write_clip
from _support.server import LiveServer, video_frames


def test_expiry_clip_yield_and_graceful_shutdown(
    tmp_path: Path, vtest_avi: Path, vtest_jpegs: list[bytes], model_cache: Path | None
) -> None:
    data = tmp_path / "worker"
    clip_path = write_clip(tmp_path / "c.avi", video_frames(vtest_avi, 40, start=540))
    srv = LiveServer(data, "--session-idle-s", "1").start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            idle = create_session(http)
            time.sleep(2.5)
            assert http.get(f"/v1/sessions/{idle['id']}").status_code == 404, "idle session expired"

            r = http.post("/v1/clips", content=clip_path.read_bytes(),
                          headers={"Content-Type": "video/x-msvideo"})  # fmt: skip
            clip = r.json()
            deadline = time.monotonic() + 120
            while http.get(f"/v1/clips/{clip['id']}").json()["frames_done"] < 2:
                assert time.monotonic() < deadline
                time.sleep(0.1)
            live = create_session(http)
            r = http.post(
                f"/v1/sessions/{live['id']}/frames", content=vtest_jpegs[0],
                headers={"Content-Type": "image/jpeg", "X-Session-Token": live["token"]},
            )  # fmt: skip
            assert r.status_code == 200
            during = http.get(f"/v1/clips/{clip['id']}").json()
            assert during["state"] == "running", "the live frame did not wait for the clip"
        assert srv.proc is not None
        srv.proc.send_signal(signal.SIGTERM)
        assert srv.proc.wait(60) == 0, srv.tail()
    finally:
        srv.stop()
    with sqlite3.connect(data / "clips.db") as db:
        state, done = db.execute(
            "SELECT state, frames_done FROM clips WHERE id=?", (clip["id"],)
        ).fetchone()
    assert (state, done) == ("queued", 0), "a graceful stop puts the running clip back in the queue"
    assert not list((data / "clips" / clip["id"]).glob("result*")), "no partial result left"
    records = [
        json.loads(line) for line in srv.log.read_text().splitlines() if line.startswith("{")
    ]
    msgs = {r["msg"] for r in records}
    assert {"session created", "session expired", "clip started", "worker stopped"} <= msgs
    assert any(r.get("session") == idle["id"] for r in records if r["msg"] == "session expired")
    assert all({"ts", "level", "logger", "msg"} <= set(r) for r in records)


CRASHING_CLIENT = """
import sys, time
import httpx, msgpack
from websockets.sync.client import connect
url, jpg_path = sys.argv[1], sys.argv[2]
s = httpx.post(url + "/v1/sessions", json={"camera": {"width": 768, "height": 576}}).json()
print(s["id"], flush=True)
ws = connect(s["ws_url"] + "?token=" + s["token"], max_size=1 << 24)
ws.send(msgpack.packb({"seq": 0, "timestamp_us": 1, "image": open(jpg_path, "rb").read()}))
ws.recv(timeout=120)
print("got a result", flush=True)
time.sleep(600)  # killed here, the socket never closed
"""


def test_sessions_of_clients_killed_after_a_frame_expire(
    tmp_path: Path, vtest_jpegs: list[bytes], model_cache: Path | None
) -> None:
    """Issue 12, defect 1, end to end: three game clients open a session, stream one frame,
    get its result and are SIGKILLed without closing; their sessions expire and the worker
    takes new ones (it does not answer 429 forever)."""
    import subprocess
    import sys

    from _support.server import REPO

    jpg = tmp_path / "f.jpg"
    jpg.write_bytes(vtest_jpegs[0])
    srv = LiveServer(tmp_path / "worker", "--session-idle-s", "2", "--max-sessions", "3").start()
    try:
        env = {"PYTHONPATH": str(REPO / "client"), "PATH": "/usr/bin:/bin"}
        procs, ids = [], []
        for _ in range(3):
            p = subprocess.Popen([sys.executable, "-c", CRASHING_CLIENT, srv.url, str(jpg)],
                                 stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
            assert p.stdout is not None
            ids.append(p.stdout.readline().strip())
            assert p.stdout.readline().strip() == "got a result"
            procs.append(p)
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            r = http.post("/v1/sessions", json={"camera": {"width": 768, "height": 576}})
            assert r.status_code == 429  # the worker is full
            for p in procs:
                p.send_signal(signal.SIGKILL)
                p.wait(10)
            deadline = time.monotonic() + 30
            while any(http.get(f"/v1/sessions/{i}").status_code == 200 for i in ids):
                assert time.monotonic() < deadline, "killed clients' sessions never expired"
                time.sleep(0.5)
            r = http.post("/v1/sessions", json={"camera": {"width": 768, "height": 576}})
            assert r.status_code == 201, r.text
    finally:
        srv.stop()
