"""Floor and world-frame benchmark (``xnect bench floor``): does Stage III find the floor and
keep people standing steadily on it?

- ``synthetic``: people walking on a floor seen by cameras of known height and pitch (the
  skeleton's own motion, feet planted, sizes 0.85–1.15 of the standard person while the 3D
  input has the standard size, 2 px / 2 cm noise): the estimated floor against the truth,
  and the root position error with the floor placement against the reprojection fit alone
  (``TrackerOptions(place_on_floor=False)``, Stage III before the floor) on the same input.
- ``video``: a real video through Stage I–III as ``xnect process`` runs it (``vtest.avi`` by
  default): the frame at which the floor was found, its pitch and height, root speeds on the
  floor and camera-frame root speeds of people tracked ≥ 3 s, and how near the floor their
  lowest foot stays; beside it the reprojection fit alone (``fit_only``) on the same poses.
Prints JSON; timings are not the point here.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from xnect.pipeline.types import FramePoses
from xnect.skeleton import NUM_JOINTS
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.floor import FOOT_HEIGHTS, FOOT_JOINTS, planted_feet
from xnect.tracking.kinematics import (
    DOF_LAYOUT,
    NUM_DOFS,
    bone_offsets,
    forward_kinematics,
    rest_lengths,
)
from xnect.tracking.tracker import TrackedPerson, Tracker, TrackerOptions

VTEST = Path("/usr/share/doc/opencv-doc/examples/data/vtest.avi")
W, H = 1280, 720


def _stats(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(values, float)
    if a.size == 0:
        return {}
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
    }


def root_motion(
    frames: Sequence[Sequence[TrackedPerson]],
    fps: float,
    min_seconds: float = 3.0,
    feet_from: int = 0,
) -> dict[str, Any]:
    """Tracked people of consecutive frames → for ids seen over ≥ min_seconds: root speeds
    (m/s) between consecutive frames on the floor (world x, z) and in the camera frame (3D),
    the lowest foot's height above its planted height (world, metres) and the share of frames
    within ± 0.15 m (over frames from ``feet_from`` on), the root height's spread about each
    person's median, and the camera-frame root height range."""
    tracks: dict[int, list[tuple[int, TrackedPerson]]] = {}
    for i, people in enumerate(frames):
        for p in people:
            tracks.setdefault(p.id, []).append((i, p))
    floor_v, cam_v, feet, root_dev, cam_y = [], [], [], [], []
    kept = 0
    for seq in tracks.values():
        if (seq[-1][0] - seq[0][0] + 1) / fps < min_seconds:
            continue
        kept += 1
        idx = np.array([i for i, _ in seq])
        world = np.stack([p.world_root_position for _, p in seq])
        cam = np.stack([p.root_position for _, p in seq])
        wj = np.stack([p.world_joints for _, p in seq])
        step = np.diff(idx) == 1
        floor_v += list(np.linalg.norm(np.diff(world[:, [0, 2]], axis=0), axis=1)[step] * fps)
        cam_v += list(np.linalg.norm(np.diff(cam, axis=0), axis=1)[step] * fps)
        feet += list((wj[idx >= feet_from][:, FOOT_JOINTS, 1] - FOOT_HEIGHTS).min(axis=1))
        root_dev += list(world[:, 1] - np.median(world[:, 1]))
        cam_y += list(cam[:, 1])
    feet_a, dev_a = np.abs(np.asarray(feet)), np.abs(np.asarray(root_dev))
    return {
        "people_tracked_3s": kept,
        "root_speed_floor_m_s": _stats(floor_v),
        "root_speed_camera_m_s": _stats(cam_v),
        "lowest_foot_height_m": _stats(feet),
        "lowest_foot_within_0.15m": round(float(np.mean(feet_a <= 0.15)), 4) if feet else None,
        "root_height_within_0.15m_of_median": round(float(np.mean(dev_a <= 0.15)), 4)
        if root_dev
        else None,
        "camera_root_y_range_m": [round(float(min(cam_y)), 2), round(float(max(cam_y)), 2)]
        if cam_y
        else None,
    }


def _floor_json(tracker: Tracker) -> dict[str, Any]:
    f = tracker.floor
    return {
        "source": f.source,
        "found_at_frame": tracker.floor_found_at,
        "confidence": round(f.confidence, 3),
        "pitch_deg": round(math.degrees(f.plane.pitch), 2),
        "roll_deg": round(math.degrees(f.plane.roll), 2),
        "height_m": round(f.plane.camera_height, 3),
        "feet": f.points,
    }


