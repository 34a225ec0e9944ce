"""BlazePose landmark stage: ROI geometry, crops, the batched landmarker on real images."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort
import pytest
from xnect.pipeline.blazepose import (
    BLAZEPOSE_NAMES,
    CROP_SIZE,
    NUM_LANDMARKS,
    ROI_SCALE,
    SKELETON_MAP,
    BlazePoseLandmarker,
    LandmarkBatch,
    Rois,
    apply_affines,
    crop_rois,
    decode_landmarks,
    invert_affines,
    landmarks_to_skeleton,
    lane_jobs,
    roi_affines,
    rois_from_keypoints,
    rois_from_landmarks,
)
from xnect.skeleton import COCO_NAMES, JOINT_NAMES, LIMB_NAMES, NUM_JOINTS

# ----------------------------------------------------------------------------- builders

# A person standing upright facing the camera (COCO order), pixels, hip centre at (0, 0),
# torso (hip centre → shoulder centre) 100 px long.
_UPRIGHT = np.array(
    [
        [0, -150], [8, -158], [-8, -158], [18, -152], [-18, -152],  # face
        [40, -100], [-40, -100], [50, -45], [-50, -45], [55, 5], [-55, 5],  # arms
        [20, 0], [-20, 0], [22, 90], [-22, 90], [22, 180], [-22, 180],  # legs
    ],
    dtype=np.float64,
)  # fmt: skip


def person(center: tuple[float, float] = (320, 240), angle: float = 0.0, scale: float = 1.0):
    """Keypoints (17, 2) of the upright person, scaled, turned by ``angle`` (radians,
    clockwise on screen) and moved to ``center``."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return _UPRIGHT * scale @ rot.T + np.asarray(center)


def rois_of(*people: np.ndarray, scores: np.ndarray | None = None, w: int = 640, h: int = 480):
    kp = np.stack(people)
    sc = np.ones(kp.shape[:2]) if scores is None else scores
    return rois_from_keypoints(kp, sc, w, h)


def _imread(path: Path) -> np.ndarray:
    image = cv2.imread(str(path))
    assert image is not None, f"cannot read {path}"
    return image


# ----------------------------------------------------------------------------- ROI geometry


@pytest.mark.parametrize("angle", [0.0, 0.4, -0.9, np.pi / 2, -np.pi / 2, 2.5, np.pi - 0.01])
def test_roi_rotation_undoes_the_body_tilt(angle: float) -> None:
    rois = rois_of(person(angle=angle))
    assert np.isclose(np.cos(rois.rotation[0] - angle), 1.0, atol=1e-9), rois.rotation
    np.testing.assert_allclose(rois.center[0], (320, 240), atol=1e-9)


def test_roi_centre_is_hip_centre_and_size_covers_the_body() -> None:
    kp = person(center=(300, 200), scale=1.5)
    rois = rois_of(kp)
    hip_c = kp[[11, 12]].mean(axis=0)
    np.testing.assert_allclose(rois.center[0], hip_c)
    far = np.linalg.norm(kp - hip_c, axis=1).max()  # ankles
    # side = 2 × radius × 1.25; radius ≥ the farthest keypoint and ≥ 1.8 × torso (150 px)
    assert rois.size[0] >= 2 * far * ROI_SCALE
    assert rois.size[0] <= 2 * 1.25 * far * ROI_SCALE


@pytest.mark.parametrize("k", [0.5, 2.0, 3.7])
def test_roi_size_scales_with_the_person(k: float) -> None:
    base, scaled = rois_of(person()), rois_of(person(scale=k))
    np.testing.assert_allclose(scaled.size / base.size, k, rtol=1e-9)
    np.testing.assert_allclose(scaled.rotation, base.rotation, atol=1e-9)


def test_rois_are_vectorised_over_people() -> None:
    a, b = person(center=(100, 100)), person(center=(400, 300), angle=0.7, scale=0.5)
    both = rois_of(a, b)
    for i, one in enumerate([rois_of(a), rois_of(b)]):
        np.testing.assert_allclose(both.center[i], one.center[0])
        np.testing.assert_allclose(both.size[i], one.size[0])
        np.testing.assert_allclose(both.rotation[i], one.rotation[0])
    assert len(rois_of(a, b, a)) == 3


