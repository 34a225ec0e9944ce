"""The app factory: assembles settings, services, routes and the lifespan. Nothing global."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sqlite3
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from xnect.api.routes import clips, ops, sessions, stream, viewer
from xnect.api.services import Services, default_estimator_loader
from xnect.files import disk_full
from xnect.pipeline.types import PoseEstimator
from xnect.settings import Settings

log = logging.getLogger("xnect.api")


async def _expire_sessions(services: Services) -> None:
    idle = services.settings.session_idle_s
    while True:
        await asyncio.sleep(min(5.0, idle / 4))
        for sid in services.registry.expire(idle):
            log.info("session expired", extra={"session": sid})


@contextlib.contextmanager
def _zenoh_bus(services: Services) -> Iterator[None]:
    """Open the zenoh session (scoped) and declare the worker on it."""
    with contextlib.ExitStack() as stack:
        s = services.settings
        if s.zenoh_enabled:
            import zenoh

            from xnect.bus.zenoh_bus import WorkerBus, make_config

            login = None if s.zenoh_user is None else (s.zenoh_user, s.zenoh_password or "")
            conf = make_config(s.zenoh_listen, s.zenoh_connect, s.zenoh_multicast_scouting,
                               users_file=s.zenoh_users_file, login=login)  # fmt: skip
            zsession = stack.enter_context(zenoh.open(conf))
            bus = WorkerBus(
                zsession, s.worker_id, services.handle_zenoh_frame, services.status_json
            )
            stack.callback(bus.close)
            services.bus = bus
        yield
        services.bus = None


def create_app(
    settings: Settings, load_estimator: Callable[[], PoseEstimator] | None = None
) -> FastAPI:
    """The worker's FastAPI app. `load_estimator` defaults to the pretrained pipeline; it is
    called once, on the inference thread, when the app starts."""
    loader = load_estimator or default_estimator_loader(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services = Services.build(settings, loader)
        services.http_url = settings.public_url or f"http://{settings.host}:{settings.port}"
        app.state.services = services
        with _zenoh_bus(services):
            services.loop.start()
            expiry = asyncio.create_task(_expire_sessions(services))
            log.info(
                "worker started",
                extra={"worker_id": settings.worker_id, "http": services.http_url},
            )
            try:
                yield
            finally:
                expiry.cancel()
                services.registry.stop_accepting()
                await asyncio.to_thread(services.loop.stop, 30.0)
                services.registry.close_all("closed: worker stopping")
                services.clips.close()
                log.info("worker stopped", extra={"worker_id": settings.worker_id})

    app = FastAPI(
        title="xnect",
        version="0.1.0",
        summary="Real-time multi-person 3D motion capture from one RGB camera",
        lifespan=lifespan,
    )
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    for kind in (OSError, sqlite3.OperationalError):
        app.add_exception_handler(kind, _disk_full_error)
    app.add_middleware(JsonBodyLimit, max_bytes=settings.max_json_bytes)
    app.include_router(ops.router)
    app.include_router(sessions.router)
    app.include_router(stream.router)
    app.include_router(clips.router)
    app.include_router(viewer.router)
    _document_websocket(app)
    return app


class JsonBodyLimit:
    """ASGI middleware: a JSON request body over ``max_bytes`` is answered 413 before it is
    parsed (declared by Content-Length, or counted while it streams in)."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or not _is_json(scope):
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(send, int(declared))
            return
        # JSON bodies are small: read it all (up to the limit), then hand it on.
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, receive, send)  # a disconnect: let the app see it
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_bytes:
                await self._refuse(send, len(body))
                return
        replayed = False

        async def replay() -> Any:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)

    async def _refuse(self, send: Any, size: int) -> None:
        body = json.dumps(
            {"detail": f"JSON body of {size} bytes or more: the limit is {self.max_bytes} bytes"}
        ).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})  # fmt: skip
        await send({"type": "http.response.body", "body": body})


def _is_json(scope: Any) -> bool:
    ctype = dict(scope["headers"]).get(b"content-type", b"")
    return ctype.split(b";")[0].strip().lower() == b"application/json"


MAX_ERRORS = 10
MAX_ERROR_CHARS = 200


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with where and what, never the input itself: a rejected value may be huge or not
    JSON (NaN), and echoing it back is what turned bad input into 500s."""
    detail = [
        {
            "loc": [str(x)[:MAX_ERROR_CHARS] for x in e.get("loc", ())],
            "msg": str(e.get("msg", ""))[:MAX_ERROR_CHARS],
            "type": str(e.get("type", "")),
        }
        for e in exc.errors()[:MAX_ERRORS]
    ]
    return JSONResponse({"detail": detail}, status_code=422)


async def _disk_full_error(request: Request, exc: Exception) -> JSONResponse:
    """507 where any route finds the worker's disk full (ENOSPC, SQLITE_FULL); other errors
    of those kinds stay errors of the server."""
    if not disk_full(exc):
        raise exc
    return JSONResponse({"detail": "the worker's disk is full"}, status_code=507)


def _document_websocket(app: FastAPI) -> None:
    """OpenAPI has no WebSocket operations: describe the stream as its upgrade request, with
    the message models (FrameIn in; FrameResult or StreamError out) as components."""
    from fastapi.openapi.utils import get_openapi

    from xnect.wire import FrameIn, FrameResult, StreamError

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = get_openapi(
            title=app.title, version=app.version, summary=app.summary, routes=app.routes
        )
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for model in (FrameIn, FrameResult, StreamError):
            extra = model.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(extra.pop("$defs", {}))
            schemas.setdefault(model.__name__, extra)
        ref = "#/components/schemas/"
        doc["paths"]["/v1/sessions/{session_id}/stream"] = {
            "get": {
                "tags": ["live"],
                "summary": "Stream (WebSocket)",
                "operationId": "stream_v1_sessions__session_id__stream",
                "description": (
                    "WebSocket. Send binary msgpack FrameIn messages; receive one FrameResult "
                    "per processed frame (msgpack, or JSON text with format=json) and a "
                    "StreamError for each refused frame. Frames beyond the session's queue "
                    "drop the oldest waiting one (counted in FrameResult.dropped)."
                ),
                "parameters": [
                    {
                        "name": "session_id",
                        "in": "path",
                        "required": True,
                        "schema": {"type": "string"},
                    },
                    {
                        "name": "token",
                        "in": "query",
                        "required": False,
                        "schema": {"type": "string"},
                        "description": "session token (or the X-Session-Token header)",
                    },
                    {
                        "name": "format",
                        "in": "query",
                        "required": False,
                        "schema": {
                            "type": "string",
                            "enum": ["msgpack", "json"],
                            "default": "msgpack",
                        },
                    },
                ],
                "requestBody": {
                    "description": "each client message: a msgpack map",
                    "content": {"application/msgpack": {"schema": {"$ref": ref + "FrameIn"}}},
                },
                "responses": {
                    "101": {
                        "description": "switching protocols; each server message:",
                        "content": {
                            "application/msgpack": {
                                "schema": {
                                    "oneOf": [
                                        {"$ref": ref + "FrameResult"},
                                        {"$ref": ref + "StreamError"},
                                    ]
                                }
                            }
                        },
                    },
                    "401": {"description": "API key missing or wrong"},
                    "403": {"description": "session token missing or wrong"},
                    "404": {"description": "unknown, deleted or expired session"},
                },
            }
        }
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]
