"""Stage I and Stage II networks of XNect (paper Sections 4 and 6, Table 1). Needs torch.

Stage I: a core network (SelecSLS Net, or ResNet-50 for the benchmark baseline) giving
features at w/16 × h/16, then a 2D branch (J heatmaps + 2(J − 1) PAF channels) and a 3D branch
(3J location maps) at w/8 × h/8; the 3D branch also takes the 2D branch's features. The input is
a float32 BGR image batch (N, 3, H, W) with values 0..255, H and W multiples of 16.

Stage II: a 5-layer fully-connected network from S_k ∈ R^{J×(3+3J)} to the root-relative 3D
pose of the output joint set (metres).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import torch
from torch import Tensor, nn


def conv_bn(c_in: int, c_out: int, k: int, stride: int = 1, groups: int = 1) -> nn.Sequential:
    """k × k convolution (no bias) → batch norm → ReLU, 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride, k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def groups_for(c_out: int) -> int:
    """The paper's rule for 3 × 3 convolutions: group 2 above 96 outputs, 4 above 192."""
    return 4 if c_out > 192 else 2 if c_out > 96 else 1


class SelecSLSModule(nn.Module):
    """One SelecSLS module (paper Figure 3): interleaved 3 × 3 (grouped) and 1 × 1 convolutions.

    3×3(k, stride s) → 1×1(k) → 3×3(k/2) → 1×1(k) → 3×3(k/2); the three 3 × 3 outputs (2k
    features) and, except in the first module of a level, the cross-module skip input (the
    first module's output) are concatenated and fused by a 1 × 1 convolution to n_o features.
    """

    def __init__(self, c_in: int, k: int, n_o: int, stride: int, skip_channels: int) -> None:
        super().__init__()
        self.is_first = skip_channels == 0
        self.conv1 = conv_bn(c_in, k, 3, stride, groups_for(k))
        self.conv2 = conv_bn(k, k, 1)
        self.conv3 = conv_bn(k, k // 2, 3, 1, groups_for(k // 2))
        self.conv4 = conv_bn(k // 2, k, 1)
        self.conv5 = conv_bn(k, k // 2, 3, 1, groups_for(k // 2))
        self.fuse = conv_bn(2 * k + skip_channels, n_o, 1)

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        d1 = self.conv1(x)
        d2 = self.conv3(self.conv2(d1))
        d3 = self.conv5(self.conv4(d2))
        parts = [d1, d2, d3] if skip is None else [d1, d2, d3, skip]
        out: Tensor = self.fuse(torch.cat(parts, dim=1))
        return out


# Table 1: (level, stride, k, cross-module skip from the level's first module, n_o)
SELECSLS_TABLE: tuple[tuple[str, int, int, bool, int], ...] = (
    ("L1", 2, 64, False, 64),
    ("L1", 1, 64, True, 128),
    ("L2", 2, 128, False, 128),
    ("L2", 1, 128, True, 128),
    ("L2", 1, 128, True, 288),
    ("L3", 2, 288, False, 288),
    ("L3", 1, 288, True, 288),
    ("L3", 1, 288, True, 288),
    ("L3", 1, 288, True, 416),
)


class SelecSLSCore(nn.Module):
    """SelecSLS Net (Table 1): L0 3 × 3 conv stride 2 (32), then L1–L3 of SelecSLS modules.

    (N, 3, H, W) normalised image → (N, 416, H/16, W/16)."""

    out_channels = 416

    def __init__(self) -> None:
        super().__init__()
        self.stem = conv_bn(3, 32, 3, 2)
        mods, c_in, first_out = [], 32, 0
        for _, stride, k, skip, n_o in SELECSLS_TABLE:
            mods.append(SelecSLSModule(c_in, k, n_o, stride, first_out if skip else 0))
            if not skip:
                first_out = n_o
            c_in = n_o
        self.modules_ = nn.ModuleList(mods)

    def forward(self, x: Tensor) -> Tensor:
        x = self.stem(x)
        first: Tensor | None = None
        for m in self.modules_:
            if m.is_first:
                x = m(x)
                first = x
            else:
                x = m(x, first)
        return x


class Bottleneck(nn.Module):
    """ResNet bottleneck (1×1, 3×3 stride s, 1×1 ×4), additive skip."""

    def __init__(self, c_in: int, width: int, stride: int = 1) -> None:
        super().__init__()
        c_out = 4 * width
        self.body = nn.Sequential(
            conv_bn(c_in, width, 1),
            conv_bn(width, width, 3, stride),
            nn.Conv2d(width, c_out, 1, bias=False),
            nn.BatchNorm2d(c_out),
        )
        self.down: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.relu(self.body(x) + self.down(x))
        return out


class ResNet50Core(nn.Module):
    """ResNet-50 as the paper's baseline core (Section 7.4): up to the first residual module of
    level 5, with level 5's striding removed. (N, 3, H, W) → (N, 2048, H/16, W/16)."""

    out_channels = 2048

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        ]
        c_in = 64
        for width, blocks, stride in ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 1, 1)):
            for b in range(blocks):
                layers.append(Bottleneck(c_in, width, stride if b == 0 else 1))
                c_in = 4 * width
        self.body = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.body(x)
        return out


