"""Training of the native Stage I / Stage II networks (torch): losses, batches, checkpoints.

Stage I: L2 on heatmaps and PAFs, masked L2 on the location maps (channel-sparse as in the
paper's Figure 4, or channel-dense). Stage II: smooth-L1 on the root-relative 3D pose, its
input S_k built (as at run time) from the current Stage I maps read at the labelled joints, with
random joint drop-out so it learns to fill in occluded joints. Both train in one step.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional

from xnect.files import atomic_path
from xnect.pipeline.association import px_to_cell, stage2_input
from xnect.skeleton import NUM_JOINTS
from xnect.training.data import Augment, Sample
from xnect.training.joints import JointTree
from xnect.training.nets import Stage1Config, Stage1Net, Stage2Net
from xnect.training.targets import render_targets

CHECKPOINT = "checkpoint.pt"


@dataclass(frozen=True)
class TrainConfig:
    """steps: optimiser steps in total (a resumed run continues to this count); input_size:
    (w, h) training crop in pixels; long_side: the run-time input long side the crops' scale
    matches; sparse: channel-sparse (paper) or channel-dense location-map supervision;
    drop_joint: Stage II input joint drop-out probability (never the neck); fg_weight: heatmap
    and PAF errors are weighted 1 + fg_weight × |target|, so the few person pixels are not
    drowned by the background in short runs (0: the paper's plain L2)."""

    steps: int = 300
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    input_size: tuple[int, int] = (256, 192)
    long_side: int = 512
    sparse: bool = True
    core: str = "selecsls"
    norm: str = "batch"
    stage2_hidden: int = 1024
    drop_joint: float = 0.1
    loc_weight: float = 10.0
    fg_weight: float = 10.0
    stage2_weight: float = 1.0
    checkpoint_every: int = 50
    seed: int = 0
    augment: Augment = field(default_factory=Augment)

    def __post_init__(self) -> None:
        w, h = self.input_size
        if w % 16 or h % 16:
            raise ValueError(f"input_size: expected multiples of 16, got {self.input_size}")
        if self.batch_size < 1 or self.steps < 0:
            raise ValueError(f"batch_size/steps: expected ≥ 1 / ≥ 0, got "
                             f"{self.batch_size}/{self.steps}")  # fmt: skip


@dataclass
class Batch:
    images: Tensor  # (B, 3, H, W) float32 0..255
    heatmaps: Tensor  # (B, J, h, w)
    pafs: Tensor  # (B, 2(J-1), h, w)
    locmaps: Tensor  # (B, 3J, h, w)
    locmask: Tensor  # (B, 3J, h, w)
    samples: list[Sample]  # the augmented samples (people in input pixels)


def make_batch(samples: Sequence[Sample], tree: JointTree, sparse: bool) -> Batch:
    """Render Stage I targets for already augmented samples (all of one input size)."""
    hw = samples[0].image.shape[:2]
    targets = [
        render_targets(
            s.joints_2d,
            s.visible,
            s.joints_3d,
            s.has_3d,
            tree,
            (hw[0], hw[1]),
            Stage1Net.stride,
            sparse,
        )
        for s in samples
    ]
    images = np.stack([s.image.transpose(2, 0, 1) for s in samples]).astype(np.float32)
    return Batch(
        images=torch.from_numpy(images),
        heatmaps=torch.from_numpy(np.stack([t.heatmaps for t in targets])),
        pafs=torch.from_numpy(np.stack([t.pafs for t in targets])),
        locmaps=torch.from_numpy(np.stack([t.locmaps for t in targets])),
        locmask=torch.from_numpy(np.stack([t.locmask for t in targets])),
        samples=list(samples),
    )


def stage2_batch(
    samples: Sequence[Sample],
    heat: np.ndarray,
    loc: np.ndarray,
    tree: JointTree,
    rng: np.random.Generator,
    drop_joint: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stage II inputs from Stage I maps read at the labelled joints, as the run time reads them
    at the found peaks. heat (B, J, h, w), loc (B, 3J, h, w) numpy. Returns (s (P, J(3+3J)),
    pose (P, 28, 3), valid (P, 28)) over the people of all samples that have 3D labels."""
    s_all, pose_all, valid_all = [], [], []
    for b, smp in enumerate(samples):
        keep = smp.has_3d & smp.visible[:, tree.neck]
        if not keep.any():
            continue
        _, h, w = heat[b].shape
        cells = px_to_cell(smp.joints_2d[keep], Stage1Net.stride)
        cells = cells + rng.normal(0, 0.25, cells.shape).astype(np.float32)
        vis = smp.visible[keep] & (rng.random(cells.shape[:2]) >= drop_joint)
        vis[:, tree.neck] = True
        ci = np.clip(np.rint(cells).astype(np.int64), 0, [w - 1, h - 1])
        jj = np.arange(tree.num_joints)[None, :]
        conf = np.clip(heat[b][jj, ci[..., 1], ci[..., 0]], 0.0, 1.0)
        enc = np.moveaxis(loc[b][:, ci[..., 1], ci[..., 0]], 0, -1)
        conf = np.where(vis, conf, 0.0)
        s_all.append(stage2_input(cells, conf, enc, vis, tree.neck))
        pose_all.append(smp.pose_3d[keep])
        valid_all.append(smp.pose_valid[keep])
    if not s_all:
        d = tree.num_joints * (3 + 3 * tree.num_joints)
        return (np.zeros((0, d), np.float32), np.zeros((0, NUM_JOINTS, 3), np.float32),
                np.zeros((0, NUM_JOINTS), bool))  # fmt: skip
    return np.concatenate(s_all), np.concatenate(pose_all), np.concatenate(valid_all)


def stage1_losses(
    out: tuple[Tensor, Tensor, Tensor], batch: Batch, fg_weight: float = 0.0
) -> dict[str, Tensor]:
    """L2 on heatmaps and PAFs (summed over channels, mean over pixels; each error weighted
    1 + fg_weight × |target|), masked L2 on the location maps (mean over supervised entries)."""
    heat, paf, loc = out
    w_heat = 1.0 + fg_weight * batch.heatmaps
    w_paf = 1.0 + fg_weight * batch.pafs.abs()
    l_heat = (w_heat * (heat - batch.heatmaps) ** 2).sum(1).mean()
    l_paf = (w_paf * (paf - batch.pafs) ** 2).sum(1).mean()
    m = batch.locmask
    l_loc = (m * (loc - batch.locmaps) ** 2).sum() / m.sum().clamp(min=1.0)
    return {"heatmap": l_heat, "paf": l_paf, "locmap": l_loc}


def stage2_loss(pred: Tensor, pose: Tensor, valid: Tensor, beta: float = 0.05) -> Tensor:
    """Smooth-L1 (β in metres) over the labelled joints of the root-relative 3D pose."""
    if pred.shape[0] == 0:
        return pred.sum() * 0.0
    per = functional.smooth_l1_loss(pred, pose, beta=beta, reduction="none").sum(-1)
    v = valid.to(per.dtype)
    return (per * v).sum() / v.sum().clamp(min=1.0)


class Trainer:
    """Holds the two networks, the optimiser and the step count; ``fit`` trains from samples,
    saving a checkpoint every ``checkpoint_every`` steps to ``out_dir / checkpoint.pt``."""

    def __init__(self, config: TrainConfig, tree: JointTree, out_dir: Path,
                 device: str = "cpu") -> None:  # fmt: skip
        self.config = config
        self.tree = tree
        self.out_dir = Path(out_dir)
        self.device = torch.device(device)
        torch.manual_seed(config.seed)
        self.stage1 = Stage1Net(
            Stage1Config(core=config.core, num_joints=tree.num_joints, norm=config.norm)
        )
        self.stage2 = Stage2Net(tree.num_joints, NUM_JOINTS, config.stage2_hidden)
        self.stage1.to(self.device)
        self.stage2.to(self.device)
        params = list(self.stage1.parameters()) + list(self.stage2.parameters())
        self.opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.rng = np.random.default_rng(config.seed)

    # -- checkpoints --
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT

    def save(self) -> Path:
        state = {
            "stage1": self.stage1.state_dict(),
            "stage2": self.stage2.state_dict(),
            "opt": self.opt.state_dict(),
            "step": self.step,
            "history": self.history,
            "rng": self.rng.bit_generator.state,
            "config": json.dumps(asdict(self.config)),
        }
        with atomic_path(self.checkpoint_path) as tmp:
            torch.save(state, tmp)
        return self.checkpoint_path

    def load(self) -> bool:
        """Resume from ``out_dir / checkpoint.pt`` if it exists; True when resumed."""
        if not self.checkpoint_path.is_file():
            return False
        state = torch.load(self.checkpoint_path, map_location=self.device, weights_only=False)
        self.stage1.load_state_dict(state["stage1"])
        self.stage2.load_state_dict(state["stage2"])
        self.opt.load_state_dict(state["opt"])
        self.step = int(state["step"])
        self.history = list(state["history"])
        self.rng.bit_generator.state = state["rng"]
        return True

    # -- training --
    def train_step(self, samples: Sequence[Sample]) -> dict[str, float]:
        cfg = self.config
        aug = [cfg.augment(s, self.rng, self.tree) for s in samples]
        batch = make_batch(aug, self.tree, cfg.sparse)
        self.stage1.train()
        self.stage2.train()
        out = self.stage1(batch.images.to(self.device))
        batch = _to(batch, self.device)
        losses = stage1_losses(out, batch, cfg.fg_weight)
        heat = out[0].detach().cpu().numpy()
        loc = out[2].detach().cpu().numpy()
        s, pose, valid = stage2_batch(aug, heat, loc, self.tree, self.rng, cfg.drop_joint)
        pred = self.stage2(torch.from_numpy(s).to(self.device))
        losses["stage2"] = stage2_loss(pred, torch.from_numpy(pose).to(self.device),
                                       torch.from_numpy(valid).to(self.device))  # fmt: skip
        total = (losses["heatmap"] + losses["paf"] + cfg.loc_weight * losses["locmap"]
                 + cfg.stage2_weight * losses["stage2"])  # fmt: skip
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        self.opt.step()
        self.step += 1
        rec = {k: float(v.detach()) for k, v in losses.items()}
        rec["total"] = float(total.detach())
        rec["step"] = float(self.step)
        rec["time"] = time.time()
        self.history.append(rec)
        return rec

    def recalibrate_batchnorm(self, samples: Sequence[Sample], batches: int = 16) -> None:
        """Re-estimate Stage I's batch-norm running statistics as plain averages over
        ``batches`` augmented training batches with the final weights (no gradient step).

        In short runs the weights move faster than the running statistics (momentum 0.1)
        follow, and the exported network (eval mode) would not match the trained one."""
        bns = [m for m in self.stage1.modules() if isinstance(m, torch.nn.BatchNorm2d)]
        if not bns:
            return
        saved = [m.momentum for m in bns]
        for m in bns:
            m.reset_running_stats()
            m.momentum = None  # cumulative moving average
        self.stage1.train()
        rng = np.random.default_rng(self.config.seed + 1)
        with torch.no_grad():
            for _ in range(batches):
                idx = rng.integers(len(samples), size=self.config.batch_size)
                aug = [self.config.augment(samples[int(i)], rng, self.tree) for i in idx]
                images = np.stack([a.image.transpose(2, 0, 1) for a in aug]).astype(np.float32)
                self.stage1(torch.from_numpy(images).to(self.device))
        for m, mom in zip(bns, saved, strict=True):
            m.momentum = mom
        self.stage1.eval()

    def fit(self, samples: Sequence[Sample], progress: bool = True) -> list[dict[str, float]]:
        """Train until ``config.steps`` (from the current step), sampling batches uniformly."""
        from tqdm import tqdm

        if not samples:
            raise ValueError("Trainer.fit: no training samples")
        cfg = self.config
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not progress, unit="step",
                   desc="train", dynamic_ncols=True)  # fmt: skip
        try:
            while self.step < cfg.steps:
                idx = self.rng.integers(len(samples), size=cfg.batch_size)
                rec = self.train_step([samples[int(i)] for i in idx])
                bar.update(1)
                bar.set_postfix(loss=f"{rec['total']:.4f}", s2=f"{rec['stage2']:.4f}")
                if self.step % cfg.checkpoint_every == 0:
                    self.save()
        finally:
            bar.close()
        self.save()
        return self.history


def _to(batch: Batch, device: torch.device) -> Batch:
    return Batch(
        images=batch.images.to(device),
        heatmaps=batch.heatmaps.to(device),
        pafs=batch.pafs.to(device),
        locmaps=batch.locmaps.to(device),
        locmask=batch.locmask.to(device),
        samples=batch.samples,
    )


def loss_summary(history: Sequence[dict[str, float]], window: int = 20) -> dict[str, Any]:
    """First and last ``window``-step means of each loss term."""
    if not history:
        return {}
    keys = [k for k in history[0] if k not in ("step", "time")]
    w = max(1, min(window, len(history) // 2 or 1))
    return {
        k: {
            "first": round(float(np.mean([h[k] for h in history[:w]])), 5),
            "last": round(float(np.mean([h[k] for h in history[-w:]])), 5),
        }
        for k in keys
    } | {"steps": len(history), "window": w}
