"""The identity benchmark's scenes (labelled walkers passing one another) and, on a real
crossing, Stage I–III keeping both people's ids."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from xnect.evaluation import oks
from xnect.skeleton import COCO_INDEX
from xnect_bench import identity

SIZE = (640, 480)
FPS = 25.0


@pytest.fixture(scope="module")
def pool(shared_data: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    return identity.person_pool(shared_data)


def _walker(pool: Any, k: int, tall: float, foot: float, x0: float, speed: float) -> Any:
    """Pool person k scaled to a picture ``tall`` px high, standing at ``foot``, at x0."""
    pic, keypoints = identity.scaled(*pool[k], tall)
    return identity.Walker(pic, keypoints, foot, x0, 0, speed)


def _inside(k: np.ndarray, corner: tuple[int, int], picture: np.ndarray) -> np.ndarray:
    (x0, y0), (h, w) = corner, picture.shape[:2]
    return (k[:, 0] >= x0) & (k[:, 0] < x0 + w) & (k[:, 1] >= y0) & (k[:, 1] < y0 + h)


def test_a_joint_behind_a_nearer_walker_or_outside_the_frame_is_not_labelled(pool) -> None:
    far = _walker(pool, 0, 150, 300, 200, 0.0)
    near = _walker(pool, 6, 160, 420, 200 + far.picture.shape[1] / 2, 0.0)
    edge = _walker(pool, 3, 120, 460, SIZE[0] - 30, 0.0)
    frame, truth = identity.render([far, near, edge], identity.background(SIZE), 0, FPS)
    assert frame.shape == (SIZE[1], SIZE[0], 3)
    by_id = dict(zip(truth.ids.tolist(), truth.keypoints, strict=True))
    assert 1 in by_id and (by_id[1][:, 2] > 0).sum() == (near.keypoints[:, 2] > 0).sum()
    assert 0 in by_id  # half of the far walker is in sight
    under = _inside(by_id[0], identity.placement(near, 1, 0, FPS), near.picture)
    labelled = far.keypoints[:, 2] > 0
    assert np.any(under & labelled)  # the scene does hide some of its joints
    assert np.array_equal(by_id[0][:, 2] > 0, labelled & ~under)
    if 2 in by_id:  # at the frame's edge: only the joints inside the frame
        seen = by_id[2][:, 2] > 0
        assert np.all(by_id[2][seen, 0] < SIZE[0])
        assert seen.sum() < (edge.keypoints[:, 2] > 0).sum()


def test_walkers_enter_from_their_side_and_face_their_way(pool) -> None:
    scene = identity.walkers(pool, 6, SIZE, (80, 160), 100, FPS, seed=3)
    for w in scene:
        assert (w.speed > 0) == (w.x0 < 0)  # walking right enters from the left
        vis = w.keypoints[:, 2] > 0
        h, wd = w.picture.shape[:2]
        assert np.all((w.keypoints[vis, 0] >= 0) & (w.keypoints[vis, 0] < wd))
        assert np.all((w.keypoints[vis, 1] >= 0) & (w.keypoints[vis, 1] < h))
    nearer = sorted(scene, key=lambda w: w.foot)
    assert nearer[0].picture.shape[0] < nearer[-1].picture.shape[0]  # perspective


def test_two_people_crossing_keep_their_ids(pool, estimator) -> None:
    # the far walker passes behind the near one, out of sight for several frames, and comes
    # out on the other side: each keeps one id, and nobody else is reported
    far = _walker(pool, 0, 150, 300, 60, 6.0)
    near = _walker(pool, 6, 190, 330, 470, -6.0)
    scene, bg, frames = [far, near], identity.background(SIZE), 75
    truths = [t for _, t in identity.video(scene, bg, frames, FPS)]
    hidden = [i for i, t in enumerate(truths) if 0 not in t.ids]
    assert len(hidden) >= 3 and hidden[0] > 0 and hidden[-1] < frames - 20  # out and back
    poses, _ = identity.stage12(estimator, scene, bg, frames, FPS)
    scores, ids = identity.scored(identity.tracked(poses, scene, bg, FPS))
    assert scores.switches == 0
    assert scores.ids_per_person == 1.0
    assert ids == 2
    assert scores.recall >= 0.8
    assert scores.precision >= 0.95
    # the stream looks where the hidden walker should be: found again soon after it is
    # wholly in sight (without that search, only when the sweep's tile came: 12 frames)
    labelled = (far.keypoints[:, 2] > 0).sum()
    out = next(t for t in range(hidden[-1], frames) if _in_sight(truths[t], 0) == labelled)
    found = next(t for t in range(out, frames) if _found(poses[t], truths[t], 0))
    assert found - out <= 6, f"found {found - out} frames after it came out"


def test_a_small_walker_first_seen_at_the_frames_edge_is_followed_by_stage3(
    pool, estimator
) -> None:
    # A person 90 px tall walks in from the left and is found while still partly outside the
    # frame. Stage III fits its first frames afresh (TrackerOptions.fresh_frames): warm
    # -started from the pose fitted to the part in sight, its skeleton stayed 20-40 px off
    # the landmarks for the rest of the clip (2 of 53 frames matched, against 51).
    pic, keypoints = identity.scaled(*pool[0], 90)
    walker = identity.Walker(pic, keypoints, 0.7 * SIZE[1], -float(pic.shape[1]), 0, 3.5)
    bg, frames = identity.background(SIZE), 60
    poses, _ = identity.stage12(estimator, [walker], bg, frames, FPS)
    first = next(t for t, p in enumerate(poses) if len(p))
    truth = identity.render([walker], bg, first, FPS)[1]
    assert _in_sight(truth, 0) < (walker.keypoints[:, 2] > 0).sum()  # found partly outside
    scores, ids = identity.scored(identity.tracked(poses, [walker], bg, FPS))
    assert ids == 1 and scores.recall >= 0.9 and scores.precision >= 0.95


def test_a_new_track_s_first_frames_shake_less_when_refined(pool, estimator) -> None:
    # A track's first frames are fitted afresh (fresh_frames); the initialisation alone fits
    # the local angles to the 3D prediction only, and the joints shook. Refined by the
    # per-frame fit from there (young_refine, the default): this walker's young frames
    # 31.9 → 8.9 mm per frame² (median), the same frames matched.
    pic, keypoints = identity.scaled(*pool[3], 120)
    walker = identity.Walker(pic, keypoints, 0.7 * SIZE[1], -float(pic.shape[1]), 0, 3.5)
    bg, frames = identity.background(SIZE), 40
    poses, _ = identity.stage12(estimator, [walker], bg, frames, FPS)

    def young_jitter(refine: bool) -> float:
        """Median joint acceleration (mm per frame²) of the track's frames 2-10."""
        # the fit itself (the foot lock, which solves the legs afresh, off)
        out = identity.tracked(poses, [walker], bg, FPS, {"young_refine": refine},
                               foot_lock="off")  # fmt: skip
        joints = [np.asarray(ps[0].joints_3d) for _, ps in out if ps]
        rel = np.stack([j - j[:1] for j in joints])
        acc = np.linalg.norm(rel[2:11] - 2 * rel[1:10] + rel[:9], axis=-1).mean(axis=-1)
        return float(np.median(acc) * 1e3)

    refined, fresh_only = young_jitter(True), young_jitter(False)
    assert refined <= 0.5 * fresh_only, f"{refined:.1f} against {fresh_only:.1f} mm/frame²"
    scores, ids = identity.scored(identity.tracked(poses, [walker], bg, FPS))
    assert ids == 1 and scores.recall >= 0.9 and scores.precision >= 0.95


def _in_sight(truth: Any, walker: int) -> int:
    ids = truth.ids.tolist()
    return int((truth.keypoints[ids.index(walker), :, 2] > 0).sum()) if walker in ids else 0


def _found(poses: Any, truth: Any, walker: int) -> bool:
    g = truth.ids.tolist().index(walker)
    kp = np.asarray(poses.joints_2d, float)[:, COCO_INDEX]
    return bool(len(kp)) and bool(
        oks(kp, truth.keypoints[g : g + 1], truth.areas[g : g + 1]).max() >= 0.5
    )