def test_missing_hips_extrapolate_the_torso_down_the_body() -> None:
    """Upper body only (a webcam, or the hips below the frame): centre below the shoulders."""
    kp = person(center=(320, 400), angle=0.3)
    scores = np.ones((1, 17))
    scores[0, 11:] = 0.0  # hips, knees, ankles missing
    rois = rois_of(kp, scores=scores, h=420)
    full = rois_of(kp)
    shoulder_c = kp[[5, 6]].mean(axis=0)
    # Rotation from the face → shoulder direction: close to the true tilt.
    assert abs(rois.rotation[0] - 0.3) < 0.25
    # Centre on the far side of the shoulders from the face, at about a torso length.
    d = np.linalg.norm(rois.center[0] - shoulder_c)
    assert 60 < d < 160
    assert np.dot(rois.center[0] - shoulder_c, kp[0] - shoulder_c) < 0
    assert 0.5 < rois.size[0] / full.size[0] < 1.4


def test_missing_shoulders_use_the_hips_and_knees() -> None:
    kp = person()
    scores = np.ones((1, 17))
    scores[0, :11] = 0.0  # face and arms missing (e.g. the top of the frame)
    rois = rois_of(kp, scores=scores)
    np.testing.assert_allclose(rois.center[0], kp[[11, 12]].mean(axis=0))
    assert abs(rois.rotation[0]) < 1e-9
    assert rois.size[0] > 2 * 180  # still covers the legs


def test_no_torso_gives_an_upright_box_around_the_keypoints() -> None:
    kp = person()
    scores = np.zeros((1, 17))
    scores[0, [0, 1, 2, 9, 10]] = 0.9  # face and wrists only
    rois = rois_of(kp, scores=scores)
    pts = kp[[0, 1, 2, 9, 10]]
    np.testing.assert_allclose(rois.center[0], (pts.min(0) + pts.max(0)) / 2)
    assert rois.rotation[0] == 0.0
    assert rois.size[0] >= np.ptp(pts, axis=0).max()


def test_all_low_scores_still_give_a_region_from_every_keypoint() -> None:
    kp = person(center=(50, 60))
    rois = rois_of(kp, scores=np.full((1, 17), 0.01))
    np.testing.assert_allclose(rois.center[0], kp[[11, 12]].mean(axis=0))
    assert np.isfinite(rois.size).all() and rois.size[0] > 0


def test_non_finite_keypoints_are_ignored() -> None:
    kp = person()
    kp[[0, 9, 15]] = np.nan  # nose, a wrist and an ankle unknown
    rois = rois_of(kp)
    np.testing.assert_allclose(rois.center[0], person()[[11, 12]].mean(axis=0))
    assert np.isfinite(rois.size).all() and np.isfinite(rois.rotation).all()
    blind = rois_of(np.full((17, 2), np.nan), w=640, h=480)  # nothing known: the whole frame
    np.testing.assert_allclose(blind.center[0], (319.5, 239.5))
    assert blind.size[0] == 640 and blind.rotation[0] == 0


def test_person_partly_outside_the_frame_keeps_its_full_region() -> None:
    kp = person(center=(620, 470))  # legs below a 640 × 480 frame, still detected
    rois = rois_of(kp)
    np.testing.assert_allclose(rois.center[0], kp[[11, 12]].mean(axis=0))
    assert rois.size[0] == pytest.approx(rois_of(person()).size[0])


def test_no_people_and_bad_shapes() -> None:
    empty = rois_from_keypoints(np.zeros((0, 17, 2)), np.zeros((0, 17)), 640, 480)
    assert len(empty) == 0
    with pytest.raises(ValueError, match=r"keypoints: expected shape \('P', 17, 2\)"):
        rois_from_keypoints(np.zeros((2, 13, 2)), np.zeros((2, 13)), 640, 480)
    with pytest.raises(ValueError, match="scores"):
        rois_from_keypoints(np.zeros((2, 17, 2)), np.zeros((3, 17)), 640, 480)
    with pytest.raises(ValueError, match="frame size"):
        rois_from_keypoints(np.zeros((1, 17, 2)), np.ones((1, 17)), 0, 480)
    with pytest.raises(ValueError, match=r"Rois\.size"):
        Rois(np.zeros((1, 2)), np.array([-1.0]), np.zeros(1))


