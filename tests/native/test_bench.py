"""The native benchmarks run and report what they claim to measure (figures are printed, never
asserted)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

pytest.importorskip("torch", reason="the native benchmarks export the networks with torch")

from xnect_bench.native import bench_people, grid_of_people


def test_grid_of_people_fits_the_input() -> None:
    for n in (1, 10):
        g = grid_of_people(n, (320, 512))
        assert g.shape == (n, 16, 2)
        assert (g >= 0).all() and (g[..., 0] < 512).all() and (g[..., 1] < 320).all()


def test_bench_people_times_exactly_1_and_10_people() -> None:
    out = bench_people(argparse.Namespace(frames=3, threads=1, models=None))
    print(json.dumps(out, indent=2))
    assert out["scenes"]["1_people"]["people_found"] == 1
    assert out["scenes"]["10_people"]["people_found"] == 10
    assert np.isfinite(out["ratio_10_over_1_people_p50"]) and out["ratio_10_over_1_people_p50"] > 0
