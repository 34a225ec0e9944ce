"""Choosing and loading the Stage I/II model family: ``--models default`` or ``--models DIR``.

The one place where the runtime reaches into ``xnect_models`` (model build and cache).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, cast

from xnect.pipeline.types import PoseEstimator

if TYPE_CHECKING:
    import onnxruntime as ort

    from xnect.pipeline.blazepose import BlazePoseLandmarker
    from xnect.pipeline.perframe import DefaultEstimator, EstimatorOptions

log = logging.getLogger("xnect.loading")


class ModelsError(ValueError):
    """`--models` names nothing loadable; the message says what was expected."""


def load_estimator(
    models: str = "default",
    cache_dir: Path | str | None = None,
    threads: int = 0,
    providers: str | None = None,
    precision: str = "auto",
    landmarks: str = "full",
) -> PoseEstimator:
    """``"default"``: person proposals + BlazePose (built into the cache on first use); a
    folder written by ``xnect train distill``: the paper's own networks (XNect native).
    providers: e.g. ``"trt,cuda,cpu"`` (`xnect.pipeline.accel.parse_providers`); precision:
    ``auto``, ``fp32``, ``fp16`` or ``bf16`` (``EstimatorOptions.precision``); landmarks:
    the BlazePose variant (default models only)."""
    if models == "default":
        from xnect.pipeline.accel import parse_providers
        from xnect.pipeline.perframe import EstimatorOptions

        opts = EstimatorOptions(
            landmarks=landmarks,
            threads=threads,
            providers=parse_providers(providers),
            precision=precision,
        )
        return load_default_estimator(cache_dir, opts)
    from xnect.pipeline.native import NativeOptions, is_native_model_dir, load_native_estimator

    path = Path(models)
    if not is_native_model_dir(path):
        raise ModelsError(
            f"--models: expected 'default' or a model folder written by `xnect train distill` "
            f"(with native.json), got {models!r}"
        )
    return load_native_estimator(path, NativeOptions(threads=threads))


# The BlazePose variants whose mixed precision was measured close enough to fp32 to be the
# default: against fp32 on 26 labelled people full is 0.53 px and 10.4 mm off (person flag
# 0.015), heavy 0.73 px and 21 mm (flag 0.12), lite 1.06 px and 19 mm (flag 0.11)
AUTO_BF16_LANDMARKS = ("full",)


def resolve_precision(options: EstimatorOptions) -> str:
    """The precision ``options.precision`` comes to here: ``auto`` is bf16 where every
    provider is the CPU, the CPU computes bfloat16 natively (``mixed.native_bf16``) and the
    landmark variant is one of ``AUTO_BF16_LANDMARKS``, else fp32. Raises ModelsError for
    bf16 where the first two do not hold."""
    from xnect.pipeline.accel import CPU
    from xnect.pipeline.mixed import native_bf16

    if options.precision not in ("auto", "bf16"):
        return options.precision
    if options.precision == "auto" and options.landmarks not in AUTO_BF16_LANDMARKS:
        return "fp32"  # without asking OpenVINO (a photo's heavy model)
    usable = set(options.providers) == {CPU} and native_bf16()
    if options.precision == "bf16" and not usable:
        raise ModelsError(
            "precision bf16: expected the CPU provider alone, a CPU with bfloat16 instructions "
            "(AVX512_BF16 or AMX) and OpenVINO installed; use fp32 or auto"
        )
    return "bf16" if usable else "fp32"


def load_default_estimator(
    cache_dir: Path | str | None = None, options: EstimatorOptions | None = None
) -> DefaultEstimator:
    """Build the models on first use (fetch/convert/verify/cache), then load them. The
    options' precision is resolved (``resolve_precision``): the estimator's options say
    what runs."""
    from xnect_models.build import ensure_models

    from xnect.pipeline.accel import on_device
    from xnect.pipeline.blazepose import BlazePoseLandmarker
    from xnect.pipeline.movenet import MoveNetMultiPose
    from xnect.pipeline.perframe import (
        DefaultEstimator,
        EstimatorOptions,
        landmark_lanes,
        make_session,
    )
    from xnect.pipeline.proposals import PersonProposer

    opts = options or EstimatorOptions()
    names = ["movenet_multipose", f"blazepose_{opts.landmarks}"]
    paths = ensure_models(Path(cache_dir) if cache_dir else None, names=names)
    if opts.precision == "fp16":
        from xnect_models.fp16 import ensure_fp16

        paths = {name: ensure_fp16(path) for name, path in paths.items()}
    path = paths[f"blazepose_{opts.landmarks}"]
    asked = opts.precision
    opts = replace(opts, precision=resolve_precision(opts))
    landmarks = make_session(path, opts, fixed_shapes=True)  # ≤ 16 crops a call: few shapes
    lanes, per_lane = landmark_lanes(opts, landmarks)
    lane = make_session(path, opts, fixed_shapes=True, threads=per_lane) if lanes > 1 else None
    # MoveNet in the same lanes: a frame's passes two at a time on a single-threaded session
    threads = per_lane if lanes > 1 else None
    detector = MoveNetMultiPose(make_session(paths["movenet_multipose"], opts, threads=threads))
    chunk = (
        BlazePoseLandmarker.DEVICE_CHUNK if on_device(landmarks) else BlazePoseLandmarker.CPU_CHUNK
    )
    landmarker = BlazePoseLandmarker(landmarks, chunk=chunk, lane_session=lane, lanes=lanes)
    follower = None
    if opts.precision == "bf16":  # the followed people: the backbone in bf16, the heads in fp32
        try:
            follower = _mixed_landmarker(path, opts, chunk, lanes, per_lane)
        except Exception as e:  # OpenVINO failing here: auto keeps fp32, bf16 was asked for
            if asked == "bf16":
                raise ModelsError(f"precision bf16: OpenVINO could not load BlazePose: {e}") from e
            log.warning("precision auto: OpenVINO could not load BlazePose (%s); fp32", e)
            opts = replace(opts, precision="fp32")
    proposer = PersonProposer(detector, opts.proposals, lanes=lanes)
    return DefaultEstimator(proposer, landmarker, opts, follower=follower)


def _mixed_landmarker(
    path: Path, opts: EstimatorOptions, chunk: int, lanes: int, per_lane: int
) -> BlazePoseLandmarker:
    """BlazePose ``path`` in mixed precision (``mixed.MixedSession``), one OpenVINO stream a
    lane, as ``load_default_estimator`` lays out the fp32 one, its backbone compiled for
    each call's size (1 to ``chunk`` crops)."""
    from xnect_models.heads import ensure_split

    from xnect.pipeline.blazepose import BlazePoseLandmarker
    from xnect.pipeline.mixed import MixedSession
    from xnect.pipeline.perframe import cpu_threads

    backbone, heads = ensure_split(path)
    batches = tuple(range(1, chunk + 1))  # every call's size: fixed shapes
    # with lanes, the session with every thread only ever runs a single crop
    alone = (1,) if lanes > 1 else batches
    mixed = MixedSession(backbone, heads, threads=cpu_threads(opts), batches=alone)
    lane = (
        MixedSession(backbone, heads, threads=lanes * per_lane, streams=lanes, batches=batches)
        if lanes > 1
        else None
    )
    return BlazePoseLandmarker(
        cast("ort.InferenceSession", mixed),
        chunk=chunk,
        lane_session=cast("ort.InferenceSession | None", lane),
        lanes=lanes,
    )
