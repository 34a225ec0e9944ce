"""A worker that requires an API key: the SDK's HTTP and WebSocket paths carry it, and its
absence gives the server's own message."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import pytest
from _support.server import LiveServer
from xnect_client import AuthError, Client

KEY = "k3y-for-the-client-tests-0123456789"


@pytest.fixture(scope="module")
def keyed_server(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    folder = tmp_path_factory.mktemp("keyed")
    srv = LiveServer(folder / "data", env={"XNECT_API_KEYS": KEY})
    srv.start()
    yield srv
    srv.stop()


def test_api_key_is_required_and_used(keyed_server: LiveServer, vtest_avi: Path) -> None:
    with Client(keyed_server.url) as anonymous:
        with pytest.raises(AuthError, match="API key required") as exc:
            anonymous.list_sessions()
        assert exc.value.status == 401
    with (
        Client(keyed_server.url, api_key="wrong-key-wrong-key-wrong") as wrong,
        pytest.raises(AuthError, match="API key not accepted"),
    ):
        wrong.create_session(camera=(768, 576))
    cap = cv2.VideoCapture(str(vtest_avi))
    ok, frame = cap.read()
    cap.release()
    assert ok
    with Client(keyed_server.url, api_key=KEY) as client:
        assert client.skeleton().names[0] == "pelvis"
        with client.create_session(camera=(768, 576)) as session:  # WebSocket with the key
            session.send(frame)
            result = session.next_result(timeout=120)
            assert result.frame == 0 and result.session_id == session.id
            viewer = httpx.get(client.viewer_url(session.id, session.token))
            assert viewer.status_code == 200  # the page itself is public; its data is not
