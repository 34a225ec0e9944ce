"""The compiled per-frame steps of Stage III against the numpy expressions they replaced
(written out here as the references), on random inputs with missing values and edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from xnect.skeleton import PARENTS
from xnect.tracking import kernels
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.fitting import FitProblem
from xnect.tracking.floor import FOOT_HEIGHTS, FOOT_JOINTS, FloorEstimator, FloorOptions
from xnect.tracking.identity import TORSO_JOINTS, _smoothing_band, _smoothing_matrix
from xnect.tracking.kinematics import DOF_AXIS, DOF_JOINT, DOF_LAYOUT

J = 28
# The skeleton arguments of the pose kernels: parents, each DOF's joint and axis, rotations.
_SKELETON = (np.array(PARENTS, np.int64), DOF_JOINT, DOF_AXIS, DOF_LAYOUT.kind == 1)


def _camera(cam: Camera) -> np.ndarray:
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy])


def _warm_start(theta: np.ndarray, prob: FitProblem, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The numpy of the warm start: each pose's root translation from translation_from_2d,
    kept where it is defined (which people: the second result)."""
    from xnect.tracking.fitting import translation_from_2d
    from xnect.tracking.kinematics import forward_kinematics

    rel = forward_kinematics(theta, prob.offsets).positions - theta[:, None, 0:3]
    t0 = translation_from_2d(prob.scale[:, None, None] * rel, prob.target_2d, prob.weight_2d,
                             cam, fallback_depth=None)  # fmt: skip
    out = theta.copy()
    ok = np.isfinite(t0).all(axis=1)
    out[ok, 0:3] = t0[ok]
    return out, ok


def _detections(rng: np.random.Generator, p: int) -> tuple[np.ndarray, ...]:
    j2d = rng.uniform(-50, 700, (p, J, 2)).astype(np.float32)
    conf = rng.uniform(-0.2, 1.2, (p, J)).astype(np.float32)
    j3d = rng.normal(0, 0.5, (p, J, 3)).astype(np.float32)
    boxes = rng.uniform(0, 600, (p, 4)).astype(np.float32)
    for a, bad in ((j2d, np.nan), (j2d, np.inf), (conf, np.nan), (j3d, np.nan), (j3d, -np.inf)):
        a.reshape(-1)[rng.random(a.size) < 0.08] = bad
    boxes[0, 1], boxes[-1, 2] = np.nan, np.inf
    return j2d, conf, j3d, boxes


def _reference_inputs(j2d, conf, j3d, boxes, keep):  # the numpy of tracker._Detections.of
    raw2 = j2d[keep].astype(np.float64)
    c = np.clip(conf[keep].astype(np.float64), 0.0, 1.0)
    c[np.isnan(c)] = 0.0
    fin2 = np.all(np.isfinite(raw2), axis=-1)
    c = np.where(fin2, c, 0.0)
    p2 = np.where(fin2[..., None], raw2, 0.0)
    raw3 = j3d[keep].astype(np.float64)
    fin3 = np.all(np.isfinite(raw3), axis=-1)
    seen = (c >= 0.3)[..., None]
    lo = np.where(seen, p2, np.inf).min(axis=1)
    hi = np.where(seen, p2, -np.inf).max(axis=1)
    bodies = np.where(np.isfinite(lo).all(axis=1)[:, None], np.hstack([lo, hi]), 0.0)
    return (p2, c, np.where(fin3[..., None], raw3, 0.0), fin3,
            np.nan_to_num(boxes[keep].astype(np.float64)),
            np.where(np.isfinite(raw2), raw2, np.nan),
            np.where(fin3[..., None], raw3, np.nan), bodies)  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detection_inputs_torso_boxes_and_cover_match_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    j2d, conf, j3d, boxes = _detections(rng, 7)
    conf[2] = 0.0  # nobody confident: no body box, the fallback torso box
    keep = np.array([0, 2, 3, 5, 6])
    got = kernels.detection_inputs(j2d, conf, j3d, boxes, keep, 0.3)
    for g, want in zip(got, _reference_inputs(j2d, conf, j3d, boxes, keep), strict=True):
        np.testing.assert_array_equal(g, want)
    p2, c, bodies = got[0], got[1], got[7]
    # Torso boxes: the numpy of identity.torso_boxes before it was compiled.
    floats = []
    for i in range(len(keep)):
        pts, cc = p2[i, TORSO_JOINTS], c[i, TORSO_JOINTS]
        ok = (cc >= 0.3) & np.isfinite(pts).all(axis=1)
        if ok.sum() >= 3:
            lo, hi = pts[ok].min(axis=0), pts[ok].max(axis=0)
            w = hi[0] - lo[0]
            floats.append([lo[0] + 0.1 * w, lo[1], hi[0] - 0.1 * w, hi[1]])
        else:
            x0, y0, x1, y1 = got[4][i]
            floats.append([x0 + 0.25 * (x1 - x0), y0 + 0.2 * (y1 - y0),
                           x1 - 0.25 * (x1 - x0), y0 + 0.55 * (y1 - y0)])  # fmt: skip
    want = np.nan_to_num(np.array(floats))
    want[:, [0, 2]] = np.clip(want[:, [0, 2]], 0, 640)
    want[:, [1, 3]] = np.clip(want[:, [1, 3]], 0, 480)
    torsos = kernels.torso_box_pixels(p2, c, TORSO_JOINTS, got[4], 0.3, 640, 480)
    np.testing.assert_array_equal(torsos, np.round(want).astype(np.int64))
    # Cover: the largest share of a torso inside another body box.
    t, b = torsos.astype(np.float64), bodies
    lo = np.maximum(t[:, None, :2], b[None, :, :2])
    hi = np.minimum(t[:, None, 2:], b[None, :, 2:])
    w, h = np.moveaxis(np.clip(hi - lo, 0.0, None), -1, 0)
    share = w * h / np.maximum((t[:, 2] - t[:, 0]) * (t[:, 3] - t[:, 1]), 1.0)[:, None]
    np.fill_diagonal(share, 0.0)
    np.testing.assert_array_equal(kernels.covered_share(t, b), share.max(axis=1))


