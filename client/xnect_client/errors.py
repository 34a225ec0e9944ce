"""Exceptions of the client. HTTP errors carry the server's own message (its ``detail``)."""

from __future__ import annotations

import httpx


class XnectError(Exception):
    """Base of every error the client raises."""


class ServerUnreachableError(XnectError):
    """The server did not answer (refused, timed out, name not resolved)."""


class SessionClosedError(XnectError):
    """The live session was closed (by `close()`, the server, or a failed reconnect)."""


class SealedBusError(XnectError):
    """A zenoh payload sealed with a session's token (a worker with API keys) arrived at a
    subscription without that token, or with another one."""


class StreamFrameError(XnectError):
    """The server refused or failed one frame of a live session (a ``StreamError`` on the
    stream): ``code`` (e.g. ``size_mismatch``, ``bad_image``), the server's ``message`` and
    the ``frame`` sequence number (None when unknown). The session goes on."""

    def __init__(self, session_id: str | None, code: str, message: str, frame: int | None):
        where = f"frame {frame}" if frame is not None else "a frame"
        super().__init__(f"session {session_id}: {where}: {code}: {message}")
        self.session_id = session_id
        self.code = code
        self.message = message
        self.frame = frame


class HTTPError(XnectError):
    """The server answered an HTTP error; `status` and `detail` are the server's."""

    def __init__(self, method: str, url: str, status: int, detail: str) -> None:
        super().__init__(f"{method} {url}: HTTP {status}: {detail}")
        self.method = method
        self.url = url
        self.status = status
        self.detail = detail


class AuthError(HTTPError):
    """401 (API key missing or wrong) or 403 (session/clip token missing or wrong)."""


class NotFoundError(HTTPError):
    """404: unknown, deleted or expired session or clip."""


class ConflictError(HTTPError):
    """409: e.g. a clip result asked for before the clip is done."""


class UnavailableError(HTTPError):
    """503: models not loaded yet, or the worker is stopping."""


_BY_STATUS: dict[int, type[HTTPError]] = {
    401: AuthError,
    403: AuthError,
    404: NotFoundError,
    409: ConflictError,
    503: UnavailableError,
}


def detail_of(response: httpx.Response) -> str:
    """The server's message: FastAPI's ``{"detail": ...}`` (string or validation list)."""
    try:
        body = response.json()
    except ValueError:
        return response.text.strip()[:500] or response.reason_phrase
    detail = body.get("detail", body) if isinstance(body, dict) else body
    if isinstance(detail, list):  # pydantic validation errors
        parts = []
        for e in detail:
            if isinstance(e, dict):
                loc = ".".join(str(x) for x in e.get("loc", []) if x != "body")
                parts.append(f"{loc}: {e.get('msg', e)}" if loc else str(e.get("msg", e)))
            else:
                parts.append(str(e))
        return "; ".join(parts)
    return str(detail)


def raise_for_status(response: httpx.Response) -> httpx.Response:
    """Return `response` when it is 2xx, else raise the matching `HTTPError`."""
    if response.is_success:
        return response
    request = response.request
    cls = _BY_STATUS.get(response.status_code, HTTPError)
    raise cls(request.method, str(request.url.copy_with(query=None)), response.status_code,
              detail_of(response))  # fmt: skip
