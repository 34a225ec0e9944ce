"""The 1€ filter (Casiez, Roussel, Vogel, CHI 2012), vectorised over arrays of any shape.

Each element is filtered independently with an adaptive low-pass: the cutoff frequency grows
with the (low-passed) speed, f_c = min_cutoff + beta · |ẋ|, so slow motion is smoothed hard
(little jitter) and fast motion is followed closely (little lag). Time comes from the
timestamps given to each call, so a variable frame rate is handled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from xnect.tracking import kernels


@dataclass(frozen=True)
class OneEuroParams:
    """min_cutoff: Hz at rest; beta: cutoff increase per unit of speed (1/unit);
    d_cutoff: Hz of the speed's own low-pass."""

    min_cutoff: float = 1.0
    beta: float = 0.0
    d_cutoff: float = 1.0

    def __post_init__(self) -> None:
        for name in ("min_cutoff", "d_cutoff"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"OneEuroParams.{name}: expected > 0 Hz, got {v}")
        if not (math.isfinite(self.beta) and self.beta >= 0):
            raise ValueError(f"OneEuroParams.beta: expected >= 0, got {self.beta}")


def smoothing_factor(dt: float, cutoff: np.ndarray | float) -> np.ndarray:
    """α = 1 / (1 + τ/dt) with τ = 1 / (2π f_c); dt in seconds, cutoff in Hz."""
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff, np.float64))
    return np.asarray(1.0 / (1.0 + tau / dt))


class OneEuroFilter:
    """Per-instance filter state for arrays of one fixed shape.

    ``__call__(x, t)``: x any-shape array, t seconds (strictly increasing; a repeated or
    earlier timestamp re-uses the previous frame's dt). Non-finite entries of x are passed
    through as the last filtered value (held). Returns the filtered array (float64).
    """

    def __init__(self, params: OneEuroParams = OneEuroParams()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t: float | None = None
        self._dt = 1.0 / 30.0

    @property
    def value(self) -> np.ndarray | None:
        return None if self._x is None else self._x.copy()

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        return filter_many([self], np.asarray(x, np.float64)[None], t)[0]


def filter_many(filters: list[OneEuroFilter], x: np.ndarray, t: float) -> np.ndarray:
    """Step each filter with its row of x (N, ...) at time t (seconds): one vectorised update
    for the filters that have state (all must share their params), a start for the others.
    The same result as calling each filter on its row. Returns (N, ...) float64."""
    x = np.asarray(x, np.float64)
    out = np.empty_like(x)
    going = [i for i, f in enumerate(filters) if f._x is not None]
    for i, f in enumerate(filters):
        if f._x is None:
            f._x = np.where(np.isfinite(x[i]), x[i], 0.0)
            f._dx = np.zeros_like(f._x)
            f._t = t
            out[i] = f._x
    if not going:
        return out
    params = filters[going[0]].params
    if any(filters[i].params is not params and filters[i].params != params for i in going):
        raise ValueError("filter_many: the filters must share their parameters")
    prev = np.stack([filters[i]._x for i in going])  # type: ignore[misc]
    if prev.shape[1:] != x.shape[1:]:
        raise ValueError(
            f"OneEuroFilter: expected an array of shape {prev.shape[1:]}, got {x.shape[1:]}"
        )
    prev_dx = np.stack([filters[i]._dx for i in going])  # type: ignore[misc]
    dt = np.array([t - filters[i]._t for i in going])  # type: ignore[operator]
    last = np.array([filters[i]._dt for i in going])
    dt = np.where(dt > 0, dt, last)  # a repeated or earlier timestamp: the previous dt
    n = len(going)
    new, new_dx = kernels.one_euro_step(
        x[going].reshape(n, -1), prev.reshape(n, -1), prev_dx.reshape(n, -1), dt,
        params.min_cutoff, params.beta, params.d_cutoff,
    )  # fmt: skip
    new, new_dx = new.reshape(prev.shape), new_dx.reshape(prev.shape)
    for k, i in enumerate(going):
        f = filters[i]
        f._x, f._dx, f._t, f._dt = new[k], new_dx[k], t, float(dt[k])
        out[i] = new[k]
    return out
