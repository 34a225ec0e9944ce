"""Stage III benchmark (``xnect bench stage3 --people N``): per-frame milliseconds of
identity matching and of skeleton fitting for N people, on generated people walking in front
of a 1280 × 720 camera (the poses come from the skeleton itself, with 2 px / 2 cm noise, and
the frames show a coloured torso per person for the appearance model). Prints JSON."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
from xnect.pipeline.types import FramePoses, StageTimings
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS
from xnect.tracking.camera import Camera
from xnect.tracking.kinematics import (
    DOF_LAYOUT,
    NUM_DOFS,
    bone_offsets,
    forward_kinematics,
    rest_lengths,
)
from xnect.tracking.tracker import Tracker, TrackerOptions

W, H = 1280, 720
_TORSO = [JOINT_NAMES.index(n) for n in ("left_shoulder", "right_shoulder", "right_hip",
                                         "left_hip")]  # fmt: skip


def _walkers(people: int, frames: int, fps: float, seed: int) -> np.ndarray:
    """(T, P, D) θ: people on a grid, walking sideways, arms and legs swinging."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    th = np.zeros((frames, people, NUM_DOFS))
    cols = int(np.ceil(np.sqrt(people)))
    for k in range(people):
        r, c = divmod(k, cols)
        w = 2 * np.pi * t + rng.uniform(0, 2 * np.pi)
        th[:, k, 0] = (c - (cols - 1) / 2) * 1.4 + 0.2 * np.sin(0.3 * w)
        th[:, k, 1] = 0.3
        th[:, k, 2] = 4.0 + 2.0 * r
        th[:, k, DOF_LAYOUT.index("root_ry")] = rng.uniform(-1, 1)
        for side, s in (("left", 1.0), ("right", -1.0)):
            th[:, k, DOF_LAYOUT.index(f"{side}_shoulder_rz")] = s * 1.3
            th[:, k, DOF_LAYOUT.index(f"{side}_shoulder_ry")] = s * (0.3 + 0.4 * np.sin(w))
            th[:, k, DOF_LAYOUT.index(f"{side}_elbow_ry")] = s * 0.7
            th[:, k, DOF_LAYOUT.index(f"{side}_hip_rx")] = -0.4 * s * np.sin(w) - 0.1
            th[:, k, DOF_LAYOUT.index(f"{side}_knee_rx")] = 0.4 + 0.3 * np.cos(w)
    return np.clip(th, DOF_LAYOUT.lower, DOF_LAYOUT.upper)


def _inputs(
    people: int, frames: int, fps: float, seed: int = 0
) -> tuple[list[np.ndarray], list[FramePoses]]:
    rng = np.random.default_rng(seed)
    cam = Camera.from_fov(W, H)
    th = _walkers(people, frames, fps, seed)
    off = bone_offsets(np.tile(rest_lengths(), (people, 1)))
    colours = rng.integers(0, 255, (people, 3))
    imgs, poses = [], []
    for t in range(frames):
        pos = forward_kinematics(th[t], off).positions
        j2d = cam.project(pos) + rng.normal(0, 2.0, (people, NUM_JOINTS, 2))
        j3d = pos - pos[:, :1] + rng.normal(0, 0.02, (people, NUM_JOINTS, 3))
        img = np.full((H, W, 3), 90, np.uint8)
        for k in range(people):
            for j, p in enumerate(PARENTS):
                if p >= 0:
                    a, b = j2d[k, p].astype(int), j2d[k, j].astype(int)
                    cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (150,) * 3, 4)
            quad = j2d[k, _TORSO].astype(np.int32)
            cv2.fillPoly(img, [quad], tuple(int(v) for v in colours[k]))
        lo, hi = j2d.min(axis=1), j2d.max(axis=1)
        poses.append(
            FramePoses(
                joints_2d=j2d.astype(np.float32),
                confidence=rng.uniform(0.5, 1.0, (people, NUM_JOINTS)).astype(np.float32),
                joints_3d=j3d.astype(np.float32),
                boxes=np.concatenate([lo - 10, hi + 10], axis=1).astype(np.float32),
                scores=np.full(people, 0.9, np.float32),
                width=W,
                height=H,
            )
        )
        imgs.append(img)
    return imgs, poses


def run(people: int = 10, frames: int = 100, fps: float = 30.0, warmup: int = 10) -> dict:
    """Time ``frames`` tracker updates (after ``warmup`` untimed ones) → figures (ms)."""
    imgs, poses = _inputs(people, frames + warmup, fps)
    tracker = Tracker(Camera.from_fov(W, H), TrackerOptions())
    tracker.timings = StageTimings()
    tracked = []
    for i, (img, fp) in enumerate(zip(imgs, poses, strict=True)):
        if i == warmup:
            tracker.timings = StageTimings()
        tracked.append(len(tracker.update(img, fp, 1 + round(i * 1e6 / fps))))
    ms = {k: np.array(v) for k, v in tracker.timings.ms.items()}
    both = ms["stage3_identity"] + ms["stage3_fit"]
    total = both + ms["stage3_output"]

    def stats(a: np.ndarray) -> dict[str, float]:
        return {"p50": round(float(np.percentile(a, 50)), 3),
                "p99": round(float(np.percentile(a, 99)), 3)}  # fmt: skip

    return {
        "benchmark": "stage3",
        "people": people,
        "frames": frames,
        "tracked_people_per_frame": round(float(np.mean(tracked[warmup:])), 2),
        "identity_ms": stats(ms["stage3_identity"]),
        "fit_ms": stats(ms["stage3_fit"]),
        "identity_plus_fit_ms": stats(both),
        "output_ms": stats(ms["stage3_output"]),
        "total_ms": stats(total),
        "fit_iterations_per_frame": TrackerOptions().fit_iterations,
    }


def main(args: argparse.Namespace) -> int:
    """For ``xnect bench stage3``: reads ``args.people`` (default 10) and ``args.frames``."""
    people = int(getattr(args, "people", 10) or 10)
    frames = int(getattr(args, "frames", 100) or 100)
    print(json.dumps(run(people=people, frames=max(frames, 10)), indent=2))
    return 0
