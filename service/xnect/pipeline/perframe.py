"""The default per-frame pipeline (Stage I/II): person proposals + batched BlazePose GHUM.

1. Person proposals (``proposals.py``): MoveNet MultiPose on the whole frame and on
   native-scale tiles, merged; which passes run is the frame's ``ProposalPlan`` (all of them
   for a photo; for a tracked stream mostly none: its people are followed from their regions).
2. A BlazePose region (centre, scale, in-plane rotation) per proposal, merged with the regions
   the stream's people had in the previous frame.
3. All crops of all frames through BlazePose landmarks in one batched ONNX call.
4. Landmarks mapped back to image pixels and onto the project's skeleton.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
import onnxruntime as ort

from xnect.evaluation import oks
from xnect.pipeline.accel import (
    BoundSession,
    on_device,
    provider_options,
    select_providers,
    session_options,
)
from xnect.pipeline.blazepose import (
    BlazePoseLandmarker,
    LandmarkBatch,
    Rois,
    landmarks_to_skeleton,
    rois_from_keypoints,
    rois_from_landmarks,
)
from xnect.pipeline.movenet import MoveNetPeople
from xnect.pipeline.proposals import (
    SEEN,
    PersonProposer,
    ProposalOptions,
    keypoint_boxes,
    merge_people,
)
from xnect.pipeline.schedule import FULL, ProposalPlan
from xnect.pipeline.types import PRECISIONS, FramePoses, StageClock, StageTimings
from xnect.skeleton import COCO_INDEX

LANDMARK_VARIANTS = ("lite", "full", "heavy")


@dataclass(frozen=True)
class EstimatorOptions:
    """landmarks: BlazePose variant; proposals: the proposal stage's tiling and thresholds;
    min_pose_flag: BlazePose 'person present' threshold for a new person, min_follow_flag
    for a person followed from the previous frame, weak_pose_flag for a new person whose
    proposal's MoveNet person score is below weak_score (``present``); max_people: most people
    per frame (a bound on the work, not on what the proposals can find); same_person: a
    proposal whose centre lies closer than this fraction of a followed region's size is that
    person (a proposal of the followed person itself lies within 0.075 of the side on the
    MediaPipe benchmark's panned person, the person walking beside someone on vtest.avi
    0.27–0.30 away: 0.35 dropped the second of every such pair, 0.2 finds them: 4.73 → 5.07
    people per frame);
    same_pose: two people whose landmarks agree above this keypoint similarity are one
    (``distinct_people``); threads: ONNX Runtime intra-op threads (0 = runtime default);
    providers: ONNX Runtime execution providers in order of
    preference; landmark_lanes: on a CPU, batches of crops are split over this many
    concurrent landmark calls (0: two where there are at least two cores; 1: one call, see
    ``BlazePoseLandmarker``)."""

    landmarks: str = "full"
    proposals: ProposalOptions = field(default_factory=ProposalOptions)
    min_pose_flag: float = 0.5
    min_follow_flag: float = 0.3
    weak_score: float = 0.25
    weak_pose_flag: float = 0.8
    max_people: int = 64
    same_person: float = 0.2
    same_pose: float = 0.5
    threads: int = 0
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    # "fp16": models converted to float16 (I/O stays float32), for GPUs; "bf16": on a CPU,
    # BlazePose's backbone in bfloat16 (``mixed``); "auto": bf16 where the CPU computes it
    # natively, the providers are the CPU and the variant is full, else fp32
    # (``loading.resolve_precision``)
    precision: str = "auto"
    landmark_lanes: int = 0

    def __post_init__(self) -> None:
        if self.landmarks not in LANDMARK_VARIANTS:
            raise ValueError(
                f"landmarks: expected one of {LANDMARK_VARIANTS}, got {self.landmarks!r}"
            )
        if not 0.0 <= self.min_follow_flag <= self.min_pose_flag <= 1.0:
            raise ValueError(
                "min_follow_flag, min_pose_flag: expected 0 ≤ follow ≤ pose ≤ 1, got "
                f"{self.min_follow_flag}, {self.min_pose_flag}"
            )
        if not (0.0 <= self.weak_score <= 1.0 and self.min_pose_flag <= self.weak_pose_flag <= 1.0):
            raise ValueError(
                "weak_score, weak_pose_flag: expected 0 ≤ weak_score ≤ 1 and min_pose_flag ≤ "
                f"weak_pose_flag ≤ 1, got {self.weak_score}, {self.weak_pose_flag}"
            )
        if self.landmark_lanes < 0:
            raise ValueError(f"landmark_lanes: expected ≥ 0, got {self.landmark_lanes}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {PRECISIONS}, got {self.precision!r}")


def make_session(
    path: Path, options: EstimatorOptions, fixed_shapes: bool = False, threads: int | None = None
) -> ort.InferenceSession:
    """A session on the first available provider of ``options.providers`` (CPU fallback is
    logged), without spin-waiting threads; on a GPU its ``run`` goes through an I/O binding.
    fixed_shapes: the model sees few input shapes (memory patterns on, see ``accel``);
    threads: intra-op threads (default ``options.threads``)."""
    so = session_options(options.threads if threads is None else threads, mem_pattern=fixed_shapes)
    providers = select_providers(options.providers)
    opts = provider_options(providers, path.parent, fp16=options.precision == "fp16")
    session = ort.InferenceSession(
        str(path), sess_options=so, providers=providers, provider_options=opts
    )
    return cast(ort.InferenceSession, BoundSession(session)) if on_device(session) else session


class DefaultEstimator:
    """Person proposals → BlazePose regions → batched BlazePose landmarks → skeleton.

    The proposal stage of a frame runs on a thread of its own while the landmark model
    follows the people already known (the priors' regions do not depend on it); only the
    people it adds are landmarked after it. On a CPU the two overlap well (MoveNet's many
    small operations leave cores idle): 6 people with a glance 55 → 38 ms, 1 person 16 → 13
    ms on 2 cores."""

    def __init__(
        self,
        proposer: PersonProposer,
        landmarker: BlazePoseLandmarker,
        options: EstimatorOptions = EstimatorOptions(),
        follower: BlazePoseLandmarker | None = None,
    ) -> None:
        """follower: the landmarker of the people followed into a frame from their previous
        regions (default: ``landmarker``, which landmarks everyone the proposals add). With
        precision bf16 it is the mixed-precision one (``mixed``): BlazePose's person flag
        decides whether a new proposal is a person at all, and in bf16 it moves by up to
        0.13 (a half-seen walker at the frame's edge 0.58 → 0.47, under the 0.5 a new person
        needs), so new people stay in fp32; a followed person only needs 0.3."""
        self.proposer = proposer
        self.landmarker = landmarker
        self.follower = follower or landmarker
        self.options = options
        self._proposals = ThreadPoolExecutor(1, "proposals")
        self._apart = ThreadPoolExecutor(1, "proposals-apart")  # ProposalPlan.later's looks
        self._last_apart: Future[MoveNetPeople] | None = None

    def estimate(
        self,
        frames: Sequence[np.ndarray],
        timings: StageTimings | None = None,
        priors: Sequence[np.ndarray | None] | None = None,
        plans: Sequence[ProposalPlan] | None = None,
    ) -> list[FramePoses]:
        """frames: BGR uint8 (H, W, 3) of any sizes. One FramePoses per frame.

        priors: per frame, None or the previous frame's ``FramePoses.regions`` of the same
        stream. Those regions are landmarked too, so a person the proposals miss in this
        frame (or that this frame's plan does not look for) stays found while BlazePose still
        sees a person there; proposals that coincide with a prior region are merged into it.
        plans: per frame, which proposal passes run (default: all, as for a photo). A plan
        with ``later`` starts its sweep tile on the thread for looks apart and goes on
        (``ProposalPlan.split``); one with ``join`` adds the people of the stream's oldest
        look apart, started frames before, waiting for it if it still runs (they are
        merged with this frame's proposals, at the places the look saw them).

        timings: "stage1_detect" is the proposal stage's own time (it runs beside the
        landmarks of the known people), "stage1_wait" what the landmarks then still waited
        for it.
        """
        for i, f in enumerate(frames):
            if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
                raise ValueError(
                    f"frames[{i}]: expected a (H, W, 3) uint8 BGR image, got {f.shape} {f.dtype}"
                )
        if priors is not None and len(priors) != len(frames):
            raise ValueError(f"priors: expected {len(frames)} entries, got {len(priors)}")
        if plans is not None and len(plans) != len(frames):
            raise ValueError(f"plans: expected {len(frames)} entries, got {len(plans)}")
        priors_ = list(priors or [None] * len(frames))
        t = StageClock(timings)
        # The looks joining this frame (started frames before), then this frame's looks apart.
        given = list(plans or [FULL] * len(frames))
        joins = [p.later if p.join else None for p in given]
        plans_ = [self._start_apart(*args) for args in zip(frames, given, priors_, strict=True)]
        # Most tracked frames look for nobody: then there is nothing to hand to the thread.
        looks = any(plan.looks for plan in plans_)
        proposed = self._proposals.submit(self._propose, frames, plans_, priors_) if looks else None
        # The known people (each frame's prior regions, which merge_regions puts first).
        known = [
            _as_rois((np.zeros((0, 4)) if p is None else np.asarray(p))[: self.options.max_people])
            for p in priors_
        ]
        apart = self._last_apart is not None and not self._last_apart.done()
        known_batch = self._landmarks(
            frames, known, shared=proposed is not None or apart, landmarker=self.follower
        )
        t.lap("stage2_landmarks")
        if proposed is None:
            people, detect_ms = [MoveNetPeople.empty() for _ in frames], 0.0
        else:
            people, detect_ms = proposed.result()
        t.lap("stage1_wait")
        found = [None if later is None else later.take() for later in joins]
        same = self.proposer.options.same
        people = [p if extra is None else merge_people([p, extra], same)
                  for p, extra in zip(people, found, strict=True)]  # fmt: skip
        if timings is not None:
            timings.add("stage1_detect", detect_ms)
        rois, scores, fresh = [], [], []
        for i, (p, f) in enumerate(zip(people, frames, strict=True)):
            detected = rois_from_keypoints(p.keypoints, p.scores, f.shape[1], f.shape[0])
            r, s = merge_regions(detected, p.person_scores, priors_[i], self.options)
            rois.append(r)
            scores.append(s)
            q = len(known[i])
            fresh.append(_as_rois(_stack(r)[q:]))
        t.lap("crops")
        fresh_batch = self._landmarks(frames, fresh, shared=apart)
        t.lap("stage2_landmarks")
        counts = [len(r) for r in rois]
        if sum(counts) == 0:
            return [FramePoses.empty(f.shape[1], f.shape[0]) for f in frames]
        # Per frame: its known people, then its new ones (the order of rois).
        k_rows = np.split(np.arange(len(known_batch)), np.cumsum([len(r) for r in known])[:-1])
        f_rows = np.split(len(known_batch) + np.arange(len(fresh_batch)),
                          np.cumsum([len(r) for r in fresh])[:-1])  # fmt: skip
        order = np.concatenate([np.concatenate(kf) for kf in zip(k_rows, f_rows, strict=True)])
        batch = LandmarkBatch.cat([known_batch, fresh_batch]).take(order)
        joints_2d, joints_3d, confidence = landmarks_to_skeleton(batch)
        nxt = rois_from_landmarks(batch)
        regions = np.concatenate([nxt.center, nxt.size[:, None], nxt.rotation[:, None]], axis=1)
        results: list[FramePoses] = []
        start = 0
        for f, r, sc, n, k in zip(frames, rois, scores, counts, known, strict=True):
            sl = slice(start, start + n)
            start += n
            flag = batch.pose_flag[sl]
            # a prior region without a detection scores by BlazePose's own presence flag
            score = np.where(np.isnan(sc), flag, sc)
            half = r.size[:, None] / 2.0
            boxes = np.concatenate([r.center - half, r.center + half], axis=1)
            keep = present(flag, np.arange(n) < len(k), sc, cut_by_frame(boxes, f.shape),
                           self.options)  # fmt: skip
            keep[keep] = distinct_people(joints_2d[sl][keep], confidence[sl][keep], score[keep],
                                         self.options.same_pose)  # fmt: skip
            results.append(
                FramePoses(
                    joints_2d=joints_2d[sl][keep].astype(np.float32),
                    confidence=confidence[sl][keep].astype(np.float32),
                    joints_3d=joints_3d[sl][keep].astype(np.float32),
                    boxes=boxes[keep].astype(np.float32),
                    scores=score[keep].astype(np.float32),
                    width=f.shape[1],
                    height=f.shape[0],
                    regions=regions[sl][keep].astype(np.float32),
                )
            )
        t.lap("skeleton")
        return results

    def release_memory(self) -> None:
        """Hand the models' unused runtime memory back (the worker calls it when idle)."""
        self.proposer.detector.release_memory()
        self.landmarker.release_memory()
        if self.follower is not self.landmarker:
            self.follower.release_memory()

    def _propose(
        self,
        frames: Sequence[np.ndarray],
        plans: Sequence[ProposalPlan],
        priors: Sequence[np.ndarray | None],
    ) -> tuple[list[MoveNetPeople], float]:
        """Stage I of every frame (on the proposal thread) and its milliseconds."""
        t0 = time.perf_counter()
        people = [
            self.proposer.propose(f, plan, prior) if plan.looks else MoveNetPeople.empty()
            for f, plan, prior in zip(frames, plans, priors, strict=True)
        ]
        return people, (time.perf_counter() - t0) * 1e3

    def _start_apart(
        self, frame: np.ndarray, plan: ProposalPlan, prior: np.ndarray | None
    ) -> ProposalPlan:
        """Start the plan's passes that run apart (``ProposalPlan.split``) on their thread,
        over a copy of the frame; the passes this frame waits for."""
        now, apart = plan.split()
        if apart is not None and plan.later is not None:
            self._last_apart = self._apart.submit(self.proposer.propose, frame.copy(), apart, prior)
            plan.later.start(self._last_apart)
        return now

    def _landmarks(
        self,
        frames: Sequence[np.ndarray],
        rois: Sequence[Rois],
        shared: bool = False,
        landmarker: BlazePoseLandmarker | None = None,
    ) -> LandmarkBatch:
        """BlazePose on the given regions of every frame, in one batch (frame by frame), on
        ``landmarker`` (default: the new people's), each lane cutting its own crops; shared:
        proposals run beside it (``BlazePoseLandmarker.landmark``)."""
        return (landmarker or self.landmarker).landmark(frames, rois, shared)


def _as_rois(regions: np.ndarray) -> Rois:
    r = np.asarray(regions, dtype=np.float64).reshape(-1, 4)
    return Rois(center=r[:, :2].copy(), size=r[:, 2].copy(), rotation=r[:, 3].copy())


def merge_regions(
    detected: Rois, detected_scores: np.ndarray, prior: np.ndarray | None, options: EstimatorOptions
) -> tuple[Rois, np.ndarray]:
    """The frame's person regions: the previous frame's regions (prior, (Q, 4)) first, then the
    detections that are none of those people, at most ``options.max_people``.

    Returns the regions and their scores (P,): the detection's person score, NaN for a prior
    region that no detection confirms. A detection covers a prior region when their centres
    are closer than ``options.same_person`` × the larger side (a proposal's keypoints are
    too coarse to tell a person partly behind a followed one from that one: tried, it
    added people made of two neighbours' halves).
    """
    det_scores = np.asarray(detected_scores, dtype=np.float64)
    if prior is None or len(prior) == 0:
        n = min(len(detected), options.max_people)
        return _as_rois(_stack(detected)[:n]), det_scores[:n]
    pri = _as_rois(prior)
    d = np.linalg.norm(pri.center[:, None, :] - detected.center[None, :, :], axis=-1)  # (Q, P)
    side = np.maximum(pri.size[:, None], detected.size[None, :])
    same = d < options.same_person * side
    prior_scores = np.full(len(pri), np.nan)
    if same.size:
        matched = same.any(axis=1)
        best = np.where(same, det_scores[None, :], -1.0).max(axis=1)
        prior_scores[matched] = best[matched]
    fresh = ~same.any(axis=0) if same.size else np.ones(len(detected), bool)
    regions = np.concatenate([_stack(pri), _stack(detected)[fresh]], axis=0)[: options.max_people]
    scores = np.concatenate([prior_scores, det_scores[fresh]])[: options.max_people]
    return _as_rois(regions), scores


def _stack(r: Rois) -> np.ndarray:
    return np.concatenate([r.center, r.size[:, None], r.rotation[:, None]], axis=1)


def present(
    flags: np.ndarray,
    followed: np.ndarray,
    scores: np.ndarray,
    cut: np.ndarray,
    options: EstimatorOptions,
) -> np.ndarray:
    """(P,) bool: which landmarked regions hold a person, by BlazePose's presence flags (P,)
    with hysteresis: a person followed into the frame (followed (P,) bool: its region came
    from the previous frame) stays while its flag is at least ``min_follow_flag``, a new one
    needs ``min_pose_flag``, or ``weak_pose_flag`` where its proposal's MoveNet person score
    (scores (P,); NaN where there is none) is below ``weak_score`` and its region lies inside
    the frame (cut (P,) bool: the region crosses the frame's edge; someone walking in scores
    low on both). Small people's flags dip below 0.5 for a frame or two while they walk;
    each dip lost them until the sweep came back (vtest.avi: 85.1 → 87.8 % of the people
    that every pass on every frame finds, ids 42 → 37). Weak proposals: a mocap camera on
    the MediaPipe benchmark's wall came in at 0.21–0.23 with flags 0.74 and 0.78 and, once
    followed, stayed at 0.93–0.96 (a ghost in 26 of 300 frames). The 24 true people in crowd
    photos and walker frames that scored below 0.25 had flags of 0.84 and more; a 120 px
    walker half in at the frame's edge came in at 0.58 and 0.72."""
    weak = ~followed & ~cut & (np.nan_to_num(scores, nan=1.0) < options.weak_score)
    need = np.where(followed, options.min_follow_flag,
                    np.where(weak, options.weak_pose_flag, options.min_pose_flag))  # fmt: skip
    return np.asarray(flags >= need, bool)


def cut_by_frame(boxes: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(P,) bool: whether each box (P, 4) x0, y0, x1, y1 px (a region's square) crosses the
    edge of a frame of shape (H, W, ...)."""
    size = np.array([shape[1], shape[0]], float)
    return np.asarray(((boxes[:, :2] < 0) | (boxes[:, 2:] > size)).any(axis=1))


def distinct_people(
    joints_2d: np.ndarray, confidence: np.ndarray, scores: np.ndarray, same_pose: float
) -> np.ndarray:
    """(P,) bool: False for a person whose landmarks coincide with a better-scoring one's (two
    regions that converged on the same body), as pose estimators' keypoint NMS does: the object
    keypoint similarity (COCO sigmas) of its 17 COCO joints against the better one's seen
    joints, on that one's keypoint box, above ``same_pose``. Two people who overlap, one partly
    behind the other, stay apart: their hips may be close, their limbs are not.

    joints_2d: (P, J, 2) px and confidence (P, J) in the project skeleton; scores (P,) (NaN
    ranks last)."""
    p = len(joints_2d)
    keep = np.ones(p, bool)
    if p < 2:
        return keep
    kp = np.asarray(joints_2d, np.float64)[:, COCO_INDEX]
    sim = pose_similarity(kp, kp, np.asarray(confidence)[:, COCO_INDEX])  # row against column
    order = np.argsort(-np.nan_to_num(scores, nan=0.0), kind="stable")
    rank = np.empty(p, np.int64)
    rank[order] = np.arange(p)
    for i in order:
        if keep[i]:  # it drops the weaker people on its body
            keep &= ~((sim[:, i] > same_pose) & (rank > rank[i]))
    return keep


def pose_similarity(poses: np.ndarray, ref: np.ndarray, ref_confidence: np.ndarray) -> np.ndarray:
    """(P, Q) object keypoint similarity (COCO sigmas) of poses (P, 17, 2) px, COCO order,
    against reference poses ref (Q, 17, 2) px: on each reference's seen joints (confidence
    (Q, 17) ≥ ``SEEN``), at the scale of its keypoint box."""
    ref = np.asarray(ref, np.float64)
    box = keypoint_boxes(ref, ref_confidence)
    area = np.prod(np.clip(box[:, 2:] - box[:, :2], 1.0, None), axis=1)
    labelled = np.concatenate([ref, (ref_confidence >= SEEN)[..., None]], axis=-1)
    return oks(np.asarray(poses, np.float64), labelled, area)


def cpu_threads(options: EstimatorOptions) -> int:
    """The CPU threads the models share: ``options.threads``, or one per core."""
    return options.threads or os.cpu_count() or 1


def landmark_lanes(options: EstimatorOptions, session: ort.InferenceSession) -> tuple[int, int]:
    """(lanes, intra-op threads per lane) for the landmark model: lanes only on a CPU
    provider, ``options.landmark_lanes`` or two where there are at least two cores, the
    cores shared among them."""
    if on_device(session):
        return 1, 0
    cores = cpu_threads(options)
    lanes = options.landmark_lanes or (2 if cores >= 2 else 1)
    return lanes, max(1, cores // lanes)
