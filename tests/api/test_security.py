"""API keys, session limits and size limits on a real worker started with them."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgpack
import pytest
from _support.net import free_port
from _support.server import REPO, LiveServer, post_frame
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

KEY = "test-key-0123456789abcdef"


@pytest.fixture(scope="module")
def guarded(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    srv = LiveServer(
        tmp_path_factory.mktemp("guarded"), "--api-key", KEY, "--max-sessions", "2",
        "--max-frame-bytes", "400000", "--max-clip-bytes", "200000", "--no-frame-preview",
    )  # fmt: skip
    srv.start()
    yield srv
    srv.stop()


def serve_exit(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(REPO / p) for p in ("service", "models")))
    return subprocess.run(
        [sys.executable, "-m", "xnect.cli", "serve", "--port", str(free_port()), "--no-zenoh",
         *args],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--host", "0.0.0.0"), "refusing to start without an API key"),
        (("--host", "192.168.1.20"), "refusing to start without an API key"),
        (("--host", "0.0.0.0", "--api-key", "short"), "at least 16"),
    ],
)
def test_non_loopback_host_needs_an_api_key(args: tuple[str, ...], words: str) -> None:
    done = serve_exit(*args)
    assert done.returncode == 2, done.stderr
    assert words in done.stderr


def test_api_key_required(guarded: LiveServer, vtest_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=guarded.url, timeout=60) as anon:
        guarded_routes = [("GET", "/v1/sessions"), ("POST", "/v1/sessions"), ("GET", "/v1/clips"),
                          ("GET", "/v1/skeleton"), ("GET", "/v1/status")]  # fmt: skip
        for method, path in guarded_routes:
            r = anon.request(method, path, json={"camera": {"width": 768, "height": 576}})
            assert r.status_code == 401 and "API key required" in r.json()["detail"], path
            assert r.headers["www-authenticate"] == "Bearer"
        r = anon.get("/v1/sessions", headers={"Authorization": "Bearer wrong-key-0123456789"})
        assert r.status_code == 401 and "not accepted" in r.json()["detail"]
        assert anon.get("/healthz").status_code == 200  # probes stay open
    auth = {"Authorization": f"Bearer {KEY}"}
    with httpx.Client(base_url=guarded.url, timeout=60, headers=auth) as http:
        s = http.post("/v1/sessions", json={"camera": {"width": 768, "height": 576}}).json()
        url = f"{s['ws_url']}?token={s['token']}"
        with pytest.raises(InvalidStatus) as err:
            connect(url)
        assert err.value.response.status_code == 401
        with connect(url, additional_headers=auth, max_size=1 << 24) as ws:
            ws.send(msgpack.packb({"seq": 0, "timestamp_us": 1, "image": vtest_jpegs[0]}))
            first = msgpack.unpackb(ws.recv(timeout=60))
            assert first["type"] == "result", first
            ws.send(
                msgpack.packb(
                    {"seq": 1, "timestamp_us": 2, "image": b"\xff\xd8\xff" + bytes(500_000)}
                )
            )
            err_msg = msgpack.unpackb(ws.recv(timeout=60))
            assert err_msg["code"] == "too_large" and "400000" in err_msg["message"]
        # The frame preview needs the key too, and --no-frame-preview keeps no frame to show.
        frame_jpg = f"/v1/sessions/{s['id']}/frame.jpg?token={s['token']}"
        with httpx.Client(base_url=guarded.url, timeout=60) as anon:
            assert anon.get(frame_jpg).status_code == 401
        off = http.get(frame_jpg)
        assert off.status_code == 404 and "frame preview is off" in off.json()["detail"]
        r = http.post(
            f"/v1/sessions/{s['id']}/frames", content=b"\xff\xd8\xff" + bytes(450_000),
            headers={"Content-Type": "image/jpeg", "X-Session-Token": s["token"]},
        )  # fmt: skip
        assert r.status_code == 413 and "limit is 400000" in r.json()["detail"]
        http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": s["token"]})


def test_session_and_clip_limits(guarded: LiveServer) -> None:
    auth = {"Authorization": f"Bearer {KEY}"}
    with httpx.Client(base_url=guarded.url, timeout=60, headers=auth) as http:
        body = {"camera": {"width": 640, "height": 480}}
        made = [http.post("/v1/sessions", json=body) for _ in range(2)]
        assert [r.status_code for r in made] == [201, 201]
        r = http.post("/v1/sessions", json=body)
        assert r.status_code == 429 and "limit is 2" in r.json()["detail"]
        for m in made:
            http.delete(
                f"/v1/sessions/{m.json()['id']}", headers={"X-Session-Token": m.json()["token"]}
            )
        again = http.post("/v1/sessions", json=body)
        assert again.status_code == 201
        http.delete(f"/v1/sessions/{again.json()['id']}",
                    headers={"X-Session-Token": again.json()["token"]})  # fmt: skip

        def chunks() -> Iterator[bytes]:  # no Content-Length: the limit applies while streaming
            for _ in range(30):
                yield bytes(10_000)

        for content, headers in [(bytes(300_000), {}), (chunks(), {})]:
            r = http.post(
                "/v1/clips", content=content, headers={"Content-Type": "video/mp4", **headers}
            )
            assert r.status_code == 413 and "limit is 200000" in r.json()["detail"]
        assert http.get("/v1/clips").json()["clips"] == []
        assert list((guarded.data_dir / "clips").iterdir()) == []


def test_probes_and_the_bus_name_no_session_without_a_key(
    guarded: LiveServer, vtest_jpegs: list[bytes]
) -> None:
    """With API keys on: /metrics without a key and the zenoh status queryable give counts,
    not session ids; with the key /metrics has the per-session series. A non-ASCII key is a
    401, not a 500."""
    import json

    import zenoh
    from xnect.bus.zenoh_bus import make_config

    auth = {"Authorization": f"Bearer {KEY}"}
    with httpx.Client(base_url=guarded.url, timeout=60, headers=auth) as http:
        s = http.post("/v1/sessions", json={"camera": {"width": 768, "height": 576}}).json()
        try:
            r = http.post(
                f"/v1/sessions/{s['id']}/frames",
                content=vtest_jpegs[1],
                headers={"Content-Type": "image/jpeg", "X-Session-Token": s["token"]},
            )
            assert r.status_code == 200, r.text
            keyed = http.get("/metrics").text
            assert s["id"] in keyed
            anon = httpx.get(guarded.url + "/metrics", timeout=30)
            assert anon.status_code == 200 and "xnect_sessions" in anon.text
            assert s["id"] not in anon.text
            odd = httpx.get(guarded.url + "/v1/sessions", headers={"Authorization": b"Bearer \xe9"})
            assert odd.status_code == 401
            odd = httpx.get(guarded.url + "/v1/sessions?api_key=%C3%A9")
            assert odd.status_code == 401
            with zenoh.open(make_config(connect=[guarded.zenoh])) as client:
                time.sleep(0.5)
                replies = [r.ok for r in client.get("xnect/v1/workers/*") if r.ok]
            status = [json.loads(r.payload.to_bytes()) for r in replies]
            assert status and all(x["sessions"] == [] for x in status)
            assert max(x["session_count"] for x in status) >= 1
            assert s["id"] not in json.dumps(status)
        finally:
            http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": s["token"]})


def test_with_api_keys_each_session_is_sealed_on_the_bus(
    guarded: LiveServer, vtest_jpegs: list[bytes]
) -> None:
    """With API keys on, the worker seals each session's zenoh payloads with its token: a
    peer subscribed to every session reads only sealed bytes (no pose, no token); the SDK with
    the session's token reads its results, and without it, or with another session's, it is
    told why; the worker takes only frames sealed with the session's own key, and tells a
    plain or foreign frame on the session's (sealed) errors key."""
    import zenoh
    from xnect.bus.zenoh_bus import make_config
    from xnect_client.bus import Subscription, frames_key, seal, session_key, unseal
    from xnect_client.errors import SealedBusError

    auth = {"Authorization": f"Bearer {KEY}"}
    with httpx.Client(base_url=guarded.url, timeout=60, headers=auth) as http:
        a, b = (http.post("/v1/sessions", json={"camera": {"width": 768, "height": 576}}).json()
                for _ in range(2))  # fmt: skip
        try:
            assert a["zenoh"]["sealed"] is True
            key_a, key_b = session_key(a["token"], a["id"]), session_key(b["token"], b["id"])
            raw: list[bytes] = []
            with zenoh.open(make_config(connect=[guarded.zenoh])) as peer, \
                    Subscription(a["id"], [guarded.zenoh], token=a["token"]) as mine, \
                    Subscription(a["id"], [guarded.zenoh], token=b["token"]) as foreign, \
                    Subscription(a["id"], [guarded.zenoh]) as tokenless:  # fmt: skip
                errors: list[bytes] = []
                peer.declare_subscriber("xnect/v1/sessions/**",
                                        lambda s: raw.append(s.payload.to_bytes()))  # fmt: skip
                peer.declare_subscriber(a["zenoh"]["errors"],
                                        lambda s: errors.append(s.payload.to_bytes()))  # fmt: skip
                time.sleep(0.8)
                post_frame(http, a, vtest_jpegs[0], 0)
                assert mine.next_result(timeout=60).frame == 0
                for sub in (foreign, tokenless):
                    with pytest.raises(SealedBusError, match="token"):
                        sub.next_result(timeout=30)

                def frame(seq: int) -> bytes:
                    return msgpack.packb({"seq": seq, "timestamp_us": 1000 + seq * 100_000,
                                          "image": vtest_jpegs[seq]})  # fmt: skip

                plain = msgpack.packb({"seq": 1, "timestamp_us": 200_000,
                                       "image": vtest_jpegs[1], "token": a["token"]})  # fmt: skip
                peer.put(a["zenoh"]["frames"], plain)
                peer.put(a["zenoh"]["frames"], seal(key_b, frames_key(a["id"]), frame(2)))
                deadline = time.monotonic() + 30
                while len(errors) < 2 and time.monotonic() < deadline:
                    time.sleep(0.05)
                told = [msgpack.unpackb(unseal(key_a, a["zenoh"]["errors"], e)) for e in errors]
                assert [e["code"] for e in told] == ["unsealed_frame", "bad_token"]
                peer.put(a["zenoh"]["frames"], seal(key_a, frames_key(a["id"]), frame(3)))
                assert mine.next_result(timeout=60).frame == 3
            assert raw and all(m[:3] == b"xs1" for m in raw if m != plain)
            assert not any(a["token"].encode() in m for m in raw if m != plain)
            assert not any(b"people" in m for m in raw)
        finally:
            for s in (a, b):
                http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": s["token"]})


