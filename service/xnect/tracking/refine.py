"""A clip's motion refined with the whole clip in view (``xnect process``, clip jobs): what a
live stream cannot do, since it may only look back.

After Stage III and the foot lock (``contacts.FootLock``) have run over the clip, per track
and per run of consecutive frames:

1. **Zero-phase smoothing** of the fitted pose: θ's angles (unwrapped) and the world root
   (as the foot lock placed it: on the floor, re-placements spread; a root height that jumps
   for less than ``spike_s`` takes its running median, ``despike``) through a Gaussian of
   ``smooth_s`` seconds, forward and backward alike (no lag). A clip's Stage III runs with
   its 1€ input filters off (``worker.stage3.Stage3Tracker(record=True)``), so this smoothing
   is the only one: the fit's feet, and the contacts found from them, are not late (the
   1€-filtered fit lagged the synthetic walkers' truth by 2–3 frames at 30 fps).
2. **The gait** (``gait_states``): the stride advances with the distance walked (a walker's
   stride at each speed, ``stride_length``), each foot standing for ``duty`` of it, the
   right half a stride after the left, the stride's start the one that best matches how far
   ahead of its hip each fitted foot is; standing still, both feet stand; a foot raised off
   the floor is free. Each stance stands at one place, the median of the pose's own ankle over
   it, moved as little as needed for the hip to reach it throughout (``reachable``; a stance
   the body walks on beyond reach ends there); between two stances the foot moves on one
   minimum-jerk path from the first place to the next, raised by ``contacts.swing_point``'s
   lift (``swing_lift``, at most half the step's length), and turns from the first foot's
   heading to the next's. Where the fitted legs walk for themselves (their feet stand still
   in turn: ``own_stances``), each foot's stances are where its own ankle is slower than the
   body. (Live, the foot lock decides from the frames so far, and steers a swing toward
   where the fitted foot is now: the target moves as the fit does.)
3. **Reach**: the pelvis lowered where a planted foot is beyond the leg's reach (the need per
   frame, spread by a sliding maximum of ``drop_spread_s`` and smoothed the same way), then the
   legs solved onto the feet (``contacts.solve_legs``: two-bone IK and the ankle's aim, written
   back into θ), the skeleton posed again.

Frames before a track's first stance and after its last, and gaps in which a foot is free
(raised off the floor), keep the smoothed pose's own feet.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d, median_filter

from xnect.tracking.camera import GroundPlane
from xnect.tracking.contacts import (
    ANKLE,
    ANKLE_HEIGHT,
    FREE,
    HIP,
    KNEE,
    PLANTED,
    SWING,
    TOE,
    TOE_HEIGHT,
    FootLockOptions,
    flat_foot,
    level,
    size_of,
    smoothstep,
    solve_legs,
    swing_point,
    toe_length,
    with_pose,
    world_from_camera,
)
from xnect.tracking.kinematics import NUM_DOFS, forward_kinematics
from xnect.tracking.tracker import TrackedPerson

_ANGLES = slice(3, NUM_DOFS)  # θ's rotations (the root's translation comes from the world)


@dataclass(frozen=True)
class RefineOptions:
    """smooth_s: σ of the zero-phase Gaussian on the pose and the root (seconds; 0: none).
    swing_lift: the highest a foot is raised between two stances (metres at size 1; at most
    half the step). drop_spread_s: the pelvis's lowering holds for this long around a frame
    that needs it (seconds). duty: the share of its stride a walker's foot stands.
    stand_speed: m/s under which a walker stands on both feet. stride_scales: the walker's
    stride is ``stride_length`` times the one of these that fits the fitted legs best.
    spike_s / spike_m: a root height farther than spike_m metres from its median over
    ± spike_s seconds is a fit's glitch and takes that median (``despike``). jump_s: a body
    floating over the floor for longer than this is put on it (``ground_shift``; under it, at
    once). feet: the foot lock's settings (reach, heights)."""

    smooth_s: float = 0.08
    swing_lift: float = 0.1
    drop_spread_s: float = 0.15
    duty: float = 0.6
    stand_speed: float = 0.15
    stride_scales: tuple[float, ...] = (0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.17, 1.25)
    spike_s: float = 1.0
    spike_m: float = 0.2
    jump_s: float = 0.5
    feet: FootLockOptions = field(default_factory=FootLockOptions)


