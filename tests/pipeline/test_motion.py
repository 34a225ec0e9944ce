"""Motion outside the followed people (``pipeline.motion``) and the schedule's rules on it: a
moving place outside everyone followed takes the sweep's next step (a native-scale tile
there), and a still stream looks for newcomers only now and then."""

from __future__ import annotations

from typing import Any

import numpy as np
from xnect.pipeline import motion
from xnect.pipeline.proposals import ProposalOptions, best_tiles, tile_grid
from xnect.pipeline.schedule import (
    FULL,
    MOTION_REST,
    REST_STEPS,
    STARVED_STEPS,
    STILL_FRAMES,
    PersonStream,
    ScheduleOptions,
    stayed,
)


def _frame(blobs: list[tuple[int, int, int]], size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """A grey BGR frame with white squares (x, y, side px)."""
    w, h = size
    frame = np.full((h, w, 3), 90, np.uint8)
    for x, y, side in blobs:
        frame[y : y + side, x : x + side] = 250
    return frame


def test_a_thumbnail_is_grey_with_a_long_side_of_160() -> None:
    assert motion.thumbnail(_frame([], (1280, 720))).shape == (90, 160)
    assert motion.thumbnail(_frame([], (640, 480))).shape == (120, 160)
    assert motion.thumbnail(_frame([], (120, 80))).shape == (80, 120)  # small frames keep size
    assert motion.thumbnail(_frame([])).dtype == np.uint8


def test_motion_inside_a_followed_region_is_explained() -> None:
    size = (640, 480)
    before = motion.thumbnail(_frame([(100, 100, 40)]))
    after = motion.thumbnail(_frame([(120, 100, 40)]))
    assert motion.unexplained_motion(before, after, None, size).sum() > 0
    region = np.array([[130.0, 120.0, 80.0, 0.0]])  # the square moved inside this region
    assert motion.unexplained_motion(before, after, region, size).sum() == 0
    elsewhere = np.array([[500.0, 300.0, 80.0, 0.0]])
    assert motion.unexplained_motion(before, after, elsewhere, size).sum() > 0
    assert motion.unexplained_motion(before, after[:-1], None, size).sum() == 0  # a new size
    # noise below the level is no motion
    noisy = np.clip(before.astype(int) + 5, 0, 255).astype(np.uint8)
    assert motion.unexplained_motion(before, noisy, None, size).sum() == 0


def test_moving_places_are_blobs_in_frame_pixels_largest_first() -> None:
    size = (640, 480)
    before = motion.thumbnail(_frame([]))
    after = motion.thumbnail(_frame([(400, 200, 40), (100, 60, 80), (600, 400, 4)]))
    mask = motion.unexplained_motion(before, after, None, size)
    places = motion.moving_places(motion.blobs(mask), mask.shape, size)
    assert places.shape == (2, 3)  # the 4 px square is a thumbnail pixel: too small
    np.testing.assert_allclose(places[0], [140.0, 100.0, 80.0], atol=4.0)
    np.testing.assert_allclose(places[1], [420.0, 220.0, 40.0], atol=4.0)
    nothing = motion.blobs(np.zeros((120, 160), bool))
    assert nothing.shape == (0, 5)
    assert motion.moving_places(nothing, (120, 160), size).shape == (0, 3)


def test_the_best_tile_holds_most_of_a_place() -> None:
    grid = tile_grid(1280, 720, ProposalOptions())
    places = np.array([[128.0, 128.0, 60.0], [1200.0, 650.0, 40.0]])
    best = best_tiles(grid, places)
    for (cx, cy, side), t in zip(places, best, strict=True):
        x0, y0, x1, y1 = grid[t]
        assert x0 <= cx - side / 2 and cx + side / 2 <= x1
        assert y0 <= cy - side / 2 and cy + side / 2 <= y1


def _poses(regions: np.ndarray) -> Any:
    return type("P", (), {"regions": regions, "__len__": lambda self: len(regions)})()


FOLLOWED = np.array([[320.0, 240.0, 200.0, 0.0]])


def _settled(options: ScheduleOptions, frame: np.ndarray) -> PersonStream:
    """A stream that has followed ``FOLLOWED`` standing still over ``frame`` for
    ``STILL_FRAMES`` + 1 frames (long enough to know they stay put)."""
    stream = PersonStream(options)
    for _ in range(STILL_FRAMES + 1):
        stream.next(frame)
        stream.update(_poses(FOLLOWED))
    return stream


def test_people_stay_put_when_each_stands_where_one_stood_frames_before() -> None:
    now = np.array([[100.0, 100.0, 80.0, 0.0], [500.0, 300.0, 100.0, 0.0]])
    jitter = now + np.array([1.5, -1.0, 0.0, 0.0])  # 2 px: within 0.05 of an 80 px side
    history = [jitter] * STILL_FRAMES
    assert stayed(now, history)
    assert not stayed(now, history[:-1])  # not followed for long enough to tell
    walked = [now + np.array([8.0 * (k + 1), 0.0, 0.0, 0.0]) for k in range(STILL_FRAMES)]
    assert not stayed(now, walked)  # 8 px a frame: 40 px over 5 frames
    newcomer = np.concatenate([now, [[300.0, 50.0, 60.0, 0.0]]])
    assert not stayed(newcomer, history)  # someone who was not there
    assert not stayed(None, history)


def test_a_still_stream_looks_once_per_quiet_frames() -> None:
    """The same frame again and again, its one person followed: once the stream knows that
    person stays put (``STILL_FRAMES`` frames), the glance and the sweep run once per
    ``quiet_frames`` frames; without frames (or with ``quiet_frames`` 0) on their
    schedule."""
    frame = _frame([(300, 200, 60)])

    def looks(stream: PersonStream, give_frame: bool) -> list[int]:
        out = []
        for i in range(90):
            _, plan = stream.next(frame if give_frame else None)
            if i > 0 and plan.looks:
                out.append(i)
            stream.update(_poses(FOLLOWED))
        return out

    options = ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=30)
    settle = list(range(1, STILL_FRAMES + 1))  # on the schedule: the sweep's steps, a glance
    assert looks(PersonStream(options), True) == [*settle, STILL_FRAMES + 30, STILL_FRAMES + 60]
    every = looks(PersonStream(options), False)
    assert [i for i in every if i % 3 == 0] == list(range(3, 90, 3))
    off = ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=0)
    assert looks(PersonStream(off), True) == every
    unused = ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=30, motion=False)
    assert looks(PersonStream(unused), True) == every


