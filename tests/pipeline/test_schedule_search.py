"""Looking again where a followed person vanished behind someone still followed: which
people count as vanished, their speed, and when the search runs and stops."""

import numpy as np
from xnect.pipeline.schedule import (
    PersonStream,
    ScheduleOptions,
    more_people_near,
    vanished_regions,
    walked,
)


class _Poses:
    """What PersonStream reads of a frame's poses: the next-frame regions (P, 4)."""

    def __init__(self, regions: list[list[float]]) -> None:
        self.regions = np.array(regions, float).reshape(-1, 4)
        self.width, self.height = 640, 480

    def __len__(self) -> int:
        return len(self.regions)


def test_a_person_gone_beside_another_has_vanished_though_someone_is_near() -> None:
    prior = np.array([[300.0, 200, 150, 0], [340.0, 200, 200, 0]])
    kept = np.array([[335.0, 201, 200, 0]])  # the nearer one, still there
    np.testing.assert_array_equal(vanished_regions(prior, kept), prior[:1])
    assert len(vanished_regions(prior, prior)) == 0
    np.testing.assert_array_equal(vanished_regions(prior, None), prior)
    assert vanished_regions(None, kept).shape == (0, 4)


def test_walked_gives_the_speed_before_the_last_frames_and_needs_a_history() -> None:
    # a person moving 6 px a frame, whose last two regions drifted (it was being hidden)
    history = [np.array([[300.0 - 6 * k, 200, 150, 0]]) for k in range(1, 7)]
    history[0][0, 0] += 20.0  # the frame before the last drifted towards the occluder
    region = np.array([330.0, 200, 150, 0])  # the last region drifted further
    np.testing.assert_allclose(walked(region, history), [6.0, 0.0])
    assert walked(region, history[:3]) is None  # not followed for long enough
    far = [h + np.array([[400.0, 0, 0, 0]]) for h in history]  # nobody near its path
    assert walked(region, far) is None


def test_more_people_near_a_place_means_someone_was_found_there() -> None:
    places = np.array([[300.0, 200, 150, 0, 6, 0]])
    one = np.array([[320.0, 200, 200, 0]])
    two = np.array([[320.0, 200, 200, 0], [290.0, 205, 150, 0]])
    assert more_people_near(places, one, two).tolist() == [True]
    assert more_people_near(places, two, one).tolist() == [False]
    assert more_people_near(np.zeros((0, 6)), one, two).shape == (0,)


def _hide_the_walker(stream: PersonStream, hidden_at: int = 14) -> None:
    """A walker moving right at 6 px a frame and an occluder moving left, both followed
    until the walker vanishes beside the occluder at frame ``hidden_at``."""
    for t in range(hidden_at):
        stream.next()
        stream.update(_Poses([_occluder(t), _walker(t)]))
    stream.next()
    stream.update(_Poses([_occluder(hidden_at)]))


def _occluder(t: int) -> list[float]:
    return [400.0 - 6 * t, 200, 200, 0]


def _walker(t: int) -> list[float]:
    return [200.0 + 6 * t, 200, 150, 0]


def test_the_tiles_where_a_hidden_walker_should_be_run_with_the_glances_until_found() -> None:
    stream = PersonStream(ScheduleOptions(whole_every=3, search_frames=9))
    _hide_the_walker(stream)
    looked = []
    for t in range(15, 30):
        _, plan = stream.next()
        if plan.focus:
            looked.append((t, plan.focus))
        stream.update(_Poses([_occluder(t)]))
    assert [t for t, _ in looked] == [t for t in range(15, 24) if t % 3 == 0]  # the glances
    for t, places in looked:  # where it should be: moved on at its 6 px a frame
        assert abs(places[0][0] - _walker(t)[0]) <= 6.0
    stream = PersonStream(ScheduleOptions(whole_every=1, search_frames=9))
    _hide_the_walker(stream)
    assert len(stream.searches) == 1
    stream.next()
    stream.update(_Poses([_occluder(15), _walker(15)]))  # found again: the search stops
    assert len(stream.searches) == 0


def test_no_search_when_turned_off_or_per_frame() -> None:
    for stream in (PersonStream(ScheduleOptions(search_frames=0)), PersonStream(follow=False)):
        _hide_the_walker(stream)
        assert len(stream.searches) == 0


def test_the_worker_setting_reaches_each_session_stream(monkeypatch) -> None:
    from xnect.settings import Settings
    from xnect.wire import SessionOptions
    from xnect.worker.stage3 import person_stream

    monkeypatch.setenv("XNECT_PROPOSAL_SEARCH_FRAMES", "4")
    defaults = ScheduleOptions.from_settings(Settings())
    assert defaults.search_frames == 4
    assert person_stream(defaults, SessionOptions()).options.search_frames == 4
    monkeypatch.setenv("XNECT_PROPOSAL_SEARCH_FRAMES", "0")
    stream = person_stream(ScheduleOptions.from_settings(Settings()), SessionOptions())
    _hide_the_walker(stream)
    assert len(stream.searches) == 0
