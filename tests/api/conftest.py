"""Fixtures of the API tests: one shared real worker, an HTTP client, real video frames."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from _server import jpeg
from _support.server import LiveServer, video_frames


@pytest.fixture(scope="session")
def server(
    tmp_path_factory: pytest.TempPathFactory, model_cache: Path | None
) -> Iterator[LiveServer]:
    """The shared worker of the API tests (real default models)."""
    srv = LiveServer(
        tmp_path_factory.mktemp("worker"),
        "--session-idle-s",
        "60",
        "--max-sessions",
        "64",
        "--batch-window-ms",
        "20",
    )
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture()
def http(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="session")
def vtest_jpegs(vtest_avi: Path) -> list[bytes]:
    """40 frames of vtest.avi (768×576) from frame 540, where 2–5 people walk, as JPEG."""
    return [jpeg(f) for f in video_frames(vtest_avi, 40, start=540)]
