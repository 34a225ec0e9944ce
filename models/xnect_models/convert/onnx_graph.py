"""The ONNX side that both converters (``tfjs``, ``tflite``) share: the model's assembly, the
nodes that given outputs need, ONNX shape inference as a name → value-info map, and the pass
every converted model ends with (``finish``: uniform constants as scalars, then the checker).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import onnx
from onnx import helper, numpy_helper

IR_VERSION = 8
_BROADCAST_OPS = frozenset({"Add", "Sub", "Mul", "Div"})


def assemble(
    nodes: Sequence[onnx.NodeProto],
    initializers: Iterable[onnx.TensorProto],
    inputs: Sequence[onnx.ValueInfoProto],
    outputs: Sequence[onnx.ValueInfoProto],
    *,
    name: str,
    opset: int,
    producer: str,
) -> onnx.ModelProto:
    """One-graph ONNX model (default domain at ``opset``, IR version 8) of the given parts;
    only the initializers that a node or an output uses are kept, in their order."""
    used = {i for n in nodes for i in n.input} | {o.name for o in outputs}
    inits = [t for t in initializers if t.name in used]
    graph = helper.make_graph(list(nodes), name, list(inputs), list(outputs), initializer=inits)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", opset)], producer_name=producer
    )
    model.ir_version = IR_VERSION
    return model


def needed_nodes(nodes: Sequence[onnx.NodeProto], outputs: Iterable[str]) -> list[onnx.NodeProto]:
    """The nodes (in their order) that the named outputs depend on."""
    producer = {o: n for n in nodes for o in n.output}
    needed: set[str] = set()
    stack = list(outputs)
    while stack:
        v = stack.pop()
        if v in needed:
            continue
        needed.add(v)
        if v in producer:
            stack.extend(i for i in producer[v].input if i)
    return [n for n in nodes if any(o in needed for o in n.output)]


def value_infos(model: onnx.ModelProto) -> dict[str, onnx.ValueInfoProto]:
    """Every value's inferred type and shape (ONNX shape inference), the inputs' as given."""
    inferred = onnx.shape_inference.infer_shapes(model)
    infos = {vi.name: vi for vi in inferred.graph.value_info}
    infos.update({vi.name: vi for vi in model.graph.input})
    return infos


def _known_dims(info: onnx.ValueInfoProto | None) -> list[int | None] | None:
    """A value's inferred dimensions (None where symbolic), or None when its shape is unknown."""
    if info is None or not info.type.tensor_type.HasField("shape"):
        return None
    dims = info.type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else None for d in dims]


def _spans(dims: list[int | None] | None, const: tuple[int, ...]) -> bool:
    """Whether a value of ``dims`` broadcast with a constant of shape ``const`` keeps its shape:
    every axis where the constant is longer than 1 is known to have that length."""
    if dims is None or len(dims) < len(const):
        return False
    return all(c == 1 or dims[len(dims) - len(const) + i] == c for i, c in enumerate(const))


def scalar_operands(model: onnx.ModelProto) -> onnx.ModelProto:
    """Constant operands of Add/Sub/Mul/Div whose values are all equal become scalars, where the
    other operand already spans the constant's shape (no output shape changes).

    TFJS writes a per-channel (1, 1, 1, 3) constant for MoveNet's input normalisation although
    the three channels are equal; ONNX Runtime broadcasts a scalar much faster than a short
    innermost axis (MoveNet at 256 px, one thread: 23.1 → 20.0 ms). The values computed are
    identical. Changes ``model`` in place and returns it."""
    infos = value_infos(model)
    inits = {t.name: t for t in model.graph.initializer}
    scalars: dict[str, str] = {}
    for node in model.graph.node:
        if node.op_type not in _BROADCAST_OPS or len(node.input) != 2:
            continue
        for k, name in enumerate(node.input):
            init = inits.get(name)
            if init is None or len(init.dims) == 0:
                continue
            values = numpy_helper.to_array(init)
            other = _known_dims(infos.get(node.input[1 - k]))
            if values.size < 2 or not np.all(values == values.flat[0]):
                continue
            if not _spans(other, tuple(init.dims)):
                continue
            if name not in scalars:
                scalars[name] = f"{name}/scalar"
                model.graph.initializer.append(
                    numpy_helper.from_array(np.array(values.flat[0]), scalars[name])
                )
            node.input[k] = scalars[name]
    used = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
    kept = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    return model


def finish(model: onnx.ModelProto) -> onnx.ModelProto:
    """A converter's last step: ``scalar_operands``, then ONNX's checker. Returns the model."""
    model = scalar_operands(model)
    onnx.checker.check_model(model)
    return model
