"""Convert a TFJS graph model (``model.json`` + weight shards) to ONNX, without TensorFlow.

The TFJS "graph-model" format is a TensorFlow GraphDef in JSON (``modelTopology.node``) plus a
``weightsManifest`` naming the binary shards that hold the values of the ``Const`` nodes. This
module reads both with json + numpy and writes an equivalent ONNX graph (opset 18):

- tensors keep TensorFlow's layout (NHWC); convolutions and pools are wrapped in
  NHWC→NCHW→NHWC transposes, which ONNX Runtime's transpose optimiser cancels;
- the graph input keeps its dtype and layout, dimensions that are -1 in the placeholder stay
  symbolic (``batch``, ``height``, ``width`` for a 4-D image input);
- ONNX tensor names are the TensorFlow ones, ``node:k`` for output ``k`` of ``node`` (so the
  MoveNet input is ``input:0`` and its output ``Identity:0``, as in the TFJS signature);
- float16-quantised weights are dequantised to float32, uint8/uint16 affine-quantised weights
  are dequantised with their scale and min.

Only the ops that the converted graphs use are supported; anything else raises
``UnsupportedOpError`` naming the op and the node.

Three modules: ``tfjs_reader`` (model.json and weights → ``TfjsGraph``), ``tfjs_ops`` (the
builder and one converter per op) and this one (the graph: node order, transposes cancelled,
the ONNX model assembled, finished and written with ``onnx_graph``, which ``tflite`` shares).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import onnx
from onnx import helper

from xnect_models.cache import atomic_path
from xnect_models.convert.onnx_graph import finish, value_infos
from xnect_models.convert.tfjs_ops import (
    _CONVERTERS,
    SlicePlan,
    _assemble,
    _Builder,
    strided_slice_plan,
)
from xnect_models.convert.tfjs_reader import (
    TfjsGraph,
    UnsupportedOpError,
    _attr,
    _onnx_dtype,
    _split_tensor,
    load_tfjs_graph,
    read_weights,
    tensor_name,
)

__all__ = [
    "SlicePlan",
    "TfjsGraph",
    "UnsupportedOpError",
    "cancel_transposes",
    "convert_graph",
    "convert_tfjs",
    "load_tfjs_graph",
    "read_weights",
    "strided_slice_plan",
    "tensor_name",
]


def _topo_order(graph: TfjsGraph, outputs: list[str]) -> list[str]:
    """Names of the non-Const nodes the outputs depend on, producers first."""
    order: list[str] = []
    state: dict[str, int] = {}
    for out in outputs:
        root = _split_tensor(out)[0]
        if root not in graph.nodes:
            raise ValueError(f"output {out!r}: no node {root!r} in the graph")
        stack: list[tuple[str, bool]] = [(root, False)]
        while stack:
            name, done = stack.pop()
            if done:
                state[name] = 2
                order.append(name)
                continue
            if state.get(name):
                continue
            state[name] = 1
            stack.append((name, True))
            for ref in graph.nodes[name].get("input", []):
                if ref.startswith("^"):
                    continue
                dep = _split_tensor(ref)[0]
                if dep not in graph.nodes:
                    raise ValueError(f"node {name!r}: input {ref!r} names no node")
                if not state.get(dep):
                    stack.append((dep, False))
    return [n for n in order if graph.nodes[n]["op"] != "Const"]


def _input_value_info(node: dict[str, Any]) -> onnx.ValueInfoProto:
    shape = _attr(node, "shape", None)
    dims: list[int | str] | None = None
    if shape is not None:
        names = {0: "batch", 1: "height", 2: "width"} if len(shape) == 4 else {0: "batch"}
        dims = [d if d >= 0 else names.get(i, f"d{i}") for i, d in enumerate(shape)]
    return helper.make_tensor_value_info(
        f"{node['name']}:0", _onnx_dtype(_attr(node, "dtype", "DT_FLOAT"), node), dims
    )


def _subgraph_inputs(node: onnx.NodeProto) -> set[str]:
    """Names a node's subgraphs (Loop bodies) read, from their own or the outer scope."""
    names: set[str] = set()
    for a in node.attribute:
        for g in ([a.g] if a.HasField("g") else []) + list(a.graphs):
            for n in g.node:
                names.update(n.input)
                names |= _subgraph_inputs(n)
    return names


