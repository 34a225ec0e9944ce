"""The proposal stage: tiles, merging across passes, the per-stream schedule, crowd recall and
a person who walks into a tracked video."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from _support.scenes import h36m_people, paste
from xnect.evaluation import match_greedy, oks
from xnect.pipeline.movenet import MoveNetPeople
from xnect.pipeline.proposals import ProposalOptions, covered, merge_people, tile_grid
from xnect.pipeline.schedule import FULL, PersonStream, ProposalPlan, ScheduleOptions
from xnect.skeleton import COCO_INDEX

CROWD_SCENE = Path(__file__).resolve().parents[2] / ".." / "shared" / "tools" / "crowd_scene.py"


@pytest.mark.parametrize(
    ("size", "count"), [((1280, 720), 28), ((640, 480), 9), ((320, 240), 0), ((200, 900), 5)]
)
def test_tile_grid_covers_the_frame_with_overlap(size: tuple[int, int], count: int) -> None:
    w, h = size
    opts = ProposalOptions()
    grid = tile_grid(w, h, opts)
    assert grid.shape == (count, 4)
    if count:
        assert grid[:, 0].min() == 0 and grid[:, 1].min() == 0
        assert grid[:, 2].max() == w and grid[:, 3].max() == h
        assert np.all(grid[:, 2] - grid[:, 0] <= opts.tile)
        xs = np.unique(grid[:, 0])
        if len(xs) > 1:  # neighbours share at least the overlap
            assert np.all(np.diff(xs) <= opts.tile * (1 - opts.overlap) + 1)


def _people(boxes: list[tuple[float, float, float, float]], seen: list[int]) -> MoveNetPeople:
    p = len(boxes)
    kp = np.zeros((p, 17, 2), np.float32)
    sc = np.zeros((p, 17), np.float32)
    for i, ((x0, y0, x1, y1), n) in enumerate(zip(boxes, seen, strict=True)):
        t = np.linspace(0, 1, 17)
        kp[i] = np.stack([x0 + (x1 - x0) * t, y0 + (y1 - y0) * t], -1)
        sc[i, :n] = 0.9
        sc[i, 0], sc[i, 16] = 0.9, 0.9  # the box corners are seen
    return MoveNetPeople(kp, sc, np.array(boxes, np.float32), np.full(p, 0.5, np.float32))


def test_merge_keeps_the_more_complete_of_two_views_of_one_person() -> None:
    tile = _people([(100, 100, 140, 160)], [6])  # cut by a tile border: part of the body
    whole = _people([(100, 100, 140, 220), (400, 100, 440, 220)], [17, 17])
    merged = merge_people([tile, whole], same=0.5)
    assert len(merged) == 2
    np.testing.assert_allclose(merged.boxes[:, 3], [220, 220])
    assert len(merge_people([], 0.5)) == 0


def test_covered_tiles() -> None:
    tiles = np.array([[0, 0, 256, 256], [192, 0, 448, 256]])
    regions = np.array([[128.0, 128.0, 300.0, 0.0]])
    assert covered(tiles, regions).tolist() == [True, False]


def test_schedule_rule() -> None:
    """First frame: every pass; then whole frame every 3 frames (every frame while nobody is
    followed, and after someone was lost); tiles as a sweep; per-frame use: everything."""
    stream = PersonStream(ScheduleOptions(whole_every=3, sweep_frames=5, sweep_max_frames=0))
    one = np.array([[10.0, 10.0, 50.0, 0.0]])

    def poses(n: int) -> Any:
        return type("P", (), {"regions": np.repeat(one, n, 0), "__len__": lambda self: n})()

    prior, plan = stream.next()
    assert prior is None and plan == FULL
    stream.update(poses(1))
    plans = []
    for _ in range(6):
        prior, plan = stream.next()
        assert prior is not None and len(prior) == 1
        plans.append(plan)
        stream.update(poses(1))
    assert [p.whole for p in plans] == [False, False, True, False, False, True]
    assert [p.glance for p in plans] == [False, False, True, False, False, True]
    assert [list(p.tiles(4)) for p in plans] == [[1], [2], [3], [], [0], [1]]
    assert [list(p.tiles(8)) for p in plans] == [[1], [2], [3], [4], [5], [6]]  # ≤ 1 a frame
    stream.update(poses(0))  # the followed person was lost
    plan = stream.next()[1]
    assert plan.whole and not plan.glance  # look again at once, at full size
    stream.update(poses(0))
    plan = stream.next()[1]
    assert plan.whole and not plan.glance  # nobody followed: every frame
    per_frame = PersonStream(ScheduleOptions(every_frame=True), follow=False)
    for _ in range(3):
        prior, plan = per_frame.next()
        assert prior is None and plan.whole and list(plan.tiles(4)) == [0, 1, 2, 3]
        per_frame.update(poses(1))
    assert list(ProposalPlan(whole=False, sweep=3, sweep_frames=0).tiles(9)) == []
    followed = PersonStream(ScheduleOptions(every_frame=True))
    followed.next()
    followed.update(poses(1))
    prior, plan = followed.next()
    assert prior is not None and plan == FULL


def test_the_sweep_backs_off_where_it_finds_nobody_new() -> None:
    """One person followed and nobody new: after each sweep's worth of steps (5) the steps
    run half as often, down to one sweep per 20 frames; a newcomer brings them back to every
    frame; the steps keep their order, so every tile is still visited."""
    stream = PersonStream(ScheduleOptions(whole_every=3, sweep_frames=5, sweep_max_frames=20))
    one = np.array([[10.0, 10.0, 50.0, 0.0]])
    two = np.array([[10.0, 10.0, 50.0, 0.0], [300.0, 200.0, 40.0, 0.0]])

    def poses(regions: np.ndarray) -> Any:
        n = len(regions)
        return type("P", (), {"regions": regions, "__len__": lambda self: n})()

    stream.next()
    stream.update(poses(one))
    swept, tiles = [], []
    for _ in range(40):
        plan = stream.next()[1]
        swept.append(plan.sweep_frames > 0)
        tiles += list(plan.tiles(7))
        stream.update(poses(one))
    frames = [i for i, s in enumerate(swept) if s]
    gaps = np.diff(frames)
    assert gaps[:3].tolist() == [1, 1, 1] and set(gaps[5:9]) == {2} and set(gaps[-3:]) == {4}
    assert stream.sweep_period == 20
    assert tiles == [(1 + k) % 7 for k in range(len(tiles))]  # in turn: no tile skipped
    stream.next()
    stream.update(poses(two))  # someone new: sweep on every frame again
    assert stream.sweep_period == 5
    assert all(stream.next()[1].sweep_frames > 0 for _ in range(3))


def _recall(estimator: Any, folder: Path) -> tuple[int, int, int]:
    ann = json.loads((folder / "annotations.json").read_text())
    matched = wanted = false = 0
    for image in ann["images"]:
        frame = cv2.imread(str(folder / image["file_name"]))
        (poses,) = estimator.estimate([frame])
        rows = [a for a in ann["annotations"] if a["image_id"] == image["id"]]
        gt = np.array([a["keypoints"] for a in rows], float).reshape(-1, 17, 3)
        areas = np.array([a["area"] for a in rows], float)
        m = match_greedy(oks(poses.joints_2d[:, COCO_INDEX], gt, areas), 0.5)
        matched += len(m.pairs)
        wanted += len(gt)
        false += len(poses) - len(m.pairs)
    return matched, wanted, false


@pytest.mark.parametrize(
    ("people", "height", "recall"), [(12, 90, 0.9), (12, 60, 0.75), (24, 120, 0.9)]
)
def test_crowds_of_small_people_are_found(
    estimator: Any, tmp_path: Path, people: int, height: int, recall: float
) -> None:
    """crowd_scene.py scenes (real people pasted at a given height) at 1280×720, 2 scenes."""
    subprocess.run(
        [sys.executable, str(CROWD_SCENE), str(tmp_path), "--people", str(people), "--height",
         str(height), "--size", "1280x720", "--scenes", "2"],
        check=True, capture_output=True,
    )  # fmt: skip
    matched, wanted, false = _recall(estimator, tmp_path)
    print(f"{people} people {height} px: {matched}/{wanted} at OKS>=0.5, {false} false")
    assert matched / wanted >= recall
    assert false <= 2  # at most 1 false person per scene


@pytest.mark.parametrize("motion", [False, True], ids=["schedule", "motion"])
def test_a_person_who_walks_in_is_found_within_3_frames(
    estimator: Any, shared_data: Path, motion: bool
) -> None:
    """A tracked 640×480 stream follows one person; a second walks in from the left at 10 px
    per frame (30 fps: 0.3 m/s at this scale). Once fully inside the frame it is found within
    3 frames, although the whole-frame proposal runs only every 3rd frame; with the motion
    rule (the stream sees the frames) as without it."""
    stay, walker = h36m_people(shared_data, 300)
    stream = PersonStream(ScheduleOptions(motion=motion))
    entered = found = None
    for i in range(60):
        frame = np.full((480, 640, 3), 90, np.uint8)
        paste(frame, stay, 400, 100)
        x = -walker.shape[1] + 10 * i
        paste(frame, walker, x, 120)
        prior, plan = stream.next(frame if motion else None)
        (poses,) = estimator.estimate([frame], priors=[prior], plans=[plan])
        stream.update(poses)
        if entered is None and x >= 0:
            entered = i
        near = np.abs(poses.joints_2d[:, 0, 0] - (x + walker.shape[1] / 2)) < 60
        if entered is not None and found is None and bool(near.any()) and len(poses) >= 2:
            found = i
            break
    assert entered is not None, "the walker never got inside the frame"
    assert found is not None, "the walker was never found"
    print(f"inside the frame at frame {entered}, found at frame {found}")
    assert found - entered < 3


def _late_walker(
    estimator: Any, shared_data: Path, stream: PersonStream, stay_x: Callable[[int], int]
) -> tuple[int, int]:
    """A 640×480 stream follows one person (300 px tall, at ``stay_x(frame)``) for 90
    frames; then a person 110 px tall, too small for the glance, walks in from the left at
    4 px a frame. (frame it is wholly inside, frame it is found)."""
    stay = h36m_people(shared_data, 300)[0]
    walker = h36m_people(shared_data, 110)[1]
    entered = found = None
    for i in range(200):
        frame = np.full((480, 640, 3), 90, np.uint8)
        paste(frame, stay, stay_x(i), 100)
        x = -walker.shape[1] + 4 * max(i - 90, 0)
        paste(frame, walker, x, 300)
        prior, plan = stream.next(frame)
        (poses,) = estimator.estimate([frame], priors=[prior], plans=[plan])
        stream.update(poses)
        if entered is None and x >= 0:
            entered = i
        near = np.abs(poses.joints_2d[:, 0, 0] - (x + walker.shape[1] / 2)) < 40
        if entered is not None and bool(near.any()):
            found = i
            break
    assert entered is not None, "the walker never got inside the frame"
    assert found is not None, "the walker was never found"
    print(f"inside the frame at frame {entered}, found at frame {found}")
    return entered, found


def test_a_small_person_who_walks_in_late_is_found_where_it_moves(
    estimator: Any, shared_data: Path
) -> None:
    """With the motion rule (``quiet_frames`` 30): a still stream has followed one person
    for 90 frames (the sweep has backed off) when a small person walks in. The motion
    outside the followed person gets a native-scale tile: it is found within
    ``MOTION_REST`` frames of being wholly inside."""
    from xnect.pipeline.schedule import MOTION_REST

    stream = PersonStream(ScheduleOptions(quiet_frames=30))
    entered, found = _late_walker(estimator, shared_data, stream, lambda i: 400)
    assert found - entered <= MOTION_REST


def test_a_small_person_who_walks_in_beside_a_walking_one_is_found_where_it_moves(
    estimator: Any, shared_data: Path
) -> None:
    """The same, with the followed person walking (no still stream: the glance and the
    sweep run on their schedule): the newcomer's motion takes the sweep's next step, and it
    is found within ``MOTION_REST`` frames of being wholly inside."""
    from xnect.pipeline.schedule import MOTION_REST

    def to_and_fro(i: int) -> int:
        return 300 + round(60 * np.sin(i / 15))

    entered, found = _late_walker(
        estimator, shared_data, PersonStream(ScheduleOptions()), to_and_fro
    )
    assert found - entered <= MOTION_REST


def test_a_lost_person_is_looked_for_where_it_was() -> None:
    """The followed region that no kept person continues becomes the next plan's focus, and
    the tiles overlapping it run besides the sweep's one."""
    from xnect.pipeline.schedule import lost_regions

    prior = np.array([[100.0, 100.0, 80.0, 0.0], [600.0, 300.0, 80.0, 0.0]])
    kept = np.array([[110.0, 95.0, 82.0, 0.0]])
    np.testing.assert_allclose(lost_regions(prior, kept), prior[1:])
    assert len(lost_regions(prior, prior)) == 0 and len(lost_regions(None, kept)) == 0

    stream = PersonStream(ScheduleOptions(whole_every=3, sweep_frames=30))
    stream.next()
    stream.update(type("P", (), {"regions": prior, "__len__": lambda self: 2})())
    stream.next()
    stream.update(type("P", (), {"regions": kept, "__len__": lambda self: 1})())
    _, plan = stream.next()
    assert plan.whole and not plan.glance and plan.focus == ((600.0, 300.0, 80.0),)
    grid = tile_grid(1280, 720, ProposalOptions())
    from xnect.pipeline.proposals import overlapping

    near = overlapping(grid, np.array(plan.focus))
    assert near.any() and not near.all()
    hit = grid[near]
    assert np.all((hit[:, 0] < 640) & (hit[:, 2] > 560) & (hit[:, 1] < 340) & (hit[:, 3] > 260))


def test_passes_in_lanes_propose_what_one_pass_after_another_does(
    estimator: Any, tmp_path: Path
) -> None:
    """A frame's proposal passes run two at a time (the default estimator's CPU lanes) give
    the same people, in the same order, as the passes one after another."""
    from xnect.pipeline.proposals import PersonProposer

    subprocess.run(
        [sys.executable, str(CROWD_SCENE), str(tmp_path), "--people", "12", "--height", "90",
         "--size", "1280x720", "--scenes", "1"],
        check=True, capture_output=True,
    )  # fmt: skip
    (image,) = sorted(tmp_path.glob("*.jpg")) or sorted(tmp_path.glob("*.png"))
    frame = cv2.imread(str(image))
    detector, options = estimator.proposer.detector, estimator.proposer.options
    laned, serial = PersonProposer(detector, options, lanes=2), PersonProposer(detector, options)
    a, b = laned.propose(frame, FULL), serial.propose(frame, FULL)
    assert len(a) >= 10
    for field in ("keypoints", "scores", "boxes", "person_scores"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
