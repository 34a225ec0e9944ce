"""Several workers behind one zenoh router: find them, pick the least loaded, fail over.

Every worker holds a liveliness token and answers status queries at
``xnect/v1/workers/{worker_id}`` (JSON: ready, sessions, max_sessions, queue_depth, busy,
http_url). `Cluster` reads both through the router:

>>> from xnect_client.discovery import Cluster                          # doctest: +SKIP
>>> with Cluster(["tcp/router:7447"], api_key=KEY) as cluster:
...     with cluster.create_session(camera=(640, 480)) as session:
...         session.send(frame)
...         result = session.next_result(timeout=5)

`create_session` opens the session on the least-loaded ready worker. When a worker's token
goes away (liveliness DELETE: the process died, its host or network went down, or it shut
down), each of its sessions moves to the least-loaded remaining worker: it is re-created there
with the same camera and options (new id and token) and the result stream resumes.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from xnect_client.bus import PREFIX, zenoh_config
from xnect_client.client import Client
from xnect_client.errors import XnectError
from xnect_client.session import Session

log = logging.getLogger("xnect_client.discovery")

WORKERS = f"{PREFIX}/workers/*"


class NoWorkerError(XnectError):
    """No ready worker answered on the bus (or none with room for another session)."""


@dataclass(frozen=True)
class WorkerInfo:
    """One worker's status answer. load: sessions / max_sessions + busy (0..1 of the last
    interval in inference) + queue_depth / 10; lower is better; inf when not ready or full."""

    worker_id: str
    http_url: str | None
    ready: bool
    sessions: int
    max_sessions: int
    queue_depth: int
    busy: float

    @classmethod
    def from_status(cls, status: dict[str, Any]) -> WorkerInfo:
        return cls(
            worker_id=str(status["worker_id"]),
            http_url=status.get("http_url"),
            ready=bool(status.get("ready", False)),
            sessions=int(status.get("session_count", len(status.get("sessions", [])))),
            max_sessions=int(status.get("max_sessions", 1)),
            queue_depth=int(status.get("queue_depth", 0)),
            busy=float(status.get("busy", 0.0)),
        )

    @property
    def load(self) -> float:
        if not self.ready or not self.http_url or self.sessions >= self.max_sessions:
            return float("inf")
        return self.sessions / max(1, self.max_sessions) + self.busy + self.queue_depth / 10


def least_loaded(workers: Sequence[WorkerInfo], exclude: Sequence[str] = ()) -> WorkerInfo:
    """The worker with the lowest `load` (ties: the smaller worker id); NoWorkerError if none
    is ready and has room."""
    usable = [w for w in workers if w.worker_id not in exclude and w.load != float("inf")]
    if not usable:
        raise NoWorkerError(
            f"no ready worker with room among {[w.worker_id for w in workers]} "
            f"(excluded: {list(exclude)})"
        )
    return min(usable, key=lambda w: (w.load, w.worker_id))


class Cluster:
    """The workers reachable through zenoh `connect` endpoints (a router, or the workers'
    own listen endpoints), their sessions, and failover when one dies."""

    def __init__(
        self,
        connect: Sequence[str],
        api_key: str | None = None,
        query_timeout_s: float = 2.0,
        on_move: Callable[[Session, str, str], None] | None = None,
    ) -> None:
        import zenoh

        if not connect:
            raise ValueError("connect: expected at least one zenoh endpoint, e.g. tcp/router:7447")
        self.api_key = api_key
        self.query_timeout_s = query_timeout_s
        self.on_move = on_move
        self.moves = 0
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._placed: dict[int, tuple[Session, str]] = {}  # id(session) → (session, worker)
        self._clients: dict[str, Client] = {}
        self._zenoh = zenoh.open(zenoh_config(connect))
        self._sub = self._zenoh.liveliness().declare_subscriber(
            WORKERS, self._on_liveliness, history=True
        )

    # -- discovery ----------------------------------------------------------------------

    def alive(self) -> set[str]:
        """Worker ids whose liveliness token is present now."""
        with self._lock:
            return set(self._alive)

    def workers(self) -> list[WorkerInfo]:
        """Status answers of all workers on the bus (one query, `query_timeout_s`)."""
        out = []
        for reply in self._zenoh.get(WORKERS, timeout=self.query_timeout_s):
            if reply.ok is None:
                continue
            try:
                out.append(WorkerInfo.from_status(json.loads(reply.ok.payload.to_bytes())))
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("bad status answer on %s: %s", reply.ok.key_expr, exc)
        return sorted(out, key=lambda w: w.worker_id)

    def pick(self, exclude: Sequence[str] = ()) -> WorkerInfo:
        """The least-loaded ready worker (not in `exclude`, and with a live token)."""
        alive = self.alive()
        workers = [w for w in self.workers() if w.worker_id in alive]
        return least_loaded(workers, exclude)

    def client(self, worker: WorkerInfo) -> Client:
        """One HTTP client per worker (kept for the cluster's lifetime)."""
        with self._lock:
            c = self._clients.get(worker.worker_id)
            if c is None:
                assert worker.http_url is not None
                c = Client(worker.http_url, api_key=self.api_key)
                self._clients[worker.worker_id] = c
            return c

    # -- sessions -----------------------------------------------------------------------

    def create_session(self, camera: Any = (640, 480), **kw: Any) -> Session:
        """`Client.create_session` on the least-loaded worker; the session follows a failover.
        Keyword arguments as `Client.create_session`."""
        worker = self.pick()
        session = self.client(worker).create_session(camera, **kw)
        with self._lock:
            self._placed[id(session)] = (session, worker.worker_id)
        log.info("session %s on worker %s", session.id, worker.worker_id)
        return session

    def worker_of(self, session: Session) -> str | None:
        with self._lock:
            entry = self._placed.get(id(session))
        return None if entry is None else entry[1]

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        worker_id = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._alive.add(worker_id)
            return
        with self._lock:
            self._alive.discard(worker_id)
            orphans = [s for s, w in self._placed.values() if w == worker_id]
            self._clients.pop(worker_id, None)
        if orphans:
            log.warning("worker %s is gone; moving %d session(s)", worker_id, len(orphans))
            # not on zenoh's callback thread: the move queries the bus and calls HTTP
            threading.Thread(target=self._move_all, args=(orphans, worker_id), daemon=True).start()

    def _move_all(self, sessions: list[Session], dead: str) -> None:
        for session in sessions:
            if not session.reconnect:
                continue
            try:
                worker = self.pick(exclude=[dead])
            except XnectError as exc:
                log.error("session %s: no worker to move to: %s", session.id, exc)
                continue
            with self._lock:
                self._placed[id(session)] = (session, worker.worker_id)
                self.moves += 1
            log.info("session %s: %s → %s", session.id, dead, worker.worker_id)
            session.move_to(self.client(worker))
            if self.on_move is not None:
                self.on_move(session, dead, worker.worker_id)

    def forget(self, session: Session) -> None:
        with self._lock:
            self._placed.pop(id(session), None)

    def close(self) -> None:
        with self._lock:
            sessions = [s for s, _ in self._placed.values()]
            self._placed.clear()
        for s in sessions:
            s.close()
        try:
            self._sub.undeclare()
        finally:
            self._zenoh.close()
            for c in self._clients.values():
                c.close()

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
