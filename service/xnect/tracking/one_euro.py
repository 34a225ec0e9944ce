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


class OneEuroBank:
    """The 1€ state of N filters (rows) of one value shape, stepped together: Stage III keeps
    one bank per filtered input, one row per track.

    ``add(n)`` appends n rows that start at their first value; ``keep(mask)`` drops rows;
    ``restart(rows)`` makes rows start again; ``step(rows, x, t)``: x (len(rows), *shape) at t
    seconds (strictly increasing per row; a repeated or earlier timestamp re-uses that row's
    previous dt). Non-finite entries of x are passed through as the row's last filtered value
    (held). Returns the filtered rows (float64)."""

    def __init__(self, params: OneEuroParams, shape: tuple[int, ...]) -> None:
        self.params = params
        self.shape = tuple(shape)
        self.x = np.zeros((0, *self.shape))
        self.dx = np.zeros((0, *self.shape))
        self.t = np.zeros(0)
        self.dt = np.zeros(0)
        self.started = np.zeros(0, bool)

    def __len__(self) -> int:
        return len(self.started)

    def add(self, n: int) -> None:
        self.x = np.concatenate([self.x, np.zeros((n, *self.shape))])
        self.dx = np.concatenate([self.dx, np.zeros((n, *self.shape))])
        self.t = np.concatenate([self.t, np.zeros(n)])
        self.dt = np.concatenate([self.dt, np.full(n, 1.0 / 30.0)])
        self.started = np.concatenate([self.started, np.zeros(n, bool)])

    def keep(self, mask: np.ndarray) -> None:
        self.x, self.dx, self.t = self.x[mask], self.dx[mask], self.t[mask]
        self.dt, self.started = self.dt[mask], self.started[mask]

    def restart(self, rows: np.ndarray) -> None:
        self.started[rows] = False
        self.dt[rows] = 1.0 / 30.0

    def step(self, rows: np.ndarray, x: np.ndarray, t: float) -> np.ndarray:
        rows = np.asarray(rows, np.int64)
        x = np.asarray(x, np.float64)
        if x.shape != (len(rows), *self.shape):
            raise ValueError(
                f"OneEuroBank.step: expected values of shape {(len(rows), *self.shape)}, "
                f"got {x.shape}"
            )
        n, p = len(rows), self.params
        # The state arrays are always C-contiguous (made by zeros, concatenate and boolean
        # indexing), so their (N, K) reshapes are views the kernel updates in place.
        out = kernels.one_euro_rows(
            rows, x.reshape(n, -1), float(t), self.x.reshape(len(self), -1),
            self.dx.reshape(len(self), -1), self.t, self.dt, self.started, p.min_cutoff, p.beta,
            p.d_cutoff,
        )  # fmt: skip
        return out.reshape(n, *self.shape)


class OneEuroFilter:
    """One filter for arrays of one fixed shape (a bank of one row).

    ``__call__(x, t)``: x any-shape array, t seconds (strictly increasing; a repeated or
    earlier timestamp re-uses the previous frame's dt). Non-finite entries of x are passed
    through as the last filtered value (held). Returns the filtered array (float64).
    """

    def __init__(self, params: OneEuroParams = OneEuroParams()) -> None:
        self.params = params
        self._bank: OneEuroBank | None = None

    def reset(self) -> None:
        if self._bank is not None:
            self._bank.restart(np.array([0]))

    @property
    def value(self) -> np.ndarray | None:
        if self._bank is None or not self._bank.started[0]:
            return None
        return self._bank.x[0].copy()

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        x = np.asarray(x, np.float64)
        bank = self._bank
        if bank is None or (not bank.started[0] and x.shape != bank.shape):  # new, or reset
            bank = self._bank = OneEuroBank(self.params, x.shape)
            bank.add(1)
        elif x.shape != bank.shape:
            raise ValueError(
                f"OneEuroFilter: expected an array of shape {bank.shape}, got {x.shape}"
            )
        return bank.step(np.array([0]), x[None], t)[0]
