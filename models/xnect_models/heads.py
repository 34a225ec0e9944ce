"""BlazePose cut in two at its heads, for mixed precision on a CPU (``xnect.pipeline.mixed``).

`ensure_split(path)` writes ``<stem>_backbone<convs>.onnx`` (the model's input → the tensors
its heads start from) and ``<stem>_heads<convs>.onnx`` (those tensors → the model's outputs)
beside the verified fp32 model (once; redone when the fp32 file is newer). Both are the
model's own nodes and weights: run one after the other in fp32 they give the model's outputs
exactly (tests/pipeline/test_mixed.py).

The cut lies before the ``HEAD_CONVS``-th last convolution (BlazePose full: its last 26
nodes, the three heads' final convolutions, on two 288 × 2 × 2 feature maps). Rounding only
those weights' precision is what moves the world joints: in bfloat16 throughout they are a
median 98 mm off fp32, with the heads in fp32 10 mm (`bench/results`, stop 30).
"""

from __future__ import annotations

from pathlib import Path

import onnx

from xnect_models.cache import atomic_path

HEAD_CONVS = 8


def split_paths(path: Path, convs: int = HEAD_CONVS) -> tuple[Path, Path]:
    """Where the backbone and the heads of ``path`` cut before its ``convs``-th last
    convolution live (named by the cut: a file from another cut is never taken for it)."""
    return (
        path.with_name(f"{path.stem}_backbone{convs}{path.suffix}"),
        path.with_name(f"{path.stem}_heads{convs}{path.suffix}"),
    )


def split_heads(
    model: onnx.ModelProto, convs: int = HEAD_CONVS
) -> tuple[onnx.ModelProto, onnx.ModelProto]:
    """(backbone, heads): the model cut before its ``convs``-th last convolution. The heads'
    inputs are the tensors that cross the cut, in the order the heads first use them."""
    nodes = list(model.graph.node)
    at = [i for i, n in enumerate(nodes) if n.op_type == "Conv"]
    if len(at) < convs:
        raise ValueError(f"split_heads: expected ≥ {convs} convolutions, got {len(at)}")
    tail = nodes[at[-convs] :]
    made = {o for n in tail for o in n.output}
    weights = {w.name for w in model.graph.initializer}
    cut = list(
        dict.fromkeys(x for n in tail for x in n.input if x and x not in made and x not in weights)
    )
    inputs = [i.name for i in model.graph.input if i.name not in weights]
    outputs = [o.name for o in model.graph.output]
    extractor = onnx.utils.Extractor(onnx.shape_inference.infer_shapes(model))
    return extractor.extract_model(inputs, cut), extractor.extract_model(cut, outputs)


def ensure_split(path: Path, convs: int = HEAD_CONVS) -> tuple[Path, Path]:
    """The backbone and heads files of the ONNX model ``path`` (written on first use)."""
    path = Path(path)
    paths = split_paths(path, convs)
    if all(p.is_file() and p.stat().st_mtime >= path.stat().st_mtime for p in paths):
        return paths
    for part, dst in zip(split_heads(onnx.load(str(path)), convs), paths, strict=True):
        with atomic_path(dst) as tmp:
            onnx.save(part, str(tmp))
    return paths
