"""The sweep's tiles apart from the frames (``ScheduleOptions.apart``): which plans start a
look apart, the frame each look joins, and a person found by a tile apart joining exactly
``APART_FRAMES`` frames after the frame that found them when it waits."""

from __future__ import annotations

from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _support.scenes import h36m_people, paste
from xnect.pipeline.movenet import MoveNetPeople
from xnect.pipeline.schedule import (
    APART_FRAMES,
    Later,
    PersonStream,
    ProposalPlan,
    ScheduleOptions,
)


def _poses(regions: np.ndarray) -> Any:
    n = len(regions)
    return type("P", (), {"regions": regions, "__len__": lambda self: n})()


def _plans(options: ScheduleOptions, frames: int) -> list[ProposalPlan]:
    """The plans of a stream that follows one person and finds nobody new."""
    one = np.array([[10.0, 10.0, 50.0, 0.0]])
    stream = PersonStream(options)
    stream.next()
    stream.update(_poses(one))
    plans = []
    for _ in range(frames):
        plans.append(stream.next()[1])
        stream.update(_poses(one))
    return plans


def test_each_sweep_step_runs_its_tile_apart_and_joins_two_frames_later() -> None:
    options = ScheduleOptions(whole_every=3, sweep_frames=5, sweep_max_frames=0)
    plans = _plans(options, 12)
    steps = [i for i, p in enumerate(plans) if p.sweep_frames > 0]
    assert steps == list(range(12))  # the sweep steps on every frame, as without apart
    assert [i for i, p in enumerate(plans) if p.join] == [s + APART_FRAMES for s in steps[:-2]]
    for plan in plans:
        now, apart = plan.split()
        assert apart is not None and plan.later is not None
        assert now.sweep_frames == 0 and now.whole == plan.whole and now.glance == plan.glance
        assert not apart.whole and list(apart.tiles(4)) == list(plan.tiles(4))
        assert apart.later is None and not apart.join  # the look itself starts nothing
    # the plans of one stream share its looks; plans compare by their passes only
    assert len({id(p.later) for p in plans}) == 1
    glance = ProposalPlan(whole=True, glance=True, sweep=3, sweep_frames=0, later=Later())
    assert glance.split() == (glance, None)


def test_without_apart_the_frames_wait_for_their_tiles() -> None:
    options = ScheduleOptions(whole_every=3, sweep_frames=5, sweep_max_frames=0, apart=False)
    plans = _plans(options, 12)
    assert all(p.later is None and not p.join for p in plans)
    assert all(p.split() == (p, None) for p in plans)
    per_frame = PersonStream(ScheduleOptions(every_frame=True))
    assert per_frame.later is None and per_frame.next()[1].later is None


def test_looks_are_taken_in_order_and_a_failed_one_fails_its_frame() -> None:
    later = Later()
    assert later.take() is None
    found, failed = Future[MoveNetPeople](), Future[MoveNetPeople]()
    found.set_result(MoveNetPeople.empty())
    failed.set_exception(RuntimeError("the look failed"))
    later.start(found)
    later.start(failed)
    assert later.take() is found.result()
    with pytest.raises(RuntimeError, match="the look failed"):
        later.take()
    assert later.take() is None


def test_a_reset_stream_forgets_its_looks_apart() -> None:
    one = np.array([[10.0, 10.0, 50.0, 0.0]])
    stream = PersonStream(ScheduleOptions(sweep_frames=5))
    stream.next()
    stream.update(_poses(one))
    first = stream.next()[1]
    assert first.sweep_frames > 0 and first.later is stream.later
    stream.reset()
    assert stream.later is not first.later
    stream.next()
    stream.update(_poses(one))
    assert not any(stream.next()[1].join for _ in range(APART_FRAMES))


def _found_at(estimator: Any, shared_data: Path, apart: bool) -> tuple[int, np.ndarray]:
    """A still 1280×720 stream (motion off: only the sweep looks natively) follows one
    person 400 px tall; from frame 5 a person 80 px tall stands far from them, too small for
    the glance. The frame at which a second person is reported, and their 2D joints."""
    big, small = h36m_people(shared_data, 400)[0], h36m_people(shared_data, 80)[1]
    frame = np.full((720, 1280, 3), 90, np.uint8)
    paste(frame, big, 100, 150)
    with_small = frame.copy()
    paste(with_small, small, 1000, 500)
    stream = PersonStream(ScheduleOptions(motion=False, apart=apart))
    for i in range(120):
        prior, plan = stream.next()
        (poses,) = estimator.estimate([with_small if i >= 5 else frame], priors=[prior],
                                      plans=[plan])  # fmt: skip
        stream.update(poses)
        far = poses.joints_2d[:, 0, 0] > 900
        if far.any():
            return i, poses.joints_2d[far][0]
    raise AssertionError("the small person was never found")


def test_a_person_found_apart_joins_two_frames_after_the_tile(
    estimator: Any, shared_data: Path
) -> None:
    """The same sweep step finds the small person in both runs; apart, they join the stream
    ``APART_FRAMES`` frames later (always that many: the frame waits for the tile), at the
    same place."""
    waited, joints_waited = _found_at(estimator, shared_data, apart=False)
    joined, joints_joined = _found_at(estimator, shared_data, apart=True)
    print(f"found at frame {waited} (each frame waits), {joined} (apart)")
    assert waited > 5  # found by a sweep step, not by the first frame's every pass
    assert joined == waited + APART_FRAMES
    assert np.median(np.linalg.norm(joints_joined - joints_waited, axis=1)) < 4.0


def test_the_worker_setting_reaches_each_session_stream(monkeypatch: pytest.MonkeyPatch) -> None:
    from xnect.settings import Settings
    from xnect.wire import SessionOptions
    from xnect.worker.stage3 import person_stream

    assert person_stream(ScheduleOptions.from_settings(Settings()), SessionOptions()).later
    monkeypatch.setenv("XNECT_PROPOSAL_APART", "false")
    defaults = ScheduleOptions.from_settings(Settings())
    assert not defaults.apart
    assert person_stream(defaults, SessionOptions()).later is None