def test_a_moving_place_outside_the_followed_takes_the_sweeps_step_then_rests() -> None:
    """Something moves outside the followed person: that frame's sweep step looks there
    instead of at its own next tile, and the sweep goes on from that tile at its next step;
    the glance runs on its frames; the place rests ``MOTION_REST`` frames before another
    look; motion inside the followed region is no reason to look."""
    stream = _settled(ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=30), _frame([]))
    start = stream.frame
    plans = []
    for i in range(1, 25):
        x = 20 + 2 * i  # a small square walking in on the left, outside the followed region
        _, plan = stream.next(_frame([(x, 40, 30)]))
        plans.append(plan)
        stream.update(_poses(FOLLOWED))
    looked = [i for i, p in enumerate(plans, start=1) if p.moved]
    assert looked[:2] == [1, 1 + MOTION_REST] and np.all(np.diff(looked) >= MOTION_REST)
    assert all(p.sweep_frames == 0 and p.looks for p in plans if p.moved)  # instead of a tile
    tiles = [p.sweep for p in plans if p.sweep_frames > 0]
    assert plans[1].sweep == plans[0].sweep and tiles == list(
        range(tiles[0], tiles[0] + len(tiles))
    )
    ((cx, cy, side),) = plans[0].moved
    assert 20 <= cx <= 90 and 30 <= cy <= 80 and side < 60
    glances = [start + i for i, p in enumerate(plans, start=0) if p.whole]
    assert glances == [i for i in range(start, start + 24) if i % 3 == 0]

    inside = _settled(ScheduleOptions(quiet_frames=30), _frame([]))
    for i in range(1, 20):  # the followed person moves inside their region
        _, plan = inside.next(_frame([(280 + 2 * (i % 4), 200, 60)]))
        assert not plan.moved and not plan.looks
        inside.update(_poses(FOLLOWED))


