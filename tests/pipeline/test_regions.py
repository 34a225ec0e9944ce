"""Person regions carried from one frame to the next (MediaPipe-style tracking regions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from xnect.pipeline.blazepose import Rois
from xnect.pipeline.perframe import EstimatorOptions, distinct_people, merge_regions
from xnect.pipeline.schedule import PersonStream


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


def test_distinct_people_drops_the_weaker_of_two_coinciding_regions() -> None:
    regions = np.array([[100, 100, 80, 0], [110, 95, 80, 0], [300, 100, 80, 0]], float)
    keep = distinct_people(regions, np.array([0.6, 0.9, np.nan]), same_person=0.35)
    assert keep.tolist() == [False, True, True]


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
        # no two people of a frame share a body
        c = poses.joints_2d[:, 0]
        d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(poses)) * 1e9
        assert np.all(d > 5.0)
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
    # following misses some small people between sweeps (measured 2.40 vs 2.92 alone)
    assert np.mean(streamed) >= 0.75 * np.mean(alone)
    assert looked < 20
    assert carried.count(0) == streamed.count(0) == 0
