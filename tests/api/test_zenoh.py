"""The worker on zenoh: presence, status, frames in and skeletons out, errors on the bus."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import msgpack
import pytest
import zenoh
from _server import create_session
from _support.server import LiveServer, post_frame
from xnect.bus.zenoh_bus import make_config


@pytest.fixture()
def bus(server: LiveServer) -> Iterator[zenoh.Session]:
    with zenoh.open(make_config(connect=[server.zenoh])) as session:
        time.sleep(0.5)
        yield session


def collect(session: zenoh.Session, key: str) -> tuple[Any, list[dict[str, Any]]]:
    got: list[dict[str, Any]] = []
    sub = session.declare_subscriber(
        key, lambda s: got.append(msgpack.unpackb(s.payload.to_bytes()))
    )
    return sub, got


def wait_len(items: list[Any], n: int, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while len(items) < n and time.monotonic() < end:
        time.sleep(0.05)
    assert len(items) >= n, f"got {len(items)} of {n}: {items}"


def test_worker_liveliness_and_status_queryable(bus: zenoh.Session, http: httpx.Client) -> None:
    s = create_session(http)
    tokens = [str(r.ok.key_expr) for r in bus.liveliness().get("xnect/v1/workers/*") if r.ok]
    assert len(tokens) == 1 and tokens[0].startswith("xnect/v1/workers/")
    replies = [r.ok for r in bus.get(tokens[0]) if r.ok]
    assert len(replies) == 1 and str(replies[0].key_expr) == tokens[0]
    status = json.loads(replies[0].payload.to_bytes())
    assert status["worker_id"] == tokens[0].rsplit("/", 1)[1]
    assert status["ready"] is True and status["models"] == "default"
    assert s["id"] in {x["id"] for x in status["sessions"]}
    for key in ("queue_depth", "busy", "batches", "clips_queued", "max_sessions"):
        assert key in status


def test_frames_over_zenoh_give_skeletons_and_bad_frames_give_errors(
    bus: zenoh.Session, http: httpx.Client, vtest_jpegs: list[bytes]
) -> None:
    s = create_session(http)
    keys = s["zenoh"]
    sub, results = collect(bus, keys["skeletons"])
    esub, errors = collect(bus, keys["errors"])
    time.sleep(0.5)
    pub = bus.declare_publisher(keys["frames"])
    for i in range(3):
        ts = 1000 + i * 100_000
        frame = {"seq": i, "timestamp_us": ts, "image": vtest_jpegs[i], "token": s["token"]}
        pub.put(msgpack.packb(frame))
        wait_len(results, i + 1)
    assert [r["frame"] for r in results] == [0, 1, 2]
    assert all(r["session_id"] == s["id"] and r["type"] == "result" for r in results)

    bad = [
        (msgpack.packb({"seq": 5, "timestamp_us": 10**9, "image": vtest_jpegs[0]}), "bad_token"),
        (msgpack.packb({"seq": 6, "timestamp_us": 10**9, "image": vtest_jpegs[0], "token": "x"}),
         "bad_token"),
        (b"\xc1not msgpack", "bad_message"),
        (msgpack.packb({"seq": 7, "timestamp_us": 10**9, "image": b"junk", "token": s["token"]}),
         "bad_image"),
    ]  # fmt: skip
    for payload, _ in bad:
        pub.put(payload)
    wait_len(errors, len(bad))
    assert [e["code"] for e in errors] == [c for _, c in bad]
    assert len(results) == 3, "no result for a refused frame"
    # The session goes on after the errors.
    pub.put(msgpack.packb({"seq": 8, "timestamp_us": 2 * 10**9, "image": vtest_jpegs[3],
                           "token": s["token"]}))  # fmt: skip
    wait_len(results, 4)
    assert results[-1]["frame"] == 8

    # A frame for a session that does not exist is answered on that session's errors key.
    gone_sub, gone = collect(bus, "xnect/v1/sessions/feedfacefeedface/errors")
    time.sleep(0.3)
    stray = {"seq": 1, "timestamp_us": 1, "image": vtest_jpegs[0], "token": "t"}
    bus.put("xnect/v1/sessions/feedfacefeedface/frames", msgpack.packb(stray))
    wait_len(gone, 1)
    assert gone[0]["code"] == "unknown_session"
    for entity in (sub, esub, gone_sub, pub):
        entity.undeclare()


def test_with_a_users_file_only_logged_in_clients_read_the_bus(
    tmp_path: Any, vtest_jpegs: list[bytes]
) -> None:
    """A worker started with --zenoh-users-file: a client without a login, or with a wrong
    password, cannot connect at all (the SDK's zenoh config); a peer without a login connects
    but receives nothing on every session's keys and cannot see the worker; a client logged
    in receives the skeletons of frames posted over HTTP."""
    from xnect_client.bus import zenoh_config

    users = tmp_path / "zenoh_users.txt"
    users.write_text("viewer:correct-horse-battery\n")
    srv = LiveServer(tmp_path / "worker", "--zenoh-users-file", str(users)).start()
    try:
        for login in (None, ("viewer", "nope")):
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                zenoh.open(zenoh_config([srv.zenoh], login=login))
        with httpx.Client(base_url=srv.url, timeout=60) as http, \
                zenoh.open(make_config(connect=[srv.zenoh])) as peer, \
                zenoh.open(zenoh_config([srv.zenoh], login=("viewer", "correct-horse-battery"))
                           ) as viewer:  # fmt: skip
            s = create_session(http)
            _, stranger = collect(peer, "xnect/v1/sessions/**")
            _, allowed = collect(viewer, "xnect/v1/sessions/**")
            time.sleep(0.8)
            for i in range(3):
                post_frame(http, s, vtest_jpegs[i], i)
            wait_len(allowed, 3)
            time.sleep(0.5)
            assert stranger == []
            assert all(m["session_id"] == s["id"] for m in allowed)
            workers = "xnect/v1/workers/*"
            assert [r for r in peer.liveliness().get(workers, timeout=2) if r.ok] == []
            assert len([r for r in viewer.liveliness().get(workers, timeout=2) if r.ok]) == 1
    finally:
        srv.stop()
