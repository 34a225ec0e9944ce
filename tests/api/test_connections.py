"""Connection limits of a real worker (`--max-connections`, `--keep-alive-s`): a client that
opens connections and leaves them idle cannot hold the server — past the limit new requests
get a 503, idle keep-alive connections are closed after the stated time, and then the worker
serves again."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

import pytest
from _support.server import LiveServer

LIMIT = 8  # the smallest limit Settings allows
KEEP_ALIVE_S = 2


@pytest.fixture(scope="module")
def limited(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    srv = LiveServer(
        tmp_path_factory.mktemp("limited"), "--max-connections", str(LIMIT),
        "--keep-alive-s", str(KEEP_ALIVE_S),
    )  # fmt: skip
    srv.start()
    yield srv
    srv.stop()


def _get(sock: socket.socket, host: str) -> int:
    """One keep-alive GET /healthz on an open socket → the status code (the connection stays
    open)."""
    sock.sendall(f"GET /healthz HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        assert chunk, "connection closed before a response"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(
        (
            int(line.split(b":")[1])
            for line in head.split(b"\r\n")
            if line.lower().startswith(b"content-length")
        ),
        0,
    )
    while len(body) < length:
        body += sock.recv(4096)
    return int(head.split(b" ")[1])


def test_idle_connections_cannot_hold_the_server(limited: LiveServer) -> None:
    url = urlparse(limited.url)
    host, port = url.hostname or "127.0.0.1", url.port or 80
    idle: list[socket.socket] = []
    try:
        statuses = []
        for _ in range(LIMIT + 2):
            s = socket.create_connection((host, port), timeout=10)
            idle.append(s)
            statuses.append(_get(s, host))
        assert statuses[0] == 200
        assert 503 in statuses, statuses  # past the limit: Service Unavailable, not a hang
        assert all(code in (200, 503) for code in statuses), statuses
        # Left idle, every keep-alive connection is closed by the server after KEEP_ALIVE_S.
        deadline = time.monotonic() + KEEP_ALIVE_S + 10
        for s in idle:
            s.settimeout(max(0.1, deadline - time.monotonic()))
            assert s.recv(1) == b"", "an idle keep-alive connection was held open"
        # And the worker serves new clients again.
        with socket.create_connection((host, port), timeout=10) as fresh:
            assert _get(fresh, host) == 200
    finally:
        for s in idle:
            s.close()
