"""The native networks: SelecSLS as Table 1, heads at w/8, Stage II, ONNX export parity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the native networks need the 'train' extra")

from xnect.training.export import export_stage1, export_stage2, max_abs_difference  # noqa: E402
from xnect.training.nets import (  # noqa: E402
    SELECSLS_TABLE,
    ResNet50Core,
    SelecSLSCore,
    Stage1Config,
    Stage1Net,
    Stage2Net,
)


def randomise_batchnorm(net: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Non-trivial running statistics and affine parameters, so parity tests mean something."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.1)
    return net.eval()


def test_selecsls_core_follows_table_1() -> None:
    core = SelecSLSCore()
    assert core.stem[0].out_channels == 32 and core.stem[0].stride == (2, 2)
    assert len(core.modules_) == len(SELECSLS_TABLE) == 9
    first_out = 0
    for m, (_, stride, k, skip, n_o) in zip(core.modules_, SELECSLS_TABLE, strict=True):
        assert m.conv1[0].stride == (stride, stride)
        assert m.conv1[0].out_channels == k
        assert m.fuse[0].out_channels == n_o
        assert m.is_first == (not skip)
        # 2k features from the three 3×3 convs, plus the first module's output when skipped
        assert m.fuse[0].in_channels == 2 * k + (first_out if skip else 0)
        if not skip:
            first_out = n_o
        for conv in (m.conv1[0], m.conv3[0], m.conv5[0]):
            c = conv.out_channels
            assert conv.kernel_size == (3, 3)
            assert conv.groups == (4 if c > 192 else 2 if c > 96 else 1), (c, conv.groups)
        for conv in (m.conv2[0], m.conv4[0], m.fuse[0]):
            assert conv.kernel_size == (1, 1) and conv.groups == 1
    with torch.no_grad():
        out = core.eval()(torch.zeros(1, 3, 320, 512))
    assert tuple(out.shape) == (1, 416, 20, 32)


def test_resnet50_baseline_core_shape() -> None:
    core = ResNet50Core().eval()
    bottlenecks = [m for m in core.modules() if type(m).__name__ == "Bottleneck"]
    assert len(bottlenecks) == 3 + 4 + 6 + 1
    with torch.no_grad():
        out = core(torch.zeros(1, 3, 160, 256))
    assert tuple(out.shape) == (1, 2048, 10, 16)


@pytest.mark.parametrize("core", ["selecsls", "resnet50"])
def test_stage1_outputs_at_one_eighth(core: str) -> None:
    net = Stage1Net(Stage1Config(core=core, num_joints=16)).eval()
    with torch.no_grad():
        heat, paf, loc = net(torch.zeros(2, 3, 192, 256))
    assert tuple(heat.shape) == (2, 16, 24, 32)
    assert tuple(paf.shape) == (2, 30, 24, 32)
    assert tuple(loc.shape) == (2, 48, 24, 32)


@pytest.mark.parametrize("norm", ["batch", "group"])
def test_stage1_onnx_export_matches_pytorch_with_dynamic_shapes(norm: str, tmp_path: Path) -> None:
    net = randomise_batchnorm(Stage1Net(Stage1Config(core="selecsls", norm=norm)))
    if norm == "group":
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    path = export_stage1(net, tmp_path / "stage1.onnx", input_hw=(320, 512))
    rng = np.random.default_rng(0)
    for shape in ((1, 3, 320, 512), (2, 3, 192, 256)):
        x = (rng.random(shape) * 255).astype(np.float32)
        with torch.no_grad():
            scale = max(float(o.abs().max()) for o in net(torch.from_numpy(x)))
        assert scale > 1e-2  # the outputs are not trivially zero
        assert max_abs_difference(net, path, x) < 1e-4


def test_stage2_mlp_and_export(tmp_path: Path) -> None:
    j = 16
    net = Stage2Net(j, 28).eval()
    assert sum(isinstance(m, torch.nn.Linear) for m in net.modules()) == 5
    d = j * (3 + 3 * j)
    path = export_stage2(net, tmp_path / "stage2.onnx", d)
    rng = np.random.default_rng(1)
    for n in (1, 7):
        s = rng.normal(size=(n, d)).astype(np.float32)
        with torch.no_grad():
            assert tuple(net(torch.from_numpy(s)).shape) == (n, 28, 3)
        assert max_abs_difference(net, path, s) < 1e-4
