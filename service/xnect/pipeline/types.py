"""Result types of the per-frame pipeline (Stage I/II): dataclasses of numpy arrays."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from xnect.skeleton import NUM_JOINTS

if TYPE_CHECKING:
    from xnect.pipeline.schedule import ProposalPlan

# The models' precisions (``EstimatorOptions.precision``, ``--precision``, XNECT_PRECISION);
# auto: bf16 where the CPU computes it natively (``xnect.pipeline.mixed``), else fp32
PRECISIONS = ("auto", "fp32", "fp16", "bf16")


@dataclass(frozen=True)
class FramePoses:
    """All people found in one frame, P people, J = skeleton joints.

    joints_2d:  (P, J, 2) float32, pixels in the full frame (x right, y down).
    confidence: (P, J) float32 in [0, 1].
    joints_3d:  (P, J, 3) float32, metres, root-relative (pelvis at the origin), camera axes
                (x right, y down, z forward).
    boxes:      (P, 4) float32, x0, y0, x1, y1 in pixels (person region used for the crop).
    scores:     (P,) float32 person score in [0, 1].
    width, height: frame size in pixels.
    regions:    (P, 4) float32 or None: each person's region for the *next* frame of the same
                stream (centre x, centre y, side in pixels, rotation in radians), to be passed
                back as that frame's ``priors`` so people stay found when the detector misses
                them (MediaPipe's tracking regions).
    """

    joints_2d: np.ndarray
    confidence: np.ndarray
    joints_3d: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    width: int
    height: int
    regions: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = self.scores.shape[0] if self.scores.ndim == 1 else -1
        expected = {
            "joints_2d": (p, NUM_JOINTS, 2),
            "confidence": (p, NUM_JOINTS),
            "joints_3d": (p, NUM_JOINTS, 3),
            "boxes": (p, 4),
            "scores": (p,),
        }
        if self.regions is not None:
            expected["regions"] = (p, 4)
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"FramePoses.{name}: expected shape {shape}, got {got}")

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @classmethod
    def empty(cls, width: int, height: int) -> FramePoses:
        j = NUM_JOINTS
        return cls(
            joints_2d=np.zeros((0, j, 2), np.float32),
            confidence=np.zeros((0, j), np.float32),
            joints_3d=np.zeros((0, j, 3), np.float32),
            boxes=np.zeros((0, 4), np.float32),
            scores=np.zeros((0,), np.float32),
            width=width,
            height=height,
        )


@dataclass
class StageTimings:
    """Milliseconds spent per named stage, accumulated over calls."""

    ms: dict[str, list[float]] = field(default_factory=dict)

    def add(self, stage: str, ms: float) -> None:
        self.ms.setdefault(stage, []).append(ms)


class StageClock:
    """Laps of a pipeline run into `timings` (None: timing off). `lap(stage)` adds the time
    since the previous lap (or since construction) under `stage`, in milliseconds."""

    def __init__(self, timings: StageTimings | None) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings.add(stage, (now - self.last) * 1e3)
        self.last = now


class PoseEstimator(Protocol):
    """Stage I/II behind one interface: a batch of frames in, per-person poses out."""

    def estimate(
        self,
        frames: Sequence[np.ndarray],
        timings: StageTimings | None = None,
        priors: Sequence[np.ndarray | None] | None = None,
        plans: Sequence[ProposalPlan] | None = None,
    ) -> list[FramePoses]:
        """frames: BGR uint8 images (H, W, 3), any size. Returns one FramePoses per frame.

        priors: per frame, None or the previous frame's ``FramePoses.regions`` of the same
        stream; plans: per frame, which person-proposal passes to run (default: all; see
        ``xnect.pipeline.proposals.PersonStream``). An estimator may ignore both."""
        ...
