"""Live sessions: each holds its own camera, tracker, waiting frames and result listeners.

The registry is shared by the event loop (HTTP/WS handlers), the zenoh callbacks and the
inference thread; one condition variable guards it. A session's queue keeps at most
`queue_len` waiting frames: a new frame beyond that drops the oldest one (counted), so a
live stream never builds latency.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field
from functools import cached_property

import msgpack
import numpy as np

from xnect.pipeline.schedule import PersonStream
from xnect.security import new_token, same_secret
from xnect.wire import FrameResult, GroundPlane, SessionOptions, StreamError
from xnect.worker.metrics import Metrics
from xnect.worker.stage3 import CameraSpec, SessionTracker

log = logging.getLogger("xnect.worker")


def now_us() -> int:
    return time.time_ns() // 1000


class SessionNotFoundError(KeyError):
    def __init__(self, session_id: str) -> None:
        super().__init__(session_id)
        self.message = f"session {session_id!r} not found (unknown, deleted or expired)"

    def __str__(self) -> str:
        return self.message


class SessionLimitError(RuntimeError):
    pass


class FrameNotProcessedError(RuntimeError):
    """A waiting frame that will get no result: dropped, session closed, or worker stopping."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class Outgoing:
    """A result or error for the listeners, serialised at most once per format."""

    def __init__(self, model: FrameResult | StreamError) -> None:
        self.model = model

    @cached_property
    def data(self) -> dict[str, object]:
        return self.model.model_dump(mode="python", exclude_none=True)

    @cached_property
    def msgpack(self) -> bytes:
        out: bytes = msgpack.packb(self.data, use_bin_type=True)
        return out

    @cached_property
    def json(self) -> str:
        return self.model.model_dump_json(exclude_none=True)


Listener = Callable[[Outgoing], None]


@dataclass
class PendingFrame:
    """One decoded frame waiting for the inference loop. image: (H, W, 3) uint8 BGR."""

    seq: int
    timestamp_us: int
    image: np.ndarray
    received_us: int = field(default_factory=now_us)
    received_mono: float = field(default_factory=time.monotonic)
    future: Future[FrameResult] | None = None

    def fail(self, error: FrameNotProcessedError) -> None:
        if self.future is not None:
            with contextlib.suppress(InvalidStateError):  # the waiter went away
                self.future.set_exception(error)

    def resolve(self, result: FrameResult) -> None:
        if self.future is not None:
            with contextlib.suppress(InvalidStateError):
                self.future.set_result(result)


class LiveSession:
    """State of one client stream. Only the inference thread touches `tracker`."""

    def __init__(
        self,
        session_id: str,
        token: str,
        camera: CameraSpec,
        ground_plane: GroundPlane | None,
        options: SessionOptions,
        tracker: SessionTracker,
        queue_len: int,
        stream: PersonStream | None = None,
        keep_last_frame: bool = False,
    ) -> None:
        self.id = session_id
        self.token = token
        self.camera = camera
        self.ground_plane = ground_plane
        self.options = options
        self.tracker = tracker
        # where its people are and when to look for new ones; inference thread only
        self.stream = stream or PersonStream()
        self.pending: deque[PendingFrame] = deque()
        self.queue_len = queue_len
        self.created_us = now_us()
        self.last_active_us = self.created_us
        self.last_active_mono = time.monotonic()
        self.frames_received = 0
        self.last_timestamp_us = -1
        self.last_frame_mono = -1e9
        self.frames_processed = 0
        self.frames_dropped = 0
        self.frames_failed = 0
        self.in_flight = 0
        self.closed = False
        # (seq, BGR image) of the last processed frame, where kept (the viewer's video):
        # replaced whole by the Stage III thread, read by the HTTP threads
        self.keep_last_frame = keep_last_frame
        self.last_frame: tuple[int, np.ndarray] | None = None
        self._listeners: dict[int, Listener] = {}
        self._next_listener = 0
        self._clients: set[int] = set()
        self._lock = threading.Lock()

    def check_token(self, token: str | None) -> bool:
        return same_secret(token, self.token)

    def touch(self) -> None:
        self.last_active_us = now_us()
        self.last_active_mono = time.monotonic()

    def add_listener(self, fn: Listener, client: bool = True) -> int:
        """Register a receiver of every result/error. `client` listeners (WebSocket readers)
        keep the session from expiring; the worker's own (zenoh publisher) do not."""
        with self._lock:
            key = self._next_listener
            self._next_listener += 1
            self._listeners[key] = fn
            if client:
                self._clients.add(key)
            return key

    def remove_listener(self, key: int) -> None:
        with self._lock:
            self._listeners.pop(key, None)
            self._clients.discard(key)

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def emit(self, message: FrameResult | StreamError) -> None:
        """Send a result or error to every listener (WebSocket clients, the zenoh publisher)."""
        out = Outgoing(message)
        with self._lock:
            listeners = list(self._listeners.values())
        for fn in listeners:
            try:
                fn(out)
            except Exception:  # one broken listener must not starve the others
                log.exception("listener of session %s failed", self.id)