# ----------------------------------------------------------------------------- crops


def test_affine_round_trip_and_roi_corners() -> None:
    rois = Rois(np.array([[100.0, 80.0], [300.0, 200.0]]), np.array([50.0, 400.0]),
                np.array([0.3, -2.0]))  # fmt: skip
    a = roi_affines(rois)
    pts = np.random.default_rng(0).uniform(-500, 900, size=(2, 7, 2))
    back = apply_affines(invert_affines(a), apply_affines(a, pts))
    np.testing.assert_allclose(back, pts, atol=1e-9)
    np.testing.assert_allclose(apply_affines(a, rois.center[:, None])[:, 0], 127.5, atol=1e-9)
    # The ROI's up direction (rotated by r) maps to the crop's up, half a side away → top edge.
    up = np.stack([np.sin(rois.rotation), -np.cos(rois.rotation)], axis=1)
    top = apply_affines(a, (rois.center + up * rois.size[:, None] / 2)[:, None])[:, 0]
    np.testing.assert_allclose(top, [[127.5, -0.5], [127.5, -0.5]], atol=1e-9)


def test_crop_samples_where_the_affine_says() -> None:
    frame = np.zeros((300, 400, 3), np.uint8)
    cv2.circle(frame, (250, 120), 3, (255, 128, 0), -1)  # BGR
    rois = Rois(np.array([[200.0, 150.0]]), np.array([180.0]), np.array([0.6]))
    crops, affines = crop_rois(frame, rois)
    assert crops.shape == (1, CROP_SIZE, CROP_SIZE, 3) and crops.dtype == np.float32
    assert affines.shape == (1, 2, 3)
    expected = apply_affines(affines, np.array([[[250.0, 120.0]]]))[0, 0]
    ys, xs = np.nonzero(crops[0, :, :, 2] > 0.5)  # the blue channel of BGR is RGB's last
    np.testing.assert_allclose([xs.mean(), ys.mean()], expected, atol=0.6)
    # RGB order, [0, 1] range.
    centre = crops[0, round(expected[1]), round(expected[0])]
    np.testing.assert_allclose(centre, [0.0, 128 / 255, 1.0], atol=0.02)


def test_crop_outside_the_frame_is_black() -> None:
    frame = np.full((100, 100, 3), 200, np.uint8)
    rois = Rois(np.array([[95.0, 50.0]]), np.array([100.0]), np.array([0.0]))
    crops, _ = crop_rois(frame, rois)
    assert np.all(crops[0, 5:-5, :100] > 0.7)  # inside the frame
    assert np.all(crops[0, :, 141:] == 0.0)  # beyond the right edge (x > 100 px)
    with pytest.raises(ValueError, match="frame_bgr"):
        crop_rois(np.zeros((10, 10), np.uint8), rois)


# ----------------------------------------------------------------------------- decoding


