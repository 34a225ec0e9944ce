"""Frames in, results out: `WS /v1/sessions/{id}/stream` and `POST /v1/sessions/{id}/frames`."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Request, WebSocket, status
from starlette.responses import JSONResponse
from starlette.websockets import WebSocketDisconnect, WebSocketState

from xnect.api.body import limited_chunks, refuse_declared
from xnect.api.deps import (
    ApiKey,
    OwnedSessionDep,
    ServicesDep,
    api_key_problem,
    get_services,
    session_token_problem,
)
from xnect.api.routes.sessions import ERRORS
from xnect.api.services import Services
from xnect.security import MAX_INT64
from xnect.wire import ErrorBody, FrameResult, StreamError
from xnect.worker.decode import FrameError, decode_frame_in, decode_image, parse_frame_message
from xnect.worker.registry import (
    FrameNotProcessedError,
    LiveSession,
    Outgoing,
    SessionNotFoundError,
    now_us,
)

log = logging.getLogger("xnect.api.stream")

router = APIRouter(prefix="/v1/sessions", tags=["live"])

IMAGE_TYPES = ("image/jpeg", "image/png")
NOT_PROCESSED_STATUS = {
    "dropped": status.HTTP_429_TOO_MANY_REQUESTS,
    "session_closed": status.HTTP_410_GONE,
    "stopping": status.HTTP_503_SERVICE_UNAVAILABLE,
    "not_ready": status.HTTP_503_SERVICE_UNAVAILABLE,
    "inference_failed": status.HTTP_500_INTERNAL_SERVER_ERROR,
    "tracking_failed": status.HTTP_500_INTERNAL_SERVER_ERROR,
}
RESULT_TIMEOUT_S = 60.0
WS_SEND_QUEUE = 32


@router.post(
    "/{session_id}/frames",
    response_model=FrameResult,
    dependencies=[ApiKey],
    responses={
        **ERRORS,
        410: {"model": ErrorBody, "description": "session closed while the frame waited"},
        413: {"model": ErrorBody, "description": "frame bytes or resolution over the limit"},
        415: {"model": ErrorBody, "description": "not image/jpeg or image/png"},
        422: {"model": ErrorBody, "description": "truncated/corrupt image or wrong size"},
        429: {"model": ErrorBody, "description": "dropped: newer frames arrived meanwhile"},
        503: {"model": ErrorBody, "description": "models not loaded or worker stopping"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "one encoded image",
            "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in IMAGE_TYPES},
        }
    },
)
async def post_frame(
    request: Request,
    session: OwnedSessionDep,
    services: ServicesDep,
    seq: Annotated[int | None, Query(ge=0, le=MAX_INT64)] = None,
    timestamp_us: Annotated[int | None, Query(ge=0, le=MAX_INT64)] = None,
) -> FrameResult:
    """Process one frame (raw JPEG/PNG body) and answer its result."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in IMAGE_TYPES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {ctype or '(none)'!r}: expected one of {', '.join(IMAGE_TYPES)}",
        )
    limit = services.limits.max_bytes
    refuse_declared(request, limit, "frame")
    body = b"".join([chunk async for chunk in limited_chunks(request, limit, "frame")])
    frame_seq = seq if seq is not None else session.frames_received
    try:
        image = await asyncio.to_thread(decode_image, body, services.limits)
        future = services.submit(
            session, image, frame_seq, timestamp_us if timestamp_us is not None else now_us(),
            want_result=True,
        )  # fmt: skip
        assert future is not None
        return await asyncio.wait_for(asyncio.wrap_future(future), RESULT_TIMEOUT_S)
    except FrameError as exc:
        services.reject(exc.code)
        raise HTTPException(exc.status, f"frame {frame_seq}: {exc.message}") from exc
    except FrameNotProcessedError as exc:
        raise HTTPException(NOT_PROCESSED_STATUS.get(exc.code, 500), exc.message) from exc
    except TimeoutError as exc:
        raise HTTPException(
            status.HTTP_504_GATEWAY_TIMEOUT, f"frame {frame_seq}: no result in {RESULT_TIMEOUT_S} s"
        ) from exc


async def _deny(websocket: WebSocket, code: int, detail: str) -> None:
    """Refuse the handshake with an HTTP status when the server can, else close."""
    try:
        await websocket.send_denial_response(JSONResponse({"detail": detail}, status_code=code))
    except RuntimeError:
        await websocket.close(code=4000 + code, reason=detail[:120])


