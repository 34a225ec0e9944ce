"""xnect client: a thin SDK for the xnect motion-capture service (no onnxruntime, no torch).

`Client` talks HTTP/WebSocket to a worker; `Session` streams frames and yields typed
`FrameResult`s; `xnect_client.bus.Subscription` reads a session's results from zenoh;
`xnect_client.vmc.VmcSender` forwards a person to a VMC receiver (VSeeFace, EVMC4U, ...).
"""

from xnect_client.client import Client
from xnect_client.errors import (
    AuthError,
    ConflictError,
    HTTPError,
    NotFoundError,
    SealedBusError,
    ServerUnreachableError,
    SessionClosedError,
    StreamFrameError,
    UnavailableError,
    XnectError,
)
from xnect_client.models import FrameResult, PersonResult, SkeletonInfo, StreamError
from xnect_client.session import Backoff, Session

__all__ = [
    "AuthError",
    "Backoff",
    "Client",
    "ConflictError",
    "FrameResult",
    "HTTPError",
    "NotFoundError",
    "PersonResult",
    "SealedBusError",
    "ServerUnreachableError",
    "Session",
    "SessionClosedError",
    "SkeletonInfo",
    "StreamError",
    "StreamFrameError",
    "UnavailableError",
    "XnectError",
]