def _runs(frames: np.ndarray) -> list[np.ndarray]:
    """Sorted frame indices (N,) → runs of consecutive ones (each an array of positions)."""
    cut = np.flatnonzero(np.diff(frames) != 1) + 1
    return np.split(np.arange(len(frames)), cut)


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """x (N, ...) smoothed along axis 0 by a zero-phase Gaussian of sigma frames."""
    if sigma <= 0 or len(x) < 2:
        return x.copy()
    return np.asarray(gaussian_filter1d(x, sigma, axis=0, mode="nearest"))


def despike(x: np.ndarray, half: int, limit: float, frames: np.ndarray | None = None) -> np.ndarray:
    """x (N,) with the values farther than ``limit`` from the median of those within ``half``
    frames either side replaced by that median (a Hampel filter: a brief jump is taken out, a
    lasting change — sitting down — is followed within ``half`` frames). frames (N,): the
    values' frame numbers, where some frames are missing (default 0 … N−1)."""
    if half < 1 or len(x) < 3:
        return x.copy()
    if frames is None:
        med = median_filter(x, size=2 * half + 1, mode="nearest")
    else:
        lo = np.searchsorted(frames, frames - half, side="left")
        hi = np.searchsorted(frames, frames + half, side="right")
        med = np.array([np.median(x[a:b]) for a, b in zip(lo, hi, strict=True)])
    return np.asarray(np.where(np.abs(x - med) > limit, med, x))


def ground_shift(lowest: np.ndarray, root: np.ndarray, jump: int, tolerance: float) -> np.ndarray:
    """How far (N,) metres to move a body up (+) or down (−) so that its lowest sole (N,)
    metres above the floor is on it: when it is under the floor, up to where its root (N,)
    heights stand usually (their median: a fit whose legs reach too far down keeps its
    pelvis, the legs are solved onto the floor later), and when it floats more than
    ``tolerance`` above it for longer than ``jump`` frames (a jump is shorter)."""
    usual = float(np.median(root))
    shift = np.where(lowest < 0.0, np.minimum(-lowest, np.maximum(usual - root, 0.0)), 0.0)
    floats = np.concatenate([[False], lowest > tolerance, [False]])
    edges = np.flatnonzero(np.diff(floats.astype(np.int8)))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if b - a > jump:
            shift[a:b] = -lowest[a:b]
    return np.asarray(shift)


