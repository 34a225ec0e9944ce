"""The native runtime (ONNX Runtime only): model folder loading, letterbox, skeleton mapping."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="exporting a model folder needs the 'train' extra")

from xnect.pipeline.association import associate, cell_to_px  # noqa: E402
from xnect.pipeline.native import (  # noqa: E402
    letterbox_input,
    load_native_estimator,
    to_frame_poses,
)
from xnect.skeleton import JOINT_NAMES  # noqa: E402
from xnect.training.export import write_model_dir  # noqa: E402
from xnect.training.joints import JointTree  # noqa: E402
from xnect.training.nets import Stage1Config, Stage1Net, Stage2Net  # noqa: E402
from xnect.training.targets import render_targets  # noqa: E402

TREE = JointTree()


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Stage1Net]:
    torch.manual_seed(0)
    s1 = Stage1Net(Stage1Config()).eval()
    s2 = Stage2Net(TREE.num_joints, len(JOINT_NAMES)).eval()
    out = tmp_path_factory.mktemp("native")
    write_model_dir(out, s1, s2, TREE, JOINT_NAMES, input_long_side=320)
    return out, s1


def test_letterbox_keeps_aspect_and_pads_to_16() -> None:
    frame = np.full((576, 768, 3), 200, np.uint8)
    x, s = letterbox_input(frame, 320)
    assert x.shape == (3, 240, 320) and s == pytest.approx(320 / 768)
    frame = np.full((90, 333, 3), 10, np.uint8)
    x, s = letterbox_input(frame, 320)
    assert x.shape[1] % 16 == 0 and x.shape[2] == 320
    assert x.shape[1] > round(90 * s)
    assert x[:, round(90 * s) :, :].max() == 0  # padding at the bottom
    assert x[:, : round(90 * s) - 1, :].min() == 10


def test_runtime_maps_equal_pytorch_and_frames_of_any_size(
    model_dir: tuple[Path, Stage1Net], vtest_avi: Path, shared_data: Path
) -> None:
    folder, s1 = model_dir
    est = load_native_estimator(folder)
    cap = cv2.VideoCapture(str(vtest_avi))
    ok, video_frame = cap.read()
    cap.release()
    assert ok
    image = cv2.imread(str(sorted((shared_data / "coco").rglob("*.jpg"))[0]))
    x, _ = letterbox_input(video_frame, est.long_side)
    ort_maps = est.stage1_maps(x[None])
    with torch.no_grad():
        ref = s1(torch.from_numpy(x[None]))
    for a, b in zip(ort_maps, ref, strict=True):
        assert np.abs(a - b.numpy()).max() < 1e-4
    out = est.estimate([video_frame, image, video_frame])
    assert [(p.width, p.height) for p in out] == [(768, 576), image.shape[1::-1], (768, 576)]
    for p in out:
        assert np.isfinite(p.joints_3d).all() and np.isfinite(p.joints_2d).all()


def test_people_map_onto_the_project_skeleton() -> None:
    # Two people rendered as Stage I maps at input scale 0.5 of a 640 × 480 frame.
    rng = np.random.default_rng(0)
    base = np.array([[0, 60], [0, 0], [0, -20], [0, -15], [-25, 0], [-35, 35], [-38, 65],
                     [25, 0], [35, 35], [38, 65], [-12, 60], [-14, 100], [-15, 140],
                     [12, 60], [14, 100], [15, 140]], np.float32)  # fmt: skip
    people_px = np.stack([base + np.array([80, 50]), base + np.array([220, 60])])  # input pixels
    vis = np.ones((2, 16), bool)
    t = render_targets(people_px, vis, np.zeros((2, 16, 3)), np.zeros(2, bool), TREE,
                       (240, 320), 8)  # fmt: skip
    people = associate(t.heatmaps, t.pafs, t.locmaps, TREE.bones, TREE.neck)
    assert len(people) == 2
    pose = rng.normal(size=(2, 28, 3)).astype(np.float32)
    out_index = np.arange(28)
    fp = to_frame_poses(people, pose, TREE, out_index, 8, 0.5, 640, 480)
    assert fp.joints_2d.shape == (2, 28, 2)
    for j, name in enumerate(TREE.names):
        k = JOINT_NAMES.index(name)
        np.testing.assert_allclose(fp.joints_2d[:, k], cell_to_px(people.xy[:, j], 8) / 0.5)
        np.testing.assert_allclose(fp.confidence[:, k], people.confidence[:, j])
    lacking = [k for k, n in enumerate(JOINT_NAMES) if n not in TREE.names]
    assert "left_toe" in [JOINT_NAMES[k] for k in lacking]
    assert not fp.confidence[:, lacking].any()
    np.testing.assert_array_equal(fp.joints_3d, pose)
    neck = fp.joints_2d[:, JOINT_NAMES.index("neck")]
    assert (neck >= fp.boxes[:, :2]).all() and (neck <= fp.boxes[:, 2:]).all()
    assert (fp.boxes[:, 2:] <= [640, 480]).all()


def test_a_folder_without_a_manifest_is_refused(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"native\.json"):
        load_native_estimator(tmp_path)
