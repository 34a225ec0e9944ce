"""Unit tests of the session registry and the batching inference loop.

The estimator here is a stand-in (the neighbour of the unit under test): it records each
batch it is given and returns one person per frame whose 2D joints encode the frame's first
pixel, so every result can be traced back to the frame it came from.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np
import pytest
from xnect.pipeline.types import FramePoses, StageTimings
from xnect.skeleton import NUM_JOINTS
from xnect.wire import CameraIn, FrameResult, SessionOptions
from xnect.worker.heap import HeapTrimmer
from xnect.worker.loop import InferenceLoop
from xnect.worker.registry import (
    FrameNotProcessedError,
    Outgoing,
    PendingFrame,
    SessionLimitError,
    SessionNotFoundError,
    SessionRegistry,
)
from xnect.worker.stage3 import PerFrameTracker, resolve_camera


class RecordingEstimator:
    """Returns one person per frame with joints_2d = the frame's pixel [0, 0, 0]."""

    def __init__(self, delay_s: float = 0.0, gate: threading.Event | None = None) -> None:
        self.batches: list[int] = []
        self.delay_s = delay_s
        self.gate = gate

    def estimate(
        self,
        frames: Sequence[np.ndarray],
        timings: StageTimings | None = None,
        priors: Sequence[np.ndarray | None] | None = None,
        plans: Sequence[object] | None = None,
    ) -> list[FramePoses]:
        if self.gate is not None:
            self.gate.wait(10)
        self.batches.append(len(frames))
        time.sleep(self.delay_s)
        out = []
        for f in frames:
            h, w = f.shape[:2]
            v = float(f[0, 0, 0])
            out.append(
                FramePoses(
                    joints_2d=np.full((1, NUM_JOINTS, 2), v, np.float32),
                    confidence=np.ones((1, NUM_JOINTS), np.float32),
                    joints_3d=np.zeros((1, NUM_JOINTS, 3), np.float32),
                    boxes=np.array([[0, 0, w, h]], np.float32),
                    scores=np.ones(1, np.float32),
                    width=w,
                    height=h,
                )
            )
        return out


def image(value: int, w: int = 32, h: int = 24) -> np.ndarray:
    return np.full((h, w, 3), value, np.uint8)


def new_session(registry: SessionRegistry):  # type: ignore[no-untyped-def]
    camera = resolve_camera(CameraIn(width=32, height=24), 60.0)
    return registry.create(camera, None, SessionOptions(tracking=False), PerFrameTracker())


def collect(session) -> list[Outgoing]:  # type: ignore[no-untyped-def]
    got: list[Outgoing] = []
    session.add_listener(got.append)
    return got


