"""Identities through crossings (``xnect bench identity``): real people from ``shared/data``
(the pool of ``shared/tools/crowd_scene.py``) walking across a frame, passing in front of
and behind one another, with every person's id and keypoints known in every frame.

The scene: each walker is one labelled person, scaled by perspective (people lower in the
frame are nearer and taller), sliding across at a walking speed (1.1–1.7 m/s for a person
1.7 m tall) with a small bob, mirrored when walking left; nearer walkers are painted over
farther ones, and a joint under a nearer walker's picture or outside the frame is not
labelled in that frame. A person with fewer than ``MIN_JOINTS`` labelled joints is not in
that frame's truth. Frames go through JPEG as a video's would.

Stage I/II run once as a tracked stream (the proposal schedule, as ``xnect process``);
Stage III is replayed over those poses (``tracked``), so tracker settings compare on the
same input.
Prints recall, precision, IDF1, identity switches and fragmentations (`xnect.evaluation`).
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from xnect.evaluation import IdentityScores, identity_scores, match_greedy, oks
from xnect.pipeline.schedule import PersonStream, ScheduleOptions
from xnect.pipeline.types import FramePoses, PoseEstimator
from xnect.skeleton import COCO_INDEX

MIN_JOINTS = 6  # labelled joints a person needs to be in a frame's truth
BODY_M = 1.7  # a walker's height in metres, for its speed in pixels
COCO_FLIP = np.array([0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15])


@dataclass(frozen=True)
class Walker:
    """One labelled person's picture (h, w, 3) BGR and keypoints (17, 3) in it, already
    scaled and mirrored for its direction; foot: its baseline y in the frame (px; larger is
    nearer); x0: the picture's left edge (px) at frame ``start``; speed: px per frame
    (negative: walking left)."""

    picture: np.ndarray
    keypoints: np.ndarray
    foot: float
    x0: float
    start: int
    speed: float


@dataclass(frozen=True)
class Truth:
    """One frame's labelled people: ids (G,), COCO keypoints (G, 17, 3) px with v = 2 where
    the joint is in sight, areas (G,) px² (0.53 × the picture, as crowd_scene.py)."""

    ids: np.ndarray
    keypoints: np.ndarray
    areas: np.ndarray


def person_pool(data: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(picture BGR, keypoints (17, 3) in it) of every well-labelled person that
    ``shared/tools/crowd_scene.py`` draws from."""
    path = data.parent / "tools" / "crowd_scene.py"
    spec = importlib.util.spec_from_file_location("crowd_scene", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"xnect bench identity: {path} not found")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return list(module.people())


def walkers(
    pool: Sequence[tuple[np.ndarray, np.ndarray]],
    count: int,
    size: tuple[int, int],
    heights: tuple[float, float],
    frames: int,
    fps: float,
    seed: int = 0,
) -> list[Walker]:
    """``count`` walkers over ``frames`` frames of a w × h scene: baselines spread over the
    lower three fifths of the frame, picture heights from heights[0] (farthest) to
    heights[1] (nearest) px, each entering from a side drawn at random, the first two at
    once and the others at times spread over the first half of the clip."""
    w, h = size
    rng = np.random.default_rng(seed)
    far, near = 0.4 * h, 0.97 * h
    out = []
    for i in range(count):
        foot = far + (near - far) * (i + rng.uniform(0.2, 0.8)) / count
        tall = heights[0] + (heights[1] - heights[0]) * (foot - far) / (near - far)
        pic, k = scaled(*pool[i % len(pool)], tall)
        step = rng.uniform(1.1, 1.7) / fps * tall / BODY_M
        if rng.random() < 0.5:  # walking left: mirrored, entering from the right
            pic = np.ascontiguousarray(pic[:, ::-1])
            k = k[COCO_FLIP]
            k[:, 0] = np.where(k[:, 2] > 0, pic.shape[1] - 1 - k[:, 0], 0.0)
            x0, step = float(w), -step
        else:
            x0 = -float(pic.shape[1])
        start = int(rng.uniform(0, 0.5) * frames) if i >= 2 else 0
        out.append(Walker(pic, k, foot, x0, start, step))
    return out


def scaled(
    picture: np.ndarray, keypoints: np.ndarray, tall: float
) -> tuple[np.ndarray, np.ndarray]:
    """A person's picture (h, w, 3) and keypoints (17, 3) in it, scaled to ``tall`` px high."""
    s = tall / picture.shape[0]
    k = np.asarray(keypoints, float).copy()
    k[:, :2] *= s
    return cv2.resize(picture, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), k


