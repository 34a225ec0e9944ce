"""Steady roots: a constant-velocity Kalman filter of each person's position on the floor.

State per person: floor position (x, z) and velocity (vx, vz) in the world frame (metres,
m/s), with its 4 × 4 covariance; white-noise acceleration of ``accel_sigma`` m/s² drives the
prediction, so real walking (≈ 1.4 m/s, turning) is followed while the frame-to-frame depth
jitter of a monocular fit (large along the view ray, small across it: the measurement
covariance is given per person) is averaged out. A measurement farther than ``gate`` standard
deviations from the prediction is skipped (the person coasts on its velocity, e.g. over a
wrong match) up to ``max_outliers`` frames in a row; a further one is a manoeuvre, taken
with a widened covariance. The height
above the floor is filtered apart (a 1€ filter in the tracker), so a jump does not bend the
floor track. All functions take stacked arrays over P people (the filter steps are compiled).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xnect.tracking import kernels


@dataclass(frozen=True)
class RootFilterOptions:
    """accel_sigma: m/s² of the white-noise acceleration. gate: Mahalanobis distance beyond
        which a measurement is an outlier. max_outliers: outliers skipped in a row before the
    filter takes the next one as a manoeuvre (``correct``); manoeuvre_s: seconds over which
    such a jump is taken as a change of velocity.
        initial_speed_sigma: m/s, the velocity's standard deviation at a (re)start. uncertain_m:
        a root whose position standard deviation (largest axis) exceeds this is reported
        uncertain."""

    accel_sigma: float = 2.0
    gate: float = 4.0
    max_outliers: int = 2
    manoeuvre_s: float = 0.5
    initial_speed_sigma: float = 1.5
    uncertain_m: float = 0.25


def start(
    z: np.ndarray, r: np.ndarray, options: RootFilterOptions
) -> tuple[np.ndarray, np.ndarray]:
    """Measurements z (P, 2) with covariances r (P, 2, 2) → states (P, 4), covariances
    (P, 4, 4) at rest."""
    p = z.shape[0]
    x = np.zeros((p, 4))
    x[:, 0:2] = z
    cov = np.zeros((p, 4, 4))
    cov[:, 0:2, 0:2] = r
    cov[:, 2, 2] = cov[:, 3, 3] = options.initial_speed_sigma**2
    return x, cov


def predict(
    x: np.ndarray, cov: np.ndarray, dt: np.ndarray, options: RootFilterOptions
) -> tuple[np.ndarray, np.ndarray]:
    """States (P, 4), covariances (P, 4, 4), time steps dt (P,) seconds → predicted
    (F x, F P Fᵀ + Q: the discrete white-noise-acceleration model, per axis; compiled,
    ``kernels.cv_predict``)."""
    return kernels.cv_predict(np.asarray(x, np.float64), np.asarray(cov, np.float64),
                              np.asarray(dt, np.float64), options.accel_sigma)  # fmt: skip


def correct(
    x: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    skipped: np.ndarray,
    options: RootFilterOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted states (P, 4) / covariances (P, 4, 4), measurements z (P, 2) with covariances
    r (P, 2, 2), and the measurements skipped in a row before this one (P,) → corrected states
    and covariances, and (P,) bool: this measurement was skipped (the state left as
    predicted: its Mahalanobis distance exceeds ``gate``). After ``max_outliers`` skipped in
    a row the person really moved (a turn, a stop): the covariance is widened by the
    innovation (position, and velocity over ``manoeuvre_s``) and the measurement taken.
    Compiled (``kernels.cv_correct``)."""
    f64 = np.float64
    return kernels.cv_correct(
        np.asarray(x, f64), np.asarray(cov, f64), np.asarray(z, f64), np.asarray(r, f64),
        np.asarray(skipped, np.int64), options.gate, options.max_outliers, options.manoeuvre_s,
    )  # fmt: skip


def ray_covariance(
    direction: np.ndarray, along_sd: np.ndarray, across_sd: np.ndarray
) -> np.ndarray:
    """(P, 2, 2) floor-plane covariance of a measurement with standard deviation along_sd (P,)
    along the horizontal view direction (P, 2) (unit) and across_sd (P,) across it."""
    u = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
    a2, c2 = along_sd**2, across_sd**2
    ux, uz = u[:, 0], u[:, 1]  # v = (−uz, ux) across the ray
    xx = a2 * ux * ux + c2 * uz * uz
    xz = (a2 - c2) * ux * uz
    zz = a2 * uz * uz + c2 * ux * ux
    return np.stack([xx, xz, xz, zz], axis=1).reshape(-1, 2, 2)
