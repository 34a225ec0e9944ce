"""Accuracy of the default per-frame pipeline on real annotated images (measured figures)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from xnect.evaluation import match_greedy, mpjpe_mm, oks
from xnect.skeleton import COCO_INDEX, JOINT_NAMES, LIMB_NAMES


def test_coco_people_are_found_at_oks_half(
    estimator: Any, coco: dict[str, Any], shared_data: Path, record_property: Any
) -> None:
    """≥ 80% of ground-truth people with ≥ 10 labelled keypoints matched at OKS ≥ 0.5."""
    matched = wanted = false_people = predicted = 0
    for image in coco["images"]:
        frame = cv2.imread(str(shared_data / "coco" / image["file_name"]))
        (poses,) = estimator.estimate([frame])
        anns = [a for a in coco["annotations"] if a["image_id"] == image["id"]]
        gt = np.array([a["keypoints"] for a in anns], float).reshape(-1, 17, 3)
        areas = np.array([a["area"] for a in anns], float)
        sim = oks(poses.joints_2d[:, COCO_INDEX], gt, areas)
        m = match_greedy(sim, 0.5)
        big = np.array([a["num_keypoints"] >= 10 for a in anns])
        wanted += int(big.sum())
        matched += int(big[m.pairs[:, 1]].sum())
        predicted += len(poses)
        false_people += len(poses) - len(m.pairs)
    recall = matched / wanted
    record_property("coco_recall_oks50", recall)
    record_property("coco_false_people", false_people)
    print(
        f"COCO: {matched}/{wanted} people matched at OKS>=0.5 ({recall:.0%}), "
        f"{false_people} false of {predicted} predicted"
    )
    assert wanted == 12
    assert recall >= 0.8


def test_h36m_root_relative_mpjpe(
    estimator: Any, h36m: dict[str, Any], shared_data: Path, record_property: Any
) -> None:
    """Root-relative MPJPE over the 12 limb joints, root = mid-hips, no alignment: ≤ 150 mm."""
    names = h36m["joint_names"]
    gt_limbs = [names.index(n) for n in LIMB_NAMES]
    gt_hips = [names.index("left_hip"), names.index("right_hip")]
    ours_limbs = [JOINT_NAMES.index(n) for n in LIMB_NAMES]
    ours_hips = [JOINT_NAMES.index("left_hip"), JOINT_NAMES.index("right_hip")]
    errors = []
    for f in h36m["frames"]:
        frame = cv2.imread(str(shared_data / "h36m" / f["image"]))
        (poses,) = estimator.estimate([frame])
        assert len(poses) >= 1, f"no person found in {f['image']}"
        gt2d = np.asarray(f["joints_2d"], float)
        # the person nearest the annotated one (the frame holds one subject)
        centre = gt2d.mean(0)
        best = int(np.argmin(np.linalg.norm(poses.joints_2d.mean(1) - centre, axis=1)))
        gt3d = np.asarray(f["joints_3d"], float)
        gt = gt3d[gt_limbs] - gt3d[gt_hips].mean(0)
        pred = poses.joints_3d[best].astype(float)
        pred = pred[ours_limbs] - pred[ours_hips].mean(0)
        errors.append(float(mpjpe_mm(pred, gt)))
    mean = float(np.mean(errors))
    record_property("h36m_mpjpe_mm", mean)
    print(
        f"H36M root-relative MPJPE (12 limb joints, no alignment): "
        f"{', '.join(f'{e:.0f}' for e in errors)} mm; mean {mean:.1f} mm"
    )
    assert mean <= 150.0


def _pad(image: np.ndarray, width: int, height: int) -> np.ndarray:
    canvas = np.zeros((height, width, 3), np.uint8)
    h, w = image.shape[:2]
    canvas[(height - h) // 2 : (height - h) // 2 + h, (width - w) // 2 : (width - w) // 2 + w] = (
        image
    )
    return canvas


@pytest.mark.parametrize(
    "variant", ["small_320x240", "tall_640x1400", "wide_1920x425", "cut_right", "cut_bottom"]
)
def test_frames_of_any_size_and_people_cut_by_the_border(
    estimator: Any, shared_data: Path, variant: str
) -> None:
    """Odd sizes and aspects, and a person partly outside the frame, come back in frame pixels."""
    frame = cv2.imread(str(shared_data / "coco" / "000000000785.jpg"))  # one skier, 640×425
    image = {
        "small_320x240": lambda: cv2.resize(frame, (320, 240)),
        "tall_640x1400": lambda: _pad(frame, 640, 1400),
        "wide_1920x425": lambda: _pad(frame, 1920, 425),
        "cut_right": lambda: frame[:, :430],  # the skier spans x 280…490
        "cut_bottom": lambda: frame[:260],  # skis and lower legs are cut off
    }[variant]()
    (poses,) = estimator.estimate([image])
    assert len(poses) == 1
    h, w = image.shape[:2]
    assert (poses.width, poses.height) == (w, h)
    assert np.all(np.isfinite(poses.joints_3d)) and np.all(np.isfinite(poses.joints_2d))
    seen = poses.confidence[0] > 0.5
    xy = poses.joints_2d[0][seen]
    assert seen.sum() >= 8
    assert np.all(xy[:, 0] > -0.25 * w) and np.all(xy[:, 0] < 1.25 * w)
    assert np.all(xy[:, 1] > -0.25 * h) and np.all(xy[:, 1] < 1.5 * h)
    if variant == "cut_bottom":  # the ankles are placed below the frame, not clamped to it
        ankles = poses.joints_2d[0][
            [JOINT_NAMES.index("left_ankle"), JOINT_NAMES.index("right_ankle")]
        ]
        assert np.all(ankles[:, 1] > h)


def test_no_people(estimator: Any) -> None:
    blank = np.full((480, 640, 3), 127, np.uint8)
    noise = np.random.default_rng(0).integers(0, 255, (360, 640, 3), dtype=np.uint8)
    for frame in (blank, noise):
        (poses,) = estimator.estimate([frame])
        assert len(poses) == 0


def test_batch_equals_one_by_one(estimator: Any, shared_data: Path) -> None:
    frames = [cv2.imread(str(p)) for p in sorted((shared_data / "coco").glob("*.jpg"))[:3]]
    batched = estimator.estimate(frames)
    for frame, b in zip(frames, batched, strict=True):
        (single,) = estimator.estimate([frame])
        assert len(single) == len(b)
        np.testing.assert_allclose(single.joints_2d, b.joints_2d, atol=0.5)


def test_handing_memory_back_changes_no_result(
    estimator: Any, coco: dict[str, Any], shared_data: Path
) -> None:
    """``release_memory`` (the worker calls it when idle: the arenas shrink) runs on the real
    sessions, and the next photos give the same people bit for bit."""
    frames = [cv2.imread(str(shared_data / "coco" / i["file_name"])) for i in coco["images"]]
    before = estimator.estimate(frames)
    estimator.release_memory()
    after = estimator.estimate(frames)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a.joints_2d, b.joints_2d)
        np.testing.assert_array_equal(a.joints_3d, b.joints_3d)