def background(size: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A textured grey (h, w, 3) uint8 background with nobody in it (crowd_scene.py's)."""
    w, h = size
    rng = np.random.default_rng(seed)
    bg = np.repeat(rng.normal(120, 25, (h // 8 + 1, w // 8 + 1, 1)), 3, 2).clip(0, 255)
    bg = cv2.resize(bg.astype(np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(bg, (0, 0), 3)


def placement(walker: Walker, index: int, t: int, fps: float) -> tuple[int, int]:
    """The top-left corner (x, y) px of walker ``index``'s picture in frame t (its bob's
    phase is its index)."""
    ph = walker.picture.shape[0]
    x0 = round(walker.x0 + walker.speed * (t - walker.start))
    y0 = round(walker.foot - ph + 0.02 * ph * np.sin(2 * np.pi * 1.8 * t / fps + index))
    return x0, y0


def render(scene: Sequence[Walker], bg: np.ndarray, t: int, fps: float) -> tuple[np.ndarray, Truth]:
    """Frame t (h, w, 3) BGR through JPEG, and its truth."""
    frame = bg.copy()
    h, w = frame.shape[:2]
    placed = []  # (walker index, x0, y0) of those in the frame, farthest first
    for i in sorted(range(len(scene)), key=lambda i: scene[i].foot):
        wk = scene[i]
        if t < wk.start:
            continue
        ph, pw = wk.picture.shape[:2]
        x0, y0 = placement(wk, i, t, fps)
        xa, xb, ya, yb = max(x0, 0), min(x0 + pw, w), max(y0, 0), min(y0 + ph, h)
        if xa >= xb or ya >= yb:
            continue
        frame[ya:yb, xa:xb] = wk.picture[ya - y0 : yb - y0, xa - x0 : xb - x0]
        placed.append((i, x0, y0))
    ids, kps, areas = [], [], []
    for n, (i, x0, y0) in enumerate(placed):
        wk = scene[i]
        k = wk.keypoints.copy()
        k[:, 0] += x0
        k[:, 1] += y0
        seen = (k[:, 2] > 0) & (k[:, 0] >= 0) & (k[:, 0] < w) & (k[:, 1] >= 0) & (k[:, 1] < h)
        for j, xj, yj in placed[n + 1 :]:  # nearer walkers, painted over this one
            ph, pw = scene[j].picture.shape[:2]
            seen &= ~((k[:, 0] >= xj) & (k[:, 0] < xj + pw) & (k[:, 1] >= yj) & (k[:, 1] < yj + ph))
        if seen.sum() < MIN_JOINTS:
            continue
        k[:, 2] = np.where(seen, 2.0, 0.0)
        ids.append(i)
        kps.append(k)
        areas.append(0.53 * wk.picture.shape[0] * wk.picture.shape[1])
    ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    truth = Truth(np.array(ids, int), np.array(kps, float).reshape(-1, 17, 3), np.array(areas))
    return np.asarray(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)), truth


def video(scene: Sequence[Walker], bg: np.ndarray, frames: int, fps: float) -> Iterator[Any]:
    """(frame, truth) for t = 0 … frames − 1."""
    for t in range(frames):
        yield render(scene, bg, t, fps)


def stage12(
    estimator: PoseEstimator, scene: Sequence[Walker], bg: np.ndarray, frames: int, fps: float
) -> tuple[list[FramePoses], float]:
    """Stage I/II of the clip as a tracked stream (the default schedule) and ms per frame."""
    from xnect_bench.runtime import runtime_settings

    stream = PersonStream(ScheduleOptions.from_settings(runtime_settings()))
    poses, t0 = [], time.perf_counter()
    for frame, _ in video(scene, bg, frames, fps):
        poses.append(stream.estimate(estimator, frame))
    return poses, (time.perf_counter() - t0) * 1e3 / max(frames, 1)


def tracked(
    poses: Sequence[FramePoses],
    scene: Sequence[Walker],
    bg: np.ndarray,
    fps: float,
    changes: dict[str, Any] | None = None,
    fov_deg: float = 60.0,
    foot_lock: str = "auto",
) -> Iterator[tuple[Truth, list[Any]]]:
    """Stage III over recorded poses (the worker's tracker; ``changes``: TrackerOptions
    fields to set, e.g. ``{"coast_s": 1.5}``; ``foot_lock``: its mode, ``"off"`` for the
    fit alone): each frame's truth and tracked people."""
    from xnect.process import stage3_tracker

    h, w = bg.shape[:2]
    tracker = stage3_tracker(None, (w, h), fov_deg, foot_lock=foot_lock)
    if changes:
        inner = tracker._tracker  # type: ignore[attr-defined]
        inner.options = replace(inner.options, **changes)
        inner.reset()
    for t, ((frame, truth), p) in enumerate(
        zip(video(scene, bg, len(poses), fps), poses, strict=True)
    ):
        people, _ = tracker.update(frame, p, round(t * 1e6 / fps))
        yield truth, people


def scored(frames: Iterable[tuple[Truth, list[Any]]]) -> tuple[IdentityScores, int]:
    """Each frame's truth and tracked people (``tracked``) → identity scores against the
    truth (OKS ≥ 0.5 on the joints in sight) and the number of ids given out."""
    t_ids, o_ids, sims = [], [], []
    for truth, people in frames:
        kp = np.array([q.joints_2d for q in people], float)
        kp = kp[:, COCO_INDEX] if len(kp) else np.zeros((0, 17, 2))
        t_ids.append(truth.ids)
        o_ids.append(np.array([q.id for q in people], int))
        sims.append(oks(kp, truth.keypoints, truth.areas))
    ids = len({int(i) for o in o_ids for i in o})
    return identity_scores(t_ids, o_ids, sims), ids


def scores_json(s: IdentityScores, ids: int) -> dict[str, Any]:
    return {
        "recall": round(s.recall, 3),
        "precision": round(s.precision, 3),
        "idf1": round(s.idf1, 3),
        "switches": s.switches,
        "fragments": s.fragments,
        "ids_per_person": round(s.ids_per_person, 2),
        "ids": ids,
        "truth_person_frames": s.truth,
    }


# share of a person's labelled joints in sight
VISIBLE_BINS = {"under 50 %": (0.0, 0.5), "50-80 %": (0.5, 0.8), "80-99 %": (0.8, 1.0),
                "all in sight": (1.0, 1.01)}  # fmt: skip


def recall_by_visibility(
    poses: Sequence[FramePoses | None], truths: Sequence[Truth], scene: Sequence[Walker]
) -> dict[str, Any]:
    """Share of the labelled people found (OKS ≥ 0.5) by how much of each is in sight (its
    joints in sight over its labelled joints), over the frames whose poses are given."""
    found: dict[str, list[bool]] = {name: [] for name in VISIBLE_BINS}
    for p, truth in zip(poses, truths, strict=True):
        if p is None:
            continue
        kp = np.asarray(p.joints_2d, float)[:, COCO_INDEX]
        hit = set(match_greedy(oks(kp, truth.keypoints, truth.areas), 0.5).pairs[:, 1].tolist())
        for g, i in enumerate(truth.ids):
            share = (truth.keypoints[g, :, 2] > 0).sum() / (scene[i].keypoints[:, 2] > 0).sum()
            for name, (lo, hi) in VISIBLE_BINS.items():
                if lo <= share < hi:
                    found[name].append(g in hit)
    return {
        name: {"people": len(v), "recall": round(float(np.mean(v)), 3) if v else None}
        for name, v in found.items()
    }


def run(
    estimator: PoseEstimator,
    data: Path,
    count: int = 16,
    size: tuple[int, int] = (1280, 720),
    heights: tuple[float, float] = (60.0, 120.0),
    frames: int = 300,
    fps: float = 25.0,
    seed: int = 0,
    every: int = 10,
) -> dict[str, Any]:
    """The clip through Stage I/II once as a tracked stream, then Stage III → identity
    figures; recall by the share in sight, of the tracked stream and of every proposal pass
    on every ``every``-th frame (a photo each: what the models find, the schedule aside)."""
    scene = walkers(person_pool(data), count, size, heights, frames, fps, seed)
    bg = background(size, seed)
    poses, ms = stage12(estimator, scene, bg, frames, fps)
    truths, photos = [], []
    for t, (frame, truth) in enumerate(video(scene, bg, frames, fps)):
        truths.append(truth)
        photos.append(estimator.estimate([frame])[0] if t % every == every // 2 else None)
    sampled = [p if q is not None else None for p, q in zip(poses, photos, strict=True)]
    return {
        "walkers": count, "size": list(size), "picture_heights_px": list(heights),
        "frames": frames, "fps": fps, "seed": seed,
        "stage12_ms_per_frame": round(ms, 1),
        "identity": scores_json(*scored(tracked(poses, scene, bg, fps))),
        "recall_by_share_in_sight": {
            "tracked": recall_by_visibility(sampled, truths, scene),
            "every_pass": recall_by_visibility(photos, truths, scene),
        },
    }  # fmt: skip
