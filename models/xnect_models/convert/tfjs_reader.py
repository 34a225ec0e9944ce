"""TFJS graph models, read: ``model.json`` (a TensorFlow GraphDef in JSON) and its weight
shards (``weightsManifest``) → ``TfjsGraph`` of nodes and numpy weights, with json + numpy
only. float16-quantised weights are dequantised to float32, uint8/uint16 affine-quantised
weights with their scale and min. Part of ``xnect_models.convert.tfjs``.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from onnx import TensorProto

_TF_DTYPES: dict[str, tuple[int, type]] = {
    "DT_FLOAT": (TensorProto.FLOAT, np.float32),
    "DT_HALF": (TensorProto.FLOAT16, np.float16),
    "DT_DOUBLE": (TensorProto.DOUBLE, np.float64),
    "DT_INT32": (TensorProto.INT32, np.int32),
    "DT_INT64": (TensorProto.INT64, np.int64),
    "DT_UINT8": (TensorProto.UINT8, np.uint8),
    "DT_INT8": (TensorProto.INT8, np.int8),
    "DT_BOOL": (TensorProto.BOOL, np.bool_),
}

_MANIFEST_DTYPES: dict[str, type] = {
    "float32": np.float32,
    "float16": np.float16,
    "int32": np.int32,
    "int64": np.int64,
    "uint8": np.uint8,
    "uint16": np.uint16,
    "int8": np.int8,
    "int16": np.int16,
    "bool": np.bool_,
}


class UnsupportedOpError(NotImplementedError):
    """A TensorFlow op (or an attribute value of it) that the converter cannot express."""


# --------------------------------------------------------------------------------------------
# Reading the TFJS files
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TfjsGraph:
    """A parsed TFJS graph model.

    nodes:   GraphDef nodes (dicts with name, op, input, attr) by name, in file order.
    weights: values of the Const nodes, by node name (float weights as float32).
    inputs:  signature input tensor names (``node:k``); outputs likewise.
    """

    nodes: dict[str, dict[str, Any]]
    weights: dict[str, np.ndarray]
    inputs: list[str]
    outputs: list[str]


def tensor_name(ref: str) -> str:
    """TF input reference → canonical tensor name: ``a`` → ``a:0``, ``a:1`` stays."""
    ref = ref.lstrip("^")
    _head, sep, tail = ref.rpartition(":")
    if sep and tail.isdigit():
        return ref
    return f"{ref}:0"


def _split_tensor(name: str) -> tuple[str, int]:
    head, _, tail = tensor_name(name).rpartition(":")
    return head, int(tail)


def read_weights(manifest: list[dict[str, Any]], base_dir: Path) -> dict[str, np.ndarray]:
    """Decode the ``weightsManifest`` groups of a TFJS model into arrays by weight name.

    Weights stored as float16 (``quantization.dtype == "float16"``) come back as float32;
    uint8/uint16 affine-quantised weights are dequantised (``q * scale + min``).
    """
    out: dict[str, np.ndarray] = {}
    for group in manifest:
        data = b"".join((base_dir / p).read_bytes() for p in group["paths"])
        offset = 0
        for spec in group["weights"]:
            name, shape, dtype = spec["name"], [int(d) for d in spec["shape"]], spec["dtype"]
            count = int(np.prod(shape)) if shape else 1
            quant = spec.get("quantization")
            stored = quant["dtype"] if quant else dtype
            if dtype == "string" or stored not in _MANIFEST_DTYPES:
                raise UnsupportedOpError(
                    f"weight {name!r}: stored dtype {stored!r} not supported "
                    f"(expected one of {sorted(_MANIFEST_DTYPES)})"
                )
            np_dtype = np.dtype(_MANIFEST_DTYPES[stored])
            nbytes = count * np_dtype.itemsize
            if offset + nbytes > len(data):
                raise ValueError(
                    f"weight {name!r}: needs bytes {offset}..{offset + nbytes}, "
                    f"shards hold only {len(data)}"
                )
            arr = np.frombuffer(data, dtype=np_dtype, count=count, offset=offset).reshape(shape)
            offset += nbytes
            if quant and stored == "float16":
                arr = arr.astype(np.float32)
            elif quant and stored in ("uint8", "uint16"):
                arr = (arr.astype(np.float32) * float(quant["scale"]) + float(quant["min"])).astype(
                    _MANIFEST_DTYPES[dtype]
                )
            out[name] = np.array(arr, dtype=_MANIFEST_DTYPES[dtype])
        if offset != len(data):
            raise ValueError(
                f"weights group {group['paths']}: decoded {offset} bytes of {len(data)}"
            )
    return out


def load_tfjs_graph(model_json: Path) -> TfjsGraph:
    """Read ``model.json`` and its weight shards (looked up next to it)."""
    model_json = Path(model_json)
    doc = json.loads(model_json.read_text())
    if doc.get("format") not in (None, "graph-model"):
        raise ValueError(
            f"{model_json}: format {doc.get('format')!r}, expected a TFJS 'graph-model'"
        )
    nodes = {n["name"]: n for n in doc["modelTopology"]["node"]}
    weights = read_weights(doc["weightsManifest"], model_json.parent)
    sig = doc.get("signature") or {}
    inputs = [tensor_name(v["name"]) for v in (sig.get("inputs") or {}).values()]
    outputs = [tensor_name(v["name"]) for v in (sig.get("outputs") or {}).values()]
    if not inputs:
        inputs = [f"{n}:0" for n, nd in nodes.items() if nd["op"] == "Placeholder"]
    if not outputs:
        consumed = {_split_tensor(i)[0] for nd in nodes.values() for i in nd.get("input", [])}
        outputs = [f"{n}:0" for n, nd in nodes.items() if n not in consumed and nd["op"] != "Const"]
    return TfjsGraph(nodes=nodes, weights=weights, inputs=inputs, outputs=outputs)


# --------------------------------------------------------------------------------------------
# Attribute helpers
# --------------------------------------------------------------------------------------------


def _attr(node: dict[str, Any], key: str, default: Any = None) -> Any:
    """Decode one GraphDef attribute: strings from base64, ints from their JSON strings."""
    a = node.get("attr", {}).get(key)
    if a is None:
        return default
    if "s" in a:
        return base64.b64decode(a["s"]).decode()
    if "i" in a:
        return int(a["i"])
    if "f" in a:
        return float(a["f"])
    if "b" in a:
        return bool(a["b"])
    if "type" in a:
        return a["type"]
    if "list" in a:
        lst = a["list"]
        if "i" in lst:
            return [int(v) for v in lst["i"]]
        if "s" in lst:
            return [base64.b64decode(v).decode() for v in lst["s"]]
        if "f" in lst:
            return [float(v) for v in lst["f"]]
        return []
    if "shape" in a:
        return [int(d.get("size", -1)) for d in a["shape"].get("dim", [])]
    return default


def _onnx_dtype(tf_type: str, node: dict[str, Any]) -> int:
    if tf_type not in _TF_DTYPES:
        raise UnsupportedOpError(
            f"node {node['name']!r} ({node['op']}): dtype {tf_type!r} not supported "
            f"(expected one of {sorted(_TF_DTYPES)})"
        )
    return _TF_DTYPES[tf_type][0]


# --------------------------------------------------------------------------------------------
# ONNX graph builder
# --------------------------------------------------------------------------------------------