def cancel_transposes(nodes: list[onnx.NodeProto], keep: set[str]) -> list[onnx.NodeProto]:
    """Remove Transpose pairs that undo each other (NCHW→NHWC→NCHW between convolutions).

    A Transpose whose input comes from a Transpose with the inverse permutation is bypassed;
    producers left without consumers are dropped. Tensors in ``keep`` (graph outputs) and
    tensors read by subgraphs are never bypassed.
    """
    protected = set(keep)
    for n in nodes:
        protected |= _subgraph_inputs(n)
    producer = {o: n for n in nodes for o in n.output}
    alias: dict[str, str] = {}
    for n in nodes:
        if n.op_type != "Transpose" or n.output[0] in protected:
            continue
        src = producer.get(n.input[0])
        if src is None or src.op_type != "Transpose":
            continue
        p1 = list(next(a.ints for a in src.attribute if a.name == "perm"))
        p2 = list(next(a.ints for a in n.attribute if a.name == "perm"))
        if len(p1) == len(p2) and all(p1[p2[i]] == i for i in range(len(p2))):
            alias[n.output[0]] = src.input[0]

    def resolve(name: str) -> str:
        while name in alias:
            name = alias[name]
        return name

    out = []
    for n in nodes:
        if n.output[0] in alias:
            continue
        n2 = copy.deepcopy(n)
        n2.input[:] = [resolve(i) for i in n.input]
        out.append(n2)
    # Drop nodes whose outputs nobody reads any more (in reverse order, so chains go too).
    used = set(protected)
    kept: list[onnx.NodeProto] = []
    for n in reversed(out):
        if any(o in used for o in n.output) or not n.output:
            kept.append(n)
            used.update(n.input)
    return kept[::-1]


def _convert_nodes(b: _Builder, graph: TfjsGraph, order: list[str]) -> None:
    for name in order:
        node = graph.nodes[name]
        if node["op"] == "Placeholder":
            continue
        conv = _CONVERTERS.get(node["op"])
        if conv is None:
            raise UnsupportedOpError(
                f"node {name!r}: op {node['op']!r} is not supported by the TFJS converter"
            )
        ins = [b.tensor(r) for r in node.get("input", []) if not r.startswith("^")]
        conv(b, node, ins)


def _typed(infos: dict[str, onnx.ValueInfoProto], names: list[str]) -> list[onnx.ValueInfoProto]:
    out = []
    for w in names:
        vi = infos.get(w)
        if vi is None:
            raise ValueError(f"output {w!r}: ONNX shape inference could not type it")
        out.append(vi)
    return out


def convert_graph(graph: TfjsGraph, outputs: list[str] | None = None) -> onnx.ModelProto:
    """Convert a parsed TFJS graph to an ONNX model computing the given TF output tensors."""
    wanted = [tensor_name(o) for o in (outputs or graph.outputs)]
    b = _Builder(graph)
    order = _topo_order(graph, wanted)
    inputs = [
        _input_value_info(graph.nodes[n]) for n in order if graph.nodes[n]["op"] == "Placeholder"
    ]
    b.graph_inputs = inputs
    _convert_nodes(b, graph, order)
    for w in wanted:  # a Const requested as an output
        if graph.nodes[_split_tensor(w)[0]]["op"] == "Const":
            b.tensor(w)
    b.nodes = cancel_transposes(b.nodes, set(wanted))
    out_infos = _typed(value_infos(_assemble(b, [], inputs)), wanted)
    return finish(_assemble(b, out_infos, inputs))


def convert_tfjs(
    model_json: Path,
    dst: Path,
    *,
    outputs: list[str] | None = None,
) -> None:
    """Convert the TFJS graph model at ``model_json`` (weights next to it) to ONNX at ``dst``.

    outputs: TF tensor names (``node`` or ``node:k``) to expose as graph outputs, e.g. to cut a
    graph before its post-processing; default: the model's signature outputs. The ONNX input
    and output names are the TF tensor names (``input:0``, ``Identity:0``, ...). The file is
    written atomically (``xnect_models.cache.atomic_path``).
    """
    model = convert_graph(load_tfjs_graph(Path(model_json)), outputs)
    with atomic_path(Path(dst)) as tmp:
        onnx.save(model, str(tmp))
