"""The paper's own networks (XNect native): SelecSLS Stage I, Stage II MLP, training, export.

Everything that imports torch lives here and needs the optional ``train`` extra; the runtime
(``xnect.pipeline.native``) needs only ONNX Runtime and the numpy helpers in ``joints`` and
``targets``.
"""
