"""The worker on zenoh: frames in, skeletons out, liveliness and a status queryable.

The zenoh session is opened by the caller (``with zenoh.open(conf) as session``) and passed
in; `WorkerBus` only declares and undeclares its entities on it.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from xnect.bus import keys
from xnect.bus.seal import seal

log = logging.getLogger("xnect.bus")


def make_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    multicast_scouting: bool = False,
    mode: str = "peer",
    users_file: Path | None = None,
    login: tuple[str, str] | None = None,
) -> zenoh.Config:
    """A zenoh config with explicit endpoints (e.g. ``tcp/127.0.0.1:7447``). Without listen
    endpoints a peer listens on loopback only (zenoh's own default is every interface).

    users_file: zenoh's usrpwd dictionary ('user:password' lines): whoever connects must log
    in with one of them, or gets no session (nothing published here reaches it). login: this
    session's own (user, password) for peers and routers that require a login."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if users_file is not None:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file)))
    if login is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(login[0]))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(login[1]))
    return conf


FrameHandler = Callable[[str, bytes], None]
StatusFn = Callable[[], dict[str, Any]]


class WorkerBus:
    """Declares the worker's zenoh entities on an open session.

    on_frame(session_id, payload) is called on zenoh's thread for every sample on
    `xnect/v1/sessions/*/frames`; status() gives the JSON answered on the worker key. A
    session opened with a key has its skeletons and errors sealed (``seal.py``).
    """

    def __init__(
        self, session: zenoh.Session, worker_id: str, on_frame: FrameHandler, status: StatusFn
    ) -> None:
        self.session = session
        self.worker_id = worker_id
        self._on_frame = on_frame
        self._status = status
        self._publishers: dict[str, tuple[Any, Any]] = {}
        self._keys: dict[str, bytes] = {}
        # zenoh entities may not be used from two threads at once (inference thread publishes,
        # the event loop opens/closes sessions, zenoh's thread publishes errors).
        self._lock = threading.Lock()
        key = keys.worker_key(worker_id)
        self._token = session.liveliness().declare_token(key)
        self._queryable = session.declare_queryable(key, self._answer_status)
        self._subscriber = session.declare_subscriber(keys.FRAMES_ALL, self._frame_sample)
        log.info("zenoh worker declared", extra={"key": key})

    def _frame_sample(self, sample: zenoh.Sample) -> None:
        sid = keys.session_of_frames_key(str(sample.key_expr))
        if sid is None:
            return
        try:
            self._on_frame(sid, sample.payload.to_bytes())
        except Exception:
            log.exception("zenoh frame of session %s failed", sid)

    def _answer_status(self, query: zenoh.Query) -> None:
        try:
            body = json.dumps(self._status())
            query.reply(keys.worker_key(self.worker_id), body)
        except Exception:
            log.exception("status query failed")

    def open_session(self, session_id: str, seal_key: bytes | None = None) -> None:
        """Declare the publishers of a new live session; with seal_key its payloads are
        sealed under it."""
        with self._lock:
            pub = self.session.declare_publisher(keys.skeletons_key(session_id))
            err = self.session.declare_publisher(keys.errors_key(session_id))
            self._publishers[session_id] = (pub, err)
            if seal_key is not None:
                self._keys[session_id] = seal_key

    def seal_key(self, session_id: str) -> bytes | None:
        """The key a session's payloads are sealed with (None: not sealed, or no such
        session)."""
        return self._keys.get(session_id)

    def publish(self, session_id: str, payload: bytes, error: bool = False) -> None:
        key = keys.errors_key(session_id) if error else keys.skeletons_key(session_id)
        secret = self._keys.get(session_id)
        if secret is not None:
            payload = seal(secret, key, payload)
        with self._lock:
            pubs = self._publishers.get(session_id)
            if pubs is None:
                self.session.put(key, payload)
                return
            pubs[1 if error else 0].put(payload)

    def close_session(self, session_id: str) -> None:
        with self._lock:
            pubs = self._publishers.pop(session_id, None)
            self._keys.pop(session_id, None)
            for p in pubs or ():
                try:
                    p.undeclare()
                except Exception:
                    log.exception("undeclare publisher failed")

    def close(self) -> None:
        for sid in list(self._publishers):
            self.close_session(sid)
        for entity in (self._subscriber, self._queryable, self._token):
            try:
                entity.undeclare()
            except Exception:
                log.exception("undeclare failed")
