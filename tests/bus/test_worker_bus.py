"""`WorkerBus` on real zenoh sessions over loopback TCP (no multicast scouting)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from _support.net import free_port
from xnect.bus import keys
from xnect.bus.zenoh_bus import WorkerBus, make_config


def wait_for(cond: Any, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "condition not met in time"
        time.sleep(0.02)


@pytest.fixture()
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(make_config(listen=[endpoint])) as worker,
        zenoh.open(make_config(connect=[endpoint])) as client,
    ):
        time.sleep(0.5)
        yield worker, client


def test_keys_round_trip() -> None:
    assert keys.frames_key("abc") == "xnect/v1/sessions/abc/frames"
    assert keys.session_of_frames_key(keys.frames_key("abc")) == "abc"
    for other in ("xnect/v1/sessions/abc/skeletons", "xnect/v1/sessions/frames", "a/b/c/d/frames"):
        assert keys.session_of_frames_key(other) is None


def test_presence_status_frames_and_publishing(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    worker, client = pair
    frames: list[tuple[str, bytes]] = []
    status = {"worker_id": "w-test", "sessions": [], "load": 0.25}
    bus = WorkerBus(worker, "w-test", lambda sid, data: frames.append((sid, data)), lambda: status)
    try:
        time.sleep(0.3)
        alive = [str(r.ok.key_expr) for r in client.liveliness().get("xnect/v1/workers/*") if r.ok]
        assert alive == ["xnect/v1/workers/w-test"]
        replies = [r.ok for r in client.get("xnect/v1/workers/*") if r.ok]
        assert [json.loads(r.payload.to_bytes()) for r in replies] == [status]
        assert str(replies[0].key_expr) == "xnect/v1/workers/w-test"

        client.put(keys.frames_key("s1"), b"frame-bytes")
        client.put("xnect/v1/sessions/s1/skeletons", b"not for the worker")
        wait_for(lambda: len(frames) == 1)
        assert frames == [("s1", b"frame-bytes")]

        got: list[tuple[str, bytes]] = []
        sub = client.declare_subscriber(
            "xnect/v1/sessions/s1/*", lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
        )
        bus.open_session("s1")
        time.sleep(0.3)
        bus.publish("s1", b"result")
        bus.publish("s1", b"oops", error=True)
        wait_for(lambda: len(got) == 2)
        assert sorted(got) == [
            ("xnect/v1/sessions/s1/errors", b"oops"),
            ("xnect/v1/sessions/s1/skeletons", b"result"),
        ]
        sub.undeclare()
    finally:
        bus.close()
    time.sleep(0.3)
    gone = [r.ok for r in client.liveliness().get("xnect/v1/workers/*") if r.ok]
    assert gone == [], "the liveliness token goes away with the worker"