def test_histogram_smoothing_matches_numpy() -> None:
    rng = np.random.default_rng(3)
    counts = rng.poisson(0.5, (4, 30, 30)).astype(np.float64)
    counts[2] = 0.0  # an empty box stays empty
    kh, ks = _smoothing_matrix(30, 1.0), _smoothing_matrix(30, 2.5)
    h = kh[None] @ counts @ ks.T[None]
    total = h.reshape(4, -1).sum(axis=1)
    want = (h / np.where(total > 0, total, 1.0)[:, None, None]).astype(np.float32)
    got = kernels.smooth_normalise(counts, *_smoothing_band(30, 1.0), *_smoothing_band(30, 2.5))
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_planted_feet_and_placement_frames_match_numpy() -> None:
    rng = np.random.default_rng(4)
    pos = rng.normal(0, 1, (6, J, 3)) + np.array([0.0, 0.0, 5.0])
    plane = GroundPlane(1.6, 0.3, -0.05)
    above = plane.height_above(pos[:, FOOT_JOINTS]) - FOOT_HEIGHTS
    k, h = kernels.planted_feet(pos, FOOT_JOINTS, FOOT_HEIGHTS, plane.up, plane.camera_height)
    np.testing.assert_array_equal(k, np.argmin(above, axis=1))
    np.testing.assert_allclose(h, above.min(axis=1), atol=1e-12)
    size, x, height = rng.uniform(0.8, 1.2, 6), rng.normal(0, 2, (6, 4)), rng.normal(0, 1, 6)
    rot = plane.world_rotation
    root_q = rng.normal(0, 1, (6, 4))
    root_q /= np.linalg.norm(root_q, axis=1, keepdims=True)
    cov = rng.normal(0, 0.2, (6, 4, 4))
    cov = cov @ cov.transpose(0, 2, 1)  # positive definite
    skipped = np.array([False, True, False, False, True, False])
    world, camera, world_q, sd, state = kernels.floor_frames(
        pos, size, x, height, rot, plane.camera_height, plane.world_quaternion, root_q, cov,
        skipped, 0.25,
    )  # fmt: skip
    a, b, c = cov[:, 0, 0], 0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), cov[:, 1, 1]
    want_sd = np.sqrt(0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b))
    np.testing.assert_allclose(sd, want_sd, atol=1e-12)
    np.testing.assert_array_equal(state, np.where((want_sd > 0.25) | skipped, 1, 2))
    root = np.stack([x[:, 0], height, x[:, 1]], axis=1)
    want = root[:, None] + ((pos - pos[:, :1]) * size[:, None, None]) @ rot.T
    np.testing.assert_allclose(world, want, atol=1e-12)
    np.testing.assert_allclose(camera, (want - plane.camera_position) @ rot, atol=1e-12)
    ax, ay, az, aw = plane.world_quaternion
    bx, by, bz, bw = root_q.T
    want_q = np.stack([aw * bx + ax * bw + ay * bz - az * by,
                       aw * by - ax * bz + ay * bw + az * bx,
                       aw * bz + ax * by - ay * bx + az * bw,
                       aw * bw - ax * bx - ay * by - az * bz], axis=1)  # fmt: skip
    want_q = np.where(want_q[:, 3:] < 0, -want_q, want_q)  # w ≥ 0
    np.testing.assert_allclose(world_q, want_q, atol=1e-12)


