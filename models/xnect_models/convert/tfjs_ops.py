"""TFJS ops → ONNX nodes: the ``_Builder`` that names and emits ONNX nodes and constants,
and one converter per TensorFlow op the converted graphs use (registered in
``_CONVERTERS``; anything else raises ``UnsupportedOpError``). Tensors keep TensorFlow's NHWC
layout; convolutions and pools are wrapped in NHWC→NCHW→NHWC transposes. Part of
``xnect_models.convert.tfjs``.
"""

from __future__ import annotations

import base64
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from xnect_models.convert.onnx_graph import assemble
from xnect_models.convert.tfjs_reader import (
    _TF_DTYPES,
    TfjsGraph,
    UnsupportedOpError,
    _attr,
    _onnx_dtype,
    _split_tensor,
    tensor_name,
)

OPSET = 18
INT64_MAX = np.iinfo(np.int64).max
INT64_MIN = np.iinfo(np.int64).min


@dataclass
class _Builder:
    graph: TfjsGraph
    nodes: list[onnx.NodeProto] = field(default_factory=list)
    initializers: dict[str, onnx.TensorProto] = field(default_factory=dict)
    graph_inputs: list[onnx.ValueInfoProto] = field(default_factory=list)
    counter: int = 0
    prefix: str = ""  # for the names this builder invents and for its Const initializers
    rename: dict[str, str] = field(default_factory=dict)  # TF tensor → ONNX name overrides

    def fresh(self, hint: str) -> str:
        self.counter += 1
        return f"{self.prefix}{hint}__{self.counter}"

    def const(self, value: Any, dtype: Any = None) -> str:
        arr = np.asarray(value, dtype=dtype)
        name = self.fresh("const")
        self.initializers[name] = numpy_helper.from_array(arr, name)
        return name

    def i64(self, values: Sequence[int] | int | np.ndarray) -> str:
        return self.const(np.asarray(values, dtype=np.int64))

    def op(
        self, op_type: str, inputs: Sequence[str], outputs: Sequence[str] | int = 1, **attrs: Any
    ) -> list[str]:
        if isinstance(outputs, int):
            outputs = [self.fresh(op_type) for _ in range(outputs)]
        self.nodes.append(
            helper.make_node(
                op_type, list(inputs), list(outputs), name=self.fresh(op_type), **attrs
            )
        )
        return list(outputs)

    def op1(self, op_type: str, inputs: Sequence[str], out: str | None = None, **attrs: Any) -> str:
        return self.op(op_type, inputs, [out] if out else 1, **attrs)[0]

    # -- access to TF tensors -----------------------------------------------------------------

    def value(self, ref: str) -> np.ndarray | None:
        """The constant value of a TF tensor, or None when it is computed at run time."""
        node_name, idx = _split_tensor(ref)
        node = self.graph.nodes.get(node_name)
        if node is None or node["op"] != "Const" or idx != 0:
            return None
        if node_name in self.graph.weights:
            return self.graph.weights[node_name]
        return _inline_const(node)

    def need_value(self, ref: str, node: dict[str, Any], what: str) -> np.ndarray:
        v = self.value(ref)
        if v is None:
            raise UnsupportedOpError(
                f"node {node['name']!r} ({node['op']}): {what} ({ref!r}) must be a constant"
            )
        return v

    def tensor(self, ref: str) -> str:
        """The ONNX tensor for a TF tensor reference (adds the initializer of a Const)."""
        name = tensor_name(ref)
        if name in self.rename:
            return self.rename[name]
        node_name, _ = _split_tensor(name)
        node = self.graph.nodes.get(node_name)
        if node is not None and node["op"] == "Const":
            onnx_name = self.prefix + name
            if onnx_name not in self.initializers:
                v = self.value(name)
                if v is None:
                    raise ValueError(f"Const node {node_name!r} has no value")
                self.initializers[onnx_name] = numpy_helper.from_array(np.asarray(v), onnx_name)
            return onnx_name
        return name

    def to_i64(self, ref: str) -> str:
        v = self.value(ref)
        if v is not None:
            return self.i64(np.asarray(v).astype(np.int64))
        return self.op1("Cast", [self.tensor(ref)], to=TensorProto.INT64)


