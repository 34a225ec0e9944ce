"""The floor and the world frame on it: the plane's geometry, the robust fit from feet, the
root filter, and Stage III on synthetic walkers seen by cameras of known height and pitch
(the truth of ``xnect bench floor``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from xnect.tracking import roots
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.floor import FloorEstimator, FloorOptions, fit_floor
from xnect_bench.floor import synthetic


def test_world_frame_of_a_plane() -> None:
    g = GroundPlane(3.0, math.radians(25), math.radians(-4))
    back = GroundPlane.from_up(g.up, 3.0)
    assert (back.pitch, back.roll) == (pytest.approx(g.pitch), pytest.approx(g.roll))
    r = g.world_rotation
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(g.to_world(np.zeros(3)), [0.0, 3.0, 0.0])
    # A point on the floor has world height 0; the optical axis points along +z (and down).
    floor_pt = g.intersect_rays(np.array([0.1, 0.3, 1.0]))
    assert g.to_world(floor_pt)[1] == pytest.approx(0.0, abs=1e-9)
    axis = r @ np.array([0.0, 0.0, 1.0])
    assert axis[2] > 0 and axis[1] < 0 and abs(axis[0]) < 1e-12
    # Level camera: x to the camera's left, y up, z forward (Kinect's camera space).
    np.testing.assert_allclose(GroundPlane(1.5).world_rotation, np.diag([-1.0, -1.0, 1.0]))


def _feet(ground: GroundPlane, people: int, per_person: int, seed: int = 0):
    """Planted ankles of people walking on the floor, placed by a fit that has each person's
    size wrong by up to ±15 % (a constant per person) plus 3 % frame-to-frame noise."""
    rng = np.random.default_rng(seed)
    pts, ids = [], []
    for k in range(people):
        start = np.array([rng.uniform(-4, 4), 0.08, rng.uniform(4, 12)])
        walk = start + np.outer(np.linspace(0, 1, per_person), [rng.uniform(-3, 3), 0,
                                                                 rng.uniform(-3, 3)])  # fmt: skip
        cam = (walk - ground.camera_position) @ ground.world_rotation
        cam *= rng.uniform(0.85, 1.15) * rng.normal(1.0, 0.03, (per_person, 1))
        pts.append(cam)
        ids += [k] * per_person
    return np.concatenate(pts), np.full(len(ids), 0.08), np.array(ids)


@pytest.mark.parametrize(("height", "pitch"), [(3.0, 20.0), (1.4, 3.0), (7.0, 35.0)])
def test_floor_fit_from_feet_with_wrong_sizes_and_outliers(height: float, pitch: float) -> None:
    truth = GroundPlane(height, math.radians(pitch), math.radians(2.0))
    pts, off, ids = _feet(truth, 24, 40)
    pts[::25] *= 1.6  # 4 % of the feet badly placed
    floor = fit_floor(pts, off, ids, FloorOptions())
    err = math.degrees(math.acos(float(floor.plane.up @ truth.up)))
    print(f"{height} m, {pitch}°: normal {err:.2f}°, height {floor.plane.camera_height:.3f} m, "
          f"confidence {floor.confidence:.2f}")  # fmt: skip
    assert err < 2.0
    assert floor.plane.camera_height == pytest.approx(height, rel=0.05)
    assert floor.confidence > 0.5 and floor.source == "estimated"


def test_too_little_evidence_keeps_the_default_and_a_given_plane_wins() -> None:
    opts = FloorOptions()
    pts, off, ids = _feet(GroundPlane(3.0, 0.3), 1, 10)
    assert fit_floor(pts, off, ids, opts).source == "default"
    assert fit_floor(pts, off, ids, opts).confidence == 0.0
    given = GroundPlane(2.0, 0.2)
    est = FloorEstimator(opts, given)
    pts, off, ids = _feet(GroundPlane(3.0, 0.3), 10, 30)
    for i in range(0, len(pts), 10):
        est.add(pts[i : i + 10], off[i : i + 10], ids[i : i + 10])
    assert est.floor.plane == given and est.floor.source == "given" and est.floor.confidence == 1


def test_feet_on_a_line_never_tilt_the_floor_and_an_area_is_found_as_the_ring_turns() -> None:
    """One person walking a straight line: the feet span no area, so the default stays; once
    the ring of held feet (a small one here, wrapped many times) holds people walking across
    the floor, it is fitted."""
    plane = GroundPlane(3.0, 0.3)
    opts = FloorOptions(max_points=200, min_points=20)
    est = FloorEstimator(opts)
    line, off, ids = _feet(plane, 1, 400)  # one straight walk
    for i in range(0, 400, 2):
        est.add(line[i : i + 2], off[i : i + 2], ids[i : i + 2])
    assert est.floor.source == "default"
    pts, off, ids = _feet(plane, 8, 50)
    order = np.argsort(np.tile(np.arange(50), 8), kind="stable")  # frame by frame
    pts, off, ids = pts[order], off[order], ids[order]
    for i in range(0, len(pts), 8):
        est.add(pts[i : i + 8], off[i : i + 8], ids[i : i + 8])
    assert est.floor.source == "estimated"
    assert est.floor.plane.camera_height == pytest.approx(3.0, rel=0.1)  # 200 feet, sizes ±15 %
    held = est._points[: opts.max_points]  # the running sums are those of the held feet
    np.testing.assert_allclose(est._sum, held.sum(axis=0), atol=1e-9)
    np.testing.assert_allclose(est._outer, held.T @ held, atol=1e-8)


def test_root_filter_follows_walking_and_averages_depth_jitter() -> None:
    """A person walking at 1.4 m/s, turning once, seen with 0.3 m of jitter along the view ray
    and 3 cm across it: the filtered track is closer to the truth than the measurements, its
    speed stays near the true speed, and a wild measurement is skipped."""
    rng = np.random.default_rng(1)
    opts = roots.RootFilterOptions()
    fps, n = 25.0, 200
    t = np.arange(n) / fps
    path = np.where(t[:, None] < 4, np.array([0.0, 6.0]) + np.outer(t, [1.4, 0.0]),
                    np.array([5.6, 6.0]) + np.outer(t - 4, [0.0, 1.4]))  # fmt: skip
    ray = path / np.linalg.norm(path, axis=1, keepdims=True)
    across = np.stack([-ray[:, 1], ray[:, 0]], axis=1)
    meas = path + ray * rng.normal(0, 0.3, (n, 1)) + across * rng.normal(0, 0.03, (n, 1))
    meas[120] += ray[120] * 4.0  # a wrong match for one frame
    x, cov = roots.start(meas[:1], roots.ray_covariance(ray[:1], np.full(1, .3), np.full(1, .03)),
                         opts)  # fmt: skip
    out, skipped, run = [x[0, :2]], [], np.zeros(1, int)
    for i in range(1, n):
        r = roots.ray_covariance(ray[i : i + 1], np.full(1, 0.3), np.full(1, 0.03))
        x, cov = roots.predict(x, cov, np.full(1, 1 / fps), opts)
        x, cov, outlier = roots.correct(x, cov, meas[i : i + 1], r, run, opts)
        run = np.where(outlier, run + 1, 0)
        out.append(x[0, :2])
        skipped.append(bool(outlier[0]))
    est = np.array(out)
    err_meas = np.linalg.norm(meas - path, axis=1)[25:].mean()
    err_est = np.linalg.norm(est - path, axis=1)[25:].mean()
    speed = np.linalg.norm(np.diff(est, axis=0), axis=1)[25:] * fps
    raw_speed = np.linalg.norm(np.diff(meas, axis=0), axis=1)[25:] * fps
    print(f"error {err_meas:.3f} → {err_est:.3f} m; speed p95 {np.percentile(raw_speed, 95):.1f}"
          f" → {np.percentile(speed, 95):.2f} m/s")  # fmt: skip
    assert err_est < 0.5 * err_meas
    assert np.percentile(speed, 95) < 3.0 < np.percentile(raw_speed, 95)
    assert np.median(speed) == pytest.approx(1.4, abs=0.3)
    assert skipped[119] and sum(skipped) <= 3


def test_stage3_finds_the_floor_and_steadies_roots_on_synthetic_truth() -> None:
    """The must-show truth: walkers of wrong sizes seen by a camera 3 m up pitched 20°; the
    floor's normal within 3°, its height within 5 %, the root error at least 30 % below the
    reprojection fit's alone (the Stage III before the floor, on the same input)."""
    (cam,) = synthetic(cameras=((3.0, 20.0),), people=10, frames=200)["cameras"]
    print(cam)
    assert cam["floor"]["source"] == "estimated"
    assert cam["floor"]["found_at_frame"] is not None and cam["floor"]["found_at_frame"] < 30
    assert cam["normal_error_deg"] <= 3.0
    assert cam["height_error_pct"] <= 5.0
    assert cam["root_error_reduction_pct"] >= 30.0


