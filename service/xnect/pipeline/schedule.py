"""When the proposal stage runs: per-frame plans and the per-stream state that chooses them.

Kept apart from the models (no ONNX Runtime here) so the worker's session state can hold it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from xnect.pipeline.types import FramePoses

if TYPE_CHECKING:
    from xnect.pipeline.types import PoseEstimator, StageTimings
    from xnect.settings import Settings


@dataclass(frozen=True)
class ProposalPlan:
    """Which proposal passes one frame runs.

    whole: the whole-frame pass; glance: run it at the smaller ``ProposalOptions.glance_side``
    (a look for people walking in, who are large when they enter); sweep: None runs every
    tile of ``tile_grid``, else this frame's index in a sweep over ``sweep_frames`` frames
    (0: no tiles), which runs at most one tile per frame: tile t with t ≡ sweep (mod P),
    P = max(sweep_frames, tile count); focus: regions (centre x, centre y, side px) where
    someone was just lost: every tile that overlaps one also runs (small people lost between
    sweeps are looked for where they were). ``FULL`` runs everything (a photo, a stream's
    first frame)."""

    whole: bool
    glance: bool = False
    sweep: int | None = None
    sweep_frames: int = 0
    focus: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        if self.sweep is not None and (self.sweep < 0 or self.sweep_frames < 0):
            raise ValueError(
                f"sweep, sweep_frames: expected ≥ 0, got {self.sweep}, {self.sweep_frames}"
            )

    @property
    def looks(self) -> bool:
        """Whether the plan runs any pass at all."""
        return self.whole or self.sweep is None or self.sweep_frames > 0 or bool(self.focus)

    def tiles(self, count: int) -> range:
        """Indices of the tiles this plan runs out of ``count``."""
        if self.sweep is None:
            return range(count)
        if self.sweep_frames == 0 or count == 0:
            return range(0)
        period = max(self.sweep_frames, count)
        return range(self.sweep % period, count, period)


FULL = ProposalPlan(whole=True)


@dataclass(frozen=True)
class ScheduleOptions:
    """When a stream runs the proposal stage (MediaPipe's and RTMPose's practice: follow the
    known people with the landmark model every frame, look for new ones only now and then).

    The rule: the stream's first frame runs every pass (whole frame + all tiles); after that
    every frame follows its people from their previous regions, and
    - a glance over the whole frame (the whole-frame pass at a smaller input) runs every
      ``whole_every`` frames (3: a person who walks in is found within 3 frames); the full
      whole-frame pass runs on every frame while nobody is followed and on the frame after
      someone was lost;
    - the native-scale tiles (small people) run as a sweep, at most one tile per frame: sweep
      step s runs tile t ≡ s (mod P), P = max(``sweep_frames``, number of tiles), so every
      part of the frame is looked at natively once every P steps (``sweep_frames`` = 0: no
      sweep). A step runs on every frame at first, and backs off where sweeping does not
      pay: ``sweep_frames`` steps in which nobody new appeared halve how often steps run
      (the sweep period doubles), down to one sweep per ``sweep_max_frames`` frames; anyone
      new (found by a tile or a glance) brings it back to every frame. A busy street keeps
      sweeping; one person at a desk stops paying for it (a small newcomer is then found
      within ``sweep_max_frames`` frames, a large one by the glance).

    every_frame: run every pass on every frame (per-frame use: ``--no-track``, sessions
    without Stage III); the previous frame's regions are still followed.
    """

    whole_every: int = 3
    sweep_frames: int = 15
    every_frame: bool = False
    sweep_max_frames: int = 120

    @classmethod
    def from_settings(cls, settings: Settings) -> ScheduleOptions:
        """The worker's schedule (``XNECT_PROPOSAL_WHOLE_EVERY``, ``_SWEEP_FRAMES``,
        ``_SWEEP_MAX_FRAMES``)."""
        return cls(settings.proposal_whole_every, settings.proposal_sweep_frames,
                   sweep_max_frames=settings.proposal_sweep_max_frames)  # fmt: skip

    def __post_init__(self) -> None:
        if self.whole_every < 1:
            raise ValueError(f"whole_every: expected ≥ 1, got {self.whole_every}")
        if self.sweep_frames < 0:
            raise ValueError(f"sweep_frames: expected ≥ 0, got {self.sweep_frames}")
        if self.sweep_max_frames < 0:
            raise ValueError(f"sweep_max_frames: expected ≥ 0, got {self.sweep_max_frames}")


class PersonStream:
    """Per-stream Stage I/II state: where the stream's people are (their regions for the next
    frame) and when the proposal stage runs, by the rule of ``ScheduleOptions``.

    Use: ``stream.estimate(estimator, frame)`` for one frame at a time, or, to batch the
    frames of several streams, ``priors, plan = stream.next()`` → ``estimate([frame],
    priors=[priors], plans=[plan])`` → ``stream.update(poses)``. ``follow=False`` (per-frame
    use: photos, ``--no-track``) runs every proposal pass on every frame and forgets the
    regions.
    """

    def __init__(self, options: ScheduleOptions = ScheduleOptions(), follow: bool = True) -> None:
        self.options = options
        self.follow = follow
        self.reset()

    def reset(self) -> None:
        self.frame = 0
        self.lost = False
        self.lost_at: tuple[tuple[float, float, float], ...] = ()
        self.regions: np.ndarray | None = None
        self.backoff = 1  # the sweep runs on every backoff-th frame
        self._sweep_step = 1  # sweep steps so far, the first frame's full pass counted as one
        self._found_in_sweep = False

    def next(self) -> tuple[np.ndarray | None, ProposalPlan]:
        """This frame's prior regions ((Q, 4) or None) and proposal plan."""
        o, i = self.options, self.frame
        self.frame += 1
        if not self.follow or i == 0 or o.every_frame:
            return (self.regions if self.follow else None), FULL
        search = self.regions is None or len(self.regions) == 0 or self.lost
        whole = search or i % o.whole_every == 0
        sweep = o.sweep_frames > 0 and i % self.backoff == 0
        plan = ProposalPlan(
            whole=whole, glance=whole and not search, sweep=self._sweep_step,
            sweep_frames=o.sweep_frames if sweep else 0, focus=self.lost_at,
        )  # fmt: skip
        if sweep:
            self._sweep_step += 1
            if self._sweep_step % o.sweep_frames == 0:  # a sweep's worth of steps
                if not self._found_in_sweep and self.sweep_period * 2 <= o.sweep_max_frames:
                    self.backoff *= 2  # nobody new: sweep half as often
                self._found_in_sweep = False
        return self.regions, plan

    def estimate(
        self, estimator: PoseEstimator, frame: np.ndarray, timings: StageTimings | None = None
    ) -> FramePoses:
        """Stage I/II of the stream's next frame (H, W, 3) BGR: its priors and plan, then
        ``update``."""
        prior, plan = self.next()
        (poses,) = estimator.estimate([frame], timings, [prior], [plan])
        self.update(poses)
        return poses

    @property
    def sweep_period(self) -> int:
        """Frames over which the sweep now runs ``sweep_frames`` steps (0: no sweep)."""
        return self.options.sweep_frames * self.backoff

    def update(self, poses: FramePoses) -> None:
        """Record this frame's people: their next-frame regions, and which of the people
        followed into the frame are gone (someone lost: look again, there, next frame)."""
        prior = self.regions
        self.regions = poses.regions if self.follow else None
        if self.frame > 1 and len(lost_regions(poses.regions, prior)) > 0:
            # someone new (not where anyone was): sweeping pays here
            self._found_in_sweep = True
            self.backoff = 1
        gone = lost_regions(prior, poses.regions)
        self.lost = len(gone) > 0 or (prior is not None and len(poses) < len(prior))
        self.lost_at = tuple((float(r[0]), float(r[1]), float(r[2])) for r in gone)


def lost_regions(
    prior: np.ndarray | None, kept: np.ndarray | None, near: float = 0.5
) -> np.ndarray:
    """Rows of prior (Q, 4) regions with no kept region (K, 4) whose centre lies within
    ``near`` × the prior side of theirs: the people followed into a frame and not found."""
    if prior is None or len(prior) == 0:
        return np.zeros((0, 4))
    if kept is None or len(kept) == 0:
        return np.asarray(prior)
    d = np.linalg.norm(prior[:, None, :2] - kept[None, :, :2], axis=-1)
    return np.asarray(prior[~(d < near * prior[:, 2:3]).any(axis=1)])