@router.websocket("/{session_id}/stream")
async def stream(
    websocket: WebSocket,
    session_id: str,
    format: Literal["msgpack", "json"] = "msgpack",
) -> None:
    """Binary msgpack frames in (see `FrameIn`); one result per processed frame out (msgpack,
    or JSON text with ?format=json); bad frames get a `StreamError` and the stream goes on.

    Auth: API key (Authorization: Bearer or ?api_key=) when the worker requires one, and the
    session token (X-Session-Token header or ?token=)."""
    services = get_services(websocket)
    session = await _admit(websocket, services, session_id)
    if session is None:
        return
    await websocket.accept()
    out = _Outbox(websocket, as_json=format == "json")
    key = session.add_listener(out.listener)
    send_task = asyncio.create_task(out.run())

    def error(code: str, message: str, frame: int | None = None) -> None:
        services.reject(code)
        out.put(Outgoing(StreamError(session_id=session.id, frame=frame, code=code,
                                     message=message)))  # fmt: skip

    try:
        await _receive_frames(websocket, services, session, error, send_task)
    except WebSocketDisconnect:
        pass
    finally:
        session.remove_listener(key)
        session.touch()
        await out.finish(send_task)
        if websocket.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(RuntimeError):
                await websocket.close()


async def _admit(websocket: WebSocket, services: Services, session_id: str) -> LiveSession | None:
    """The stream's session, once the API key (where required) and the session token pass;
    else the refusal is sent (401, 404, 403) and None returned."""
    problem = api_key_problem(websocket, services)
    if problem is not None:
        await _deny(websocket, status.HTTP_401_UNAUTHORIZED, problem)
        return None
    try:
        session = services.registry.get(session_id)
    except SessionNotFoundError as exc:
        await _deny(websocket, status.HTTP_404_NOT_FOUND, exc.message)
        return None
    problem = session_token_problem(websocket, session)
    if problem is not None:
        await _deny(websocket, status.HTTP_403_FORBIDDEN, problem)
        return None
    return session


class _Outbox:
    """A stream's way out: the session's results (``listener``, from the worker's threads)
    and this stream's errors (``put``) through a queue of ``WS_SEND_QUEUE`` to the socket. A
    slow reader loses the oldest messages; the worker never waits for it."""

    def __init__(self, websocket: WebSocket, as_json: bool) -> None:
        self.websocket = websocket
        self.as_json = as_json
        self.loop = asyncio.get_running_loop()
        self.queue: asyncio.Queue[Outgoing | None] = asyncio.Queue(maxsize=WS_SEND_QUEUE)

    def put(self, out: Outgoing | None) -> None:
        """On the event loop: queue a message (None: the end), dropping the oldest if full."""
        if self.queue.full():
            self.queue.get_nowait()
        self.queue.put_nowait(out)

    def listener(self, out: Outgoing) -> None:
        """The session's listener (any thread)."""
        self.loop.call_soon_threadsafe(self.put, out)

    async def run(self) -> None:
        """Send until the end or until the client goes away."""
        try:
            await self._send_all()
        except (WebSocketDisconnect, RuntimeError):  # the client went away
            return

    async def _send_all(self) -> None:
        while True:
            out = await self.queue.get()
            if out is None:
                return
            if self.as_json:
                await self.websocket.send_text(out.json)
            else:
                await self.websocket.send_bytes(out.msgpack)
            if out.model.type == "error" and out.model.code == "session_closed":
                await self.websocket.close(code=4410, reason=out.model.message[:120])
                return

    async def finish(self, send_task: asyncio.Task[None]) -> None:
        """Send what is queued (at most 2 s more), then stop."""
        if send_task.done():
            return
        self.put(None)
        try:
            await asyncio.wait_for(send_task, 2.0)
        except (TimeoutError, Exception):
            send_task.cancel()


async def _receive_frames(
    websocket: WebSocket,
    services: Services,
    session: LiveSession,
    error: Callable[[str, str, int | None], None],
    send_task: asyncio.Task[None],
) -> None:
    """Frames in until the client leaves (or its results can no longer be sent): each one
    parsed, decoded off the event loop and queued for inference; a bad one answered by
    ``error`` (the stream goes on), a session that stops taking frames ends it."""
    while not send_task.done():
        msg = await websocket.receive()
        if msg["type"] == "websocket.disconnect":
            return
        data = msg.get("bytes")
        if data is None:
            error("bad_message", "text message: expected a binary msgpack frame (FrameIn)", None)
            continue
        seq: int | None = None
        try:
            frame = parse_frame_message(data, services.limits)
            seq = frame.seq
            image = await asyncio.to_thread(decode_frame_in, frame, services.limits)
            services.submit(session, image, frame.seq, frame.timestamp_us)
        except FrameError as exc:
            error(exc.code, exc.message, seq)
        except FrameNotProcessedError as exc:
            error(exc.code, exc.message, seq)
            return
