"""Motion-quality benchmark (``xnect bench motion``): do the feet stay planted, is the motion
smooth, do roots stay put — on the same Stage III output in one run: the motion as fitted
(``off``), with the live foot lock (``auto``, ``FootLockOptions``) and refined with the whole
clip in view as clips are written (``clip``, ``tracking.refine``).

Figures (WHAM's and GVHMR's units where they have one):

- ``fs_mm``: foot sliding, mm per 30 fps frame: the mean displacement of a toe between
  consecutive frames in which it is in contact (synthetic: the true contacts; video: within
  5 cm of the floor in both frames), scaled to a 30 fps frame (× fps / 30)
  (``tracking.quality``, as clip summaries report it).
- ``stance_toe_speed_m_s``: median speed of each frame's lower toe (the stance foot of a walk).
- ``jitter_m_s3``: mean over joints and frames of the third difference of the world joints
  (|p(t+1) − 3p(t) + 3p(t−1) − p(t−2)| × fps³).
- ``root_speed_m_s``: median speed of the root over the floor (ids tracked ≥ 3 s).
- ``root_steps_over_0.5m``: root moves over 0.5 m between consecutive frames of one id.
- ``root_height_within_0.3m``: share of frames whose root height is within 0.3 m of its id's
  median, from its first frame; ``ids_off_median``: ids with a frame outside.
- synthetic only: ``contact_precision`` / ``contact_recall`` of the planted state against the
  true stance, ``mpjpe_mm`` (world joints against the truth) and ``root_error_mm``.

The synthetic walkers plant their feet for real (each frame the stance foot — the lower one —
stays where it landed and the body moves over it), walk at 0.8–1.6 m/s, and are seen by a
camera of known height and pitch with 2 px / 2 cm noise, sizes 0.85–1.15; the floor is found.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
from xnect.pipeline.types import FramePoses
from xnect.skeleton import NUM_JOINTS
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.contacts import (
    ANKLE,
    PLANTED,
    TOE,
    FootLock,
    FootLockOptions,
    sole_heights,
)
from xnect.tracking.kinematics import (
    DOF_LAYOUT,
    NUM_DOFS,
    bone_offsets,
    forward_kinematics,
    rest_lengths,
)
from xnect.tracking.quality import foot_sliding, jitter
from xnect.tracking.refine import refine_clip
from xnect.tracking.tracker import TrackedPerson, Tracker, TrackerOptions
from xnect.worker.stage3 import UNFILTERED

VTEST = Path("/usr/share/doc/opencv-doc/examples/data/vtest.avi")
W, H = 1280, 720
Frames = Sequence[Sequence[TrackedPerson]]
# A clip's Stage III, as `xnect process` and clip jobs run it: its inputs not 1€-filtered
# (the refinement smooths with no lag).
CLIP_OPTIONS = replace(TrackerOptions(), filter_2d=UNFILTERED, filter_3d=UNFILTERED)


def _tracks(frames: Frames) -> dict[int, tuple[np.ndarray, list[TrackedPerson]]]:
    """id → (frame indices (N,), people (N))."""
    out: dict[int, tuple[list[int], list[TrackedPerson]]] = {}
    for i, people in enumerate(frames):
        for p in people:
            idx, seq = out.setdefault(p.id, ([], []))
            idx.append(i)
            seq.append(p)
    return {k: (np.array(v[0]), v[1]) for k, v in out.items()}


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def motion_figures(
    frames: Frames,
    fps: float,
    contacts: dict[int, np.ndarray] | None = None,
    min_seconds: float = 3.0,
) -> dict[str, Any]:
    """The module's figures of tracked people over consecutive frames. contacts: per id, the
    true contact of each of its frames and feet (N, 2) bool (synthetic); None: a toe within
    ``CONTACT_HEIGHT`` of the floor is in contact."""
    slides, stance, jerk, speeds, heights = [], [], [], [], []
    steps, off_ids, ids = 0, 0, 0
    for pid, (idx, seq) in _tracks(frames).items():
        world = np.stack([p.world_joints for p in seq])  # (N, J, 3)
        toes = world[:, TOE]  # (N, 2, 3)
        consecutive = np.diff(idx) == 1
        move = np.linalg.norm(np.diff(toes, axis=0), axis=-1)  # (N-1, 2)
        slides += list(foot_sliding(world, idx, fps, None if contacts is None else contacts[pid]))
        lower = np.argmin(toes[..., 1], axis=1)  # (N,)
        lower_move = move[np.arange(len(move)), lower[1:]]
        stance += list(lower_move[consecutive] * fps)
        jerk += list(jitter(world, idx, fps))
        root = world[:, 0]
        step = np.linalg.norm(np.diff(root, axis=0), axis=-1)
        steps += int(np.sum(step[consecutive] > 0.5))
        dev = np.abs(root[:, 1] - np.median(root[:, 1]))
        heights += list(dev)
        off_ids += int(np.any(dev > 0.3))
        ids += 1
        if (idx[-1] - idx[0] + 1) / fps >= min_seconds:
            floor_step = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=-1)
            speeds += list(floor_step[consecutive] * fps)
    return {
        "ids": ids,
        "fs_mm": _r(float(np.mean(slides)) if slides else None, 1),
        "fs_median_mm": _r(float(np.median(slides)) if slides else None, 1),
        "contact_pairs": len(slides),
        "stance_toe_speed_m_s": _r(float(np.median(stance)) if stance else None),
        "jitter_m_s3": _r(float(np.mean(jerk)) if jerk else None, 1),
        "jitter_median_m_s3": _r(float(np.median(jerk)) if jerk else None, 1),
        "root_speed_m_s": _r(float(np.median(speeds)) if speeds else None),
        "root_steps_over_0.5m": steps,
        "root_height_within_0.3m": _r(float(np.mean(np.asarray(heights) <= 0.3)), 4)
        if heights
        else None,
        "ids_off_median": off_ids,
    }


def contact_scores(frames: Frames, truth: dict[int, np.ndarray]) -> dict[str, float | None]:
    """Precision and recall of the planted state (``contact_state`` 2) against true contacts:
    per id (N, 2) bool over its frames."""
    tp = fp = fn = 0
    for pid, (_, seq) in _tracks(frames).items():
        planted = np.stack([p.contact_state for p in seq]) == PLANTED
        t = truth[pid]
        tp += int(np.sum(planted & t))
        fp += int(np.sum(planted & ~t))
        fn += int(np.sum(~planted & t))
    return {
        "contact_precision": _r(tp / (tp + fp) if tp + fp else None),
        "contact_recall": _r(tp / (tp + fn) if tp + fn else None),
    }


def locked(
    frames: Frames,
    fps: float,
    options: FootLockOptions,
    planes: Sequence[GroundPlane],
    known: Sequence[bool],
) -> list[list[TrackedPerson]]:
    """The same tracked people through a FootLock (timestamps at ``fps``), each frame on the
    floor the tracker had then (planes) and whether it was found (known)."""
    lock = FootLock(options)
    return [
        lock.apply(list(people), 1 + round(i * 1e6 / fps), planes[i], known[i])
        for i, people in enumerate(frames)
    ]


# ---- synthetic walkers that plant their feet ----------------------------------------------


def _gait_theta(
    frames: int, fps: float, speed: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(T, D) θ of a walk's joint angles (root zero) and which foot stands (T, 2) bool.

    Each leg's phase φ (the right half a cycle after the left; strides a second grow with the
    speed): the hip swings −a·sin φ (forward while sin φ > 0), the leg stands while cos φ ≤ 0
    and swings forward while cos φ > 0, its knee bending by cos² φ then; a standing foot is
    kept flat by its ankle (−(hip + knee), the three angles about parallel axes), a swinging
    one eases from flat to a slight lift. At each switch both legs are straight and flat at
    the same height, so the body moves on without a jump."""
    t = np.arange(frames) / fps
    freq = 0.55 + 0.3 * speed  # strides per second
    w = 2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi)
    th = np.zeros((frames, NUM_DOFS))
    amp = 0.25 + 0.12 * speed
    stance = np.zeros((frames, 2), bool)
    for f, (side, sgn) in enumerate((("left", 1.0), ("right", -1.0))):
        phase = w + f * np.pi
        hip = -amp * np.sin(phase)
        swing = np.clip(np.cos(phase), 0.0, None)
        knee = 0.1 + 1.0 * swing**2
        stance[:, f] = np.cos(phase) <= 0
        th[:, DOF_LAYOUT.index(f"{side}_hip_rx")] = hip
        th[:, DOF_LAYOUT.index(f"{side}_knee_rx")] = knee
        th[:, DOF_LAYOUT.index(f"{side}_ankle_rx")] = -(hip + knee) * (1 - swing) + 0.15 * swing
        th[:, DOF_LAYOUT.index(f"{side}_shoulder_rz")] = sgn * 1.3
        th[:, DOF_LAYOUT.index(f"{side}_shoulder_ry")] = sgn * (0.3 + 0.35 * np.sin(phase))
        th[:, DOF_LAYOUT.index(f"{side}_elbow_ry")] = sgn * 0.5
    return np.clip(th, DOF_LAYOUT.lower, DOF_LAYOUT.upper), stance


