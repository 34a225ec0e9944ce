"""Foot contact and foot locking: planted feet stay where they planted.

The skeleton fit places each foot where the 2D and 3D evidence put it, and on real video the
stance foot of a walk then moves with the body (vtest.avi: the lower toe at a median 1.19 m/s,
the body's own speed). This step runs after placement, in the floor's world frame (y up, the
floor at y = 0), on each tracked person's two feet, looking back only (live and clips alike):

**State per foot** (``PLANTED``, ``SWING``, ``FREE``), with hysteresis:

- A free foot *plants* when its sole is within ``plant_height`` of the floor (the sole: the
  lower of ankle − 8 cm and toe − 2 cm, the heights of a flat foot, × the person's size) and it
  is the lower foot or slower than ``slow_speed``; its anchor is where it stands, on the floor:
  the ankle at its flat-foot height, the toe ahead of it along the foot's heading.
- A planted foot *lifts* (``SWING``) when the fitted foot rises above ``lift_height`` and
  ``lift_margin`` above the other foot (a real step), when the fitted foot has moved
  ``release_distance`` from the anchor while the other foot stands (the body walked on), or
  when the leg cannot reach the anchor even with the pelvis lowered by ``max_drop``.
- A swinging foot moves from where it lifted to the fitted foot over ``swing_s`` seconds
  (smoothstep), raised by ``swing_lift`` × sin(π s) above the straight path, then plants if the
  fitted foot is near the floor, else follows the fit (``FREE``).

**The legs reach the feet** by two-bone IK (law of cosines in the plane of hip, target and the
fitted knee), the hip's ball joint turned so the thigh and the knee's hinge axis point where the
solution says, the knee's hinge angle, and the ankle's two angles aimed at the toe target; the
angles are written back into θ (``dofs``) within the joint limits, and the whole skeleton is
posed again by forward kinematics, so joints, rotations and θ stay one pose. Where a planted
foot is out of the leg's reach (thigh + shin × ``reach``), the pelvis is lowered, by at most
``max_drop``, easing off through a low-pass of ``drop_s`` seconds (the body does not bob),
never short of what a planted foot needs.

**Contact probability** (per foot, on the wire beside the state): exp(−½ (h⁺/σ_h)²) ·
exp(−½ (v/σ_v)²) of the fitted sole's height h above the floor and its speed v over the floor.

Root jumps: a person's world root that moves farther over the floor in one frame than a person
can (``max_root_step`` m, or ``max_speed`` m/s over a longer gap: 0.4 m is 3 × a brisk walk's
step at 10 fps) or rises or falls more than ``max_root_rise`` is re-placed gradually: the jump
is taken into an offset that decays with ``settle_s``, by at most ``settle_speed`` m/s (the
track keeps its id; ``replacements`` counts them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from xnect.skeleton import JOINT_NAMES, REST_OFFSETS
from xnect.tracking.camera import GroundPlane
from xnect.tracking.kinematics import (
    DOF_LAYOUT,
    Pose,
    clip_to_limits,
    euler_to_matrix,
    forward_kinematics,
    matrix_to_euler,
)
from xnect.tracking.tracker import TrackedPerson

FootLockMode = Literal["auto", "off"]
FOOT_LOCK_MODES: tuple[FootLockMode, ...] = ("auto", "off")

FREE, SWING, PLANTED = 0, 1, 2  # foot states
STATE_NAMES = ("free", "swing", "planted")

_IDX = {n: i for i, n in enumerate(JOINT_NAMES)}
SIDES = ("left", "right")
HIP = np.array([_IDX[f"{s}_hip"] for s in SIDES])
KNEE = np.array([_IDX[f"{s}_knee"] for s in SIDES])
ANKLE = np.array([_IDX[f"{s}_ankle"] for s in SIDES])
TOE = np.array([_IDX[f"{s}_toe"] for s in SIDES])
ANKLE_HEIGHT, TOE_HEIGHT = 0.08, 0.02  # metres above the floor, a flat foot of size 1
_REST_LEG = float(np.linalg.norm(REST_OFFSETS[KNEE[0]]) + np.linalg.norm(REST_OFFSETS[ANKLE[0]]))
_TOE_REST = REST_OFFSETS[TOE[0]] / np.linalg.norm(REST_OFFSETS[TOE[0]])  # (3,) ankle → toe
TOE_REACH = float(np.hypot(REST_OFFSETS[TOE[0], 0], REST_OFFSETS[TOE[0], 2]))  # m over the floor
_DOF = {
    "hip": np.array([[DOF_LAYOUT.index(f"{s}_hip_r{a}") for a in "xyz"] for s in SIDES]),
    "knee": np.array([DOF_LAYOUT.index(f"{s}_knee_rx") for s in SIDES]),
    "ankle": np.array([[DOF_LAYOUT.index(f"{s}_ankle_r{a}") for a in "xz"] for s in SIDES]),
}
_EPS = 1e-9


@dataclass(frozen=True)
class FootLockOptions:
    """Foot contact and locking settings (module doc); lengths in metres at a person's size
    1 (scaled by each person's size), speeds in m/s, times in seconds. mode: ``auto`` locks
    planted feet; ``off`` reports contacts only and leaves the motion as fitted."""

    mode: FootLockMode = "auto"
    plant_height: float = 0.06
    support_height: float = 0.2
    slow_speed: float = 0.6
    slow_ratio: float = 1.3
    fast_speed: float = 1.5
    fast_ratio: float = 1.6
    lift_height: float = 0.12
    lift_margin: float = 0.06
    release_distance: float = 0.3
    swing_s: float = 0.25
    swing_lift: float = 0.1
    reach: float = 0.995
    max_drop: float = 0.12
    sink_s: float = 0.1
    float_height: float = 0.12
    float_s: float = 0.3
    drop_s: float = 0.1
    height_sigma: float = 0.05
    speed_sigma: float = 1.0
    lead_s: float = 0.2
    max_lead: float = 0.3
    velocity_s: float = 0.2
    max_root_step: float = 0.4
    max_speed: float = 3.0
    max_root_rise: float = 0.2
    settle_s: float = 0.5
    settle_speed: float = 1.0
    forget_s: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in FOOT_LOCK_MODES:
            raise ValueError(
                f"foot lock mode: expected one of {FOOT_LOCK_MODES}, got {self.mode!r}"
            )
        names = ("plant_height", "slow_speed", "lift_height", "release_distance", "swing_s",
                 "reach", "height_sigma", "speed_sigma", "max_root_step", "settle_s")  # fmt: skip
        for name in names:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FootLockOptions.{name}: expected a finite value > 0, got {v}")


# ---- the maths, vectorised over feet (F) -------------------------------------------------


def sole_heights(ankles: np.ndarray, toes: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Height of each foot's sole above the floor (F,) metres, from its ankle and toe (F, 3)
    world frame (y up) and the person's size (F,): the lower of ankle − 0.08 and toe − 0.02
    (a flat foot's joint heights, × size)."""
    return np.minimum(ankles[:, 1] - ANKLE_HEIGHT * size, toes[:, 1] - TOE_HEIGHT * size)


def contact_probability(
    height: np.ndarray, speed: np.ndarray, options: FootLockOptions
) -> np.ndarray:
    """(F,) in [0, 1] from the sole's height above the floor (F,) m (below counts as on it) and
    its speed over the floor (F,) m/s (module doc)."""
    h = np.maximum(height, 0.0) / options.height_sigma
    v = speed / options.speed_sigma
    return np.asarray(np.exp(-0.5 * (h * h + v * v)))


def smoothstep(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile 10s³ − 15s⁴ + 6s⁵ of s clipped to [0, 1]: 0 → 1 with zero
    speed and acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (6.0 * s - 15.0))


def swing_point(
    start: np.ndarray, target: np.ndarray, progress: np.ndarray, lift: np.ndarray
) -> np.ndarray:
    """Swinging feet (F): start and target (F, 3) world, progress (F,) in [0, 1], lift (F,)
    metres → (F, 3) the point at that progress: smoothstep along start → target, raised by
    lift × (1 − (2s − 1)⁴)² (y up: a flat top, so the foot clears the floor for most of the
    step, and 0 with zero speed at both ends)."""
    s = np.clip(progress, 0.0, 1.0)
    p = start + smoothstep(s)[:, None] * (target - start)
    p[:, 1] += lift * (1.0 - (2.0 * s - 1.0) ** 4) ** 2
    return p


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.asarray(v / np.maximum(n, _EPS))


def two_bone_ik(
    hip: np.ndarray,
    hinge: np.ndarray,
    target: np.ndarray,
    thigh: np.ndarray,
    shin: np.ndarray,
    heading: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Legs (F) with hips, the knees' fitted hinge axes (unit) and ankle targets (F, 3) and
    thigh and shin lengths (F,) metres → the thigh's frame (F, 3, 3) (columns: the knee's
    hinge axis, the thigh direction, the side the shin bends to), the knee's hinge angle (F,)
    radians (0 straight), and the ankle reached (F, 3) (the target, or the nearest point in
    reach along the same line).

    The hinge axis stays as near the fitted one as it can while perpendicular to hip → target
    (the knee keeps pointing where it did: no twist is invented); in the plane it spans, the
    hip's and the knee's angles follow from the law of cosines, the knee bending forward (the
    shin toward the thigh frame's +z, as θ's knee angle does). heading (F, 3) (NaN rows: none):
    a planted foot's direction over the floor; the leg's plane then holds it and the leg's
    line (the hinge ⊥ both, on the fitted hinge's side), so the ankle's two angles (no yaw of
    their own) can point the foot along it."""
    to_t = target - hip
    e = _unit(to_t)
    d = np.clip(np.linalg.norm(to_t, axis=-1), np.abs(thigh - shin) + 1e-4, thigh + shin - 1e-6)
    ex = hinge - np.sum(hinge * e, -1, keepdims=True) * e
    if heading is not None:
        along = np.isfinite(heading[:, 0])
        if along.any():
            cross = np.cross(e[along], heading[along])
            sign = np.sign(np.sum(cross * hinge[along], -1, keepdims=True) + 1e-12)
            ok = np.linalg.norm(cross, axis=-1) > 1e-6
            rows = np.flatnonzero(along)[ok]
            ex[rows] = (cross * sign)[ok]
    bad = np.linalg.norm(ex, axis=-1) < 1e-6  # a hinge along the leg: any perpendicular
    if bad.any():
        ex[bad] = np.cross(e[bad], np.array([0.0, 0.0, 1.0]))
    ex = _unit(ex)
    m = np.cross(ex, e)  # in the leg's plane, the side the ankle lies on of a bent leg
    cos_hip = np.clip((thigh**2 + d**2 - shin**2) / (2 * thigh * d), -1.0, 1.0)
    cos_knee = np.clip((thigh**2 + shin**2 - d**2) / (2 * thigh * shin), -1.0, 1.0)
    sin_hip = np.sqrt(1.0 - cos_hip**2)
    u = cos_hip[:, None] * e - sin_hip[:, None] * m  # the thigh: the knee toward −m (forward)
    ez = np.cross(ex, u)
    frame = np.stack([ex, u, ez], axis=-1)
    reached = hip + d[:, None] * e
    return frame, np.pi - np.arccos(cos_knee), reached


def aim_ankle(direction: np.ndarray) -> np.ndarray:
    """Toe directions (F, 3) in the shin's frame → the ankle's Euler angles (F, 2) [x, z]
    radians with Rz(z)·Rx(x) taking the rest foot direction onto them (the ankle's two DOFs).

    (Rx(x)·t)_z = sin(x + β) with β the rest direction's angle in the y–z plane, so x + β is
    asin(d_z) or π − asin(d_z); z then turns the rest of it onto d about the z axis. Of the two,
    the one with the smaller |z| (the ankle's roll is the narrower range)."""
    d = _unit(direction)
    ty, tz = _TOE_REST[1], _TOE_REST[2]
    beta = math.atan2(tz, ty)
    a = np.arcsin(np.clip(d[:, 2], -1.0, 1.0))
    best = np.zeros((len(d), 2))
    best_roll = np.full(len(d), np.inf)
    for xb in (a, np.pi - a):
        x = (xb - beta + np.pi) % (2 * np.pi) - np.pi
        vy = np.cos(xb)  # (Rx(x)·t)_y = cos(x + β)
        z = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(vy, 0.0)
        z = (z + np.pi) % (2 * np.pi) - np.pi
        take = np.abs(z) < best_roll
        best[take] = np.stack([x, z], axis=-1)[take]
        best_roll[take] = np.abs(z)[take]
    return best


# ---- per-track state ---------------------------------------------------------------------


@dataclass
class _Feet:
    """One track's feet: state (2,) int, anchors of the ankle and toe (2, 3) world, the swing's
    start (2, 3) and progress (2,), the fitted ankles last frame relative to the root (2, 3),
    the ankles and toes shown last frame (2, 2, 3), the knees' hinge axes at planting (2, 3)
    world, the root's velocity over the floor (3,) m/s (smoothed), the pelvis's drop and the
    body's vertical correction (m), the person's foot length (m), the root's re-placement
    offset (3,) m, the last root (3,), its time (µs)."""

    state: np.ndarray = field(default_factory=lambda: np.full(2, FREE, np.int64))
    anchor: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    anchor_toe: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    start: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    start_toe: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    progress: np.ndarray = field(default_factory=lambda: np.zeros(2))
    last_fit: np.ndarray | None = None
    last_out: np.ndarray | None = None
    hinge: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    drop: float = 0.0
    lift: float = 0.0
    toe_length: float = 0.15
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    last_root: np.ndarray | None = None
    last_us: int = 0


class FootLock:
    """Foot contacts and locking for one stream's tracked people (module doc): per-track
    state by id, looking back only. Not thread-safe; one per tracker."""

    def __init__(self, options: FootLockOptions = FootLockOptions()) -> None:
        self.options = options
        self.reset()

    def reset(self) -> None:
        """Forget every track's feet."""
        self._feet: dict[int, _Feet] = {}
        self.replacements = 0  # root jumps spread over frames so far

    def apply(
        self, people: list[TrackedPerson], t_us: int, plane: GroundPlane, floor_known: bool = True
    ) -> list[TrackedPerson]:
        """This frame's tracked people (world and camera frame, on ``plane``) → the same
        people with contacts set and, in mode ``auto``, planted feet held and legs reaching
        them (module doc); same order. floor_known False (the floor is still the default):
        each person is first held on the floor, the lower sole at y = 0."""
        opt = self.options
        for pid in [k for k, f in self._feet.items() if t_us - f.last_us > opt.forget_s * 1e6]:
            del self._feet[pid]
        if not people:
            return people
        states = [self._feet.setdefault(p.id, _Feet()) for p in people]
        for p, s in zip(people, states, strict=True):
            s.toe_length = toe_length(p)
        dt = np.array([(t_us - s.last_us) * 1e-6 if s.last_fit is not None else 0.0
                       for s in states])  # fmt: skip
        world = np.stack([p.world_joints for p in people]).astype(np.float64)  # (P, J, 3)
        size = np.array([size_of(p) for p in people])
        if not floor_known:
            soles = np.minimum(world[:, ANKLE, 1] - ANKLE_HEIGHT * size[:, None],
                               world[:, TOE, 1] - TOE_HEIGHT * size[:, None])  # fmt: skip
            world[..., 1] -= soles.min(axis=1)[:, None]
        world = self._settle_roots(people, states, world, dt, t_us)
        world = self._ground(states, world, size, dt)
        ankles, toes = world[:, ANKLE], world[:, TOE]  # (P, 2, 3)
        size2 = np.repeat(size, 2)
        height = sole_heights(ankles.reshape(-1, 3), toes.reshape(-1, 3), size2).reshape(-1, 2)
        speed = np.zeros((len(people), 2))
        for i, s in enumerate(states):
            if s.last_fit is not None and dt[i] > 0:
                # The feet's motion relative to the root, plus the root's smoothed velocity:
                # the root's own jitter (its depth) is not taken for the feet's motion.
                step = (ankles[i] - world[i, :1]) - s.last_fit
                velocity = step / dt[i] + s.velocity
                speed[i] = np.linalg.norm(velocity[:, [0, 2]], axis=-1)
        prob = contact_probability(height.ravel(), speed.ravel(), opt).reshape(-1, 2)
        fitted, hinges = _fitted_hinges(people)
        self._step_states(states, world, height, speed, size, dt, hinges)
        theta: np.ndarray | None = None
        posed: Pose | None = None
        if opt.mode == "auto":
            world_out, theta, posed = self._lock(people, states, world, size, dt, height,
                                                 hinges, fitted)  # fmt: skip
        else:
            world_out = world
        quats = None if posed is None else posed.quaternions()
        out = []
        for i, (p, s) in enumerate(zip(people, states, strict=True)):
            s.last_fit = ankles[i] - world[i, :1]
            s.last_out = np.stack([world_out[i, ANKLE], world_out[i, TOE]])
            s.last_us = t_us
            solved = None if posed is None or quats is None else (quats[i], posed.local[i, 0])
            out.append(with_pose(p, world_out[i], None if theta is None else theta[i], plane,
                                  prob[i], s.state.copy(), solved))  # fmt: skip
        return out

    def _settle_roots(
        self, people: list[TrackedPerson], states: list[_Feet], world: np.ndarray,
        dt: np.ndarray, t_us: int,
    ) -> np.ndarray:  # fmt: skip
        """Root jumps over ``max_root_step`` taken into a decaying offset (module doc);
        returns the world joints (P, J, 3) with each person's offset applied."""
        opt = self.options
        for i, s in enumerate(states):
            root = world[i, 0]
            if s.last_root is not None and dt[i] > 0:
                # The offset decays, by at most settle_speed × dt a frame.
                n = float(np.linalg.norm(s.offset))
                if n > 0:
                    shrink = min(n * (1.0 - math.exp(-dt[i] / opt.settle_s)),
                                 opt.settle_speed * dt[i])  # fmt: skip
                    s.offset *= (n - shrink) / n
                moved = root + s.offset - s.last_root
                limit = max(opt.max_root_step, opt.max_speed * dt[i])
                if np.linalg.norm(moved[[0, 2]]) > limit or abs(moved[1]) > opt.max_root_rise:
                    s.offset = s.offset - moved  # continue from where it was
                    self.replacements += 1
                    s.state[:] = FREE  # the feet follow the new placement
            world[i] += s.offset
            if s.last_root is not None and dt[i] > 0:
                v = (world[i, 0] - s.last_root) / dt[i]
                v[1] = 0.0
                a = 1.0 - math.exp(-dt[i] / opt.velocity_s)
                s.velocity = s.velocity + a * (v - s.velocity)
            s.last_root = world[i, 0].copy()
        return world

    def _ground(
        self, states: list[_Feet], world: np.ndarray, size: np.ndarray, dt: np.ndarray
    ) -> np.ndarray:
        """Bodies placed into the floor, or floating over it for longer than a jump, moved
        onto it (module doc): each track's vertical correction follows −(lowest sole's
        height) through a low-pass (``sink_s`` below the floor, ``float_s`` above
        ``float_height``; 0 in between). Returns the world joints (P, J, 3) moved."""
        opt = self.options
        if opt.mode == "off":
            return world
        soles = np.minimum(world[:, ANKLE, 1] - ANKLE_HEIGHT * size[:, None],
                           world[:, TOE, 1] - TOE_HEIGHT * size[:, None]).min(axis=1)  # fmt: skip
        world = world.copy()
        for i, s in enumerate(states):
            low = soles[i] + s.lift
            if low < 0.0:
                target, tau = s.lift - low, opt.sink_s
            elif low > opt.float_height * size[i]:
                target, tau = s.lift - low, opt.float_s
            else:
                target, tau = s.lift, opt.float_s
            a = 1.0 - math.exp(-dt[i] / tau) if dt[i] > 0 else 1.0
            s.lift = float(s.lift + a * (target - s.lift))
            world[i, :, 1] += s.lift
        return world

    def _step_states(
        self, states: list[_Feet], world: np.ndarray, height: np.ndarray, speed: np.ndarray,
        size: np.ndarray, dt: np.ndarray, hinges: np.ndarray,
    ) -> None:  # fmt: skip
        """The feet's state machine (module doc), in place on each track's state; hinges
        (P, 2, 3): the fitted knees' hinge axes, world."""
        opt = self.options
        for i, s in enumerate(states):
            h, v, k = height[i], speed[i], size[i]
            ankles, toes, hips = world[i, ANKLE], world[i, TOE], world[i, HIP]
            lower = np.array([h[0] <= h[1], h[1] < h[0]])
            body = float(np.linalg.norm(s.velocity))
            slow = max(opt.slow_speed, opt.slow_ratio * body)  # m/s: a foot this slow may stand
            fast = max(opt.fast_speed, opt.fast_ratio * body)  # a standing foot this fast swings
            for f in (0, 1):
                other = 1 - f
                if s.state[f] == PLANTED:
                    lifted = h[f] > opt.lift_height * k and h[f] - h[other] > opt.lift_margin * k
                    moved = np.linalg.norm((ankles[f] - s.anchor[f])[[0, 2]])
                    walked_on = moved > opt.release_distance * k and s.state[other] == PLANTED
                    # the fitted foot moves clearly faster than the body: it swings
                    swings = v[f] > fast and s.state[other] == PLANTED
                    if lifted or walked_on or swings:
                        self._begin_swing(s, f, s.anchor[f], s.anchor_toe[f], hips[f],
                                          hinges[i, f], k)  # fmt: skip
                elif s.state[f] == SWING:
                    s.progress[f] += dt[i] / opt.swing_s
                    if s.progress[f] >= 1.0:
                        s.progress[f] = 1.0  # arrived: it plants once the fitted foot is down
                        if abs(h[f]) > opt.support_height * k:
                            s.state[f] = FREE
                        elif v[f] < slow and (h[f] < opt.plant_height * k or lower[f]):
                            self._plant(
                                s,
                                f,
                                ankles[f] + self._lead(s, k, ankles[f], hips[f]),
                                hinges[i, f],
                                k,
                            )
                elif abs(h[f]) > opt.support_height * k:
                    pass  # far from the floor (a raised leg, or a body placed off it): as fitted
                elif h[f] < opt.plant_height * k and (lower[f] or v[f] < slow):
                    self._plant(s, f, ankles[f], hinges[i, f], k)
                else:
                    # Near the floor, moving, not standing: it steps (from where it was shown).
                    start, start_toe = (
                        (ankles[f], toes[f]) if s.last_out is None else s.last_out[:, f]
                    )
                    self._begin_swing(s, f, start, start_toe, hips[f], hinges[i, f], k)
            if not (s.state == PLANTED).any() and not (s.state == SWING).any():
                f = int(np.argmin(h))  # someone stands on something: the lower foot
                if abs(h[f]) < opt.support_height * k:
                    self._plant(s, f, ankles[f], hinges[i, f], k)

    def _begin_swing(
        self, s: _Feet, f: int, start: np.ndarray, start_toe: np.ndarray, hip: np.ndarray,
        hinge: np.ndarray, size: float,
    ) -> None:  # fmt: skip
        """Foot f steps from start (its ankle and toe, (3,) each, world), toward where the
        fitted foot goes (``_lock``)."""
        s.state[f] = SWING
        s.start[f], s.start_toe[f] = start, start_toe
        s.progress[f] = 0.0

    def _lead(self, s: _Feet, size: float, ankle: np.ndarray, hip: np.ndarray) -> np.ndarray:
        """(3,) how much farther ahead than its fitted place (ankle (3,)) a foot lands: a
        walker's foot lands ahead of its hip (3,) by about the body's speed × lead_s (at most
        max_lead × size); a fit whose feet stay under the body (small, far people) gets the
        difference, one whose feet step ahead by themselves gets none."""
        speed = float(np.linalg.norm(s.velocity))
        if speed < 1e-6:
            return np.zeros(3)
        forward = s.velocity / speed
        want = min(speed * self.options.lead_s, self.options.max_lead * size)
        ahead = float((ankle - hip) @ forward)
        return np.asarray(forward * max(want - ahead, 0.0))

    @staticmethod
    def _plant(s: _Feet, f: int, ankle: np.ndarray, hinge: np.ndarray, size: float) -> None:
        """Foot f plants at ankle (3,) world, flat on the floor: the ankle at its flat height,
        the toe ahead of it where the knee points (⊥ the knee's hinge, level), the hinge kept
        for the stance."""
        s.state[f] = PLANTED
        s.anchor[f] = [ankle[0], ANKLE_HEIGHT * size, ankle[2]]
        s.hinge[f] = level(hinge)
        s.anchor_toe[f] = s.anchor[f] + flat_foot(hinge, s.toe_length)

    def _lock(
        self, people: list[TrackedPerson], states: list[_Feet], world: np.ndarray,
        size: np.ndarray, dt: np.ndarray, heights: np.ndarray, hinges: np.ndarray,
        fitted: Pose,
    ) -> tuple[np.ndarray, np.ndarray, Pose | None]:  # fmt: skip
        """Targets of the planted and swinging feet, the pelvis lowered where a planted foot
        is out of reach (feet then released), two-bone IK and the ankle's aim, θ written back
        and the skeleton posed again. Returns world joints (P, J, 3) and θ (P, D)."""
        opt = self.options
        p = len(people)
        theta = np.stack([q.dofs for q in people]).astype(np.float64)
        offsets = np.stack([q.bone_offsets for q in people]).astype(np.float64)
        thigh = np.linalg.norm(offsets[:, KNEE], axis=-1)  # (P, 2)
        shin = np.linalg.norm(offsets[:, ANKLE], axis=-1)
        target = world[:, ANKLE].copy()
        target_toe = world[:, TOE].copy()
        active = np.zeros((p, 2), bool)
        for i, s in enumerate(states):
            for f in (0, 1):
                if s.state[f] == PLANTED:
                    target[i, f], target_toe[i, f] = s.anchor[f], s.anchor_toe[f]
                    active[i, f] = True
                elif s.state[f] == SWING:
                    k = size[i]
                    lift = np.array([opt.swing_lift * k])
                    prog = np.array([s.progress[f]])
                    # Toward where the fitted foot is now, ahead by the lead, on the floor.
                    land = world[i, ANKLE[f]] + self._lead(
                        s, k, world[i, ANKLE[f]], world[i, HIP[f]]
                    )
                    fit_toe = world[i, TOE[f]] - world[i, ANKLE[f]]
                    # On the floor where the fitted foot is down, as fitted where it is up.
                    band = (opt.support_height - opt.plant_height) * k
                    down = float(np.clip((opt.support_height * k - heights[i, f]) / band, 0, 1))
                    land[1] += down * (ANKLE_HEIGHT * k - land[1])
                    land_toe = fit_toe + down * (flat_foot(hinges[i, f], s.toe_length) - fit_toe)
                    target[i, f] = swing_point(s.start[f][None], land[None], prog, lift)[0]
                    start_toe = s.start_toe[f] - s.start[f]  # the foot turns on the way
                    ease = float(smoothstep(prog)[0])
                    target_toe[i, f] = target[i, f] + start_toe + ease * (land_toe - start_toe)
                    active[i, f] = True
        # The pelvis lowered so that every planted foot is in reach; those still out of reach
        # (or needing more than max_drop) are released.
        hips = world[:, HIP]
        reach = (thigh + shin) * opt.reach
        horiz = np.linalg.norm((target - hips)[..., [0, 2]], axis=-1)
        vert = hips[..., 1] - target[..., 1]
        need = vert - np.sqrt(np.maximum(reach**2 - horiz**2, 0.0))
        planted = np.array([[s.state[f] == PLANTED for f in (0, 1)] for s in states])
        rise = np.linalg.norm(target - hips, axis=-1) > reach  # out of reach, and not by lowering
        far = planted & (
            (horiz >= reach) | (need > opt.max_drop * size[:, None]) | (rise & (need <= 0))
        )
        for i, f in zip(*np.nonzero(far), strict=True):
            s = states[i]
            # from where it was shown (the anchor is out of reach)
            start, toe = (s.anchor[f], s.anchor_toe[f]) if s.last_out is None else s.last_out[:, f]
            self._begin_swing(s, int(f), start, toe, hips[i, f], hinges[i, f], size[i])
            target[i, f], target_toe[i, f] = s.start[f], s.start_toe[f]
        drop = np.max(np.where(planted & ~far, np.maximum(need, 0.0), 0.0), axis=1)
        for i, s in enumerate(states):
            # The lowering follows what the planted feet need through a low-pass of
            # drop_s seconds (rising and easing off alike), so the body does not bob.
            a = 1.0 - math.exp(-dt[i] / opt.drop_s) if dt[i] > 0 else 1.0
            s.drop = float(max(s.drop + a * (drop[i] - s.drop), drop[i]))  # never short
            drop[i] = s.drop
        world = world.copy()
        world[..., 1] -= drop[:, None]
        rows, feet = np.nonzero(active)
        if not len(rows):
            return world, theta, None
        # A planted foot's knee keeps the hinge it planted with (its toe stays ahead of it).
        hinge = np.stack([s.hinge for s in states])[rows, feet]
        held = planted[rows, feet] & ~far[rows, feet]
        hinge = np.where(held[:, None], hinge, np.nan)  # swinging: the fitted knee's
        return solve_legs(people, world, theta, offsets, rows, feet, target[rows, feet],
                          target_toe[rows, feet], thigh[rows, feet], shin[rows, feet], hinge,
                          fitted)  # fmt: skip


def solve_legs(
    people: list[TrackedPerson], world: np.ndarray, theta: np.ndarray, offsets: np.ndarray,
    rows: np.ndarray, feet: np.ndarray, target: np.ndarray, target_toe: np.ndarray,
    thigh: np.ndarray, shin: np.ndarray, hinge: np.ndarray, pose: Pose | None = None,
) -> tuple[np.ndarray, np.ndarray, Pose]:  # fmt: skip
    """IK of the legs (rows, feet) onto their ankle and toe targets (F, 3) world, each
    knee's hinge near ``hinge`` (F, 3) world (NaN: the fitted knee's): θ's hip, knee and
    ankle angles, then forward kinematics of everyone, each posed about its root in
    ``world`` (P, J, 3). pose: the forward kinematics of θ as given, where the caller has
    it. Returns world joints (P, J, 3), θ (P, D) and the forward kinematics of that θ."""
    # Work in each person's root frame: world = R_root_world · (camera pose − root) + root.
    # The fitted camera-frame pose gives the pelvis's rotation G_p (camera frame) and the
    # person's world ← camera rotation M (from the world joints of two frames' worth of
    # the same skeleton: M = W · C⁻¹ with the root's world and camera rotations).
    pose = forward_kinematics(theta, offsets) if pose is None else pose
    m = np.stack([world_from_camera(q) for q in people])  # (P, 3, 3)
    mr = m[rows]
    hip = world[rows, HIP[feet]]
    fitted = np.einsum("fab,fb->fa", mr, pose.world[rows, HIP[feet]][..., 0])  # world
    own = np.isfinite(hinge[:, 0])
    hinge = np.where(own[:, None], hinge, fitted)
    hinge[own] *= np.sign(np.sum(hinge[own] * fitted[own], -1, keepdims=True) + 1e-12)
    # A kept hinge holds a planted foot's heading (hinge × up): the leg's plane holds it.
    heading = np.where(own[:, None], np.cross(hinge, np.array([0.0, 1.0, 0.0])), np.nan)
    frame_w, bend, reached = two_bone_ik(hip, hinge, target, thigh, shin, heading)
    # The thigh's frame in the camera frame, then relative to the pelvis: the hip's local
    # rotation (its Euler angles: θ's hip DOFs).
    frame_c = np.einsum("fba,fbc->fac", mr, frame_w)  # Mᵀ · frame
    g_pelvis = pose.world[rows, 0]
    local_hip = np.einsum("fba,fbc->fac", g_pelvis, frame_c)
    theta[rows[:, None], _DOF["hip"][feet]] = matrix_to_euler(local_hip)
    theta[rows, _DOF["knee"][feet]] = bend
    # The ankle aims the foot at the toe target, in the shin's frame.
    g_hip = np.einsum("fab,fbc->fac", g_pelvis, euler_to_matrix(matrix_to_euler(local_hip)))
    knee_angles = np.zeros((len(rows), 3))
    knee_angles[:, 0] = theta[rows, _DOF["knee"][feet]]
    g_shin = g_hip @ euler_to_matrix(knee_angles)
    # The foot can only turn in the leg's plane (the ankle's angles): the toe's direction in it.
    toe_dir = target_toe - reached
    toe_dir -= np.sum(toe_dir * frame_w[..., 0], -1, keepdims=True) * frame_w[..., 0]
    toe_dir_c = np.einsum("fba,fb->fa", mr, toe_dir)
    shin_local = np.einsum("fba,fb->fa", g_shin, toe_dir_c)
    theta[rows[:, None], _DOF["ankle"][feet]] = aim_ankle(shin_local)
    # The knee within its hinge's range; the hip's and ankle's angles as solved (their limits
    # are the fit's prior: the solution bends the knee the right way and keeps the hinge).
    knee = _DOF["knee"]
    theta[:, knee] = clip_to_limits(theta)[:, knee]
    solved = forward_kinematics(theta, offsets)
    posed = solved.positions  # camera frame, root as before
    out = world.copy()
    touched = np.unique(rows)
    rel = posed[touched] - posed[touched, :1]
    out[touched] = world[touched, :1] + np.einsum("pab,pjb->pja", m[touched], rel)
    return out, theta, solved


def level(hinge: np.ndarray) -> np.ndarray:
    """A knee's hinge axis (3,) made level (y = 0) and unit; the x axis if it is vertical."""
    level = np.array([hinge[0], 0.0, hinge[2]])
    n = np.linalg.norm(level)
    return level / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])


def flat_foot(hinge: np.ndarray, toe_length: float) -> np.ndarray:
    """(3,) ankle → toe of a flat foot (the rest foot's pitch: the toe below the ankle by 0.06
    of 0.15) of that length (metres), pointing where a knee with this hinge (3,) points
    (hinge × up)."""
    ahead = np.cross(level(hinge), np.array([0.0, 1.0, 0.0]))
    return np.asarray(toe_length * (ahead * -_TOE_REST[2] - np.array([0.0, _TOE_REST[1], 0.0])))


def _fitted_hinges(people: list[TrackedPerson]) -> tuple[Pose, np.ndarray]:
    """The fitted poses' forward kinematics, and their knees' hinge axes (the hips' x axes)
    (P, 2, 3), world frame."""
    theta = np.stack([p.dofs for p in people]).astype(np.float64)
    offsets = np.stack([p.bone_offsets for p in people]).astype(np.float64)
    pose = forward_kinematics(theta, offsets)
    g = pose.world[:, HIP][..., 0]  # (P, 2, 3) camera frame
    m = np.stack([world_from_camera(p) for p in people])
    return pose, np.asarray(np.einsum("pab,pfb->pfa", m, g))


def toe_length(person: TrackedPerson) -> float:
    """The person's foot, ankle to toe (metres; left and right averaged)."""
    return float(np.mean(np.linalg.norm(person.bone_offsets[TOE], axis=-1)))


def size_of(person: TrackedPerson) -> float:
    """A person's size against the rest skeleton (their leg length / the rest leg's)."""
    legs = np.linalg.norm(person.bone_offsets[KNEE], axis=-1) + np.linalg.norm(
        person.bone_offsets[ANKLE], axis=-1
    )
    return float(np.mean(legs) / _REST_LEG) if np.all(legs > 0) else 1.0


def world_from_camera(person: TrackedPerson) -> np.ndarray:
    """(3, 3) the rotation taking this person's camera-frame vectors to the world frame: its
    root's world rotation times the inverse of its camera-frame one."""
    w = quaternion_matrix(np.asarray(person.world_root_rotation, np.float64))
    c = quaternion_matrix(np.asarray(person.rotations[0], np.float64))
    return np.asarray(w @ c.T)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """A unit quaternion (4,) x, y, z, w → its rotation matrix (3, 3) (normalised first)."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def with_pose(
    person: TrackedPerson, world: np.ndarray, theta: np.ndarray | None, plane: GroundPlane,
    probability: np.ndarray, state: np.ndarray,
    solved: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrackedPerson:  # fmt: skip
    """The person with its world joints (J, 3), θ (None: unchanged) and contacts replaced,
    the camera-frame joints, root and rotations made to agree. solved: θ's rotations (J, 4)
    and its root's local rotation (3, 3), where the caller posed everyone at once."""
    if theta is None and np.array_equal(world, person.world_joints):
        return replace(person, contacts=probability, contact_state=state)
    m = world_from_camera(person)
    camera = (world - world[:1]) @ m + _camera_root(world[0], plane)
    rotations, world_q = person.rotations, person.world_root_rotation
    dofs = person.dofs.copy()
    if theta is not None:
        from scipy.spatial.transform import Rotation

        if solved is None:
            pose = forward_kinematics(theta[None], person.bone_offsets[None])
            solved = (pose.quaternions()[0], pose.local[0, 0])
        rotations = solved[0]
        world_q = Rotation.from_matrix(m @ solved[1]).as_quat(canonical=True)
        dofs = theta.copy()
    dofs[0:3] = camera[0]
    return replace(
        person, joints_3d=camera, rotations=rotations, root_position=camera[0].copy(),
        dofs=dofs, world_joints=world, world_root_position=world[0].copy(),
        world_root_rotation=world_q, contacts=probability, contact_state=state,
    )  # fmt: skip


def _camera_root(root_world: np.ndarray, plane: GroundPlane) -> np.ndarray:
    """A world point (3,) in the camera frame."""
    return np.asarray(plane.world_rotation.T @ (root_world - plane.camera_position))
