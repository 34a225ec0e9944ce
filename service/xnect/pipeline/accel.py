"""Execution providers and session settings for ONNX Runtime (CPU, CUDA, TensorRT).

`XNECT_PROVIDERS` / ``--providers`` take a comma-separated list in order of preference, by
full name (``CUDAExecutionProvider``) or short name (``cuda``, ``tensorrt``/``trt``, ``cpu``).
Providers this onnxruntime build does not have are dropped with one warning line naming them
and the ones that are available; CPU is always the last resort. The GPU providers come with
the ``gpu`` extra (onnxruntime-gpu, which replaces the onnxruntime wheel).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

log = logging.getLogger("xnect.accel")

CPU = "CPUExecutionProvider"
CUDA = "CUDAExecutionProvider"
TENSORRT = "TensorrtExecutionProvider"
ALIASES = {"cpu": CPU, "cuda": CUDA, "gpu": CUDA, "tensorrt": TENSORRT, "trt": TENSORRT}


def parse_providers(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """'trt,cuda' or ['TensorrtExecutionProvider', ...] → full provider names, in order.

    None or '' gives ('CPUExecutionProvider',). Unknown short names raise ValueError.
    """
    if text is None or text == "":
        return (CPU,)
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[str] = []
    for raw in items:
        name = raw.strip()
        if not name:
            continue
        full = ALIASES.get(name.lower(), name)
        if not full.endswith("ExecutionProvider"):
            raise ValueError(
                f"providers: {name!r} is not an execution provider; expected one of "
                f"{sorted(ALIASES)} or a full name such as CUDAExecutionProvider"
            )
        if full not in out:
            out.append(full)
    return tuple(out) or (CPU,)


def select_providers(requested: Sequence[str], available: Iterable[str] | None = None) -> list[str]:
    """The requested providers this build has, in order, CPU last; logs what was dropped."""
    have = list(ort.get_available_providers() if available is None else available)
    chosen = [p for p in requested if p in have]
    missing = [p for p in requested if p not in have]
    if CPU not in chosen:
        chosen.append(CPU)
    if missing:
        log.warning(
            "execution providers %s are not available in this onnxruntime (available: %s); "
            "using %s",
            ", ".join(missing),
            ", ".join(have),
            ", ".join(chosen),
        )
    return chosen


def provider_options(
    providers: Sequence[str], cache_dir: Path | None = None, fp16: bool = False
) -> list[dict[str, Any]]:
    """Options per provider: TensorRT caches its engines under cache_dir/trt (built once per
    model and GPU) and runs in fp16 when asked; CUDA uses its default arena."""
    out: list[dict[str, Any]] = []
    for p in providers:
        if p == TENSORRT:
            opts: dict[str, Any] = {"trt_fp16_enable": fp16}
            if cache_dir is not None:
                engines = Path(cache_dir) / "trt"
                engines.mkdir(parents=True, exist_ok=True)
                opts.update(trt_engine_cache_enable=True, trt_engine_cache_path=str(engines))
            out.append(opts)
        elif p == CUDA:
            out.append({"cudnn_conv_algo_search": "HEURISTIC"})
        else:
            out.append({})
    return out


def session_options(
    threads: int = 0, spinning: bool = False, mem_pattern: bool = False
) -> ort.SessionOptions:
    """Sequential execution, one inter-op thread, `threads` intra-op threads (0: one per core)
    and, by default, no spin-waiting: the pipeline's sessions run one after the other and
    share the cores with Stage III, the web server and zenoh, where spinning threads only
    steal the time the next stage needs.

    Memory patterns (``mem_pattern``) are off unless asked for: ONNX Runtime keeps one
    planned pattern per input shape, and MoveNet's inputs (tiles, whole frames of every
    stream's size) come in many shapes, so a long multi-session run grew without bound
    (`bench/soak.py`: +31 % RSS in 30 s with them). A model with few input shapes (the
    landmark batches of at most 16 crops) keeps them: about 6 % faster.

    The CPU memory arena stays on (without it the one-person pipeline ran about 5 % slower);
    it keeps the peak it reached until ``shrink_arena`` (the worker, when idle)."""
    if threads < 0:
        raise ValueError(f"threads: expected 0 (one per core) or more, got {threads}")
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_mem_pattern = mem_pattern
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "1" if spinning else "0")
    return so


def shrink_arena(session: ort.InferenceSession, feeds: dict[str, np.ndarray]) -> None:
    """One small run of a CPU session that ends by handing its arena's unused chunks back
    (ONNX Runtime's ``memory.enable_memory_arena_shrinkage``): after a burst of crowded
    frames the arena otherwise keeps its peak for good (12 people × 8 frames: +260 MB).
    feeds: any valid input, the smaller the better. Sessions on a device are left alone."""
    if on_device(session):
        return
    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    session.run([session.get_outputs()[0].name], feeds, options)


def on_device(session: ort.InferenceSession) -> bool:
    """Whether the session's first provider is not the CPU (its inputs are worth binding)."""
    return session.get_providers()[0] != CPU


def device_type(session: ort.InferenceSession) -> str:
    return "cpu" if not on_device(session) else "cuda"


class BoundSession:
    """An InferenceSession whose ``run`` goes through an I/O binding: each input is copied to
    the device once per call (the whole crop batch in one copy) and only the outputs asked
    for come back; everything else (``get_inputs``, ``get_providers``, ...) is the session's.
    On the CPU, ``run`` is the plain ``session.run``."""

    def __init__(self, session: ort.InferenceSession) -> None:
        self.session = session
        self.device = device_type(session)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.session, name)

    def run(self, outputs: Sequence[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        if self.device == "cpu":
            return list(self.session.run(list(outputs), feeds))
        binding = self.session.io_binding()
        for name, value in feeds.items():
            ov = ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(value), self.device, 0)
            binding.bind_ortvalue_input(name, ov)
        for name in outputs:
            binding.bind_output(name, self.device)
        self.session.run_with_iobinding(binding)
        return [np.asarray(v) for v in binding.copy_outputs_to_cpu()]
