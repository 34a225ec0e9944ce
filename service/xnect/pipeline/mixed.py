"""BlazePose in mixed precision on a CPU that computes bfloat16 natively (AVX512_BF16, AMX):
the backbone on OpenVINO in bf16, the heads' last convolutions in fp32 on ONNX Runtime
(``xnect_models.heads`` cuts the verified fp32 model in two).

Why: a crop takes 1.3–1.6× less time there (Zen 5, one thread: 4.2–5.1 ms against 6.5–6.8).
Against fp32 on real crops the 2D landmarks move a median 0.5 px (p90 2.0–2.6) in the 256 px
crop, the world joints 10 mm (p90 35–37), the person flag by up to 0.13. In bf16 throughout
the world joints moved 98 mm: the heads need fp32 (the pipeline notes, "Precision";
`bench/results`, stop 30). The flag's shift decides too much for a new person (a walker
half in the frame 0.58 → 0.47, under the 0.5 a new person needs; a mocap camera on a wall
over the 0.8 a weak proposal needs), so only the people followed from the previous frame
run here (``DefaultEstimator(follower=)``); new people keep fp32.

``precision`` ``auto`` (the default) takes this for BlazePose full where ``native_bf16``
says so and fp32 elsewhere (``loading.resolve_precision``); ``bf16`` asks for it; ``fp32``
keeps ONNX Runtime's fp32 everywhere.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from xnect.pipeline.accel import CPU, session_options
from xnect.pipeline.blazepose import CROP_SIZE

# OpenVINO's Python binding makes its numpy conversions on their first use, in a C++ static
# whose initializer lets go of the GIL (pybind11's once-only numpy lookup). Two threads
# reaching them first at once deadlock: one waits for the GIL inside the initializer, the
# other holds the GIL waiting for the initializer (seen: both landmark lanes stuck in
# `InferRequest.infer`, 1 run of 30 of `xnect process` on 3 frames). So every MixedSession
# makes one call on the thread that builds it, under this lock, before lanes share it.
_FIRST_USE = threading.Lock()


def native_bf16() -> bool:
    """Whether OpenVINO is installed and would compute in bfloat16 on this CPU by itself (its
    default inference precision is bf16 only where the CPU has bf16 instructions)."""
    try:
        import openvino as ov

        core = ov.Core()
        if "CPU" not in core.available_devices:
            return False
        return bool(core.get_property("CPU", "INFERENCE_PRECISION_HINT") == ov.Type.bf16)
    except Exception:  # not installed, or its CPU plugin refuses this machine: fp32
        return False


class MixedSession:
    """What the landmarker uses of an ``ort.InferenceSession`` (``run``, ``get_inputs``,
    ``get_outputs``, ``get_providers``) for BlazePose cut at its heads: the backbone on
    OpenVINO in bf16 with ``threads`` threads, ``streams`` calls at a time (one a lane: each
    calling thread has its own request), then the heads on a single-threaded ONNX Runtime
    session in fp32. OpenVINO's threads are not pinned to cores: they share them with the
    pipeline's other threads."""

    def __init__(self, backbone: Path, heads: Path, threads: int, streams: int = 1) -> None:
        import openvino as ov

        if threads < 1 or streams < 1:
            raise ValueError(f"threads, streams: expected ≥ 1, got {threads}, {streams}")
        core = ov.Core()
        self._backbone = core.compile_model(
            core.read_model(str(backbone)),
            "CPU",
            {
                "INFERENCE_PRECISION_HINT": "bf16",
                "INFERENCE_NUM_THREADS": threads,
                "NUM_STREAMS": streams,
                "ENABLE_CPU_PINNING": False,
            },
        )
        self._heads = ort.InferenceSession(
            str(heads), sess_options=session_options(1, mem_pattern=True), providers=[CPU]
        )
        self._cut = [(i.name, self._backbone.output(i.name)) for i in self._heads.get_inputs()]
        self._input = self._backbone.input(0).get_any_name()
        self._requests = threading.local()
        with _FIRST_USE:  # one call here, before any lane can make its first
            names = [o.name for o in self._heads.get_outputs()]
            self.run(names, {self._input: np.zeros((1, CROP_SIZE, CROP_SIZE, 3), np.float32)})

    def get_inputs(self) -> list[Any]:
        return [_Arg(self._input)]

    def get_outputs(self) -> list[Any]:
        return list(self._heads.get_outputs())

    def get_providers(self) -> list[str]:
        return [CPU]

    def run(
        self, names: list[str], feeds: dict[str, np.ndarray], options: Any = None
    ) -> list[np.ndarray]:
        """The outputs ``names`` for the one input in ``feeds`` (N, 256, 256, 3) float32."""
        request = getattr(self._requests, "request", None)
        if request is None:
            request = self._requests.request = self._backbone.create_infer_request()
        got = request.infer({0: np.ascontiguousarray(feeds[self._input], np.float32)})
        middle = {name: np.asarray(got[port]) for name, port in self._cut}
        return list(self._heads.run(names, middle, options))


class _Arg:
    """An input's name, as ``ort.NodeArg`` gives it."""

    def __init__(self, name: str) -> None:
        self.name = name
