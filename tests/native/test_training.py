"""Training pieces of the native networks: loaders, augmentation, targets, losses, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the native training needs the 'train' extra")

from xnect.skeleton import JOINT_NAMES, PARENTS, REST_OFFSETS  # noqa: E402
from xnect.training.data import (  # noqa: E402
    MPI_INF_28,
    Augment,
    Sample,
    load_coco,
    load_muco,
    teacher_to_sample,
)
from xnect.training.joints import JointTree  # noqa: E402
from xnect.training.targets import render_targets  # noqa: E402
from xnect.training.train import (  # noqa: E402
    TrainConfig,
    Trainer,
    make_batch,
    stage1_losses,
    stage2_loss,
)

TREE = JointTree()


def test_coco_loader_builds_neck_and_pelvis(shared_data: Path, coco: dict) -> None:
    samples = load_coco(shared_data / "coco" / "test_coco.json")
    assert len(samples) == len(coco["images"])
    total = sum(s.num_people for s in samples)
    # every COCO person with both shoulders labelled has a neck; those are the people kept
    with_neck = sum(
        1
        for a in coco["annotations"]
        if a["keypoints"][5 * 3 + 2] > 0 and a["keypoints"][6 * 3 + 2] > 0
    )
    assert total == with_neck
    s = samples[0]
    ls, rs = TREE.names.index("left_shoulder"), TREE.names.index("right_shoulder")
    np.testing.assert_allclose(s.joints_2d[:, TREE.neck], 0.5 * (s.joints_2d[:, ls] +
                                                                  s.joints_2d[:, rs]))  # fmt: skip
    assert not s.has_3d.any()


def test_muco_loader_reads_the_28_joint_layout(tmp_path: Path) -> None:
    import cv2
    from scipy.io import savemat

    rng = np.random.default_rng(0)
    p = 2
    a3 = rng.normal(0, 300, (3, 28, p)) + np.array([0, 0, 4000.0])[:, None, None]
    a2 = a3[:2] / a3[2:] * 1000 + np.array([320.0, 240.0])[:, None, None]
    cv2.imwrite(str(tmp_path / "img_000001.jpg"), np.full((480, 640, 3), 127, np.uint8))
    savemat(str(tmp_path / "img_000001.mat"), {"annot2": a2, "annot3": a3})
    (s,) = load_muco(tmp_path)
    assert s.num_people == p and s.has_3d.all()
    pel = MPI_INF_28.index("pelvis")
    lw = MPI_INF_28.index("left_wrist")
    k = JOINT_NAMES.index("left_wrist")
    np.testing.assert_allclose(s.pose_3d[:, k], (a3[:, lw] - a3[:, pel]).T / 1000, atol=1e-5)
    j = TREE.names.index("left_wrist")
    np.testing.assert_allclose(s.joints_2d[:, j], a2[:, lw].T, atol=1e-3)


def one_person_sample(rng: np.random.Generator) -> Sample:
    """The skeleton's T-pose 3 m in front of a 600 px focal-length camera, image 600 × 400."""
    world = np.zeros((28, 3))
    for j, p in enumerate(PARENTS):
        world[j] = REST_OFFSETS[j] + (world[p] if p >= 0 else 0.0)
    pose = (world - world[0])[None].astype(np.float32)
    cam = pose[0] + np.array([0.0, 0.0, 3.0])
    xy = (600 * cam[:, :2] / cam[:, 2:] + np.array([300.0, 200.0]))[None].astype(np.float32)
    conf = np.ones((1, 28), np.float32)
    img = rng.integers(0, 255, (400, 600, 3), dtype=np.uint8)
    return teacher_to_sample(img, xy, conf, pose, TREE)


