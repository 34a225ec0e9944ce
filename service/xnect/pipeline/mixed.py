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
    calling thread has its own requests), then the heads on a single-threaded ONNX Runtime
    session in fp32. OpenVINO's threads are not pinned to cores: they share them with the
    pipeline's other threads."""

    def __init__(
        self,
        backbone: Path,
        heads: Path,
        threads: int,
        streams: int = 1,
        batches: tuple[int, ...] = (),
    ) -> None:
        """batches: the batch sizes the backbone is also compiled for with a fixed input
        shape (the landmarker's calls take 1 to ``chunk`` crops); other sizes run on the
        dynamic one. A fixed shape spares OpenVINO's shape work on every call: one thread,
        one crop 6.3-7.0 → 4.3-5.4 ms, two 9.3-10.8 → 9.4 ms (Zen 5)."""
        import openvino as ov

        if threads < 1 or streams < 1 or any(b < 1 for b in batches):
            raise ValueError(
                f"threads, streams, batches: expected ≥ 1, got {threads}, {streams}, {batches}"
            )
        core = ov.Core()
        config = {
            "INFERENCE_PRECISION_HINT": "bf16",
            "INFERENCE_NUM_THREADS": threads,
            "NUM_STREAMS": streams,
            "ENABLE_CPU_PINNING": False,
        }

        def compiled(batch: int | None) -> Any:
            model = core.read_model(str(backbone))
            if batch is not None:
                model.reshape({model.input(0).get_any_name(): [batch, CROP_SIZE, CROP_SIZE, 3]})
            return core.compile_model(model, "CPU", config)

        self._fixed = {b: compiled(b) for b in sorted(set(batches))}
        self._compile_dynamic = lambda: compiled(None)
        self._dynamic: Any = None if self._fixed else compiled(None)  # else on first need
        self._compiling = threading.Lock()
        self._heads = ort.InferenceSession(
            str(heads), sess_options=session_options(1, mem_pattern=True), providers=[CPU]
        )
        self._cut = [i.name for i in self._heads.get_inputs()]  # the backbone's outputs
        self._input = (self._dynamic or next(iter(self._fixed.values()))).input(0).get_any_name()
        self._requests = threading.local()
        with _FIRST_USE:  # one call here, before any lane can make its first
            names = [o.name for o in self._heads.get_outputs()]
            for b in self._fixed or (1,):
                self.run(names, {self._input: np.zeros((b, CROP_SIZE, CROP_SIZE, 3), np.float32)})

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
        crops = np.ascontiguousarray(feeds[self._input], np.float32)
        requests = getattr(self._requests, "by_batch", None)
        if requests is None:
            requests = self._requests.by_batch = {}
        model = self._fixed.get(len(crops)) or self._dynamic_model()
        request = requests.get(id(model))
        if request is None:
            request = requests[id(model)] = model.create_infer_request()
        got = request.infer({0: crops})
        middle = {name: np.asarray(got[name]) for name in self._cut}
        return list(self._heads.run(names, middle, options))

    def _dynamic_model(self) -> Any:
        """The backbone compiled for any batch size (compiled on first need)."""
        with self._compiling:
            if self._dynamic is None:
                self._dynamic = self._compile_dynamic()
            return self._dynamic


class _Arg:
    """An input's name, as ``ort.NodeArg`` gives it."""

    def __init__(self, name: str) -> None:
        self.name = name