def _stances(state: np.ndarray) -> list[tuple[int, int]]:
    """(N,) foot states → [(first, last)] of each run of PLANTED frames."""
    planted = np.concatenate([[False], state == PLANTED, [False]])
    edges = np.flatnonzero(np.diff(planted.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def stride_length(speed: np.ndarray, size: float) -> np.ndarray:
    """A walker's stride (two steps), metres, at each speed (m/s) and size: 0.55 + 0.7 v
    (about 1.4 m at 1.2 m/s, 0.95 m at 0.6 m/s), within 0.5–1.6, × size."""
    return np.asarray(np.clip(0.55 + 0.7 * speed, 0.5, 1.6) * size)


def own_stances(
    state: np.ndarray,
    ankles: np.ndarray,
    root: np.ndarray,
    fps: float,
    ratio: float = 1.0,
    window: int = 5,
) -> np.ndarray:
    """The gait's states (N, 2) with each foot's stances where the fitted foot itself stands:
    where the pose's own ankle (N, 2, 3) is slow over the floor against the body's (root
    (N, 3)) speed (``ratio`` × it, the slow frames' runs cleaned by a ``window``-frame
    median), when that tells stance from swing: a fit whose legs walk has 30–75 % of its
    moving frames' feet slow and almost never neither foot (under 8 %: one stands while the
    other swings); one whose feet only follow the body (vtest.avi's small far people: 10–50 %
    of frames with neither) keeps the gait's states."""
    if len(state) < 5:
        return state
    vel = np.gradient(ankles[..., [0, 2]], axis=0) * fps  # (N, 2, 2)
    speed = np.linalg.norm(vel, axis=-1)  # (N, 2)
    body = np.linalg.norm(np.gradient(root[:, [0, 2]], axis=0) * fps, axis=-1)  # (N,)
    moving = body > 0.3
    if moving.sum() < 10:
        return state
    slow = speed < ratio * body[:, None]
    slow = median_filter(slow.astype(np.int8), size=(window, 1), mode="nearest").astype(bool)
    share = slow[moving].mean()
    neither = (~slow[moving]).all(axis=1).mean()  # a walker stands on a foot: rarely neither
    if not (0.3 <= share <= 0.75 and neither < 0.08):
        return state
    out = state.copy()
    walk = moving[:, None] & (state != FREE)
    out[walk] = np.where(slow[walk], PLANTED, SWING)
    return out


def gait_template(phase: np.ndarray, duty: float) -> np.ndarray:
    """How far ahead of its hip a walker's foot is (−1 … 1) at each point of its stride
    (phase in [0, 1): the foot lands at 0, ahead, the hip passes over it, it lifts at
    ``duty``, behind, and swings forward again)."""
    p = np.mod(phase, 1.0)
    stance = 1.0 - 2.0 * p / duty
    swing = -1.0 + 2.0 * (p - duty) / (1.0 - duty)
    return np.asarray(np.where(p < duty, stance, swing))


def gait_states(
    root: np.ndarray, hips: np.ndarray, ankles: np.ndarray, soles: np.ndarray, fps: float,
    size: float, options: RefineOptions,
) -> np.ndarray:  # fmt: skip
    """Which foot stands, frame by frame (N, 2) (``PLANTED``, ``SWING``, ``FREE``), of a walker
    whose root (N, 3), hips and ankles (N, 2, 3) (world, smoothed) and soles' heights (N, 2)
    are known over the clip.

    The stride advances with the distance walked (``stride_length`` at each speed, times one of
    ``stride_scales``); each foot stands for ``duty`` of its stride, the right half a stride
    after the left; the scale and the stride's start are the ones whose template
    (``gait_template``) best matches how far ahead of its hip each fitted foot is (a fit whose
    legs walk sets it; one whose legs do not leaves it free). Frames slower than ``stand_speed``
    stand on both feet; a foot whose fitted sole is more than ``feet.support_height`` off the
    floor is free (as fitted)."""
    n = len(root)
    velocity = np.gradient(root[:, [0, 2]], axis=0) * fps if n > 1 else np.zeros((n, 2))
    speed = np.linalg.norm(velocity, axis=1)
    moving = speed > options.stand_speed
    heading = np.where(moving[:, None], velocity / np.maximum(speed, 1e-9)[:, None], np.nan)
    if moving.any():  # carried over the frames that stand still
        idx = np.where(moving, np.arange(n), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(moving))
        idx[:first] = first
        heading = heading[idx]
    else:
        heading = np.tile([0.0, 1.0], (n, 1))
    phase = np.cumsum(np.where(moving, speed / stride_length(speed, size), 0.0)) / fps
    ahead = np.einsum("nfa,na->nf", (ankles - hips)[..., [0, 2]], heading)  # (N, 2) metres
    w = moving[:, None].astype(float)
    sides = np.array([0.0, 0.5])  # the right foot half a stride after the left
    best, stride = -np.inf, np.mod(phase[:, None] + sides, 1.0)
    for scale in options.stride_scales:  # the walker's own stride, near the usual one
        for start in np.linspace(0.0, 1.0, 48, endpoint=False):
            at = np.mod(phase[:, None] / scale + start + sides, 1.0)
            fit = float(np.sum(w * ahead * gait_template(at, options.duty)))
            if fit > best:
                best, stride = fit, at
    state = np.where((stride < options.duty) | ~moving[:, None], PLANTED, SWING)
    return np.where(np.abs(soles) > options.feet.support_height * size, FREE, state)


def reachable(
    anchor: np.ndarray, hips: np.ndarray, reach: np.ndarray, drop: float, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """A stance's ankle place (3,) moved over the floor as little as it can so that the hips
    (N, 3) of its frames, lowered by up to ``drop`` metres, reach it (legs of ``reach`` (N,)
    metres): alternating projections onto the discs about each hip. Returns the place and
    which frames (N,) reach it."""
    a = anchor.copy()
    vert = np.maximum(hips[:, 1] - a[1] - drop, 0.0)
    radius = np.sqrt(np.maximum(reach**2 - vert**2, 0.0))  # (N,) over the floor
    for _ in range(iterations):
        off = a[[0, 2]] - hips[:, [0, 2]]
        dist = np.linalg.norm(off, axis=1)
        over = dist > radius
        if not over.any():
            break
        fix = (off[over] * ((radius[over] / np.maximum(dist[over], 1e-9)) - 1.0)[:, None]).mean(0)
        a[[0, 2]] += fix
    ok = np.linalg.norm(a[[0, 2]] - hips[:, [0, 2]], axis=1) <= radius + 0.01
    return a, ok


def foot_targets(
    state: np.ndarray, ankles: np.ndarray, toes: np.ndarray, hinges: np.ndarray,
    size: float, lift: float, foot: float, hips: np.ndarray, reach: np.ndarray, drop: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One foot over a run of N frames: its states (N,), where the foot lock held its ankle
    and toe (N, 3) and its knee's hinge (N, 3), world, the person's size and the foot's length
    (m), its hip (N, 3) and the leg's reach (N,) (m; the pelvis may drop by ``drop`` m) → ankle
    and toe targets (N, 3) (NaN: none),
    the hinge to keep (N, 3) (NaN: the pose's own) and whether it is planted (N,) (module doc,
    step 2)."""
    n = len(state)
    target = np.full((n, 3), np.nan)
    target_toe = np.full((n, 3), np.nan)
    hinge = np.full((n, 3), np.nan)
    state = state.copy()
    stances = []
    for a, b in _stances(state):  # each stance's place within reach of all its frames' hips
        place = np.median(ankles[a : b + 1], axis=0)
        place[1] = ANKLE_HEIGHT * size  # flat on the floor
        ankle, ok = reachable(place, hips[a : b + 1], reach[a : b + 1], drop)
        if not ok.all():  # the body walked on beyond the leg's reach: the foot lifts there
            last = a + int(np.flatnonzero(ok)[-1]) if ok.any() else a - 1
            state[last + 1 : b + 1] = SWING
            if last < a:
                continue
            b = last
        stances.append((a, b, ankle))
    places = []
    for a, b, ankle in stances:
        h = level(np.median(hinges[a : b + 1], axis=0))
        toe = ankle + flat_foot(h, foot)
        target[a : b + 1], target_toe[a : b + 1], hinge[a : b + 1] = ankle, toe, h
        places.append((ankle, toe - ankle, h))
    for (_, b0, _), (a1, _, _), (p0, t0, _), (p1, t1, _) in zip(
        stances, stances[1:], places, places[1:], strict=False
    ):
        gap = np.arange(b0 + 1, a1)
        if not len(gap) or not np.all(state[gap] == SWING):
            continue
        s = (gap - b0) / (a1 - b0)
        step = float(np.linalg.norm((p1 - p0)[[0, 2]]))
        height = np.full(len(gap), min(lift * size, 0.5 * step))
        target[gap] = swing_point(np.tile(p0, (len(gap), 1)), np.tile(p1, (len(gap), 1)), s,
                                  height)  # fmt: skip
        turn = smoothstep(s)[:, None]
        target_toe[gap] = target[gap] + t0 + turn * (t1 - t0)
    # Other swinging frames (before the first stance, after the last, beside a free one): the
    # pose's own foot, not under the floor.
    rest = (state == SWING) & ~np.isfinite(target[:, 0])
    target[rest], target_toe[rest] = ankles[rest], toes[rest]
    target[:, 1] = np.maximum(target[:, 1], ANKLE_HEIGHT * size)
    target_toe[:, 1] = np.maximum(target_toe[:, 1], TOE_HEIGHT * size)
    return target, target_toe, hinge, state == PLANTED


def refine_clip(
    fitted: Sequence[Sequence[TrackedPerson]],
    locked: Sequence[Sequence[TrackedPerson]],
    fps: float,
    planes: Sequence[GroundPlane],
    options: RefineOptions = RefineOptions(),
) -> list[list[TrackedPerson]]:
    """A clip's tracked people (``fitted``: Stage III's, ``locked``: after the foot lock, the
    same people frame by frame) → the people refined (module doc), frame by frame in the same
    order. planes: each frame's floor."""
    if len(fitted) != len(locked) or len(planes) != len(fitted):
        raise ValueError(
            f"refine_clip: expected as many frames of fitted, locked and planes, got "
            f"{len(fitted)}, {len(locked)}, {len(planes)}"
        )
    out: list[list[TrackedPerson]] = [list(f) for f in locked]
    where: dict[int, list[tuple[int, int]]] = {}
    for i, people in enumerate(locked):
        for k, p in enumerate(people):
            where.setdefault(p.id, []).append((i, k))
    for seen in where.values():
        frames = np.array([i for i, _ in seen])
        # The root's height without its brief jumps, over the whole track (its runs apart by a
        # few unseen frames are one walk for this)
        heights = np.array([locked[i][k].world_joints[0, 1] for i, k in seen])
        heights = despike(heights, round(options.spike_s * fps), options.spike_m, frames)
        for run in _runs(frames):
            at = [seen[r] for r in run]
            refined = _refine_run([fitted[i][k] for i, k in at], [locked[i][k] for i, k in at],
                                  [planes[i] for i, _ in at], fps, options,
                                  heights[run])  # fmt: skip
            for (i, k), person in zip(at, refined, strict=True):
                out[i][k] = person
    return out


def _refine_run(
    fitted: list[TrackedPerson], locked: list[TrackedPerson], planes: list[GroundPlane],
    fps: float, options: RefineOptions, heights: np.ndarray,
) -> list[TrackedPerson]:  # fmt: skip
    """One track's consecutive frames (module doc, steps 1–3); heights (N,): its root's
    heights, despiked over the whole track."""
    sigma = options.smooth_s * fps
    theta = np.stack([p.dofs for p in fitted]).astype(np.float64)
    theta[:, _ANGLES] = _smooth(np.unwrap(theta[:, _ANGLES], axis=0), sigma)
    # One skeleton over the run (the median of its frames' bones: the size the floor gave it
    # can move a little from frame to frame)
    offsets = np.stack([p.bone_offsets for p in fitted]).astype(np.float64)
    offsets = np.broadcast_to(np.median(offsets, axis=0), offsets.shape).copy()
    root = np.stack([p.world_joints[0] for p in locked]).astype(np.float64)
    root[:, 1] = heights
    root = _smooth(root, sigma)
    m = np.stack([world_from_camera(p) for p in fitted])  # (N, 3, 3)
    pose = forward_kinematics(theta, offsets)  # θ as smoothed: posed once for the run
    rel = pose.positions
    world = root[:, None] + np.einsum("nab,njb->nja", m, rel - rel[:, :1])
    # The feet: which stands when (the gait over the clip), placed where the pose put them.
    size = float(np.median([size_of(p) for p in fitted]))
    soles = np.minimum(
        world[:, ANKLE, 1] - ANKLE_HEIGHT * size, world[:, TOE, 1] - TOE_HEIGHT * size
    )
    shift = ground_shift(soles.min(axis=1), root[:, 1], round(options.jump_s * fps), 0.05 * size)
    shift = _smooth(shift, max(sigma, 1.0))
    root[:, 1] += shift
    world[..., 1] += shift[:, None]
    soles = soles + shift[:, None]
    state = gait_states(root, world[:, HIP], world[:, ANKLE], soles, fps, size, options)
    state = own_stances(state, world[:, ANKLE], root, fps)
    hinges = np.einsum("nab,nfb->nfa", m, pose.world[:, HIP][..., 0])  # (N, 2, 3) world
    foot = float(np.median([toe_length(p) for p in fitted]))
    thigh = np.linalg.norm(offsets[:, KNEE], axis=-1)
    shin = np.linalg.norm(offsets[:, ANKLE], axis=-1)
    reach = (thigh + shin) * options.feet.reach
    hips = world[:, HIP]
    targets = [foot_targets(state[:, f], world[:, ANKLE[f]], world[:, TOE[f]], hinges[:, f], size,
                            options.swing_lift, foot, hips[:, f], reach[:, f],
                            options.feet.max_drop * size) for f in (0, 1)]  # fmt: skip
    target = np.stack([t[0] for t in targets], axis=1)  # (N, 2, 3)
    target_toe = np.stack([t[1] for t in targets], axis=1)
    hinge = np.stack([t[2] for t in targets], axis=1)
    planted = np.stack([t[3] for t in targets], axis=1)  # (N, 2)
    # A walker is never in the air: where no stance holds (one the body walked on beyond
    # reach ended early), the lower foot comes down to the floor.
    sole = np.minimum(target[..., 1] - ANKLE_HEIGHT * size, target_toe[..., 1] - TOE_HEIGHT * size)
    air = ~planted.any(axis=1) & np.isfinite(sole).any(axis=1)
    lowest = np.min(np.where(np.isfinite(sole), sole, np.inf), axis=1)
    down = np.where(air, lowest, 0.0)[:, None]
    target[..., 1] -= down
    target_toe[..., 1] -= down
    # The pelvis lowered where a planted foot is out of reach (spread and smoothed).
    horiz = np.linalg.norm((target - hips)[..., [0, 2]], axis=-1)
    vert = hips[..., 1] - target[..., 1]
    need = np.where(planted, vert - np.sqrt(np.maximum(reach**2 - horiz**2, 0.0)), 0.0)
    # A hip above a straight leg standing on its foot comes down whatever that takes; beyond
    # that the pelvis bends the knees by at most max_drop.
    above = np.where(planted, np.maximum(vert - reach, 0.0), 0.0)
    need = np.minimum(np.nan_to_num(need), np.nan_to_num(above) + options.feet.max_drop * size)
    need = np.maximum(need, 0.0).max(axis=1)
    spread = max(1, round(options.drop_spread_s * fps))
    drop = _smooth(maximum_filter1d(need, 2 * spread + 1, mode="nearest"), max(sigma, 1.0))
    drop = np.maximum(drop, need)  # never short of what a planted foot needs
    world[..., 1] -= drop[:, None]
    active = np.isfinite(target[..., 0])
    rows, feet = np.nonzero(active)
    if len(rows):
        world, theta, pose = solve_legs(
            fitted, world, theta, offsets, rows, feet, target[rows, feet],
            target_toe[rows, feet], thigh[rows, feet], shin[rows, feet], hinge[rows, feet],
            pose,
        )  # fmt: skip
    quats = pose.quaternions()  # θ's, posed once for the whole run
    return [
        with_pose(
            replace(p, bone_offsets=offsets[k]),
            world[k],
            theta[k],
            planes[k],
            q.contacts,
            planted_state(state[k], planted[k]),
            (quats[k], pose.local[k, 0]),
        )
        for k, (p, q) in enumerate(zip(fitted, locked, strict=True))
    ]


def planted_state(state: np.ndarray, planted: np.ndarray) -> np.ndarray:
    """A frame's feet (2,): the gait's states, planted where a stance was kept (one the body
    walked on beyond reach ends early, ``foot_targets``)."""
    return np.where(planted, PLANTED, np.where(state == PLANTED, SWING, state))
