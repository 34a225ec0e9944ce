"""Kinematic skeleton fitting (paper section 5.3): θ of all people of a frame at once.

    E = w3D·E3D + w2D·E2D + wlim·Elim + wtemp·Etemp + wdepth·Edepth

E3D: root-relative posed skeleton vs the (filtered) per-frame 3D prediction, metres².
E2D: per-joint weight × confidence × squared pixel distance between the projection of the
     placed skeleton (root translation + scale × skeleton) and the (filtered) 2D prediction.
Elim: squared violation of the anatomical limits (radians²), limited DOFs only.
Etemp: ‖∇θ[t-1] − ∇θ[t]‖² = ‖θ[t] − 2θ[t-1] + θ[t-2]‖² (backward differences; ‖θ[t] − θ[t-1]‖²
     when only one previous frame exists).
Edepth: (root z[t] − root z[t-1])², metres². The paper writes a norm; the square keeps every
     term a least-squares residual so Gauss-Newton applies.

All terms are sums of squared residuals, so the minimiser is Levenberg-Marquardt (damped
Gauss-Newton) on the stacked residuals with the closed-form Jacobians of ``kinematics``,
batched over people (one (D, D) solve per person per iteration). Plain gradient descent (the
paper's choice) is kept as ``method="gd"`` for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS
from xnect.tracking import kernels
from xnect.tracking.camera import Camera
from xnect.tracking.kinematics import (
    DOF_AXIS,
    DOF_JOINT,
    DOF_LAYOUT,
    JOINT_DOFS,
    NUM_DOFS,
    euler_angles,
    forward_kinematics,
    matrix_to_euler,
)

_PARENTS = np.array(PARENTS, np.int64)


@dataclass(frozen=True)
class FitWeights:
    """The paper's term weights (3D in metres, 2D in pixels, angles in radians)."""

    w3d: float = 9e-1
    w2d: float = 1e-5
    wlim: float = 5e-1
    wtemp: float = 1e-7
    wdepth: float = 8e-6

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"FitWeights.{k}: expected a finite value >= 0, got {v}")


def _joint_weights_2d() -> np.ndarray:
    """(J,) relative 2D weights: lower limbs 1.7, elbows 1.5, wrists (and hands) 2.0, torso
    and everything else 1.0."""
    w = np.ones(NUM_JOINTS)
    for j, n in enumerate(JOINT_NAMES):
        if n.endswith(("_knee", "_ankle", "_toe")):
            w[j] = 1.7
        elif n.endswith("_elbow"):
            w[j] = 1.5
        elif n.endswith(("_wrist", "_hand")):
            w[j] = 2.0
    return w


JOINT_WEIGHTS_2D = _joint_weights_2d()


