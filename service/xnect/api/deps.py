"""Dependencies of the routes, as `Annotated[..., Depends()]` aliases."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, status
from starlette.requests import HTTPConnection

from xnect.api.services import Services
from xnect.security import same_secret
from xnect.worker.registry import LiveSession, SessionNotFoundError

SESSION_TOKEN_HEADER = "x-session-token"
CLIP_TOKEN_HEADER = "x-clip-token"


def get_services(conn: HTTPConnection) -> Services:
    services: Services = conn.app.state.services
    return services


ServicesDep = Annotated[Services, Depends(get_services)]


def bearer(conn: HTTPConnection) -> str | None:
    auth = conn.headers.get("authorization", "")
    scheme, _, value = auth.partition(" ")
    if scheme.lower() == "bearer" and value:
        return value.strip()
    return conn.query_params.get("api_key")


def api_key_problem(conn: HTTPConnection, services: Services) -> str | None:
    """None when the connection may use the API, else why not."""
    keys = services.settings.api_keys
    if not keys:
        return None
    given = bearer(conn)
    if given is None:
        return "API key required: send 'Authorization: Bearer <key>'"
    if not any(same_secret(given, k) for k in keys):
        return "API key not accepted"
    return None


def require_api_key(conn: HTTPConnection, services: ServicesDep) -> None:
    problem = api_key_problem(conn, services)
    if problem is not None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, problem, headers={"WWW-Authenticate": "Bearer"}
        )


ApiKey = Depends(require_api_key)


def token_of(conn: HTTPConnection, header: str) -> str | None:
    return conn.headers.get(header) or conn.query_params.get("token")


def find_session(session_id: str, services: Services) -> LiveSession:
    try:
        return services.registry.get(session_id)
    except SessionNotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, exc.message) from exc


def get_session(
    services: ServicesDep, session_id: Annotated[str, Path(max_length=64)]
) -> LiveSession:
    return find_session(session_id, services)


def session_token_problem(conn: HTTPConnection, session: LiveSession) -> str | None:
    token = token_of(conn, SESSION_TOKEN_HEADER)
    if token is None:
        return f"session {session.id}: token required (X-Session-Token header or ?token=)"
    if not session.check_token(token):
        return f"session {session.id}: wrong token"
    return None


def get_owned_session(
    conn: HTTPConnection, session: Annotated[LiveSession, Depends(get_session)]
) -> LiveSession:
    problem = session_token_problem(conn, session)
    if problem is not None:
        raise HTTPException(status.HTTP_403_FORBIDDEN, problem)
    return session


SessionDep = Annotated[LiveSession, Depends(get_session)]
OwnedSessionDep = Annotated[LiveSession, Depends(get_owned_session)]
