"""Person regions carried from one frame to the next (MediaPipe-style tracking regions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from xnect.pipeline.blazepose import Rois
from xnect.pipeline.perframe import (
    EstimatorOptions,
    cut_by_frame,
    distinct_people,
    merge_regions,
    present,
)
from xnect.pipeline.schedule import PersonStream
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, REST_OFFSETS


def rois(rows: list[tuple[float, float, float, float]]) -> Rois:
    a = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return Rois(center=a[:, :2], size=a[:, 2], rotation=a[:, 3])


def test_merge_keeps_priors_and_adds_only_new_detections() -> None:
    detected = rois([(100, 100, 80, 0.0), (400, 120, 90, 0.1)])
    prior = np.array([[105, 98, 84, 0.05], [250, 300, 60, 0.0]])  # first = detection 0
    merged, scores = merge_regions(detected, np.array([0.9, 0.7]), prior, EstimatorOptions())
    np.testing.assert_allclose(merged.center, [[105, 98], [250, 300], [400, 120]])
    assert scores[0] == 0.9  # confirmed by the detection it covers
    assert np.isnan(scores[1])  # a prior region nobody detected this frame
    assert scores[2] == 0.7


def test_merge_without_priors_and_the_people_cap() -> None:
    detected = rois([(50.0 * i, 10, 40, 0) for i in range(6)])
    merged, scores = merge_regions(detected, np.linspace(1, 0.5, 6), None, EstimatorOptions())
    assert len(merged) == 6 and np.all(np.isfinite(scores))
    prior = np.array([[1000.0 + 100 * i, 500, 50, 0] for i in range(10)])
    merged, _ = merge_regions(detected, np.ones(6), prior, EstimatorOptions(max_people=12))
    assert len(merged) == 12
    empty, s = merge_regions(rois([]), np.zeros(0), np.zeros((0, 4)), EstimatorOptions())
    assert len(empty) == 0 and s.shape == (0,)


def _standing(x: float, y: float, height: float, arms: float = 0.0) -> np.ndarray:
    """(J, 2) px: a person of the given height whose pelvis is at (x, y); arms (px) move the
    elbows and wrists sideways (a different pose over the same hips)."""
    pos = np.zeros((NUM_JOINTS, 2))
    for j, parent in enumerate(PARENTS):  # the rest pose's 2D joints, y down
        step = np.array([REST_OFFSETS[j][0], -REST_OFFSETS[j][1]])
        pos[j] = (pos[parent] if parent >= 0 else 0.0) + step
    pos = pos / np.ptp(pos[:, 1]) * height + [x, y]
    for name in ("left_elbow", "left_wrist", "right_elbow", "right_wrist"):
        pos[JOINT_NAMES.index(name), 0] += arms * (1 if name.startswith("left") else -1)
    return pos


def test_distinct_people_drops_a_second_region_on_the_same_body_only() -> None:
    """Two regions that converged on one body give (nearly) the same landmarks: the weaker
    goes. A person partly behind another shares the hips' place but not the limbs: kept."""
    a = _standing(200, 300, 180)
    same = a + np.random.default_rng(0).normal(0, 2.0, a.shape)  # the same body, 2 px apart
    behind = _standing(230, 290, 150, arms=50)  # hips 32 px off, arms elsewhere
    far = _standing(600, 300, 180)
    conf = np.full((4, NUM_JOINTS), 0.9)
    joints = np.stack([a, same, behind, far])
    keep = distinct_people(joints, conf, np.array([0.6, 0.9, 0.5, np.nan]), same_pose=0.5)
    assert keep.tolist() == [False, True, True, True]
    assert distinct_people(joints[:1], conf[:1], np.array([0.5]), 0.5).tolist() == [True]


def test_a_followed_person_stays_through_a_dip_of_its_presence_flag() -> None:
    """Hysteresis: a new region needs BlazePose's flag ≥ min_pose_flag, a person followed
    from the previous frame stays while it is ≥ min_follow_flag."""
    opt = EstimatorOptions(min_pose_flag=0.5, min_follow_flag=0.3)
    flags = np.array([0.9, 0.4, 0.2, 0.9, 0.4, 0.2])
    followed = np.array([True, True, True, False, False, False])
    scores = np.array([np.nan, np.nan, np.nan, 0.6, 0.6, 0.6])
    inside = np.zeros(6, bool)
    assert present(flags, followed, scores, inside, opt).tolist() == [True, True, False, True,
                                                                      False, False]  # fmt: skip
    same = EstimatorOptions(min_pose_flag=0.5, min_follow_flag=0.5)
    assert present(flags, followed, scores, inside, same).tolist() == [True, False, False, True,
                                                                       False, False]  # fmt: skip
    with pytest.raises(ValueError, match="min_follow_flag"):
        EstimatorOptions(min_pose_flag=0.4, min_follow_flag=0.6)