def test_the_cli_on_a_sealed_bus_without_the_token_says_to_pass_it(
    guarded: LiveServer, vtest_jpegs: list[bytes]
) -> None:
    """`xnect-client subscribe SESSION` reads zenoh; on a worker with API keys the session's
    results come sealed, and without --token the command stops with exit 2 and says so."""
    auth = {"Authorization": f"Bearer {KEY}"}
    env = dict(os.environ, PYTHONPATH=str(REPO / "client"))
    with httpx.Client(base_url=guarded.url, timeout=60, headers=auth) as http:
        s = http.post("/v1/sessions", json={"camera": {"width": 768, "height": 576}}).json()
        cli = subprocess.Popen(
            [sys.executable, "-m", "xnect_client.cli", "subscribe", s["id"],
             "--zenoh", guarded.zenoh, "--url", guarded.url],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            time.sleep(3.0)  # connected and subscribed
            for i in range(3):
                post_frame(http, s, vtest_jpegs[i], i)
                if cli.poll() is not None:
                    break
            out, err = cli.communicate(timeout=60)
            assert cli.returncode == 2, (out, err)
            assert "seals" in err and "--token" in err and out == ""
        finally:
            if cli.poll() is None:
                cli.kill()
            http.delete(f"/v1/sessions/{s['id']}", headers={"X-Session-Token": s["token"]})
