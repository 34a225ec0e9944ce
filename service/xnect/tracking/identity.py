"""Identity matching (paper section 5.1): appearance + 2D + 3D pose similarity, Hungarian.

Appearance is the hue/saturation histogram (30 × 30 bins, HSV) of the box around the torso
joints, normalised to sum 1. Dissimilarities:

* appearance: Bhattacharyya distance √(1 − Σ√(a·b)) in [0, 1] (the paper's squared
  difference of class probabilities behaves the same but is less even across bins);
* 2D pose: mean pixel distance over joints confident in both, divided by the track's torso
  scale (the 2D box height), so it is resolution independent;
* 3D pose: mean root-relative joint distance in metres (both in ``pose_distances``).

The assignment minimises the weighted sum (``MatchWeights``; a frame's whole cost matrix in
one compiled pass, ``kernels.match_cost``) with ``scipy.optimize.linear_sum_assignment``;
pairs above the dissimilarity threshold (or outside the gates) stay unmatched: people
entering, leaving, or hidden.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from xnect.skeleton import JOINT_NAMES
from xnect.tracking import kernels

HIST_BINS = (30, 30)
TORSO_JOINTS = np.array(
    [JOINT_NAMES.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
)
_BIG = 1e6


def torso_boxes(
    joints_2d: np.ndarray,
    confidence: np.ndarray,
    fallback: np.ndarray,
    width: int,
    height: int,
    min_confidence: float = 0.3,
) -> np.ndarray:
    """(P, J, 2) px, (P, J), fallback person boxes (P, 4) → torso boxes (P, 4) int x0, y0,
    x1, y1 clipped to the image. The box spans the confident shoulders and hips, shrunk by
    10 % horizontally; with fewer than 3 of them, the upper-middle part of the person box."""
    f64 = np.float64
    p = joints_2d.shape[0]
    return kernels.torso_box_pixels(
        np.asarray(joints_2d, f64), np.asarray(confidence, f64), TORSO_JOINTS,
        np.asarray(fallback, f64).reshape(p, 4), min_confidence, width, height,
    )  # fmt: skip


def covered_share(torsos: np.ndarray, bodies: np.ndarray) -> np.ndarray:
    """Share of each person's torso box (P, 4) x0, y0, x1, y1 covered by the body box (P, 4)
    of anyone else (the largest single overlap; 0 alone, 1 with the torso inside another
    body): a covered torso's colours are partly someone else's."""
    return kernels.covered_share(np.asarray(torsos, np.float64).reshape(-1, 4),
                                 np.asarray(bodies, np.float64).reshape(-1, 4))  # fmt: skip


@functools.lru_cache(maxsize=8)
def _smoothing_matrix(n: int, sigma: float) -> np.ndarray:
    """(n, n) Gaussian smoothing along one histogram axis, mirrored at the borders (as
    OpenCV's default BORDER_REFLECT_101)."""
    r = max(1, int(np.ceil(3 * sigma)))
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    taps /= taps.sum()
    k = np.zeros((n, n))
    for i in range(n):
        for o, wgt in zip(range(-r, r + 1), taps, strict=True):
            j = i + o
            while j < 0 or j >= n:
                j = -j if j < 0 else 2 * (n - 1) - j
            k[i, j] += wgt
    return k


@functools.lru_cache(maxsize=8)
def _smoothing_band(n: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``_smoothing_matrix`` (the identity for sigma 0) by its non-zero entries: per row the
    columns (n, T) and weights (n, T), padded with weight 0."""
    k = _smoothing_matrix(n, sigma) if sigma > 0 else np.eye(n)
    width = int((k != 0).sum(axis=1).max())
    cols, taps = np.zeros((n, width), np.int64), np.zeros((n, width))
    for i in range(n):
        nz = np.flatnonzero(k[i])
        cols[i, : len(nz)], taps[i, : len(nz)] = nz, k[i, nz]
    return cols, taps


def appearance_histograms(
    frame_bgr: np.ndarray, boxes: np.ndarray, smooth_bins: float = 1.0, max_pixels: int = 2500
) -> np.ndarray:
    """frame (H, W, 3) BGR uint8, boxes (P, 4) int → (P, 30, 30) float32 hue/saturation
    probabilities (sum 1), bins as ``cv2.calcHist`` with ranges [0, 180) × [0, 256); an empty
    box gives all zeros (no appearance). smooth_bins: σ in bins of a Gaussian smoothing of the
    histogram (a Parzen estimate: small torsos have few pixels per bin; 0 disables).
    max_pixels: larger boxes are subsampled on a regular grid to about this many pixels.

    The counts come from one compiled pass over every box (``kernels.sample_grids``, then
    ``kernels.hs_counts``: hue and saturation exactly as OpenCV's)."""
    nh, ns = HIST_BINS
    b, steps = kernels.sample_grids(np.asarray(boxes, np.int64).reshape(-1, 4),
                                    frame_bgr.shape[1], frame_bgr.shape[0], max_pixels)  # fmt: skip
    h = kernels.hs_counts(frame_bgr, b, steps, nh, ns, kernels.SDIV, kernels.HDIV)
    return kernels.smooth_normalise(h, *_smoothing_band(nh, smooth_bins),
                                    *_smoothing_band(ns, smooth_bins))  # fmt: skip


def appearance_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 30, 30), (M, 30, 30) → (N, M) Bhattacharyya distance in [0, 1]; 1 where either
    histogram is empty."""
    sa = np.sqrt(a.reshape(a.shape[0], -1).astype(np.float64))
    sb = np.sqrt(b.reshape(b.shape[0], -1).astype(np.float64))
    bc = sa @ sb.T
    d = np.sqrt(np.clip(1.0 - bc, 0.0, 1.0))
    empty = (sa.sum(axis=1)[:, None] == 0) | (sb.sum(axis=1)[None, :] == 0)
    return np.where(empty, 1.0, d)


def pose_distances(
    x2: np.ndarray,
    cx: np.ndarray,
    y2: np.ndarray,
    cy: np.ndarray,
    scale: np.ndarray,
    x3: np.ndarray,
    y3: np.ndarray,
    min_confidence: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """The 2D and 3D pose dissimilarities (N, M) of N detections and M tracks, in one
    compiled pass (``kernels.pose_distances``).

    2D: x2 (N, J, 2) px with confidences cx (N, J) against y2 (M, J, 2), cy (M, J): the mean
    distance over joints confident in both, in units of the track's scale (M,) px (its box
    height); pairs with no common joint get a large value. 3D: x3 (N, J, 3) against y3
    (M, J, 3), root-relative metres: the mean joint distance."""
    f64 = np.float64
    return kernels.pose_distances(
        np.asarray(x2, f64), np.asarray(cx, f64), np.asarray(y2, f64), np.asarray(cy, f64),
        np.asarray(scale, f64), np.asarray(x3, f64), np.asarray(y3, f64), min_confidence, _BIG,
    )  # fmt: skip


@dataclass(frozen=True)
class MatchWeights:
    """Weights of the dissimilarities and the threshold above which a pair is not matched.

    appearance, pose_2d, pose_3d: weights. max_cost: dissimilarity threshold. gate_2d: a pair
    is never matched when the 2D distance exceeds this many torso heights.
    """

    appearance: float = 1.0
    pose_2d: float = 1.0
    pose_3d: float = 1.0
    max_cost: float = 1.2
    gate_2d: float = 1.5

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"MatchWeights.{k}: expected a finite value >= 0, got {v}")


def assign(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cost (N, M) with +inf for forbidden pairs → (matches (K, 2) [row, col], unmatched
    rows, unmatched cols), minimising the total cost of the allowed pairs (Hungarian)."""
    n, m = cost.shape
    if n == 0 or m == 0:
        return np.zeros((0, 2), np.int64), np.arange(n), np.arange(m)
    none = np.zeros(0, np.int64)
    if n == 1 or m == 1:  # one row or column: the assignment is its cheapest entry
        return kernels.assignment(cost, none, none)
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, _BIG))
    return kernels.assignment(cost, rows.astype(np.int64), cols.astype(np.int64))