@dataclass(frozen=True)
class FitProblem:
    """Targets and fixed quantities of P people.

    offsets:    (P, J, 3) metres, the person's bone offsets (rest directions × bone lengths).
    scale:      (P,) size factor h (1 = the bone lengths as predicted).
    target_3d:  (P, J, 3) metres, root-relative 3D prediction (camera axes).
    weight_3d:  (P, J) ≥ 0, per-joint weight of E3D (0 for a missing prediction).
    target_2d:  (P, J, 2) pixels.
    weight_2d:  (P, J) ≥ 0, per-joint 2D weight × confidence.
    theta_prev, theta_prev2: (P, D) θ[t-1], θ[t-2]; has_prev, has_prev2: (P,) bool.
    """

    offsets: np.ndarray
    scale: np.ndarray
    target_3d: np.ndarray
    weight_3d: np.ndarray
    target_2d: np.ndarray
    weight_2d: np.ndarray
    theta_prev: np.ndarray
    theta_prev2: np.ndarray
    has_prev: np.ndarray
    has_prev2: np.ndarray

    def __post_init__(self) -> None:
        p = self.scale.shape[0]
        j, d = NUM_JOINTS, NUM_DOFS
        expected = {
            "offsets": (p, j, 3),
            "scale": (p,),
            "target_3d": (p, j, 3),
            "weight_3d": (p, j),
            "target_2d": (p, j, 2),
            "weight_2d": (p, j),
            "theta_prev": (p, d),
            "theta_prev2": (p, d),
            "has_prev": (p,),
            "has_prev2": (p,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"FitProblem.{name}: expected shape {shape}, got {got}")

    @property
    def size(self) -> int:
        return int(self.scale.shape[0])

    @classmethod
    def new(
        cls,
        offsets: np.ndarray,
        target_3d: np.ndarray,
        target_2d: np.ndarray,
        confidence: np.ndarray,
        scale: np.ndarray | None = None,
        theta_prev: np.ndarray | None = None,
        theta_prev2: np.ndarray | None = None,
        has_prev2: np.ndarray | None = None,
    ) -> FitProblem:
        """Build from predictions: E3D weight 1 on finite 3D joints, E2D weight = per-joint
        weight × confidence on finite 2D joints. Missing previous θ: no temporal terms;
        has_prev2 (P,) bool: which people's theta_prev2 is real (default: all when given)."""
        p = offsets.shape[0]
        ok3 = np.all(np.isfinite(target_3d), axis=-1)
        ok2 = np.all(np.isfinite(target_2d), axis=-1) & np.isfinite(confidence)
        zeros = np.zeros((p, NUM_DOFS))
        return cls(
            offsets=offsets,
            scale=np.ones(p) if scale is None else scale,
            target_3d=np.where(ok3[..., None], target_3d, 0.0),
            weight_3d=ok3.astype(np.float64),
            target_2d=np.where(ok2[..., None], target_2d, 0.0),
            weight_2d=np.where(ok2, np.clip(confidence, 0, 1), 0.0) * JOINT_WEIGHTS_2D,
            theta_prev=zeros if theta_prev is None else theta_prev,
            theta_prev2=zeros if theta_prev2 is None else theta_prev2,
            has_prev=np.full(p, theta_prev is not None),
            has_prev2=np.full(p, theta_prev2 is not None) if has_prev2 is None else has_prev2,
        )

    def select(self, idx: np.ndarray) -> FitProblem:
        return FitProblem(**{k: v[idx] for k, v in self.__dict__.items()})


@dataclass(frozen=True)
class FitResult:
    """theta: (P, D) fitted; energy: (P,) total; terms: name → (P,) weighted term values;
    grad_norm: (P,) norm of ∂E/∂θ where the normal equations were last formed; iterations:
    iterations run; rms_3d: (P,) metres, RMS distance between the fitted root-relative
    joints and the 3D prediction (the E3D residual, for recovery)."""

    theta: np.ndarray
    energy: np.ndarray
    terms: dict[str, np.ndarray]
    grad_norm: np.ndarray
    iterations: int
    rms_3d: np.ndarray | None = None


_ROOT_T = DOF_LAYOUT.kind == 0
_ROTATION = DOF_LAYOUT.kind == 1  # (D,) bool: the rotation DOFs
_ALL_DOFS = np.ones(NUM_DOFS, bool)
_LM_DEFAULTS = (1e-4, 1e-2, 1e-2)  # fit's tol, lam0, damping_floor
_ROOT_DOFS = np.arange(NUM_DOFS) < 6
_TZ = DOF_LAYOUT.index("root_tz")


@dataclass(frozen=True)
class _Eval:
    terms: dict[str, np.ndarray]  # name → (P,) weighted term values
    total: np.ndarray  # (P,)
    h: np.ndarray | None  # (P, D, D) Gauss-Newton matrix JᵀJ
    g: np.ndarray | None  # (P, D) half-gradient Jᵀr


def _evaluate(
    theta: np.ndarray, prob: FitProblem, camera: Camera, w: FitWeights, normal: bool
) -> _Eval:
    """Weighted energy terms at θ and, if ``normal``, the Gauss-Newton normal equations
    assembled from the closed-form Jacobians (no residual Jacobian is materialised beyond the
    (P, D, 5J) block of the 3D and 2D terms)."""
    s3 = np.sqrt(w.w3d * prob.weight_3d)  # (P, J)
    s2 = np.sqrt(w.w2d * prob.weight_2d)
    # E3D, E2D and their Gauss-Newton blocks in one compiled loop (kernels.data_terms):
    # per joint the 3D residual x, y, z and the image residual u, v; rotations move the placed
    # joints t + h·rel through h·∂rel/∂θ with ∂rel/∂θ = ω × (p_i − p_k) over the (DOF,
    # descendant) pairs; the root translation moves them directly (∂u/∂t = fx/z (1, 0, −x/z)).
    e3d, e2d, h, g = kernels.data_terms(
        theta, euler_angles(theta), prob.offsets, _PARENTS, prob.scale, prob.target_3d, s3,
        prob.target_2d, s2, _camera(camera), JOINT_DOFS, DOF_JOINT, DOF_AXIS, normal,
    )  # fmt: skip
    # Elim, Etemp, Edepth (diagonal Gauss-Newton terms) in the same compiled pass.
    reg = kernels.regular_terms(
        theta, DOF_LAYOUT.lower, DOF_LAYOUT.upper, prob.theta_prev, prob.theta_prev2,
        prob.has_prev, prob.has_prev2, _TZ, _reg_weights(w), normal, h, g,
    )  # fmt: skip
    terms = {"e3d": e3d, "e2d": e2d, "elim": reg[:, 0], "etemp": reg[:, 1], "edepth": reg[:, 2]}
    total = e3d + e2d + reg.sum(axis=1)
    if not normal:
        return _Eval(terms, total, None, None)
    return _Eval(terms, total, h, g)


def _reg_weights(w: FitWeights) -> np.ndarray:
    return np.array([w.wlim, w.wtemp, w.wdepth])


def _camera(camera: Camera) -> np.ndarray:
    return np.array([camera.fx, camera.fy, camera.cx, camera.cy])


def fit(
    theta0: np.ndarray,
    prob: FitProblem,
    camera: Camera,
    weights: FitWeights = FitWeights(),
    free: np.ndarray | None = None,
    max_iter: int = 8,
    tol: float = 1e-4,
    method: str = "lm",
    lam0: float = 1e-2,
    damping_floor: float = 1e-2,
) -> FitResult:
    """Minimise the energy for all P people from θ0 (P, D).

    free: (D,) bool, the DOFs to optimise (default all). method: "lm" (Levenberg-Marquardt,
    damped Gauss-Newton) or "gd" (gradient descent along the closed-form gradient with an
    adaptive step). Stops when every person's relative energy decrease falls below tol.
    lam0: initial LM damping; damping_floor: the damping's diagonal is at least this fraction
    of the mean diagonal of JᵀJ.
    """
    if method not in ("lm", "gd"):
        raise ValueError(f"method: expected 'lm' or 'gd', got {method!r}")
    p = theta0.shape[0]
    if theta0.shape != (p, NUM_DOFS) or prob.size != p:
        raise ValueError(f"fit: expected theta0 ({prob.size}, {NUM_DOFS}), got {theta0.shape}")
    fmask = _ALL_DOFS if free is None else np.asarray(free, bool)
    n3 = np.maximum(prob.weight_3d.sum(axis=1), 1e-9)
    if method == "lm":
        # Each person's whole LM loop in one compiled call (kernels.lm_fit).
        theta, t, grads, iters = kernels.lm_fit(
            theta0.astype(np.float64), prob.offsets, _PARENTS, prob.scale, prob.target_3d,
            np.sqrt(weights.w3d * prob.weight_3d), prob.target_2d,
            np.sqrt(weights.w2d * prob.weight_2d), _camera(camera), JOINT_DOFS, DOF_JOINT,
            DOF_AXIS, _ROTATION, DOF_LAYOUT.lower, DOF_LAYOUT.upper, prob.theta_prev,
            prob.theta_prev2, prob.has_prev, prob.has_prev2, _TZ, _reg_weights(weights),
            fmask, max_iter, tol, lam0, damping_floor,
        )  # fmt: skip
        terms = {k: t[:, i] for i, k in enumerate(("e3d", "e2d", "elim", "etemp", "edepth"))}
        return FitResult(
            theta=theta,
            energy=t.sum(axis=1),
            terms=terms,
            grad_norm=2.0 * np.linalg.norm(grads, axis=1),
            iterations=int(iters.max()) if p else 0,
            rms_3d=np.sqrt(terms["e3d"] / max(weights.w3d, 1e-30) / n3),
        )
    # Gradient descent (the comparison of test_fitting): steps along the closed-form
    # gradient, growing ×1.5 while they lower the energy, shrinking ×0.3 when they do not.
    theta = theta0.astype(np.float64, copy=True)
    ev = _evaluate(theta, prob, camera, weights, normal=True)
    assert ev.h is not None and ev.g is not None
    terms, total, g = ev.terms, ev.total, ev.g
    step = np.full(p, 0.05)
    active = np.ones(p, bool)
    iterations = 0
    for it in range(1, max_iter + 1):
        iterations = it
        gf = np.where(fmask, g, 0.0)
        delta = -step[:, None] * gf / (np.linalg.norm(gf, axis=1, keepdims=True) + 1e-30)
        delta[~active] = 0.0
        ec = _evaluate(theta + delta, prob, camera, weights, normal=True)
        assert ec.g is not None
        accept = (ec.total < total) & active
        rel_dec = np.where(accept, (total - ec.total) / np.maximum(total, 1e-30), 0.0)
        theta = np.where(accept[:, None], theta + delta, theta)
        terms = {k: np.where(accept, ec.terms[k], v) for k, v in terms.items()}
        total = np.where(accept, ec.total, total)
        g = np.where(accept[:, None], ec.g, g)
        step = np.where(accept, step * 1.5, step * 0.3)
        active &= ~((accept & (rel_dec < tol)) | (step < 1e-8))
        if not active.any():
            break
    return FitResult(
        theta=theta,
        energy=total,
        terms=terms,
        grad_norm=2.0 * np.linalg.norm(g, axis=1),
        iterations=iterations,
        rms_3d=np.sqrt(terms["e3d"] / max(weights.w3d, 1e-30) / n3),
    )


def fit_tracks(
    rows: np.ndarray,
    tracks: dict[str, np.ndarray],
    rest_lengths: np.ndarray,
    rest_unit: np.ndarray,
    camera: Camera,
    weights: FitWeights = FitWeights(),
    max_iter: int = 3,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A tracker's per-frame fit of the tracks at rows (R,) that have a pose, in one compiled
    call (``kernels.track_fit``): the problem as ``FitProblem.new`` builds it from each
    track's learnt bones (``bone_sum`` / ``bone_count``, else rest_lengths (J,) along
    rest_unit (J, 3)), filtered input (``in_3d`` where ``finite_3d``, ``in_2d``, ``conf``)
    and ``scale``; the start from its last pose ``theta``, or from ``start`` (R, D) where
    given (its root translation in closed form, as ``translation_from_2d``); ``fit`` (LM,
    all DOFs) with the temporal terms of ``theta`` and ``theta_prev`` (where ``has_prev``);
    the result clipped into the limits. tracks: those fields of the track table by name.
    Returns θ (R, D) and ``FitResult.rms_3d`` (R,)."""
    t = tracks
    begin = t["theta"][rows] if start is None else np.ascontiguousarray(start, np.float64)
    want = (len(rows), t["theta"].shape[1])
    if begin.shape != want:
        raise ValueError(f"fit_tracks: start expected shape {want}, got {begin.shape}")
    return kernels.track_fit(
        rows, t["bone_sum"], t["bone_count"], rest_lengths, rest_unit, t["finite_3d"],
        t["in_3d"], t["in_2d"], t["conf"], JOINT_WEIGHTS_2D, t["scale"], t["theta"],
        t["theta_prev"], t["has_prev"], begin, _camera(camera), _PARENTS, JOINT_DOFS, DOF_JOINT,
        DOF_AXIS, _ROTATION, DOF_LAYOUT.lower, DOF_LAYOUT.upper, _TZ, _reg_weights(weights),
        _ALL_DOFS, weights.w3d, weights.w2d, max_iter, *_LM_DEFAULTS,
    )  # fmt: skip


def posed_tracks(
    rows: np.ndarray,
    tracks: dict[str, np.ndarray],
    rest_lengths: np.ndarray,
    rest_unit: np.ndarray,
    camera: Camera,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The tracks at rows (R,) for output, in one compiled call (``kernels.track_pose``):
    their bone offsets (R, J, 3) from ``bone_sum`` / ``bone_count`` (else rest_lengths (J,)
    along rest_unit (J, 3)), then from ``theta`` and ``scale`` the joint positions (R, J, 3)
    camera frame (``forward_kinematics``), parent-relative quaternions (R, J, 4) x, y, z, w
    (``Pose.quaternions``) and projections (R, J, 2) px (``Camera.project``). tracks: those
    fields by name."""
    t = tracks
    return kernels.track_pose(
        rows, t["bone_sum"], t["bone_count"], rest_lengths, rest_unit, t["scale"], t["theta"],
        _camera(camera), _PARENTS, DOF_JOINT, DOF_AXIS, _ROTATION,
    )  # fmt: skip


def energy(
    theta: np.ndarray, prob: FitProblem, camera: Camera, weights: FitWeights = FitWeights()
) -> dict[str, np.ndarray]:
    """The weighted energy terms (name → (P,)) at θ (P, D)."""
    return _evaluate(theta, prob, camera, weights, normal=False).terms


_TORSO = np.array(
    [
        JOINT_NAMES.index(n)
        for n in ("pelvis", "spine", "chest", "neck", "left_hip", "right_hip",
                  "left_shoulder", "right_shoulder")
    ]
)  # fmt: skip


def root_rotation_from_3d(prob: FitProblem) -> np.ndarray:
    """(P, 3) root Euler angles [x, y, z] that best align the rest torso with the 3D
    prediction (weighted Kabsch on pelvis, spine, chest, neck, hips, shoulders)."""
    p = prob.size
    rest = forward_kinematics(np.zeros((p, NUM_DOFS)), prob.offsets).positions[:, _TORSO]
    tgt = prob.target_3d[:, _TORSO]
    w = prob.weight_3d[:, _TORSO][..., None] + 1e-9
    cov = np.einsum("pja,pjb->pab", tgt * w, rest)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    corr = np.ones((p, 3))
    corr[:, 2] = d
    rot = (u * corr[:, None, :]) @ vt
    return matrix_to_euler(rot)


def translation_from_2d(
    rel_cam: np.ndarray,
    target_2d: np.ndarray,
    weight_2d: np.ndarray,
    camera: Camera,
    fallback_depth: float | None = 3.0,
) -> np.ndarray:
    """Closed-form root translation t (P, 3) placing the posed, scaled root-relative skeleton
    rel_cam (P, J, 3) so that it projects onto target_2d (P, J, 2) px, weighted least squares
    of the linearised reprojection fx(X+tx) = (u−cx)(Z+tz), fy(Y+ty) = (v−cy)(Z+tz).
    People with fewer than 3 usable joints (or a solution behind the camera) are put on the
    ray through their mean 2D position at ``fallback_depth``, or get NaN when it is None."""
    du = target_2d[..., 0] - camera.cx
    dv = target_2d[..., 1] - camera.cy
    rel, w = np.asarray(rel_cam, np.float64), np.asarray(weight_2d, np.float64)
    t = kernels.translation_lsq(rel, du, dv, w, camera.fx, camera.fy)
    enough = (weight_2d > 0.05).sum(axis=1) >= 3
    bad = ~enough | ~np.isfinite(t).all(axis=1) | (t[:, 2] < 0.3)
    if fallback_depth is None:
        t[bad] = np.nan
    elif bad.any():
        # Along the ray through the weighted mean 2D position at the fallback depth.
        wsum = weight_2d.sum(axis=1, keepdims=True) + 1e-9
        mean = (target_2d * weight_2d[..., None]).sum(axis=1) / wsum
        ray = camera.rays(mean)
        t[bad] = ray[bad] * fallback_depth
    return t


def initialise(
    prob: FitProblem,
    camera: Camera,
    weights: FitWeights = FitWeights(),
    iters_3d: int = 25,
    iters_2d: int = 10,
) -> FitResult:
    """The paper's two-step initialisation of new tracks.

    1. Local joint angles (with the root rotation, since the 3D prediction is in camera axes)
       from E3D + Elim, starting from the rest pose turned by the Kabsch torso rotation.
    2. Local angles held fixed: root translation (closed form, then refined) and root rotation
       from E2D.
    """
    p = prob.size
    theta = np.zeros((p, NUM_DOFS))
    theta[:, 3:6] = root_rotation_from_3d(prob)[:, [2, 0, 1]]  # DOF order z, x, y
    no_prev = replace(prob, has_prev=np.zeros(p, bool), has_prev2=np.zeros(p, bool))
    w1 = FitWeights(w3d=weights.w3d, w2d=0.0, wlim=weights.wlim, wtemp=0.0, wdepth=0.0)
    step1 = fit(theta, no_prev, camera, w1, free=~_ROOT_T, max_iter=iters_3d, tol=1e-6)
    theta = step1.theta
    pose = forward_kinematics(theta, prob.offsets)
    rel_cam = prob.scale[:, None, None] * (pose.positions - theta[:, None, 0:3])
    theta[:, 0:3] = translation_from_2d(rel_cam, prob.target_2d, prob.weight_2d, camera)
    w2 = FitWeights(w3d=0.0, w2d=weights.w2d, wlim=0.0, wtemp=0.0, wdepth=0.0)
    step2 = fit(theta, no_prev, camera, w2, free=_ROOT_DOFS, max_iter=iters_2d, tol=1e-6)
    final = energy(step2.theta, no_prev, camera, weights)
    return FitResult(
        theta=step2.theta,
        energy=sum(final.values(), np.zeros(p)),
        terms=final,
        grad_norm=step2.grad_norm,
        iterations=step1.iterations + step2.iterations,
    )
