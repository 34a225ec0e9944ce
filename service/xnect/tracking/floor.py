"""The floor, found from the feet of the people walking and standing on it.

Evidence: per tracked person and frame, the foot joint (ankle or toe) lowest above the current
floor estimate, placed by the reprojection fit alone (never by the floor itself, so the
estimate cannot confirm itself), with the height that joint has above the floor when the foot
is planted (ankle 8 cm, toe 2 cm). A walking person always has one planted foot.

Fit: the plane's pitch, roll and camera height by robust least squares (soft-L1 loss;
Levenberg–Marquardt on the Triggs-corrected residuals as scipy's ``least_squares`` takes
them, compiled: ``kernels.floor_fit``, 0.45–0.6 ms for 3000 feet against scipy's 2.8–4.5 ms,
the same plane within 1e-4 of its sd) over up to ``max_points`` recent feet. A foot's view
ray is precise; its distance (from the person's size in the fit) is not, and its error is
mostly one constant per person (their unknown true size). So each residual is the log ratio
of the fitted distance to the distance at which the ray meets the plane at the foot's planted
height (errors along the ray, where they are), less that person's log size error: a random effect
with prior σ ``size_sigma``, profiled out in closed form (the ridge mean of the person's
residuals). The plane's tilt then comes from how each person's distance changes as they
move, its height from the people's sizes on average. Started from a principal-axes plane fit
when the feet cover an area, and held by weak priors around the stated default (level camera
1.5 m above the floor): σ 30° pitch, 5° roll, 2 m height. One person walking a straight line
leaves the roll to the prior. The camera is assumed fixed.

Confidence: how well the fitted plane fixes the distance of the feet it rests on (the
standard deviation of the log distance along their rays, from the parameters' Gauss-Newton
covariance scaled by the residuals' robust spread; median over the feet):
exp(−½ (sd / 5 %)²). What placement uses is that per-ray variance itself. A given plane
(session option, ``--ground-plane``) is used as is, with confidence 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from xnect.skeleton import JOINT_NAMES
from xnect.tracking import kernels
from xnect.tracking.camera import GroundPlane

FOOT_JOINTS = np.array(
    [JOINT_NAMES.index(n) for n in ("left_ankle", "right_ankle", "left_toe", "right_toe")]
)
FOOT_HEIGHTS = np.array([0.08, 0.08, 0.02, 0.02])  # metres above the floor, foot planted
_ANKLES = FOOT_JOINTS[:2]

FloorSource = Literal["default", "estimated", "given"]


@dataclass(frozen=True)
class Floor:
    """A floor plane and how well it is known.

    plane: the plane (and with it the world frame). covariance: (3, 3) of (pitch rad, roll rad,
    camera height m). confidence: in [0, 1]; 0 for the default, 1 for a given plane.
    points: feet the estimate rests on. source: where it comes from."""

    plane: GroundPlane
    covariance: np.ndarray
    confidence: float
    source: FloorSource
    points: int = 0

    @classmethod
    def given(cls, plane: GroundPlane) -> Floor:
        sd = np.array([math.radians(1.0), math.radians(1.0), 0.02 * plane.camera_height])
        return cls(plane, np.diag(sd**2), 1.0, "given")


def log_distance_gradient(plane: GroundPlane, rays: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """(N, 3): ∂ log(distance along each unit ray (N, 3) to the plane at heights (N,)) / ∂
    (pitch, roll, camera height)."""
    cp, sp = math.cos(plane.pitch), math.sin(plane.pitch)
    cr, sr = math.cos(plane.roll), math.sin(plane.roll)
    d_pitch = np.array([-sp * sr, sp * cr, -cp])
    d_roll = np.array([cp * cr, cp * sr, 0.0])
    dot = rays @ plane.up
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([-(rays @ d_pitch) / dot, -(rays @ d_roll) / dot,
                         1.0 / (plane.camera_height - heights)], axis=-1)  # fmt: skip


@dataclass(frozen=True)
class FloorOptions:
    """Floor estimation settings (see the module doc). A refit is due, at most every
    ``refit_every`` frames, once the feet added since the last fit are ``refit_share`` of the
    feet held (so the cost per frame stays flat as evidence grows).
    found_confidence:
    the confidence from which the floor places people (depth from their feet)."""

    default: GroundPlane = field(default_factory=lambda: GroundPlane(1.5, 0.0, 0.0))
    prior_pitch_deg: float = 30.0
    prior_roll_deg: float = 5.0
    prior_height_m: float = 2.0
    depth_sigma: float = 0.05
    size_sigma: float = 0.1
    max_points: int = 3000
    min_points: int = 20
    refit_every: int = 2
    refit_share: float = 0.1
    found_confidence: float = 0.5
    tolerance_distance: float = 0.05


def _prior_sd(options: FloorOptions) -> np.ndarray:
    return np.array([math.radians(options.prior_pitch_deg), math.radians(options.prior_roll_deg),
                     options.prior_height_m])  # fmt: skip


def default_floor(options: FloorOptions) -> Floor:
    return Floor(options.default, np.diag(_prior_sd(options) ** 2), 0.0, "default")


def _extents(total: np.ndarray, outer: np.ndarray, n: int) -> np.ndarray:
    """(3,) root-mean-square extents along their principal axes, largest first, of n points
    given by their sum (3,) and the sum of their outer products (3, 3)."""
    return kernels.principal_extents(np.asarray(total, np.float64),
                                     np.asarray(outer, np.float64), int(n))  # fmt: skip


def _covers_an_area(total: np.ndarray, outer: np.ndarray, n: int, side: float = 0.5) -> bool:
    """Whether n feet (their sum and sum of outer products) span an area (second principal
    extent ≥ side metres): feet on a line (one person walking straight, or standing) cannot
    tilt a plane, so no fit is run."""
    return bool(_extents(total, outer, n)[1] >= side)


def _principal_plane(points: np.ndarray, offsets: np.ndarray) -> GroundPlane | None:
    """The least-squares plane through the feet when they cover an area (second principal
    extent ≥ 0.5 m and a flat third), else None."""
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    extent = s / math.sqrt(len(points))
    if extent[1] < 0.5 or extent[2] > 0.5 * extent[1]:
        return None
    up = vt[2]
    h = float(np.mean(offsets - points @ up))
    if h < 0:
        up, h = -up, float(np.mean(offsets - points @ -up))
    if h <= 0 or up[1] >= 0:  # the camera must be above the floor, the floor below the view
        return None
    try:
        return GroundPlane.from_up(up, h)
    except ValueError:
        return None


def fit_floor(
    points: np.ndarray,
    offsets: np.ndarray,
    people: np.ndarray,
    options: FloorOptions,
    start: GroundPlane | None = None,
) -> Floor:
    """Feet (N, 3) camera frame, metres, their planted heights (N,) metres and the person
    each belongs to (N,) int → Floor. start: where the fit begins (the previous estimate);
    default: a principal-axes plane through the feet, else the stated default."""
    n = len(points)
    if n < options.min_points:
        return default_floor(options)
    d = options.default
    start = start or _principal_plane(points, offsets) or d
    # Residuals (module doc): log fitted distance − log distance to the plane along the ray −
    # the person's log size error, in units of depth_sigma (the frame-to-frame noise).
    dist = np.linalg.norm(points, axis=1)
    rays = points / np.maximum(dist, 1e-9)[:, None]
    log_dist = np.log(np.maximum(dist, 1e-6))
    _, person = np.unique(people, return_inverse=True)
    count = np.bincount(person)
    ridge = (options.depth_sigma / options.size_sigma) ** 2
    prior_sd = _prior_sd(options)
    prior = np.array([d.pitch, d.roll, d.camera_height])

    x0 = np.array([start.pitch, start.roll, start.camera_height])
    lim = math.pi / 2 - 1e-3
    x, jtj, fun = kernels.floor_fit(
        x0, np.array([-lim, -lim, 0.05]), np.array([lim, lim, 50.0]), rays, log_dist,
        np.asarray(offsets, np.float64), person.astype(np.int64), count.astype(np.float64),
        ridge, options.depth_sigma, options.size_sigma, prior, prior_sd, 2.0, 1e-5, 1e-5, 100,
    )  # fmt: skip
    spread = max(1.0, 1.4826 * float(np.median(np.abs(fun[:n]))))
    try:
        cov = np.linalg.inv(jtj) * spread**2
    except np.linalg.LinAlgError:
        cov = np.diag(prior_sd**2)
    plane = GroundPlane(float(x[2]), float(x[0]), float(x[1]))
    # Confidence: how well the plane fixes the distance of the feet it was fitted to.
    g = log_distance_gradient(plane, rays, offsets)
    sd_dist = float(np.sqrt(np.median(np.einsum("na,ab,nb->n", g, cov, g))))
    confidence = math.exp(-0.5 * (sd_dist / options.tolerance_distance) ** 2)
    return Floor(plane, cov, confidence, "estimated", n)


class FloorEstimator:
    """Collects feet frame by frame and refits the floor when due (module doc). With a given
    plane it only reports that plane; with a known floor (``known``: one estimated before, as
    a clip's first pass finds it over the whole clip) it reports that floor from the first
    frame, as it is."""

    def __init__(
        self,
        options: FloorOptions = FloorOptions(),
        given: GroundPlane | None = None,
        known: Floor | None = None,
    ):
        self.options = options
        self.given = given
        self.known = known
        self.reset()

    def reset(self) -> None:
        self._points = np.zeros((self.options.max_points, 3))
        self._offsets = np.zeros(self.options.max_points)
        self._people = np.zeros(self.options.max_points, np.int64)
        self._count = 0  # feet added so far (the buffer keeps the last max_points)
        # The held feet's sum and sum of outer products, kept as the ring turns: whether they
        # cover an area is asked every frame until they do (one person walking a line).
        self._sum = np.zeros(3)
        self._outer = np.zeros((3, 3))
        self._since_fit = 0
        self._new = 0  # feet added since the last fit
        if self.known is not None:
            self.floor = self.known
        else:
            self.floor = Floor.given(self.given) if self.given else default_floor(self.options)
        self.found_at: int | None = None  # frame index at which the floor was first found
        self._frames = 0

    @property
    def found(self) -> bool:
        """The floor is given or estimated well enough to place people by their feet."""
        return self.floor.confidence >= self.options.found_confidence

    def add(self, feet: np.ndarray, heights: np.ndarray, people: np.ndarray) -> None:
        """This frame's planted feet (K, 3) camera frame, their heights (K,) and person ids
        (K,); then refit if due."""
        self._frames += 1
        if self.given is not None or self.known is not None:
            return
        m = self.options.max_points
        feet, heights, people = feet[-m:], heights[-m:], people[-m:]
        kernels.ring_add(self._points, self._offsets, self._people, self._sum, self._outer,
                         self._count, np.asarray(feet, np.float64),
                         np.asarray(heights, np.float64), np.asarray(people, np.int64))  # fmt: skip
        self._added(len(feet))

    def add_people(
        self, positions: np.ndarray, seen: np.ndarray, ids: np.ndarray, tracked: float
    ) -> np.ndarray:
        """``add`` from this frame's fitted people (P, J, 3) camera frame: the planted foot of
        each one whose two ankles have confidence seen (P, J) ≥ tracked, with their ids (P,),
        in one compiled step (``kernels.floor_evidence``). Returns every person's planted
        foot over the floor as it was before this frame (P,) (an index into FOOT_JOINTS)."""
        self._frames += 1
        plane = self.floor.plane
        if self.given is not None or self.known is not None:
            return planted_feet(positions, plane)[0]
        feet, n = kernels.floor_evidence(
            positions, seen, _ANKLES, tracked, FOOT_JOINTS, FOOT_HEIGHTS, plane.up,
            plane.camera_height, ids, self._points, self._offsets, self._people, self._sum,
            self._outer, self._count,
        )  # fmt: skip
        self._added(n)
        return feet

    def _added(self, n: int) -> None:
        """n feet went into the ring this frame: refit if due."""
        self._count += n
        self._since_fit += 1
        self._new += n
        o = self.options
        held = min(self._count, o.max_points)
        due = self._since_fit >= o.refit_every and self._new >= o.refit_share * held
        if due and self._count >= o.min_points and _covers_an_area(self._sum, self._outer, held):
            last = self.floor.plane if self.floor.source == "estimated" else None
            self.floor = fit_floor(self._points[:held], self._offsets[:held],
                                   self._people[:held], o, last)  # fmt: skip
            held_feet = self._points[:held]  # the running sums afresh (no drift)
            self._sum, self._outer = held_feet.sum(axis=0), held_feet.T @ held_feet
            self._since_fit = self._new = 0
            if self.found_at is None and self.found:
                self.found_at = self._frames - 1


def planted_feet(positions: np.ndarray, plane: GroundPlane) -> tuple[np.ndarray, np.ndarray]:
    """positions (P, J, 3) camera frame → per person the foot joint lowest above its planted
    height over ``plane``: its index into FOOT_JOINTS (P,) and its height above the plane
    minus its planted height (P,) metres."""
    return kernels.planted_feet(np.asarray(positions, np.float64), FOOT_JOINTS, FOOT_HEIGHTS,
                                plane.up, plane.camera_height)  # fmt: skip