def _walkers(
    ground: GroundPlane, people: int, frames: int, fps: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, P, D) θ of people walking on the floor of ``ground`` (world x in ± 3 m, z 4–12 m
    ahead, 0.8–1.6 m/s, turning at the edges), their sizes (P,), and (T, P, J, 3) joints in
    the camera frame with the lowest foot planted."""
    rot = ground.world_rotation  # camera → world
    t = np.arange(frames) / fps
    th = np.zeros((frames, people, NUM_DOFS))
    size = rng.uniform(0.85, 1.15, people)
    pos_w = np.zeros((frames, people, 3))
    for k in range(people):
        start = np.array([rng.uniform(-3, 3), 0.0, rng.uniform(4, 12)])
        speed = rng.uniform(0.8, 1.6)
        heading = rng.uniform(0, 2 * np.pi)
        p = start.copy()
        for i in range(frames):
            d = np.array([math.sin(heading), 0.0, math.cos(heading)])
            nxt = p + d * speed / fps
            if abs(nxt[0]) > 3.5 or not 3.5 < nxt[2] < 13:
                heading += math.pi / 2 + rng.uniform(0, math.pi / 2)  # turn at the edge
            else:
                p = nxt
            pos_w[i, k] = p
            # Yaw in the world toward the heading; the person faces -z at yaw 0 (the camera).
            th[i, k, DOF_LAYOUT.index("root_ry")] = math.pi + heading
        w = 2 * np.pi * 1.8 * t * speed / 1.4 + rng.uniform(0, 2 * np.pi)
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            s = 1.0 if side == "left" else -1.0
            th[:, k, DOF_LAYOUT.index(f"{side}_shoulder_rz")] = sgn * 1.3
            th[:, k, DOF_LAYOUT.index(f"{side}_shoulder_ry")] = sgn * (0.3 + 0.4 * s * np.sin(w))
            th[:, k, DOF_LAYOUT.index(f"{side}_elbow_ry")] = sgn * 0.6
            th[:, k, DOF_LAYOUT.index(f"{side}_hip_rx")] = -0.45 * s * np.sin(w) - 0.1
            th[:, k, DOF_LAYOUT.index(f"{side}_knee_rx")] = 0.3 + 0.4 * (1 + s * np.cos(w)) / 2
    th = np.clip(th, DOF_LAYOUT.lower, DOF_LAYOUT.upper)
    # The body upright in the world: its root rotation is the world's, seen from the camera.
    from scipy.spatial.transform import Rotation

    offsets = bone_offsets(np.tile(rest_lengths(), (people, 1)))
    joints = np.zeros((frames, people, NUM_JOINTS, 3))
    # Level-camera frame → world is diag(-1, -1, 1); the camera-frame root rotation of an
    # upright person yawed by a about world y is rot^T · Ry_world(a) · diag(-1, -1, 1).
    flip = np.diag([-1.0, -1.0, 1.0])
    for i in range(frames):
        yaw = th[i, :, DOF_LAYOUT.index("root_ry")]
        r_world = Rotation.from_euler("y", yaw[:, None]).as_matrix()
        r_cam = np.einsum("ab,pbc,cd->pad", rot.T, r_world, flip)
        zxy = Rotation.from_matrix(r_cam).as_euler("ZXY")
        th[i, :, DOF_LAYOUT.index("root_rz")] = zxy[:, 0]
        th[i, :, DOF_LAYOUT.index("root_rx")] = zxy[:, 1]
        th[i, :, DOF_LAYOUT.index("root_ry")] = zxy[:, 2]
        th[i, :, 0:3] = (pos_w[i] - ground.camera_position) @ rot  # root at floor level
        fk = forward_kinematics(th[i], offsets, size)
        _, above = planted_feet(fk.positions, ground)
        th[i, :, 0:3] -= above[:, None] * ground.up[None]  # lowest foot planted
        joints[i] = forward_kinematics(th[i], offsets, size).positions
    return th, size, joints


def synthetic(
    cameras: Sequence[tuple[float, float]] = ((3.0, 20.0), (1.5, 5.0), (6.0, 35.0)),
    people: int = 10,
    frames: int = 250,
    fps: float = 25.0,
    seed: int = 0,
) -> dict[str, Any]:
    """For each camera (height m, pitch °): floor error and root errors (module doc)."""
    out = []
    for height, pitch in cameras:
        rng = np.random.default_rng(seed)
        ground = GroundPlane(height, math.radians(pitch), 0.0)
        cam = Camera.from_fov(W, H)
        _, size, joints = _walkers(ground, people, frames, fps, rng)
        j2d = cam.project(joints) + rng.normal(0, 2.0, (*joints.shape[:-1], 2))
        rel = joints - joints[:, :, :1]
        j3d = rel / size[None, :, None, None] + rng.normal(0, 0.02, rel.shape)
        j3d[:, :, 0] = 0.0
        img = np.full((H, W, 3), 90, np.uint8)
        runs: dict[str, Tracker] = {
            "floor": Tracker(cam),
            "fit_only": Tracker(cam, replace(TrackerOptions(), place_on_floor=False)),
        }
        errors: dict[str, list[float]] = {k: [] for k in runs}
        for i in range(frames):
            lo, hi = j2d[i].min(axis=1), j2d[i].max(axis=1)
            poses = FramePoses(
                joints_2d=j2d[i].astype(np.float32),
                confidence=np.full((people, NUM_JOINTS), 0.9, np.float32),
                joints_3d=j3d[i].astype(np.float32),
                boxes=np.concatenate([lo, hi], axis=1).astype(np.float32),
                scores=np.full(people, 0.9, np.float32),
                width=W,
                height=H,
            )
            for name, tracker in runs.items():
                tracked = tracker.update(img, poses, 1 + round(i * 1e6 / fps))
                if i < frames // 3:
                    continue  # after the floor settles
                for p in tracked:
                    d = p.detection
                    errors[name].append(float(np.linalg.norm(p.root_position - joints[i, d, 0])))
        est = runs["floor"].floor.plane
        normal_err = math.degrees(math.acos(float(np.clip(est.up @ ground.up, -1, 1))))
        e_floor, e_fit = np.mean(errors["floor"]), np.mean(errors["fit_only"])
        out.append({
            "camera_height_m": height,
            "camera_pitch_deg": pitch,
            "floor": _floor_json(runs["floor"]),
            "normal_error_deg": round(normal_err, 2),
            "height_error_pct": round(100 * abs(est.camera_height / height - 1), 2),
            "root_error_m": {"floor": round(float(e_floor), 3),
                             "fit_only": round(float(e_fit), 3)},
            "root_error_reduction_pct": round(100 * (1 - e_floor / e_fit), 1),
        })  # fmt: skip
    return {"people": people, "frames": frames, "fps": fps, "cameras": out}


def video(path: Path, estimator: Any, fov_deg: float) -> dict[str, Any]:
    """Stage I–III over the video as `xnect process` runs it → floor and root motion."""
    from xnect.media import iter_frames, probe
    from xnect.pipeline.schedule import PersonStream, ScheduleOptions

    from xnect_bench.runtime import runtime_settings

    info = probe(path)
    first = next(iter_frames(path))
    height, width = first.image.shape[:2]
    stream = PersonStream(ScheduleOptions.from_settings(runtime_settings()))
    cam = Camera.from_fov(width, height, fov_deg)
    trackers = {
        "floor": Tracker(cam),
        "fit_only": Tracker(cam, replace(TrackerOptions(), place_on_floor=False)),
    }
    frames: dict[str, list[list[TrackedPerson]]] = {k: [] for k in trackers}
    for frame in iter_frames(path):
        poses = stream.estimate(estimator, frame.image)
        for name, tracker in trackers.items():  # the same poses into both
            frames[name].append(tracker.update(frame.image, poses, frame.timestamp_us))
    fps = info.fps or 25.0
    before = root_motion(frames["fit_only"], fps)
    return {
        "video": path.name,
        "frames": len(frames["floor"]),
        "fps": fps,
        "floor": _floor_json(trackers["floor"]),
        **root_motion(frames["floor"], fps),
        "fit_only": {
            k: before[k]
            for k in ("root_speed_camera_m_s", "lowest_foot_within_0.15m", "camera_root_y_range_m")
        },
    }


def main(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    """``xnect bench floor [--video PATH]``: the synthetic truth, then the video."""
    out: dict[str, Any] = {"benchmark": "floor", "synthetic": synthetic()}
    path = Path(getattr(args, "video", None) or VTEST)
    if path.exists():
        if estimator is None:
            from xnect.pipeline.loading import load_default_estimator

            from xnect_bench.runtime import _cache, estimator_options

            estimator = load_default_estimator(_cache(args), estimator_options(args))
        from xnect_bench.runtime import runtime_settings

        fov = runtime_settings().default_fov_deg
        out["video"] = video(path, estimator, fov)
    else:
        out["video"] = {"skipped": f"{path} not found (Debian's opencv-doc has vtest.avi)"}
    return out
