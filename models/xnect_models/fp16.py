"""float16 variants of the converted models, for GPUs (CUDA/TensorRT providers).

`ensure_fp16(path)` writes ``<stem>_fp16.onnx`` beside the fp32 model (once; redone when the
fp32 file is newer) with onnxconverter-common's float16 pass: weights and activations in
float16, the graph's inputs and outputs kept as they are (float32 / int32), ops without good
float16 kernels (onnxconverter-common's default block list) left in float32 behind casts.
A graph the pass cannot convert into a valid model keeps its fp32 file (logged), so asking for
fp16 never breaks a worker. The ``gpu`` extra installs onnxconverter-common.

Measured on the CPU against fp32 on real frames (tests/bench/test_fp16.py): BlazePose full
landmarks within 0.06 px of the 256 px crop and 0.03 cm (world); MoveNet keypoints within
0.0002 of the image, scores within 0.03.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import onnx

from xnect_models.cache import atomic_path

log = logging.getLogger("xnect_models.fp16")


def fp16_path(path: Path) -> Path:
    return path.with_name(f"{path.stem}_fp16{path.suffix}")


def fix_float_casts(model: onnx.ModelProto) -> onnx.ModelProto:
    """Repair what the float16 pass leaves behind: a Cast to float32 whose output it
    declared float16 (MoveNet's int → float casts) now casts to float16. In place."""
    fp16_values = {
        v.name
        for v in model.graph.value_info
        if v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT16
    }
    for node in model.graph.node:
        if node.op_type != "Cast" or node.output[0] not in fp16_values:
            continue
        for attr in node.attribute:
            if attr.name == "to" and attr.i == onnx.TensorProto.FLOAT:
                attr.i = onnx.TensorProto.FLOAT16
    return model


def convert_fp16(src: Path, dst: Path) -> Path:
    """Write the float16 variant of the ONNX model `src` to `dst` (atomically); returns dst.

    Raises ImportError when onnxconverter-common is missing, ValueError when the converted
    graph does not pass ONNX's strict type/shape check.
    """
    try:
        from onnxconverter_common import float16
    except ImportError as exc:
        raise ImportError(
            "fp16 models need onnxconverter-common: pip install 'xnect[gpu]' "
            "(or pip install onnxconverter-common)"
        ) from exc
    model = onnx.load(str(src))
    with warnings.catch_warnings():  # "number truncated to 1e-07": tiny weights flushed
        warnings.simplefilter("ignore", UserWarning)
        converted = float16.convert_float_to_float16(model, keep_io_types=True)
    converted = fix_float_casts(converted)
    try:
        onnx.checker.check_model(converted, full_check=True)
    except Exception as exc:  # onnx raises several types; all mean "not a valid model"
        raise ValueError(f"{src.name}: float16 conversion gives an invalid graph: {exc}") from exc
    with atomic_path(dst) as tmp:
        onnx.save(converted, str(tmp))
    return dst


def ensure_fp16(path: Path) -> Path:
    """The fp16 variant of `path` (converted on first use), or `path` itself when the graph
    does not convert (logged as a warning)."""
    path = Path(path)
    dst = fp16_path(path)
    if dst.is_file() and dst.stat().st_mtime >= path.stat().st_mtime:
        return dst
    failed = dst.with_suffix(".failed")
    if failed.is_file() and failed.stat().st_mtime >= path.stat().st_mtime:
        return path
    try:
        return convert_fp16(path, dst)
    except ValueError as exc:
        log.warning("%s; keeping the float32 model %s", exc, path.name)
        failed.write_text(str(exc))
        return path