@pytest.mark.parametrize("use_plane", [True, False])
def test_feet_distances_match_numpy(use_plane: bool) -> None:
    rng = np.random.default_rng(5)
    p = 40
    plane = GroundPlane(2.0, 0.35, 0.02)
    pos = rng.normal(0, 0.3, (p, J, 3)) + np.c_[rng.uniform(-3, 3, p), rng.uniform(-1, 2, p),
                                                rng.uniform(1, 15, p)][:, None]  # fmt: skip
    pos[0, FOOT_JOINTS] = [0.0, -2.5, 0.0]  # a foot level with the camera's centre: no floor
    feet = rng.integers(0, len(FOOT_JOINTS), p)
    box_h, log_size = rng.uniform(30, 400, p), rng.normal(0, 0.1, p)
    foot_px, var_size = 2.0 + 0.01 * box_h, rng.uniform(0.001, 0.02, p)
    got = kernels.feet_distances(pos, feet, FOOT_JOINTS, FOOT_HEIGHTS, use_plane, plane.up,
                                 plane.camera_height, box_h, foot_px, log_size, var_size,
                                 800.0, 0.05)  # fmt: skip
    var_pred = var_size + (3.0 / box_h) ** 2
    if not use_plane:
        want = (log_size, np.sqrt(var_pred), log_size, var_size, np.full(p, np.nan))
    else:
        up, h = plane.up, plane.camera_height
        foot, c = pos[np.arange(p), FOOT_JOINTS[feet]], FOOT_HEIGHTS[feet]
        sin_b = -(foot @ up) / np.maximum(np.linalg.norm(foot, axis=1), 1e-9)
        with np.errstate(divide="ignore", invalid="ignore"):
            log_floor = np.log((c - h) / (foot @ up))
            cot_b = np.sqrt(np.maximum(1.0 - sin_b**2, 0.0)) / sin_b
        var_floor = (cot_b * foot_px / 800.0) ** 2 + (0.05 / (h - c)) ** 2
        meets = (sin_b > 0.02) & np.isfinite(log_floor) & (h > c)
        ok = meets & (np.abs(log_floor) < 0.7)
        assert 0 < ok.sum() < meets.sum() < p
        m, var_floor = np.where(ok, log_floor, 0.0), np.where(ok, var_floor, 1.0)
        w_floor, w_pred = np.where(ok, 1.0 / var_floor, 0.0), 1.0 / var_pred
        gain = np.where(ok, var_size / (var_size + var_floor), 0.0)
        want = ((w_floor * m + w_pred * log_size) / (w_floor + w_pred),
                1.0 / np.sqrt(w_floor + w_pred), log_size + gain * (m - log_size),
                (1.0 - gain) * var_size, np.where(meets, log_floor, np.nan))  # fmt: skip
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-15)


def test_the_floor_ring_keeps_the_sums_of_the_feet_it_holds() -> None:
    rng = np.random.default_rng(6)
    est = FloorEstimator(FloorOptions(max_points=50, min_points=10**6))  # never refits
    held = []
    for _ in range(40):
        n = int(rng.integers(0, 5))
        feet = rng.normal(0, 1, (n, 3))
        est.add(feet, np.full(n, 0.08), np.arange(n))
        held = (held + list(feet))[-50:]
    h = np.array(held)
    np.testing.assert_allclose(est._sum, h.sum(axis=0), atol=1e-9)
    np.testing.assert_allclose(est._outer, h.T @ h, atol=1e-9)
    np.testing.assert_array_equal(np.sort(est._points[: len(h)], axis=0), np.sort(h, axis=0))


