"""ONNX export of the native Stage I / Stage II networks, and the model folder they form.

A native model folder holds ``stage1.onnx`` (input ``image`` (N, 3, H, W) float32 BGR 0..255,
dynamic N, H, W; outputs ``heatmaps``, ``pafs``, ``locmaps``), ``stage2.onnx`` (input ``s``
(N, J·(3+3J)), output ``pose`` (N, J_out, 3) metres root-relative, dynamic N) and
``native.json`` (joint tree, output joint names, stride, input size, thresholds).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from xnect.training.joints import JointTree

MANIFEST = "native.json"
OPSET = 17


def export_stage1(net: nn.Module, path: Path, input_hw: tuple[int, int] = (320, 512)) -> Path:
    """Export Stage I with dynamic batch, height and width (multiples of 16)."""
    net = net.eval()
    x = torch.rand(1, 3, *input_hw) * 255.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _export(
            net,
            (x,),
            str(path),
            input_names=["image"],
            output_names=["heatmaps", "pafs", "locmaps"],
            dynamic_axes={
                "image": {0: "n", 2: "h", 3: "w"},
                "heatmaps": {0: "n", 2: "h8", 3: "w8"},
                "pafs": {0: "n", 2: "h8", 3: "w8"},
                "locmaps": {0: "n", 2: "h8", 3: "w8"},
            },
        )
    return path


def export_stage2(net: nn.Module, path: Path, input_dim: int) -> Path:
    """Export Stage II with a dynamic batch (people)."""
    net = net.eval()
    s = torch.zeros(2, input_dim)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _export(
            net,
            (s,),
            str(path),
            input_names=["s"],
            output_names=["pose"],
            dynamic_axes={"s": {0: "n"}, "pose": {0: "n"}},
        )
    return path


def _export(net: nn.Module, args: tuple[torch.Tensor, ...], path: str, **kw: Any) -> None:
    """The TorchScript-based exporter (no onnxscript needed), deprecation warning silenced."""
    torch.onnx.export(net, args, path, dynamo=False, opset_version=OPSET, **kw)


def max_abs_difference(net: nn.Module, path: Path, inputs: np.ndarray) -> float:
    """Largest |ONNX Runtime − PyTorch| over all outputs for the given input batch."""
    net = net.eval()
    with torch.no_grad():
        ref = net(torch.from_numpy(inputs))
    refs = [ref] if isinstance(ref, torch.Tensor) else list(ref)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outs = sess.run(None, {sess.get_inputs()[0].name: inputs})
    return max(float(np.abs(o - r.numpy()).max()) for o, r in zip(outs, refs, strict=True))


def write_model_dir(
    out: Path,
    stage1: nn.Module,
    stage2: nn.Module,
    tree: JointTree,
    out_joints: tuple[str, ...],
    input_long_side: int,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Export both networks and the manifest into ``out`` (created); returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    j = tree.num_joints
    export_stage1(stage1, out / "stage1.onnx")
    export_stage2(stage2, out / "stage2.onnx", j * (3 + 3 * j))
    manifest = {
        "family": "xnect-native",
        "tree": tree.to_json(),
        "out_joints": list(out_joints),
        "stride": 8,
        "input_long_side": int(input_long_side),
        "core": getattr(getattr(stage1, "config", None), "core", "selecsls"),
        **(extra or {}),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))
    return out
