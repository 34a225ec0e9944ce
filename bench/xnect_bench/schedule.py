"""What the proposal schedule misses (``xnect bench schedule``): a real video's people as a
tracked stream finds them (Stage I/II with ``PersonStream``: previous-frame regions, the
glance, the sweep) against every proposal pass on every frame (each frame as a photo), on
every ``every``-th frame. The per-frame people are the reference (there are no labels); a
reference person counts as found when a tracked person matches it at OKS ≥ 0.5 on its
confident joints. Misses are split by how tall the person is, whether it stands near the
frame's edge, and whether a found person's box covers most of it. Prints JSON."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from xnect.evaluation import match_greedy, oks
from xnect.pipeline.schedule import FULL, PersonStream, ScheduleOptions
from xnect.pipeline.types import FramePoses, PoseEstimator
from xnect.skeleton import COCO_INDEX

SEEN = 0.5  # a reference joint counts where its confidence is at least this


def tracked_poses(
    estimator: PoseEstimator, frames: list[np.ndarray], options: ScheduleOptions
) -> tuple[list[FramePoses], float]:
    """Stage I/II of consecutive frames as a tracked stream → poses of every frame and the
    mean ms per frame."""
    stream = PersonStream(options)
    t0 = time.perf_counter()
    poses = [stream.estimate(estimator, f) for f in frames]
    return poses, (time.perf_counter() - t0) * 1e3 / max(len(frames), 1)


def _coco(poses: FramePoses) -> tuple[np.ndarray, np.ndarray]:
    """(P, 17, 2) px and (P, 17) confidence in COCO order."""
    return (np.asarray(poses.joints_2d, np.float64)[:, COCO_INDEX],
            np.asarray(poses.confidence, np.float64)[:, COCO_INDEX])  # fmt: skip


def _boxes(kp: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """(P, 4) x0, y0, x1, y1 of the confident joints (all joints where none is)."""
    seen = (conf >= SEEN)[..., None]
    seen = np.where(seen.any(axis=1, keepdims=True), seen, True)
    lo = np.where(seen, kp, np.inf).min(axis=1)
    hi = np.where(seen, kp, -np.inf).max(axis=1)
    return np.concatenate([lo, hi], axis=1)


def compare(reference: FramePoses, tracked: FramePoses) -> dict[str, Any]:
    """One frame: the reference people, which of them the tracked poses found, and each
    missed one's height (px), whether it is near the edge (its box within 5 % of the
    frame's border) and whether a found person's box covers ≥ 50 % of its box."""
    rk, rc = _coco(reference)
    tk, tc = _coco(tracked)
    ref_box = _boxes(rk, rc)
    area = np.prod(np.clip(ref_box[:, 2:] - ref_box[:, :2], 1.0, None), axis=1)
    labelled = np.concatenate([rk, (rc >= SEEN)[..., None].astype(np.float64)], axis=-1)
    found = np.zeros(len(rk), bool)
    pairs = np.zeros((0, 2), np.int64)
    if len(rk) and len(tk):
        pairs = np.asarray(match_greedy(oks(tk, labelled, area), 0.5).pairs).reshape(-1, 2)
        found[pairs[:, 1]] = True
    w, h = reference.width, reference.height
    margin = 0.05 * np.array([w, h])
    edge = (ref_box[:, :2] < margin).any(axis=1) | (ref_box[:, 2:] > [w, h] - margin).any(axis=1)
    t_box = _boxes(tk, tc)
    lo = np.maximum(ref_box[:, None, :2], t_box[None, :, :2])
    hi = np.minimum(ref_box[:, None, 2:], t_box[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=-1)  # (R, T)
    covered = (inter / area[:, None] >= 0.5).any(axis=1) if len(tk) else np.zeros(len(rk), bool)
    return {
        "reference": len(rk),
        "tracked": len(tk),
        "found": int(found.sum()),
        "extra": len(tk) - len(pairs),
        "missed_height": (ref_box[~found, 3] - ref_box[~found, 1]).tolist(),
        "missed_edge": edge[~found].tolist(),
        "missed_covered": covered[~found].tolist(),
    }


def run(
    estimator: PoseEstimator, frames: list[np.ndarray], options: ScheduleOptions, every: int = 10
) -> dict[str, Any]:
    """The tracked stream over every frame against each ``every``-th frame as a photo."""
    tracked, tracked_ms = tracked_poses(estimator, frames, options)
    t0 = time.perf_counter()
    reference = [estimator.estimate([f], plans=[FULL])[0] for f in frames[::every]]
    photo_ms = (time.perf_counter() - t0) * 1e3 / max(len(reference), 1)
    rows = [compare(r, t) for r, t in zip(reference, tracked[::every], strict=True)]
    ref = sum(r["reference"] for r in rows)
    found = sum(r["found"] for r in rows)
    heights = np.array([x for r in rows for x in r["missed_height"]])
    edge = np.array([x for r in rows for x in r["missed_edge"]], bool)
    covered = np.array([x for r in rows for x in r["missed_covered"]], bool)
    schedule = {"whole_every": options.whole_every, "sweep_frames": options.sweep_frames,
                "sweep_max_frames": options.sweep_max_frames,
                "search_frames": options.search_frames,
                "quiet_frames": options.quiet_frames}  # fmt: skip
    return {
        "frames": len(frames),
        "checked_frames": len(rows),
        "schedule": schedule,
        "reference_people_per_frame": round(ref / max(len(rows), 1), 2),
        "tracked_people_per_frame": round(
            float(np.mean([len(t) for t in tracked])) if tracked else 0.0, 2
        ),
        "found_share": round(found / max(ref, 1), 3),
        "extra_per_frame": round(sum(r["extra"] for r in rows) / max(len(rows), 1), 2),
        "missed": ref - found,
        "missed_by_height_px": {
            "under_80": int((heights < 80).sum()),
            "80_to_150": int(((heights >= 80) & (heights < 150)).sum()),
            "150_up": int((heights >= 150).sum()),
        },
        "missed_near_edge": int(edge.sum()),
        "missed_under_a_found_person": int(covered.sum()),
        "missed_elsewhere": int((~edge & ~covered).sum()),
        "ms_per_frame": {"tracked": round(tracked_ms, 2), "photo": round(photo_ms, 2)},
    }
