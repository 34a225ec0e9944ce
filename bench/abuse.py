"""Abuse suite: every attack of issue 12 against a real `xnect serve` on loopback, beside a
healthy session that streams real frames at its own pace. Prints one JSON object.

    .venv/bin/python bench/abuse.py [--video vtest.avi] [--rounds 3] [--fps 5]

Pass: no answer ≥ 500, the healthy session answers every frame it sends, and the server's
RSS after the run is at most 10 % above before (less is fine: the worker hands memory back
when idle). Exit 0; otherwise exit 1 with the reasons.
Runs in about a minute; nothing leaves 127.0.0.1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import msgpack
import numpy as np
from websockets.sync.client import connect
from xnect_bench.runtime import free_port

REPO = Path(__file__).resolve().parents[1]
VIDEO = Path("/usr/share/doc/opencv-doc/examples/data/vtest.avi")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@contextlib.contextmanager
def worker(*extra: str) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """A real `xnect serve` on a free loopback port (no zenoh, its own data folder), ready;
    yields its URL and process, then stops it (SIGINT) and removes the folder."""
    port, data = free_port(), Path(tempfile.mkdtemp(prefix="xnect-bench-"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(REPO / p) for p in
                                                      ("service", "models", "client")))  # fmt: skip
    log = (data / "server.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "xnect.cli", "serve", "--port", str(port), "--no-zenoh",
         "--data-dir", str(data / "worker"), "--log-format", "json", *extra],
        env=env, stdout=log, stderr=log,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        yield url, proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        shutil.rmtree(data, ignore_errors=True)


def frame_size(jpeg: bytes) -> tuple[int, int]:
    """(width, height) of a JPEG."""
    h, w = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape[:2]
    return w, h


def jpegs(video: Path, n: int) -> list[bytes]:
    cap = cv2.VideoCapture(str(video))
    out = []
    while len(out) < n:
        ok, frame = cap.read()
        if not ok:
            break
        out.append(cv2.imencode(".jpg", frame)[1].tobytes())
    cap.release()
    return out


def attacks(url: str, jpg: bytes, session: dict[str, Any]) -> list[tuple[str, Callable[[], int]]]:
    """(name, call returning the HTTP status or WebSocket outcome code)."""
    sid, tok = session["id"], session["token"]
    frames = f"{url}/v1/sessions/{sid}/frames"
    ok_hdr = {"Content-Type": "image/jpeg", "X-Session-Token": tok}
    cam = '"camera": {"width": 640, "height": 480'

    def post_json(body: str) -> Callable[[], int]:
        return lambda: (
            httpx.post(
                f"{url}/v1/sessions",
                content=body,
                timeout=30,
                headers={"Content-Type": "application/json"},
            ).status_code
        )

    def ws_status(path: str) -> Callable[[], int]:
        def run() -> int:
            try:
                with connect(f"{url.replace('http', 'ws')}{path}", open_timeout=10):
                    return 101
            except Exception as exc:  # websockets raises InvalidStatus with the response
                response = getattr(exc, "response", None)
                return int(getattr(response, "status_code", 0) or 0)

        return run

    def ws_frame(message: bytes) -> Callable[[], int]:
        def run() -> int:
            with connect(f"{url.replace('http', 'ws')}/v1/sessions/{sid}/stream?token={tok}",
                         max_size=1 << 24) as ws:  # fmt: skip
                ws.send(message)
                reply = msgpack.unpackb(ws.recv(timeout=60))
                return 400 if reply.get("type") == "error" else 200

        return run

    big_json = "{" + cam + '}, "pad": "' + "x" * (50 << 20) + '"}'
    return [
        ("NaN fov", post_json('{' + cam + ', "fov_deg": NaN}}')),
        ("Infinity fx", post_json('{' + cam + ', "intrinsics": {"fx": Infinity, "fy": 1, '
                                  '"cx": 1, "cy": 1}}}')),
        ("NaN filter_beta", post_json('{' + cam + '}, "options": {"filter_beta": NaN}}')),
        ("NaN ground plane", post_json('{' + cam + '}, "ground_plane": {"camera_height_m": NaN}}')),
        ("pitch 90", post_json('{' + cam + '}, "ground_plane": {"camera_height_m": 1, '
                               '"pitch_deg": 90}}')),
        ("fx 1e-300", post_json('{' + cam + ', "intrinsics": {"fx": 1e-300, "fy": 500, '
                                '"cx": 1, "cy": 1}}}')),
        ("50 MB JSON", post_json(big_json)),
        ("10 MB bad field", post_json('{"camera": {"width": "' + "z" * (10 << 20) + '"}}')),
        ("clip intrinsics inf", lambda: httpx.post(
            f"{url}/v1/clips?intrinsics=inf,inf,nan,nan", content=b"x" * 100, timeout=30,
            headers={"Content-Type": "video/x-msvideo"}).status_code),
        ("token %C3%A9", lambda: httpx.post(f"{frames}?token=%C3%A9", content=jpg, timeout=30,
                                            headers={"Content-Type": "image/jpeg"}).status_code),
        ("token header \\xe9", lambda: httpx.post(
            frames, content=jpg, timeout=30,
            headers={"Content-Type": "image/jpeg", "X-Session-Token": b"\xe9"}).status_code),
        ("delete with \\xe9", lambda: httpx.delete(
            f"{url}/v1/sessions/{sid}", headers={"X-Session-Token": b"\xe9"}).status_code),
        ("bearer \\xe9", lambda: httpx.get(f"{url}/v1/sessions",
                                           headers={"Authorization": b"Bearer \xe9"}).status_code),
        ("api_key %C3%A9", lambda: httpx.get(f"{url}/v1/sessions?api_key=%C3%A9").status_code),
        ("ws token %C3%A9", ws_status(f"/v1/sessions/{sid}/stream?token=%C3%A9")),
        ("seq 2^64 over HTTP", lambda: httpx.post(frames, params={"seq": 2**64}, content=jpg,
                                                  headers=ok_hdr, timeout=60).status_code),
        ("seq 2^64-1 on the WebSocket", ws_frame(
            msgpack.packb({"seq": 2**64 - 1, "timestamp_us": 1, "image": jpg}))),
        ("/viewer/%00", lambda: httpx.get(f"{url}/viewer/%00").status_code),
        ("frame.jpg token %C3%A9", lambda: httpx.get(
            f"{url}/v1/sessions/{sid}/frame.jpg?token=%C3%A9").status_code),
        ("frame.jpg width 10^9", lambda: httpx.get(
            f"{url}/v1/sessions/{sid}/frame.jpg?width=1000000000&token=x").status_code),
        ("garbage frame", lambda: httpx.post(frames, content=b"\x00" * 999, headers=ok_hdr,
                                             timeout=30).status_code),
        ("unknown session", lambda: httpx.post(f"{url}/v1/sessions/0000000000000000/frames",
                                               content=jpg, headers=ok_hdr).status_code),
    ]  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", default=str(VIDEO))
    ap.add_argument("--rounds", type=int, default=3, help="times every attack is replayed")
    ap.add_argument("--fps", type=float, default=5.0, help="the healthy session's send rate")
    args = ap.parse_args()
    with worker() as (url, proc):
        frames = jpegs(Path(args.video), 200)
        w, h = frame_size(frames[0])
        healthy = httpx.post(
            f"{url}/v1/sessions", json={"camera": {"width": w, "height": h}}
        ).json()
        target = httpx.post(f"{url}/v1/sessions", json={"camera": {"width": w, "height": h}}).json()
        # warm up, then the baseline RSS
        for f in frames[:5]:
            httpx.post(
                f"{url}/v1/sessions/{healthy['id']}/frames",
                content=f,
                timeout=120,
                headers={"Content-Type": "image/jpeg", "X-Session-Token": healthy["token"]},
            )
        before = rss_mb(proc.pid)
        stop = threading.Event()
        sent = answered = 0

        def stream() -> None:
            nonlocal sent, answered
            ws_url = f"{url.replace('http', 'ws')}/v1/sessions/{healthy['id']}/stream"
            with connect(f"{ws_url}?token={healthy['token']}", max_size=1 << 24) as ws:
                k = 0
                while not stop.is_set():
                    t0 = time.monotonic()
                    ws.send(msgpack.packb({"seq": 1000 + k, "timestamp_us": time.time_ns() // 1000,
                                           "image": frames[k % len(frames)]}))  # fmt: skip
                    sent += 1
                    reply = msgpack.unpackb(ws.recv(timeout=60))
                    answered += reply.get("type") == "result"
                    k += 1
                    time.sleep(max(0.0, 1.0 / args.fps - (time.monotonic() - t0)))

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        results: dict[str, list[int]] = {}
        for _ in range(args.rounds):
            for name, call in attacks(url, frames[0], target):
                try:
                    code = call()
                except httpx.HTTPError as exc:
                    code = -1
                    print(f"{name}: {exc}", file=sys.stderr)
                results.setdefault(name, []).append(code)
        stop.set()
        streamer.join(90)
        time.sleep(2.0)
        after = rss_mb(proc.pid)
        server_errors = {k: v for k, v in results.items() if any(c >= 500 or c < 0 for c in v)}
        out = {
            "attacks": {k: sorted(set(v)) for k, v in results.items()},
            "responses_ge_500": sum(c >= 500 for v in results.values() for c in v),
            "healthy_sent": sent,
            "healthy_answered": answered,
            "rss_mb_before": round(before, 1),
            "rss_mb_after": round(after, 1),
            "rss_change": round(after / before - 1.0, 3),
        }
        problems = []
        if server_errors:
            problems.append(f"answers ≥ 500 or no answer: {sorted(server_errors)}")
        if answered != sent or sent == 0:
            problems.append(f"healthy session answered {answered} of {sent}")
        if out["rss_change"] > 0.10:  # a leak; less after (memory handed back when idle) is fine
            problems.append(f"RSS grew by {out['rss_change']:+.1%}")
        out["pass"] = not problems
        out["problems"] = problems
        print(json.dumps(out, indent=1))
        return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