def _inline_const(node: dict[str, Any]) -> np.ndarray | None:
    t = node.get("attr", {}).get("value", {}).get("tensor")
    if not t:
        return None
    tf_type = t.get("dtype", "DT_FLOAT")
    np_dtype = _TF_DTYPES.get(tf_type, (0, np.float32))[1]
    shape = [int(d.get("size", 1)) for d in t.get("tensorShape", {}).get("dim", [])]
    for key in ("floatVal", "intVal", "int64Val", "boolVal", "doubleVal"):
        if key in t:
            vals: np.ndarray = np.asarray(t[key], dtype=np_dtype)
            count = int(np.prod(shape)) if shape else 1
            if vals.size == 1 and count > 1:
                vals = np.full(count, vals[0], dtype=np_dtype)
            return vals.reshape(shape)
    if "tensorContent" in t:
        raw = base64.b64decode(t["tensorContent"])
        return np.frombuffer(raw, dtype=np_dtype).reshape(shape).copy()
    return None


# --------------------------------------------------------------------------------------------
# Op converters: each takes (builder, node, onnx input names) and writes the node's outputs
# --------------------------------------------------------------------------------------------

_NHWC_TO_NCHW = [0, 3, 1, 2]
_NCHW_TO_NHWC = [0, 2, 3, 1]

Converter = Callable[[_Builder, dict[str, Any], list[str]], None]
_CONVERTERS: dict[str, Converter] = {}


def _register(*ops: str) -> Callable[[Converter], Converter]:
    def deco(fn: Converter) -> Converter:
        for op in ops:
            _CONVERTERS[op] = fn
        return fn

    return deco


def _out(node: dict[str, Any], k: int = 0) -> str:
    return f"{node['name']}:{k}"


def _spatial_attrs(node: dict[str, Any], kernel_hw: Sequence[int]) -> dict[str, Any]:
    """Strides, dilations and padding of an NHWC conv/pool as ONNX attributes."""
    fmt = _attr(node, "data_format", "NHWC")
    if fmt != "NHWC":
        raise UnsupportedOpError(
            f"node {node['name']!r} ({node['op']}): data_format {fmt!r}, expected 'NHWC'"
        )
    strides = _attr(node, "strides", [1, 1, 1, 1])
    dilations = _attr(node, "dilations", [1, 1, 1, 1]) or [1, 1, 1, 1]
    padding = _attr(node, "padding", "VALID")
    attrs: dict[str, Any] = {"strides": [strides[1], strides[2]]}
    if node["op"] not in ("MaxPool", "AvgPool"):
        attrs["dilations"] = [dilations[1], dilations[2]]
    if padding == "SAME":
        if all(k == 1 for k in kernel_hw):
            attrs["pads"] = [0, 0, 0, 0]
        else:
            attrs["auto_pad"] = "SAME_UPPER"
    elif padding == "VALID":
        attrs["pads"] = [0, 0, 0, 0]
    elif padding == "EXPLICIT":
        p = _attr(node, "explicit_paddings", [])
        if len(p) != 8:
            raise ValueError(
                f"node {node['name']!r}: explicit_paddings {p}, expected 8 values (NHWC pairs)"
            )
        attrs["pads"] = [p[2], p[4], p[3], p[5]]
    else:
        raise UnsupportedOpError(f"node {node['name']!r}: padding {padding!r}")
    return attrs


