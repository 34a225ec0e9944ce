"""Soak: N live sessions streaming real frames at F fps each for M minutes against a real
`xnect serve` on loopback; the server's RSS sampled every few seconds. Prints one JSON object.

    .venv/bin/python bench/soak.py [--sessions 8] [--fps 10] [--minutes 10] [--video vtest.avi]

Pass (issue 12): RSS flat (mean of the last minute within 5 % of the second minute), no
session lost; frames the server dropped (drop-oldest, counted in `FrameResult.dropped`) are
reported, not failures: N × F frames a second is more than a 2-core CPU processes.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
from abuse import VIDEO, frame_size, jpegs, rss_mb, worker
from websockets.sync.client import connect


def client(url: str, session: dict[str, Any], frames: list[bytes], fps: float,
           stop: threading.Event, stats: dict[str, Any]) -> None:  # fmt: skip
    """Send at `fps` and read whatever comes back (results and errors) on one WebSocket."""
    ws_url = f"{url.replace('http', 'ws')}/v1/sessions/{session['id']}/stream"
    try:
        with connect(f"{ws_url}?token={session['token']}", max_size=1 << 24) as ws:
            reader_done = threading.Event()

            def read() -> None:
                while not reader_done.is_set():
                    try:
                        msg = msgpack.unpackb(ws.recv(timeout=1.0))
                    except TimeoutError:
                        continue
                    except Exception:
                        return
                    if msg.get("type") == "result":
                        stats["results"] += 1
                        stats["dropped"] = max(stats["dropped"], msg.get("dropped") or 0)
                    else:
                        stats["errors"] += 1

            reader = threading.Thread(target=read, daemon=True)
            reader.start()
            k = 0
            while not stop.is_set():
                t0 = time.monotonic()
                ws.send(msgpack.packb({"seq": k, "timestamp_us": time.time_ns() // 1000,
                                       "image": frames[k % len(frames)]}))  # fmt: skip
                stats["sent"] += 1
                k += 1
                time.sleep(max(0.0, 1.0 / fps - (time.monotonic() - t0)))
            time.sleep(1.0)
            reader_done.set()
            reader.join(5)
    except Exception as exc:
        stats["lost"] = f"{type(exc).__name__}: {exc}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--video", default=str(VIDEO))
    ap.add_argument("--sample-s", type=float, default=5.0)
    args = ap.parse_args()
    with worker("--max-sessions", str(max(16, args.sessions))) as (url, proc):
        frames = jpegs(Path(args.video), 100)
        w, h = frame_size(frames[0])
        sessions = [
            httpx.post(f"{url}/v1/sessions", json={"camera": {"width": w, "height": h}}).json()
            for _ in range(args.sessions)
        ]
        stop = threading.Event()
        stats = [{"sent": 0, "results": 0, "errors": 0, "dropped": 0, "lost": None}
                 for _ in sessions]  # fmt: skip
        threads = [
            threading.Thread(target=client, args=(url, s, frames, args.fps, stop, st), daemon=True)
            for s, st in zip(sessions, stats, strict=True)
        ]
        t0 = time.monotonic()
        samples: list[tuple[float, float]] = [(0.0, rss_mb(proc.pid))]
        for t in threads:
            t.start()
        end = t0 + args.minutes * 60
        while time.monotonic() < end:
            time.sleep(args.sample_s)
            samples.append((time.monotonic() - t0, rss_mb(proc.pid)))
        stop.set()
        for t in threads:
            t.join(30)
        time.sleep(5.0)
        idle_after = rss_mb(proc.pid)

        def mean_between(a: float, b: float) -> float:
            vals = [r for t, r in samples if a <= t < b]
            return float(np.mean(vals)) if vals else float("nan")

        total = args.minutes * 60
        second = mean_between(60, 120) if total >= 120 else mean_between(total / 4, total / 2)
        last = (
            mean_between(total - 60, total + 1)
            if total >= 120
            else mean_between(total * 3 / 4, total + 1)
        )
        alive = [httpx.get(f"{url}/v1/sessions/{s['id']}").status_code == 200 for s in sessions]
        out = {
            "sessions": args.sessions, "fps_each": args.fps, "minutes": args.minutes,
            "sent": sum(s["sent"] for s in stats), "results": sum(s["results"] for s in stats),
            "errors": sum(s["errors"] for s in stats),
            "dropped_by_server": sum(s["dropped"] for s in stats),
            "sessions_lost": [s["lost"] for s in stats if s["lost"]] + [
                f"session {s['id']} gone" for s, ok in zip(sessions, alive, strict=True) if not ok
            ],
            "rss_mb_start": round(samples[0][1], 1), "rss_mb_second_minute": round(second, 1),
            "rss_mb_last_minute": round(last, 1), "rss_mb_idle_after": round(idle_after, 1),
            "rss_mb_max": round(max(r for _, r in samples), 1),
            "rss_last_vs_second": round(last / second - 1.0, 3),
        }  # fmt: skip
        out["pass"] = abs(out["rss_last_vs_second"]) <= 0.05 and not out["sessions_lost"]
        print(json.dumps(out, indent=1))
        return 0 if out["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