def test_tracked_people_carry_the_world_frame() -> None:
    from xnect_bench.floor import _walkers

    ground = GroundPlane(2.5, math.radians(15))
    _, _, joints = _walkers(ground, 1, 2, 25.0, np.random.default_rng(0))
    from xnect.tracking.tracker import Tracker

    cam = Camera.from_fov(1280, 720, ground=ground)
    tracker = Tracker(cam)
    from xnect.pipeline.types import FramePoses
    from xnect.skeleton import NUM_JOINTS

    j2d = cam.project(joints[0])
    rel = joints[0] - joints[0][:, :1]
    fp = FramePoses(j2d.astype(np.float32), np.full((1, NUM_JOINTS), 0.9, np.float32),
                    rel.astype(np.float32), np.array([[*j2d[0].min(0), *j2d[0].max(0)]],
                                                     np.float32),
                    np.ones(1, np.float32), 1280, 720)  # fmt: skip
    (p,) = tracker.update(np.zeros((720, 1280, 3), np.uint8), fp, 1)
    np.testing.assert_allclose(p.world_joints, ground.to_world(p.joints_3d), atol=1e-9)
    np.testing.assert_allclose(p.world_root_position, p.world_joints[0])
    assert tracker.floor.source == "given"
    assert abs(p.world_joints[:, 1].min()) < 0.1  # standing on y = 0
    assert np.linalg.norm(p.world_root_rotation) == pytest.approx(1.0)