def test_match_cost_matches_the_dissimilarities_it_sums() -> None:
    from xnect.tracking.identity import MatchWeights, appearance_distance, pose_distances

    rng = np.random.default_rng(7)
    n, m = 4, 5
    hists = rng.random((n, 30, 30)).astype(np.float32)
    hists /= hists.sum(axis=(1, 2), keepdims=True)
    app = rng.random((m, 30, 30)).astype(np.float32)
    app /= app.sum(axis=(1, 2), keepdims=True)
    app[1] = 0.0  # a track with no appearance yet
    base = rng.uniform(100, 500, (1, J, 2))
    j2d, raw = base + rng.normal(0, 15, (n, J, 2)), base + rng.normal(0, 15, (m, J, 2))
    conf, tconf = rng.random((n, J)), rng.random((m, J))
    tconf[2] = 0.0  # no joint in common: the 2D distance is "big", outside the gate
    j3d, raw3 = rng.normal(0, 0.3, (n, J, 3)), rng.normal(0, 0.3, (m, J, 3))
    vel, dt, box_h = rng.normal(0, 30, (m, 2)), rng.uniform(0.03, 0.5, m), rng.uniform(50, 300, m)
    w = MatchWeights()
    # The tracks as rows of a larger table, in another order.
    order = rng.permutation(m + 2)
    rows = np.argsort(order)[:m]  # table row of track b: rows[b]

    def table(a: np.ndarray) -> np.ndarray:
        out = np.zeros((m + 2, *a.shape[1:]), a.dtype)
        out[rows] = a
        return out

    box = np.zeros((m, 4))
    box[:, 3] = box_h
    got = kernels.match_cost(hists, j2d, conf, j3d, rows, table(app), table(raw), table(vel), dt,
                             table(tconf), table(box), table(raw3), w.appearance, w.pose_2d,
                             w.pose_3d, w.max_cost, w.gate_2d, 0.3, 1e6)  # fmt: skip
    d2, d3 = pose_distances(j2d, conf, raw + vel[:, None] * dt[:, None, None], tconf, box_h,
                            j3d, raw3)  # fmt: skip
    cost = w.appearance * appearance_distance(hists, app) + w.pose_2d * d2 + w.pose_3d * d3
    want = np.where((d2 > w.gate_2d) | (cost > w.max_cost), np.inf, cost)
    assert np.isinf(want).any() and np.isfinite(want).any()
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_warm_start_matches_the_closed_form_translation() -> None:
    from xnect.tracking.kinematics import (
        NUM_DOFS,
        bone_offsets,
        forward_kinematics,
        rest_lengths,
    )

    rng = np.random.default_rng(8)
    p, cam = 5, Camera.from_fov(1280, 720)
    theta = rng.normal(0, 0.3, (p, NUM_DOFS))
    theta[:, 2] = rng.uniform(2, 8, p)
    off = bone_offsets(np.tile(rest_lengths(), (p, 1)))
    moved = theta.copy()
    moved[:, 0:3] += [0.3, -0.1, 0.5]  # the people moved since the last frame
    target = cam.project(forward_kinematics(moved, off).positions)
    conf = rng.uniform(0.2, 1.0, (p, J))
    conf[3, 2:] = 0.0  # too few joints: the translation is kept as it was
    prob = FitProblem.new(off, np.zeros((p, J, 3)), target, conf,
                          scale=rng.uniform(0.9, 1.1, p))  # fmt: skip
    want, ok = _warm_start(theta, prob, cam)
    assert ok.sum() == p - 1
    got = kernels.warm_start(theta, prob.offsets, prob.scale, prob.target_2d, prob.weight_2d,
                             _camera(cam), *_SKELETON)  # fmt: skip
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_principal_extents_match_numpy() -> None:
    from xnect.tracking.floor import _extents

    rng = np.random.default_rng(9)
    spread = rng.normal(0, 1, (200, 3)) * [3.0, 1.0, 0.01]  # feet on a floor
    turn = np.linalg.qr(rng.normal(0, 1, (3, 3)))[0]
    line = np.outer(rng.uniform(0, 5, 200), [0.6, 0.0, 0.8]) + np.array([1.0, 1.5, 4.0])  # a line
    for pts in (spread, spread @ turn.T + [0.5, 1.4, 6.0], line, np.ones((200, 3)),
                rng.normal(0, 1, (200, 3)) * [0.0, 2.0, 1.0]):  # fmt: skip
        cov = np.cov(pts.T, bias=True)
        want = np.sqrt(np.clip(np.linalg.eigvalsh(cov)[::-1], 0, None))
        got = _extents(pts.sum(axis=0), pts.T @ pts, 200)
        # The closed form loses precision where two eigenvalues meet (a line: two zeros),
        # to a tenth of a millimetre; the area check asks for half a metre.
        np.testing.assert_allclose(got, want, atol=2e-4)


