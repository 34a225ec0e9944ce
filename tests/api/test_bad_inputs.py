"""Every bad input gets a precise 4xx or a stream error, and the worker goes on serving."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import msgpack
import numpy as np
import pytest
from _server import create_session, jpeg
from _support.server import LiveServer
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect


def png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk claiming width × height, and nothing else."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (
        b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))
    )


@pytest.fixture()
def live(http: httpx.Client) -> Iterator[dict[str, Any]]:
    session = create_session(http)
    yield session
    http.delete(f"/v1/sessions/{session['id']}", headers={"X-Session-Token": session["token"]})


def ok_frame(vtest_jpegs: list[bytes]) -> bytes:
    return vtest_jpegs[0]


# (case, body builder from a good 768×576 JPEG, content type, expected status, words in detail)
HTTP_FRAME_CASES: list[tuple[str, Callable[[bytes], bytes], str, int, str]] = [
    ("garbage bytes", lambda j: b"\x00garbage" * 100, "image/jpeg", 415, "expected JPEG"),
    ("truncated JPEG", lambda j: j[: len(j) // 2], "image/jpeg", 422, "truncated"),
    ("JPEG header only", lambda j: j[:40], "image/jpeg", 422, "truncated"),
    ("empty body", lambda j: b"", "image/jpeg", 422, "empty image"),
    ("wrong content type", lambda j: j, "text/plain", 415, "expected one of image/jpeg"),
    ("no content type", lambda j: j, "", 415, "expected one of image/jpeg"),
    ("truncated PNG", lambda j: png_header(768, 576) + b"\x00" * 50, "image/png", 422, "truncated"),
    ("resolution over the limit", lambda j: png_header(9000, 9000), "image/png", 413, "limit is"),
    ("over the byte limit", lambda j: b"\xff\xd8\xff" + bytes(9 << 20), "image/jpeg", 413, "bytes"),
    (
        "size differs from the camera",
        lambda j: jpeg(np.zeros((100, 120, 3), np.uint8)),
        "image/jpeg", 422, "768x576 camera",
    ),
]  # fmt: skip


@pytest.mark.parametrize(
    ("case", "body", "ctype", "status", "words"),
    HTTP_FRAME_CASES,
    ids=[c[0] for c in HTTP_FRAME_CASES],
)
def test_http_frame_bad_input(
    http: httpx.Client,
    live: dict[str, Any],
    vtest_jpegs: list[bytes],
    case: str,
    body: Callable[[bytes], bytes],
    ctype: str,
    status: int,
    words: str,
) -> None:
    headers = {"X-Session-Token": live["token"]}
    if ctype:
        headers["Content-Type"] = ctype
    r = http.post(
        f"/v1/sessions/{live['id']}/frames", content=body(ok_frame(vtest_jpegs)), headers=headers
    )
    assert r.status_code == status, r.text
    assert words in r.json()["detail"], r.text
    # The same session still answers a good frame.
    good = http.post(
        f"/v1/sessions/{live['id']}/frames", content=ok_frame(vtest_jpegs),
        headers={"X-Session-Token": live["token"], "Content-Type": "image/jpeg"},
    )  # fmt: skip
    assert good.status_code == 200, good.text
    assert good.json()["session_id"] == live["id"]


def test_http_frame_session_and_token_errors(
    http: httpx.Client, live: dict[str, Any], vtest_jpegs: list[bytes]
) -> None:
    jpg = ok_frame(vtest_jpegs)
    url = f"/v1/sessions/{live['id']}/frames"
    cases = [
        (
            "unknown session",
            "/v1/sessions/0000000000000000/frames",
            live["token"],
            404,
            "not found",
        ),
        ("missing token", url, None, 403, "token required"),
        ("wrong token", url, "not-the-token", 403, "wrong token"),
    ]
    for case, u, token, status, words in cases:
        headers = {"Content-Type": "image/jpeg"} | ({"X-Session-Token": token} if token else {})
        r = http.post(u, content=jpg, headers=headers)
        assert (r.status_code, words in r.json()["detail"]) == (status, True), (case, r.text)
    ok = {"Content-Type": "image/jpeg", "X-Session-Token": live["token"]}
    assert (
        http.post(url, content=jpg, headers=ok, params={"timestamp_us": 10**15}).status_code == 200
    )
    r = http.post(url, content=jpg, headers=ok, params={"timestamp_us": 5})
    assert r.status_code == 422 and "not after the previous" in r.json()["detail"]
    http.delete(f"/v1/sessions/{live['id']}", headers={"X-Session-Token": live["token"]})
    r = http.post(url, content=jpg, headers=ok)
    assert r.status_code == 404 and "not found" in r.json()["detail"]


SESSION_CASES: list[tuple[str, dict[str, Any], int, str]] = [
    ("no camera", {}, 422, "camera"),
    ("no height", {"camera": {"width": 640}}, 422, "height"),
    ("tiny", {"camera": {"width": 4, "height": 4}}, 422, "greater than or equal to 16"),
    (
        "intrinsics and fov",
        {"camera": {"width": 640, "height": 480, "fov_deg": 70,
                    "intrinsics": {"fx": 500, "fy": 500, "cx": 320, "cy": 240}}},
        422, "not both",
    ),
    ("resolution over the limit", {"camera": {"width": 9000, "height": 9000}}, 413, "limit is"),
    ("unknown option", {"camera": {"width": 640, "height": 480}, "options": {"x": 1}}, 422, "x"),
    (
        "bad ground plane",
        {"camera": {"width": 640, "height": 480}, "ground_plane": {"camera_height_m": -1}},
        422, "camera_height_m",
    ),
]  # fmt: skip


@pytest.mark.parametrize(
    ("case", "body", "status", "words"), SESSION_CASES, ids=[c[0] for c in SESSION_CASES]
)
def test_session_create_bad_input(
    http: httpx.Client, case: str, body: dict[str, Any], status: int, words: str
) -> None:
    r = http.post("/v1/sessions", json=body)
    assert r.status_code == status, r.text
    assert words in r.text


def fm(**fields: object) -> bytes:
    """A msgpack frame message with seq 1, timestamp 1 and `fields`."""
    return msgpack.packb({"seq": 1, "timestamp_us": 1, **fields})  # type: ignore[no-any-return]


# (case, message builder from a good JPEG, expected error code)
WS_CASES: list[tuple[str, Callable[[bytes], bytes | str], str]] = [
    ("not msgpack", lambda j: b"\xc1\xc1garbage", "bad_message"),
    ("msgpack list", lambda j: msgpack.packb([1, 2, 3]), "bad_message"),
    ("missing seq", lambda j: msgpack.packb({"timestamp_us": 1, "image": j}), "bad_message"),
    ("image is a number", lambda j: fm(image=5), "bad_message"),
    ("unknown field", lambda j: fm(image=j, x=1), "bad_message"),
    ("text message", lambda j: "hello", "bad_message"),
    ("garbage image", lambda j: fm(image=b"xyz" * 9), "bad_image"),
    ("truncated JPEG", lambda j: fm(image=j[:3000]), "truncated_image"),
    ("wrong raw size", lambda j: fm(image=bytes(1000), shape=[576, 768, 3]), "bad_raw_size"),
    ("raw with 4 channels", lambda j: fm(image=bytes(16), shape=[2, 2, 4]), "bad_shape"),
    ("raw of another size", lambda j: fm(image=bytes(300), shape=[10, 10, 3]), "size_mismatch"),
]


def test_ws_bad_messages_get_errors_and_the_stream_goes_on(
    http: httpx.Client, live: dict[str, Any], vtest_jpegs: list[bytes]
) -> None:
    jpg = ok_frame(vtest_jpegs)
    url = f"{live['ws_url']}?token={live['token']}"
    with connect(url, max_size=1 << 24) as ws:
        for i, (case, build, code) in enumerate(WS_CASES):
            ws.send(build(jpg))
            msg = msgpack.unpackb(ws.recv(timeout=30))
            assert (msg["type"], msg["code"]) == ("error", code), (case, msg)
            assert msg["session_id"] == live["id"] and msg["message"]
            # A good frame right after: the session still works.
            ws.send(msgpack.packb({"seq": 100 + i, "timestamp_us": 1000 + i, "image": jpg}))
            res = msgpack.unpackb(ws.recv(timeout=60))
            assert (res["type"], res["frame"]) == ("result", 100 + i), (case, res)
        # Raw BGR of the right size is a valid frame too.
        raw = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
        ws.send(
            msgpack.packb(
                {
                    "seq": 999,
                    "timestamp_us": 10**9,
                    "image": raw.tobytes(),
                    "shape": list(raw.shape),
                }
            )
        )
        res = msgpack.unpackb(ws.recv(timeout=60))
        assert (res["type"], res["frame"]) == ("result", 999)
    info = http.get(f"/v1/sessions/{live['id']}").json()
    assert info["frames_processed"] == len(WS_CASES) + 1


def test_ws_handshake_refusals(http: httpx.Client, live: dict[str, Any]) -> None:
    base = live["ws_url"]
    other = create_session(http)
    cases = [
        (
            "unknown session",
            base.replace(live["id"], "ffffffffffffffff") + f"?token={live['token']}",
            404,
        ),
        ("missing token", base, 403),
        ("wrong token", f"{base}?token=nope", 403),
        ("another session's token", f"{base}?token={other['token']}", 403),
    ]
    for case, url, status in cases:
        with pytest.raises(InvalidStatus) as err:
            connect(url)
        assert err.value.response.status_code == status, case
    http.delete(f"/v1/sessions/{live['id']}", headers={"X-Session-Token": live["token"]})
    with pytest.raises(InvalidStatus) as err:
        connect(f"{base}?token={live['token']}")
    assert err.value.response.status_code == 404


def test_ws_is_closed_when_its_session_is_deleted(http: httpx.Client, live: dict[str, Any]) -> None:
    with connect(f"{live['ws_url']}?token={live['token']}") as ws:
        http.delete(f"/v1/sessions/{live['id']}", headers={"X-Session-Token": live["token"]})
        msg = msgpack.unpackb(ws.recv(timeout=10))
        assert (msg["type"], msg["code"]) == ("error", "session_closed")


CLIP_CASES: list[tuple[str, bytes, str, int, str]] = [
    ("garbage bytes", b"\x00\x01garbage" * 500, "application/octet-stream", 415, "not a"),
    ("a JPEG still", b"", "application/octet-stream", 415, "still image"),
    ("empty upload", b"", "video/x-msvideo", 411, "empty upload"),
    ("multipart form", b"--x\r\n\r\n--x--", "multipart/form-data; boundary=x", 415, "multipart"),
]


@pytest.mark.parametrize(
    ("case", "body", "ctype", "status", "words"), CLIP_CASES, ids=[c[0] for c in CLIP_CASES]
)
def test_clip_upload_bad_input(
    http: httpx.Client, server: LiveServer, vtest_jpegs: list[bytes], case: str, body: bytes,
    ctype: str, status: int, words: str,
) -> None:  # fmt: skip
    if case == "a JPEG still":
        body = vtest_jpegs[0]
    r = http.post("/v1/clips", content=body, headers={"Content-Type": ctype})
    assert r.status_code == status, r.text
    assert words in r.json()["detail"], r.text
    # Nothing is left behind: no job and no upload folder.
    assert all(
        c["bytes"] != len(body) or c["state"] == "done"
        for c in http.get("/v1/clips").json()["clips"]
    )
    ids = {c["id"] for c in http.get("/v1/clips").json()["clips"]}
    assert {p.name for p in (Path(server.data_dir) / "clips").iterdir()} <= ids


def test_clip_lookup_errors(http: httpx.Client) -> None:
    assert http.get("/v1/clips/0123456789abcdef").status_code == 404
    r = http.get("/v1/clips/0123456789abcdef/result")
    assert r.status_code == 404 and "not found" in r.json()["detail"]
    assert (
        http.delete("/v1/clips/0123456789abcdef", headers={"X-Clip-Token": "x"}).status_code == 404
    )
