"""Stage I training targets rendered from known skeletons (numpy only, no torch).

Map coordinates: a map at ``stride`` s has cell (i, j) centred on input pixel
(s·j + (s−1)/2, s·i + (s−1)/2); see ``px_to_cell``. Shapes use P people, J joints, B = J − 1
bones, h × w map cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xnect.pipeline.association import px_to_cell
from xnect.training.joints import JointTree, bone_vectors


@dataclass(frozen=True)
class Stage1Targets:
    """heatmaps (J, h, w) in [0, 1]; pafs (2B, h, w) unit vectors (x, y) joint → parent, zero off
    limbs; locmaps (3J, h, w) bone vectors in metres; locmask (3J, h, w) float32 1 where the
    location maps are supervised (channel-sparse or channel-dense)."""

    heatmaps: np.ndarray
    pafs: np.ndarray
    locmaps: np.ndarray
    locmask: np.ndarray

    def __post_init__(self) -> None:
        j, h, w = self.heatmaps.shape
        for name, ch in (("pafs", 2 * (j - 1)), ("locmaps", 3 * j), ("locmask", 3 * j)):
            got = getattr(self, name).shape
            if got != (ch, h, w):
                raise ValueError(f"Stage1Targets.{name}: expected shape {(ch, h, w)}, got {got}")


def render_heatmaps(
    cells: np.ndarray, visible: np.ndarray, h: int, w: int, sigma: float = 1.0
) -> np.ndarray:
    """cells (P, J, 2) joint positions in map cells, visible (P, J) bool → (J, h, w) float32,
    the per-pixel maximum over people of Gaussians exp(−d²/2σ²), σ in cells."""
    p, j = visible.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.zeros((j, h, w), np.float32)
    if p == 0:
        return out
    d2 = (xs[None, None] - cells[..., 0, None, None]) ** 2 + (
        ys[None, None] - cells[..., 1, None, None]
    ) ** 2  # (P, J, h, w)
    g = np.exp(-d2 / (2 * sigma**2)) * visible[..., None, None]
    return g.max(axis=0).astype(np.float32)


def render_pafs(
    cells: np.ndarray, visible: np.ndarray, bones: np.ndarray, h: int, w: int, width: float = 1.0
) -> np.ndarray:
    """cells (P, J, 2), visible (P, J), bones (B, 2) (joint, parent) → (2B, h, w) float32.

    Within ``width`` cells of the segment joint → parent the field is the unit vector along it,
    averaged where several people's limbs overlap (as OpenPose does)."""
    p = visible.shape[0]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.zeros((2 * len(bones), h, w), np.float32)
    for b, (c, par) in enumerate(bones):
        acc = np.zeros((2, h, w), np.float32)
        count = np.zeros((h, w), np.float32)
        for k in range(p):
            if not (visible[k, c] and visible[k, par]):
                continue
            a, e = cells[k, c], cells[k, par]
            v = e - a
            n = float(np.hypot(*v))
            if n < 1e-6:
                continue
            u = v / n
            rx, ry = xs - a[0], ys - a[1]
            along = rx * u[0] + ry * u[1]
            across = np.abs(rx * u[1] - ry * u[0])
            on = (along >= -width) & (along <= n + width) & (across <= width)
            acc[0][on] += u[0]
            acc[1][on] += u[1]
            count[on] += 1
        nz = count > 0
        acc[:, nz] /= count[nz]
        out[2 * b : 2 * b + 2] = acc
    return out


def render_locmaps(
    cells: np.ndarray,
    visible: np.ndarray,
    joints_3d: np.ndarray,
    has_3d: np.ndarray,
    tree: JointTree,
    h: int,
    w: int,
    radius: float = 1.5,
    sparse: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Location maps and their supervision mask.

    cells (P, J, 2) map cells, visible (P, J) bool, joints_3d (P, J, 3) metres (any origin),
    has_3d (P,) bool: people with 3D labels. Around each visible joint j (within ``radius``
    cells) the bone vectors of the person are written; ``sparse`` supervises only the channels
    of the bones meeting at j (paper Figure 4), dense all 3J channels. Returns (locmaps (3J, h,
    w), mask (3J, h, w)), both float32; a later person overwrites an earlier one where they meet.
    """
    p, j = visible.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    maps = np.zeros((3 * j, h, w), np.float32)
    mask = np.zeros((3 * j, h, w), np.float32)
    channels = tree.sparse_channels() if sparse else np.ones((j, 3 * j), dtype=bool)
    for k in range(p):
        if not has_3d[k]:
            continue
        vec = bone_vectors(joints_3d[k].astype(np.float32), tree.parents).reshape(-1)  # (3J,)
        for jj in np.flatnonzero(visible[k]):
            near = (xs - cells[k, jj, 0]) ** 2 + (ys - cells[k, jj, 1]) ** 2 <= radius**2
            ch = np.flatnonzero(channels[jj])
            maps[ch[:, None], near] = vec[ch, None]
            mask[ch[:, None], near] = 1.0
    return maps, mask


def render_targets(
    joints_2d_px: np.ndarray,
    visible: np.ndarray,
    joints_3d: np.ndarray,
    has_3d: np.ndarray,
    tree: JointTree,
    input_hw: tuple[int, int],
    stride: int = 8,
    sparse: bool = True,
) -> Stage1Targets:
    """All Stage I targets for one image of input size ``input_hw`` (pixels) from per-person
    joints_2d_px (P, J, 2) in input pixels, visible (P, J), joints_3d (P, J, 3), has_3d (P,)."""
    h, w = input_hw[0] // stride, input_hw[1] // stride
    cells = px_to_cell(joints_2d_px, stride)
    inside = (
        (cells[..., 0] >= -0.5) & (cells[..., 0] < w - 0.5)
        & (cells[..., 1] >= -0.5) & (cells[..., 1] < h - 0.5)
    )  # fmt: skip
    vis = visible.astype(bool) & inside
    loc, mask = render_locmaps(cells, vis, joints_3d, has_3d, tree, h, w, sparse=sparse)
    return Stage1Targets(
        heatmaps=render_heatmaps(cells, vis, h, w),
        pafs=render_pafs(cells, vis, tree.bones, h, w),
        locmaps=loc,
        locmask=mask,
    )
