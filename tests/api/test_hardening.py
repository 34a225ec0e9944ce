"""Issue 12's defects against a real server: non-finite and boundary numbers, non-ASCII
secrets, 64-bit sequence numbers, odd viewer paths. Each a precise 4xx, never a 500, and the
connection and the session go on."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import msgpack
import pytest
from _server import create_session
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

CAM = '"camera": {"width": 640, "height": 480'

# (case, raw JSON body of POST /v1/sessions, words in the answer)
NUMBER_CASES = [
    ("NaN fov", '{' + CAM + ', "fov_deg": NaN}}', "finite"),
    ("infinite fov", '{' + CAM + ', "fov_deg": Infinity}}', "finite"),
    ("infinite fx", '{' + CAM + ', "intrinsics": {"fx": Infinity, "fy": 500, "cx": 1, "cy": 1}}}',
     "finite"),
    ("NaN cx", '{' + CAM + ', "intrinsics": {"fx": 500, "fy": 500, "cx": NaN, "cy": 1}}}',
     "finite"),
    ("fx of a 180° camera", '{' + CAM + ', "intrinsics": {"fx": 1e-300, "fy": 500, "cx": 1, '
     '"cy": 1}}}', "179°"),
    ("NaN filter beta", '{' + CAM + '}, "options": {"filter_beta": NaN}}', "finite"),
    ("NaN ground plane", '{' + CAM + '}, "ground_plane": {"camera_height_m": NaN}}', "finite"),
    ("camera pointing down", '{' + CAM + '}, "ground_plane": {"camera_height_m": 1.5, '
     '"pitch_deg": 90}}', "less than 90"),
]  # fmt: skip


@pytest.fixture()
def live(http: httpx.Client) -> Iterator[dict[str, Any]]:
    session = create_session(http)
    yield session
    http.delete(f"/v1/sessions/{session['id']}", headers={"X-Session-Token": session["token"]})


@pytest.mark.parametrize(("case", "body", "words"), NUMBER_CASES, ids=[c[0] for c in NUMBER_CASES])
def test_non_finite_and_boundary_numbers_are_422(
    http: httpx.Client, case: str, body: str, words: str
) -> None:
    r = http.post("/v1/sessions", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, (case, r.text)
    assert words in r.text, (case, r.text)
    # the same connection goes on
    assert http.get("/healthz").status_code == 200


def test_clip_with_non_finite_intrinsics_is_refused_before_the_upload(
    http: httpx.Client, vtest_jpegs: list[bytes]
) -> None:
    r = http.post(
        "/v1/clips", params={"intrinsics": "inf,inf,nan,nan"}, content=b"x" * 1000,
        headers={"Content-Type": "video/x-msvideo"},
    )  # fmt: skip
    assert r.status_code == 422 and "finite" in r.json()["detail"], r.text


def test_non_ascii_tokens_are_403_not_500(
    http: httpx.Client, live: dict[str, Any], vtest_jpegs: list[bytes]
) -> None:
    url = f"/v1/sessions/{live['id']}"
    r = http.post(f"{url}/frames?token=%C3%A9", content=vtest_jpegs[0],
                  headers={"Content-Type": "image/jpeg"})  # fmt: skip
    assert r.status_code == 403 and "wrong token" in r.json()["detail"], r.text
    r = http.post(f"{url}/frames", content=vtest_jpegs[0],
                  headers={"Content-Type": "image/jpeg", "X-Session-Token": b"\xe9"})  # fmt: skip
    assert r.status_code == 403, r.text
    r = http.delete(url, headers={"X-Session-Token": b"\xe9\xe9"})
    assert r.status_code == 403, r.text
    r = http.get(f"{url}/frame.jpg?token=%C3%A9")
    assert r.status_code == 403, r.text
    r = http.get(f"{url}/frame.jpg", params={"width": "wide"}, headers={"X-Session-Token": "t"})
    assert r.status_code in (403, 422), r.text
    with pytest.raises(InvalidStatus) as err:
        connect(f"{live['ws_url']}?token=%C3%A9")
    assert err.value.response.status_code == 403
    r = http.get("/v1/clips/0123456789abcdef/result?token=%C3%A9")
    assert r.status_code in (403, 404), r.text
    assert http.get(url).status_code == 200  # the session goes on


def test_sequence_numbers_beyond_64_bits(
    http: httpx.Client, live: dict[str, Any], vtest_jpegs: list[bytes]
) -> None:
    """Refused over HTTP (422) and on the WebSocket (a stream error); a msgpack reader of the
    session keeps receiving."""
    jpg = vtest_jpegs[0]
    ok = {"Content-Type": "image/jpeg", "X-Session-Token": live["token"]}
    url = f"/v1/sessions/{live['id']}/frames"
    with connect(f"{live['ws_url']}?token={live['token']}", max_size=1 << 24) as ws:
        for params in ({"seq": 2**64}, {"timestamp_us": 2**64}, {"seq": 2**63}):
            r = http.post(url, content=jpg, headers=ok, params=params)
            assert r.status_code == 422, (params, r.text)
        ws.send(msgpack.packb({"seq": 2**64 - 1, "timestamp_us": 1, "image": jpg}))
        msg = msgpack.unpackb(ws.recv(timeout=30))
        assert (msg["type"], msg["code"]) == ("error", "bad_message"), msg
        ws.send(msgpack.packb({"seq": 7, "timestamp_us": 2, "image": jpg}))
        msg = msgpack.unpackb(ws.recv(timeout=60))
        assert (msg["type"], msg["frame"]) == ("result", 7), msg


@pytest.mark.parametrize("path", ["/viewer/%00", "/viewer/a%00.js", "/viewer/..%2f..%2fetc"])
def test_odd_viewer_paths_are_404(http: httpx.Client, path: str) -> None:
    assert http.get(path).status_code == 404


def test_tokens_never_reach_the_log(
    http: httpx.Client, server: Any, live: dict[str, Any], vtest_jpegs: list[bytes]
) -> None:
    token = live["token"]
    with connect(f"{live['ws_url']}?token={token}&format=json") as ws:
        ws.send(msgpack.packb({"seq": 1, "timestamp_us": 1, "image": vtest_jpegs[0]}))
        ws.recv(timeout=60)
    r = http.post(f"/v1/sessions/{live['id']}/frames", params={"token": token, "api_key": "k" * 20},
                  content=vtest_jpegs[0], headers={"Content-Type": "image/jpeg"})  # fmt: skip
    assert r.status_code == 200
    log = server.log.read_text(errors="replace")
    assert f"/v1/sessions/{live['id']}/stream" in log  # uvicorn logs each WebSocket handshake
    assert token not in log and "k" * 20 not in log
    assert "token=REDACTED" in log


def test_json_bodies_over_the_limit_are_413_and_not_echoed(http: httpx.Client) -> None:
    big = '{"camera": {"width": 640, "height": 480}, "pad": "' + "x" * 200_000 + '"}'
    r = http.post("/v1/sessions", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "limit is" in r.json()["detail"], r.text[:300]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams
        yield b'{"camera": {"width": 640, "height": 480}, "pad": "'
        for _ in range(50):
            yield b"y" * 10_000
        yield b'"}'

    with httpx.Client(base_url=str(http.base_url), timeout=60) as fresh:
        r = fresh.post(
            "/v1/sessions", content=chunks(), headers={"Content-Type": "application/json"}
        )
        assert r.status_code == 413, r.text[:300]
    # a bad field of 40 kB inside the limit: its value is not echoed back
    bad = '{"camera": {"width": "' + "z" * 40_000 + '", "height": 480}}'
    r = http.post("/v1/sessions", content=bad, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and len(r.content) < 2000, len(r.content)
    assert http.get("/healthz").status_code == 200
