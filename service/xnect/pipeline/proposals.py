"""Person proposals without a people cap: MoveNet on the whole frame and on native-scale tiles.

MoveNet MultiPose returns at most 6 people per call and misses people smaller than about a
quarter of its input. The proposal stage therefore runs it

1. on the whole frame at ``whole_side`` px (large people, people cut by tile borders), and
2. on overlapping ``tile`` × ``tile`` px tiles of the frame at native scale (scale 1: a person
   60 px tall stays 60 px tall in the model input), each tile its own call, so each tile may
   hold up to 6 people;

maps every person back to frame pixels and merges the duplicates (the same person in two
overlapping tiles, or in a tile and the whole frame) by keypoint-box overlap, keeping the more
complete one. ``ProposalPlan`` says which of these passes a frame runs; ``PersonStream``
(per stream, ``schedule.py``) chooses it, so that a tracked video runs the expensive tiles
only as a slow sweep while every known person is followed from its previous-frame region.

Measured on 1280×720 crowd scenes (``xnect bench crowd``; the figures are in the pipeline
notes, ``service/xnect/pipeline/README.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from xnect.pipeline.movenet import MoveNetMultiPose, MoveNetPeople
from xnect.pipeline.schedule import FULL, ProposalPlan

# Keypoints scoring at least this are "seen" (box of a proposal, completeness).
SEEN = 0.2


@dataclass(frozen=True)
class ProposalOptions:
    """tile: tile side in frame pixels (a multiple of 32; also the model input: scale 1);
    overlap: fraction of a tile shared with its neighbour (≥ the height of the smallest people
    the tiles must see whole); whole_side: model input long side for the whole-frame pass;
    glance_side: the same for a tracked stream's periodic glance for people walking in;
    min_score: MoveNet person score threshold; same: two proposals whose keypoint boxes
    overlap by more than this fraction of the smaller box are one person; tile_min_side:
    frames whose long side is at most this are not tiled (the whole-frame pass sees them at
    about native scale)."""

    tile: int = 256
    overlap: float = 0.25
    whole_side: int = 256
    glance_side: int = 128
    min_score: float = 0.2
    same: float = 0.5
    tile_min_side: int = 320

    def __post_init__(self) -> None:
        if self.tile <= 0 or self.tile % 32:
            raise ValueError(f"tile: expected a positive multiple of 32, got {self.tile}")
        if not 0.0 <= self.overlap < 1.0:
            raise ValueError(f"overlap: expected a value in [0, 1), got {self.overlap}")
        for name in ("whole_side", "glance_side"):
            side = getattr(self, name)
            if side <= 0 or side % 32:
                raise ValueError(f"{name}: expected a positive multiple of 32, got {side}")
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score: expected a value in [0, 1], got {self.min_score}")
        if not 0.0 < self.same <= 1.0:
            raise ValueError(f"same: expected a value in (0, 1], got {self.same}")


def tile_grid(width: int, height: int, options: ProposalOptions) -> np.ndarray:
    """Overlapping tiles covering a width × height px frame: (T, 4) int x0, y0, x1, y1 px.

    Tiles are ``options.tile`` px square (smaller only where the frame is), spread evenly so
    that neighbours share at least ``options.overlap`` of a tile. A frame whose long side is
    at most ``options.tile_min_side`` gets no tiles (T = 0).
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"frame size: expected positive width and height, got {width}x{height}")
    if max(width, height) <= options.tile_min_side:
        return np.zeros((0, 4), np.int64)
    t = options.tile
    step = t * (1.0 - options.overlap)

    def starts(length: int) -> np.ndarray:
        if length <= t:
            return np.zeros(1)
        n = int(np.ceil((length - t) / step)) + 1
        return np.round(np.linspace(0, length - t, n))

    xs, ys = starts(width), starts(height)
    x0, y0 = np.meshgrid(xs, ys)
    x0, y0 = x0.ravel(), y0.ravel()
    return np.stack([x0, y0, np.minimum(x0 + t, width), np.minimum(y0 + t, height)], axis=1).astype(
        np.int64
    )


