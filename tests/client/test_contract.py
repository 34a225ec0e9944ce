"""The client's wire models (written by hand, no server import) agree with the server's."""

from __future__ import annotations

import inspect

import numpy as np
import pydantic
import pytest
import xnect.wire as server
import xnect_client.models as client

SHARED = sorted(
    name
    for name, cls in inspect.getmembers(client, inspect.isclass)
    if issubclass(cls, pydantic.BaseModel) and isinstance(getattr(server, name, None), type)
)
# What the client sends: every option the server takes must be there to be set.
REQUESTS = {"SessionCreate", "SessionOptions", "CameraIn", "Intrinsics", "GroundPlane"}


def test_the_shared_models_are_the_ones_on_the_wire() -> None:
    assert {"FrameResult", "PersonResult", "StreamError", "SessionCreated"} <= set(SHARED)
    assert set(SHARED) >= REQUESTS


@pytest.mark.parametrize("name", SHARED)
def test_client_fields_are_server_fields(name: str) -> None:
    theirs = getattr(server, name).model_fields
    ours = getattr(client, name).model_fields
    assert set(ours) <= set(theirs), f"{name}: client-only fields {set(ours) - set(theirs)}"
    if name in REQUESTS:
        assert set(ours) == set(theirs), f"{name}: the client lacks {set(theirs) - set(ours)}"


def test_a_server_result_reads_back_identically_in_the_client() -> None:
    from xnect.pipeline.types import FramePoses
    from xnect.skeleton import NUM_JOINTS

    rng = np.random.default_rng(0)
    poses = FramePoses(
        joints_2d=rng.random((2, NUM_JOINTS, 2), np.float32) * 500,
        confidence=rng.random((2, NUM_JOINTS), np.float32),
        joints_3d=rng.random((2, NUM_JOINTS, 3), np.float32),
        boxes=np.array([[0, 0, 10, 20], [5, 5, 30, 40]], np.float32),
        scores=np.array([0.9, 0.5], np.float32),
        width=640, height=480,
    )  # fmt: skip
    result = server.FrameResult(
        session_id="s", frame=3, timestamp_us=7, width=640, height=480, source="a.jpg",
        people=server.people_from_poses(poses), dropped=1,
    )  # fmt: skip
    text = result.model_dump_json(exclude_none=True)
    back = client.FrameResult.model_validate_json(text)
    assert back.model_dump(exclude_none=True) == result.model_dump(exclude_none=True)


def test_sealed_bus_payloads_open_on_the_other_side_and_nowhere_else() -> None:
    """The server's and the client's sealing (written apart) are one format: each opens the
    other's payloads; another token, another key expression or one changed byte does not."""
    import xnect.bus.seal as theirs
    import xnect_client.bus as ours
    from xnect_client.errors import SealedBusError

    token, sid = "t0k3n-of-session-a", "0123456789abcdef"
    key_expr = ours.frames_key(sid)
    assert ours.session_key(token, sid) == theirs.session_key(token, sid)
    assert ours.session_key(token, sid) != theirs.session_key(token, "another-session")
    key = theirs.session_key(token, sid)
    payload = b"\x84msgpack-ish payload"
    by_server = theirs.seal(key, key_expr, payload)
    by_client = ours.seal(key, key_expr, payload)
    assert by_server != by_client and by_server[:3] == b"xs1" and payload not in by_server
    assert ours.unseal(key, key_expr, by_server) == payload
    assert theirs.unseal(key, key_expr, by_client) == payload
    other = theirs.session_key("another-token", sid)
    damaged = by_server[:-1] + bytes([by_server[-1] ^ 1])
    for k, expr, data in ((other, key_expr, by_server), (key, ours.skeletons_key(sid), by_server),
                          (key, key_expr, damaged), (key, key_expr, payload)):  # fmt: skip
        with pytest.raises(theirs.SealError):
            theirs.unseal(k, expr, data)
        with pytest.raises(SealedBusError):
            ours.unseal(k, expr, data)