def _raw(p: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ld = rng.uniform(0, 256, size=(p, 39, 5))
    ld[..., 3:] = rng.normal(0, 3, size=(p, 39, 2))
    world = rng.normal(0, 0.4, size=(p, 39, 3))
    flag = rng.uniform(0, 1, size=(p, 1))
    return ld.reshape(p, -1), world.reshape(p, -1), flag


def test_decode_maps_back_to_the_frame_and_unrotates_world() -> None:
    rng = np.random.default_rng(1)
    rois = Rois(np.array([[320.0, 240.0], [50.0, 400.0]]), np.array([256.0, 512.0]),
                np.array([0.0, np.pi / 2]))  # fmt: skip
    affines = roi_affines(rois)
    ld, world, flag = _raw(2, rng)
    b = decode_landmarks(ld, world, flag, affines)
    ld5, w3 = ld.reshape(2, 39, 5), world.reshape(2, 39, 3)
    # Person 0: crop = frame shifted, 1 px per px (edge → centre convention: −0.5).
    np.testing.assert_allclose(
        b.landmarks_2d[0], ld5[0, :33, :2] - 0.5 + np.array([320 - 127.5, 240 - 127.5])
    )
    np.testing.assert_allclose(b.world[0], w3[0, :33])
    np.testing.assert_allclose(b.z[0], ld5[0, :33, 2])
    # Person 1: 2 frame px per crop px, crop up = frame right: crop (dx, dy) → frame (−2dy, 2dx).
    d = ld5[1, :33, :2] - 0.5 - 127.5
    expected = np.stack([-2 * d[:, 1], 2 * d[:, 0]], -1) + np.array([50.0, 400.0])
    np.testing.assert_allclose(b.landmarks_2d[1], expected)
    np.testing.assert_allclose(b.z[1], 2 * ld5[1, :33, 2])
    np.testing.assert_allclose(b.world[1], np.stack([-w3[1, :33, 1], w3[1, :33, 0],
                                                     w3[1, :33, 2]], -1), atol=1e-12)  # fmt: skip
    sig = 1 / (1 + np.exp(-ld5[:, :33, 3:]))
    np.testing.assert_allclose(b.visibility, sig[..., 0])
    np.testing.assert_allclose(b.presence, sig[..., 1])
    np.testing.assert_allclose(b.pose_flag, flag[:, 0])
    assert b.aux_2d.shape == (2, 6, 2)


def test_skeleton_map_is_a_fixed_convex_map_of_the_landmarks() -> None:
    w = SKELETON_MAP
    assert w.shape == (NUM_JOINTS, NUM_LANDMARKS)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert np.all(w >= 0)
    bp = {n: i for i, n in enumerate(BLAZEPOSE_NAMES)}
    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    for name in COCO_NAMES:  # COCO joints taken directly
        assert w[j[name], bp[name]] == 1.0
    assert w[j["pelvis"], bp["left_hip"]] == w[j["pelvis"], bp["right_hip"]] == 0.5
    assert w[j["neck"], bp["left_shoulder"]] == 0.5
    assert w[j["head"], bp["left_ear"]] == 0.5
    assert w[j["left_hand"], bp["left_index"]] == w[j["left_hand"], bp["left_pinky"]] == 0.5
    assert w[j["right_toe"], bp["right_foot_index"]] == 1.0
    # Spine below chest, both between pelvis and neck.
    up = lambda name: w[j[name], bp["left_shoulder"]] * 2  # noqa: E731
    assert 0 < up("spine") < up("chest") < 1


def test_landmarks_to_skeleton_is_pelvis_relative() -> None:
    rng = np.random.default_rng(2)
    ld, world, flag = _raw(3, rng)
    b = decode_landmarks(ld, world, flag, roi_affines(rois_of(person(), person(), person())))
    j2, j3, conf = landmarks_to_skeleton(b)
    assert j2.shape == (3, NUM_JOINTS, 2) and j3.shape == (3, NUM_JOINTS, 3)
    assert conf.shape == (3, NUM_JOINTS)
    np.testing.assert_allclose(j3[:, 0], 0.0, atol=1e-12)
    hip_c = (b.world[:, 23] + b.world[:, 24]) / 2
    np.testing.assert_allclose(j3[:, JOINT_NAMES.index("left_knee")], b.world[:, 25] - hip_c)
    np.testing.assert_allclose(j2[:, JOINT_NAMES.index("pelvis")],
                               (b.landmarks_2d[:, 23] + b.landmarks_2d[:, 24]) / 2)  # fmt: skip
    assert np.all((conf >= 0) & (conf <= 1))


def test_batch_checks_its_shapes() -> None:
    z = np.zeros
    with pytest.raises(ValueError, match=r"LandmarkBatch.world: expected shape \(2, 33, 3\)"):
        LandmarkBatch(z((2, 33, 2)), z((2, 33)), z((2, 33)), z((2, 33)), z((2, 33, 2)),
                      z(2), z((2, 6, 2)))  # fmt: skip
    with pytest.raises(ValueError, match="ld_3d"):
        decode_landmarks(z((2, 190)), z((2, 117)), z((2, 1)), z((2, 2, 3)))


# ----------------------------------------------------------------------------- real model


@pytest.fixture(scope="module")
def landmarker() -> BlazePoseLandmarker:
    """The real converted BlazePose-full model, built through the project's build step."""
    from xnect_models.build import ensure_models

    path = ensure_models(None, names=["blazepose_full"])["blazepose_full"]
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    return BlazePoseLandmarker(
        ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    )


_COCO_FROM_H36M = {n: n for n in COCO_NAMES[5:]}  # limb joints share their names


def _h36m_frames(shared_data: Path, h36m: dict[str, Any]) -> list[dict[str, Any]]:
    names = h36m["joint_names"]
    out = []
    for f in h36m["frames"]:
        j2, j3 = np.asarray(f["joints_2d"]), np.asarray(f["joints_3d"])
        kp, sc = np.zeros((17, 2)), np.zeros(17)
        for i, n in enumerate(COCO_NAMES):
            if n in _COCO_FROM_H36M:
                kp[i], sc[i] = j2[names.index(n)], 1.0
        limbs = [names.index(n) for n in LIMB_NAMES]
        root = (j3[names.index("left_hip")] + j3[names.index("right_hip")]) / 2
        image = _imread(shared_data / "h36m" / f["image"])
        out.append({"image": image, "kp": kp, "sc": sc, "gt3d": j3[limbs] - root,
                    "gt2d": j2[limbs], "subject": f["subject"]})  # fmt: skip
    return out


def _run_frames(
    lm: BlazePoseLandmarker, frames: list[dict[str, Any]]
) -> tuple[LandmarkBatch, np.ndarray, np.ndarray]:
    """All frames' people in one batched call."""
    crops, affines = [], []
    for f in frames:
        image = f["image"]
        rois = rois_from_keypoints(f["kp"][None], f["sc"][None], image.shape[1], image.shape[0])
        c, a = crop_rois(image, rois)
        crops.append(c)
        affines.append(a)
    batch = lm.run(np.concatenate(crops), np.concatenate(affines))
    j2, j3, _ = landmarks_to_skeleton(batch)
    limbs = [JOINT_NAMES.index(n) for n in LIMB_NAMES]
    return batch, j2[:, limbs], j3[:, limbs]


def test_h36m_root_relative_mpjpe(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    """ROI from the ground-truth 2D joints, no alignment: MPJPE over the 12 limb joints."""
    frames = _h36m_frames(shared_data, h36m)
    batch, j2, j3 = _run_frames(landmarker, frames)
    gt3d = np.stack([f["gt3d"] for f in frames])
    gt2d = np.stack([f["gt2d"] for f in frames])
    mpjpe = np.linalg.norm(j3 - gt3d, axis=-1).mean(axis=1) * 1000
    err2d = np.linalg.norm(j2 - gt2d, axis=-1).mean(axis=1)
    for f, e3, e2 in zip(frames, mpjpe, err2d, strict=True):
        print(f"h36m {f['subject']}: MPJPE {e3:.1f} mm, 2D error {e2:.1f} px")
    print(f"h36m BlazePose-full mean root-relative MPJPE: {mpjpe.mean():.1f} mm")
    assert mpjpe.mean() <= 150.0
    assert err2d.mean() <= 20.0
    assert np.all(batch.pose_flag > 0.9)


def test_batched_call_equals_one_person_at_a_time(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    frames = _h36m_frames(shared_data, h36m)
    batch, _, _ = _run_frames(landmarker, frames)
    for i, f in enumerate(frames):
        single, _, _ = _run_frames(landmarker, [f])
        np.testing.assert_allclose(batch.landmarks_2d[i], single.landmarks_2d[0], atol=0.05)
        np.testing.assert_allclose(batch.world[i], single.world[0], atol=1e-4)
    empty = landmarker.run(np.zeros((0, 256, 256, 3), np.float32), np.zeros((0, 2, 3)))
    assert len(empty) == 0 and empty.world.shape == (0, 33, 3)
    with pytest.raises(ValueError, match="crops"):
        landmarker.run(np.zeros((1, 128, 128, 3), np.float32), np.zeros((1, 2, 3)))


def test_two_lanes_give_the_one_call_landmarks(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    """A batch split over two concurrent single-threaded lanes, in calls of any size, gives
    the people of the one-call batch, in the same order; cat/take keep every field together."""
    from xnect_models.build import ensure_models

    path = ensure_models(None, names=["blazepose_full"])["blazepose_full"]
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    lane = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    laned = BlazePoseLandmarker(landmarker.session, lane_session=lane, lanes=2)
    # one crop per call (a lane's crops in several calls, as CPU_CHUNK splits a crowd's)
    chunked = BlazePoseLandmarker(landmarker.session, chunk=1, lane_session=lane, lanes=2)
    frames = _h36m_frames(shared_data, h36m)
    one, _, _ = _run_frames(landmarker, frames)
    for other in (laned, chunked):
        two, _, _ = _run_frames(other, frames)
        assert len(one) == len(two) == len(frames) >= 3
        np.testing.assert_allclose(two.landmarks_2d, one.landmarks_2d, atol=0.05)
        np.testing.assert_allclose(two.world, one.world, atol=1e-4)
        np.testing.assert_allclose(two.pose_flag, one.pose_flag, atol=1e-4)
    back = LandmarkBatch.cat([one.take(np.array([2])), one.take(np.array([0, 1]))])
    np.testing.assert_array_equal(back.aux_2d, one.aux_2d[[2, 0, 1]])
    np.testing.assert_array_equal(back.visibility, one.visibility[[2, 0, 1]])
    with pytest.raises(ValueError, match="lanes"):
        BlazePoseLandmarker(landmarker.session, lanes=2)


def test_landmark_cuts_each_call_s_crops_on_its_lane_and_gives_what_run_does(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    """``landmark`` over several frames (one of them with nobody, one with a person twice)
    gives ``run`` on their crops, in order, on one session and over two lanes, call after
    call (each lane's buffers reused, grown for a larger call); a bad frame is refused."""
    from xnect_models.build import ensure_models

    path = ensure_models(None, names=["blazepose_full"])["blazepose_full"]
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    lane = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    laned = BlazePoseLandmarker(landmarker.session, chunk=2, lane_session=lane, lanes=2)
    frames = _h36m_frames(shared_data, h36m)
    images = [f["image"] for f in frames]
    rois = [
        rois_from_keypoints(f["kp"][None], f["sc"][None], f["image"].shape[1], f["image"].shape[0])
        for f in frames
    ]
    rois[1] = Rois(*(np.concatenate([a, a]) for a in (rois[1].center, rois[1].size,
                                                       rois[1].rotation)))  # fmt: skip
    rois[2] = Rois(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    cut = [crop_rois(image, r) for image, r in zip(images, rois, strict=True) if len(r)]
    want = landmarker.run(np.concatenate([c[0] for c in cut]), np.concatenate([c[1] for c in cut]))
    assert len(want) == sum(len(r) for r in rois) >= 4
    for lm in (landmarker, laned, laned):  # laned twice: its lanes' buffers are reused
        got = lm.landmark(images, rois)
        np.testing.assert_allclose(got.landmarks_2d, want.landmarks_2d, atol=0.05)
        np.testing.assert_allclose(got.world, want.world, atol=1e-4)
        np.testing.assert_allclose(got.pose_flag, want.pose_flag, atol=1e-4)
    one = laned.landmark(images[:1], rois[:1])  # a smaller call after larger ones
    np.testing.assert_allclose(one.world, want.world[:1], atol=1e-4)
    assert laned._local.buffers[0].shape[0] == 1  # the calling thread's, for its one crop
    laned.release_memory()  # the buffers go; the next calls make new ones
    assert getattr(laned._local, "buffers", None) is None
    np.testing.assert_allclose(laned.landmark(images, rois).world, want.world, atol=1e-4)
    assert len(laned.landmark(images[2:3], rois[2:3])) == 0
    with pytest.raises(ValueError, match="frame_bgr"):
        laned.landmark([images[0][:, :, 0]], rois[:1])
    with pytest.raises(ValueError, match="rois"):
        laned.landmark(images, rois[:1])


def test_lane_jobs_cover_the_batch_in_order_largest_first_and_end_one_crop_a_call() -> None:
    """The calls cover crops 0..p-1 once, in order; none is larger than the chunk; sizes never
    grow; the last ``lanes`` calls take one crop each (a lane slowed by other work then
    leaves the others less to wait for)."""
    assert [(j.start, j.stop) for j in lane_jobs(6, 2, 2)] == [(0, 2), (2, 4), (4, 5), (5, 6)]
    assert lane_jobs(0, 2, 2) == [] and lane_jobs(1, 2, 2) == [slice(0, 1)]
    for p in range(0, 30):
        for lanes, chunk in ((2, 2), (3, 2), (2, 3), (1, 16), (4, 1)):
            jobs = lane_jobs(p, lanes, chunk)
            sizes = [j.stop - j.start for j in jobs]
            assert [i for j in jobs for i in range(j.start, j.stop)] == list(range(p))
            assert all(1 <= n <= chunk for n in sizes)
            assert sizes == sorted(sizes, reverse=True)
            assert sizes[-min(p, lanes) :] == [1] * min(p, lanes) if p else sizes == []
    with pytest.raises(ValueError, match="lanes"):
        lane_jobs(4, 0, 2)


def test_rotated_frame_gives_rotated_landmarks_and_world(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    """Turning the image 90° clockwise turns the ROI, the 2D landmarks and the camera-axes
    world pose the same way: (x, y) → (−y, x), in metres and about the frame in pixels."""
    frame = _h36m_frames(shared_data, h36m)[0]
    h = frame["image"].shape[0]
    turned = dict(frame)
    turned["image"] = cv2.rotate(frame["image"], cv2.ROTATE_90_CLOCKWISE)
    turned["kp"] = np.stack([h - 1 - frame["kp"][:, 1], frame["kp"][:, 0]], axis=1)
    b0, j2_0, _ = _run_frames(landmarker, [frame])
    b1, j2_1, _ = _run_frames(landmarker, [turned])
    expected_2d = np.stack([h - 1 - j2_0[0, :, 1], j2_0[0, :, 0]], axis=1)
    assert np.linalg.norm(j2_1[0] - expected_2d, axis=1).mean() < 3.0
    w0, w1 = b0.world[0], b1.world[0]
    expected_world = np.stack([-w0[:, 1], w0[:, 0], w0[:, 2]], axis=1)
    assert np.linalg.norm(w1 - expected_world, axis=1).mean() < 0.02
    # Not trivially equal: the pose really turned.
    assert np.linalg.norm(w1 - w0, axis=1).mean() > 0.1


def test_upper_body_only_frames(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    """Frames cut just above the hips (a webcam's view): the region is extrapolated from the
    shoulders and the arms in view are still found; the cut-off ankles are marked not visible.
    Standing frames only (torso within 30° of vertical: the extrapolation assumes it)."""
    frames = []
    for f in _h36m_frames(shared_data, h36m):
        torso = f["kp"][[5, 6]].mean(0) - f["kp"][[11, 12]].mean(0)
        if abs(np.arctan2(torso[0], -torso[1])) > np.radians(30):
            continue
        cut = int(f["kp"][[11, 12], 1].min()) - 20
        g = dict(f)
        g["image"] = np.ascontiguousarray(f["image"][:cut])
        g["sc"] = f["sc"] * (f["kp"][:, 1] < cut - 5)
        frames.append(g)
    assert len(frames) >= 3
    batch, j2, _ = _run_frames(landmarker, frames)
    arms = [LIMB_NAMES.index(n) for n in LIMB_NAMES[:6]]
    gt2d = np.stack([f["gt2d"] for f in frames])[:, arms]
    inside = gt2d[..., 1] < np.array([f["image"].shape[0] for f in frames])[:, None] - 5
    err = np.linalg.norm(j2[:, arms] - gt2d, axis=-1)[inside]
    print(f"h36m upper body only: 2D error of {err.size} arm joints in view {err.mean():.1f} px")
    assert err.size >= 12 and err.mean() < 20.0
    _, _, conf = landmarks_to_skeleton(batch)
    shoulders = conf[:, [JOINT_NAMES.index("left_shoulder"), JOINT_NAMES.index("right_shoulder")]]
    ankles = conf[:, [JOINT_NAMES.index("left_ankle"), JOINT_NAMES.index("right_ankle")]]
    assert shoulders.min() > 0.8 and ankles.max() < 0.5


def test_tracking_rois_from_landmarks_agree_with_keypoint_rois(
    landmarker: BlazePoseLandmarker, shared_data: Path, h36m: dict[str, Any]
) -> None:
    """The model's auxiliary points give MediaPipe's next-frame region: close to ours, and a
    second pass from it keeps the accuracy."""
    frames = _h36m_frames(shared_data, h36m)
    batch, _, _ = _run_frames(landmarker, frames)
    ours = [
        rois_from_keypoints(f["kp"][None], f["sc"][None], *f["image"].shape[1::-1]) for f in frames
    ]
    tracked = rois_from_landmarks(batch)
    for i, r in enumerate(ours):
        assert np.linalg.norm(tracked.center[i] - r.center[0]) < 0.1 * r.size[0]
        assert 0.75 < tracked.size[i] / r.size[0] < 1.25
        assert abs(np.sin(tracked.rotation[i] - r.rotation[0])) < 0.3
    crops, affines = [], []
    for i, f in enumerate(frames):
        one = Rois(tracked.center[i : i + 1], tracked.size[i : i + 1], tracked.rotation[i : i + 1])
        c, a = crop_rois(f["image"], one)
        crops.append(c)
        affines.append(a)
    again = landmarker.run(np.concatenate(crops), np.concatenate(affines))
    _, j3, _ = landmarks_to_skeleton(again)
    limbs = [JOINT_NAMES.index(n) for n in LIMB_NAMES]
    gt3d = np.stack([f["gt3d"] for f in frames])
    mpjpe = np.linalg.norm(j3[:, limbs] - gt3d, axis=-1).mean() * 1000
    print(f"h36m second pass from the tracking ROI: MPJPE {mpjpe:.1f} mm")
    assert mpjpe <= 160.0


def test_coco_people_in_one_batch_oks(landmarker: BlazePoseLandmarker, coco: dict[str, Any],
                                      shared_data: Path) -> None:  # fmt: skip
    """ROI from each annotated person's ground-truth keypoints (≥ 5 labelled), every person of
    the 4 images in one call; OKS of the landmarks mapped back to the frames."""
    from xnect.evaluation import oks

    files = {im["id"]: im["file_name"] for im in coco["images"]}
    images: dict[int, np.ndarray] = {}
    crops, affines, gts, areas = [], [], [], []
    for ann in coco["annotations"]:
        k = np.asarray(ann["keypoints"], dtype=np.float64).reshape(17, 3)
        if (k[:, 2] > 0).sum() < 5:
            continue
        iid = ann["image_id"]
        image = images.setdefault(iid, _imread(shared_data / "coco" / files[iid]))
        rois = rois_from_keypoints(
            k[None, :, :2], (k[None, :, 2] > 0).astype(float), image.shape[1], image.shape[0]
        )
        c, a = crop_rois(image, rois)
        crops.append(c)
        affines.append(a)
        gts.append(k)
        areas.append(ann["area"])
    assert len(gts) >= 10 and len(images) == 4
    batch = landmarker.run(np.concatenate(crops), np.concatenate(affines))
    j2, _, conf = landmarks_to_skeleton(batch)
    coco_idx = [JOINT_NAMES.index(n) for n in COCO_NAMES]
    scores = np.diag(oks(j2[:, coco_idx], np.stack(gts), np.asarray(areas, dtype=float)))
    print(f"coco: OKS per person {np.round(scores, 2)}, mean {scores.mean():.3f}")
    assert scores.mean() >= 0.65
    # Labelled-visible keypoints get higher confidence than unlabelled ones on average.
    vis = np.stack(gts)[:, :, 2]
    c = conf[:, coco_idx]
    assert c[vis == 2].mean() > c[vis == 0].mean()