def planted_walkers(
    ground: GroundPlane, people: int, frames: int, fps: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """People walking on the floor of ``ground`` whose standing foot stays where it landed
    (``_gait_theta``: the body moves over it). Returns their joints (T, P, J, 3) in the camera
    frame, their sizes (P,) and the true contacts (T, P, 2) bool (the standing foot, and the
    other while its sole is within 2 cm of the floor and it moves under 0.2 m/s)."""
    size = rng.uniform(0.85, 1.15, people)
    offsets = bone_offsets(np.tile(rest_lengths(), (people, 1))) * size[:, None, None]
    flip = np.diag([-1.0, -1.0, 1.0])  # level camera frame → world (y up, z away)
    world = np.zeros((frames, people, NUM_JOINTS, 3))
    stands = np.zeros((frames, people, 2), bool)
    for k in range(people):
        speed = rng.uniform(0.8, 1.6)
        th, stance = _gait_theta(frames, fps, speed, rng)
        stands[:, k] = stance
        heading = rng.uniform(0, 2 * np.pi)
        turn = rng.uniform(-0.2, 0.2)  # rad/s, a gentle curve
        rel = forward_kinematics(th, np.repeat(offsets[k : k + 1], frames, 0)).positions
        pos = np.array([rng.uniform(-2, 2), 0.0, rng.uniform(5, 10)])
        anchor, foot = None, -1
        for i in range(frames):
            yaw = heading + turn * i / fps
            # The person faces -z at yaw 0 (the camera): its skeleton's y down → world y up.
            body = rel[i] @ (Rotation.from_euler("y", yaw).as_matrix() @ flip).T
            f = int(np.argmax(stance[i]))
            if anchor is None:
                sole = sole_heights(body[ANKLE], body[TOE], np.full(2, size[k]))
                pos = np.array([pos[0], -sole[f], pos[2]])
            elif f != foot:  # the other foot lands where it is now, flat on the floor
                anchor = pos + body[ANKLE[f]]
                anchor[1] = 0.08 * size[k]
            pos = anchor - body[ANKLE[f]] if anchor is not None else pos
            anchor, foot = pos + body[ANKLE[f]], f
            world[i, k] = pos + body
            if abs(pos[0]) > 3.0 or not 3.5 < pos[2] < 12.0:  # turn back toward the middle
                heading = math.atan2(-pos[0], 8.0 - pos[2]) - turn * i / fps
    heights = np.minimum(world[:, :, ANKLE, 1] - 0.08 * size[None, :, None],
                         world[:, :, TOE, 1] - 0.02 * size[None, :, None])  # fmt: skip
    speed_f = np.zeros_like(heights)
    speed_f[1:] = np.linalg.norm(np.diff(world[:, :, ANKLE][..., [0, 2]], axis=0), axis=-1) * fps
    contact = stands | ((heights < 0.02) & (speed_f < 0.2))
    camera = (world - ground.camera_position) @ ground.world_rotation  # world → camera
    return camera, size, contact


def synthetic(
    cameras: Sequence[tuple[float, float]] = ((3.0, 20.0), (1.5, 5.0)),
    people: int = 6,
    frames: int = 240,
    fps: float = 30.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Per camera (height m, pitch °): the walkers through Stage III (the floor found from
    their feet), then the foot lock off and on, against the truth."""
    out = []
    for height, pitch in cameras:
        rng = np.random.default_rng(seed)
        ground = GroundPlane(height, math.radians(pitch), 0.0)
        cam = Camera.from_fov(W, H)
        joints, size, contact = planted_walkers(ground, people, frames, fps, rng)
        j2d = cam.project(joints) + rng.normal(0, 2.0, (*joints.shape[:-1], 2))
        rel = joints - joints[:, :, :1]
        j3d = rel / size[None, :, None, None] + rng.normal(0, 0.02, rel.shape)
        j3d[:, :, 0] = 0.0
        img = np.full((H, W, 3), 90, np.uint8)
        tracker, clip_tracker = Tracker(cam), Tracker(cam, CLIP_OPTIONS)
        tracked, clip_fitted, planes, known, clip_planes = [], [], [], [], []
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
            tracked.append(tracker.update(img, poses, 1 + round(i * 1e6 / fps)))
            planes.append(tracker.floor.plane)
            known.append(tracker.floor.source != "default")
            clip_fitted.append(clip_tracker.update(img, poses, 1 + round(i * 1e6 / fps)))
            clip_planes.append(clip_tracker.floor.plane)
        start = frames // 3  # after the floor settles
        truth_world = ground.to_world(joints)
        result: dict[str, Any] = {"camera_height_m": height, "camera_pitch_deg": pitch,
                                  "floor_found_at": tracker.floor_found_at}  # fmt: skip
        runs = {mode: locked(tracked, fps, FootLockOptions(mode=mode), planes, known)
                for mode in ("off", "auto")}  # fmt: skip
        clip_live = locked(clip_fitted, fps, FootLockOptions(), clip_planes, known)
        runs["clip"] = refine_clip(clip_fitted, clip_live, fps, clip_planes)
        for mode, frames_of in runs.items():
            seq = frames_of[start:]
            truth = _truth_by_id(seq, contact[start:])
            figures = motion_figures(seq, fps, truth)
            figures.update(contact_scores(seq, truth))
            figures.update(_errors(seq, truth_world[start:]))
            result[mode] = figures
        out.append(result)
    return {"people": people, "frames": frames, "fps": fps, "cameras": out}


def _truth_by_id(frames: Frames, contact: np.ndarray) -> dict[int, np.ndarray]:
    """Per id (N, 2): the true contacts of the detections it was fed (``detection``)."""
    out: dict[int, list[np.ndarray]] = {}
    for i, people in enumerate(frames):
        for p in people:
            out.setdefault(p.id, []).append(contact[i, p.detection])
    return {k: np.stack(v) for k, v in out.items()}


def _errors(frames: Frames, truth: np.ndarray) -> dict[str, float | None]:
    """MPJPE of the world joints and the root's error, mm, against the truth (T, P, J, 3)."""
    err, root = [], []
    for i, people in enumerate(frames):
        for p in people:
            d = np.linalg.norm(p.world_joints - truth[i, p.detection], axis=-1)
            err.append(float(d.mean()))
            root.append(float(d[0]))
    return {"mpjpe_mm": _r(1000 * float(np.mean(err)), 1) if err else None,
            "root_error_mm": _r(1000 * float(np.mean(root)), 1) if root else None}  # fmt: skip


def video(path: Path, estimator: Any, fov_deg: float) -> dict[str, Any]:
    """Stage I–III over the video as ``xnect process`` runs it, in three ways on the same
    Stage I/II poses: ``before`` (one pass, the floor found as the clip goes, no foot lock:
    the code before the foot lock), ``off`` (two passes: Stage III again on the floor the
    first found, from the first frame; no foot lock), ``auto`` (that, with the foot lock, as
    a live stream has it) and ``clip`` (that refined with the whole clip in view: what
    ``xnect process`` and clip jobs write)."""
    from xnect.media import iter_frames, probe
    from xnect.pipeline.schedule import PersonStream, ScheduleOptions

    from xnect_bench.runtime import runtime_settings

    info = probe(path)
    first = next(iter_frames(path))
    height, width = first.image.shape[:2]
    stream = PersonStream(ScheduleOptions.from_settings(runtime_settings()))
    cam = Camera.from_fov(width, height, fov_deg)
    tracker = Tracker(cam)
    before, poses = [], []
    for frame in iter_frames(path):
        poses.append(stream.estimate(estimator, frame.image))
        before.append(tracker.update(frame.image, poses[-1], frame.timestamp_us))
    floor = tracker.floor
    known_floor = tracker.estimated_floor
    second = Tracker(cam, floor=known_floor)
    unfiltered = Tracker(cam, CLIP_OPTIONS, floor=known_floor)  # as a clip's second pass
    tracked, clip_fitted = [], []
    for i, frame in enumerate(iter_frames(path)):
        tracked.append(second.update(frame.image, poses[i], frame.timestamp_us))
        clip_fitted.append(unfiltered.update(frame.image, poses[i], frame.timestamp_us))
    plane = second.floor.plane
    known = second.floor.source != "default"
    fps = info.fps or 25.0
    out: dict[str, Any] = {
        "video": path.name, "frames": len(tracked), "fps": fps,
        "floor": {"source": floor.source, "found_at_frame": tracker.floor_found_at,
                  "height_m": round(floor.plane.camera_height, 3),
                  "pitch_deg": round(math.degrees(floor.plane.pitch), 2)},
        "before": motion_figures(before, fps),
    }  # fmt: skip
    n = len(tracked)
    live = locked(tracked, fps, FootLockOptions(mode="auto"), [plane] * n, [known] * n)
    off = locked(tracked, fps, FootLockOptions(mode="off"), [plane] * n, [known] * n)
    out["off"] = motion_figures(off, fps)
    out["auto"] = motion_figures(live, fps)
    clip_live = locked(clip_fitted, fps, FootLockOptions(), [plane] * n, [known] * n)
    out["clip"] = motion_figures(refine_clip(clip_fitted, clip_live, fps, [plane] * n), fps)
    return out


def main(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    """``xnect bench motion [--video PATH]``: the synthetic walkers, then the video."""
    out: dict[str, Any] = {"benchmark": "motion", "synthetic": synthetic()}
    path = Path(getattr(args, "video", None) or VTEST)
    if path.exists():
        if estimator is None:
            from xnect.pipeline.loading import load_default_estimator

            from xnect_bench.runtime import _cache, estimator_options

            estimator = load_default_estimator(_cache(args), estimator_options(args))
        from xnect_bench.runtime import runtime_settings

        out["video"] = video(path, estimator, runtime_settings().default_fov_deg)
    else:
        out["video"] = {"skipped": f"{path} not found (Debian's opencv-doc has vtest.avi)"}
    return out
