"""Accuracy metrics: COCO OKS with person matching, root-relative MPJPE, and the identity
metrics of multi-person tracking (IDF1, identity switches, fragmentations).

The identity metrics are written here rather than taken from py-motmetrics: its last release
(1.4, 2022) calls ``np.asfarray``, which numpy 2 removed, and it brings pandas along."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

# COCO keypoint sigmas, in COCO order (nose … right_ankle).
COCO_SIGMAS = np.array(
    [0.026, 0.025, 0.025, 0.035, 0.035, 0.079, 0.079, 0.072, 0.072, 0.062, 0.062,
     0.107, 0.107, 0.087, 0.087, 0.089, 0.089]
)  # fmt: skip


def oks(pred: np.ndarray, gt: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """Object keypoint similarity of every prediction against every ground-truth person.

    pred: (P, 17, 2) pixels; gt: (G, 17, 3) x, y, v (v > 0 labelled); areas: (G,) pixels².
    Returns (P, G); a ground-truth person with no labelled keypoint scores 0.
    """
    d2 = ((pred[:, None, :, :] - gt[None, :, :, :2]) ** 2).sum(-1)  # (P, G, 17)
    k2 = (2.0 * COCO_SIGMAS) ** 2
    e = d2 / (2.0 * np.maximum(areas, 1e-9)[None, :, None] * k2[None, None, :])
    labelled = gt[None, :, :, 2] > 0  # (1, G, 17)
    n = labelled.sum(-1)  # (1, G)
    s = (np.exp(-e) * labelled).sum(-1)
    return np.where(n > 0, s / np.maximum(n, 1), 0.0)


@dataclass(frozen=True)
class Matching:
    """Greedy one-to-one matching at an OKS threshold.

    pairs: (M, 2) prediction and ground-truth indices; scores: (M,) their OKS.
    """

    pairs: np.ndarray
    scores: np.ndarray


def match_greedy(similarity: np.ndarray, threshold: float) -> Matching:
    """Pair predictions (rows) and ground truth (cols) by descending similarity ≥ threshold."""
    sim = similarity.copy()
    pairs, scores = [], []
    while sim.size and sim.max() >= threshold:
        p, g = np.unravel_index(int(np.argmax(sim)), sim.shape)
        pairs.append((p, g))
        scores.append(sim[p, g])
        sim[p, :] = -1.0
        sim[:, g] = -1.0
    return Matching(np.array(pairs, dtype=int).reshape(-1, 2), np.array(scores, dtype=float))


def mpjpe_mm(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Mean per-joint position error in millimetres, no alignment of any kind.

    pred, gt: (..., J, 3) metres, already root-relative in the same axes. Returns (...,).
    """
    return np.linalg.norm(pred - gt, axis=-1).mean(-1) * 1e3


@dataclass(frozen=True)
class IdentityScores:
    """A tracker's identities against labelled tracks, in the MOT benchmarks' terms.

    truth, output: person-frames labelled and reported; matched: person-frames paired
    (per frame, ``match_greedy`` at the threshold); idf1: identity F1 (Ristani et al. 2016:
    the best one-to-one pairing of labelled and output ids over the whole clip, a frame
    counting for a pair when their similarity reaches the threshold); switches: frames in
    which a labelled person is paired with another output id than the last one it had
    (CLEAR MOT's ID switches); fragments: times a labelled person, paired before, is paired
    again after frames in which it was labelled but not paired; ids_per_person: distinct
    output ids paired with each labelled person, mean over the people paired at all."""

    truth: int
    output: int
    matched: int
    idf1: float
    switches: int
    fragments: int
    ids_per_person: float

    @property
    def recall(self) -> float:
        return self.matched / self.truth if self.truth else 0.0

    @property
    def precision(self) -> float:
        return self.matched / self.output if self.output else 0.0


def identity_scores(
    truth_ids: Sequence[np.ndarray],
    output_ids: Sequence[np.ndarray],
    similarity: Sequence[np.ndarray],
    threshold: float = 0.5,
) -> IdentityScores:
    """Per frame: the labelled people's ids (G,), the output's ids (H,) and their similarity
    (H, G) (e.g. ``oks``); ids are any integers, stable over the clip."""
    if not len(truth_ids) == len(output_ids) == len(similarity):
        raise ValueError(
            f"truth_ids, output_ids, similarity: expected one entry per frame each, got "
            f"{len(truth_ids)}, {len(output_ids)}, {len(similarity)}"
        )
    t_index: dict[int, int] = {}
    o_index: dict[int, int] = {}
    close: list[tuple[int, int]] = []  # (truth, output) index pairs above the threshold
    last: dict[int, int] = {}  # truth id → the output id it was last paired with
    missed: set[int] = set()  # truth ids paired before and unpaired since
    paired_with: dict[int, set[int]] = {}
    truth = output = matched = switches = fragments = 0
    for g_ids, h_ids, sim in zip(truth_ids, output_ids, similarity, strict=True):
        g_ids, h_ids = np.asarray(g_ids, int), np.asarray(h_ids, int)
        sim = np.asarray(sim, float).reshape(len(h_ids), len(g_ids))
        truth += len(g_ids)
        output += len(h_ids)
        for h, g in zip(*np.nonzero(sim >= threshold), strict=True):
            close.append((t_index.setdefault(int(g_ids[g]), len(t_index)),
                          o_index.setdefault(int(h_ids[h]), len(o_index))))  # fmt: skip
        pairs = match_greedy(sim, threshold).pairs
        matched += len(pairs)
        now = {int(g_ids[g]): int(h_ids[h]) for h, g in pairs}
        for g, h in now.items():
            switches += g in last and last[g] != h
            fragments += g in missed
            missed.discard(g)
            last[g] = h
            paired_with.setdefault(g, set()).add(h)
        missed.update(int(g) for g in g_ids if int(g) in last and int(g) not in now)
    idtp = 0
    if close:
        counts = np.zeros((len(t_index), len(o_index)))
        np.add.at(counts, tuple(np.array(close).T), 1.0)
        rows, cols = linear_sum_assignment(counts, maximize=True)
        idtp = int(counts[rows, cols].sum())
    return IdentityScores(
        truth=truth,
        output=output,
        matched=matched,
        idf1=2.0 * idtp / (truth + output) if truth + output else 0.0,
        switches=int(switches),
        fragments=int(fragments),
        ids_per_person=float(np.mean([len(v) for v in paired_with.values()]))
        if paired_with
        else 0.0,
    )