def _activation(b: _Builder, node: dict[str, Any], x: str, fused: list[str], out: str) -> None:
    """Apply the activation part of a fused op (after BiasAdd/FusedBatchNorm) in NCHW."""
    acts = fused[1:]
    if not acts:
        b.op1("Transpose", [x], out, perm=_NCHW_TO_NHWC)
        return
    if len(acts) != 1:
        raise UnsupportedOpError(f"node {node['name']!r}: fused_ops {fused}")
    act = acts[0]
    if act == "Relu":
        y = b.op1("Relu", [x])
    elif act == "Relu6":
        y = b.op1("Clip", [x, b.const(np.float32(0)), b.const(np.float32(6))])
    elif act == "Elu":
        y = b.op1("Elu", [x])
    elif act == "Sigmoid":
        y = b.op1("Sigmoid", [x])
    elif act == "Tanh":
        y = b.op1("Tanh", [x])
    elif act == "LeakyRelu":
        y = b.op1("LeakyRelu", [x], alpha=_attr(node, "leakyrelu_alpha", 0.2))
    elif act == "Prelu":
        alpha = b.need_value(node["input"][3], node, "Prelu alpha")
        y = b.op1("PRelu", [x, b.const(alpha.reshape(-1, 1, 1).astype(np.float32))])
    else:
        raise UnsupportedOpError(f"node {node['name']!r}: fused activation {act!r}")
    b.op1("Transpose", [y], out, perm=_NCHW_TO_NHWC)


def _fused_bias(
    b: _Builder, node: dict[str, Any], w: np.ndarray, out_ch: int
) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    """Fold the BiasAdd / FusedBatchNorm part of a fused conv into (weights OIHW, bias)."""
    fused = _attr(node, "fused_ops", []) or []
    if not fused:
        return w, None, []
    args = node["input"][2:]
    if fused[0] == "BiasAdd":
        bias = b.need_value(args[0], node, "bias").astype(np.float32).reshape(out_ch)
        return w, bias, fused
    if fused[0] == "FusedBatchNorm":
        scale, offset, mean, var = (
            b.need_value(a, node, "batch-norm parameter").astype(np.float64) for a in args[:4]
        )
        eps = float(_attr(node, "epsilon", 0.0))
        k = scale / np.sqrt(var + eps)
        w2 = (w.astype(np.float64) * k.reshape(-1, *([1] * (w.ndim - 1)))).astype(np.float32)
        return w2, (offset - mean * k).astype(np.float32), fused
    raise UnsupportedOpError(f"node {node['name']!r}: fused_ops {fused}")