def keypoint_boxes(keypoints: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """(P, 17, 2) px and (P, 17) scores → (P, 4) x0, y0, x1, y1 of the seen keypoints (all
    keypoints for a person with fewer than two seen)."""
    seen = scores >= SEEN
    few = seen.sum(axis=1) < 2
    seen[few] = True
    lo = np.where(seen[..., None], keypoints, np.inf).min(axis=1)
    hi = np.where(seen[..., None], keypoints, -np.inf).max(axis=1)
    return np.concatenate([lo, hi], axis=1)


def overlap_of_smaller(boxes: np.ndarray) -> np.ndarray:
    """(P, 4) boxes → (P, P) intersection area over the smaller box's area (1 on the diagonal
    for non-empty boxes)."""
    lo = np.maximum(boxes[:, None, :2], boxes[None, :, :2])
    hi = np.minimum(boxes[:, None, 2:], boxes[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=-1)
    area = np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 1.0, None), axis=-1)
    return np.asarray(inter / np.minimum(area[:, None], area[None, :]))


def merge_people(people: Sequence[MoveNetPeople], same: float) -> MoveNetPeople:
    """One person per body from proposals of several passes (frame pixels).

    Proposals are ranked by completeness (keypoints seen), then person score; a proposal
    whose keypoint box overlaps a better-ranked kept one by more than ``same`` of the
    smaller box is dropped. The result is sorted by descending person score.
    """
    people = [p for p in people if len(p)]
    if not people:
        return MoveNetPeople.empty()
    kp = np.concatenate([p.keypoints for p in people])
    sc = np.concatenate([p.scores for p in people])
    bx = np.concatenate([p.boxes for p in people])
    ps = np.concatenate([p.person_scores for p in people])
    seen = (sc >= SEEN).sum(axis=1)
    order = np.lexsort((-ps, -seen))
    ov = overlap_of_smaller(keypoint_boxes(kp.astype(np.float64), sc))
    keep = np.zeros(len(ps), bool)
    for i in order:
        if not np.any(keep & (ov[i] > same)):
            keep[i] = True
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-ps[idx], kind="stable")]
    return MoveNetPeople(keypoints=kp[idx], scores=sc[idx], boxes=bx[idx], person_scores=ps[idx])


