"""Identity metrics against hand-made tracks whose figures are known."""

import numpy as np
import pytest
from xnect.evaluation import identity_scores


def _frames(pairs_per_frame: list[dict[int, int]], truth: list[list[int]]):
    """Per frame: truth ids, output ids and a similarity that is 1 exactly where an output id
    is paired with a truth id (`pairs_per_frame`: truth id → output id)."""
    t_ids, o_ids, sims = [], [], []
    for pairs, present in zip(pairs_per_frame, truth, strict=True):
        outs = sorted(set(pairs.values()))
        sim = np.zeros((len(outs), len(present)))
        for g, h in pairs.items():
            sim[outs.index(h), present.index(g)] = 1.0
        t_ids.append(np.array(present))
        o_ids.append(np.array(outs))
        sims.append(sim)
    return t_ids, o_ids, sims


def test_a_perfect_tracker_scores_one() -> None:
    s = identity_scores(*_frames([{1: 7, 2: 8}] * 5, [[1, 2]] * 5))
    assert (s.truth, s.output, s.matched) == (10, 10, 10)
    assert (s.idf1, s.switches, s.fragments, s.ids_per_person) == (1.0, 0, 0, 1.0)
    assert s.recall == s.precision == 1.0


def test_two_people_swapping_ids_count_two_switches() -> None:
    pairs = [{1: 7, 2: 8}] * 3 + [{1: 8, 2: 7}] * 2
    s = identity_scores(*_frames(pairs, [[1, 2]] * 5))
    assert s.switches == 2
    assert s.fragments == 0
    assert s.ids_per_person == 2.0
    assert s.idf1 == pytest.approx(2 * 6 / 20)  # the best pairing keeps 3 + 3 of 10 + 10


def test_a_person_lost_for_a_frame_is_a_fragment_and_a_new_id_a_switch_too() -> None:
    truth = [[1]] * 4
    same = identity_scores(*_frames([{1: 7}, {1: 7}, {}, {1: 7}], truth))
    assert (same.matched, same.fragments, same.switches, same.ids_per_person) == (3, 1, 0, 1.0)
    assert same.recall == 0.75
    new = identity_scores(*_frames([{1: 7}, {1: 7}, {}, {1: 9}], truth))
    assert (new.fragments, new.switches, new.ids_per_person) == (1, 1, 2.0)
    assert new.idf1 == pytest.approx(2 * 2 / (4 + 3))


def test_a_person_out_of_sight_is_no_fragment() -> None:
    s = identity_scores(*_frames([{1: 7}, {}, {1: 7}], [[1], [], [1]]))
    assert (s.truth, s.fragments, s.switches, s.idf1) == (2, 0, 0, 1.0)


def test_an_extra_output_person_lowers_precision_and_idf1() -> None:
    t, o, sims = _frames([{1: 7}] * 2, [[1]] * 2)
    o = [np.array([7, 99]) for _ in o]
    sims = [np.vstack([sim, [[0.0]]]) for sim in sims]
    s = identity_scores(t, o, sims)
    assert (s.output, s.matched, s.precision) == (4, 2, 0.5)
    assert s.idf1 == pytest.approx(2 * 2 / (2 + 4))


def test_frames_must_line_up() -> None:
    with pytest.raises(ValueError, match="one entry per frame"):
        identity_scores([np.array([1])], [], [])