def test_track_problem_and_posed_match_their_numpy() -> None:
    from xnect.tracking.fitting import JOINT_WEIGHTS_2D
    from xnect.tracking.kinematics import (
        NUM_DOFS,
        bone_offsets,
        forward_kinematics,
        rest_lengths,
    )

    rng = np.random.default_rng(10)
    n, rows = 6, np.array([4, 1, 2])
    bone_sum, bone_count = rng.uniform(0, 3, (n, J)), rng.integers(0, 4, (n, J)).astype(float)
    in_3d, in_2d, conf = (
        rng.normal(0, 0.4, (n, J, 3)),
        rng.uniform(0, 700, (n, J, 2)),
        rng.random((n, J)),
    )
    fin3 = rng.random((n, J)) > 0.2
    in_2d[1, 3, 0], conf[2, 5], conf[4, 6] = np.nan, np.nan, 1.5
    rest = rest_lengths()
    unit = bone_offsets(np.ones((1, J)))[0]
    got = kernels.track_problem(rows, bone_sum, bone_count, rest, unit, fin3, in_3d, in_2d,
                                conf, JOINT_WEIGHTS_2D)  # fmt: skip
    count = bone_count[rows]
    lengths = np.where(count > 0, bone_sum[rows] / np.maximum(count, 1), rest)
    want = FitProblem.new(bone_offsets(lengths), np.where(fin3[rows][..., None], in_3d[rows],
                          np.nan), in_2d[rows], conf[rows])  # fmt: skip
    for g, w in zip(got, (want.offsets, want.target_3d, want.weight_3d, want.target_2d,
                          want.weight_2d), strict=True):  # fmt: skip
        np.testing.assert_array_equal(g, w)
    theta = rng.normal(0, 0.4, (3, NUM_DOFS))
    theta[:, 2] = [3.0, 0.0, -1.0]  # a root at and behind the camera: projected at 1 mm
    scale, cam = rng.uniform(0.9, 1.1, 3), Camera.from_fov(640, 480)
    pos, quats, px = kernels.posed(theta, want.offsets, scale, _camera(cam), *_SKELETON)
    pose = forward_kinematics(theta, want.offsets, scale)
    np.testing.assert_allclose(pos, pose.positions, atol=1e-12)
    np.testing.assert_allclose(quats, pose.quaternions(), atol=1e-12)
    np.testing.assert_allclose(px, cam.project(pose.positions), atol=1e-9)


def test_sample_grids_match_numpy() -> None:
    rng = np.random.default_rng(11)
    b = rng.integers(-50, 700, (30, 4))
    b[:, 2:] = b[:, :2] + rng.integers(-3, 300, (30, 2))  # some empty, some 1 px, some large
    got_b, got_steps = kernels.sample_grids(b, 640, 480, 2500)
    c = np.clip(b, 0, [640, 480] * 2)
    bw, bh = c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]
    want_b = np.where(((bw < 2) | (bh < 2))[:, None], 0, c)
    want_steps = np.maximum(1, np.ceil(np.sqrt(np.maximum(bw * bh, 0) / 2500))).astype(np.int64)
    assert (want_b.sum(axis=1) == 0).any() and (want_steps > 1).any()
    np.testing.assert_array_equal(got_b, want_b)
    np.testing.assert_array_equal(got_steps, want_steps)


