"""The one inference loop: a thread that owns the estimator and batches all live frames.

Each turn takes the waiting frames of all live sessions (round-robin, up to `max_batch`),
runs one Stage I/II `estimate` call over them, then hands them to the Stage III thread, which
runs each session's own tracker and hands every result to its session (the HTTP waiter,
WebSocket clients, the zenoh publisher) while the loop goes on with the next batch's Stage
I/II (as the paper runs its CPU-bound Stage III beside the GPU's stages). At most one batch
waits for Stage III: a slower Stage III holds the loop back rather than queueing frames.
When no live frame waits, it advances the current clip job by a few frames: clips yield to
live sessions. The event loop never runs inference.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait

from xnect.pipeline.types import FramePoses, PoseEstimator, StageTimings
from xnect.wire import FrameResult, StreamError
from xnect.worker.clips import ClipRunner
from xnect.worker.heap import HeapTrimmer
from xnect.worker.metrics import Metrics
from xnect.worker.registry import (
    FrameNotProcessedError,
    LiveSession,
    PendingFrame,
    SessionRegistry,
    now_us,
)

log = logging.getLogger("xnect.loop")


class InferenceLoop:
    """Owns the estimator (loaded on its own thread) and the only calls into it."""

    def __init__(
        self,
        registry: SessionRegistry,
        load_estimator: Callable[[], PoseEstimator],
        metrics: Metrics | None = None,
        max_batch: int = 8,
        clips: ClipRunner | None = None,
        idle_wait_s: float = 0.25,
        batch_window_s: float = 0.0,
        trim_after_s: float = 2.0,
        warm_up: Callable[[], None] | None = None,
    ) -> None:
        """trim_after_s: after this long without work, the estimator's runtime memory
        (``release_memory``, where it has one) and the freed heap (``HeapTrimmer``) go back to
        the system: RSS falls back after a load. warm_up: run on the Stage III thread at
        start, while the models load (Stage III's compiled kernels, so the first session's
        first frame does not wait for them); the loop is ``ready`` when both are done."""
        self.registry = registry
        self.load_estimator = load_estimator
        self.metrics = metrics
        self.max_batch = max_batch
        self.clips = clips
        self.idle_wait_s = idle_wait_s
        self.batch_window_s = batch_window_s
        self.trim_after_s = trim_after_s
        self.warm_up = warm_up
        self.heap = HeapTrimmer()
        self.ready = False
        self.error: str | None = None
        self.batches = 0
        self.frames = 0
        self._busy_s = 0.0
        self._busy_window = (time.monotonic(), 0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="xnect-inference", daemon=True)
        self._stage3 = ThreadPoolExecutor(1, "xnect-stage3")
        self._tracking: Future[None] | None = None  # the batch in Stage III

    def start(self) -> None:
        if self.warm_up is not None:  # the first batch's Stage III waits for it
            self._tracking = self._stage3.submit(self._warm, self.warm_up)
        self._thread.start()

    @staticmethod
    def _warm(warm_up: Callable[[], None]) -> None:
        t0 = time.monotonic()
        try:
            warm_up()
        except Exception:  # a slower first frame, not a broken worker
            log.exception("Stage III warm-up failed")
            return
        log.info("Stage III warmed up in %.2f s", time.monotonic() - t0)

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the batch in flight, re-queue the running clip, fail frames still waiting."""
        self._stop.set()
        self.registry.wake()
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def busy_fraction(self) -> float:
        """Share of wall time spent in inference since the last call (0..1)."""
        t0, b0 = self._busy_window
        now = time.monotonic()
        busy = self._busy_s
        self._busy_window = (now, busy)
        return 0.0 if now <= t0 else min(1.0, (busy - b0) / (now - t0))

    def _run(self) -> None:
        try:
            estimator = self.load_estimator()
        except Exception as exc:
            self.error = f"models failed to load: {exc}"
            log.exception("models failed to load")
            self._drain_with_error()
            return
        # Ready once Stage III's kernels are loaded too: on a fresh install numba compiles them
        # (a minute or more), and a frame accepted meanwhile would wait that long for its result.
        while self._tracking is not None and not self._tracking.done() and not self._stop.is_set():
            wait([self._tracking], timeout=0.25)
        self.ready = True
        self.heap.busy()  # loading left garbage behind
        log.info("models loaded, inference loop running")
        last_work = time.monotonic()
        while not self._stop.is_set():
            batch = self._gather()
            if batch:
                self._live(estimator, batch)
            elif self.clips is not None and self.clips.has_work():
                t0 = time.monotonic()
                self.clips.step(estimator)
                self._busy_s += time.monotonic() - t0
            else:
                if self.heap.due and time.monotonic() - last_work >= self.trim_after_s:
                    release = getattr(estimator, "release_memory", None)  # optional
                    if release is not None:
                        release()  # the runtime's arenas
                    self.heap.trim()
                self.registry.wait(self.idle_wait_s)
                continue
            last_work = time.monotonic()
            self.heap.busy()
        self._wait_for_stage3()
        self._stage3.shutdown()
        if self.clips is not None:
            self.clips.interrupt()
        self._fail_waiting("worker stopping")

    def _gather(self) -> list[tuple[LiveSession, PendingFrame]]:
        """Waiting frames; with a batch window, wait that long for the frames of other
        streaming sessions so that one Stage I/II call serves them all."""
        batch = self.registry.take_batch(self.max_batch)
        if not batch or self.batch_window_s <= 0:
            return batch
        deadline = time.monotonic() + self.batch_window_s
        while len(batch) < self.max_batch:
            have = {s.id for s, _ in batch}
            if len(have) >= self.registry.streaming():
                break
            left = deadline - time.monotonic()
            if left <= 0 or not self.registry.wait_for_frame(left):
                break
            batch += self.registry.take_batch(self.max_batch - len(batch))
        return batch

    def _drain_with_error(self) -> None:
        while not self._stop.is_set():
            for session, frame in self.registry.take_batch(self.max_batch):
                self._fail(session, frame, "not_ready", self.error or "models not loaded")
                self.registry.done(session)
            self.registry.wait(self.idle_wait_s)

    def _fail_waiting(self, why: str) -> None:
        for _session, frame in self.registry.take_batch(1 << 30):
            frame.fail(FrameNotProcessedError("stopping", f"frame {frame.seq}: {why}"))

    def _fail(self, session: LiveSession, frame: PendingFrame, code: str, message: str) -> None:
        session.frames_failed += 1
        frame.fail(FrameNotProcessedError(code, message))
        session.emit(
            StreamError(session_id=session.id, frame=frame.seq, code=code, message=message)
        )

    def _live(
        self, estimator: PoseEstimator, batch: list[tuple[LiveSession, PendingFrame]]
    ) -> None:
        t0 = time.monotonic()
        timings = StageTimings()
        priors, plans = zip(*(s.stream.next(f.image) for s, f in batch), strict=True)
        try:
            poses = estimator.estimate([f.image for _, f in batch], timings, priors, plans)
        except Exception as exc:
            log.exception("estimate failed on a batch of %d", len(batch))
            for session, frame in batch:
                self._fail(session, frame, "inference_failed", f"Stage I/II failed: {exc}")
                self.registry.done(session)
            self._busy_s += time.monotonic() - t0
            return
        for (session, _), frame_poses in zip(batch, poses, strict=True):
            session.stream.update(frame_poses)  # where to look for its people next frame
        t1 = time.monotonic()
        self._wait_for_stage3()  # the previous batch's
        self._tracking = self._stage3.submit(self._track, batch, poses, timings)
        self.batches += 1
        self.frames += len(batch)
        self._busy_s += time.monotonic() - t0
        if self.metrics is not None:
            self.metrics.batch_frames.labels("live").observe(len(batch))
            self.metrics.stage_seconds.labels("stage1_2").observe(t1 - t0)

    def _wait_for_stage3(self) -> None:
        """Until the batch in Stage III is done."""
        if self._tracking is not None:
            self._tracking.result()
            self._tracking = None

    def _track(
        self,
        batch: list[tuple[LiveSession, PendingFrame]],
        poses: list[FramePoses],
        timings: StageTimings,
    ) -> None:
        """Stage III of a batch (on the Stage III thread), one session's frame after another."""
        t0 = time.monotonic()
        for (session, frame), frame_poses in zip(batch, poses, strict=True):
            try:
                self._finish(session, frame, frame_poses)
            except Exception:  # _finish answers its own errors; this is a bug, not a frame's
                log.exception("Stage III hand-off failed in session %s", session.id)
            finally:
                self.registry.done(session)  # idle expiry counts from here
        if self.metrics is not None:
            m = self.metrics
            m.stage_seconds.labels("stage3").observe(time.monotonic() - t0)
            for stage, values in timings.ms.items():
                m.stage_seconds.labels(stage).observe(sum(values) / 1e3)

    def _finish(self, session: LiveSession, frame: PendingFrame, frame_poses: FramePoses) -> None:
        """Stage III of one frame of one session, and its result to everyone who waits."""
        if session.closed:
            frame.fail(FrameNotProcessedError("session_closed", f"session {session.id} closed"))
            return
        try:
            people, _ = session.tracker.update(frame.image, frame_poses, frame.timestamp_us)
        except Exception as exc:
            log.exception("Stage III failed in session %s", session.id)
            session.tracker.reset()
            self._fail(session, frame, "tracking_failed", f"Stage III failed, reset: {exc}")
            return
        h, w = frame.image.shape[:2]
        result = FrameResult(
            session_id=session.id,
            frame=frame.seq,
            timestamp_us=frame.timestamp_us,
            received_us=frame.received_us,
            processed_us=now_us(),
            width=w,
            height=h,
            people=people,
            floor=session.tracker.floor(),
            dropped=session.frames_dropped,
        )
        session.frames_processed += 1
        if session.keep_last_frame:
            session.last_frame = (frame.seq, frame.image)
        if self.metrics is not None:  # counted before anyone can see the result
            self.metrics.frames_processed.labels(session.id).inc()
            self.metrics.frame_latency.observe(time.monotonic() - frame.received_mono)
        frame.resolve(result)
        session.emit(result)
