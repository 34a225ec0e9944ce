"""When the proposal stage runs: per-frame plans and the per-stream state that chooses them.

Kept apart from the models (no ONNX Runtime here) so the worker's session state can hold it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from xnect.pipeline import motion
from xnect.pipeline.types import FramePoses

if TYPE_CHECKING:
    from xnect.pipeline.movenet import MoveNetPeople
    from xnect.pipeline.types import PoseEstimator, StageTimings
    from xnect.settings import Settings


class Later:
    """A stream's looks that run apart from its frames (the sweep's tiles): the estimator
    starts one on a thread of its own and goes on with the frame; a later frame of the stream
    (``ProposalPlan.join``) waits for it, if it has not finished, and adds its people. Looks
    are taken in the order they started (a frame may start one before it takes another)."""

    def __init__(self) -> None:
        self._looks: deque[Future[MoveNetPeople]] = deque()

    def start(self, look: Future[MoveNetPeople]) -> None:
        self._looks.append(look)

    def take(self) -> MoveNetPeople | None:
        """The people of the oldest look not taken, once it has finished (its error, if it
        failed); None when there is none."""
        return self._looks.popleft().result() if self._looks else None


@dataclass(frozen=True)
class ProposalPlan:
    """Which proposal passes one frame runs.

    whole: the whole-frame pass; glance: run it at the smaller ``ProposalOptions.glance_side``
    (a look for people walking in, who are large when they enter); sweep: None runs every
    tile of ``tile_grid``, else this frame's index in a sweep over ``sweep_frames`` frames
    (0: no tiles), which runs at most one tile per frame: tile t with t ≡ sweep (mod P),
    P = max(sweep_frames, tile count); focus: regions (centre x, centre y, side px) where
    someone was just lost: every tile that overlaps one also runs (small people lost between
    sweeps are looked for where they were); moved: places (centre x, centre y, side px) where
    the frame changed outside the followed people: the one tile that best holds each runs.
    ``FULL`` runs everything (a photo, a stream's first frame)."""

    whole: bool
    glance: bool = False
    sweep: int | None = None
    sweep_frames: int = 0
    focus: tuple[tuple[float, float, float], ...] = ()
    moved: tuple[tuple[float, float, float], ...] = ()
    later: Later | None = field(default=None, compare=False, repr=False)
    join: bool = False

    def __post_init__(self) -> None:
        if self.sweep is not None and (self.sweep < 0 or self.sweep_frames < 0):
            raise ValueError(
                f"sweep, sweep_frames: expected ≥ 0, got {self.sweep}, {self.sweep_frames}"
            )

    @property
    def looks(self) -> bool:
        """Whether the plan runs any pass at all."""
        return (self.whole or self.sweep is None or self.sweep_frames > 0 or bool(self.focus)
                or bool(self.moved))  # fmt: skip

    def split(self) -> tuple[ProposalPlan, ProposalPlan | None]:
        """The passes the frame waits for, and those that run apart (the sweep's own tile,
        when the plan has ``later``; else None)."""
        if self.later is None or self.sweep is None or not self.sweep_frames:
            return self, None
        apart = ProposalPlan(whole=False, sweep=self.sweep, sweep_frames=self.sweep_frames)
        return replace(self, sweep_frames=0), apart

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

    - where a followed person vanished beside someone still followed (walked behind them),
      the tiles around where that person should be by now (their region moved on at the
      speed it had) run with every glance for ``search_frames`` frames (0: never), until
      someone new is found there: people passing behind others are found as they come out.
    - when the frame is given to ``PersonStream.next`` (and ``motion``), the stream looks
      where it moves outside the followed people (``motion``: a thumbnail of the frame
      against the previous one's): a sweep step runs the tile that best holds the largest
      such place instead of its own next tile (the sweep waits: that tile runs at the next
      step, and the step does not count for the back-off, as motion is a sign someone may
      be there; a place looked at rests ``MOTION_REST`` frames, or ``REST_STEPS`` sweep
      steps where those are longer). Places take at most ``STARVED_STEPS`` steps in a row;
      the next step runs the sweep's own tile beside the place's, so something that keeps
      moving where nobody is (a screen) cannot stop the sweep. Nobody walks in, or out
      from behind someone, without moving. While the followed people also stay put
      (``stayed``: each stands where one stood ``STILL_FRAMES`` frames before) and nothing
      moves, the glance and the sweep steps run only once every ``quiet_frames`` frames (0:
      always). While the camera moves (motion all over the frame), the frame says nothing
      and the schedule runs as without it.
    - ``apart``: the sweep's own tile runs apart from the frame (``Later``): the frame goes on
      with its landmarks, and the people the tile finds join the frame ``APART_FRAMES``
      later, which waits for the tile if it has not finished (so the result does not
      depend on the threads' timing); steps go on meanwhile. A tile took the
      whole frame's time on a CPU (one person: 13 ms a frame, 31 with a tile). The glance,
      the looks where someone was lost or where the frame moves, and a stream's first
      frame stay in their frame: people walking in are found there.

    every_frame: run every pass on every frame (per-frame use: ``--no-track``, sessions
    without Stage III); the previous frame's regions are still followed. motion: use the
    frames given (False: as without them).
    """

    whole_every: int = 3
    sweep_frames: int = 15
    every_frame: bool = False
    sweep_max_frames: int = 120
    search_frames: int = 15
    quiet_frames: int = 30
    motion: bool = True
    apart: bool = True

    @classmethod
    def from_settings(cls, settings: Settings) -> ScheduleOptions:
        """The worker's schedule (``XNECT_PROPOSAL_WHOLE_EVERY``, ``_SWEEP_FRAMES``,
        ``_SWEEP_MAX_FRAMES``, ``_SEARCH_FRAMES``, ``_QUIET_FRAMES``, ``_MOTION``,
        ``_APART``)."""
        return cls(settings.proposal_whole_every, settings.proposal_sweep_frames,
                   sweep_max_frames=settings.proposal_sweep_max_frames,
                   search_frames=settings.proposal_search_frames,
                   quiet_frames=settings.proposal_quiet_frames,
                   motion=settings.proposal_motion, apart=settings.proposal_apart)  # fmt: skip

    def __post_init__(self) -> None:
        if self.whole_every < 1:
            raise ValueError(f"whole_every: expected ≥ 1, got {self.whole_every}")
        if self.sweep_frames < 0:
            raise ValueError(f"sweep_frames: expected ≥ 0, got {self.sweep_frames}")
        if self.sweep_max_frames < 0:
            raise ValueError(f"sweep_max_frames: expected ≥ 0, got {self.sweep_max_frames}")
        if self.search_frames < 0:
            raise ValueError(f"search_frames: expected ≥ 0, got {self.search_frames}")
        if self.quiet_frames < 0:
            raise ValueError(f"quiet_frames: expected ≥ 0, got {self.quiet_frames}")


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
        # where people who vanished behind others should be: (cx, cy, side, rotation, vx, vy)
        # px and px per frame; frames each search still runs; the regions of frames before
        self.searches = np.zeros((0, 6))
        self.search_left = np.zeros(0, np.int64)
        self.history: list[np.ndarray] = []
        self._sweep_step = 1  # sweep steps so far, the first frame's full pass counted as one
        self._found_in_sweep = False
        self._thumb: np.ndarray | None = None  # the previous frame's (motion.thumbnail)
        self._looked = 0  # the last frame whose plan ran a glance or a sweep step
        # moving places that showed nobody: (cx, cy, side) px, and the frame they rest until
        self._resting = np.zeros((0, 4))
        self._places_in_row = 0  # sweep steps in a row that a moving place took
        # the sweep's looks apart from the frames (a new one: a look of the frames before is
        # not this stream's any more); each joins APART_FRAMES after its step, steps go on
        o = self.options
        self.later = Later() if self.follow and o.apart and not o.every_frame else None
        self._joins: deque[int] = deque()  # the frames the looks apart join, in order

    def next(self, frame: np.ndarray | None = None) -> tuple[np.ndarray | None, ProposalPlan]:
        """This frame's prior regions ((Q, 4) or None) and proposal plan. frame: the frame
        itself (H, W, 3) BGR uint8, for the motion rule of ``ScheduleOptions``; without it
        every glance and sweep step runs on its schedule."""
        o, i = self.options, self.frame
        self.frame += 1
        # the motion only changes frames on which a glance or a sweep step is due
        due = i % o.whole_every == 0 or (o.sweep_frames > 0 and i % self.backoff == 0)
        moved = self._moved(frame, due and i > 0)
        if not self.follow or i == 0 or o.every_frame:
            return (self.regions if self.follow else None), FULL
        search = self.regions is None or len(self.regions) == 0 or self.lost
        quiet = (moved is not None and len(moved) == 0 and not search
                 and len(self.searches) == 0 and i - self._looked < o.quiet_frames
                 and stayed(self.regions, self.history))  # fmt: skip
        whole = search or (i % o.whole_every == 0 and not quiet)
        join = bool(self._joins) and self._joins[0] <= i
        if join:
            self._joins.popleft()
        sweep = o.sweep_frames > 0 and i % self.backoff == 0 and not quiet
        # where something moves, the sweep's step looks there instead of at its own tile,
        # but never for more than STARVED_STEPS steps in a row: then both run
        place = self._place_to_look(moved, i) if sweep else ()
        own = sweep and (not place or self._places_in_row >= STARVED_STEPS)
        if sweep:
            self._places_in_row = 0 if own else self._places_in_row + 1
        if whole or sweep:
            self._looked = i
        plan = ProposalPlan(
            whole=whole, glance=whole and not search, sweep=self._sweep_step,
            sweep_frames=o.sweep_frames if own else 0,
            focus=self.lost_at + (self._search_places() if whole else ()), moved=place,
            later=self.later, join=join,
        )  # fmt: skip
        if own and self.later is not None:
            self._joins.append(i + APART_FRAMES)
        if own:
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
        prior, plan = self.next(frame)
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
        if self.follow and self.options.search_frames:
            self._update_searches(prior, poses.regions)
        if self.follow and prior is not None:
            self.history = [np.asarray(prior), *self.history][:HISTORY]

    def _moved(self, frame: np.ndarray | None, needed: bool = True) -> np.ndarray | None:
        """(K, 3) places where this frame moved outside the followed regions (largest
        first), the frame's thumbnail kept for the next; None where the frame is not used:
        without a frame or ``motion``, for per-frame use, where the camera moved
        (``motion.camera_moved``: the frame says nothing then), or where the plan has no use
        for it (not ``needed``: only the thumbnail is kept; 0.3-1.3 ms a frame saved)."""
        o = self.options
        if frame is None or not self.follow or o.every_frame or not o.motion:
            return None
        thumb = motion.thumbnail(frame)
        previous, self._thumb = self._thumb, thumb
        if not needed:
            return None
        if previous is None:
            return np.zeros((0, 3))
        size = (frame.shape[1], frame.shape[0])
        mask = motion.unexplained_motion(previous, thumb, self.regions, size)
        found = motion.blobs(mask)
        return (
            None
            if motion.camera_moved(mask, found)
            else motion.moving_places(found, mask.shape, size)
        )

    def _place_to_look(
        self, moved: np.ndarray | None, i: int
    ) -> tuple[tuple[float, float, float], ...]:
        """The largest moving place not resting (one a tile looked at in the last
        ``MOTION_REST`` frames, or ``REST_STEPS`` sweep steps where those are longer), which
        then rests; () for none."""
        if moved is None or len(moved) == 0:
            return ()
        self._resting = rest = self._resting[self._resting[:, 3] > i]
        d = np.linalg.norm(moved[:, None, :2] - rest[None, :, :2], axis=-1)  # (K, R)
        reach = 0.5 * np.maximum(np.maximum(moved[:, 2:3], rest[None, :, 2]), MOTION_REST_SIDE)
        awake = ~(d < reach).any(axis=1)
        if not awake.any():
            return ()
        place = moved[int(np.argmax(awake))]
        until = i + max(MOTION_REST, REST_STEPS * self.backoff)
        self._resting = np.concatenate([self._resting, [[*place, until]]])
        return ((float(place[0]), float(place[1]), float(place[2])),)

    def _search_places(self) -> tuple[tuple[float, float, float], ...]:
        return tuple((float(r[0]), float(r[1]), float(r[2])) for r in self.searches)

    def _update_searches(self, prior: np.ndarray | None, kept: np.ndarray | None) -> None:
        """Move the searches on by their velocity and age them; drop those that found
        someone (more people near them than in the previous frame) or ran out; add one where
        a person followed for the ``SEARCH_HISTORY`` frames before vanished beside someone
        still followed (one lost with nobody near is ``lost_regions``', whom the next frame's
        focus already looks for)."""
        left = self.search_left - 1
        keep = (left > 0) & ~more_people_near(self.searches, prior, kept)
        moved = self.searches[keep].copy()
        moved[:, :2] += moved[:, 4:6]
        vanished = vanished_regions(prior, kept)
        hidden = vanished[someone_near(vanished, kept)]
        # r is where the person was a frame before this one: the next plan wants two on
        fresh = [np.concatenate([r[:2] + 2 * v, r[2:], v])
                 for r in hidden if (v := walked(r, self.history)) is not None]  # fmt: skip
        self.searches = np.concatenate([np.reshape(fresh, (-1, 6)), moved])
        self.search_left = np.concatenate(
            [np.full(len(fresh), self.options.search_frames, np.int64), left[keep]]
        )


# sweep steps in a row a moving place may take before the sweep's own tile runs beside it
# (something that keeps moving where nobody is, a screen, would otherwise stop the sweep)
STARVED_STEPS = 3
# frames after its own a look apart joins the stream: a 256 px tile takes about two
# frames' landmarks of one person on a CPU (16-20 ms against 7-10 ms a frame)
APART_FRAMES = 2
MOTION_REST = 8  # frames a moving place that was looked at waits before another look
REST_STEPS = 2  # ... or this many sweep steps, if longer (once the sweep has backed off)
MOTION_REST_SIDE = 192.0  # px: a place within half of this of a resting one's centre rests too
SEARCH_HISTORY = 6  # frames a person must have been followed to be searched for
SEARCH_SKIP = 2  # latest frames left out of its velocity (a person being hidden drifts)
# The motion rule holds back the looks only while the followed people stay put: a region's
# centre within STILL_SHIFT × its side of one STILL_FRAMES frames before. Over 5 frames the
# still crowd scenes' regions move at most 0.03 of their side, the identity benchmark's
# walkers 0.09-0.15.
STILL_FRAMES, STILL_SHIFT = 5, 0.05
HISTORY = max(SEARCH_HISTORY, STILL_FRAMES)  # frames of regions a stream keeps


def stayed(regions: np.ndarray | None, history: Sequence[np.ndarray]) -> bool:
    """Whether each of regions (Q, 4) (the next frame's) has a region of ``STILL_FRAMES``
    frames before (history: the regions of the frames before, latest first) within
    ``STILL_SHIFT`` × its side: the followed people stand where they stood."""
    if regions is None or len(history) < STILL_FRAMES:
        return False
    return bool(someone_near(np.asarray(regions), history[STILL_FRAMES - 1], STILL_SHIFT).all())


def walked(
    region: np.ndarray, history: Sequence[np.ndarray], near: float = 0.5
) -> np.ndarray | None:
    """The velocity (vx, vy) px per frame of the person whose region (4,) this is, over the
    ``SEARCH_HISTORY`` frames before (history: their regions, latest first), following the
    nearest region back frame by frame (centres within ``near`` × its side), leaving out the
    ``SEARCH_SKIP`` latest (while being hidden, a region drifts towards what is still in
    sight); None when the person was not followed for that long."""
    if len(history) < SEARCH_HISTORY:
        return None
    centres = [np.asarray(region[:2], np.float64)]
    for regions in history[:SEARCH_HISTORY]:
        if len(regions) == 0:
            return None
        d = np.linalg.norm(regions[:, :2] - centres[-1], axis=1)
        k = int(np.argmin(d))
        if d[k] >= near * region[2]:
            return None
        centres.append(regions[k, :2])
    return np.asarray((centres[SEARCH_SKIP] - centres[-1]) / (SEARCH_HISTORY - SEARCH_SKIP))


def more_people_near(
    places: np.ndarray, prior: np.ndarray | None, kept: np.ndarray | None, near: float = 0.5
) -> np.ndarray:
    """(N,) bool: whether more of the kept regions (K, 4) than of the prior ones (Q, 4) have
    their centre within ``near`` × the place's side of each place's centre (N, ≥ 3): someone
    was found there (the person who was hidden, beside the one who hid them)."""

    def count(regions: np.ndarray | None) -> np.ndarray:
        if regions is None or len(regions) == 0 or len(places) == 0:
            return np.zeros(len(places), np.int64)
        d = np.linalg.norm(places[:, None, :2] - np.asarray(regions)[None, :, :2], axis=-1)
        return np.asarray((d < near * places[:, 2:3]).sum(axis=1))

    return np.asarray(count(kept) > count(prior))


def vanished_regions(
    prior: np.ndarray | None, kept: np.ndarray | None, near: float = 0.5
) -> np.ndarray:
    """Rows of prior (Q, 4) regions left without a kept region (K, 4) when each kept region
    stands for at most one prior one (nearest pairs first, centres within ``near`` × the
    prior side): the people followed into a frame and not found, also where someone else
    (the person they walked behind) is still close by, unlike ``lost_regions``."""
    if prior is None or len(prior) == 0:
        return np.zeros((0, 4))
    prior = np.asarray(prior, np.float64)
    if kept is None or len(kept) == 0:
        return prior
    d = np.linalg.norm(prior[:, None, :2] - np.asarray(kept)[None, :, :2], axis=-1)  # (Q, K)
    d = np.where(d < near * prior[:, 2:3], d, np.inf)
    paired, taken = np.zeros(len(prior), bool), np.zeros(d.shape[1], bool)
    for q, k in zip(*np.unravel_index(np.argsort(d, axis=None), d.shape), strict=True):
        if not np.isfinite(d[q, k]):
            break
        if not (paired[q] or taken[k]):
            paired[q] = taken[k] = True
    return prior[~paired]


def lost_regions(
    prior: np.ndarray | None, kept: np.ndarray | None, near: float = 0.5
) -> np.ndarray:
    """Rows of prior (Q, 4) regions with no kept region (K, 4) whose centre lies within
    ``near`` × the prior side of theirs: the people followed into a frame and not found."""
    if prior is None or len(prior) == 0:
        return np.zeros((0, 4))
    prior = np.asarray(prior)
    return prior[~someone_near(prior, kept, near)]


def someone_near(regions: np.ndarray, kept: np.ndarray | None, near: float = 0.5) -> np.ndarray:
    """(Q,) bool: whether some kept region (K, 4) has its centre within ``near`` × the side
    of each of regions (Q, 4) of theirs."""
    if kept is None or len(kept) == 0 or len(regions) == 0:
        return np.zeros(len(regions), bool)
    d = np.linalg.norm(regions[:, None, :2] - np.asarray(kept)[None, :, :2], axis=-1)
    return np.asarray((d < near * regions[:, 2:3]).any(axis=1))
