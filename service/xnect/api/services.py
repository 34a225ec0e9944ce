"""What the routes work with: one `Services` object per app, on `app.state.services`.

It ties the session registry, the inference loop, clip jobs, metrics and the zenoh bus
together, and holds the frame-intake logic shared by HTTP, WebSocket and zenoh.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from xnect.bus import keys
from xnect.bus.seal import SealError, is_sealed, session_key, unseal
from xnect.bus.zenoh_bus import WorkerBus
from xnect.pipeline.schedule import ScheduleOptions
from xnect.pipeline.types import PoseEstimator
from xnect.settings import Settings
from xnect.tracking.tracker import warm_up
from xnect.wire import (
    FrameResult,
    SessionCreate,
    SessionLoad,
    SessionPublic,
    StreamError,
    WorkerStatus,
    ZenohKeys,
)
from xnect.worker.clips import ClipRunner, ClipStore
from xnect.worker.decode import FrameError, Limits, decode_frame_in, parse_frame_message
from xnect.worker.loop import InferenceLoop
from xnect.worker.metrics import Metrics
from xnect.worker.registry import (
    FrameNotProcessedError,
    LiveSession,
    Outgoing,
    PendingFrame,
    SessionNotFoundError,
    SessionRegistry,
    now_us,
)
from xnect.worker.stage3 import (
    make_tracker,
    person_stream,
    resolve_camera,
)

log = logging.getLogger("xnect.api")


def default_estimator_loader(settings: Settings) -> Callable[[], PoseEstimator]:
    """The Stage I/II models named by settings.models (default ones are built on first use)."""

    def load() -> PoseEstimator:
        from xnect.pipeline.loading import load_estimator

        return load_estimator(
            settings.models, settings.cache_dir, settings.inference_threads,
            settings.providers, settings.precision,
        )  # fmt: skip

    return load


@dataclass
class Services:
    settings: Settings
    registry: SessionRegistry
    loop: InferenceLoop
    clips: ClipStore
    clip_runner: ClipRunner
    metrics: Metrics
    limits: Limits
    bus: WorkerBus | None = None
    http_url: str | None = None
    _zenoh_listeners: dict[str, int] = field(default_factory=dict)

    @classmethod
    def build(cls, settings: Settings, load_estimator: Callable[[], PoseEstimator]) -> Services:
        metrics = Metrics()
        registry = SessionRegistry(settings.max_sessions, settings.session_queue, metrics,
                                   keep_last_frame=settings.frame_preview)  # fmt: skip
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        store = ClipStore(settings.data_dir)
        store.recover()

        schedule = ScheduleOptions.from_settings(settings)
        trackers = functools.partial(make_tracker, foot_lock=settings.foot_lock)
        runner = ClipRunner(
            store, trackers, metrics, settings.clip_batch, settings.default_fov_deg,
            make_stream=lambda options: person_stream(schedule, options),
        )  # fmt: skip
        loop = InferenceLoop(
            registry, load_estimator, metrics, settings.max_batch, runner,
            batch_window_s=settings.batch_window_ms / 1e3, warm_up=warm_up,
        )  # fmt: skip
        limits = Limits(settings.max_frame_bytes, settings.max_width, settings.max_height)
        services = cls(settings, registry, loop, store, runner, metrics, limits)
        metrics.bind(
            queue_depth=lambda: float(registry.queue_depth()),
            sessions=lambda: float(len(registry)),
            ready=lambda: 1.0 if loop.ready else 0.0,
        )
        registry.on_close.append(services._on_session_closed)
        return services

    # --- sessions -------------------------------------------------------------------------

    @property
    def tracker_kind(self) -> str:
        return "stage3"

    def create_session(self, body: SessionCreate) -> LiveSession:
        cam = body.camera
        self.limits.check_size(cam.width, cam.height)
        camera = resolve_camera(cam, self.settings.default_fov_deg)
        tracker = make_tracker(camera, body.ground_plane, body.options,
                               foot_lock=self.settings.foot_lock)  # fmt: skip
        stream = person_stream(ScheduleOptions.from_settings(self.settings), body.options)
        session = self.registry.create(camera, body.ground_plane, body.options, tracker, stream)
        if self.bus is not None:
            bus = self.bus
            key = session_key(session.token, session.id) if self.settings.bus_sealed else None
            bus.open_session(session.id, key)

            def publish(out: Outgoing) -> None:
                bus.publish(session.id, out.msgpack, error=out.model.type == "error")

            self._zenoh_listeners[session.id] = session.add_listener(publish, client=False)
        return session

    def _on_session_closed(self, session: LiveSession) -> None:
        key = self._zenoh_listeners.pop(session.id, None)
        if key is not None:
            session.remove_listener(key)
        if self.bus is not None:
            self.bus.close_session(session.id)

    def session_public(self, session: LiveSession, base_url: str) -> SessionPublic:
        base = (self.settings.public_url or base_url).rstrip("/")
        ws_base = "ws" + base[4:] if base.startswith("http") else base
        idle = self.settings.session_idle_s
        import time

        left = max(0.0, idle - (time.monotonic() - session.last_active_mono))
        return SessionPublic(
            id=session.id,
            camera=session.camera.to_public(),
            ground_plane=session.ground_plane,
            floor=session.tracker.floor(),
            options=session.options,
            tracker=session.tracker.kind,
            created_us=session.created_us,
            last_active_us=session.last_active_us,
            expires_in_s=round(left, 3),
            frames_received=session.frames_received,
            frames_processed=session.frames_processed,
            frames_dropped=session.frames_dropped,
            frames_failed=session.frames_failed,
            queue_depth=len(session.pending),
            ws_url=f"{ws_base}/v1/sessions/{session.id}/stream",
            frames_url=f"{base}/v1/sessions/{session.id}/frames",
            zenoh=ZenohKeys(
                frames=keys.frames_key(session.id),
                skeletons=keys.skeletons_key(session.id),
                errors=keys.errors_key(session.id),
                sealed=self.bus is not None and self.bus.seal_key(session.id) is not None,
            ),
        )

    # --- frames ---------------------------------------------------------------------------

    def check_ready(self) -> None:
        if not self.loop.ready:
            why = self.loop.error or "models are still loading (see /readyz)"
            raise FrameError("not_ready", why, status=503)

    def submit(
        self,
        session: LiveSession,
        image: np.ndarray,
        seq: int,
        timestamp_us: int,
        want_result: bool = False,
    ) -> Future[FrameResult] | None:
        """Queue a decoded frame for the inference loop. Raises FrameError when the frame
        does not fit the session's camera, FrameNotProcessedError when the session is closed."""
        h, w = image.shape[:2]
        cam = session.camera
        if (w, h) != (cam.width, cam.height):
            raise FrameError(
                "size_mismatch",
                f"frame {seq} is {w}x{h} but session {session.id} has a {cam.width}x{cam.height} "
                "camera",
            )
        if timestamp_us <= session.last_timestamp_us:
            raise FrameError(
                "bad_timestamp",
                f"frame {seq}: timestamp_us {timestamp_us} is not after the previous frame's "
                f"{session.last_timestamp_us} in session {session.id}",
            )
        self.check_ready()
        session.last_timestamp_us = timestamp_us
        future: Future[FrameResult] | None = Future() if want_result else None
        self.registry.submit(session, PendingFrame(seq, timestamp_us, image, future=future))
        return future

    def reject(self, code: str) -> None:
        self.metrics.frames_rejected.labels(code).inc()

    def handle_zenoh_frame(self, session_id: str, payload: bytes) -> None:
        """A msgpack FrameIn on `xnect/v1/sessions/{id}/frames` (zenoh thread)."""
        seq: int | None = None
        try:
            try:
                session = self.registry.get(session_id)
            except SessionNotFoundError as exc:
                raise FrameError("unknown_session", exc.message, status=404) from exc
            key = None if self.bus is None else self.bus.seal_key(session_id)
            if key is not None:
                payload = _unseal_frame(session_id, key, payload)
            frame = parse_frame_message(payload, self.limits)
            seq = frame.seq
            if key is None and not session.check_token(frame.token):
                raise FrameError(
                    "bad_token",
                    f"frame {seq}: missing or wrong token for session {session_id}",
                    403,
                )
            image = decode_frame_in(frame, self.limits)
            self.submit(session, image, frame.seq, frame.timestamp_us)
        except (FrameError, FrameNotProcessedError) as exc:
            self.reject(exc.code)
            err = StreamError(session_id=session_id, frame=seq, code=exc.code, message=exc.message)
            if self.bus is not None:
                self.bus.publish(session_id, Outgoing(err).msgpack, error=True)

    # --- status ---------------------------------------------------------------------------

    def status(self, with_ids: bool = True) -> WorkerStatus:
        """with_ids: list the sessions (ids and load); else only their count."""
        sessions = self.registry.all()
        counts = self.clips.counts()
        loop = self.loop
        return WorkerStatus(
            worker_id=self.settings.worker_id,
            ready=loop.ready,
            models=self.settings.models,
            tracker=self.tracker_kind,
            sessions=[
                SessionLoad(
                    id=s.id,
                    queue_depth=len(s.pending),
                    frames_processed=s.frames_processed,
                    frames_dropped=s.frames_dropped,
                )
                for s in sessions
                if with_ids
            ],
            session_count=len(sessions),
            max_sessions=self.settings.max_sessions,
            queue_depth=self.registry.queue_depth(),
            frames_processed=loop.frames,
            batches=loop.batches,
            mean_batch=round(loop.frames / loop.batches, 3) if loop.batches else 0.0,
            busy=round(loop.busy_fraction(), 3),
            clips_queued=counts["queued"],
            clips_running=counts["running"],
            http_url=self.http_url,
        )

    def status_json(self) -> dict[str, object]:
        """The zenoh queryable's answer: anyone on the bus may ask, so with API keys on it
        names no session."""
        return self.status(with_ids=not self.settings.auth_required).model_dump(mode="json")


__all__ = ["Services", "default_estimator_loader", "now_us"]


def _unseal_frame(session_id: str, key: bytes, payload: bytes) -> bytes:
    """A sealed session's frame payload → its msgpack; opening it proves the token."""
    if not is_sealed(payload):
        raise FrameError(
            "unsealed_frame",
            f"session {session_id}'s bus is sealed (API keys on): seal each frame with the "
            "session key (xnect/bus/seal.py; xnect_client.bus.seal); a plain frame would show "
            "its token to everyone on the bus",
            403,
        )
    try:
        return unseal(key, keys.frames_key(session_id), payload)
    except SealError as exc:
        raise FrameError("bad_token", f"frame for session {session_id}: {exc}", 403) from exc