def test_flip_swaps_sides_and_mirrors_3d() -> None:
    rng = np.random.default_rng(0)
    s = one_person_sample(rng)
    aug = Augment(size=(256, 192), long_side=600, scale=(1.0, 1.0), rotate_deg=0.0, flip=1.0,
                  jitter=0.0)  # fmt: skip
    a = aug(s, rng, TREE)
    lw, rw = TREE.names.index("left_wrist"), TREE.names.index("right_wrist")
    # The mirror image of a person facing the camera still has its left side at +x: the
    # labels swap with the image, so the left/right order along x is kept ...
    d_old = s.joints_2d[0, rw, 0] - s.joints_2d[0, lw, 0]
    d_new = a.joints_2d[0, rw, 0] - a.joints_2d[0, lw, 0]
    assert d_old < 0 and d_new == pytest.approx(d_old, abs=1e-3)
    # ... and the new left wrist is where the old right wrist's mirror image is.
    centre = 0.5 * (s.joints_2d[0, lw] + s.joints_2d[0, rw])
    new_centre = 0.5 * (a.joints_2d[0, lw] + a.joints_2d[0, rw])
    off_old = s.joints_2d[0, rw] - centre
    off_new = a.joints_2d[0, lw] - new_centre
    np.testing.assert_allclose(off_new, off_old * [-1, 1], atol=1e-3)
    k_l, k_r = JOINT_NAMES.index("left_wrist"), JOINT_NAMES.index("right_wrist")
    np.testing.assert_allclose(a.pose_3d[0, k_l], s.pose_3d[0, k_r] * [-1, 1, 1], atol=1e-6)


def test_sparse_supervision_covers_the_bones_meeting_at_a_joint() -> None:
    mask = TREE.sparse_channels()
    rs, re = TREE.names.index("right_shoulder"), TREE.names.index("right_elbow")
    on = set(np.flatnonzero(mask[rs]) // 3)
    assert on == {rs, re}  # paper Figure 4: shoulder rel. neck, elbow rel. shoulder
    rng = np.random.default_rng(0)
    s = one_person_sample(rng)
    sp = render_targets(s.joints_2d, s.visible, s.joints_3d, s.has_3d, TREE, (400, 600), 8, True)
    de = render_targets(s.joints_2d, s.visible, s.joints_3d, s.has_3d, TREE, (400, 600), 8, False)
    assert 0 < sp.locmask.sum() < de.locmask.sum()
    cell = np.rint((s.joints_2d[0, rs] + 0.5) / 8 - 0.5).astype(int)
    assert set(np.flatnonzero(sp.locmask[:, cell[1], cell[0]]) // 3) == {rs, re}
    assert de.locmask[:, cell[1], cell[0]].all()


def test_losses_ignore_unsupervised_channels() -> None:
    rng = np.random.default_rng(0)
    aug = Augment(size=(256, 192), long_side=600, rotate_deg=0.0, flip=0.0)
    batch = make_batch([aug(one_person_sample(rng), rng, TREE)], TREE, sparse=True)
    pred = [batch.heatmaps.clone(), batch.pafs.clone(), batch.locmaps.clone()]
    assert float(stage1_losses(tuple(pred), batch)["locmap"]) == 0.0
    pred[2] = pred[2] + 5.0 * (1 - batch.locmask)  # off-mask changes cost nothing
    assert float(stage1_losses(tuple(pred), batch)["locmap"]) == 0.0
    pred[2] = pred[2] + 0.1 * batch.locmask
    assert float(stage1_losses(tuple(pred), batch)["locmap"]) == pytest.approx(0.01, rel=1e-4)
    pose = torch.zeros(2, 28, 3)
    valid = torch.ones(2, 28, dtype=torch.bool)
    # smooth-L1: quadratic below β, linear above (outliers count less than under L2)
    small = stage2_loss(pose + 0.01, pose, valid, beta=0.05)
    big = stage2_loss(pose + 1.0, pose, valid, beta=0.05)
    assert float(small) == pytest.approx(3 * 0.5 * 0.01**2 / 0.05, rel=1e-4)
    assert float(big) == pytest.approx(3 * (1.0 - 0.025), rel=1e-4)


def test_checkpoint_resume_continues_the_run(tmp_path: Path, shared_data: Path) -> None:
    torch.set_num_threads(1)
    samples = load_coco(shared_data / "coco" / "test_coco.json")
    cfg = TrainConfig(steps=2, batch_size=2, input_size=(128, 96), checkpoint_every=1,
                      augment=Augment(size=(128, 96), long_side=320))  # fmt: skip
    a = Trainer(cfg, TREE, tmp_path)
    a.fit(samples, progress=False)
    assert (tmp_path / "checkpoint.pt").is_file()
    b = Trainer(TrainConfig(**{**cfg.__dict__, "steps": 3}), TREE, tmp_path)
    assert b.load() and b.step == 2
    for pa, pb in zip(a.stage1.state_dict().values(), b.stage1.state_dict().values(),
                      strict=True):  # fmt: skip
        assert torch.equal(pa, pb)
    history = b.fit(samples, progress=False)
    assert b.step == 3 and len(history) == 3
