"""1€ filter: smoothing at rest, following fast motion, per-instance state, reset."""

from __future__ import annotations

import numpy as np
import pytest
from xnect.tracking.one_euro import OneEuroBank, OneEuroFilter, OneEuroParams, smoothing_factor


def _run(f: OneEuroFilter, xs: np.ndarray, fps: float = 30.0) -> np.ndarray:
    return np.stack([f(x, i / fps) for i, x in enumerate(xs)])


def test_smoothing_factor() -> None:
    # α = 1 / (1 + τ/dt), τ = 1/(2π fc).
    assert smoothing_factor(1 / 30, 1.0) == pytest.approx(1 / (1 + 30 / (2 * np.pi)))


def test_reduces_jitter_of_a_still_point() -> None:
    rng = np.random.default_rng(0)
    xs = 5.0 + rng.normal(0, 1.0, (300, 4, 2))
    out = _run(OneEuroFilter(OneEuroParams(min_cutoff=1.0, beta=0.0)), xs)
    assert out.shape == xs.shape
    assert np.std(out[30:]) < 0.35 * np.std(xs[30:])
    assert abs(out[30:].mean() - 5.0) < 0.1


def test_beta_reduces_lag_on_fast_motion() -> None:
    t = np.arange(120) / 30.0
    xs = (200.0 * t)[:, None]  # a ramp of 200 units/s
    slow = _run(OneEuroFilter(OneEuroParams(min_cutoff=1.0, beta=0.0)), xs)
    fast = _run(OneEuroFilter(OneEuroParams(min_cutoff=1.0, beta=0.1)), xs)
    lag_slow = np.mean(xs[60:] - slow[60:])
    lag_fast = np.mean(xs[60:] - fast[60:])
    assert lag_fast < 0.3 * lag_slow
    assert lag_fast < 200.0 / 30.0  # under one frame of motion


def test_instances_are_independent_and_reset() -> None:
    a, b = OneEuroFilter(), OneEuroFilter()
    a(np.array([0.0]), 0.0)
    a(np.array([10.0]), 1 / 30)
    first = b(np.array([10.0]), 0.0)
    np.testing.assert_array_equal(first, [10.0])  # b saw nothing of a
    a.reset()
    np.testing.assert_array_equal(a(np.array([3.0]), 5.0), [3.0])


def test_nan_holds_last_value_and_shape_is_checked() -> None:
    f = OneEuroFilter()
    f(np.array([1.0, 2.0]), 0.0)
    out = f(np.array([np.nan, 2.0]), 1 / 30)
    assert out[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="expected an array of shape"):
        f(np.zeros(3), 2 / 30)
    with pytest.raises(ValueError, match="min_cutoff"):
        OneEuroParams(min_cutoff=0.0)


def test_a_bank_steps_its_rows_as_separate_filters_would() -> None:
    """Rows that start at different frames, one restarted, some values missing: each row of
    the bank gives what a filter of its own gives."""
    rng = np.random.default_rng(1)
    params = OneEuroParams(min_cutoff=1.0, beta=0.3)
    bank = OneEuroBank(params, (4, 2))
    alone = [OneEuroFilter(params) for _ in range(3)]
    for t in range(40):
        if t in (0, 5, 12):
            bank.add(1)
        rows = np.arange(len(bank))
        if t == 20:
            bank.restart(np.array([1]))
            alone[1].reset()
        x = rng.normal(0, 1.0, (len(rows), 4, 2))
        x[x > 1.5] = np.nan  # missing values are held
        got = bank.step(rows, x, t / 30.0)
        for r in rows:
            np.testing.assert_array_equal(got[r], alone[r](x[r], t / 30.0))
    with pytest.raises(ValueError, match="shape"):
        bank.step(np.arange(3), np.zeros((3, 4, 3)), 2.0)
