"""Stage III: one ``Tracker`` per video stream turns per-frame poses into tracked motion.

Per frame: identity matching (appearance + 2D/3D pose, Hungarian, thresholds, re-id of lost
tracks) → 1€ filtering of each track's 2D and 3D input → bone lengths averaged over a track's
first frames → one batched skeleton fit for all people (new tracks: the paper's two-step
initialisation) → placement (``_place``): the floor, given or found from the people's feet
(``floor.py``), sets each person's distance through its planted foot, fused with the
reprojection fit's distance by their uncertainties; the root is filtered on the floor in the
world frame (``roots.py``) → ``TrackedPerson`` per active, visible track, in the camera and
the world frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from xnect.pipeline.types import FramePoses, StageTimings
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS
from xnect.tracking import roots
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.fitting import FitProblem, FitWeights, fit, initialise, translation_from_2d
from xnect.tracking.floor import (
    FOOT_HEIGHTS,
    FOOT_JOINTS,
    Floor,
    FloorEstimator,
    FloorOptions,
    planted_feet,
)
from xnect.tracking.identity import (
    MatchWeights,
    appearance_distance,
    appearance_histograms,
    assign,
    combined_cost,
    covered_share,
    pose_distances,
    torso_boxes,
)
from xnect.tracking.kinematics import (
    NUM_DOFS,
    bone_offsets,
    canonical_quaternions,
    clip_to_limits,
    forward_kinematics,
    quaternion_product,
    rest_lengths,
)
from xnect.tracking.one_euro import OneEuroFilter, OneEuroParams, filter_many
from xnect.tracking.roots import RootFilterOptions

TENTATIVE, ACTIVE, LOST = "tentative", "active", "lost"
_PARENT_ARR = np.array(PARENTS)
_REST_LENGTHS = rest_lengths()
_ANKLES = np.array([JOINT_NAMES.index("left_ankle"), JOINT_NAMES.index("right_ankle")])
_ROOT_TRACKED, _ROOT_UNCERTAIN = 2, 1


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
    (detections flicker). min_hits: frames before
    a new track gets an id and is reported (the tracker's first frame activates at once).
    appearance_refresh_s: appearance update period; appearance_frames: frames averaged into
    the appearance at arrival and after each refresh; appearance_max_covered: a frame whose
    torso box lies more than this share inside someone else's body is not averaged in (its
    colours are partly the other person's). bone_frames: frames over which bone
    lengths are averaged. fit_iterations: LM iterations per frame. recovery_rms /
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
    varies (heel, toe, lift)."""

    weights: FitWeights = field(default_factory=FitWeights)
    match: MatchWeights = field(default_factory=MatchWeights)
    reid_max_appearance: float = 0.6
    reid_pose_3d: float = 1.0
    reid_pose_2d: float = 0.5
    reid_max_cost: float = 0.8
    reid_gate_2d: float = 0.5
    reid_gate_growth: float = 0.5
    retention_s: float = 3.0
    coast_s: float = 1.0
    min_hits: int = 2
    appearance_refresh_s: float = 30.0
    appearance_frames: int = 10
    appearance_max_covered: float = 0.3
    bone_frames: int = 10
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

    def __post_init__(self) -> None:
        for name in ("retention_s", "coast_s", "appearance_refresh_s", "reid_max_appearance",
                     "reid_max_cost", "reid_pose_2d", "reid_gate_2d", "reid_gate_growth",
                     "recovery_rms"):  # fmt: skip
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"TrackerOptions.{name}: expected a finite value >= 0, got {v}")
        for name in ("min_hits", "bone_frames", "fit_iterations", "recovery_frames",
                     "appearance_frames"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TrackerOptions.{name}: expected an integer >= 1, got {v!r}")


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

    def __post_init__(self) -> None:
        j = NUM_JOINTS
        expected = {
            "joints_3d": (j, 3),
            "joints_2d": (j, 2),
            "confidence": (j,),
            "rotations": (j, 4),
            "root_position": (3,),
            "dofs": (NUM_DOFS,),
            "tracking_state": (j,),
            "bone_offsets": (j, 3),
            "world_joints": (j, 3),
            "world_root_position": (3,),
            "world_root_rotation": (4,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"TrackedPerson.{name}: expected shape {shape}, got {got}")


class _Track:
    """Mutable per-identity state (internal)."""

    def __init__(self, options: TrackerOptions, t_us: int) -> None:
        self.id: int | None = None
        self.state = TENTATIVE
        self.hits = 0
        self.frames = 0
        self.last_us = t_us
        self.appearance = np.zeros((30, 30), np.float32)
        self.appearance_us = t_us
        self.appearance_n = 0  # frames averaged into the current appearance
        self.f2d = OneEuroFilter(options.filter_2d)
        self.f3d = OneEuroFilter(options.filter_3d)
        self.bone_sum = np.zeros(NUM_JOINTS)
        self.bone_count = np.zeros(NUM_JOINTS)
        self.scale = 1.0
        self.theta: np.ndarray | None = None
        self.theta_prev: np.ndarray | None = None
        self.bad_frames = 0
        self.raw_2d = np.zeros((NUM_JOINTS, 2))
        self.conf = np.zeros(NUM_JOINTS)
        self.raw_3d = np.zeros((NUM_JOINTS, 3))
        self.finite_3d = np.zeros(NUM_JOINTS, bool)
        self.box = np.zeros(4)
        self.score = 0.0
        self.detection = -1
        self.tentative_lost = False
        self.velocity = np.zeros(2)  # px/s of the 2D centre
        self.in_2d = np.zeros((NUM_JOINTS, 2))
        self.in_3d = np.zeros((NUM_JOINTS, 3))
        # Placement: the floor-position filter (None until started), the root-height filter,
        # the reported size factor (log), time of the last placement.
        self.root_x: np.ndarray | None = None
        self.root_cov = np.zeros((4, 4))
        self.root_outliers = 0
        self.root_us = t_us
        self.f_height = OneEuroFilter(options.root_height)
        self.log_size: float | None = None
        self.size_var = 0.0

    def restart_placement(self) -> None:
        self.root_x = None
        self.root_outliers = 0
        self.f_height.reset()
        self.log_size = None

    @property
    def lengths(self) -> np.ndarray:
        mean = self.bone_sum / np.maximum(self.bone_count, 1)
        return np.where(self.bone_count > 0, mean, _REST_LENGTHS)

    def predicted_2d(self, t_us: int) -> np.ndarray:
        """(J, 2) last raw 2D joints moved at the track's 2D velocity to time t_us."""
        return self.raw_2d + self.velocity * ((t_us - self.last_us) * 1e-6)

    @property
    def box_height(self) -> float:
        return float(max(self.box[3] - self.box[1], 1.0))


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
        keep = poses.scores >= opt.min_person_score
        raw2 = poses.joints_2d[keep].astype(np.float64)
        conf = np.clip(poses.confidence[keep].astype(np.float64), 0.0, 1.0)
        conf[np.isnan(conf)] = 0.0
        fin2 = np.all(np.isfinite(raw2), axis=-1)  # no finite 2D position: no 2D evidence
        conf = np.where(fin2, conf, 0.0)
        j2d = np.where(fin2[..., None], raw2, 0.0)
        raw3 = poses.joints_3d[keep].astype(np.float64)
        fin3 = np.all(np.isfinite(raw3), axis=-1)
        j3d = np.where(fin3[..., None], raw3, 0.0)
        boxes = np.nan_to_num(poses.boxes[keep].astype(np.float64))
        tb = torso_boxes(j2d, conf, boxes, frame_bgr.shape[1], frame_bgr.shape[0])
        hists = appearance_histograms(frame_bgr, tb, opt.appearance_smoothing)
        seen = (conf >= 0.3)[..., None]  # body boxes of the confident joints (none: empty)
        lo = np.where(seen, j2d, np.inf).min(axis=1)
        hi = np.where(seen, j2d, -np.inf).max(axis=1)
        bodies = np.where(np.isfinite(lo).all(axis=1)[:, None], np.hstack([lo, hi]), 0.0)
        return cls(
            index=np.flatnonzero(keep),
            j2d=j2d,
            conf=conf,
            j3d=j3d,
            fin3=fin3,
            boxes=boxes,
            scores=poses.scores[keep].astype(np.float64),
            hists=hists,
            j2d_or_nan=np.where(np.isfinite(raw2), raw2, np.nan),
            j3d_or_nan=np.where(fin3[..., None], raw3, np.nan),
            has_hist=hists.sum(axis=(1, 2)) > 0,
            covered=covered_share(tb, bodies),
        )


class Tracker:
    """Stage III for one stream. Not thread-safe; one instance per session/video."""

    def __init__(self, camera: Camera, options: TrackerOptions = TrackerOptions()) -> None:
        self.camera = camera
        self.options = options
        self.reset()

    timings: StageTimings | None = None
    """Set to a StageTimings to record per-update milliseconds of "stage3_identity"
    (appearance, matching, lifecycle, filtering), "stage3_fit" and "stage3_output"."""

    def reset(self) -> None:
        """Forget every track and the floor evidence; ids start again from 1."""
        self._floor = FloorEstimator(self.options.floor, self.camera.ground)
        self._tracks: list[_Track] = []
        self._next_id = 1
        self._frames = 0
        self._last_us: int | None = None

    @property
    def floor(self) -> Floor:
        """The floor as known after the last update (given, estimated, or the default)."""
        return self._floor.floor

    @property
    def floor_found_at(self) -> int | None:
        """Index of the update at which the estimated floor was first found (None: not yet,
        or given)."""
        return self._floor.found_at

    @property
    def num_tracks(self) -> int:
        """Tracks held (tentative, active and lost)."""
        return len(self._tracks)

    def _new_id(self) -> int:
        i = self._next_id
        self._next_id += 1
        return i

    def update(
        self, frame_bgr: np.ndarray, poses: FramePoses, timestamp_us: int
    ) -> list[TrackedPerson]:
        """frame_bgr: (H, W, 3) uint8 BGR (for appearance); poses: this frame's detections;
        timestamp_us: capture time (µs, increasing). Returns the active tracks seen in this
        frame, ordered by id."""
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
        det_for, unmatched = self._match(det, t_us)
        seen = self._lifecycle(det_for, unmatched, t_us)
        self._absorb(seen, det, det_for, t_us)
        clock = self._lap("stage3_identity", clock)
        self._fit(seen)
        clock = self._lap("stage3_fit", clock)
        self._frames += 1
        self._last_us = t_us
        out = self._people([tr for tr in seen if tr.state == ACTIVE and tr.id is not None], t_us)
        self._lap("stage3_output", clock)
        return sorted(out, key=lambda p: p.id)

    def _match(self, det: _Detections, t_us: int) -> tuple[dict[int, int], np.ndarray]:
        """Detections to tracks: stage 1, tracks seen within the coasting window by
        appearance + 2D + 3D pose; stage 2, re-identification of tracks lost for longer,
        mainly by appearance, within a growing 2D gate. Returns id(track) → detection index
        and the unmatched detection indices; forgets identities lost beyond retention."""
        opt = self.options
        self._tracks = [
            tr for tr in self._tracks
            if tr.state != LOST or (t_us - tr.last_us) * 1e-6 <= opt.retention_s
        ]  # fmt: skip
        recent = [
            tr for tr in self._tracks
            if tr.state != LOST or (t_us - tr.last_us) * 1e-6 <= opt.coast_s
        ]  # fmt: skip
        lost = [tr for tr in self._tracks if tr not in recent]
        det_for: dict[int, int] = {}
        unmatched = np.arange(det.size)
        if recent and det.size:
            d2, d3 = self._pose_distances(det, np.arange(det.size), recent, t_us)
            app = appearance_distance(det.hists, np.stack([tr.appearance for tr in recent]))
            matches, unmatched, _ = assign(combined_cost(app, d2, d3, opt.match))
            for d, k in matches:
                det_for[id(recent[k])] = int(d)
                if recent[k].state == LOST:
                    self._revive(recent[k], reinit=False)
        if lost and unmatched.size:
            dt = np.array([(t_us - tr.last_us) * 1e-6 for tr in lost])
            app = appearance_distance(det.hists[unmatched],
                                      np.stack([tr.appearance for tr in lost]))  # fmt: skip
            d2, d3 = self._pose_distances(det, unmatched, lost, t_us)
            cost = app + opt.reid_pose_3d * d3 + opt.reid_pose_2d * d2
            gate = opt.reid_gate_2d + opt.reid_gate_growth * dt
            bad = (app > opt.reid_max_appearance) | (d2 > gate[None]) | (cost > opt.reid_max_cost)
            cost = np.where(bad, np.inf, cost)
            matches, um, _ = assign(cost)
            for d, k in matches:
                det_for[id(lost[k])] = int(unmatched[d])
                self._revive(lost[k], reinit=True)
            unmatched = unmatched[um]
        return det_for, unmatched

    @staticmethod
    def _pose_distances(
        det: _Detections, rows: np.ndarray, tracks: list[_Track], t_us: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """2D and 3D pose dissimilarities (len(rows), len(tracks)) of the detections at rows
        against the tracks (their 2D moved on to t_us)."""
        return pose_distances(
            det.j2d[rows], det.conf[rows],
            np.stack([tr.predicted_2d(t_us) for tr in tracks]),
            np.stack([tr.conf for tr in tracks]),
            np.array([tr.box_height for tr in tracks]),
            det.j3d[rows], np.stack([tr.raw_3d for tr in tracks]),
        )  # fmt: skip

    def _lifecycle(self, det_for: dict[int, int], unmatched: np.ndarray, t_us: int) -> list[_Track]:
        """Unseen tracks become lost (a tentative one only while it could still be
        confirmed); each unmatched detection starts a track. Returns the tracks seen now."""
        opt = self.options
        for tr in self._tracks:
            if id(tr) in det_for or tr.state == LOST:
                continue
            tr.state = LOST
            if tr.id is None:
                tr.tentative_lost = True
        self._tracks = [
            tr for tr in self._tracks
            if not (tr.tentative_lost and (t_us - tr.last_us) * 1e-6 > opt.coast_s)
        ]  # fmt: skip
        for d in unmatched:
            tr = _Track(opt, t_us)
            self._tracks.append(tr)
            det_for[id(tr)] = int(d)
        return [tr for tr in self._tracks if id(tr) in det_for]

    def _absorb(
        self, seen: list[_Track], det: _Detections, det_for: dict[int, int], t_us: int
    ) -> None:
        """Each seen track takes its detection: 2D velocity, raw inputs, appearance (the mean
        histogram of its first appearance_frames frames, again after each
        appearance_refresh_s: one small torso's histogram is noisy), bone lengths over its
        first bone_frames frames, activation and id; then the 1€ filters of all seen tracks'
        2D and 3D input in one vectorised step."""
        opt = self.options
        if not seen:
            return
        rows = np.array([det_for[id(tr)] for tr in seen])
        # 2D velocity (px/s of the joints seen in both frames, at least 3), all tracks at once.
        dt = np.array([(t_us - tr.last_us) * 1e-6 for tr in seen])
        both = (np.stack([tr.conf for tr in seen]) >= 0.3) & (det.conf[rows] >= 0.3)
        n = both.sum(axis=1)
        moved = np.where(both[..., None], det.j2d[rows] - np.stack([tr.raw_2d for tr in seen]), 0)
        shift = moved.sum(axis=1) / np.maximum(n, 1)[:, None]
        had = np.array([tr.hits > 0 for tr in seen]) & (dt > 0) & (n >= 3)
        v = shift / np.where(had, dt, 1.0)[:, None]
        # Bone lengths of the tracks still learning them, all at once.
        par = np.maximum(_PARENT_ARR, 0)
        j3d, fin3 = det.j3d[rows], det.fin3[rows]
        bones = np.linalg.norm(j3d - j3d[:, par], axis=2)
        bone_ok = fin3 & fin3[:, par] & (_PARENT_ARR >= 0)
        for k, tr in enumerate(seen):
            d = int(rows[k])
            if had[k]:
                tr.velocity = 0.5 * tr.velocity + 0.5 * v[k]
            tr.last_us = t_us
            tr.detection = int(det.index[d])
            tr.hits += 1
            tr.frames += 1
            tr.raw_2d, tr.conf, tr.raw_3d = det.j2d[d], det.conf[d], det.j3d[d]
            tr.finite_3d, tr.box, tr.score = det.fin3[d], det.boxes[d], float(det.scores[d])
            if (t_us - tr.appearance_us) * 1e-6 >= opt.appearance_refresh_s:
                tr.appearance_us, tr.appearance_n = t_us, 0
            clear = det.has_hist[d] and det.covered[d] <= opt.appearance_max_covered
            if tr.appearance_n < opt.appearance_frames and clear:
                a = tr.appearance_n
                tr.appearance = (tr.appearance * a + det.hists[d]) / (a + 1) if a else det.hists[d]
                tr.appearance_n += 1
            if tr.frames <= opt.bone_frames:
                tr.bone_sum += np.where(bone_ok[k], bones[k], 0.0)
                tr.bone_count += bone_ok[k]
            if tr.state == TENTATIVE and (tr.hits >= opt.min_hits or self._frames == 0):
                tr.state = ACTIVE
            if tr.state == ACTIVE and tr.id is None:
                tr.id = self._new_id()
        t_s = t_us * 1e-6
        in_2d = filter_many([tr.f2d for tr in seen], det.j2d_or_nan[rows], t_s)
        in_3d = filter_many([tr.f3d for tr in seen], det.j3d_or_nan[rows], t_s)
        for k, tr in enumerate(seen):
            tr.in_2d, tr.in_3d = in_2d[k], in_3d[k]

    def _lap(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings.add(stage, (now - since) * 1e3)
        return now

    @staticmethod
    def _revive(tr: _Track, reinit: bool) -> None:
        """A lost track matched again: tentative ones resume, active ones come back; after a
        long absence the pose is re-initialised (identity, bones and scale kept)."""
        tr.state = TENTATIVE if tr.id is None else ACTIVE
        tr.tentative_lost = False
        if reinit:
            tr.theta = None
            tr.theta_prev = None
            tr.f2d.reset()
            tr.f3d.reset()
            tr.restart_placement()

    def _problem(self, tracks: list[_Track], with_prev: bool) -> FitProblem:
        prev: np.ndarray | None = None
        prev2: np.ndarray | None = None
        if with_prev:
            th = [tr.theta for tr in tracks if tr.theta is not None]
            prev = np.stack(th)
            prev2 = np.stack(
                [
                    tr.theta_prev if tr.theta_prev is not None else t
                    for tr, t in zip(tracks, th, strict=True)
                ]
            )
        target_3d = np.stack([np.where(tr.finite_3d[:, None], tr.in_3d, np.nan) for tr in tracks])
        return FitProblem.new(
            offsets=bone_offsets(np.stack([tr.lengths for tr in tracks])),
            target_3d=target_3d,
            target_2d=np.stack([tr.in_2d for tr in tracks]),
            confidence=np.stack([tr.conf for tr in tracks]),
            scale=np.array([tr.scale for tr in tracks]),
            theta_prev=prev,
            theta_prev2=prev2,
            has_prev2=np.array([tr.theta_prev is not None for tr in tracks]) if with_prev else None,
        )

    def _fit(self, tracks: list[_Track]) -> None:
        opt = self.options
        new = [tr for tr in tracks if tr.theta is None]
        old = [tr for tr in tracks if tr.theta is not None]
        if new:
            res = initialise(self._problem(new, with_prev=False), self.camera, opt.weights)
            for tr, th in zip(new, clip_to_limits(res.theta), strict=True):
                tr.theta_prev, tr.theta = None, th
                tr.bad_frames = 0
        if old:
            prob = self._problem(old, with_prev=True)
            theta0 = np.stack([tr.theta for tr in old])  # type: ignore[misc]
            # Warm start: last frame's pose, re-placed in closed form on this frame's 2D (the
            # root moves most between frames; LM then refines everything).
            rel = forward_kinematics(theta0, prob.offsets).positions - theta0[:, None, 0:3]
            t0 = translation_from_2d(
                prob.scale[:, None, None] * rel,
                prob.target_2d,
                prob.weight_2d,
                self.camera,
                fallback_depth=None,
            )
            ok = np.isfinite(t0).all(axis=1)
            theta0[ok, 0:3] = t0[ok]
            res = fit(theta0, prob, self.camera, opt.weights, max_iter=opt.fit_iterations)
            assert res.rms_3d is not None
            for tr, th, e in zip(old, clip_to_limits(res.theta), res.rms_3d, strict=True):
                tr.theta_prev, tr.theta = tr.theta, th
                tr.bad_frames = tr.bad_frames + 1 if e > opt.recovery_rms else 0
            for tr in old:
                if tr.bad_frames >= opt.recovery_frames:
                    # Tracking failed (wrong match or local minimum): a new track from here.
                    tr.id = self._new_id() if tr.state == ACTIVE else None
                    tr.theta = tr.theta_prev = None
                    tr.bone_sum[:] = 0.0
                    tr.bone_count[:] = 0.0
                    tr.frames = 0
                    tr.bad_frames = 0
                    tr.scale = 1.0
                    tr.restart_placement()
            redo = [tr for tr in old if tr.theta is None]
            if redo:
                res = initialise(self._problem(redo, with_prev=False), self.camera, opt.weights)
                for tr, th in zip(redo, clip_to_limits(res.theta), strict=True):
                    tr.theta = th

    def _people(self, tracks: list[_Track], t_us: int) -> list[TrackedPerson]:
        """TrackedPerson of each given (fitted, id'd) track: one batched FK, then placement."""
        if not tracks:
            return []
        opt = self.options
        theta = np.stack([tr.theta for tr in tracks if tr.theta is not None])
        offsets = bone_offsets(np.stack([tr.lengths for tr in tracks]))
        scale = np.array([tr.scale for tr in tracks])
        pose = forward_kinematics(theta, offsets, scale)
        quats = pose.quaternions()
        px = self.camera.project(pose.positions)
        conf = np.stack([tr.conf for tr in tracks])
        placed = self._place(tracks, pose.positions, conf, t_us)
        # The root's world rotation: the camera-to-world rotation after the camera-relative root.
        world_q = canonical_quaternions(quaternion_product(placed.plane.world_quaternion[None],
                                                           quats[:, 0]))  # fmt: skip
        finite = np.stack([tr.finite_3d for tr in tracks])
        state = np.where(
            conf >= opt.tracked_confidence,
            2,
            np.where((conf >= opt.inferred_confidence) | finite, 1, 0),
        ).astype(np.int8)
        out = []
        for i, tr in enumerate(tracks):
            assert tr.id is not None
            dofs = theta[i].copy()
            dofs[0:3] = placed.camera[i, 0]
            out.append(
                TrackedPerson(
                    id=tr.id,
                    joints_3d=placed.camera[i],
                    joints_2d=px[i],
                    confidence=conf[i],
                    rotations=quats[i],
                    root_position=placed.camera[i, 0].copy(),
                    dofs=dofs,
                    tracking_state=state[i],
                    score=tr.score,
                    scale=float(tr.scale * placed.size[i]),
                    bone_offsets=offsets[i] * tr.scale * placed.size[i],
                    detection=tr.detection,
                    world_joints=placed.world[i],
                    world_root_position=placed.world[i, 0].copy(),
                    world_root_rotation=world_q[i],
                    root_state=int(placed.root_state[i]),
                    root_sd=float(placed.root_sd[i]),
                )
            )
        return out

    def _place(
        self, tracks: list[_Track], positions: np.ndarray, conf: np.ndarray, t_us: int
    ) -> _Placed:
        """Place the fitted people (positions (P, J, 3), camera frame, from the reprojection
        fit; conf (P, J) their joints' confidence this frame) on the floor: feed the floor
        estimate with their planted feet, take each person's distance from its planted foot
        where the floor is known (``distance_from_feet``), filter the root on the floor
        (``_filter_roots``), and express everything in both frames."""
        opt = self.options
        box_h = np.maximum(np.array([tr.box[3] - tr.box[1] for tr in tracks]), 1.0)
        # Floor evidence: the fit's own planted feet of people whose ankles are seen.
        seen = conf[:, _ANKLES].min(axis=1) >= opt.tracked_confidence
        rows = np.flatnonzero(seen)
        before = self._floor.floor.plane
        feet, _ = planted_feet(positions, before)
        self._floor.add(positions[rows, FOOT_JOINTS[feet[rows]]], FOOT_HEIGHTS[feet[rows]],
                        np.array([tracks[i].id for i in rows], np.int64))  # fmt: skip
        plane = self._floor.floor.plane
        if plane is not before:  # refitted this frame: the planted feet over the new plane
            feet, _ = planted_feet(positions, plane)
        log_size = np.array([0.0 if tr.log_size is None else tr.log_size for tr in tracks])
        var_size = np.array([opt.size_sigma**2 if tr.log_size is None else tr.size_var
                             for tr in tracks]) + opt.size_drift**2  # fmt: skip
        use_floor = opt.place_on_floor and self._floor.found
        foot_px = opt.foot_sigma_px + opt.foot_sigma_rel * box_h
        d = distance_from_feet(positions, feet, plane if use_floor else None, box_h, foot_px,
                               log_size, var_size, self.camera.fy, opt)  # fmt: skip
        for i, tr in enumerate(tracks):
            tr.log_size, tr.size_var = float(d.log_size[i]), float(d.var_size[i])
        size = np.exp(d.log_size)
        rot = plane.world_rotation
        root_w = plane.to_world(positions[:, 0] * np.exp(d.log_distance)[:, None])  # (P, 3)
        xz = root_w[:, [0, 2]]
        horiz = np.linalg.norm(xz, axis=1)
        r = roots.ray_covariance(
            np.where(horiz[:, None] > 1e-6, xz, [[0.0, 1.0]]),
            horiz * d.sd_log + 0.02,
            horiz * foot_px / self.camera.fx + 0.02,
        )
        x, cov, outlier = self._filter_roots(tracks, xz, r, t_us)
        if opt.place_on_floor:
            height = filter_many([tr.f_height for tr in tracks], root_w[:, 1:2], t_us * 1e-6)[:, 0]
        else:
            height = root_w[:, 1]
        root_f = np.stack([x[:, 0], height, x[:, 1]], axis=1)
        rel_w = ((positions - positions[:, :1]) * size[:, None, None]) @ rot.T
        world = root_f[:, None] + rel_w
        camera = (world - plane.camera_position) @ rot
        sd = roots.position_sd(cov)
        state = np.where((sd > opt.roots.uncertain_m) | outlier, _ROOT_UNCERTAIN, _ROOT_TRACKED)
        return _Placed(plane, camera, world, size, state, sd)

    def _filter_roots(
        self, tracks: list[_Track], xz: np.ndarray, r: np.ndarray, t_us: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One step of the floor-position filter for every track at once (``roots.py``):
        measurements xz (P, 2) with covariances r (P, 2, 2). Returns the states (P, 4),
        covariances (P, 4, 4) and which measurements were skipped (P,) bool; new (or
        re-initialised) tracks, and every track without floor placement, start at their
        measurement."""
        opt = self.options
        fresh = np.array([tr.root_x is None for tr in tracks]) | (not opt.place_on_floor)
        x = np.stack([tr.root_x if tr.root_x is not None else np.zeros(4) for tr in tracks])
        cov = np.stack([tr.root_cov for tr in tracks])
        dt = np.array([(t_us - tr.root_us) * 1e-6 for tr in tracks])
        x, cov = roots.predict(x, cov, dt, opt.roots)
        skipped = np.array([tr.root_outliers for tr in tracks])
        x, cov, outlier = roots.correct(x, cov, xz, r, skipped, opt.roots)
        x0, cov0 = roots.start(xz, r, opt.roots)
        x = np.where(fresh[:, None], x0, x)
        cov = np.where(fresh[:, None, None], cov0, cov)
        outlier &= ~fresh
        for i, tr in enumerate(tracks):
            tr.root_x, tr.root_cov, tr.root_us = x[i], cov[i], t_us
            tr.root_outliers = tr.root_outliers + 1 if outlier[i] else 0
        return x, cov, outlier


@dataclass(frozen=True)
class FeetDistance:
    """Per person (P,): log_distance, the log factor on the fit's distance this frame;
    sd_log, its standard deviation; log_size / var_size, the person's learnt log size factor
    and its variance after this frame."""

    log_distance: np.ndarray
    sd_log: np.ndarray
    log_size: np.ndarray
    var_size: np.ndarray


def distance_from_feet(
    positions: np.ndarray,
    feet: np.ndarray,
    plane: GroundPlane | None,
    box_h: np.ndarray,
    foot_px: np.ndarray,
    log_size: np.ndarray,
    var_size: np.ndarray,
    fy: float,
    opt: TrackerOptions,
) -> FeetDistance:
    """Each person's distance this frame (positions (P, J, 3) from the fit; feet (P,): each
    one's planted foot, an index into FOOT_JOINTS (``planted_feet`` over ``plane``); box
    heights (P,) px and the planted foot's pixel noise foot_px (P,); the learnt log size
    factors (P,) and their variances). The size is a constant per
    person, refined by every floor measurement of its distance (a static Kalman filter); this
    frame's distance fuses that size (plus the fit's own jitter, 3 px of box height) with the
    distance at which the planted foot's ray meets the floor, by their variances. The foot's
    noise: its pixel noise × cot(angle below the horizon), plus ``contact_sigma`` over the
    camera height; the plane's own error is common to every frame and person (and to the
    sizes learnt from it), so it does not weigh here. plane None: no floor, the size alone."""
    var_pred = var_size + (3.0 / box_h) ** 2
    if plane is None:
        return FeetDistance(log_size.copy(), np.sqrt(var_pred), log_size, var_size)
    up, h = plane.up, plane.camera_height
    foot = positions[np.arange(len(positions)), FOOT_JOINTS[feet]]
    c = FOOT_HEIGHTS[feet]
    dist = np.linalg.norm(foot, axis=1)
    sin_b = -(foot @ up) / np.maximum(dist, 1e-9)  # the foot's angle below the horizon
    with np.errstate(divide="ignore", invalid="ignore"):
        log_floor = np.log((c - h) / (foot @ up))
        cot_b = np.sqrt(np.maximum(1.0 - sin_b**2, 0.0)) / sin_b
    var_floor = (cot_b * foot_px / fy) ** 2 + (opt.contact_sigma / (h - c)) ** 2
    ok = (sin_b > 0.02) & np.isfinite(log_floor) & (np.abs(log_floor) < 0.7) & (h > c)
    m = np.where(ok, log_floor, 0.0)
    var_floor = np.where(ok, var_floor, 1.0)
    w_floor, w_pred = np.where(ok, 1.0 / var_floor, 0.0), 1.0 / var_pred
    log_distance = (w_floor * m + w_pred * log_size) / (w_floor + w_pred)
    gain = np.where(ok, var_size / (var_size + var_floor), 0.0)
    return FeetDistance(log_distance, 1.0 / np.sqrt(w_floor + w_pred),
                        log_size + gain * (m - log_size), (1.0 - gain) * var_size)  # fmt: skip


@dataclass(frozen=True)
class _Placed:
    """Placement of P people: plane (the floor used); camera / world (P, J, 3) metres; size
    (P,) factor on the fitted size; root_state (P,) int; root_sd (P,) metres."""

    plane: GroundPlane
    camera: np.ndarray
    world: np.ndarray
    size: np.ndarray
    root_state: np.ndarray
    root_sd: np.ndarray
