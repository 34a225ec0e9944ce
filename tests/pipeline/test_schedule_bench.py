"""``xnect bench schedule``'s frame comparison: which reference people a tracked frame found."""

from __future__ import annotations

import numpy as np
from xnect.pipeline.types import FramePoses
from xnect.skeleton import NUM_JOINTS
from xnect_bench.schedule import compare


def _people(centres: list[tuple[float, float]], height: float) -> FramePoses:
    """People of the given height (px) as joints spread over a box around each centre."""
    rng = np.random.default_rng(0)
    base = rng.uniform(-0.5, 0.5, (NUM_JOINTS, 2)) * [height / 3, height]
    joints = np.array([base + c for c in centres], np.float32).reshape(-1, NUM_JOINTS, 2)
    n = len(centres)
    return FramePoses(
        joints_2d=joints, confidence=np.full((n, NUM_JOINTS), 0.9, np.float32),
        joints_3d=np.zeros((n, NUM_JOINTS, 3), np.float32), boxes=np.zeros((n, 4), np.float32),
        scores=np.full(n, 0.9, np.float32), width=768, height=576,
    )  # fmt: skip


def test_compare_counts_found_missed_and_extra_people() -> None:
    reference = _people([(100, 300), (400, 300), (745, 300)], 70)
    tracked = _people([(101, 301), (400, 300), (250, 100)], 70)
    row = compare(reference, tracked)
    assert (row["reference"], row["tracked"], row["found"], row["extra"]) == (3, 3, 2, 1)
    assert len(row["missed_height"]) == 1 and 60 < row["missed_height"][0] <= 70
    assert row["missed_edge"] == [True] and row["missed_covered"] == [False]
    empty = compare(reference, _people([], 70))
    assert (empty["found"], empty["extra"], len(empty["missed_edge"])) == (0, 0, 3)
