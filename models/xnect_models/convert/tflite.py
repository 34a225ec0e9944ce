"""TFLite → ONNX converter for MediaPipe's BlazePose graphs (numpy + onnx + the tflite schema).

Handles the op set of ``pose_landmark_{lite,full,heavy}.tflite`` and ``pose_detection.tflite``:
CONV_2D, DEPTHWISE_CONV_2D, ADD, MUL, PAD, DEQUANTIZE (float16 / int8 weights), DENSIFY (sparse
weights), RESIZE_BILINEAR, DEPTH_TO_SPACE, CONCATENATION, RESHAPE, MAX_POOL_2D,
AVERAGE_POOL_2D, LOGISTIC, RELU, RELU6, TANH, and the fused activations. Constant-only ops
(DEQUANTIZE, DENSIFY) are folded at conversion time.

Layout: TFLite is NHWC; the ONNX graph keeps every 4-D activation in NCHW and transposes only at
the graph boundary (and around RESHAPE, whose semantics depend on the element order). The graph
input stays NHWC float32 ``[N, H, W, C]`` with a dynamic batch ``N``; outputs keep the TFLite
names and layouts, with the batch dimension dynamic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import tflite
from onnx import TensorProto, helper, numpy_helper
from tflite.utils import BUILTIN_OPCODE2NAME

from xnect_models.cache import atomic_path
from xnect_models.convert.onnx_graph import assemble, finish, needed_nodes

# BlazePose landmark outputs that the pipeline uses: ld_3d, pose flag, world landmarks.
LANDMARK_OUTPUTS = ("Identity", "Identity_1", "Identity_4")
OPSET = 17
BATCH_DIM = "N"

_TFLITE_DTYPES: dict[int, type[np.generic]] = {
    0: np.float32,
    1: np.float16,
    2: np.int32,
    3: np.uint8,
    4: np.int64,
    7: np.int16,
    9: np.int8,
}
_NHWC_TO_NCHW = (0, 3, 1, 2)
_NCHW_TO_NHWC = (0, 2, 3, 1)
# TFLite ActivationFunctionType
_ACT_NONE, _ACT_RELU, _ACT_RELU_N1_TO_1, _ACT_RELU6, _ACT_TANH = 0, 1, 2, 3, 4
_PADDING_SAME, _PADDING_VALID = 0, 1


class ConversionError(ValueError):
    """The TFLite graph uses something this converter does not handle."""


@dataclass(frozen=True)
class _Tensor:
    index: int
    name: str
    shape: tuple[int, ...]
    dtype: type[np.generic]
    data: np.ndarray | None  # constant contents (dense or sparse values), None for activations
    sparsity: tflite.SparsityParameters | None
    quant_scale: np.ndarray | None
    quant_zero_point: np.ndarray | None
    quant_axis: int


def _read_tensors(model: tflite.Model, graph: tflite.SubGraph) -> list[_Tensor]:
    out = []
    for i in range(graph.TensorsLength()):
        t = graph.Tensors(i)
        ttype = t.Type()
        if ttype not in _TFLITE_DTYPES:
            raise ConversionError(f"tensor {i} ({t.Name()!r}): unsupported TFLite type {ttype}")
        dtype = _TFLITE_DTYPES[ttype]
        shape = tuple(int(s) for s in t.ShapeAsNumpy()) if t.ShapeLength() else ()
        buf = model.Buffers(t.Buffer())
        data: np.ndarray | None = None
        if buf is not None and buf.DataLength() > 0:
            raw = buf.DataAsNumpy().tobytes()
            data = np.frombuffer(raw, dtype=dtype).copy()
        sparsity = t.Sparsity()
        if data is not None and sparsity is None:
            data = data.reshape(shape)
        q = t.Quantization()
        scale = zp = None
        axis = 0
        if q is not None and q.ScaleLength() > 0:
            scale = q.ScaleAsNumpy().astype(np.float32)
            zp = q.ZeroPointAsNumpy().astype(np.int64) if q.ZeroPointLength() else None
            axis = q.QuantizedDimension()
        out.append(_Tensor(i, t.Name().decode(), shape, dtype, data, sparsity, scale, zp, axis))
    return out


def _index_vector(kind: int, table: Any) -> np.ndarray:
    """Decode a SparseIndexVector union (Int32Vector, Uint16Vector, Uint8Vector)."""
    classes = {1: tflite.Int32Vector, 2: tflite.Uint16Vector, 3: tflite.Uint8Vector}
    if kind not in classes:
        raise ConversionError(f"sparse index vector: unsupported type {kind}")
    vec = classes[kind]()
    vec.Init(table.Bytes, table.Pos)
    return np.asarray(vec.ValuesAsNumpy(), dtype=np.int64)


def densify(
    values: np.ndarray, shape: tuple[int, ...], sp: tflite.SparsityParameters
) -> np.ndarray:
    """Expand a TFLite sparse constant (traversal order, block map, CSR levels) to dense.

    Follows TFLite's ``FormatConverter::SparseToDense``, vectorised over all paths of a level.
    """
    traversal = [int(v) for v in sp.TraversalOrderAsNumpy()]
    block_map = [int(v) for v in sp.BlockMapAsNumpy()] if sp.BlockMapLength() else []
    rank = len(shape)
    if len(traversal) != rank + len(block_map) or sp.DimMetadataLength() != len(traversal):
        raise ConversionError(
            f"densify: traversal order {traversal} / block map {block_map} do not fit shape {shape}"
        )
    level_idx = np.zeros((1, 0), dtype=np.int64)  # (paths, levels so far)
    prev = np.zeros(1, dtype=np.int64)
    block_sizes: list[int] = []
    for level in range(len(traversal)):
        md = sp.DimMetadata(level)
        if level >= rank:
            block_sizes.append(md.DenseSize())
        if md.Format() == 0:  # DENSE
            n = md.DenseSize()
            reps = np.arange(n, dtype=np.int64)
            level_idx = np.concatenate(
                [np.repeat(level_idx, n, axis=0), np.tile(reps, len(prev))[:, None]], axis=1
            )
            prev = (np.repeat(prev, n) * n) + np.tile(reps, len(prev))
        else:  # SPARSE_CSR
            segs = _index_vector(md.ArraySegmentsType(), md.ArraySegments())
            inds = _index_vector(md.ArrayIndicesType(), md.ArrayIndices())
            start, stop = segs[prev], segs[prev + 1]
            counts = stop - start
            pos = np.repeat(start - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
            level_idx = np.concatenate(
                [np.repeat(level_idx, counts, axis=0), inds[pos][:, None]], axis=1
            )
            prev = pos
    if len(level_idx) != values.size:
        raise ConversionError(f"densify: {len(level_idx)} positions for {values.size} values")
    orig = np.zeros((len(level_idx), rank), dtype=np.int64)
    for lvl in range(rank):
        orig[:, traversal[lvl]] = level_idx[:, lvl]
    for lvl in range(rank, len(traversal)):
        b = traversal[lvl] - rank
        d = block_map[b]
        orig[:, d] = orig[:, d] * block_sizes[b] + level_idx[:, lvl]
    dense = np.zeros(shape, dtype=values.dtype)
    dense[tuple(orig.T)] = values.reshape(-1)
    return dense


def _same_pads(
    in_hw: tuple[int, int], k: tuple[int, int], s: tuple[int, int], d: tuple[int, int]
) -> list[int]:
    """TFLite SAME padding as ONNX pads [top, left, bottom, right] (extra pixel at the end)."""
    before, after = [], []
    for i in range(2):
        out = -(-in_hw[i] // s[i])
        total = max((out - 1) * s[i] + (k[i] - 1) * d[i] + 1 - in_hw[i], 0)
        before.append(total // 2)
        after.append(total - total // 2)
    return before + after


class _Builder:
    """Accumulates ONNX nodes and initializers while walking the TFLite operators."""

    def __init__(self, tensors: list[_Tensor]) -> None:
        self.tensors = tensors
        self.nodes: list[onnx.NodeProto] = []
        self.inits: dict[str, np.ndarray] = {}
        self.const: dict[int, np.ndarray] = {}  # folded constants (TFLite layout)
        self.value: dict[int, str] = {}  # tflite tensor -> onnx value name
        self.nchw: dict[int, bool] = {}  # activation stored as NCHW (4-D only)
        self._n = 0

    def fresh(self, hint: str) -> str:
        self._n += 1
        return f"{hint}__{self._n}"

    def node(self, op: str, inputs: list[str], hint: str, **attrs: Any) -> str:
        out = self.fresh(hint)
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def init(self, arr: np.ndarray, hint: str) -> str:
        name = self.fresh(hint)
        self.inits[name] = arr
        return name

    def constant(self, idx: int) -> np.ndarray | None:
        if idx in self.const:
            return self.const[idx]
        t = self.tensors[idx]
        if t.data is not None and t.sparsity is None:
            return t.data
        return None

    def act_in(self, idx: int, want_nchw: bool | None = None) -> str:
        """ONNX name of an activation input; ``want_nchw`` converts 4-D layouts if needed."""
        if idx not in self.value:
            c = self.constant(idx)
            if c is None:
                raise ConversionError(f"tensor {idx} ({self.tensors[idx].name!r}) has no value")
            if want_nchw and c.ndim == 4:
                c = c.transpose(_NHWC_TO_NCHW)
            return self.init(np.ascontiguousarray(c), "const")
        name = self.value[idx]
        if want_nchw is None or len(self.tensors[idx].shape) != 4:
            return name
        if self.nchw[idx] and not want_nchw:
            return self.node("Transpose", [name], "to_nhwc", perm=list(_NCHW_TO_NHWC))
        if not self.nchw[idx] and want_nchw:
            return self.node("Transpose", [name], "to_nchw", perm=list(_NHWC_TO_NCHW))
        return name

    def set_out(self, idx: int, name: str, nchw: bool) -> None:
        self.value[idx] = name
        self.nchw[idx] = nchw and len(self.tensors[idx].shape) == 4

    def activation(self, name: str, act: int, hint: str) -> str:
        if act == _ACT_NONE:
            return name
        if act == _ACT_RELU:
            return self.node("Relu", [name], hint + "_relu")
        if act == _ACT_RELU6:
            lo, hi = (
                self.init(np.array(0, dtype=np.float32), "zero"),
                self.init(np.array(6, dtype=np.float32), "six"),
            )
            return self.node("Clip", [name, lo, hi], hint + "_relu6")
        if act == _ACT_RELU_N1_TO_1:
            lo, hi = (
                self.init(np.array(-1, dtype=np.float32), "m1"),
                self.init(np.array(1, dtype=np.float32), "p1"),
            )
            return self.node("Clip", [name, lo, hi], hint + "_relu1")
        if act == _ACT_TANH:
            # The TFLite kernels clamp with CalculateActivationRange, which knows only the
            # RELU family: a fused TANH is not applied by the reference runtime, nor here.
            return name
        raise ConversionError(f"{hint}: unsupported fused activation {act}")


def _options(op: tflite.Operator, cls: type) -> Any:
    opts = cls()
    table = op.BuiltinOptions()
    if table is None:
        return None
    opts.Init(table.Bytes, table.Pos)
    return opts


def _inputs(op: tflite.Operator) -> list[int]:
    return [int(i) for i in op.InputsAsNumpy()] if op.InputsLength() else []


def _conv(b: _Builder, op: tflite.Operator, depthwise: bool) -> None:
    ins = _inputs(op)
    x_t, w_t = b.tensors[ins[0]], b.tensors[ins[1]]
    out_idx = int(op.Outputs(0))
    w = b.constant(ins[1])
    if w is None:
        raise ConversionError(f"{w_t.name}: convolution weights must be constant")
    w = w.astype(np.float32)
    if depthwise:
        o = _options(op, tflite.DepthwiseConv2DOptions)
        c_in = x_t.shape[3]
        weight = w.transpose(3, 0, 1, 2)  # [1,KH,KW,C*M] -> [C*M,1,KH,KW]
        group = c_in
    else:
        o = _options(op, tflite.Conv2DOptions)
        weight = w.transpose(0, 3, 1, 2)  # [O,KH,KW,I] -> [O,I,KH,KW]
        group = 1
    assert o is not None
    stride = (o.StrideH(), o.StrideW())
    dil = (o.DilationHFactor(), o.DilationWFactor())
    k = (weight.shape[2], weight.shape[3])
    if o.Padding() == _PADDING_SAME:
        pads = _same_pads((x_t.shape[1], x_t.shape[2]), k, stride, dil)
    else:
        pads = [0, 0, 0, 0]
    inputs = [b.act_in(ins[0], True), b.init(np.ascontiguousarray(weight), "w")]
    if len(ins) > 2 and ins[2] >= 0:
        bias = b.constant(ins[2])
        if bias is None:
            raise ConversionError(f"{b.tensors[ins[2]].name}: bias must be constant")
        inputs.append(b.init(bias.astype(np.float32).reshape(-1), "b"))
    y = b.node(
        "Conv",
        inputs,
        "conv",
        kernel_shape=list(k),
        strides=list(stride),
        dilations=list(dil),
        pads=pads,
        group=group,
    )
    y = b.activation(y, o.FusedActivationFunction(), "conv")
    b.set_out(out_idx, y, True)


def _binary(b: _Builder, op: tflite.Operator, onnx_op: str, opts_cls: type) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    out_nchw = len(b.tensors[out_idx].shape) == 4
    names = []
    for i in ins:
        c = b.constant(i) if i not in b.value else None
        if c is not None and out_nchw:
            c = c.astype(np.float32)
            if c.ndim == 4:
                c = c.transpose(_NHWC_TO_NCHW)
            elif c.ndim == 1 and c.size > 1:
                c = c.reshape(1, -1, 1, 1)
            elif c.ndim not in (0, 1):
                raise ConversionError(f"{onnx_op}: cannot broadcast constant of shape {c.shape}")
            names.append(b.init(np.ascontiguousarray(c), "const"))
        else:
            names.append(b.act_in(i, out_nchw))
    y = b.node(onnx_op, names, onnx_op.lower())
    o = _options(op, opts_cls)
    if o is not None:
        y = b.activation(y, o.FusedActivationFunction(), onnx_op.lower())
    b.set_out(out_idx, y, out_nchw)


def _pad(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    pads = b.constant(ins[1])
    if pads is None:
        raise ConversionError("PAD: paddings must be constant")
    pads = pads.astype(np.int64).reshape(-1, 2)
    nchw = len(b.tensors[ins[0]].shape) == 4
    if nchw:
        pads = pads[list(_NHWC_TO_NCHW)]
    onnx_pads = np.concatenate([pads[:, 0], pads[:, 1]])
    y = b.node("Pad", [b.act_in(ins[0], nchw), b.init(onnx_pads, "pads")], "pad")
    b.set_out(out_idx, y, nchw)


def _pool(b: _Builder, op: tflite.Operator, onnx_op: str) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    o = _options(op, tflite.Pool2DOptions)
    assert o is not None
    k = (o.FilterHeight(), o.FilterWidth())
    s = (o.StrideH(), o.StrideW())
    x_t = b.tensors[ins[0]]
    if o.Padding() == _PADDING_SAME:
        pads = _same_pads((x_t.shape[1], x_t.shape[2]), k, s, (1, 1))
    else:
        pads = [0, 0, 0, 0]
    attrs: dict[str, object] = {"kernel_shape": list(k), "strides": list(s), "pads": pads}
    if onnx_op == "AveragePool":
        attrs["count_include_pad"] = 0
    y = b.node(onnx_op, [b.act_in(ins[0], True)], onnx_op.lower(), **attrs)
    y = b.activation(y, o.FusedActivationFunction(), onnx_op.lower())
    b.set_out(out_idx, y, True)


def _resize_bilinear(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    o = _options(op, tflite.ResizeBilinearOptions)
    in_shape, out_shape = b.tensors[ins[0]].shape, b.tensors[out_idx].shape
    if o is not None and o.AlignCorners():
        mode = "align_corners"
    elif o is not None and o.HalfPixelCenters():
        mode = "half_pixel"
    else:
        mode = "asymmetric"
    x = b.act_in(ins[0], True)
    attrs = {"mode": "linear", "coordinate_transformation_mode": mode}
    ratios = (out_shape[1] / in_shape[1], out_shape[2] / in_shape[2])
    if all(r == int(r) for r in ratios):  # exact in float32: scales
        scales = np.array([1.0, 1.0, *ratios], dtype=np.float32)
        y = b.node("Resize", [x, "", b.init(scales, "scales")], "resize", **attrs)
    else:  # sizes, so that floor(in × scale) cannot round to the wrong size
        n_c = b.node(
            "Slice",
            [
                b.node("Shape", [x], "shape"),
                b.init(np.array([0], dtype=np.int64), "start"),
                b.init(np.array([2], dtype=np.int64), "end"),
            ],
            "batch_channels",
        )
        hw = b.init(np.array(out_shape[1:3], dtype=np.int64), "hw")
        sizes = b.node("Concat", [n_c, hw], "sizes", axis=0)
        y = b.node("Resize", [x, "", "", sizes], "resize", **attrs)
    b.set_out(out_idx, y, True)


def _reshape(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    in_t, out_t = b.tensors[ins[0]], b.tensors[out_idx]
    shape = list(out_t.shape)
    if not shape or not in_t.shape or shape[0] != in_t.shape[0] or shape[0] != 1:
        raise ConversionError(
            f"RESHAPE {in_t.name}: expected batch-1 input and output, got {in_t.shape} -> {shape}"
        )
    shape[0] = -1  # dynamic batch
    x = b.act_in(ins[0], False)  # element order of TFLite (NHWC)
    y = b.node("Reshape", [x, b.init(np.array(shape, dtype=np.int64), "shape")], "reshape")
    b.set_out(out_idx, y, False)


def _concat(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    o = _options(op, tflite.ConcatenationOptions)
    assert o is not None
    rank = len(b.tensors[out_idx].shape)
    axis = o.Axis() % rank
    nchw = rank == 4
    if nchw:
        axis = _NHWC_TO_NCHW.index(axis)
    # TFLite's CONCATENATION kernel ignores its fused activation for float tensors; so do we.
    y = b.node("Concat", [b.act_in(i, nchw) for i in ins], "concat", axis=axis)
    b.set_out(out_idx, y, nchw)


def _depth_to_space(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    o = _options(op, tflite.DepthToSpaceOptions)
    assert o is not None
    y = b.node(
        "DepthToSpace",
        [b.act_in(ins[0], True)],
        "d2s",
        blocksize=o.BlockSize(),
        mode="DCR",
    )
    b.set_out(int(op.Outputs(0)), y, True)


def _unary(b: _Builder, op: tflite.Operator, onnx_op: str, **attrs: object) -> None:
    ins = _inputs(op)
    out_idx = int(op.Outputs(0))
    nchw = ins[0] in b.nchw and b.nchw[ins[0]]
    y = b.node(onnx_op, [b.act_in(ins[0])], onnx_op.lower(), **attrs)
    b.set_out(out_idx, y, nchw)


def _fold_dequantize(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    t = b.tensors[ins[0]]
    x = b.constant(ins[0])
    if x is None:
        raise ConversionError(f"DEQUANTIZE {t.name}: only constant inputs are supported")
    if x.dtype == np.float16:
        y = x.astype(np.float32)
    elif t.quant_scale is not None:
        shape = [1] * x.ndim
        if t.quant_scale.size > 1:
            shape[t.quant_axis] = -1
        zp = 0 if t.quant_zero_point is None else t.quant_zero_point.reshape(shape)
        y = ((x.astype(np.int64) - zp) * t.quant_scale.reshape(shape)).astype(np.float32)
    else:
        raise ConversionError(f"DEQUANTIZE {t.name}: no scale for dtype {x.dtype}")
    b.const[int(op.Outputs(0))] = y


def _fold_densify(b: _Builder, op: tflite.Operator) -> None:
    ins = _inputs(op)
    t = b.tensors[ins[0]]
    if t.data is None or t.sparsity is None:
        raise ConversionError(f"DENSIFY {t.name}: expected a sparse constant")
    b.const[int(op.Outputs(0))] = densify(t.data, t.shape, t.sparsity)


_HANDLERS: dict[str, Callable[[_Builder, tflite.Operator], None]] = {
    "CONV_2D": lambda b, op: _conv(b, op, depthwise=False),
    "DEPTHWISE_CONV_2D": lambda b, op: _conv(b, op, depthwise=True),
    "ADD": lambda b, op: _binary(b, op, "Add", tflite.AddOptions),
    "MUL": lambda b, op: _binary(b, op, "Mul", tflite.MulOptions),
    "SUB": lambda b, op: _binary(b, op, "Sub", tflite.SubOptions),
    "PAD": _pad,
    "MAX_POOL_2D": lambda b, op: _pool(b, op, "MaxPool"),
    "AVERAGE_POOL_2D": lambda b, op: _pool(b, op, "AveragePool"),
    "RESIZE_BILINEAR": _resize_bilinear,
    "RESHAPE": _reshape,
    "CONCATENATION": _concat,
    "DEPTH_TO_SPACE": _depth_to_space,
    "LOGISTIC": lambda b, op: _unary(b, op, "Sigmoid"),
    "RELU": lambda b, op: _unary(b, op, "Relu"),
    "TANH": lambda b, op: _unary(b, op, "Tanh"),
    "DEQUANTIZE": _fold_dequantize,
    "DENSIFY": _fold_densify,
}


def _value_info(name: str, shape: tuple[int, ...]) -> onnx.ValueInfoProto:
    dims: list[int | str] = [BATCH_DIM, *shape[1:]] if shape else []
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, dims)


def tflite_to_onnx(
    data: bytes, graph_name: str = "tflite", outputs: Sequence[str] | None = None
) -> onnx.ModelProto:
    """Convert a serialized float TFLite model (one subgraph, NHWC) to an ONNX model.

    ``outputs``: TFLite output names to keep (default: all); the parts of the graph that only
    feed the others are left out (e.g. BlazePose's segmentation and heatmap heads).
    """
    model = tflite.Model.GetRootAsModel(data, 0)
    if model.SubgraphsLength() != 1:
        raise ConversionError(f"expected 1 subgraph, got {model.SubgraphsLength()}")
    graph = model.Subgraphs(0)
    tensors = _read_tensors(model, graph)
    b = _Builder(tensors)

    graph_inputs = []
    for i in range(graph.InputsLength()):
        t = tensors[graph.Inputs(i)]
        if t.dtype is not np.float32 or len(t.shape) != 4 or t.shape[0] != 1:
            raise ConversionError(
                f"input {t.name!r}: expected float32 [1, H, W, C], got {t.dtype} {t.shape}"
            )
        graph_inputs.append(_value_info(t.name, t.shape))
        b.set_out(t.index, t.name, False)

    for i in range(graph.OperatorsLength()):
        op = graph.Operators(i)
        oc = model.OperatorCodes(op.OpcodeIndex())
        code = max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())
        name = BUILTIN_OPCODE2NAME.get(code, f"#{code}")
        handler = _HANDLERS.get(name)
        if handler is None:
            raise ConversionError(f"operator {i}: unsupported TFLite op {name}")
        handler(b, op)

    all_outputs = [tensors[graph.Outputs(i)] for i in range(graph.OutputsLength())]
    names = [t.name for t in all_outputs]
    wanted = names if outputs is None else list(outputs)
    unknown = [n for n in wanted if n not in names]
    if unknown or not wanted:
        raise ConversionError(f"outputs: expected a non-empty subset of {names}, got {wanted}")
    graph_outputs = []
    for t in all_outputs:
        if t.name not in wanted:
            continue
        src = b.act_in(t.index, False)
        b.nodes.append(helper.make_node("Identity", [src], [t.name], name=f"out_{t.name}"))
        graph_outputs.append(_value_info(t.name, t.shape))
    nodes = needed_nodes(b.nodes, wanted)
    used = {i for n in nodes for i in n.input}
    inits = [numpy_helper.from_array(np.asarray(v), k) for k, v in b.inits.items() if k in used]
    return finish(assemble(nodes, inits, graph_inputs, graph_outputs, name=graph_name,
                           opset=OPSET, producer="xnect_models.tflite"))  # fmt: skip


def convert_tflite(src: Path, dst: Path, outputs: Sequence[str] | None = None) -> None:
    """Convert the TFLite file ``src`` to an ONNX file ``dst`` with a dynamic batch dimension.

    The ONNX input is NHWC float32 ``[N, H, W, C]``; outputs keep the TFLite names and layouts
    with the batch dimension ``N``. ``outputs`` keeps only those TFLite outputs (and what they
    need): for BlazePose landmarks, ``LANDMARK_OUTPUTS`` drops the segmentation and heatmap
    heads and halves the run time. Written atomically (temporary file, then rename).
    """
    src, dst = Path(src), Path(dst)
    model = tflite_to_onnx(src.read_bytes(), graph_name=src.stem, outputs=outputs)
    with atomic_path(dst) as tmp:
        onnx.save(model, str(tmp))
