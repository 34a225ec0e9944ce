"""The seam between a live session and Stage III.

`make_tracker` gives each session its own tracker: the Stage III `Tracker` from
`xnect.tracking` when that package is installed and tracking is asked for, otherwise a
per-frame stand-in (root-relative 3D, no ids). Both turn one frame's `FramePoses` into wire
people and keep what a clip needs to write BVH.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from xnect.pipeline.schedule import PersonStream, ScheduleOptions
from xnect.pipeline.types import FramePoses
from xnect.wire import (
    CameraIn,
    CameraPublic,
    FloorResult,
    GroundPlane,
    PersonResult,
    SessionOptions,
    people_from_poses,
)


@dataclass(frozen=True)
class CameraSpec:
    """Resolved pinhole camera: image size and intrinsics in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    source: str

    @property
    def fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    def to_public(self) -> CameraPublic:
        return CameraPublic(
            width=self.width,
            height=self.height,
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            fov_deg=round(self.fov_deg, 4),
            source=self.source,  # type: ignore[arg-type]
        )


def resolve_camera(camera: CameraIn, default_fov_deg: float) -> CameraSpec:
    """Intrinsics as given, or from the horizontal field of view (square pixels, centred:
    ``tracking.camera.Camera.from_fov``, the one place that turns a view into a focal)."""
    from xnect.tracking.camera import Camera

    w, h = camera.width, camera.height
    if camera.intrinsics is not None:
        k = camera.intrinsics
        return CameraSpec(w, h, k.fx, k.fy, k.cx, k.cy, "intrinsics")
    fov = camera.fov_deg if camera.fov_deg is not None else default_fov_deg
    c = Camera.from_fov(w, h, fov)
    source = "fov" if camera.fov_deg is not None else "default_fov"
    return CameraSpec(w, h, c.fx, c.fy, c.cx, c.cy, source)


class SessionTracker(Protocol):
    """Per-session Stage III state. `update` runs on the inference thread only."""

    kind: str

    def update(
        self, frame_bgr: np.ndarray, poses: FramePoses, timestamp_us: int
    ) -> tuple[list[PersonResult], list[Any]]:
        """Wire people of this frame, and the tracker's own per-person objects (for BVH)."""
        ...

    def floor(self) -> FloorResult | None:
        """The floor as known after the last update (None without Stage III)."""
        ...

    def reset(self) -> None: ...


class PerFrameTracker:
    """Stand-in without Stage III: per-frame poses, root-relative 3D, no ids."""

    kind = "per-frame"

    def __init__(self, max_people: int | None = None) -> None:
        self.max_people = max_people

    def update(
        self, frame_bgr: np.ndarray, poses: FramePoses, timestamp_us: int
    ) -> tuple[list[PersonResult], list[Any]]:
        people = people_from_poses(poses)
        if self.max_people is not None:
            people = sorted(people, key=lambda p: -p.score)[: self.max_people]
        return people, []

    def floor(self) -> FloorResult | None:
        return None

    def reset(self) -> None:
        return None


