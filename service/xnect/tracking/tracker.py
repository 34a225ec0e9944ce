"""Stage III: one ``Tracker`` per video stream turns per-frame poses into tracked motion.

Per frame: identity matching (appearance + 2D/3D pose, Hungarian, thresholds, re-id of lost
tracks) → 1€ filtering of each track's 2D and 3D input → bone lengths averaged over a track's
first frames → one batched skeleton fit for all people (new tracks: the paper's two-step
initialisation) → placement (``_place``): the floor, given or found from the people's feet
(``floor.py``), sets each person's distance through its planted foot, fused with the
reprojection fit's distance by their uncertainties; the root is filtered on the floor in the
world frame (``roots.py``) → ``TrackedPerson`` per active, visible track, in the camera and
the world frame.

Every track's state is one row of a table of arrays (``_Tracks``): each step works on the rows
of the tracks it concerns, with no Python loop over people (only the output objects are built
one by one).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from xnect.pipeline.types import FramePoses, StageTimings
from xnect.skeleton import NUM_JOINTS, PARENTS
from xnect.tracking import kernels
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.fitting import (
    JOINT_WEIGHTS_2D,
    FitProblem,
    FitWeights,
    fit_tracks,
    initialise,
    posed_tracks,
)
from xnect.tracking.floor import (
    FOOT_HEIGHTS,
    FOOT_JOINTS,
    Floor,
    FloorEstimator,
    FloorOptions,
    fit_floor,
    planted_feet,
)
from xnect.tracking.identity import (
    MatchWeights,
    appearance_distance,
    appearance_histograms,
    assign,
    covered_share,
    pose_distances,
    torso_boxes,
)
from xnect.tracking.kinematics import (
    NUM_DOFS,
    bone_offsets,
    clip_to_limits,
    forward_kinematics,
    rest_lengths,
)
from xnect.tracking.one_euro import OneEuroBank, OneEuroParams
from xnect.tracking.roots import RootFilterOptions

TENTATIVE, ACTIVE, LOST = kernels.TENTATIVE, kernels.ACTIVE, kernels.LOST  # track states
_PARENT_ARR = np.array(PARENTS)
_REST_LENGTHS = rest_lengths()
_REST_UNIT = bone_offsets(np.ones((1, NUM_JOINTS)))[0]  # (J, 3) the rest bones' directions
_FIT_FIELDS = ("bone_sum", "bone_count", "finite_3d", "in_3d", "in_2d", "conf", "scale", "theta",
               "theta_prev", "has_prev")  # fmt: skip
_POSE_FIELDS = ("bone_sum", "bone_count", "scale", "theta")
_ROOT_TRACKED = 2  # root_state: 2 tracked, 1 uncertain (kernels.floor_frames)


@dataclass(frozen=True)
class TrackerOptions:
    """Stage III settings.

    weights: fitting energy weights (the paper's). match: matching of detections to tracks
    seen in the previous frame. Re-identification of lost tracks: cost = appearance +
    reid_pose_3d × 3D + reid_pose_2d × 2D distance ≤ reid_max_cost, with the appearance
    (Bhattacharyya distance) ≤ reid_max_appearance;
    reid_gate_2d / reid_gate_growth: a lost track is re-identified only within
    reid_gate_2d + reid_gate_growth × seconds-lost person-box heights of where it would be
    had it kept its last 2D velocity. retention_s: how long a lost identity is kept.
    coast_s: a track unseen for at most this long is still matched by the full cost
    (detections flicker; vtest.avi's small far walkers drop out for a second or more: 1 s
    gave 34 ids, 1.5 s 30, with the same detectable switches, 1, and `xnect bench identity`'s
    labelled walkers, look-alikes side by side included, switch no more at 2 s than at 1 s:
    none). min_hits: frames before
    a new track gets an id and is reported (the tracker's first frame activates at once).
    appearance_refresh_s: appearance update period; appearance_frames: frames averaged into
    the appearance at arrival and after each refresh; appearance_max_covered: a frame whose
    torso box lies more than this share inside someone else's body is not averaged in (its
    colours are partly the other person's). bone_frames: frames over which bone
    lengths are averaged. fresh_frames: a track's first this many frames fit its pose afresh
    (the two-step initialisation on that frame's input) instead of warm-starting from the
    frame before (0: only the first): a person first seen partly outside the frame, or
    partly hidden, starts from a pose fitted to what was in sight, and with bones and size
    still being learnt a warm start stays near it (the labelled walkers entering at the
    frame's edge: Stage III's 2D joints 20–40 px off the model's for a hundred frames).
    young_refine: after the first frame, that fresh pose is then refined by the per-frame
    fit (``fit_iterations`` of LM on all terms, as for older tracks, from the fresh pose
    instead of the last one): the initialisation alone fits the local angles to the 3D
    prediction only, and joints shook about 8× as much as later (the labelled walkers'
    joints at ages 5–10 frames 42.7 → 11.4 mm per frame², median). fit_iterations: LM
    iterations per frame. recovery_rms /
    recovery_frames: a track whose fitted skeleton stays farther than recovery_rms metres
    (RMS over joints) from the 3D prediction for recovery_frames frames is re-initialised
    under a new id. (The paper thresholds the E3D/Elim gradients; at the optimum they balance
    the E2D gradient and grow with distance and noise — on vtest.avi they overlap those of a
    wrong match — while the E3D residual itself separates the two by a factor 2.5.)
    tracked_confidence / inferred_confidence: per-joint tracking state thresholds.
    filter_2d / filter_3d: 1€ parameters (2D in pixels, 3D in metres).
    appearance_smoothing: σ (bins) of the histogram smoothing (0: raw 30 × 30 histogram).
    floor: floor estimation (``floor.py``). roots: the floor-position filter (``roots.py``);
    root_height: 1€ parameters of the root's height above the floor (metres).
    place_on_floor: False reports the root as the reprojection fit places it (no distance from
    the feet, no root filter; the floor is still estimated and the world frame given).
    size_sigma: relative standard deviation of a person's true size against the fitted one
    (bone lengths from the 3D prediction), before any floor evidence; size_drift: its
    per-frame drift. foot_sigma_px / foot_sigma_rel: pixel noise of the planted foot (plus
    that share of the person's box height); contact_sigma: metres the planted foot's height
    varies (heel, toe, lift).
    off_floor_ratio / off_floor_frames: with the floor found, a body whose planted foot's ray
    meets the floor nearer than off_floor_ratio of its fitted distance is less than that
    share of a person's size standing there (vtest.avi's camera tripod 0.31–0.37, its people
    0.84–1.64): a track reported before is held back after off_floor_frames such frames in a row,
    one never reported from its first (until a frame fits the floor again). Only beside
    bodies that fit: a frame in which more than half of those measured are too small blames
    the floor (a wrong given plane), and counts for none of them."""

    weights: FitWeights = field(default_factory=FitWeights)
    match: MatchWeights = field(default_factory=MatchWeights)
    reid_max_appearance: float = 0.6
    reid_pose_3d: float = 1.0
    reid_pose_2d: float = 0.5
    reid_max_cost: float = 0.8
    reid_gate_2d: float = 0.5
    reid_gate_growth: float = 0.5
    retention_s: float = 3.0
    coast_s: float = 1.5
    min_hits: int = 2
    appearance_refresh_s: float = 30.0
    appearance_frames: int = 10
    appearance_max_covered: float = 0.3
    bone_frames: int = 10
    fresh_frames: int = 10
    young_refine: bool = True
    fit_iterations: int = 3
    recovery_rms: float = 0.35
    recovery_frames: int = 30
    tracked_confidence: float = 0.5
    inferred_confidence: float = 0.1
    min_person_score: float = 0.0
    filter_2d: OneEuroParams = field(
        default_factory=lambda: OneEuroParams(min_cutoff=1.0, beta=0.05, d_cutoff=1.0)
    )
    filter_3d: OneEuroParams = field(
        default_factory=lambda: OneEuroParams(min_cutoff=0.5, beta=1.0, d_cutoff=1.0)
    )
    appearance_smoothing: float = 1.0
    floor: FloorOptions = field(default_factory=FloorOptions)
    roots: RootFilterOptions = field(default_factory=RootFilterOptions)
    root_height: OneEuroParams = field(
        default_factory=lambda: OneEuroParams(min_cutoff=1.0, beta=0.5, d_cutoff=1.0)
    )
    place_on_floor: bool = True
    size_sigma: float = 0.1
    size_drift: float = 0.002
    foot_sigma_px: float = 2.0
    foot_sigma_rel: float = 0.03
    contact_sigma: float = 0.05
    off_floor_ratio: float = 0.5
    off_floor_frames: int = 10

    def __post_init__(self) -> None:
        for name in ("retention_s", "coast_s", "appearance_refresh_s", "reid_max_appearance",
                     "reid_max_cost", "reid_pose_2d", "reid_gate_2d", "reid_gate_growth",
                     "recovery_rms", "off_floor_ratio"):  # fmt: skip
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"TrackerOptions.{name}: expected a finite value >= 0, got {v}")
        for name in ("min_hits", "bone_frames", "fit_iterations", "recovery_frames",
                     "appearance_frames", "off_floor_frames"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TrackerOptions.{name}: expected an integer >= 1, got {v!r}")
        if not (isinstance(self.fresh_frames, int) and self.fresh_frames >= 0):
            raise ValueError(
                f"TrackerOptions.fresh_frames: expected an integer >= 0, got {self.fresh_frames!r}"
            )


@dataclass(frozen=True)
class TrackedPerson:
    """One tracked person in one frame (J joints, D DOFs).

    id: stable track id. joints_3d: (J, 3) metres, camera frame (x right, y down, z forward),
    absolute. joints_2d: (J, 2) pixels, projection of joints_3d. confidence: (J,) this frame's
    2D confidence. rotations: (J, 4) parent-relative unit quaternions x, y, z, w (the root's is
    relative to the camera). root_position: (3,) metres. dofs: (D,) θ (see
    ``kinematics.DOF_LAYOUT``). tracking_state: (J,) int 2 tracked, 1 inferred, 0 not tracked.
    score: person score in [0, 1]. scale: the size factor h applied to the bone lengths.
    bone_offsets: (J, 3) metres, the person's skeleton (rest directions × bone lengths × h).
    detection: index of the person in this frame's FramePoses that fed the track.
    joints_2d are the fitted skeleton's projection before the root filter (they lie on the
    image evidence); joints_3d and root_position are after it.
    world_joints: (J, 3) metres in the floor's world frame (``GroundPlane``: y up, floor at
    y = 0, z away from the camera, x to its left). world_root_position: (3,).
    world_root_rotation: (4,) quaternion x, y, z, w of the root in the world frame.
    root_state: 2 tracked, 1 uncertain (the filtered floor position's standard deviation
    exceeds ``RootFilterOptions.uncertain_m`` or the measurement was rejected). root_sd:
    that standard deviation, metres.
    contacts: (2,) probability that the left / right foot is planted; contact_state: (2,) int
    0 free, 1 swing, 2 planted (``contacts.FootLock``; zeros before it runs).
    """

    id: int
    joints_3d: np.ndarray
    joints_2d: np.ndarray
    confidence: np.ndarray
    rotations: np.ndarray
    root_position: np.ndarray
    dofs: np.ndarray
    tracking_state: np.ndarray
    score: float = 1.0
    scale: float = 1.0
    bone_offsets: np.ndarray = field(default_factory=lambda: np.zeros((NUM_JOINTS, 3)))
    detection: int = -1
    world_joints: np.ndarray = field(default_factory=lambda: np.zeros((NUM_JOINTS, 3)))
    world_root_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    world_root_rotation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    root_state: int = _ROOT_TRACKED
    root_sd: float = 0.0
    contacts: np.ndarray = field(default_factory=lambda: np.zeros(2))
    contact_state: np.ndarray = field(default_factory=lambda: np.zeros(2, np.int64))

    def __post_init__(self) -> None:
        got = (self.joints_3d.shape, self.joints_2d.shape, self.confidence.shape,
               self.rotations.shape, self.root_position.shape, self.dofs.shape,
               self.tracking_state.shape, self.bone_offsets.shape, self.world_joints.shape,
               self.world_root_position.shape, self.world_root_rotation.shape,
               self.contacts.shape, self.contact_state.shape)  # fmt: skip
        if got != tuple(_PERSON_SHAPES.values()):  # one comparison: the tracker makes many
            for (name, shape), g in zip(_PERSON_SHAPES.items(), got, strict=True):
                if g != shape:
                    raise ValueError(f"TrackedPerson.{name}: expected shape {shape}, got {g}")


_J = NUM_JOINTS
_PERSON_SHAPES = {
    "joints_3d": (_J, 3), "joints_2d": (_J, 2), "confidence": (_J,), "rotations": (_J, 4),
    "root_position": (3,), "dofs": (NUM_DOFS,), "tracking_state": (_J,),
    "bone_offsets": (_J, 3), "world_joints": (_J, 3), "world_root_position": (3,),
    "world_root_rotation": (4,), "contacts": (2,), "contact_state": (2,),
}  # fmt: skip


@dataclass(frozen=True)
class _Detections:
    """One frame's detections as Stage III uses them (N kept people, J joints): index (N,)
    into the frame's FramePoses; j2d (N, J, 2) px (0 where not finite) and conf (N, J) (0
    there); j3d (N, J, 3) root-relative m (0 where not finite), fin3 (N, J); boxes (N, 4);
    scores (N,); hists (N, 30, 30) torso appearance, has_hist (N,) whether it saw any
    pixel, covered (N,) the share of the torso box inside someone else's body box (the box of
    their confident joints); j2d_or_nan / j3d_or_nan: the filters' inputs (NaN where missing:
    held)."""

    index: np.ndarray
    j2d: np.ndarray
    conf: np.ndarray
    j3d: np.ndarray
    fin3: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    hists: np.ndarray
    j2d_or_nan: np.ndarray
    j3d_or_nan: np.ndarray
    has_hist: np.ndarray
    covered: np.ndarray

    @property
    def size(self) -> int:
        return int(self.index.shape[0])

    @classmethod
    def of(cls, frame_bgr: np.ndarray, poses: FramePoses, opt: TrackerOptions) -> _Detections:
        keep = np.flatnonzero(poses.scores >= opt.min_person_score)
        j2d, conf, j3d, fin3, boxes, j2d_or_nan, j3d_or_nan, bodies = kernels.detection_inputs(
            poses.joints_2d, poses.confidence, poses.joints_3d, poses.boxes, keep, 0.3
        )
        tb = torso_boxes(j2d, conf, boxes, frame_bgr.shape[1], frame_bgr.shape[0])
        hists = appearance_histograms(frame_bgr, tb, opt.appearance_smoothing)
        # The share of each torso inside someone else's body box (that of their joints with
        # confidence ≥ 0.3; none: empty).
        covered = covered_share(tb, bodies) if len(keep) > 1 else np.zeros(len(keep))
        return cls(
            index=keep,
            j2d=j2d,
            conf=conf,
            j3d=j3d,
            fin3=fin3,
            boxes=boxes,
            scores=poses.scores[keep].astype(np.float64),
            hists=hists,
            j2d_or_nan=j2d_or_nan,
            j3d_or_nan=j3d_or_nan,
            has_hist=hists.sum(axis=(1, 2)) > 0,
            covered=covered,
        )


# Per-track fields of ``_Tracks``: name → (shape of one row, dtype, value of a new row; None:
# the creation time). J joints, D DOFs.
_FIELDS: dict[str, tuple[tuple[int, ...], type, float | None]] = {
    "id": ((), np.int64, -1),  # -1 until the track is confirmed
    "state": ((), np.int8, TENTATIVE),
    "tentative_lost": ((), np.bool_, False),  # lost before it was confirmed
    "hits": ((), np.int64, 0),
    "frames": ((), np.int64, 0),  # frames since the start or the last re-initialisation
    "last_us": ((), np.int64, None),
    "appearance": ((30, 30), np.float32, 0.0),
    "appearance_us": ((), np.int64, None),
    "appearance_n": ((), np.int64, 0),  # frames averaged into the current appearance
    "bone_sum": ((NUM_JOINTS,), np.float64, 0.0),
    "bone_count": ((NUM_JOINTS,), np.float64, 0.0),
    "scale": ((), np.float64, 1.0),
    "theta": ((NUM_DOFS,), np.float64, 0.0),
    "has_theta": ((), np.bool_, False),
    "theta_prev": ((NUM_DOFS,), np.float64, 0.0),
    "has_prev": ((), np.bool_, False),
    "bad_frames": ((), np.int64, 0),
    "raw_2d": ((NUM_JOINTS, 2), np.float64, 0.0),
    "conf": ((NUM_JOINTS,), np.float64, 0.0),
    "raw_3d": ((NUM_JOINTS, 3), np.float64, 0.0),
    "finite_3d": ((NUM_JOINTS,), np.bool_, False),
    "box": ((4,), np.float64, 0.0),
    "score": ((), np.float64, 0.0),
    "detection": ((), np.int64, -1),
    "velocity": ((2,), np.float64, 0.0),  # px/s of the 2D centre
    "in_2d": ((NUM_JOINTS, 2), np.float64, 0.0),
    "in_3d": ((NUM_JOINTS, 3), np.float64, 0.0),
    # Placement: the floor-position filter, the reported size factor (log), their times.
    "root_x": ((4,), np.float64, 0.0),
    "has_root": ((), np.bool_, False),
    "root_cov": ((4, 4), np.float64, 0.0),
    "root_outliers": ((), np.int64, 0),
    "root_us": ((), np.int64, None),
    "log_size": ((), np.float64, 0.0),
    "has_size": ((), np.bool_, False),
    "size_var": ((), np.float64, 0.0),
    # Too small for the floor it stands on: frames in a row (``TrackerOptions.off_floor_*``).
    "off_floor": ((), np.int64, 0),
    "shown": ((), np.bool_, False),  # reported at least once
}


class _Tracks:
    """Every track's state as arrays, one row per track in the order the tracks began (the
    fields of ``_FIELDS``, and the 1€ banks of the 2D and 3D input and the root height): a
    frame's work indexes rows, with no Python loop over people."""

    def __init__(self, options: TrackerOptions) -> None:
        for name, (shape, dtype, _) in _FIELDS.items():
            setattr(self, name, np.zeros((0, *shape), dtype))
        self.f2d = OneEuroBank(options.filter_2d, (NUM_JOINTS, 2))
        self.f3d = OneEuroBank(options.filter_3d, (NUM_JOINTS, 3))
        self.f_height = OneEuroBank(options.root_height, (1,))

    def __len__(self) -> int:
        return len(self.state)

    def __getattr__(self, name: str) -> np.ndarray:  # the fields, for the type checker
        raise AttributeError(name)

    def add(self, n: int, t_us: int) -> np.ndarray:
        """Append n new tracks begun at t_us; returns their rows."""
        if n == 0:
            return np.zeros(0, np.int64)
        for name, (shape, dtype, value) in _FIELDS.items():
            new: np.ndarray = np.full((n, *shape), t_us if value is None else value, dtype)
            setattr(self, name, np.concatenate([getattr(self, name), new]))
        for bank in (self.f2d, self.f3d, self.f_height):
            bank.add(n)
        return np.arange(len(self) - n, len(self))

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the rows where mask (N,) is True."""
        if mask.all():
            return
        for name in _FIELDS:
            setattr(self, name, getattr(self, name)[mask])
        for bank in (self.f2d, self.f3d, self.f_height):
            bank.keep(mask)

    def restart_placement(self, rows: np.ndarray) -> None:
        self.has_root[rows] = False
        self.root_outliers[rows] = 0
        self.f_height.restart(rows)
        self.has_size[rows] = False


class Tracker:
    """Stage III for one stream. Not thread-safe; one instance per session/video."""

    def __init__(
        self, camera: Camera, options: TrackerOptions = TrackerOptions(), floor: Floor | None = None
    ) -> None:
        """floor: a floor known before the first frame (a clip's first pass found it over the
        whole clip): used from the first frame as it is, not refitted (``camera.ground``, a
        given plane, takes precedence)."""
        self.camera = camera
        self.options = options
        self.known_floor = None if camera.ground is not None else floor
        self.reset()

    timings: StageTimings | None = None
    """Set to a StageTimings to record per-update milliseconds of "stage3_identity"
    (appearance, matching, lifecycle, filtering), "stage3_fit" and "stage3_output"."""

    def reset(self) -> None:
        """Forget every track and the floor evidence; ids start again from 1."""
        self._floor = FloorEstimator(self.options.floor, self.camera.ground, self.known_floor)
        self._place_settings = _place_settings(self.options)
        self._tracks = _Tracks(self.options)
        self._next_id = 1
        self._frames = 0
        self._last_us: int | None = None

    @property
    def floor(self) -> Floor:
        """The floor as known after the last update (given, estimated, or the default)."""
        return self._floor.floor

    @property
    def estimated_floor(self) -> Floor | None:
        """The floor estimated from the feet well enough to place people by (``FloorOptions.
        found_confidence``), or None (the default, or given)."""
        floor = self._floor.floor
        return floor if floor.source == "estimated" and self._floor.found else None

    @property
    def floor_found_at(self) -> int | None:
        """Index of the update at which the estimated floor was first found (None: not yet,
        or given)."""
        return self._floor.found_at

    @property
    def num_tracks(self) -> int:
        """Tracks held (tentative, active and lost)."""
        return len(self._tracks)

    def _new_ids(self, n: int) -> np.ndarray:
        ids = self._next_id + np.arange(n)
        self._next_id += n
        return ids

    def update(
        self, frame_bgr: np.ndarray, poses: FramePoses, timestamp_us: int
    ) -> list[TrackedPerson]:
        """frame_bgr: (H, W, 3) uint8 BGR (for appearance); poses: this frame's detections;
        timestamp_us: capture time (µs, increasing). Returns the active tracks seen in this
        frame, ordered by id, less those too small for the floor they stand on
        (``TrackerOptions.off_floor_*``)."""
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
            raise ValueError(
                f"frame_bgr: expected a (H, W, 3) uint8 BGR image, got {frame_bgr.shape} "
                f"{frame_bgr.dtype}"
            )
        if self._last_us is not None and timestamp_us <= self._last_us:
            raise ValueError(
                f"timestamp_us: expected > the previous {self._last_us}, got {timestamp_us}"
            )
        t_us = int(timestamp_us)
        clock = time.perf_counter()
        det = _Detections.of(frame_bgr, poses, self.options)
        det_of, unmatched = self._match(det, t_us)
        det_of = self._lifecycle(det_of, unmatched, t_us)
        seen = np.flatnonzero(det_of >= 0)
        self._absorb(seen, det, det_of[seen], t_us)
        clock = self._lap("stage3_identity", clock)
        self._fit(seen)
        clock = self._lap("stage3_fit", clock)
        self._frames += 1
        self._last_us = t_us
        tk = self._tracks
        out = self._people(seen[(tk.state[seen] == ACTIVE) & (tk.id[seen] >= 0)], t_us)
        self._lap("stage3_output", clock)
        return sorted(out, key=lambda p: p.id)

    def _match(self, det: _Detections, t_us: int) -> tuple[np.ndarray, np.ndarray]:
        """Detections to tracks: stage 1, tracks seen within the coasting window by
        appearance + 2D + 3D pose; stage 2, re-identification of tracks lost for longer,
        mainly by appearance, within a growing 2D gate. Forgets identities lost beyond
        retention, then returns each track's detection index (N,) (-1: none) and the
        unmatched detection indices."""
        opt, tk = self.options, self._tracks
        keep, age, recent, gone = kernels.match_split(tk.state, tk.last_us, t_us,
                                                      opt.retention_s, opt.coast_s)  # fmt: skip
        tk.keep(keep)
        det_of = np.full(len(tk), -1, np.int64)
        unmatched = np.arange(det.size)
        if recent.size and det.size:
            m = opt.match
            cost = kernels.match_cost(
                det.hists, det.j2d, det.conf, det.j3d, recent, tk.appearance, tk.raw_2d,
                tk.velocity, age[recent], tk.conf, tk.box, tk.raw_3d, m.appearance, m.pose_2d,
                m.pose_3d, m.max_cost, m.gate_2d, 0.3, 1e6,
            )  # fmt: skip
            matches, unmatched, _ = assign(cost)
            rows = recent[matches[:, 1]]
            det_of[rows] = matches[:, 0]
            self._revive(rows[tk.state[rows] == LOST], reinit=False)
        if gone.size and unmatched.size:
            dt = age[gone]
            app = appearance_distance(det.hists[unmatched], tk.appearance[gone])
            d2, d3 = self._pose_distances(det, unmatched, gone, t_us)
            cost = app + opt.reid_pose_3d * d3 + opt.reid_pose_2d * d2
            gate = opt.reid_gate_2d + opt.reid_gate_growth * dt
            bad = (app > opt.reid_max_appearance) | (d2 > gate[None]) | (cost > opt.reid_max_cost)
            matches, um, _ = assign(np.where(bad, np.inf, cost))
            rows = gone[matches[:, 1]]
            det_of[rows] = unmatched[matches[:, 0]]
            self._revive(rows, reinit=True)
            unmatched = unmatched[um]
        return det_of, unmatched

    def _pose_distances(
        self, det: _Detections, rows: np.ndarray, tracks: np.ndarray, t_us: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """2D and 3D pose dissimilarities (len(rows), len(tracks)) of the detections at rows
        against the tracks at their rows (their last raw 2D moved at their 2D velocity to
        t_us; scale: their box heights)."""
        tk = self._tracks
        dt = (t_us - tk.last_us[tracks]) * 1e-6
        predicted = tk.raw_2d[tracks] + tk.velocity[tracks][:, None, :] * dt[:, None, None]
        box_h = np.maximum(tk.box[tracks, 3] - tk.box[tracks, 1], 1.0)
        return pose_distances(
            det.j2d[rows], det.conf[rows], predicted, tk.conf[tracks], box_h,
            det.j3d[rows], tk.raw_3d[tracks],
        )  # fmt: skip

    def _lifecycle(self, det_of: np.ndarray, unmatched: np.ndarray, t_us: int) -> np.ndarray:
        """Unseen tracks become lost (a tentative one only while it could still be
        confirmed); each unmatched detection starts a track. Returns each track's detection
        index (-1: unseen) after that."""
        opt, tk = self.options, self._tracks
        stay = kernels.lifecycle_marks(det_of, tk.state, tk.id, tk.tentative_lost, tk.last_us,
                                       t_us, opt.coast_s)  # fmt: skip
        tk.keep(stay)
        tk.add(len(unmatched), t_us)
        return np.concatenate([det_of[stay], unmatched])

    def _absorb(self, seen: np.ndarray, det: _Detections, rows: np.ndarray, t_us: int) -> None:
        """Each seen track (its rows, and its detection's rows) takes its detection: 2D
        velocity, raw inputs, appearance (the mean histogram of its first appearance_frames
        frames with an uncovered torso, again after each appearance_refresh_s: one small
        torso's histogram is noisy), bone lengths over its first bone_frames frames,
        activation and id (``kernels.absorb``, compiled, up to activation); then the 1€
        filters of its 2D and 3D input."""
        opt, tk = self.options, self._tracks
        if not len(seen):
            return
        kernels.absorb(
            seen, rows, t_us, tk.last_us, tk.hits, tk.frames, tk.velocity, tk.raw_2d, tk.conf,
            tk.raw_3d, tk.finite_3d, tk.box, tk.score, tk.detection, tk.appearance,
            tk.appearance_us, tk.appearance_n, tk.bone_sum, tk.bone_count, det.index, det.j2d,
            det.conf, det.j3d, det.fin3, det.boxes, det.scores, det.hists, det.has_hist,
            det.covered, _PARENT_ARR, opt.appearance_refresh_s, opt.appearance_max_covered,
            opt.appearance_frames, opt.bone_frames,
        )  # fmt: skip
        # Activation (the tracker's first frame activates at once) and ids, in track order.
        self._next_id = kernels.activate(seen, tk.hits, tk.state, tk.id, opt.min_hits,
                                         self._frames == 0, self._next_id)  # fmt: skip
        t_s = t_us * 1e-6
        tk.in_2d[seen] = tk.f2d.step(seen, det.j2d_or_nan[rows], t_s)
        tk.in_3d[seen] = tk.f3d.step(seen, det.j3d_or_nan[rows], t_s)

    def _lap(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings.add(stage, (now - since) * 1e3)
        return now

    def _revive(self, rows: np.ndarray, reinit: bool) -> None:
        """Lost tracks matched again: tentative ones resume, active ones come back; after a
        long absence the pose is re-initialised (identity, bones and scale kept)."""
        tk = self._tracks
        if not len(rows):
            return
        tk.state[rows] = np.where(tk.id[rows] < 0, TENTATIVE, ACTIVE)
        tk.tentative_lost[rows] = False
        if reinit:
            tk.has_theta[rows] = False
            tk.has_prev[rows] = False
            tk.f2d.restart(rows)
            tk.f3d.restart(rows)
            tk.restart_placement(rows)

    def _problem(self, rows: np.ndarray) -> FitProblem:
        """The initialisation's problem for the tracks at rows (as ``FitProblem.new`` builds
        it from their learnt bones and filtered input, in one compiled pass; no temporal
        terms)."""
        tk = self._tracks
        offsets, t3, w3, t2, w2 = kernels.track_problem(
            rows, tk.bone_sum, tk.bone_count, _REST_LENGTHS, _REST_UNIT, tk.finite_3d, tk.in_3d,
            tk.in_2d, tk.conf, JOINT_WEIGHTS_2D,
        )  # fmt: skip
        p = len(rows)
        none, no = np.zeros((p, NUM_DOFS)), np.zeros(p, bool)
        return FitProblem(offsets, tk.scale[rows], t3, w3, t2, w2, none, none, no, no)

    def _fit(self, seen: np.ndarray) -> None:
        """One batched skeleton fit of the seen tracks that have a pose; the two-step
        initialisation of those that have none or are young (``fresh_frames``), the young
        ones' then refined by the same per-frame fit (``young_refine``); tracks whose fit
        stays far from the 3D prediction (``recovery_rms`` for ``recovery_frames``) start
        again under a new id."""
        opt, tk = self.options, self._tracks
        fresh = ~tk.has_theta[seen] | (tk.frames[seen] <= opt.fresh_frames)
        new, old = seen[fresh], seen[~fresh]
        fields = {k: getattr(tk, k) for k in _FIT_FIELDS}
        if len(new):
            start = clip_to_limits(initialise(self._problem(new), self.camera, opt.weights).theta)
            refine = tk.has_theta[new] & opt.young_refine
            young = new[refine]
            if len(young):  # LM from the fresh start (on the 2D as well), not from last frame
                start[refine], _ = fit_tracks(young, fields, _REST_LENGTHS, _REST_UNIT,
                                              self.camera, opt.weights, opt.fit_iterations,
                                              start=start[refine])  # fmt: skip
            tk.theta[new], tk.has_theta[new] = start, True
            tk.has_prev[new], tk.bad_frames[new] = False, 0
        if not len(old):
            return
        # Warm start: last frame's pose, re-placed in closed form on this frame's 2D (the root
        # moves most between frames; LM then refines everything). One compiled call.
        theta, rms_3d = fit_tracks(old, fields, _REST_LENGTHS, _REST_UNIT, self.camera,
                                   opt.weights, opt.fit_iterations)  # fmt: skip
        tk.theta_prev[old], tk.has_prev[old] = tk.theta[old], True
        tk.theta[old] = theta
        tk.bad_frames[old] = np.where(rms_3d > opt.recovery_rms, tk.bad_frames[old] + 1, 0)
        failed = old[tk.bad_frames[old] >= opt.recovery_frames]
        if len(failed):
            # Tracking failed (wrong match or local minimum): a new track from here.
            active = failed[tk.state[failed] == ACTIVE]
            tk.id[failed] = -1
            tk.id[active] = self._new_ids(len(active))
            tk.has_theta[failed] = tk.has_prev[failed] = False
            tk.bone_sum[failed] = tk.bone_count[failed] = 0.0
            tk.frames[failed] = tk.bad_frames[failed] = 0
            tk.scale[failed] = 1.0
            tk.restart_placement(failed)
            res = initialise(self._problem(failed), self.camera, opt.weights)
            tk.theta[failed], tk.has_theta[failed] = clip_to_limits(res.theta), True

    def _people(self, rows: np.ndarray, t_us: int) -> list[TrackedPerson]:
        """TrackedPerson of each given (fitted, id'd) track: one batched FK, then placement."""
        if not len(rows):
            return []
        opt, tk = self.options, self._tracks
        fields = {k: getattr(tk, k) for k in _POSE_FIELDS}
        offsets, positions, quats, px = posed_tracks(rows, fields, _REST_LENGTHS, _REST_UNIT,
                                                     self.camera)  # fmt: skip
        theta, scale = tk.theta[rows], tk.scale[rows]
        conf = tk.conf[rows]
        placed = self._place(rows, positions, quats[:, 0], conf, t_us)
        state = kernels.joint_states(conf, tk.finite_3d[rows], opt.tracked_confidence,
                                     opt.inferred_confidence)  # fmt: skip
        dofs = theta.copy()
        dofs[:, 0:3] = placed.camera[:, 0]
        return [
            TrackedPerson(
                id=int(tk.id[r]),
                joints_3d=placed.camera[i],
                joints_2d=px[i],
                confidence=conf[i],
                rotations=quats[i],
                root_position=placed.camera[i, 0].copy(),
                dofs=dofs[i],
                tracking_state=state[i],
                score=float(tk.score[r]),
                scale=float(scale[i] * placed.size[i]),
                bone_offsets=offsets[i] * scale[i] * placed.size[i],
                detection=int(tk.detection[r]),
                world_joints=placed.world[i],
                world_root_position=placed.world[i, 0].copy(),
                world_root_rotation=placed.world_rotation[i],
                root_state=int(placed.root_state[i]),
                root_sd=float(placed.root_sd[i]),
            )
            for i, r in enumerate(rows)
            if not placed.hidden[i]
        ]

    def _place(
        self,
        rows: np.ndarray,
        positions: np.ndarray,
        root_rotations: np.ndarray,
        conf: np.ndarray,
        t_us: int,
    ) -> _Placed:
        """Place the fitted people (the tracks at rows; positions (P, J, 3), camera frame,
        from the reprojection fit, with their roots' rotations (P, 4) quaternions x, y, z, w;
        conf (P, J) their joints' confidence this frame) on the
        floor: feed the floor estimate with their planted feet
        (``FloorEstimator.add_people``), then in one compiled step (``kernels.place_frame``)
        take each person's distance from its planted foot where the floor is known, filter
        the root on the floor, express everything in both frames, and hold back what is too
        small for the floor."""
        opt, tk = self.options, self._tracks
        # Floor evidence: the fit's own planted feet of people whose ankles are seen.
        before = self._floor.floor.plane
        feet = self._floor.add_people(positions, conf, tk.id[rows], opt.tracked_confidence)
        plane = self._floor.floor.plane
        if plane is not before:  # refitted this frame: the planted feet over the new plane
            feet, _ = planted_feet(positions, plane)
        # Distance from the feet (where the floor is found), the learnt size, and the root
        # filtered on the floor (``roots.py``; new or re-initialised tracks, and every track
        # without floor placement, start at their measurement), its height, both frames, and
        # whether it is too small for the floor: in place on the tracks.
        fh = tk.f_height
        world, camera, world_q, sd, state, size, hidden = kernels.place_frame(
            rows, positions, root_rotations, feet, FOOT_JOINTS, FOOT_HEIGHTS,
            opt.place_on_floor and self._floor.found, plane.up, plane.camera_height,
            plane.world_rotation, plane.world_quaternion, self.camera.fx, self.camera.fy, t_us,
            opt.place_on_floor, self._place_settings, tk.box, tk.has_size, tk.log_size,
            tk.size_var, tk.has_root, tk.root_x, tk.root_cov, tk.root_us, tk.root_outliers,
            tk.off_floor, tk.shown, fh.x, fh.dx, fh.t, fh.dt, fh.started,
        )  # fmt: skip
        return _Placed(plane, camera, world, world_q, size, state, sd, hidden)


def _place_settings(opt: TrackerOptions) -> np.ndarray:
    """The placement's settings in ``kernels.place_frame``'s order (16,)."""
    ro, h = opt.roots, opt.root_height
    return np.array([
        opt.size_sigma, opt.size_drift, opt.foot_sigma_px, opt.foot_sigma_rel,
        opt.contact_sigma, ro.accel_sigma, ro.gate, ro.max_outliers, ro.manoeuvre_s,
        ro.initial_speed_sigma, ro.uncertain_m,
        math.log(opt.off_floor_ratio) if opt.off_floor_ratio > 0 else -math.inf,
        opt.off_floor_frames, h.min_cutoff, h.beta, h.d_cutoff,
    ], np.float64)  # fmt: skip


@dataclass(frozen=True)
class _Placed:
    """Placement of P people: plane (the floor used); camera / world (P, J, 3) metres;
    world_rotation (P, 4) the roots' world rotations (quaternions x, y, z, w); size (P,)
    factor on the fitted size; root_state (P,) int; root_sd (P,) metres; hidden (P,) bool:
    too small for the floor to be reported."""

    plane: GroundPlane
    camera: np.ndarray
    world: np.ndarray
    world_rotation: np.ndarray
    size: np.ndarray
    root_state: np.ndarray
    root_sd: np.ndarray
    hidden: np.ndarray


def warm_up(frames: int = 3) -> None:
    """Track two made-up people for a few frames, so that the compiled kernels are loaded
    (numba's on-disk cache, for the array layouts real frames give: about 0.55 s on a process's
    first tracker update) before a real stream's first frame. The people: the rest skeleton
    4 m in front of a 640 × 480 camera, 1 m apart, moving a pixel a frame, for ``frames``
    frames after their young ones (``TrackerOptions.fresh_frames``: the warm-started fit
    runs only after those)."""
    width, height = 640, 480
    camera = Camera.from_fov(width, height)
    theta = np.zeros((2, NUM_DOFS))
    theta[:, 0], theta[:, 2] = [-0.5, 0.5], 4.0
    pos = forward_kinematics(theta, bone_offsets(np.tile(rest_lengths(), (2, 1)))).positions
    j2d = camera.project(pos)  # (2, J, 2)
    box = np.concatenate([j2d.min(axis=1) - 10, j2d.max(axis=1) + 10], axis=1)
    image = np.full((height, width, 3), 128, np.uint8)
    tracker = Tracker(camera)
    for i in range(tracker.options.fresh_frames + frames):
        poses = FramePoses(
            joints_2d=(j2d + i).astype(np.float32),
            confidence=np.ones((2, NUM_JOINTS), np.float32),
            joints_3d=(pos - pos[:, :1]).astype(np.float32),
            boxes=(box + i).astype(np.float32),
            scores=np.ones(2, np.float32),
            width=width,
            height=height,
        )
        tracker.update(image, poses, 1 + i * 33_333)
    # The floor's area check and fit, first run once a stream holds enough feet: 24 feet on a
    # 4 × 6 grid 1.5 m below a level camera.
    kernels.principal_extents(np.zeros(3), np.eye(3), 1)
    grid = np.stack(np.meshgrid(np.arange(4.0) - 1.5, [1.42], 3.0 + np.arange(6.0)), -1)
    floor = fit_floor(grid.reshape(-1, 3), np.full(24, 0.08), np.arange(24) % 3,
                      TrackerOptions().floor)  # fmt: skip
    planted_feet(np.ascontiguousarray(pos, np.float64), floor.plane)  # after a refit
