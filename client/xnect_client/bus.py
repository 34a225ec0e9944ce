"""A session's results from the zenoh bus (`xnect/v1/sessions/{id}/skeletons`, msgpack).

Read-only and token-free: anyone on the bus can watch (the bus is a trusted network).
"""

from __future__ import annotations

import json
import os
import queue
from collections.abc import Iterator, Sequence
from typing import Any

import msgpack

from xnect_client.errors import ServerUnreachableError
from xnect_client.models import FrameResult

PREFIX = "xnect/v1"


def skeletons_key(session_id: str) -> str:
    return f"{PREFIX}/sessions/{session_id}/skeletons"


def zenoh_config(
    connect: Sequence[str], mode: str = "client", login: tuple[str, str] | None = None
) -> Any:
    """A zenoh config that connects to the given endpoints only (no multicast scouting).
    login: (user, password) for a worker or router that requires one (default:
    ``$XNECT_ZENOH_USER`` / ``$XNECT_ZENOH_PASSWORD`` when both are set)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if login is None:
        user, password = os.environ.get("XNECT_ZENOH_USER"), os.environ.get("XNECT_ZENOH_PASSWORD")
        login = (user, password) if user and password is not None else None
    if login is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(login[0]))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(login[1]))
    return conf


class Subscription:
    """Iterate the `FrameResult`s a worker publishes for one session; `close()` when done."""

    def __init__(self, session_id: str, connect: Sequence[str], buffer: int = 1024) -> None:
        import zenoh

        if not connect:
            raise ValueError("zenoh: expected at least one endpoint to connect to, e.g. "
                             "tcp/127.0.0.1:7447")  # fmt: skip
        self.session_id = session_id
        self.key = skeletons_key(session_id)
        self._queue: queue.Queue[FrameResult | None] = queue.Queue(maxsize=buffer)
        self.received = 0
        self.bad = 0
        try:
            self._zenoh = zenoh.open(zenoh_config(connect))
        except zenoh.ZError as exc:
            raise ServerUnreachableError(
                f"zenoh {', '.join(connect)}: cannot connect ({exc}); pass the session's "
                "--token to read its WebSocket instead, or start the worker with "
                "--zenoh-listen tcp/127.0.0.1:7447"
            ) from exc
        self._sub = self._zenoh.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            result = FrameResult.model_validate(
                msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            )
        except Exception:
            self.bad += 1
            return
        self.received += 1
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(result)

    def next_result(self, timeout: float | None = None) -> FrameResult:
        try:
            item = self._queue.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"zenoh {self.key}: no result in {timeout} s") from None
        if item is None:
            self._queue.put(None)
            raise StopIteration
        return item

    def __iter__(self) -> Iterator[FrameResult]:
        while True:
            try:
                yield self.next_result()
            except StopIteration:
                return

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self._zenoh.close()
            self._queue.put(None)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