@_register("Conv2D", "_FusedConv2D")
def _conv2d(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    w_hwio = b.need_value(node["input"][1], node, "filter").astype(np.float32)
    w = np.ascontiguousarray(w_hwio.transpose(3, 2, 0, 1))  # OIHW
    w, bias, fused = _fused_bias(b, node, w, w.shape[0])
    attrs = _spatial_attrs(node, w.shape[2:])
    x = b.op1("Transpose", [ins[0]], perm=_NHWC_TO_NCHW)
    conv_in = [x, b.const(w)] + ([b.const(bias)] if bias is not None else [])
    y = b.op1("Conv", conv_in, kernel_shape=list(w.shape[2:]), **attrs)
    _activation(b, node, y, fused or ["BiasAdd"], _out(node))


@_register("DepthwiseConv2dNative", "FusedDepthwiseConv2dNative")
def _depthwise(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    w_hwcm = b.need_value(node["input"][1], node, "filter").astype(np.float32)
    kh, kw, c, m = w_hwcm.shape
    w = np.ascontiguousarray(w_hwcm.reshape(kh, kw, c * m).transpose(2, 0, 1)[:, None])
    w, bias, fused = _fused_bias(b, node, w, c * m)
    attrs = _spatial_attrs(node, (kh, kw))
    x = b.op1("Transpose", [ins[0]], perm=_NHWC_TO_NCHW)
    conv_in = [x, b.const(w)] + ([b.const(bias)] if bias is not None else [])
    y = b.op1("Conv", conv_in, kernel_shape=[kh, kw], group=c, **attrs)
    _activation(b, node, y, fused or ["BiasAdd"], _out(node))


@_register("MaxPool", "AvgPool")
def _pool(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    ksize = _attr(node, "ksize")
    attrs = _spatial_attrs(node, ksize[1:3])
    x = b.op1("Transpose", [ins[0]], perm=_NHWC_TO_NCHW)
    op_type = "MaxPool" if node["op"] == "MaxPool" else "AveragePool"
    y = b.op1(op_type, [x], kernel_shape=ksize[1:3], **attrs)
    b.op1("Transpose", [y], _out(node), perm=_NCHW_TO_NHWC)


@_register("ResizeBilinear", "ResizeNearestNeighbor")
def _resize(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    align = bool(_attr(node, "align_corners", False))
    half = bool(_attr(node, "half_pixel_centers", False))
    attrs: dict[str, Any]
    if node["op"] == "ResizeBilinear":
        ctm = "align_corners" if align else "half_pixel" if half else "asymmetric"
        attrs = {"mode": "linear", "coordinate_transformation_mode": ctm}
    else:
        ctm = "align_corners" if align else "tf_half_pixel_for_nn" if half else "asymmetric"
        nearest = "round_prefer_ceil" if align else "floor"
        attrs = {"mode": "nearest", "coordinate_transformation_mode": ctm, "nearest_mode": nearest}
    x = b.op1("Transpose", [ins[0]], perm=_NHWC_TO_NCHW)
    nc = b.op1("Shape", [x], start=0, end=2)
    sizes = b.op1("Concat", [nc, b.to_i64(node["input"][1])], axis=0)
    y = b.op1("Resize", [x, "", "", sizes], **attrs)
    b.op1("Transpose", [y], _out(node), perm=_NCHW_TO_NHWC)


@_register("DepthToSpace", "SpaceToDepth")
def _depth_to_space(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    fmt = _attr(node, "data_format", "NHWC")
    if fmt != "NHWC":
        raise UnsupportedOpError(f"node {node['name']!r}: data_format {fmt!r}, expected 'NHWC'")
    x = b.op1("Transpose", [ins[0]], perm=_NHWC_TO_NCHW)
    bs = int(_attr(node, "block_size"))
    if node["op"] == "DepthToSpace":  # TF's NHWC channel order is ONNX's DCR mode
        y = b.op1("DepthToSpace", [x], blocksize=bs, mode="DCR")
    else:
        y = b.op1("SpaceToDepth", [x], blocksize=bs)
    b.op1("Transpose", [y], _out(node), perm=_NCHW_TO_NHWC)


_ELEMENTWISE = {
    "AddV2": "Add",
    "Add": "Add",
    "Sub": "Sub",
    "Mul": "Mul",
    "RealDiv": "Div",
    "Maximum": "Max",
    "Minimum": "Min",
    "Less": "Less",
    "LessEqual": "LessOrEqual",
    "Greater": "Greater",
    "GreaterEqual": "GreaterOrEqual",
    "Equal": "Equal",
    "LogicalAnd": "And",
    "LogicalOr": "Or",
    "LogicalNot": "Not",
    "Pow": "Pow",
    "Sigmoid": "Sigmoid",
    "Tanh": "Tanh",
    "Relu": "Relu",
    "Elu": "Elu",
    "Exp": "Exp",
    "Log": "Log",
    "Abs": "Abs",
    "Neg": "Neg",
    "Sqrt": "Sqrt",
    "Floor": "Floor",
    "Ceil": "Ceil",
    "Round": "Round",
    "Reciprocal": "Reciprocal",
    "Identity": "Identity",
    "AddN": "Sum",
    "Select": "Where",
    "SelectV2": "Where",
}


@_register(*_ELEMENTWISE)
def _elementwise(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1(_ELEMENTWISE[node["op"]], ins, _out(node))


@_register("NotEqual")
def _not_equal(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Not", [b.op1("Equal", ins)], _out(node))


@_register("Relu6")
def _relu6(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Clip", [ins[0], b.const(np.float32(0)), b.const(np.float32(6))], _out(node))


@_register("Rsqrt")
def _rsqrt(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Reciprocal", [b.op1("Sqrt", ins)], _out(node))


@_register("Square")
def _square(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Mul", [ins[0], ins[0]], _out(node))


@_register("SquaredDifference")
def _squared_difference(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    d = b.op1("Sub", ins)
    b.op1("Mul", [d, d], _out(node))


def _is_int(node: dict[str, Any]) -> bool:
    return _attr(node, "T", "DT_FLOAT") in ("DT_INT32", "DT_INT64", "DT_INT8", "DT_UINT8")


@_register("FloorDiv")
def _floordiv(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    if _is_int(node):
        # Exact floor division for integers of any sign: (a - mod(a, b)) / b, mod floored.
        r = b.op1("Mod", ins, fmod=0)
        b.op1("Div", [b.op1("Sub", [ins[0], r]), ins[1]], _out(node))
    else:
        b.op1("Floor", [b.op1("Div", ins)], _out(node))


@_register("FloorMod")
def _floormod(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    if _is_int(node):
        b.op1("Mod", ins, _out(node), fmod=0)
    else:
        q = b.op1("Floor", [b.op1("Div", ins)])
        b.op1("Sub", [ins[0], b.op1("Mul", [q, ins[1]])], _out(node))


@_register("Cast")
def _cast(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Cast", ins, _out(node), to=_onnx_dtype(_attr(node, "DstT"), node))


@_register("Shape", "Size")
def _shape(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    s = b.op1(node["op"], ins)
    b.op1("Cast", [s], _out(node), to=_onnx_dtype(_attr(node, "out_type", "DT_INT32"), node))


@_register("Squeeze")
def _squeeze(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    dims = _attr(node, "squeeze_dims", []) or _attr(node, "axis", []) or []
    if dims:
        b.op1("Squeeze", [ins[0], b.i64(dims)], _out(node))
    else:
        b.op1("Squeeze", [ins[0]], _out(node))


@_register("ExpandDims")
def _expand_dims(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    dim = b.need_value(node["input"][1], node, "dim").reshape(-1)
    b.op1("Unsqueeze", [ins[0], b.i64(dim.astype(np.int64))], _out(node))


@_register("Reshape")
def _reshape(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    shape = b.value(node["input"][1])
    allowzero = int(shape is not None and bool(np.any(np.asarray(shape) == 0)))
    b.op1("Reshape", [ins[0], b.to_i64(node["input"][1])], _out(node), allowzero=allowzero)


@_register("Tile")
def _tile(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Tile", [ins[0], b.to_i64(node["input"][1])], _out(node))


@_register("Fill")
def _fill(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Expand", [ins[1], b.to_i64(node["input"][0])], _out(node))


@_register("Range")
def _range(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Range", ins, _out(node))


@_register("Pack")
def _pack(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    axis = int(_attr(node, "axis", 0))
    parts = [b.op1("Unsqueeze", [x, b.i64([axis])]) for x in ins]
    if len(parts) == 1:
        b.op1("Identity", parts, _out(node))
    else:
        b.op1("Concat", parts, _out(node), axis=axis)


@_register("Unpack")
def _unpack(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    num, axis = int(_attr(node, "num")), int(_attr(node, "axis", 0))
    parts = b.op("Split", [ins[0]], num, axis=axis, num_outputs=num) if num > 1 else [ins[0]]
    for k, part in enumerate(parts):
        b.op1("Squeeze", [part, b.i64([axis])], _out(node, k))


@_register("Split")
def _split(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    axis = int(b.need_value(node["input"][0], node, "axis"))
    num = int(_attr(node, "num_split"))
    outs = [_out(node, k) for k in range(num)]
    if num == 1:
        b.op1("Identity", [ins[1]], outs[0])
    else:
        b.op("Split", [ins[1]], outs, axis=axis, num_outputs=num)


@_register("SplitV")
def _split_v(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    sizes = b.need_value(node["input"][1], node, "size_splits").astype(np.int64)
    axis = int(b.need_value(node["input"][2], node, "axis"))
    if np.any(sizes < 0):
        raise UnsupportedOpError(f"node {node['name']!r}: SplitV sizes {sizes.tolist()} with -1")
    outs = [_out(node, k) for k in range(len(sizes))]
    b.op("Split", [ins[0], b.i64(sizes)], outs, axis=axis)


@_register("ConcatV2")
def _concat(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    axis = int(b.need_value(node["input"][-1], node, "axis"))
    b.op1("Concat", ins[:-1], _out(node), axis=axis)


@_register("Transpose")
def _transpose(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    perm = b.need_value(node["input"][1], node, "perm")
    b.op1("Transpose", [ins[0]], _out(node), perm=[int(p) for p in perm])


@_register("Pad", "PadV2", "MirrorPad")
def _pad(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    pads = b.need_value(node["input"][1], node, "paddings").astype(np.int64)
    onnx_pads = b.i64(np.concatenate([pads[:, 0], pads[:, 1]]))
    if node["op"] == "MirrorPad":
        mode = _attr(node, "mode", "REFLECT").lower()
        if mode != "reflect":
            raise UnsupportedOpError(f"node {node['name']!r}: MirrorPad mode {mode!r}")
        b.op1("Pad", [ins[0], onnx_pads], _out(node), mode="reflect")
    else:
        extra = [ins[2]] if node["op"] == "PadV2" else []
        b.op1("Pad", [ins[0], onnx_pads, *extra], _out(node))


_REDUCE = {
    "Max": "ReduceMax",
    "Min": "ReduceMin",
    "Sum": "ReduceSum",
    "Mean": "ReduceMean",
    "Prod": "ReduceProd",
}


@_register(*_REDUCE)
def _reduce(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    axes = b.need_value(node["input"][1], node, "axes").reshape(-1).astype(np.int64)
    keep = int(bool(_attr(node, "keep_dims", False)))
    b.op1(_REDUCE[node["op"]], [ins[0], b.i64(axes)], _out(node), keepdims=keep)


@_register("ArgMax", "ArgMin")
def _argmax(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    axis = int(b.need_value(node["input"][1], node, "dimension"))
    idx = b.op1(node["op"], [ins[0]], axis=axis, keepdims=0)
    b.op1("Cast", [idx], _out(node), to=_onnx_dtype(_attr(node, "output_type", "DT_INT64"), node))


@_register("TopKV2")
def _topk(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    k = b.op1("Reshape", [b.to_i64(node["input"][1]), b.i64([1])])
    _values, idx = b.op(
        "TopK", [ins[0], k], [_out(node, 0), b.fresh("topk_idx")], axis=-1, largest=1, sorted=1
    )
    b.op1("Cast", [idx], _out(node, 1), to=TensorProto.INT32)


@_register("GatherNd")
def _gather_nd(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("GatherND", [ins[0], b.to_i64(node["input"][1])], _out(node))


@_register("GatherV2")
def _gather(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    axis = int(b.need_value(node["input"][2], node, "axis"))
    if int(_attr(node, "batch_dims", 0)) != 0:
        raise UnsupportedOpError(f"node {node['name']!r}: GatherV2 with batch_dims != 0")
    b.op1("Gather", [ins[0], b.to_i64(node["input"][1])], _out(node), axis=axis)


@_register("Softmax")
def _softmax(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    b.op1("Softmax", ins, _out(node), axis=-1)


@_register("StridedSlice")
def _strided_slice(b: _Builder, node: dict[str, Any], ins: list[str]) -> None:
    begin = b.need_value(node["input"][1], node, "begin").astype(np.int64).reshape(-1)
    end = b.need_value(node["input"][2], node, "end").astype(np.int64).reshape(-1)
    strides = b.need_value(node["input"][3], node, "strides").astype(np.int64).reshape(-1)
    masks = {
        k: int(_attr(node, k, 0))
        for k in ("begin_mask", "end_mask", "ellipsis_mask", "new_axis_mask", "shrink_axis_mask")
    }
    if masks["ellipsis_mask"]:
        rank = _rank_of(b, ins[0])
        if rank is None:
            raise UnsupportedOpError(
                f"node {node['name']!r}: StridedSlice with an ellipsis needs the input rank"
            )
    else:
        rank = None
    plan = strided_slice_plan(begin, end, strides, masks, rank)
    x = ins[0]
    if plan.axes:
        x = b.op1(
            "Slice", [x, b.i64(plan.starts), b.i64(plan.ends), b.i64(plan.axes), b.i64(plan.steps)]
        )
    if plan.squeeze:
        x = b.op1("Squeeze", [x, b.i64(plan.squeeze)])
    if plan.unsqueeze:
        x = b.op1("Unsqueeze", [x, b.i64(plan.unsqueeze)])
    b.op1("Identity", [x], _out(node))


@dataclass(frozen=True)
class SlicePlan:
    """A TF StridedSlice as ONNX Slice (starts/ends/axes/steps) + Squeeze + Unsqueeze axes."""

    starts: list[int]
    ends: list[int]
    axes: list[int]
    steps: list[int]
    squeeze: list[int]
    unsqueeze: list[int]


def strided_slice_plan(
    begin: np.ndarray,
    end: np.ndarray,
    strides: np.ndarray,
    masks: dict[str, int],
    rank: int | None,
) -> SlicePlan:
    """Translate TF StridedSlice's sparse spec (with its five bit masks) into a SlicePlan.

    rank (of the input) is needed only when the ellipsis mask is set.
    """
    n = len(begin)
    bit = lambda mask, i: bool((masks[mask] >> i) & 1)  # noqa: E731
    consumed = sum(
        1 for i in range(n) if not bit("new_axis_mask", i) and not bit("ellipsis_mask", i)
    )
    starts: list[int] = []
    ends: list[int] = []
    axes: list[int] = []
    steps: list[int] = []
    squeeze: list[int] = []
    unsqueeze: list[int] = []
    in_dim = 0
    out_dim = 0
    for i in range(n):
        if bit("ellipsis_mask", i):
            assert rank is not None
            span = rank - consumed
            in_dim += span
            out_dim += span
            continue
        if bit("new_axis_mask", i):
            unsqueeze.append(out_dim)
            out_dim += 1
            continue
        s, e, st = int(begin[i]), int(end[i]), int(strides[i])
        if st == 0:
            raise ValueError(f"StridedSlice: stride 0 at spec index {i}")
        if bit("shrink_axis_mask", i):
            starts.append(s)
            ends.append(s + 1 if s != -1 else INT64_MAX)
            axes.append(in_dim)
            steps.append(1)
            squeeze.append(in_dim)
            in_dim += 1
            continue
        full_begin = bit("begin_mask", i)
        full_end = bit("end_mask", i)
        if not (full_begin and full_end and st == 1):
            starts.append((0 if st > 0 else INT64_MAX) if full_begin else s)
            ends.append((INT64_MAX if st > 0 else INT64_MIN) if full_end else e)
            axes.append(in_dim)
            steps.append(st)
        in_dim += 1
        out_dim += 1
    return SlicePlan(starts, ends, axes, steps, squeeze, unsqueeze)


def _rank_of(b: _Builder, name: str) -> int | None:
    """Rank of an ONNX tensor built so far, by ONNX shape inference (None if unknown)."""
    model = _assemble(b, outputs=[], inputs=b.graph_inputs)
    inferred = onnx.shape_inference.infer_shapes(model)
    for vi in list(inferred.graph.value_info) + list(inferred.graph.input):
        if vi.name == name and vi.type.tensor_type.HasField("shape"):
            return len(vi.type.tensor_type.shape.dim)
    return None


# --------------------------------------------------------------------------------------------
# Whole-graph conversion
# --------------------------------------------------------------------------------------------


def _assemble(
    b: _Builder, outputs: list[onnx.ValueInfoProto], inputs: list[onnx.ValueInfoProto]
) -> onnx.ModelProto:
    return assemble(b.nodes, b.initializers.values(), inputs, outputs, name="tfjs_graph",
                    opset=OPSET, producer="xnect_models.convert.tfjs")  # fmt: skip