def _squares(places: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, ≥ 3) centre x, centre y, side px (a region's rotation ignored) → upright squares'
    (1, Q, 2) lower and upper corners, to compare with (T, 1, 2) tile corners."""
    half = places[:, 2:3] / 2.0
    return (places[:, :2] - half)[None], (places[:, :2] + half)[None]


def covered(tiles: np.ndarray, regions: np.ndarray) -> np.ndarray:
    """(T,) bool: tile (T, 4 x0, y0, x1, y1 px) lies inside the upright square of some region
    ((Q, 4) centre x, centre y, side px, rotation)."""
    lo, hi = _squares(regions)
    inside = (tiles[:, None, :2] >= lo) & (tiles[:, None, 2:] <= hi)  # (T, Q, 2)
    return np.asarray(np.any(np.all(inside, axis=-1), axis=1))


def overlapping(tiles: np.ndarray, places: np.ndarray) -> np.ndarray:
    """(T,) bool: tile (T, 4 x0, y0, x1, y1 px) overlaps the upright square of some place
    ((F, 3) centre x, centre y, side px)."""
    lo, hi = _squares(places)
    hit = (tiles[:, None, :2] < hi) & (tiles[:, None, 2:] > lo)  # (T, F, 2)
    return np.asarray(np.any(np.all(hit, axis=-1), axis=1))


def best_tiles(tiles: np.ndarray, places: np.ndarray) -> np.ndarray:
    """(N,) index of the tile (T, 4) x0, y0, x1, y1 px that holds most of each place's square
    (places (N, ≥ 3) centre x, centre y, side px), the nearest centre among equals."""
    lo, hi = (corner[0] for corner in _squares(places))  # (N, 2) each
    w = np.clip(np.minimum(hi[:, None, 0], tiles[None, :, 2])
                - np.maximum(lo[:, None, 0], tiles[None, :, 0]), 0, None)  # fmt: skip
    h = np.clip(np.minimum(hi[:, None, 1], tiles[None, :, 3])
                - np.maximum(lo[:, None, 1], tiles[None, :, 1]), 0, None)  # fmt: skip
    centres = (tiles[:, :2] + tiles[:, 2:4]) / 2
    d = np.linalg.norm(places[:, None, :2] - centres[None], axis=-1)
    score = np.round(w * h, 6) - 1e-9 * d  # overlap first, nearness breaks ties
    return np.asarray(np.argmax(score, axis=1), np.int64)


def shifted(people: MoveNetPeople, dx: float, dy: float) -> MoveNetPeople:
    """``people`` found in a tile whose top-left corner is (dx, dy) px, in frame pixels."""
    d = np.array([dx, dy], np.float32)
    return MoveNetPeople(
        keypoints=people.keypoints + d,
        scores=people.scores,
        boxes=people.boxes + np.tile(d, 2),
        person_scores=people.person_scores,
    )


class PersonProposer:
    """The proposal stage: MoveNet passes chosen by a ``ProposalPlan``, merged per frame.

    detector: the MoveNet model (each pass gives its own input size and threshold); lanes:
    how many of a frame's passes (the whole frame, its tiles) run at once, as concurrent
    calls of the detector's session (on a CPU: two, on a single-threaded session; MoveNet's
    small operations parallelise poorly inside one call: 12 tiles 177 → 140 ms).
    """

    def __init__(
        self, detector: MoveNetMultiPose, options: ProposalOptions, lanes: int = 1
    ) -> None:
        if lanes < 1:
            raise ValueError(f"lanes: expected ≥ 1, got {lanes}")
        self.detector = detector
        self.options = options
        self._pool = ThreadPoolExecutor(lanes, "proposal-lanes") if lanes > 1 else None

    def propose(
        self, frame_bgr: np.ndarray, plan: ProposalPlan = FULL, followed: np.ndarray | None = None
    ) -> MoveNetPeople:
        """People proposed in one BGR uint8 (H, W, 3) frame by the passes of ``plan``.

        followed: (Q, 4) regions of the people the stream follows into this frame (as
        ``FramePoses.regions``); a tile of a sweep that lies inside one of them is skipped
        (it shows that person, followed already)."""
        o = self.options
        passes: list[tuple[np.ndarray, int, int, int]] = []  # image, input side, its x0, y0
        h, w = frame_bgr.shape[:2]
        if plan.whole:
            passes.append((frame_bgr, o.glance_side if plan.glance else o.whole_side, 0, 0))
        grid = tile_grid(w, h, o)
        chosen = np.asarray(plan.tiles(len(grid)), dtype=np.int64)
        if plan.sweep is not None and followed is not None and len(followed) and len(chosen):
            chosen = chosen[~covered(grid[chosen], followed)]
        if plan.focus and len(grid):
            near = np.flatnonzero(overlapping(grid, np.asarray(plan.focus, dtype=np.float64)))
            chosen = np.union1d(chosen, near)
        if plan.moved and len(grid):
            chosen = np.union1d(chosen, best_tiles(grid, np.asarray(plan.moved, np.float64)))
        for t in chosen:
            x0, y0, x1, y1 = (int(v) for v in grid[t])
            passes.append((np.ascontiguousarray(frame_bgr[y0:y1, x0:x1]), o.tile, x0, y0))

        def run(p: tuple[np.ndarray, int, int, int]) -> MoveNetPeople:
            return shifted(self._detect(p[0], p[1]), p[2], p[3])

        if self._pool is None or len(passes) < 2:
            return merge_people([run(p) for p in passes], o.same)
        return merge_people(list(self._pool.map(run, passes)), o.same)

    def _detect(self, image: np.ndarray, long_side: int) -> MoveNetPeople:
        return self.detector.detect(image, long_side, self.options.min_score)
