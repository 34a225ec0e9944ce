"""The ONNX side the converters share (``xnect_models.convert.onnx_graph``)."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
from xnect_models.convert.onnx_graph import needed_nodes, scalar_operands


def _broadcast_model(const: np.ndarray, x_shape: list[int | str]) -> onnx.ModelProto:
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, x_shape)
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, None)
    graph = onnx.helper.make_graph(
        [onnx.helper.make_node("Mul", ["x", "c"], ["y"])],
        "g",
        [x],
        [y],
        initializer=[onnx.numpy_helper.from_array(const, "c")],
    )
    return onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 18)])


def test_equal_per_channel_constants_become_scalars_only_where_no_shape_changes() -> None:
    half = np.full((1, 1, 1, 3), 0.5, np.float32)
    model = scalar_operands(_broadcast_model(half, [1, "h", "w", 3]))
    (c,) = model.graph.initializer
    assert list(c.dims) == [] and onnx.numpy_helper.to_array(c) == np.float32(0.5)
    x = np.random.default_rng(0).random((1, 5, 7, 3), np.float32)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    np.testing.assert_array_equal(sess.run(None, {"x": x})[0], x * half)
    # a constant that would widen the other operand (last axis unknown or 1), or whose values
    # differ, is left as it is
    for const, shape in ((half, [1, "h", "w", "c"]), (half, [1, 4, 4, 1]),
                         (np.array([[[[0.5, 1.0, 0.5]]]], np.float32), [1, 4, 4, 3])):  # fmt: skip
        kept = scalar_operands(_broadcast_model(const, shape))
        assert [list(t.dims) for t in kept.graph.initializer] == [[1, 1, 1, 3]]


def test_needed_nodes_are_those_the_outputs_depend_on_in_order() -> None:
    node = onnx.helper.make_node
    nodes = [node("Relu", ["x"], ["a"]), node("Neg", ["x"], ["b"]),
             node("Add", ["a", "x"], ["c"]), node("Abs", ["b"], ["d"])]  # fmt: skip
    assert [n.output[0] for n in needed_nodes(nodes, ["c"])] == ["a", "c"]
    assert [n.output[0] for n in needed_nodes(nodes, ["d", "a"])] == ["a", "b", "d"]
