"""Association of the native Stage I maps: peaks, greedy PAF grouping, read-out, Stage II input.

Maps are rendered from known skeletons by the training-target renderer (the neighbouring
component) and grouped back; real-image cases use the default pipeline's labels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from xnect.pipeline.association import (
    AssociationParams,
    associate,
    cell_to_px,
    find_peaks,
    limb_scores,
    px_to_cell,
    stage2_input,
)
from xnect.training.joints import JointTree, bone_vectors, skeleton_index
from xnect.training.targets import render_targets

TREE = JointTree()
STRIDE = 8


def skeleton_2d(
    neck_xy: tuple[float, float], height: float, **moves: tuple[float, float]
) -> np.ndarray:
    """An upright person (J, 2) in input pixels, neck at neck_xy, ``height`` px neck→ankle;
    moves: joint name → (dx, dy) in units of height."""
    rel = {
        "neck": (0.0, 0.0), "pelvis": (0.0, 0.45), "head": (0.0, -0.12), "nose": (0.0, -0.1),
        "right_shoulder": (-0.15, 0.0), "right_elbow": (-0.2, 0.22), "right_wrist": (-0.22, 0.42),
        "left_shoulder": (0.15, 0.0), "left_elbow": (0.2, 0.22), "left_wrist": (0.22, 0.42),
        "right_hip": (-0.08, 0.45), "right_knee": (-0.09, 0.72), "right_ankle": (-0.1, 1.0),
        "left_hip": (0.08, 0.45), "left_knee": (0.09, 0.72), "left_ankle": (0.1, 1.0),
    }  # fmt: skip
    rel.update(moves)
    rel["nose"] = (rel["head"][0], rel["head"][1] + 0.05)
    pts = np.array([rel[n] for n in TREE.names], dtype=np.float32) * height
    return pts + np.asarray(neck_xy, dtype=np.float32)


def skeleton_3d(joints_2d: np.ndarray, depth: float = 4.0, f: float = 500.0) -> np.ndarray:
    """A 3D pose (J, 3) metres whose projection is joints_2d (centre at 0), z = depth + tilt."""
    z = depth + 0.05 * np.arange(len(joints_2d), dtype=np.float32) / len(joints_2d)
    xy = joints_2d * z[:, None] / f
    return np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)


def maps_from(people_2d: np.ndarray, input_hw: tuple[int, int], visible: np.ndarray | None = None,
              sparse: bool = True):  # fmt: skip
    p = people_2d.shape[0]
    vis = np.ones(people_2d.shape[:2], bool) if visible is None else visible
    joints_3d = np.stack([skeleton_3d(x) for x in people_2d]) if p else np.zeros((0, 16, 3))
    t = render_targets(people_2d, vis, joints_3d, np.ones(p, bool), TREE, input_hw,
                       STRIDE, sparse=sparse)  # fmt: skip
    return t, joints_3d


def match_people(found_cells: np.ndarray, found_vis: np.ndarray, truth_px: np.ndarray,
                 truth_vis: np.ndarray) -> np.ndarray:  # fmt: skip
    """For each truth person, the found person with the smallest mean joint error (px)."""
    found_px = cell_to_px(found_cells, STRIDE)
    both = found_vis[:, None] & truth_vis[None]
    err = np.linalg.norm(found_px[:, None] - truth_px[None], axis=-1)
    mean = np.where(both, err, 0).sum(-1) / np.maximum(both.sum(-1), 1)
    return mean.argmin(axis=0)


def test_cell_pixel_round_trip() -> None:
    px = np.array([[0.0, 0.0], [3.5, 3.5], [100.25, 7.0]])
    np.testing.assert_allclose(cell_to_px(px_to_cell(px, 8), 8), px, atol=1e-5)
    np.testing.assert_allclose(px_to_cell(np.array([3.5, 11.5]), 8), [0.0, 1.0])


def test_peaks_are_subcell_accurate() -> None:
    truth = skeleton_2d((150.0, 60.0), 150.0)[None]
    t, _ = maps_from(truth, (256, 320))
    peaks = find_peaks(t.heatmaps, 0.1)
    assert np.bincount(peaks.joint, minlength=16).tolist() == [1] * 16
    got = cell_to_px(peaks.xy[np.argsort(peaks.joint)], STRIDE)
    err = np.linalg.norm(got - truth[0], axis=1)
    assert err.max() < 2.5, err  # a third of a cell


def test_two_people_with_crossing_limbs_are_separated() -> None:
    # A (left) reaches its left arm across B's body; B's right arm reaches back across A's.
    a = skeleton_2d((140.0, 80.0), 200.0, left_elbow=(0.35, 0.15), left_wrist=(0.65, 0.2))
    b = skeleton_2d((260.0, 90.0), 200.0, right_elbow=(-0.3, 0.3), right_wrist=(-0.62, 0.12))
    truth = np.stack([a, b])
    # The forearms cross in the image.
    t, truth_3d = maps_from(truth, (352, 416))
    people = associate(t.heatmaps, t.pafs, t.locmaps, TREE.bones, TREE.neck)
    assert len(people) == 2
    assert people.visible.all()
    order = match_people(people.xy, people.visible, truth, np.ones((2, 16), bool))
    assert sorted(order.tolist()) == [0, 1]
    for k in range(2):
        err = np.linalg.norm(cell_to_px(people.xy[order[k]], STRIDE) - truth[k], axis=1)
        assert err.max() < 4.0, (k, err)
    # The 3D read-out: at each joint the channels of the bones meeting there are the truth's.
    mask = TREE.sparse_channels()
    for k in range(2):
        enc = people.encodings[order[k]]  # (J, 3J)
        bones = bone_vectors(truth_3d[k], TREE.parents).reshape(-1)
        for j in range(16):
            np.testing.assert_allclose(enc[j][mask[j]], bones[mask[j]], atol=1e-5)


def test_crossing_wrists_need_the_paf_not_proximity() -> None:
    # B's wrist lies closer to A's elbow than A's own wrist does: only the PAF tells them apart.
    a = skeleton_2d((120.0, 80.0), 200.0, left_elbow=(0.3, 0.2), left_wrist=(0.75, 0.1))
    b = skeleton_2d((300.0, 80.0), 200.0, right_elbow=(-0.2, 0.3), right_wrist=(-0.45, 0.3))
    truth = np.stack([a, b])
    t, _ = maps_from(truth, (352, 448))
    people = associate(t.heatmaps, t.pafs, t.locmaps, TREE.bones, TREE.neck)
    assert len(people) == 2
    order = match_people(people.xy, people.visible, truth, np.ones((2, 16), bool))
    lw = TREE.names.index("left_wrist")
    rw = TREE.names.index("right_wrist")
    got_a = cell_to_px(people.xy[order[0], lw], STRIDE)
    got_b = cell_to_px(people.xy[order[1], rw], STRIDE)
    assert np.linalg.norm(got_a - a[lw]) < 4.0
    assert np.linalg.norm(got_b - b[rw]) < 4.0


def test_person_without_neck_is_dropped_and_missing_joints_are_zero() -> None:
    a = skeleton_2d((100.0, 60.0), 150.0)
    b = skeleton_2d((250.0, 60.0), 150.0)
    vis = np.ones((2, 16), bool)
    vis[0, TREE.neck] = False  # A has no neck
    lk = TREE.names.index("left_knee")
    vis[1, lk] = False  # B's left knee hidden
    t, _ = maps_from(np.stack([a, b]), (256, 352), visible=vis)
    people = associate(t.heatmaps, t.pafs, t.locmaps, TREE.bones, TREE.neck)
    assert len(people) == 1
    err = np.linalg.norm(cell_to_px(people.xy[0, TREE.neck], STRIDE) - b[TREE.neck])
    assert err < 4.0
    assert not people.visible[0, lk]
    assert people.confidence[0, lk] == 0.0
    assert not people.encodings[0, lk].any()
    # The ankle below the missing knee cannot be reached by the tree either.
    assert not people.visible[0, TREE.names.index("left_ankle")]


def test_limb_scores_reject_a_weak_or_backward_field() -> None:
    paf = np.zeros((2, 20, 20), np.float32)
    paf[0, 10, 2:18] = 1.0  # field along +x on row 10
    a = np.array([[3.0, 10.0]])
    b = np.array([[16.0, 10.0], [16.0, 3.0]])
    params = AssociationParams()
    score, ok = limb_scores(paf, a, b, params, map_height=40)  # no length penalty
    assert ok.tolist() == [[True, False]]
    assert score[0, 0] > 0.9
    _, ok_back = limb_scores(paf, b[:1], a, params, map_height=40)
    assert not ok_back.any()


def test_stage2_input_layout() -> None:
    a = skeleton_2d((140.0, 80.0), 200.0)[None]
    t, _ = maps_from(a, (320, 320))
    people = associate(t.heatmaps, t.pafs, t.locmaps, TREE.bones, TREE.neck)
    vis = people.visible.copy()
    vis[0, 5] = False
    s = stage2_input(people.xy, people.confidence, people.encodings, vis, TREE.neck)
    j = 16
    assert s.shape == (1, j * (3 + 3 * j))
    per = s.reshape(1, j, 3 + 3 * j)
    np.testing.assert_allclose(per[0, TREE.neck, :2], 0.0)
    assert not per[0, 5].any()
    extent = np.ptp(people.xy[0][vis[0]], axis=0).max()
    np.testing.assert_allclose(per[0, 0, :2], (people.xy[0, 0] - people.xy[0, TREE.neck]) / extent,
                               rtol=1e-5)  # fmt: skip
    np.testing.assert_allclose(per[0, :, 2][vis[0]], people.confidence[0][vis[0]])
    np.testing.assert_allclose(per[0, 3, 3:], people.encodings[0, 3])


@pytest.mark.parametrize("index", range(4))
def test_maps_from_default_pipeline_labels_of_a_real_image(
    index: int, shared_data: Path, estimator: object
) -> None:
    # The people the default pipeline finds in a real COCO image, rendered as Stage I maps at
    # the image's own size and grouped back: every labelled person comes back with its neck.
    path = sorted((shared_data / "coco").rglob("*.jpg"))[index]
    frame = cv2.imread(str(path))
    (poses,) = estimator.estimate([frame])  # type: ignore[attr-defined]
    assert len(poses) >= 1
    idx = skeleton_index(TREE.names)
    xy = poses.joints_2d[:, idx]
    vis = poses.confidence[:, idx] > 0.5
    vis &= vis[:, [TREE.neck]]
    labelled = vis[:, TREE.neck]
    h, w = frame.shape[:2]
    hw = (h - h % STRIDE, w - w % STRIDE)
    t = render_targets(
        xy, vis, poses.joints_3d[:, idx], np.ones(len(poses), bool), TREE, hw, STRIDE
    )
    people = associate(t.heatmaps, t.pafs, t.locmaps, TREE.bones, TREE.neck)
    print(f"{path.name}: {len(poses)} people from the default pipeline, {len(people)} regrouped")
    assert len(people) == int(labelled.sum())
    order = match_people(people.xy, people.visible, xy[labelled], vis[labelled])
    assert len(set(order.tolist())) == len(people)
    for k, truth in enumerate(xy[labelled]):
        got = people.visible[order[k]] & vis[labelled][k]
        err = np.linalg.norm(cell_to_px(people.xy[order[k]], STRIDE) - truth, axis=1)[got]
        assert np.median(err) < 4.0, (k, err)
