"""Camera-relative placement on Human3.6M frames with their intrinsics: the root (pelvis)
position and depth in the camera frame, from the reprojection term (no ground truth depth, no
alignment). Once with ground-truth 2D + root-relative 3D as input (the placement alone), once
with the real per-frame pipeline."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from xnect.pipeline.loading import load_default_estimator
from xnect.pipeline.perframe import EstimatorOptions
from xnect.pipeline.types import FramePoses
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS
from xnect.tracking.camera import Camera
from xnect.tracking.tracker import Tracker

DATA = Path(
    os.environ.get("XNECT_SHARED_DATA")
    or Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
)
H36M = DATA / "h36m"
# Human3.6M joint → skeleton joint (the thorax sits at the skeleton's neck, shoulder height).
TO_SKELETON = {
    "pelvis": "pelvis", "right_hip": "right_hip", "right_knee": "right_knee",
    "right_ankle": "right_ankle", "left_hip": "left_hip", "left_knee": "left_knee",
    "left_ankle": "left_ankle", "thorax": "neck", "left_shoulder": "left_shoulder",
    "left_elbow": "left_elbow", "left_wrist": "left_wrist", "right_shoulder": "right_shoulder",
    "right_elbow": "right_elbow", "right_wrist": "right_wrist",
}  # fmt: skip


@pytest.fixture(scope="module")
def frames() -> list[dict]:
    ann = json.loads((H36M / "annotations.json").read_text())
    for f in ann["frames"]:
        f["joint_names"] = ann["joint_names"]
    return list(ann["frames"])


def _camera(f: dict) -> Camera:
    k = f["intrinsics"]
    return Camera(k["fx"], k["fy"], k["cx"], k["cy"], k["width"], k["height"])


def _ground_truth_poses(f: dict, width: int, height: int) -> FramePoses:
    g3, g2 = np.array(f["joints_3d"]), np.array(f["joints_2d"])
    j2 = np.zeros((1, NUM_JOINTS, 2), np.float32)
    j3 = np.full((1, NUM_JOINTS, 3), np.nan, np.float32)
    conf = np.zeros((1, NUM_JOINTS), np.float32)
    for h, s in TO_SKELETON.items():
        i, j = f["joint_names"].index(h), JOINT_NAMES.index(s)
        j2[0, j], j3[0, j], conf[0, j] = g2[i], g3[i] - g3[0], 1.0
    lo, hi = g2.min(axis=0), g2.max(axis=0)
    box = np.array([[*lo, *hi]], np.float32)
    return FramePoses(j2, conf, j3, box, np.ones(1, np.float32), width, height)


def _report(name: str, errors: list[tuple[float, float]]) -> tuple[float, float]:
    e = np.array(errors) * 1e3
    print(f"H36M {name}: root position error {e[:, 0].round().tolist()} mm (mean "
          f"{e[:, 0].mean():.0f}), root depth error {e[:, 1].round().tolist()} mm (mean |.| "
          f"{np.abs(e[:, 1]).mean():.0f})")  # fmt: skip
    return float(e[:, 0].mean()), float(np.abs(e[:, 1]).mean())


def test_placement_with_ground_truth_inputs(frames) -> None:
    errors = []
    for f in frames:
        img = cv2.imread(str(H36M / f["image"]))
        person = Tracker(_camera(f)).update(
            img, _ground_truth_poses(f, img.shape[1], img.shape[0]), 1
        )
        gt = np.array(f["joints_3d"])[0]
        errors.append((np.linalg.norm(person[0].root_position - gt),
                       person[0].root_position[2] - gt[2]))  # fmt: skip
    mean_err, _ = _report("ground-truth 2D/3D input", errors)
    assert mean_err < 100.0


def test_placement_with_the_real_pipeline(frames) -> None:
    est = load_default_estimator(options=EstimatorOptions(threads=2))
    errors = []
    for f in frames:
        img = cv2.imread(str(H36M / f["image"]))
        poses = est.estimate([img])[0]
        assert len(poses) >= 1
        area = (poses.boxes[:, 2] - poses.boxes[:, 0]) * (poses.boxes[:, 3] - poses.boxes[:, 1])
        people = Tracker(_camera(f)).update(img, poses, 1)
        person = next(p for p in people if p.detection == int(np.argmax(area)))
        gt = np.array(f["joints_3d"])[0]
        errors.append((np.linalg.norm(person.root_position - gt),
                       person.root_position[2] - gt[2]))  # fmt: skip
    mean_err, mean_depth = _report("real pipeline", errors)
    # The person's true height is unknown (no ground plane here): a few percent of scale
    # error at 5 m is a few hundred mm of depth.
    assert mean_err < 400.0 and mean_depth < 400.0
