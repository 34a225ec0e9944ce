"""zenoh key expressions of the worker (the contract listed in service/xnect/api/README.md)."""

from __future__ import annotations

PREFIX = "xnect/v1"
FRAMES_ALL = f"{PREFIX}/sessions/*/frames"
WORKERS_ALL = f"{PREFIX}/workers/*"


def frames_key(session_id: str) -> str:
    """Clients publish msgpack FrameIn (with the session token) here."""
    return f"{PREFIX}/sessions/{session_id}/frames"


def skeletons_key(session_id: str) -> str:
    """The worker publishes every FrameResult of the session here (msgpack)."""
    return f"{PREFIX}/sessions/{session_id}/skeletons"


def errors_key(session_id: str) -> str:
    """The worker publishes a StreamError (msgpack) for each frame it refuses."""
    return f"{PREFIX}/sessions/{session_id}/errors"


def worker_key(worker_id: str) -> str:
    """Liveliness token and status queryable of one worker."""
    return f"{PREFIX}/workers/{worker_id}"


def session_of_frames_key(key: str) -> str | None:
    """The session id in `xnect/v1/sessions/{id}/frames`, or None for any other key."""
    parts = key.split("/")
    if len(parts) == 5 and parts[:3] == ["xnect", "v1", "sessions"] and parts[4] == "frames":
        return parts[3]
    return None
