"""Live sessions: create, list, inspect, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response, status

from xnect.api.deps import ApiKey, OwnedSessionDep, ServicesDep, SessionDep
from xnect.media import preview_jpeg
from xnect.wire import ErrorBody, SessionCreate, SessionCreated, SessionList, SessionPublic
from xnect.worker.decode import FrameError
from xnect.worker.registry import SessionLimitError, SessionNotFoundError

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], dependencies=[ApiKey])

ERRORS: dict[int | str, dict[str, object]] = {
    401: {"model": ErrorBody, "description": "API key missing or wrong"},
    403: {"model": ErrorBody, "description": "session token missing or wrong"},
    404: {"model": ErrorBody, "description": "unknown, deleted or expired session"},
}


def _base(request: Request) -> str:
    return str(request.base_url)


@router.post(
    "",
    response_model=SessionCreated,
    status_code=status.HTTP_201_CREATED,
    responses={
        401: ERRORS[401],
        413: {"model": ErrorBody, "description": "camera resolution over the limit"},
        429: {"model": ErrorBody, "description": "session limit reached"},
    },
)
def create_session(body: SessionCreate, services: ServicesDep, request: Request) -> SessionCreated:
    """Open a live session; the answer carries its token (shown only here), its WebSocket URL
    and its zenoh keys."""
    try:
        session = services.create_session(body)
    except FrameError as exc:
        raise HTTPException(exc.status, f"camera: {exc.message}") from exc
    except SessionLimitError as exc:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc)) from exc
    public = services.session_public(session, _base(request))
    return SessionCreated(**public.model_dump(), token=session.token)


@router.get("", response_model=SessionList, responses={401: ERRORS[401]})
def list_sessions(services: ServicesDep, request: Request) -> SessionList:
    return SessionList(
        sessions=[services.session_public(s, _base(request)) for s in services.registry.all()]
    )


@router.get(
    "/{session_id}", response_model=SessionPublic, responses={401: ERRORS[401], 404: ERRORS[404]}
)
def get_session(session: SessionDep, services: ServicesDep, request: Request) -> SessionPublic:
    return services.session_public(session, _base(request))


@router.delete(
    "/{session_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    responses=ERRORS,
)
def delete_session(session: OwnedSessionDep, services: ServicesDep) -> Response:
    """Close the session (needs its token): waiting frames are dropped, streams closed."""
    try:
        services.registry.delete(session.id)
    except SessionNotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, exc.message) from exc
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/frame.jpg",
    response_class=Response,
    responses={
        **ERRORS,
        200: {"content": {"image/jpeg": {}}, "description": "the last processed frame"},
        404: {"model": ErrorBody, "description": "unknown session, no frame processed yet, "
              "or frame preview off"},
    },
)  # fmt: skip
def last_frame(
    session: OwnedSessionDep,
    width: Annotated[int, Query(ge=16, le=3840, description="widest JPEG, pixels")] = 480,
) -> Response:
    """The session's last processed frame as a JPEG of at most `width` px (needs its token;
    the viewer's video behind its 2D view). `X-Xnect-Frame`: that frame's `seq`, the `frame`
    of its result."""
    if not session.keep_last_frame:  # the worker's XNECT_FRAME_PREVIEW
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, "frame preview is off on this worker (XNECT_FRAME_PREVIEW)"
        )
    last = session.last_frame
    if last is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"session {session.id}: no frame yet")
    seq, image = last
    return Response(
        preview_jpeg(image, width),
        media_type="image/jpeg",
        headers={"Cache-Control": "no-store", "X-Xnect-Frame": str(seq)},
    )
