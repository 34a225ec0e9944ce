"""Skeleton fitting on motions generated from the skeleton itself with known θ, projected
through a camera with noise and dropped joints."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _synth import (
    Observed,
    frame_poses,
    observe,
    person_lengths,
    render,
    walking_theta,
)
from xnect.tracking.camera import Camera
from xnect.tracking.fitting import (
    FitProblem,
    energy,
    fit,
    initialise,
    translation_from_2d,
)
from xnect.tracking.kinematics import DOF_LAYOUT, forward_kinematics, within_limits
from xnect.tracking.one_euro import OneEuroParams
from xnect.tracking.tracker import Tracker, TrackerOptions

CAM = Camera.from_fov(1280, 720)
PLACES = [(-1.5, 4.0, 0.3), (0.0, 5.0, -0.5), (1.5, 6.0, 3.0), (0.5, 3.5, 1.2),
          (-0.7, 7.0, -2.0), (1.0, 4.5, 0.0)]  # fmt: skip


def _six_people(noise_2d: float, noise_3d: float, drop: float, seed: int) -> Observed:
    thetas = [
        walking_theta(40, start=(x, 0.3, z), yaw=yaw, phase=i)[[20]]
        for i, (x, z, yaw) in enumerate(PLACES)
    ]
    lengths = [person_lengths(1.0, i) for i in range(len(PLACES))]
    return observe(thetas, lengths, CAM, noise_2d, noise_3d, drop, seed)


def _problem(obs: Observed, t: int = 0, prev: np.ndarray | None = None) -> FitProblem:
    return FitProblem.new(
        obs.offsets, obs.joints_3d[t], obs.joints_2d[t], obs.confidence[t], theta_prev=prev
    )


def test_translation_from_2d_is_exact_without_noise() -> None:
    obs = _six_people(0.0, 0.0, 0.0, 0)
    gt = obs.theta[0]
    rel = obs.positions[0] - gt[:, None, 0:3]
    t = translation_from_2d(rel, obs.joints_2d[0], np.ones((6, rel.shape[1])), CAM)
    np.testing.assert_allclose(t, gt[:, 0:3], atol=1e-9)


def test_two_step_initialisation_recovers_exact_poses() -> None:
    obs = _six_people(0.0, 0.0, 0.0, 0)
    res = initialise(_problem(obs), CAM)
    pos = forward_kinematics(res.theta, obs.offsets).positions
    err = np.linalg.norm(pos - obs.positions[0], axis=-1)
    assert err.max() < 1e-4  # metres
    # Twists of spine, chest and neck about one vertical axis are redundant when the spine is
    # straight, so angles are compared as a mean.
    ang = np.degrees(np.abs(res.theta[:, 6:] - obs.theta[0][:, 6:]))
    print(f"noise-free init: max joint error {err.max() * 1e3:.4f} mm, "
          f"mean angle error {ang.mean():.2f} deg")  # fmt: skip
    assert ang.mean() < 1.5
    assert within_limits(res.theta).all()


def test_lm_converges_in_fewer_iterations_than_gradient_descent() -> None:
    obs = _six_people(2.0, 0.02, 0.1, 1)
    init = initialise(_problem(obs), CAM)
    prob = _problem(obs, prev=init.theta)
    results = {}
    for method in ("lm", "gd"):
        for iters in (3, 10, 100):
            t0 = time.perf_counter()
            r = fit(init.theta, prob, CAM, max_iter=iters, tol=0.0, method=method)
            ms = (time.perf_counter() - t0) * 1e3
            results[method, iters] = float(r.energy.sum())
            print(f"{method} {iters:3d} iterations: energy {r.energy.sum():.6f} ({ms:.1f} ms)")
    converged = results["lm", 100]
    assert results["lm", 3] < results["gd", 100]  # 3 LM steps beat 100 gradient steps
    assert results["lm", 10] <= converged * 1.01
    assert converged <= results["gd", 100]


@pytest.mark.parametrize("scale", [1.0, 1.15])
def test_normal_equations_match_finite_differences_of_the_energy(scale: float) -> None:
    """The compiled closed-form Jacobians: Jᵀr is half the energy's gradient (central finite
    differences, every DOF), and at a zero-residual θ JᵀJ is half its Hessian (second
    differences along random directions), with and without a size factor."""
    from dataclasses import replace

    from xnect.tracking.fitting import FitWeights, _evaluate

    obs = _six_people(1.0, 0.01, 0.1, 3)
    prob = replace(_problem(obs), scale=np.full(len(PLACES), scale))
    w = FitWeights()
    theta = obs.theta[0] + np.random.default_rng(0).normal(0, 0.02, obs.theta[0].shape)
    ev = _evaluate(theta, prob, CAM, w, normal=True)
    eps = 1e-6
    for d in range(theta.shape[1]):
        up, down = theta.copy(), theta.copy()
        up[:, d] += eps
        down[:, d] -= eps
        num = (_evaluate(up, prob, CAM, w, False).total
               - _evaluate(down, prob, CAM, w, False).total) / (2 * eps)  # fmt: skip
        np.testing.assert_allclose(2 * ev.g[:, d], num, rtol=1e-4, atol=1e-3,
                                   err_msg=DOF_LAYOUT.names[d])  # fmt: skip
    exact = _six_people(0.0, 0.0, 0.0, 3)
    prob0 = replace(_problem(exact), scale=np.ones(len(PLACES)))
    th0 = exact.theta[0]
    ev0 = _evaluate(th0, prob0, CAM, w, normal=True)
    rng = np.random.default_rng(1)
    for _ in range(5):
        v = rng.normal(0, 1, th0.shape)
        e = 1e-4
        second = (_evaluate(th0 + e * v, prob0, CAM, w, False).total
                  + _evaluate(th0 - e * v, prob0, CAM, w, False).total
                  - 2 * ev0.total) / e**2  # fmt: skip
        np.testing.assert_allclose(2 * np.einsum("pa,pab,pb->p", v, ev0.h, v), second,
                                   rtol=1e-3)  # fmt: skip


def test_energy_terms_are_zero_at_the_truth_without_noise() -> None:
    obs = _six_people(0.0, 0.0, 0.0, 2)
    terms = energy(obs.theta[0], _problem(obs, prev=obs.theta[0]), CAM)
    for name, v in terms.items():
        assert np.all(v < 1e-12), name


def test_tracked_sequence_errors_and_limits() -> None:
    t_frames = 60
    thetas = [
        walking_theta(t_frames, start=(-1.0, 0.3, 4.0), velocity=(0.4, 0, 0)),
        walking_theta(t_frames, start=(1.2, 0.3, 5.5), velocity=(-0.3, 0, 0.2), phase=1.0,
                      yaw=0.6),
    ]  # fmt: skip
    lengths = [person_lengths(1.0, 1), person_lengths(1.05, 2)]
    obs = observe(thetas, lengths, CAM, noise_2d=2.0, noise_3d=0.02, drop=0.1, seed=3)
    # Fitting alone (the 1€ filters opened up; their effect is measured on real video).
    open_filter = OneEuroParams(min_cutoff=30.0, beta=0.0)
    tracker = Tracker(CAM, TrackerOptions(filter_2d=open_filter, filter_3d=open_filter))
    mpjpe, root, ang, raw = [], [], [], []
    for t in range(t_frames):
        img = render(1280, 720, list(obs.joints_2d[t]), [(0, 0, 255), (255, 0, 0)], seed=t)
        out = tracker.update(img, frame_poses(obs, t, [0, 1], 1280, 720), 1 + t * 33_333)
        assert [p.id for p in out] == [1, 2]
        for k, p in enumerate(out):
            assert within_limits(p.dofs[None])[0]
            assert np.all(p.tracking_state >= 0) and np.all(p.tracking_state <= 2)
            if t < 10:
                continue
            gt = obs.positions[t, k]
            rel, rel_gt = p.joints_3d - p.joints_3d[0], gt - gt[0]
            mpjpe.append(np.linalg.norm(rel - rel_gt, axis=-1).mean())
            raw.append(np.linalg.norm(obs.joints_3d[t, k] - rel_gt, axis=-1).mean())
            root.append(np.linalg.norm(p.root_position - gt[0]))
            ang.append(np.abs(p.dofs[6:] - obs.theta[t, k, 6:]))
    ang_all = np.degrees(np.mean(ang))
    limb = [i - 6 for i, n in enumerate(DOF_LAYOUT.names)
            if n.split("_r")[0].endswith(("shoulder", "elbow", "hip", "knee"))]  # fmt: skip
    ang_limb = np.degrees(np.mean(np.stack(ang)[:, limb]))
    print(
        f"tracked: root-relative MPJPE {np.mean(mpjpe) * 1e3:.1f} mm (input "
        f"{np.mean(raw) * 1e3:.1f} mm), root position {np.mean(root) * 1e3:.1f} mm, "
        f"joint angles {ang_all:.2f} deg (all 40), {ang_limb:.2f} deg (shoulders, elbows, "
        "hips, knees)"
    )
    assert np.mean(mpjpe) < np.mean(raw)  # fitting + filtering beats the noisy input
    assert np.mean(mpjpe) < 0.025
    assert np.mean(root) < 0.06
    # Short torso bones (10–22 cm) under 2 cm noise make pelvis/spine pitch uncertain (≈ 15°);
    # the limbs are better determined.
    assert ang_all < 10.0
    assert ang_limb < 7.0


def test_recovery_reinitialises_a_track_whose_gradients_explode() -> None:
    """From frame 40 the 3D input contradicts the 2D (an upside-down pose, as after a wrong
    match): the fitted skeleton stays far from the 3D prediction and after 30 frames the
    track restarts."""
    t_frames = 80
    theta = walking_theta(t_frames, start=(-0.8, 0.3, 4.0), velocity=(0.3, 0, 0))
    obs = observe([theta], [person_lengths(1.0, 1)], CAM, seed=3)
    bad = obs.joints_3d.copy()
    bad[40:] = -bad[40:]
    obs = Observed(obs.theta, obs.positions, obs.joints_2d, bad, obs.confidence, obs.offsets)
    tracker = Tracker(CAM)
    ids = []
    for t in range(t_frames):
        img = render(1280, 720, [obs.joints_2d[t, 0]], [(0, 0, 200)], seed=t)
        ids.append([p.id for p in tracker.update(img, frame_poses(obs, t, [0], 1280, 720),
                                                 1 + t * 33_333)])  # fmt: skip
    assert all(i == [1] for i in ids[: 40 + 29])
    assert ids[40 + 30] == [2]  # re-initialised as a new track on the 30th bad frame
