"""A live session: frames out over the session's WebSocket, typed results back.

The connection lives on a background thread with its own asyncio loop. `send` is called from
any thread; results are read with a sync (`for r in session`) or an async (`async for r in
session`) iterator. When the connection drops (the server restarted, a network blip), the
session reconnects with exponential backoff; if the server no longer knows the session it is
re-created with the same camera and options (a new id and token), and the stream resumes.
Frames sent while disconnected are dropped (live video has no use for stale frames) and
counted in `dropped_offline`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from xnect_client.errors import (
    NotFoundError,
    ServerUnreachableError,
    SessionClosedError,
    StreamFrameError,
    XnectError,
)
from xnect_client.models import (
    FrameResult,
    SessionCreate,
    SessionCreated,
    StreamError,
    parse_stream_message,
)

if TYPE_CHECKING:
    from xnect_client.client import Client

log = logging.getLogger("xnect_client.session")

_END = object()


def encode_frame(frame: np.ndarray | bytes, jpeg_quality: int = 90) -> bytes:
    """A BGR uint8 image (H, W, 3) to JPEG bytes; JPEG/PNG bytes pass through."""
    if isinstance(frame, bytes | bytearray | memoryview):
        return bytes(frame)
    import cv2

    image = np.asarray(frame)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(
            f"frame: expected a BGR uint8 array of shape (H, W, 3) or JPEG/PNG bytes, got "
            f"{image.dtype} {image.shape}"
        )
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise ValueError(f"frame of shape {image.shape}: JPEG encoding failed")
    return buf.tobytes()


class Backoff:
    """Exponential backoff delays: first, first*factor, ... capped at `maximum` seconds."""

    def __init__(self, first: float = 0.1, maximum: float = 5.0, factor: float = 2.0) -> None:
        if not 0 < first <= maximum:
            raise ValueError(f"backoff: expected 0 < first ({first}) <= maximum ({maximum})")
        self.first, self.maximum, self.factor = first, maximum, factor
        self.reset()

    def reset(self) -> None:
        self._next = self.first

    def next(self) -> float:
        delay = self._next
        self._next = min(self.maximum, self._next * self.factor)
        return delay


class Session:
    """A live session of a `Client` (use `Client.create_session`, not this constructor).

    `id` and `token` change when the session is re-created after a server restart;
    `reconnects` counts the reconnections, `errors` keeps the last per-frame `StreamError`s.
    With ``raise_errors`` (the default) each of those is also raised, in its place among the
    results, from `next_result` and iteration as a `StreamFrameError` (the session goes on:
    iterate again).
    """

    def __init__(
        self,
        client: Client,
        request: SessionCreate,
        created: SessionCreated,
        max_in_flight: int = 2,
        reconnect: bool = True,
        backoff: Backoff | None = None,
        give_up_after_s: float | None = 120.0,
        on_reconnect: Callable[[Session], None] | None = None,
        on_error: Callable[[StreamError], None] | None = None,
        jpeg_quality: int = 90,
        results_buffer: int = 1024,
        raise_errors: bool = True,
    ) -> None:
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight {max_in_flight}: expected at least 1")
        self._client = client
        self.request = request
        self.info = created
        self.max_in_flight = max_in_flight
        self.reconnect = reconnect
        self.backoff = backoff or Backoff()
        self.give_up_after_s = give_up_after_s
        self.on_reconnect = on_reconnect
        self.on_error = on_error
        self.jpeg_quality = jpeg_quality
        self.raise_errors = raise_errors
        self.reconnects = 0
        self.recreated = 0
        self.dropped_offline = 0
        self.sent = 0
        self.received = 0
        self.errors: deque[StreamError] = deque(maxlen=100)
        self._seq = 0
        self._results: queue.Queue[Any] = queue.Queue(maxsize=results_buffer)
        self._in_flight: set[int] = set()
        self._cond = threading.Condition()
        self._connected = threading.Event()
        self._closed = threading.Event()
        self._moved = threading.Event()
        self._ws: Any = None
        self._failure: BaseException | None = None
        self._loop = asyncio.new_event_loop()
        self._outgoing: asyncio.Queue[bytes | None] | None = None
        self._thread = threading.Thread(target=self._thread_main, name="xnect-session",
                                        daemon=True)  # fmt: skip
        self._thread.start()

    # -- public -----------------------------------------------------------------------------

    @property
    def id(self) -> str:
        return self.info.id

    @property
    def token(self) -> str | None:
        return self.info.token

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float | None = None) -> bool:
        """Block until the WebSocket is open (True) or `timeout` seconds pass (False)."""
        return self._connected.wait(timeout)

    @property
    def client(self) -> Client:
        """The `Client` of the worker that holds this session now."""
        return self._client

    def move_to(self, client: Client) -> None:
        """Go on at another worker (its worker died or is leaving): the current connection is
        dropped at once, the session is re-created there with the same camera and options
        (a new id and token) and the stream resumes; frames sent meanwhile are dropped."""
        self._client = client
        self.backoff.reset()
        self._moved.set()
        with contextlib.suppress(RuntimeError):  # the loop already ended
            self._loop.call_soon_threadsafe(self._drop_connection)

    def _drop_connection(self) -> None:
        ws = self._ws
        transport = getattr(ws, "transport", None)
        if transport is not None:
            transport.abort()

    def send(
        self, frame: np.ndarray | bytes, timestamp_us: int | None = None, wait_s: float = 10.0
    ) -> int | None:
        """Queue one frame (BGR array or JPEG/PNG bytes); returns its sequence number, or None
        when it was dropped because the session is reconnecting.

        Blocks (at most `wait_s`) while `max_in_flight` frames await their results, so the
        server's queue never overflows; timestamp_us defaults to the wall clock.
        """
        self._raise_if_closed()
        image = encode_frame(frame, self.jpeg_quality)
        ts = int(time.time() * 1e6) if timestamp_us is None else int(timestamp_us)
        deadline = time.monotonic() + wait_s
        with self._cond:
            while len(self._in_flight) >= self.max_in_flight and self._connected.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("no result for %d frames in %.1f s", len(self._in_flight), wait_s)
                    self._in_flight.clear()
                    break
                self._cond.wait(min(left, 0.25))
            seq = self._seq
            self._seq += 1
            if not self._connected.is_set():
                self.dropped_offline += 1
                return None
            self._in_flight.add(seq)
        payload = msgpack.packb({"seq": seq, "timestamp_us": ts, "image": image}, use_bin_type=True)
        try:
            self._loop.call_soon_threadsafe(self._enqueue, payload)
        except RuntimeError:  # the I/O thread ended
            self._raise_if_closed()
            raise
        self.sent += 1
        return seq

    async def asend(self, frame: np.ndarray | bytes, timestamp_us: int | None = None) -> int | None:
        """`send` for async code (runs the blocking part in a thread)."""
        return await asyncio.to_thread(self.send, frame, timestamp_us)

    def next_result(self, timeout: float | None = None) -> FrameResult:
        """The next result; raises TimeoutError after `timeout` s, StreamFrameError for a
        frame the server refused, SessionClosedError at the end."""
        try:
            item = self._results.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"session {self.id}: no result in {timeout} s") from None
        if isinstance(item, StreamError):
            raise StreamFrameError(item.session_id or self.id, item.code, item.message, item.frame)
        if item is _END:
            self._results.put(_END)  # every further reader sees the end too
            if self._failure is not None:
                raise SessionClosedError(f"session {self.id}: {self._failure}") from self._failure
            raise SessionClosedError(f"session {self.id} is closed")
        return item

    def __iter__(self) -> Iterator[FrameResult]:
        return self.results()

    def results(self, timeout: float | None = None) -> Iterator[FrameResult]:
        """Results until the session closes; each wait at most `timeout` s (TimeoutError),
        a refused frame raises StreamFrameError."""
        while True:
            try:
                yield self.next_result(timeout)
            except SessionClosedError:
                if self._failure is not None:
                    raise
                return

    def __aiter__(self) -> AsyncIterator[FrameResult]:
        return self._aiter()

    async def _aiter(self) -> AsyncIterator[FrameResult]:
        while True:
            try:
                yield await asyncio.to_thread(self.next_result, 1.0)
            except TimeoutError:
                continue
            except SessionClosedError:
                if self._failure is not None:
                    raise
                return

    def close(self, delete: bool = True) -> None:
        """Close the stream and (by default) delete the session on the server."""
        if self._closed.is_set():
            return
        self._closed.set()
        with contextlib.suppress(RuntimeError):  # the loop already ended
            self._loop.call_soon_threadsafe(self._enqueue, None)
        self._thread.join(10.0)
        if delete:
            with contextlib.suppress(XnectError):
                self._client.delete_session(self.id, self.token)
        self._finish()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the I/O thread ---------------------------------------------------------------------

    def _raise_if_closed(self) -> None:
        if self._closed.is_set():
            if self._failure is not None:
                raise SessionClosedError(f"session {self.id}: {self._failure}") from self._failure
            raise SessionClosedError(f"session {self.id} is closed")

    def _finish(self) -> None:
        self._connected.clear()
        with self._cond:
            self._cond.notify_all()
        while True:
            try:
                self._results.put_nowait(_END)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._results.get_nowait()

    def _enqueue(self, payload: bytes | None) -> None:
        if self._outgoing is not None:
            self._outgoing.put_nowait(payload)

    def _thread_main(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._run())
        except BaseException as exc:  # reported to readers, never lost
            self._failure = exc
        finally:
            self._closed.set()
            self._finish()
            self._loop.close()

    async def _run(self) -> None:
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidHandshake, InvalidStatus

        self._outgoing = asyncio.Queue()
        down_since: float | None = None
        first = True
        while not self._closed.is_set():
            try:
                ws = await connect(
                    self._client.ws_url(self.id, self.token),
                    additional_headers=self._client.auth_headers(),
                    max_size=64 * 1024 * 1024,
                    open_timeout=10,
                    ping_interval=10,
                    ping_timeout=20,
                )
            # InvalidHandshake covers a worker dying mid-handshake ("did not receive a valid
            # HTTP response"), which must be retried like a refused connection
            except (OSError, TimeoutError, InvalidHandshake, EOFError) as exc:
                if isinstance(exc, InvalidStatus) and exc.response.status_code in (401, 403) \
                        and first:  # fmt: skip
                    raise XnectError(f"WebSocket refused: {exc}") from exc
                if not self.reconnect and first:
                    raise ServerUnreachableError(f"WebSocket of session {self.id}: {exc}") from exc
                down_since = down_since or time.monotonic()
                await self._wait_and_recover(exc, down_since)
                continue
            if not first:
                self.reconnects += 1
                log.info("session %s: reconnected (%d)", self.id, self.reconnects)
                if self.on_reconnect is not None:
                    self.on_reconnect(self)
            first = False
            down_since = None
            self.backoff.reset()
            self._ws = ws
            try:
                await self._serve(ws)
            finally:
                self._ws = None
            if not self.reconnect:
                break
            down_since = time.monotonic()

    async def _wait_and_recover(self, exc: BaseException, down_since: float) -> None:
        """Sleep a backoff step; once the worker is ready again (models loaded), re-create
        the session if the server forgot it."""
        if (
            self.give_up_after_s is not None
            and time.monotonic() - down_since > self.give_up_after_s
        ):
            raise ServerUnreachableError(
                f"session {self.id}: no connection for {self.give_up_after_s:.0f} s ({exc})"
            ) from exc
        delay = 0.0 if self._moved.is_set() else self.backoff.next()
        log.info("session %s: connection failed (%s); retrying in %.2f s", self.id, exc, delay)
        until = time.monotonic() + delay
        while time.monotonic() < until and not (self._closed.is_set() or self._moved.is_set()):
            await asyncio.sleep(min(0.05, max(0.0, until - time.monotonic())))
        self._moved.clear()
        if self._closed.is_set():
            return
        try:  # a restarted worker answers before its models are loaded: wait for them
            await asyncio.to_thread(self._client.ready)
        except XnectError:
            return  # still loading, or still down: next round
        try:
            await asyncio.to_thread(self._client.get_session, self.id)
        except NotFoundError:
            created = await asyncio.to_thread(self._client.create_session_raw, self.request)
            log.info("session %s: re-created as %s", self.id, created.id)
            self.info = created
            self.recreated += 1
        except XnectError:
            pass  # still down: next round

    async def _serve(self, ws: Any) -> None:
        """Pump frames out and results in until the connection or the session ends."""
        assert self._outgoing is not None
        while not self._outgoing.empty():  # stale frames of the last connection
            if self._outgoing.get_nowait() is None:
                await ws.close()
                return
        with self._cond:
            self._in_flight.clear()
        self._connected.set()

        async def pump_out() -> None:
            assert self._outgoing is not None
            while True:
                payload = await self._outgoing.get()
                if payload is None:
                    await ws.close()
                    return
                await ws.send(payload)

        async def pump_in() -> None:
            async for message in ws:
                if isinstance(message, bytes):
                    obj = msgpack.unpackb(message, raw=False)
                else:
                    obj = json.loads(message)
                self._deliver(parse_stream_message(obj))

        tasks = [asyncio.create_task(pump_out()), asyncio.create_task(pump_in())]
        try:
            done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in pending:
                t.cancel()
            for t in done:
                exc = t.exception()
                if exc is not None and not _is_connection_error(exc):
                    raise exc
        finally:
            self._connected.clear()
            with self._cond:
                self._in_flight.clear()
                self._cond.notify_all()
            with contextlib.suppress(Exception):
                await ws.close()

    def _deliver(self, item: FrameResult | StreamError) -> None:
        with self._cond:
            if isinstance(item, FrameResult):
                self._in_flight = {s for s in self._in_flight if s > item.frame}
            elif item.frame is not None:
                self._in_flight.discard(item.frame)
            self._cond.notify_all()
        if isinstance(item, StreamError):
            self.errors.append(item)
            if self.on_error is not None:
                self.on_error(item)
            if not self.raise_errors:
                return
        else:
            self.received += 1
        while True:
            try:
                self._results.put_nowait(item)
                return
            except queue.Full:  # a reader that does not keep up loses the oldest results
                with contextlib.suppress(queue.Empty):
                    self._results.get_nowait()


def _is_connection_error(exc: BaseException) -> bool:
    from websockets.exceptions import ConnectionClosed

    return isinstance(exc, ConnectionClosed | OSError | EOFError)
