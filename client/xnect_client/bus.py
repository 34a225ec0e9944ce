"""A session's results from the zenoh bus (`xnect/v1/sessions/{id}/skeletons`, msgpack).

Read-only. A worker without API keys publishes plain msgpack, and anyone on the bus can
watch. A worker with API keys seals each session's payloads with its token (AES-256-GCM,
the key expression as associated data; the format is in the server's
``xnect/bus/seal.py``), so a subscription needs the session's token. ``seal`` also lets a
client publish sealed frames of its own.
"""

from __future__ import annotations

import json
import os
import queue
from collections.abc import Iterator, Sequence
from typing import Any

import msgpack
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from xnect_client.errors import SealedBusError, ServerUnreachableError
from xnect_client.models import FrameResult

PREFIX = "xnect/v1"
MAGIC = b"xs1"


def skeletons_key(session_id: str) -> str:
    return f"{PREFIX}/sessions/{session_id}/skeletons"


def frames_key(session_id: str) -> str:
    return f"{PREFIX}/sessions/{session_id}/frames"


def session_key(token: str, session_id: str) -> bytes:
    """The 32-byte key of a session's sealed payloads: HKDF-SHA256 of the token."""
    hkdf = HKDF(algorithm=hashes.SHA256(), length=32, salt=b"xnect/v1/bus",
                info=session_id.encode())  # fmt: skip
    return hkdf.derive(token.encode())


def seal(key: bytes, key_expr: str, payload: bytes) -> bytes:
    """payload → sealed bytes to publish on key_expr (e.g. a msgpack FrameIn on
    ``frames_key(id)``)."""
    nonce = os.urandom(12)
    return MAGIC + nonce + AESGCM(key).encrypt(nonce, payload, key_expr.encode())


def unseal(key: bytes, key_expr: str, data: bytes) -> bytes:
    """Sealed bytes received on key_expr → the payload; SealedBusError when they do not open
    with this key."""
    if data[:3] != MAGIC or len(data) < 31:
        raise SealedBusError(f"zenoh {key_expr}: not a sealed payload")
    try:
        return AESGCM(key).decrypt(data[3:15], data[15:], key_expr.encode())
    except InvalidTag:
        raise SealedBusError(
            f"zenoh {key_expr}: the payload does not open with this token (another session's "
            "token?)"
        ) from None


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
    """Iterate the `FrameResult`s a worker publishes for one session; `close()` when done.
    token: the session's token, needed where the worker seals its bus (API keys on); a sealed
    result that cannot be opened raises `SealedBusError` from the iteration, once."""

    def __init__(
        self,
        session_id: str,
        connect: Sequence[str],
        buffer: int = 1024,
        token: str | None = None,
    ) -> None:
        import zenoh

        if not connect:
            raise ValueError("zenoh: expected at least one endpoint to connect to, e.g. "
                             "tcp/127.0.0.1:7447")  # fmt: skip
        self.session_id = session_id
        self.key = skeletons_key(session_id)
        self._queue: queue.Queue[FrameResult | SealedBusError | None] = queue.Queue(buffer)
        self._secret = None if token is None else session_key(token, session_id)
        self._told = False  # SealedBusError raised once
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
        data = sample.payload.to_bytes()
        try:
            if data[:3] == MAGIC:
                if self._secret is None:
                    raise SealedBusError(
                        f"zenoh {self.key}: the worker seals this session's results (API keys "
                        "on): pass the session's token (subscribe(..., token=), --token)"
                    )
                data = unseal(self._secret, self.key, data)
            result: FrameResult | SealedBusError = FrameResult.model_validate(
                msgpack.unpackb(data, raw=False)
            )
            self.received += 1
        except SealedBusError as exc:
            self.bad += 1
            if self._told:
                return
            self._told, result = True, exc
        except Exception:
            self.bad += 1
            return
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
        if isinstance(item, SealedBusError):
            raise item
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