def _flickering(squares: list[tuple[int, int, int]], frames: int = 600) -> tuple[Any, list[Any]]:
    """A stream beside ``FOLLOWED`` standing still while the squares flicker (on every
    other frame) for ``frames`` frames; the stream and the plans of its sweep steps."""
    stream = _settled(ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=30), _frame([]))
    steps = []
    for i in range(frames):
        _, plan = stream.next(_frame(squares if i % 2 else []))
        if plan.sweep_frames > 0 or plan.moved:
            steps.append(plan)
        stream.update(_poses(FOLLOWED))
    return stream, steps


def _longest_without_the_sweep(steps: list[Any]) -> int:
    run, longest = 0, 0
    for p in steps:
        run = 0 if p.sweep_frames > 0 else run + 1
        longest = max(longest, run)
    return longest


def test_something_that_keeps_moving_where_nobody_is_does_not_stop_the_sweep() -> None:
    """A flickering corner (a screen) beside a followed person who stands still, for 600
    frames: nobody new appears, so the sweep backs off, and the corner wants every step.
    Once the steps are further apart than ``MOTION_REST``, a place rests ``REST_STEPS``
    steps, so the sweep's own tiles take the others (in order). Two screens could take
    turns: places take at most ``STARVED_STEPS`` steps in a row, and the next one runs the
    sweep's own tile beside them."""
    stream, steps = _flickering([(20, 20, 40)])
    late = steps[len(steps) // 2 :]
    assert sum(p.sweep_frames > 0 for p in late) >= len(late) // 2
    assert stream.backoff * 2 > MOTION_REST  # backed off: steps further apart than a rest
    assert sum(bool(p.moved) for p in late) >= len(late) // REST_STEPS - 1  # still looked at
    tiles = [p.sweep for p in steps if p.sweep_frames > 0]
    assert tiles == list(range(tiles[0], tiles[0] + len(tiles)))

    stream, steps = _flickering([(20, 20, 40), (20, 400, 40)])  # far apart: two places
    assert _longest_without_the_sweep(steps) == STARVED_STEPS
    assert stream.backoff * 2 > MOTION_REST
    assert any(p.sweep_frames > 0 and p.moved for p in steps)  # both in one step
    late = steps[len(steps) // 2 :]
    assert sum(p.sweep_frames > 0 for p in late) >= len(late) // (STARVED_STEPS + 1)


def test_while_the_followed_people_walk_the_looks_stay_on_schedule() -> None:
    """Followed people who walk are no still stream: the glance and the sweep's steps run on
    their schedule, as without frames. Their own motion is no reason to look; a newcomer
    walking in beside them takes sweep steps (which keep the sweep from backing off)."""
    options = ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=30)

    def plans(give_frames: bool, newcomer: bool) -> list[Any]:
        stream, out = PersonStream(options), []
        for i in range(40):
            walker = FOLLOWED + np.array([6.0 * i, 0.0, 0.0, 0.0])  # 6 px a frame
            squares = [(int(walker[0, 0]) - 30, 200, 60)] + [(20 + 3 * i, 40, 30)] * newcomer
            out.append(stream.next(_frame(squares) if give_frames else None)[1])
            stream.update(_poses(walker))
        return out

    without = plans(False, True)
    assert plans(True, False) == without  # nothing moves outside the walker
    with_newcomer = plans(True, True)
    assert [p.whole for p in with_newcomer] == [p.whole for p in without]
    steps = [p.sweep for p in with_newcomer if p.sweep_frames > 0]  # the sweep waits for them
    assert steps == list(range(steps[0], steps[0] + len(steps)))
    assert sum(p.sweep_frames > 0 or bool(p.moved) for p in with_newcomer) >= sum(
        p.sweep_frames > 0 for p in without
    )
    looked = [p.moved[0] for p in with_newcomer if p.moved]
    assert len(looked) >= 3 and all(cx < 150 and cy < 90 for cx, cy, _ in looked)


def test_a_lost_person_is_looked_for_in_a_still_stream() -> None:
    """Losing someone is always a reason to look, motion or not."""
    stream = PersonStream(ScheduleOptions(quiet_frames=30))
    frame = _frame([])
    assert stream.next(frame)[1] == FULL
    two = np.array([[100.0, 100.0, 80.0, 0.0], [500.0, 300.0, 80.0, 0.0]])
    stream.update(_poses(two))
    stream.next(frame)
    stream.update(_poses(two[:1]))
    _, plan = stream.next(frame)
    assert plan.whole and not plan.glance and plan.focus == ((500.0, 300.0, 80.0),)


def test_the_worker_setting_reaches_each_session_stream(monkeypatch) -> None:
    from xnect.settings import Settings
    from xnect.wire import SessionOptions
    from xnect.worker.stage3 import person_stream

    monkeypatch.setenv("XNECT_PROPOSAL_QUIET_FRAMES", "7")
    defaults = ScheduleOptions.from_settings(Settings())
    assert defaults.quiet_frames == 7
    assert person_stream(defaults, SessionOptions()).options.quiet_frames == 7
    frame = _frame([])

    def plans(stream: PersonStream) -> list[Any]:
        out = []
        for _ in range(STILL_FRAMES + 8):
            out.append(stream.next(frame)[1])
            stream.update(_poses(FOLLOWED))
        return out[1:]

    quiet = plans(person_stream(defaults, SessionOptions()))[STILL_FRAMES : STILL_FRAMES + 6]
    assert not any(p.looks for p in quiet)
    monkeypatch.delenv("XNECT_PROPOSAL_QUIET_FRAMES")  # the default: 30
    assert (
        ScheduleOptions.from_settings(Settings()).quiet_frames
        == 30
        == ScheduleOptions().quiet_frames
    )
    monkeypatch.setenv("XNECT_PROPOSAL_QUIET_FRAMES", "0")  # off
    stream = person_stream(ScheduleOptions.from_settings(Settings()), SessionOptions())
    on_schedule = plans(stream)  # the sweep's steps on every frame, the glance every 3rd
    assert all(p.sweep_frames > 0 for p in on_schedule) and on_schedule[2].whole
    assert ScheduleOptions().motion and ScheduleOptions.from_settings(Settings()).motion
    monkeypatch.setenv("XNECT_PROPOSAL_MOTION", "false")
    assert not person_stream(
        ScheduleOptions.from_settings(Settings()), SessionOptions()
    ).options.motion


def test_motion_all_over_the_frame_is_the_camera_moving() -> None:
    """A camera that pans moves everything: the rule waits (the schedule runs as without
    frames); one mover in a still frame is no camera motion."""
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (480, 700, 3), dtype=np.uint8)
    size = (640, 480)
    before, after = (
        motion.thumbnail(np.ascontiguousarray(texture[:, x : x + 640])) for x in (0, 12)
    )
    mask = motion.unexplained_motion(before, after, None, size)
    assert motion.camera_moved(mask, motion.blobs(mask))
    still = motion.thumbnail(_frame([(100, 100, 40)])), motion.thumbnail(_frame([(130, 100, 40)]))
    mask = motion.unexplained_motion(*still, None, size)
    assert not motion.camera_moved(mask, motion.blobs(mask))

    stream = PersonStream(ScheduleOptions(whole_every=3, sweep_frames=15, quiet_frames=30))
    plans = []
    for i in range(9):
        shifted = np.ascontiguousarray(texture[:, 6 * i : 6 * i + 640])
        plans.append(stream.next(shifted)[1])
        stream.update(_poses(FOLLOWED))
    assert all(not p.moved for p in plans)
    assert all(p.sweep_frames > 0 for p in plans[1:]) and plans[3].whole and plans[6].whole