class Stage1Heads(nn.Module):
    """2D and 3D branches, w/16 core features → w/8 maps.

    2D: 3×3(256) → 1×1(128) → 4×4 transposed conv ×2 (128) → 3×3(128) = 2D features →
    1×1 to J heatmaps and 2(J−1) PAF channels. 3D: 3×3(256) → 1×1(128) → transposed conv ×2
    (128), concatenated with the 2D features → 3×3(128) → 1×1(128) → 1×1 to 3J location maps.
    """

    def __init__(self, c_core: int, num_joints: int) -> None:
        super().__init__()
        j = num_joints
        self.num_joints = j

        def up() -> nn.Sequential:
            return nn.Sequential(
                nn.ConvTranspose2d(128, 128, 4, 2, 1, groups=4, bias=False),
                nn.BatchNorm2d(128),
                nn.ReLU(inplace=True),
            )

        self.b2d = nn.Sequential(conv_bn(c_core, 256, 3, groups=4), conv_bn(256, 128, 1), up(),
                                 conv_bn(128, 128, 3, groups=2))  # fmt: skip
        self.out2d = nn.Conv2d(128, j + 2 * (j - 1), 1)
        self.b3d = nn.Sequential(conv_bn(c_core, 256, 3, groups=4), conv_bn(256, 128, 1), up())
        self.fuse3d = nn.Sequential(conv_bn(256, 128, 3, groups=2), conv_bn(128, 128, 1))
        self.out3d = nn.Conv2d(128, 3 * j, 1)

    def forward(self, core: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        f2d = self.b2d(core)
        o2d = self.out2d(f2d)
        f3d = self.fuse3d(torch.cat([self.b3d(core), f2d], dim=1))
        j = self.num_joints
        return o2d[:, :j], o2d[:, j:], self.out3d(f3d)


def to_group_norm(net: nn.Module, groups: int = 8) -> nn.Module:
    """Replace every BatchNorm2d by GroupNorm (``groups`` groups, fewer where the channel count
    is not divisible), in place. For short training runs on small, mixed batches, where batch
    statistics in training and running statistics at inference disagree; the paper uses BN."""
    for name, child in net.named_children():
        if isinstance(child, nn.BatchNorm2d):
            c = child.num_features
            g = next(k for k in (groups, 4, 2, 1) if c % k == 0)
            setattr(net, name, nn.GroupNorm(g, c))
        else:
            to_group_norm(child, groups)
    return net


@dataclass(frozen=True)
class Stage1Config:
    """core: "selecsls" (the paper's) or "resnet50" (the baseline); norm: "batch" (the paper's)
    or "group" (see ``to_group_norm``)."""

    core: str = "selecsls"
    num_joints: int = 16
    norm: str = "batch"

    def __post_init__(self) -> None:
        if self.norm not in ("batch", "group"):
            raise ValueError(f"norm: expected 'batch' or 'group', got {self.norm!r}")
        if self.core not in ("selecsls", "resnet50"):
            raise ValueError(f"core: expected 'selecsls' or 'resnet50', got {self.core!r}")
        if self.num_joints < 2:
            raise ValueError(f"num_joints: expected at least 2, got {self.num_joints}")


class Stage1Net(nn.Module):
    """(N, 3, H, W) BGR 0..255 → heatmaps (N, J, H/8, W/8), pafs (N, 2(J−1), H/8, W/8),
    locmaps (N, 3J, H/8, W/8) (metres). H and W must be multiples of 16."""

    stride = 8

    def __init__(self, config: Stage1Config = Stage1Config()) -> None:
        super().__init__()
        self.config = config
        self.core: nn.Module = SelecSLSCore() if config.core == "selecsls" else ResNet50Core()
        c_core = int(self.core.out_channels)
        self.heads = Stage1Heads(c_core, config.num_joints)
        if config.norm == "group":
            to_group_norm(self)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = image * (1.0 / 255.0) - 0.5
        heat, paf, loc = self.heads(self.core(x))
        return heat, paf, loc


class Stage2Net(nn.Module):
    """5 fully-connected layers: (N, J·(3+3J)) → (N, J_out, 3) root-relative metres."""

    def __init__(self, num_joints: int, num_out_joints: int, hidden: int = 1024) -> None:
        super().__init__()
        d_in = num_joints * (3 + 3 * num_joints)
        self.num_out_joints = num_out_joints
        dims = [d_in, hidden, hidden, hidden // 2, hidden // 2]
        layers: list[nn.Module] = []
        for a, b in pairwise(dims):
            layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
        layers.append(nn.Linear(dims[-1], 3 * num_out_joints))
        self.mlp = nn.Sequential(*layers)

    def forward(self, s: Tensor) -> Tensor:
        out: Tensor = self.mlp(s).reshape(s.shape[0], self.num_out_joints, 3)
        return out


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