@pytest.mark.parametrize("shape", [(1, 1), (1, 4), (3, 1), (4, 4), (3, 6)])
def test_assign_matches_its_numpy(shape: tuple[int, int]) -> None:
    from scipy.optimize import linear_sum_assignment
    from xnect.tracking.identity import assign

    rng = np.random.default_rng(12)
    for _ in range(20):
        cost = rng.random(shape)
        cost[rng.random(shape) < 0.3] = np.inf
        n, m = shape
        if n == 1 or m == 1:
            k = int(np.argmin(cost))
            rows, cols = np.array([k // m]), np.array([k % m])
        else:
            rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
        keep = np.isfinite(cost[rows, cols])
        want = np.stack([rows[keep], cols[keep]], axis=1)
        matches, free_rows, free_cols = assign(cost)
        np.testing.assert_array_equal(matches, want)
        np.testing.assert_array_equal(free_rows, np.setdiff1d(np.arange(n), want[:, 0]))
        np.testing.assert_array_equal(free_cols, np.setdiff1d(np.arange(m), want[:, 1]))


def test_fit_tracks_is_warm_start_then_fit_then_clip() -> None:
    from xnect.tracking.fitting import fit, fit_tracks
    from xnect.tracking.kinematics import (
        NUM_DOFS,
        bone_offsets,
        clip_to_limits,
        forward_kinematics,
        rest_lengths,
    )

    rng = np.random.default_rng(13)
    n, rows, cam = 5, np.array([3, 0, 4]), Camera.from_fov(1280, 720)
    theta = clip_to_limits(rng.normal(0, 0.3, (n, NUM_DOFS)))
    theta[:, 2] = rng.uniform(3, 6, n)
    rest, unit = rest_lengths(), bone_offsets(np.ones((1, J)))[0]
    pos = forward_kinematics(theta, bone_offsets(np.tile(rest, (n, 1)))).positions
    fields = {
        "bone_sum": rng.uniform(0, 2, (n, J)), "bone_count": rng.integers(0, 3, (n, J)) * 1.0,
        "finite_3d": rng.random((n, J)) > 0.1, "in_3d": pos - pos[:, :1],
        "in_2d": cam.project(pos) + rng.normal(0, 3, (n, J, 2)), "conf": rng.random((n, J)),
        "scale": rng.uniform(0.9, 1.1, n), "theta": theta,
        "theta_prev": theta + rng.normal(0, 0.01, theta.shape),
        "has_prev": np.array([True, False, True, True, False]),
    }  # fmt: skip
    got, rms = fit_tracks(rows, fields, rest, unit, cam)
    f = fields
    count = f["bone_count"][rows]
    lengths = np.where(count > 0, f["bone_sum"][rows] / np.maximum(count, 1), rest)
    prev = f["theta"][rows]
    has2 = f["has_prev"][rows]
    prob = FitProblem.new(
        bone_offsets(lengths), np.where(f["finite_3d"][rows][..., None], f["in_3d"][rows], np.nan),
        f["in_2d"][rows], f["conf"][rows], scale=f["scale"][rows], theta_prev=prev,
        theta_prev2=np.where(has2[:, None], f["theta_prev"][rows], prev), has_prev2=has2,
    )  # fmt: skip
    res = fit(_warm_start(prev, prob, cam)[0], prob, cam, max_iter=3)
    np.testing.assert_allclose(got, clip_to_limits(res.theta), atol=1e-12)
    np.testing.assert_allclose(rms, res.rms_3d, atol=1e-12)
    # from a start pose of its own (a young track's fresh one): the same temporal terms
    start = clip_to_limits(prev + rng.normal(0, 0.2, prev.shape))
    got, rms = fit_tracks(rows, fields, rest, unit, cam, start=start)
    res = fit(_warm_start(start, prob, cam)[0], prob, cam, max_iter=3)
    np.testing.assert_allclose(got, clip_to_limits(res.theta), atol=1e-12)
    np.testing.assert_allclose(rms, res.rms_3d, atol=1e-12)
    with pytest.raises(ValueError, match="start expected shape"):
        fit_tracks(rows, fields, rest, unit, cam, start=start[:2])


def test_posed_tracks_is_the_learnt_bones_then_posed() -> None:
    from xnect.tracking.fitting import posed_tracks
    from xnect.tracking.kinematics import NUM_DOFS, bone_offsets, forward_kinematics, rest_lengths

    rng = np.random.default_rng(14)
    n, rows, cam = 4, np.array([2, 0]), Camera.from_fov(640, 480)
    rest, unit = rest_lengths(), bone_offsets(np.ones((1, J)))[0]
    f = {"bone_sum": rng.uniform(0, 2, (n, J)), "bone_count": rng.integers(0, 3, (n, J)) * 1.0,
         "scale": rng.uniform(0.9, 1.1, n), "theta": rng.normal(0, 0.3, (n, NUM_DOFS))}  # fmt: skip
    f["theta"][:, 2] = 4.0
    offsets, pos, quats, px = posed_tracks(rows, f, rest, unit, cam)
    count = f["bone_count"][rows]
    want = bone_offsets(np.where(count > 0, f["bone_sum"][rows] / np.maximum(count, 1), rest))
    np.testing.assert_array_equal(offsets, want)
    pose = forward_kinematics(f["theta"][rows], want, f["scale"][rows])
    np.testing.assert_allclose(pos, pose.positions, atol=1e-12)
    np.testing.assert_allclose(quats, pose.quaternions(), atol=1e-12)
    np.testing.assert_allclose(px, cam.project(pose.positions), atol=1e-9)


def test_joint_states_match_numpy() -> None:
    rng = np.random.default_rng(15)
    conf, fin3 = rng.random((5, J)), rng.random((5, J)) > 0.5
    want = np.where(conf >= 0.5, 2, np.where((conf >= 0.2) | fin3, 1, 0))
    np.testing.assert_array_equal(kernels.joint_states(conf, fin3, 0.5, 0.2), want)


def test_the_floor_fit_finds_scipys_robust_least_squares_solution() -> None:
    """``kernels.floor_fit`` against scipy's ``least_squares`` (soft-L1, the bounds) on the
    same residuals written out in numpy: feet of 12 people of wrong sizes seen by a camera
    2.5 m up pitched 20°, with outliers; the same plane within 1e-3 of its sd, the same
    Gauss-Newton matrix."""
    import math

    from scipy.optimize import least_squares

    rng = np.random.default_rng(7)
    truth = GroundPlane(2.5, math.radians(20), math.radians(2))
    n, k = 600, 12
    people = rng.integers(0, k, n)
    world = np.c_[rng.uniform(-4, 4, n), np.full(n, 0.08), rng.uniform(3, 15, n)]
    rot, cam = truth.world_rotation, truth.camera_position
    points = (world - cam) @ rot * rng.uniform(0.85, 1.15, k)[people][:, None]  # sizes wrong
    points *= np.exp(rng.normal(0, 0.03, n))[:, None]
    points[:30] *= rng.uniform(0.5, 1.5, (30, 1))  # outliers
    offsets = np.full(n, 0.08)
    dist = np.linalg.norm(points, axis=1)
    rays, log_dist = points / dist[:, None], np.log(dist)
    _, person = np.unique(people, return_inverse=True)
    count = np.bincount(person).astype(np.float64)
    ridge, prior, prior_sd = 0.25, np.array([0.0, 0.0, 1.5]), np.array([0.52, 0.087, 2.0])

    def residuals(x: np.ndarray) -> np.ndarray:
        cp, sp, cr, sr = np.cos(x[0]), np.sin(x[0]), np.cos(x[1]), np.sin(x[1])
        below = np.maximum(-(rays @ np.array([cp * sr, -cp * cr, -sp])), 1e-3)
        r = log_dist - np.log(np.maximum(x[2] - offsets, 1e-3) / below)
        size = np.bincount(person, weights=r) / (count + ridge)
        return np.concatenate([(r - size[person]) / 0.05, size / 0.1, (x - prior) / prior_sd])

    lim = math.pi / 2 - 1e-3
    lo, hi = np.array([-lim, -lim, 0.05]), np.array([lim, lim, 50.0])
    x0 = np.array([0.3, 0.0, 2.0])  # a previous estimate (``fit_floor``'s start)
    want = least_squares(residuals, x0, loss="soft_l1", f_scale=2.0, ftol=1e-5, xtol=1e-5,
                         bounds=(lo, hi))  # fmt: skip
    x, jtj, fun = kernels.floor_fit(x0, lo, hi, rays, log_dist, offsets, person, count, ridge,
                                    0.05, 0.1, prior, prior_sd, 2.0, 1e-5, 1e-5, 100)  # fmt: skip
    sd = np.sqrt(np.diag(np.linalg.inv(want.jac.T @ want.jac)))
    assert np.all(np.abs(x - want.x) < 1e-3 * sd), (x, want.x, sd)
    np.testing.assert_allclose(jtj, want.jac.T @ want.jac, rtol=1e-3)
    np.testing.assert_allclose(fun, residuals(x), rtol=1e-12, atol=1e-12)
    assert abs(x[0] - truth.pitch) < math.radians(1.5) and abs(x[2] / 2.5 - 1) < 0.05


def test_the_lifecycle_steps_match_their_numpy() -> None:
    """``match_split``, ``lifecycle_marks`` and ``activate`` against the numpy they replaced
    (``Tracker._match``'s split, ``_lifecycle``'s marks, ``_absorb``'s activation), on random
    tables of tracks in every state."""
    tentative, active, lost = kernels.TENTATIVE, kernels.ACTIVE, kernels.LOST
    rng = np.random.default_rng(11)
    for _ in range(20):
        n, t_us = int(rng.integers(0, 30)), 10_000_000
        state = rng.integers(0, 3, n).astype(np.int8)
        last_us = t_us - rng.integers(0, 5_000_000, n)
        ids = np.where(rng.random(n) < 0.5, -1, rng.integers(1, 99, n))
        # match_split
        keep, age, recent, gone = kernels.match_split(state, last_us, t_us, 3.0, 1.0)
        was_lost = state == lost
        want_keep = ~was_lost | ((t_us - last_us) * 1e-6 <= 3.0)
        want_age = (t_us - last_us[want_keep]) * 1e-6
        kept_lost = was_lost[want_keep]
        np.testing.assert_array_equal(keep, want_keep)
        np.testing.assert_array_equal(age, want_age)
        np.testing.assert_array_equal(recent, np.flatnonzero(~kept_lost | (want_age <= 1.0)))
        np.testing.assert_array_equal(gone, np.flatnonzero(kept_lost & (want_age > 1.0)))
        # lifecycle_marks
        det_of = np.where(rng.random(n) < 0.5, -1, rng.integers(0, 5, n))
        tl = rng.random(n) < 0.2
        s2, tl2 = state.copy(), tl.copy()
        stay = kernels.lifecycle_marks(det_of, s2, ids, tl2, last_us, t_us, 1.0)
        unseen = (det_of < 0) & (state != lost)
        want_s, want_tl = state.copy(), tl.copy()
        want_s[unseen] = lost
        want_tl[unseen & (ids < 0)] = True
        np.testing.assert_array_equal(s2, want_s)
        np.testing.assert_array_equal(tl2, want_tl)
        np.testing.assert_array_equal(stay, ~(want_tl & ((t_us - last_us) * 1e-6 > 1.0)))
        # activate
        seen = np.sort(rng.choice(n, int(rng.integers(0, n + 1)), replace=False)).astype(np.int64)
        hits = rng.integers(0, 4, n)
        first = bool(rng.random() < 0.2)
        s3, ids3 = state.copy(), ids.copy()
        nxt = kernels.activate(seen, hits, s3, ids3, 2, first, 100)
        want_s, want_ids = state.copy(), ids.copy()
        ready = (hits[seen] >= 2) | first
        want_s[seen[(want_s[seen] == tentative) & ready]] = active
        need = seen[(want_s[seen] == active) & (want_ids[seen] < 0)]
        want_ids[need] = 100 + np.arange(len(need))
        np.testing.assert_array_equal(s3, want_s)
        np.testing.assert_array_equal(ids3, want_ids)
        assert nxt == 100 + len(need)


def test_adding_people_to_the_floor_is_adding_their_planted_feet() -> None:
    """``FloorEstimator.add_people`` (``kernels.floor_evidence``) against ``add`` of the feet
    the tracker used to pick in numpy: the planted foot of each person whose two ankles are
    seen, with its height and id; the same ring, sums and returned feet, also when one frame
    brings more feet than the ring holds."""
    from xnect.tracking.floor import planted_feet

    rng = np.random.default_rng(12)
    ankles = FOOT_JOINTS[:2]
    for ring in (50, 4):
        a = FloorEstimator(FloorOptions(max_points=ring, min_points=10**6), None)
        b = FloorEstimator(FloorOptions(max_points=ring, min_points=10**6), None)
        for _ in range(15):
            p = int(rng.integers(0, 9))
            pos = rng.normal(0, 0.4, (p, J, 3)) + np.array([0.0, 1.0, 5.0])
            conf = rng.uniform(0, 1, (p, J))
            ids = rng.integers(1, 20, p)
            feet = a.add_people(pos, conf, ids, 0.5)
            want, _ = planted_feet(pos, b.floor.plane)
            seen = np.flatnonzero(conf[:, ankles].min(axis=1) >= 0.5)
            b.add(pos[seen, FOOT_JOINTS[want[seen]]], FOOT_HEIGHTS[want[seen]], ids[seen])
            np.testing.assert_array_equal(feet, want)
            for name in ("_points", "_offsets", "_people", "_count", "_new"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            np.testing.assert_allclose(a._sum, b._sum, atol=1e-9)
            np.testing.assert_allclose(a._outer, b._outer, atol=1e-9)