class Stage3Tracker:
    """`xnect.tracking.tracker.Tracker` behind the session seam."""

    kind = "stage3"

    def __init__(
        self,
        camera: CameraSpec,
        ground: GroundPlane | None,
        options: SessionOptions,
        known_floor: Any = None,
        foot_lock: str = "auto",
        record: bool = False,
    ):
        """known_floor: a ``tracking.floor.Floor`` known before the first frame (a clip's
        first pass); foot_lock: the mode when the session's options leave it
        (``contacts.py``); record: keep every frame's people (as fitted and after the foot
        lock) and floor, for ``refined`` (a clip's: its Stage III inputs then go unfiltered,
        the refinement's zero-phase smoothing taking the 1€ filters' place without their
        lag)."""
        from xnect.tracking.camera import Camera
        from xnect.tracking.camera import GroundPlane as Ground
        from xnect.tracking.contacts import FootLock, FootLockOptions
        from xnect.tracking.tracker import Tracker, TrackerOptions
        from xnect.tracking.wire import floor_to_wire, people_to_wire

        self._to_wire = people_to_wire
        self._floor_to_wire = floor_to_wire
        floor = (
            None
            if ground is None
            else Ground(ground.camera_height_m, math.radians(ground.pitch_deg),
                        math.radians(ground.roll_deg))
        )  # fmt: skip
        cam = Camera(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height, floor)
        base = TrackerOptions()
        if record:  # a clip: refined with no lag at its end, so its inputs are not 1€-filtered
            base = dataclasses.replace(base, filter_2d=UNFILTERED, filter_3d=UNFILTERED)
        self._tracker = Tracker(cam, tracker_options(base, options), known_floor)
        mode = options.foot_lock or foot_lock
        self._feet = FootLock(FootLockOptions(mode=mode))  # type: ignore[arg-type]
        self.max_people = options.max_people
        self.mode = mode
        self._record: tuple[list[Any], list[Any], list[Any]] | None = (
            ([], [], []) if record else None
        )

    def update(
        self, frame_bgr: np.ndarray, poses: FramePoses, timestamp_us: int
    ) -> tuple[list[PersonResult], list[Any]]:
        fitted = list(self._tracker.update(frame_bgr, poses, timestamp_us))
        floor = self._tracker.floor
        tracked = self._feet.apply(fitted, timestamp_us, floor.plane, floor.source != "default")
        people = self._to_wire(tracked)
        if self.max_people is not None and len(people) > self.max_people:
            keep = sorted(range(len(people)), key=lambda i: -people[i].score)[: self.max_people]
            keep.sort()
            people = [people[i] for i in keep]
            tracked = [tracked[i] for i in keep]
            fitted = [fitted[i] for i in keep]
        if self._record is not None:
            for kept, value in zip(self._record, (fitted, tracked, floor.plane), strict=True):
                kept.append(value)
        return people, tracked

    def refined(self, fps: float) -> list[list[Any]]:
        """Every recorded frame's people refined with the whole clip in view
        (``tracking.refine``; as recorded when the foot lock is off)."""
        if self._record is None:
            raise RuntimeError("Stage3Tracker.refined: made without record=True")
        fitted, locked, planes = self._record
        if self.mode == "off":
            return [list(f) for f in locked]
        from xnect.tracking.refine import refine_clip

        return refine_clip(fitted, locked, fps, planes)

    def wire(self, people: list[Any]) -> list[PersonResult]:
        """Tracked people (``TrackedPerson``) as the wire gives them."""
        return self._to_wire(people)

    def floor(self) -> FloorResult | None:
        return self._floor_to_wire(self._tracker.floor)

    def reset(self) -> None:
        self._tracker.reset()
        self._feet.reset()

    @property
    def floor_state(self) -> Any:
        """The tracker's ``tracking.floor.Floor`` (the plane, its confidence and source)."""
        return self._tracker.floor

    @property
    def estimated_floor(self) -> Any:
        """The floor found from the feet (``Tracker.estimated_floor``), or None: what a
        clip's first pass hands its second."""
        return self._tracker.estimated_floor


def _unfiltered() -> Any:
    """1€ settings that pass their input through (a cutoff far above any frame rate)."""
    from xnect.tracking.one_euro import OneEuroParams

    return OneEuroParams(min_cutoff=1e4, beta=0.0, d_cutoff=1.0)


UNFILTERED = _unfiltered()


def tracker_options(base: Any, options: SessionOptions) -> Any:
    """The session's 1€ settings applied to Stage III's 3D filter (other fields as `base`)."""
    changes = {
        k: v
        for k, v in (("min_cutoff", options.filter_min_cutoff), ("beta", options.filter_beta))
        if v is not None
    }
    if not changes:
        return base
    return dataclasses.replace(base, filter_3d=dataclasses.replace(base.filter_3d, **changes))


def person_stream(defaults: ScheduleOptions, options: SessionOptions) -> PersonStream:
    """The Stage I/II stream state of one session or clip: the worker's proposal schedule
    with the session's overrides; a session without Stage III runs every proposal pass on
    every frame (per-frame use)."""
    if not options.tracking:
        return PersonStream(ScheduleOptions(every_frame=True))
    whole, sweep = options.proposal_whole_every, options.proposal_sweep_frames
    return PersonStream(
        dataclasses.replace(
            defaults,
            whole_every=defaults.whole_every if whole is None else whole,
            sweep_frames=defaults.sweep_frames if sweep is None else sweep,
        )
    )


def make_tracker(
    camera: CameraSpec,
    ground: GroundPlane | None,
    options: SessionOptions,
    floor: Any = None,
    foot_lock: str = "auto",
    record: bool = False,
) -> SessionTracker:
    """One new tracker for one session or clip (floor: a floor known beforehand, a clip's
    first pass; foot_lock: the worker's default mode; record: a clip's, whose people are
    refined at its end, ``Stage3Tracker.refined``)."""
    if options.tracking:
        return Stage3Tracker(camera, ground, options, floor, foot_lock, record)
    return PerFrameTracker(options.max_people)