def test_a_new_person_from_a_weak_proposal_needs_a_surer_flag() -> None:
    """A proposal inside the frame whose MoveNet score is below weak_score needs BlazePose's
    flag ≥ weak_pose_flag (a mocap camera on a wall: score 0.22, flag 0.74); followed people,
    stronger proposals and regions cut by the frame's edge (someone walking in) keep their
    thresholds."""
    opt = EstimatorOptions(min_pose_flag=0.5, min_follow_flag=0.3, weak_score=0.3,
                           weak_pose_flag=0.8)  # fmt: skip
    flags = np.array([0.74, 0.84, 0.74, 0.4, 0.74, 0.74])
    followed = np.array([False, False, False, True, True, False])
    scores = np.array([0.22, 0.22, 0.35, np.nan, 0.22, 0.22])
    boxes = np.array([(75, 75, 125, 125)] * 5 + [(-15, 75, 35, 125)], float)
    cut = cut_by_frame(boxes, (480, 640, 3))
    assert cut.tolist() == [False] * 5 + [True]
    assert present(flags, followed, scores, cut, opt).tolist() == [False, True, True, True, True,
                                                                   True]  # fmt: skip
    assert cut_by_frame(np.array([(595, 75, 645, 125), (285, 455, 315, 485)], float),
                        (480, 640)).all()  # fmt: skip
    with pytest.raises(ValueError, match="weak_pose_flag"):
        EstimatorOptions(min_pose_flag=0.5, weak_pose_flag=0.4)


def test_the_one_person_clip_has_one_person_in_every_frame(
    estimator: Any, shared_data: Path
) -> None:
    """The MediaPipe benchmark's clip (a real person, the camera panning and zooming) as a
    tracked stream: nobody else in any frame. A red mocap camera on the wall came in as a
    weak proposal (MoveNet 0.21-0.23) that BlazePose flagged at 0.74-0.78: a second person in
    26 of 300 frames until weak proposals needed a surer flag."""
    from xnect_bench.runtime import panned_person_frames

    stream = PersonStream()
    counts = [len(stream.estimate(estimator, f).scores)
              for f in panned_person_frames(shared_data)]  # fmt: skip
    assert min(counts) == 1 and max(counts) == 1, f"{sum(c != 1 for c in counts)} frames"


def test_regions_keep_people_found_across_a_real_video(estimator: Any, vtest_avi: Path) -> None:
    """vtest.avi: small walking people. Every proposal pass alone on each frame, the same with
    the previous frame's regions, and the tracked-stream schedule (proposals only now and
    then, people followed from their regions) find most of the same people."""
    cap = cv2.VideoCapture(str(vtest_avi))
    frames = [cap.read()[1] for _ in range(40)]
    cap.release()
    alone = [len(estimator.estimate([f])[0]) for f in frames]
    carried, regions = [], None
    for f in frames:
        (poses,) = estimator.estimate([f], priors=[regions])
        regions = poses.regions
        assert regions is not None and regions.shape == (len(poses), 4)
        carried.append(len(poses))
        # no body twice in a frame (two people may overlap, one behind the other: their
        # joints do not coincide)
        j = poses.joints_2d
        apart = np.median(np.linalg.norm(j[:, None] - j[None], axis=-1), axis=-1)  # (P, P) px
        height = np.ptp(j[..., 1], axis=1)
        apart += np.eye(len(poses)) * 1e9
        assert np.all(apart > 0.05 * np.maximum(height[:, None], height[None]))
    stream, streamed, looked = PersonStream(), [], 0
    for f in frames:
        prior, plan = stream.next()
        looked += plan.whole
        (poses,) = estimator.estimate([f], priors=[prior], plans=[plan])
        stream.update(poses)
        streamed.append(len(poses))
    print(
        f"people per frame: {np.mean(alone):.2f} alone, {np.mean(carried):.2f} with regions, "
        f"{np.mean(streamed):.2f} followed (whole-frame proposals on {looked} of 40 frames); "
        f"frames with nobody: {alone.count(0)}, {carried.count(0)}, {streamed.count(0)}"
    )
    assert np.mean(alone) >= 2.5  # MoveNet on the whole frame alone found 1.3
    assert np.mean(carried) >= np.mean(alone)
    # following misses some small people between sweeps (measured 2.55 vs 3.55 alone)
    assert np.mean(streamed) >= 0.65 * np.mean(alone)
    assert looked < 20
    assert carried.count(0) == streamed.count(0) == 0
