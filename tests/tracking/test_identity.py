"""Identity tracking on synthetic FramePoses with synthetic images of coloured torsos:
people crossing, a person hidden behind an occluder, two independent trackers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _synth import Observed, frame_poses, observe, person_lengths, render, walking_theta
from xnect.pipeline.types import FramePoses
from xnect.tracking.camera import Camera
from xnect.tracking.identity import (
    appearance_distance,
    appearance_histograms,
    assign,
    covered_share,
    pose_distances,
    torso_boxes,
)
from xnect.tracking.tracker import Tracker, TrackerOptions

W, H = 1280, 720
CAM = Camera.from_fov(W, H)
RED, BLUE, GREEN = (30, 30, 220), (220, 60, 30), (40, 200, 40)
DT_US = 33_333


def _crossing(frames: int, seed: int = 0) -> Observed:
    """Two people of the same size in the same pose walking toward each other at the same
    depth, crossing mid-sequence: at the crossing their 2D and 3D poses are the same, so only
    appearance tells them apart."""
    thetas = [
        walking_theta(frames, start=(-1.2, 0.3, 4.5), velocity=(0.8, 0, 0)),
        walking_theta(frames, start=(1.2, 0.3, 4.5), velocity=(-0.8, 0, 0)),
    ]
    lengths = person_lengths(1.0, 1)
    return observe(thetas, [lengths, lengths], CAM, seed=seed)


def test_histograms_and_distances() -> None:
    obs = _crossing(2)
    img = render(W, H, list(obs.joints_2d[0]), [RED, BLUE])
    fp = frame_poses(obs, 0, [0, 1], W, H)
    boxes = torso_boxes(fp.joints_2d, fp.confidence, fp.boxes, W, H)
    hist = appearance_histograms(img, boxes)
    assert hist.shape == (2, 30, 30)
    np.testing.assert_allclose(hist.reshape(2, -1).sum(axis=1), 1.0, rtol=1e-5)
    d = appearance_distance(hist, hist)
    assert d[0, 0] < 0.05 and d[1, 1] < 0.05 and d[0, 1] > 0.5
    empty = appearance_distance(np.zeros((1, 30, 30)), hist)
    np.testing.assert_array_equal(empty, 1.0)
    d2, d3 = pose_distances(fp.joints_2d, fp.confidence, fp.joints_2d, fp.confidence,
                            np.array([100.0, 100.0]), fp.joints_3d, fp.joints_3d)  # fmt: skip
    assert d2[0, 0] == 0.0 and d2[0, 1] > 1.0
    assert d3[0, 0] == 0.0 and d3[0, 1] == d3[1, 0] > 0.0
    lonely = fp.confidence.copy()
    lonely[1] = 0.0  # nothing confident in common: a large 2D distance
    d2, _ = pose_distances(fp.joints_2d, fp.confidence, fp.joints_2d, lonely,
                           np.array([100.0, 100.0]), fp.joints_3d, fp.joints_3d)  # fmt: skip
    assert d2[0, 1] > 1e5


def test_assign_respects_forbidden_pairs() -> None:
    cost = np.array([[0.1, np.inf], [0.2, 0.3], [np.inf, np.inf]])
    m, rows, cols = assign(cost)
    assert m.tolist() == [[0, 0], [1, 1]] and rows.tolist() == [2] and cols.tolist() == []


def _run(tracker: Tracker, obs: Observed, colours: list, visible=None) -> list[list]:
    ids = []
    for t in range(obs.theta.shape[0]):
        people = [k for k in range(len(colours)) if visible is None or visible(t, k)]
        img = render(W, H, [obs.joints_2d[t, k] for k in people], [colours[k] for k in people],
                     seed=t)  # fmt: skip
        fp = frame_poses(obs, t, people, W, H) if people else FramePoses.empty(W, H)
        out = tracker.update(img, fp, 1 + t * DT_US)
        # Which person (by ground truth) got which id: the detection each track came from.
        row = {people[p.detection]: p.id for p in out}
        ids.append(row)
    return ids


def test_people_swapping_sides_keep_their_ids() -> None:
    obs = _crossing(90)
    x = obs.positions[:, :, 0, 0]
    assert x[0, 0] < x[0, 1] and x[-1, 0] > x[-1, 1]  # they did swap sides
    ids = _run(Tracker(CAM), obs, [RED, BLUE])
    assert ids[0] == {0: 1, 1: 2}
    switches = sum(ids[t] != ids[t - 1] for t in range(1, len(ids)))
    assert switches == 0, [row for row in ids if row != {0: 1, 1: 2}][:5]
    assert ids[-1] == {0: 1, 1: 2}


@pytest.mark.parametrize("hidden_s", [1.0, 2.0])
def test_person_behind_an_occluder_gets_its_id_back(hidden_s: float) -> None:
    frames = 30 + int(hidden_s * 30) + 30
    thetas = [
        walking_theta(frames, start=(-1.5, 0.3, 5.0), velocity=(0.6, 0, 0)),
        walking_theta(frames, start=(1.5, 0.3, 4.0), velocity=(0.0, 0, 0), phase=1.0),
    ]
    obs = observe(thetas, [person_lengths(1.0, 3), person_lengths(1.1, 4)], CAM, seed=5)
    hidden = range(30, 30 + int(hidden_s * 30))
    ids = _run(Tracker(CAM), obs, [GREEN, RED], visible=lambda t, k: k != 0 or t not in hidden)
    first = ids[29][0]
    assert all(0 not in ids[t] for t in hidden)
    assert ids[-1][0] == first and ids[-1][1] == ids[29][1]
    assert ids[hidden.stop][0] == first  # back on its first frame after the occlusion


def test_identity_is_forgotten_after_the_retention_time() -> None:
    obs = _crossing(70)
    tracker = Tracker(CAM, TrackerOptions(retention_s=0.5))
    ids = _run(tracker, obs, [RED, BLUE], visible=lambda t, k: k != 0 or not 20 <= t < 50)
    assert ids[19][0] == 1 and ids[60][0] not in (1, 2)  # a new id after 1 s > 0.5 s


def test_two_trackers_are_independent() -> None:
    a_obs = _crossing(20, seed=1)
    b_obs = observe([walking_theta(20, start=(0.3, 0.3, 3.5))], [person_lengths(0.9, 7)], CAM)
    a, b = Tracker(CAM), Tracker(CAM)
    solo = Tracker(CAM)
    for t in range(20):
        img_a = render(W, H, list(a_obs.joints_2d[t]), [RED, BLUE], seed=t)
        img_b = render(W, H, list(b_obs.joints_2d[t]), [GREEN], seed=t)
        out_a = a.update(img_a, frame_poses(a_obs, t, [0, 1], W, H), 1 + t * DT_US)
        out_b = b.update(img_b, frame_poses(b_obs, t, [0], W, H), 5 + t * DT_US)
        out_solo = solo.update(img_b, frame_poses(b_obs, t, [0], W, H), 5 + t * DT_US)
        assert [p.id for p in out_a] == [1, 2] and [p.id for p in out_b] == [1]
        # b gives exactly what a tracker that never saw a's stream gives.
        np.testing.assert_array_equal(out_b[0].joints_3d, out_solo[0].joints_3d)
    b.reset()
    assert b.num_tracks == 0 and a.num_tracks == 2
    out = b.update(img_b, frame_poses(b_obs, 0, [0], W, H), 10**9)
    assert [p.id for p in out] == [1]


def test_update_rejects_bad_input() -> None:
    tracker = Tracker(CAM)
    with pytest.raises(ValueError, match="frame_bgr"):
        tracker.update(np.zeros((4, 4), np.uint8), FramePoses.empty(4, 4), 1)
    tracker.update(np.zeros((4, 4, 3), np.uint8), FramePoses.empty(4, 4), 10)
    with pytest.raises(ValueError, match="timestamp_us"):
        tracker.update(np.zeros((4, 4, 3), np.uint8), FramePoses.empty(4, 4), 10)


def test_batched_histograms_equal_cv2_calchist() -> None:
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    boxes = np.array([[0, 0, 40, 50], [30, 20, 160, 120], [5, 5, 6, 6]])
    ours = appearance_histograms(img, boxes, smooth_bins=0.0, max_pixels=10**6)
    for (x0, y0, x1, y1), h in zip(boxes[:2], ours[:2], strict=True):
        hsv = cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
        ref = cv2.calcHist([hsv], [0, 1], None, [30, 30], [0, 180, 0, 256])
        np.testing.assert_allclose(h, ref / ref.sum(), atol=1e-7)
    assert ours[2].sum() == 0.0  # a box under 2 px: no appearance
    assert appearance_histograms(img, np.zeros((0, 4), int)).shape == (0, 30, 30)


def test_missing_values_in_the_input_are_tolerated() -> None:
    obs = _crossing(3)
    tracker = Tracker(CAM)
    for t in range(3):
        fp = frame_poses(obs, t, [0, 1], W, H)
        fp.joints_2d[0, 5:9] = np.nan  # no 2D for a few joints
        fp.joints_3d[1, 20:] = np.nan  # no 3D for the legs
        fp.confidence[1, 3] = np.nan
        img = render(W, H, list(obs.joints_2d[t]), [RED, BLUE], seed=t)
        out = tracker.update(img, fp, 1 + t * DT_US)
        assert [p.id for p in out] == [1, 2]
        for p in out:
            assert np.all(np.isfinite(p.joints_3d)) and np.all(np.isfinite(p.dofs))
        assert np.all(out[0].tracking_state[5:9] <= 1)


def test_compiled_hue_saturation_is_opencvs_exactly() -> None:
    """At one bin per hue and saturation value the compiled counts equal OpenCV's HSV
    conversion pixel for pixel (grey, black, white and saturated pixels included)."""
    from xnect.tracking.kernels import HDIV, SDIV, hs_counts

    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    img[:5, :5], img[5:10, :5], img[10:15, :5] = 0, 255, (10, 10, 200)
    img[15:20, :5] = 77  # grey: diff 0
    box = np.array([[0, 0, 120, 90]], np.int64)
    ours = hs_counts(img, box, np.array([1]), 180, 256, SDIV, HDIV)[0]
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    ref = cv2.calcHist([hsv], [0, 1], None, [180, 256], [0, 180, 0, 256])
    np.testing.assert_array_equal(ours, ref)


def test_covered_share_of_torsos_inside_other_bodies() -> None:
    torsos = np.array([[10, 10, 20, 20], [100, 100, 110, 110], [0, 0, 10, 10]], float)
    bodies = np.array([[0, 0, 15, 30], [0, 0, 15, 20], [200, 200, 220, 240]], float)
    share = covered_share(torsos, bodies)
    # person 0: half inside person 1's body (its own body does not count); person 1: free;
    # person 2: wholly inside person 0's and person 1's bodies
    np.testing.assert_allclose(share, [0.5, 0.0, 1.0])
    assert covered_share(torsos[:1], bodies[:1]).tolist() == [0.0]  # alone: uncovered
    assert covered_share(np.zeros((0, 4)), np.zeros((0, 4))).shape == (0,)


@pytest.mark.parametrize("max_covered, back", [(0.3, True), (1.0, False)])
def test_a_person_first_seen_behind_another_learns_its_own_colours(
    max_covered: float, back: bool
) -> None:
    """Blue walks out from behind red (who stands nearer, drawn over it), is hidden for a
    second, and comes back: its appearance was learnt only where its torso was its own, so it
    gets its id back. Learning from the covered frames too (max_covered 1: the old rule)
    mixes red into it and the returning blue person is someone new."""
    frames = 100
    thetas = [
        walking_theta(frames, start=(0.0, 0.3, 7.0), velocity=(0.8, 0, 0)),
        walking_theta(frames, start=(0.0, 0.3, 4.0), velocity=(0.0, 0, 0), phase=1.0),
    ]
    obs = observe(thetas, [person_lengths(1.0, 3), person_lengths(1.1, 4)], CAM, seed=5)
    hidden = range(45, 75)
    # hidden for longer than the coasting window: re-identification by appearance decides
    tracker = Tracker(CAM, TrackerOptions(appearance_max_covered=max_covered, coast_s=0.9))
    ids = _run(tracker, obs, [BLUE, RED], visible=lambda t, k: k != 0 or t not in hidden)
    assert ids[hidden.start - 1][1] == ids[-1][1]  # red, in front, kept throughout
    assert (ids[-1][0] == ids[hidden.start - 1][0]) is back
