"""Camera intrinsics, projection and the ground plane, and camera-relative placement: the
person's distance from the reprojection term, and its size from the ground plane."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _synth import frame_poses, observe, person_lengths, render, walking_theta
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.floor import planted_feet
from xnect.tracking.tracker import Tracker

W, H = 1280, 720


def test_default_field_of_view_and_projection() -> None:
    cam = Camera.from_fov(W, H)  # 60° horizontal
    assert cam.fx == pytest.approx(W / 2 / math.tan(math.radians(30)))
    assert (cam.cx, cam.cy) == (W / 2, H / 2)
    # A point at the edge of the horizontal field of view projects onto the image border.
    edge = np.array([math.tan(math.radians(30)) * 4.0, 0.0, 4.0])
    np.testing.assert_allclose(cam.project(edge), [W, H / 2])
    pts = np.random.default_rng(0).normal(0, 1, (5, 3)) + np.array([0.0, 0.0, 5.0])
    np.testing.assert_allclose(cam.project(cam.rays(cam.project(pts)) * pts[:, 2:]),
                               cam.project(pts))  # fmt: skip
    jac = cam.project_jacobian(pts)
    eps = 1e-7
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        np.testing.assert_allclose(
            (cam.project(pts + d) - cam.project(pts)) / eps, jac[..., a], rtol=1e-4, atol=1e-3
        )


def test_intrinsics_text_and_errors() -> None:
    cam = Camera.from_intrinsics("1145.0,1143.8,512.5,515.4")
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (1145.0, 1143.8, 512.5, 515.4)
    with pytest.raises(ValueError, match="expected 4 numbers"):
        Camera.from_intrinsics("1,2,3")
    with pytest.raises(ValueError, match="finite"):
        Camera.from_intrinsics("nan,1000,320,240")
    with pytest.raises(ValueError, match=r"Camera\.fx"):
        Camera(-1.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="camera_height"):
        GroundPlane(0.0)


def test_ground_plane_geometry() -> None:
    g = GroundPlane(camera_height=1.5, pitch=math.radians(10))
    cam = Camera.from_fov(W, H, ground=g)
    rays = cam.rays(np.array([[W / 2, H - 1.0], [W / 2, 0.0]]))
    pts = g.intersect_rays(rays)
    np.testing.assert_allclose(g.height_above(pts[:1]), 0.0, atol=1e-9)
    assert np.isnan(pts[1]).all()  # looking up: never hits the floor
    up = g.intersect_rays(rays[:1], height=0.5)
    np.testing.assert_allclose(g.height_above(up), 0.5, atol=1e-9)


def _walk_on_floor(
    ground: GroundPlane, scale: float, frames: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """θ of a person standing on the floor of ``ground`` (ankles at 8 cm) and bone lengths."""
    lengths = person_lengths(scale, 9)
    th = walking_theta(frames, start=(0.3, 0.0, 5.0), amplitude=0.2)
    # Pitch the body with the camera so that it stands upright in the world.
    th[:, 4] = ground.pitch
    return th, lengths


def test_placement_from_reprojection_and_height_from_ground_plane() -> None:
    ground = GroundPlane(camera_height=1.6, pitch=math.radians(12))
    for scale in (0.9, 1.12):
        th, lengths = _walk_on_floor(ground, scale)
        cam = Camera.from_fov(W, H, ground=ground)
        obs0 = observe([th], [lengths], cam, 0, 0, 0)
        # Stand on the floor: the lowest foot joint at its planted height (ankle 8 cm, toe
        # 2 cm), by moving the root along the floor normal.
        _, above = planted_feet(obs0.positions[:, 0], ground)
        lift = -above
        th[:, 0:3] += lift[:, None] * ground.up
        obs = observe([th], [lengths], cam, noise_2d=1.0, noise_3d=0.01, drop=0.0, seed=2)
        # The per-frame 3D has the size of a standard person (scale 1), as a network predicts:
        # only the ground plane can tell the true size.
        obs.joints_3d[:] /= scale
        no_ground = Tracker(Camera.from_fov(W, H))
        with_ground = Tracker(cam)
        for t in range(th.shape[0]):
            img = render(W, H, [obs.joints_2d[t, 0]], [(0, 0, 200)], seed=t)
            fp = frame_poses(obs, t, [0], W, H)
            a = no_ground.update(img, fp, 1 + t * 33_333)[0]
            b = with_ground.update(img, fp, 1 + t * 33_333)[0]
        gt = obs.positions[-1, 0, 0]
        err_a = np.linalg.norm(a.root_position - gt)
        err_b = np.linalg.norm(b.root_position - gt)
        print(f"size ×{scale}: root error {err_a * 1e3:.0f} mm from reprojection only, "
              f"{err_b * 1e3:.0f} mm with the ground plane (scale {b.scale:.3f})")  # fmt: skip
        # Without the ground plane the depth is off by the size ratio; with it, recovered.
        assert abs(a.root_position[2] / gt[2] - 1 / scale) < 0.04
        assert b.scale == pytest.approx(scale, rel=0.04)
        assert err_b < 0.1 < err_a