class SessionRegistry:
    """All live sessions of one worker, and the frames waiting for inference."""

    def __init__(
        self,
        max_sessions: int,
        queue_len: int,
        metrics: Metrics | None = None,
        keep_last_frame: bool = False,
    ) -> None:
        """keep_last_frame: each session holds its last processed frame (``last_frame``)."""
        self.max_sessions = max_sessions
        self.queue_len = queue_len
        self.metrics = metrics
        self.keep_last_frame = keep_last_frame
        self._sessions: dict[str, LiveSession] = {}
        self._cond = threading.Condition()
        self._accepting = True
        self._rr = 0
        self.on_close: list[Callable[[LiveSession], None]] = []

    # --- sessions -------------------------------------------------------------------------

    def create(
        self,
        camera: CameraSpec,
        ground_plane: GroundPlane | None,
        options: SessionOptions,
        tracker: SessionTracker,
        stream: PersonStream | None = None,
    ) -> LiveSession:
        with self._cond:
            if len(self._sessions) >= self.max_sessions:
                raise SessionLimitError(
                    f"{len(self._sessions)} live sessions: the limit is {self.max_sessions}"
                )
            sid = secrets.token_hex(8)
            session = LiveSession(
                sid, new_token(), camera, ground_plane, options, tracker,
                self.queue_len, stream, self.keep_last_frame,
            )  # fmt: skip
            self._sessions[sid] = session
        log.info("session created", extra={"session": sid, "tracker": tracker.kind})
        return session

    def get(self, session_id: str) -> LiveSession:
        with self._cond:
            session = self._sessions.get(session_id)
        if session is None:
            raise SessionNotFoundError(session_id)
        return session

    def all(self) -> list[LiveSession]:
        with self._cond:
            return list(self._sessions.values())

    def __len__(self) -> int:
        return len(self._sessions)

    def delete(self, session_id: str, reason: str = "deleted") -> LiveSession:
        with self._cond:
            session = self._sessions.pop(session_id, None)
            if session is None:
                raise SessionNotFoundError(session_id)
            session.closed = True
            waiting = list(session.pending)
            session.pending.clear()
        for f in waiting:
            f.fail(FrameNotProcessedError("session_closed", f"session {session_id} was {reason}"))
        session.emit(
            StreamError(
                session_id=session_id,
                code="session_closed",
                message=f"session {session_id} was {reason}",
            )
        )
        for fn in self.on_close:
            try:
                fn(session)
            except Exception:
                log.exception("close hook of session %s failed", session_id)
        if self.metrics is not None:
            self.metrics.forget_session(session_id)
        log.info("session closed", extra={"session": session_id, "reason": reason})
        return session

    def expire(self, idle_s: float) -> list[str]:
        """Delete sessions idle (no frame, no WebSocket reader) for more than `idle_s` seconds."""
        now = time.monotonic()
        with self._cond:
            stale = [
                s.id
                for s in self._sessions.values()
                if now - s.last_active_mono > idle_s
                and s.client_count == 0
                and not s.pending
                and s.in_flight == 0
            ]
        for sid in stale:
            with contextlib.suppress(SessionNotFoundError):
                self.delete(sid, reason="expired")
        return stale

    # --- frames ---------------------------------------------------------------------------

    def submit(self, session: LiveSession, frame: PendingFrame) -> None:
        """Queue a frame; drops the session's oldest waiting frame when the queue is full."""
        dropped: PendingFrame | None = None
        with self._cond:
            if session.closed or not self._accepting:
                reason = "closed" if session.closed else "stopping"
                raise FrameNotProcessedError(
                    "session_closed", f"session {session.id}: worker {reason}, frame refused"
                )
            if len(session.pending) >= session.queue_len:
                dropped = session.pending.popleft()
                session.frames_dropped += 1
            session.pending.append(frame)
            session.frames_received += 1
            session.touch()
            session.last_frame_mono = frame.received_mono
            self._cond.notify_all()
        if self.metrics is not None:
            self.metrics.frames_received.labels(session.id).inc()
        if dropped is not None:
            if self.metrics is not None:
                self.metrics.frames_dropped.labels(session.id).inc()
            dropped.fail(
                FrameNotProcessedError(
                    "dropped",
                    f"frame {dropped.seq} of session {session.id} dropped: a newer frame "
                    f"arrived while {session.queue_len} were waiting",
                )
            )

    def take_batch(self, max_frames: int) -> list[tuple[LiveSession, PendingFrame]]:
        """Up to `max_frames` waiting frames, round-robin over sessions, each session's in
        arrival order."""
        out: list[tuple[LiveSession, PendingFrame]] = []
        with self._cond:
            sessions = [s for s in self._sessions.values() if s.pending]
            if not sessions:
                return out
            self._rr = (self._rr + 1) % len(sessions)
            sessions = sessions[self._rr :] + sessions[: self._rr]
            while len(out) < max_frames and any(s.pending for s in sessions):
                for s in sessions:
                    if s.pending and len(out) < max_frames:
                        out.append((s, s.pending.popleft()))
                        s.in_flight += 1
        out.sort(key=lambda sf: (sf[0].id, sf[1].received_mono))
        return out

    def done(self, session: LiveSession) -> None:
        """A frame taken by `take_batch` got its result or error."""
        with self._cond:
            session.in_flight = max(0, session.in_flight - 1)
            session.touch()

    def streaming(self, within_s: float = 1.0) -> int:
        """Sessions that received a frame in the last `within_s` seconds."""
        now = time.monotonic()
        with self._cond:
            return sum(1 for s in self._sessions.values() if now - s.last_frame_mono < within_s)

    def wait_for_frame(self, timeout: float) -> bool:
        """Wait up to `timeout` s for any waiting frame; True when one is there."""
        with self._cond:
            return self._cond.wait_for(
                lambda: any(s.pending for s in self._sessions.values()), timeout
            )

    def has_pending(self) -> bool:
        with self._cond:
            return any(s.pending for s in self._sessions.values())

    def queue_depth(self) -> int:
        with self._cond:
            return sum(len(s.pending) for s in self._sessions.values())

    def wait(self, timeout: float) -> None:
        """Block the inference thread until a frame arrives, `wake` is called or timeout."""
        with self._cond:
            if not any(s.pending for s in self._sessions.values()):
                self._cond.wait(timeout)

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def stop_accepting(self) -> None:
        with self._cond:
            self._accepting = False
            self._cond.notify_all()

    def close_all(self, reason: str) -> None:
        for s in self.all():
            with contextlib.suppress(SessionNotFoundError):
                self.delete(s.id, reason=reason)