def test_a_body_too_small_for_the_floor_it_stands_on_is_not_reported() -> None:
    """vtest.avi's camera tripod: the landmark model gives it a person's 3D skeleton, so the
    fit puts it where a person of that pixel size would stand, three times farther than the
    floor under its foot. Beside a walker of the right size, on a given floor, the walker is
    reported on every frame and the small one never; without the floor both are, and with a
    floor that makes both too small."""
    from _synth import frame_poses, observe, person_lengths, walking_theta
    from xnect.tracking.tracker import Tracker

    ground = GroundPlane(2.5, math.radians(15))

    def to_camera(world: tuple[float, float, float]) -> np.ndarray:
        return (np.asarray(world) - ground.camera_position) @ ground.world_rotation

    frames = 30
    thetas = []
    for x in (-0.8, 0.8):  # roots 1 m above the floor, 6 m away
        th = walking_theta(frames)
        th[:, 0:3] = to_camera((x, 1.0, 6.0))
        thetas.append(th)
    lengths = [person_lengths(seed=1), person_lengths(seed=2)]
    small = Camera.from_fov(1280, 720)
    adult = observe(thetas, lengths, small, seed=3)
    # The second body as the camera sees it: a 0.3-scale figure on the same spot of the
    # floor (its root 0.3 m up), with the adult's 3D pose (what the landmark model predicts).
    tiny_theta = thetas[1].copy()
    tiny_theta[:, 0:3] = to_camera((0.8, 0.3, 6.0))
    tiny = observe([thetas[0], tiny_theta], [lengths[0], lengths[1] * 0.3], small, seed=3)
    # A given floor 0.6 m below the camera instead of 2.5 makes both too small: the floor is
    # what is wrong, and nobody is held back.
    wrong = GroundPlane(0.6, math.radians(15))
    for given, want in ((ground, {1}), (None, {1, 2}), (wrong, {1, 2})):
        camera = Camera.from_fov(1280, 720, ground=given)
        tracker = Tracker(camera)
        reported = []
        for t in range(frames):
            poses = frame_poses(adult, t, [0, 1], 1280, 720)
            poses.joints_2d[1] = tiny.joints_2d[t, 1]
            lo, hi = tiny.joints_2d[t, 1].min(axis=0), tiny.joints_2d[t, 1].max(axis=0)
            poses.boxes[1] = [*(lo - 10), *(hi + 10)]
            image = np.zeros((720, 1280, 3), np.uint8)
            reported.append({p.id for p in tracker.update(image, poses, 1 + t * 33_333)})
        assert all(r == want for r in reported), (given, reported)