def wait_for(cond, timeout: float = 5.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "condition not met in time"
        time.sleep(0.005)


def test_drop_oldest_counts_and_fails_the_dropped_waiter() -> None:
    reg = SessionRegistry(max_sessions=4, queue_len=2)
    s = new_session(reg)
    futures = []
    for i in range(5):
        f = PendingFrame(seq=i, timestamp_us=i, image=image(i))
        from concurrent.futures import Future

        f.future = Future()
        futures.append(f.future)
        reg.submit(s, f)
    assert s.frames_dropped == 3
    assert [f.seq for f in s.pending] == [3, 4]
    for fut in futures[:3]:
        err = fut.exception(0)
        assert isinstance(err, FrameNotProcessedError) and err.code == "dropped"
    assert not futures[3].done()


def test_batch_spans_sessions_round_robin_and_keeps_each_sessions_order() -> None:
    reg = SessionRegistry(max_sessions=4, queue_len=4)
    a, b, c = (new_session(reg) for _ in range(3))
    for i in range(4):
        reg.submit(a, PendingFrame(i, i, image(10 + i)))
    reg.submit(b, PendingFrame(0, 0, image(20)))
    batch = reg.take_batch(4)
    assert len(batch) == 4
    assert {s.id for s, _ in batch} == {a.id, b.id}
    assert [f.seq for s, f in batch if s is a] == [0, 1, 2]
    assert [f.seq for s, f in batch if s is b] == [0]
    assert [f.seq for f in a.pending] == [3]
    assert c.pending == type(c.pending)()


def test_a_session_that_processed_frames_expires_when_idle() -> None:
    """Issue 12, defect 1: every processed live frame is marked done, so idle expiry (which
    skips sessions with frames in flight) removes a client that vanished after one frame."""
    reg = SessionRegistry(max_sessions=2, queue_len=4)
    s = new_session(reg)
    loop = InferenceLoop(reg, lambda: RecordingEstimator(), max_batch=8)
    loop.start()
    try:
        wait_for(lambda: loop.ready)
        got: list[Outgoing] = []
        s.add_listener(got.append, client=False)  # a publisher, not a reader that keeps it
        reg.submit(s, PendingFrame(0, 1, image(1)))
        wait_for(lambda: len(got) == 1)
        wait_for(lambda: s.in_flight == 0)
        time.sleep(0.05)
        assert reg.expire(0.01) == [s.id]
        assert len(reg) == 0
    finally:
        loop.stop()


def test_loop_batches_waiting_frames_of_all_sessions_into_one_call_and_isolates_results() -> None:
    gate = threading.Event()
    est = RecordingEstimator(gate=gate)
    reg = SessionRegistry(max_sessions=8, queue_len=4)
    sessions = [new_session(reg) for _ in range(4)]
    inbox = [collect(s) for s in sessions]
    loop = InferenceLoop(reg, lambda: est, max_batch=8)
    loop.start()
    try:
        wait_for(lambda: loop.ready)
        # The first frame enters alone while the estimator is held; the rest pile up.
        reg.submit(sessions[0], PendingFrame(0, 1, image(1)))
        wait_for(lambda: reg.queue_depth() == 0)
        for k, s in enumerate(sessions):
            for i in range(2):
                reg.submit(s, PendingFrame(10 + i, 10 + i, image(40 * k + i + 2)))
        gate.set()
        wait_for(lambda: sum(len(x) for x in inbox) == 9)
    finally:
        loop.stop()
    assert est.batches == [1, 8]
    for k, (s, got) in enumerate(zip(sessions, inbox, strict=True)):
        results = [o.model for o in got]
        assert all(isinstance(r, FrameResult) and r.session_id == s.id for r in results)
        seqs = [r.frame for r in results if isinstance(r, FrameResult)]
        assert seqs == ([0, 10, 11] if k == 0 else [10, 11])
        # Each result carries the pixel value of its own session's frame.
        values = [r.people[0].joints_2d[0][0] for r in results if isinstance(r, FrameResult)]
        expected = [40 * k + i + 2 for i in range(2)]
        assert values[-2:] == expected


def test_session_limit_unknown_and_deleted_sessions() -> None:
    reg = SessionRegistry(max_sessions=1, queue_len=1)
    s = new_session(reg)
    with pytest.raises(SessionLimitError, match="limit is 1"):
        new_session(reg)
    got = collect(s)
    reg.delete(s.id)
    with pytest.raises(SessionNotFoundError):
        reg.get(s.id)
    with pytest.raises(FrameNotProcessedError, match="closed"):
        reg.submit(s, PendingFrame(0, 0, image(0)))
    assert got and got[-1].model.type == "error" and got[-1].model.code == "session_closed"


def test_estimator_failure_is_reported_per_frame_and_the_loop_goes_on() -> None:
    class Flaky(RecordingEstimator):
        def estimate(self, frames, timings=None, priors=None, plans=None):  # type: ignore[no-untyped-def]
            if any(f[0, 0, 0] == 255 for f in frames):
                raise RuntimeError("boom")
            return super().estimate(frames, timings)

    reg = SessionRegistry(max_sessions=2, queue_len=4)
    s = new_session(reg)
    got = collect(s)
    loop = InferenceLoop(reg, lambda: Flaky(), max_batch=1)
    loop.start()
    try:
        reg.submit(s, PendingFrame(0, 0, image(255)))
        reg.submit(s, PendingFrame(1, 1, image(7)))
        wait_for(lambda: len(got) == 2)
    finally:
        loop.stop()
    first, second = (o.model for o in got)
    assert first.type == "error" and first.code == "inference_failed" and "boom" in first.message
    assert second.type == "result" and second.frame == 1


def test_models_that_fail_to_load_answer_every_frame_with_the_reason() -> None:
    def broken() -> RecordingEstimator:
        raise FileNotFoundError("no models in /nowhere")

    reg = SessionRegistry(max_sessions=2, queue_len=4)
    s = new_session(reg)
    got = collect(s)
    loop = InferenceLoop(reg, broken)
    loop.start()
    try:
        wait_for(lambda: loop.error is not None)
        reg.submit(s, PendingFrame(0, 0, image(1)))
        wait_for(lambda: len(got) == 1)
    finally:
        loop.stop()
    assert not loop.ready
    assert got[0].model.code == "not_ready" and "/nowhere" in got[0].model.message


def test_expiry_removes_idle_sessions_only() -> None:
    reg = SessionRegistry(max_sessions=4, queue_len=1)
    idle, busy, watched = (new_session(reg) for _ in range(3))
    collect(watched)
    for s in (idle, busy, watched):
        s.last_active_mono -= 100
    busy.touch()
    assert reg.expire(50.0) == [idle.id]
    assert {s.id for s in reg.all()} == {busy.id, watched.id}


def test_batch_window_waits_for_the_other_streaming_session() -> None:
    est = RecordingEstimator(delay_s=0.02)
    reg = SessionRegistry(max_sessions=4, queue_len=2)
    a, b = new_session(reg), new_session(reg)
    got_a, got_b = collect(a), collect(b)
    loop = InferenceLoop(reg, lambda: est, max_batch=8, batch_window_s=0.5)
    loop.start()
    try:
        wait_for(lambda: loop.ready)
        reg.submit(a, PendingFrame(0, 0, image(1)))
        reg.submit(b, PendingFrame(0, 0, image(2)))
        wait_for(lambda: len(got_a) == 1 and len(got_b) == 1)
        # Both sessions stream; A's next frame waits for B's, which comes 50 ms later.
        reg.submit(a, PendingFrame(1, 1, image(3)))
        time.sleep(0.05)
        reg.submit(b, PendingFrame(1, 1, image(4)))
        wait_for(lambda: len(got_a) == 2 and len(got_b) == 2)
    finally:
        loop.stop()
    assert est.batches[-1] == 2, est.batches
    assert [o.model.frame for o in got_a] == [0, 1] and [o.model.frame for o in got_b] == [0, 1]


def test_freed_memory_goes_back_once_the_loop_is_quiet() -> None:
    """After trim_after_s without work the loop hands freed heap memory back (glibc's
    malloc_trim), once per quiet spell; new work arms it again."""
    reg = SessionRegistry(max_sessions=2, queue_len=4)
    s = new_session(reg)
    loop = InferenceLoop(reg, lambda: RecordingEstimator(), idle_wait_s=0.02, trim_after_s=0.1)
    assert loop.heap.available  # this project's machines run glibc
    loop.start()
    try:
        wait_for(lambda: loop.ready)
        wait_for(lambda: loop.heap.trims == 1)  # the load's garbage
        time.sleep(0.3)
        assert loop.heap.trims == 1  # nothing done since: nothing to give back
        got = collect(s)
        reg.submit(s, PendingFrame(0, 1, image(1)))
        wait_for(lambda: len(got) == 1)
        wait_for(lambda: loop.heap.trims == 2)
    finally:
        loop.stop()


def test_heap_trimmer_trims_only_after_work() -> None:
    heap = HeapTrimmer()
    assert heap.trim() is False
    heap.busy()
    assert heap.trim() is True and heap.trims == 1
    assert heap.trim() is False


class GatedTracker(PerFrameTracker):
    """Stage III that waits for `gate` (a slow Stage III, made deterministic)."""

    def __init__(self, gate: threading.Event) -> None:
        super().__init__()
        self.gate = gate

    def update(self, frame_bgr, poses, timestamp_us):  # type: ignore[no-untyped-def]
        assert self.gate.wait(10)
        return super().update(frame_bgr, poses, timestamp_us)


def test_stage3_of_one_batch_runs_beside_stage1_2_of_the_next() -> None:
    """While a batch is in Stage III the loop already runs the next batch's Stage I/II; one
    batch at most waits for Stage III; every frame is answered, in order per session."""
    reg = SessionRegistry(max_sessions=2, queue_len=4)
    gate = threading.Event()
    camera = resolve_camera(CameraIn(width=32, height=24), 60.0)
    slow = reg.create(camera, None, SessionOptions(tracking=False), GatedTracker(gate))
    fast = new_session(reg)
    est = RecordingEstimator()
    loop = InferenceLoop(reg, lambda: est, max_batch=1)
    loop.start()
    try:
        wait_for(lambda: loop.ready)
        got_slow, got_fast = collect(slow), collect(fast)
        reg.submit(slow, PendingFrame(0, 1, image(1)))
        wait_for(lambda: len(est.batches) == 1)  # batch 1 is now held in Stage III
        reg.submit(fast, PendingFrame(0, 1, image(2)))
        reg.submit(fast, PendingFrame(1, 2, image(3)))
        wait_for(lambda: len(est.batches) == 2)  # batch 2's Stage I/II ran beside it
        time.sleep(0.1)
        assert len(est.batches) == 2  # batch 3 waits: one batch at most waits for Stage III
        assert got_slow == [] and got_fast == []
        gate.set()
        wait_for(lambda: len(got_slow) == 1 and len(got_fast) == 2)
        assert [o.model.frame for o in got_fast if isinstance(o.model, FrameResult)] == [0, 1]
    finally:
        gate.set()
        loop.stop()


@pytest.mark.parametrize("keep", [True, False])
def test_a_session_keeps_its_last_processed_frame_only_when_asked(keep: bool) -> None:
    reg = SessionRegistry(max_sessions=2, queue_len=4, keep_last_frame=keep)
    s = new_session(reg)
    got = collect(s)
    loop = InferenceLoop(reg, lambda: RecordingEstimator(), max_batch=8)
    loop.start()
    try:
        wait_for(lambda: loop.ready)
        frames = [image(7), image(9)]
        for seq, f in enumerate(frames):
            reg.submit(s, PendingFrame(seq + 3, seq, f))
            wait_for(lambda n=seq: len(got) == n + 1)
            # when the result is out, its frame is the one kept
            if keep:
                assert s.last_frame is not None and s.last_frame[0] == seq + 3
                assert s.last_frame[1] is f
            else:
                assert s.last_frame is None
    finally:
        loop.stop()


def test_warm_up_runs_on_the_stage3_thread_before_the_first_frame_and_may_fail() -> None:
    """The worker warms Stage III (its compiled kernels) at start, on the Stage III thread;
    it is not ready until that is done, and the first frame's Stage III waits for it; a
    warm-up that fails costs nothing else."""
    events: list[tuple[str, str]] = []
    loops: list[InferenceLoop] = []
    for fails in (False, True):
        events.clear()
        reg = SessionRegistry(max_sessions=2, queue_len=4)
        s = new_session(reg)
        s.add_listener(lambda out: events.append(("result", threading.current_thread().name)))

        def warm(fails: bool = fails) -> None:
            time.sleep(0.5)  # the models (none here) load meanwhile
            assert not loops[-1].ready
            events.append(("warm", threading.current_thread().name))
            if fails:
                raise RuntimeError("no cache")

        loop = InferenceLoop(reg, lambda: RecordingEstimator(), max_batch=8, warm_up=warm)
        loops.append(loop)
        loop.start()
        try:
            reg.submit(s, PendingFrame(0, 1, image(1)))
            wait_for(lambda: len(events) == 2)
            assert loop.ready
        finally:
            loop.stop()
        assert [e for e, _ in events] == ["warm", "result"], events
        assert events[0][1] == events[1][1] and events[0][1].startswith("xnect-stage3")
