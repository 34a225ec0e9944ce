"""Choosing and loading the Stage I/II model family: ``--models default`` or ``--models DIR``.

The one place where the runtime reaches into ``xnect_models`` (model build and cache).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from xnect.pipeline.types import PoseEstimator

if TYPE_CHECKING:
    from xnect.pipeline.perframe import DefaultEstimator, EstimatorOptions


class ModelsError(ValueError):
    """`--models` names nothing loadable; the message says what was expected."""


def load_estimator(
    models: str = "default",
    cache_dir: Path | str | None = None,
    threads: int = 0,
    providers: str | None = None,
    precision: str = "fp32",
    landmarks: str = "full",
) -> PoseEstimator:
    """``"default"``: person proposals + BlazePose (built into the cache on first use); a
    folder written by ``xnect train distill``: the paper's own networks (XNect native).
    providers: e.g. ``"trt,cuda,cpu"`` (`xnect.pipeline.accel.parse_providers`); precision:
    ``fp32`` or ``fp16``; landmarks: the BlazePose variant (default models only)."""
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


def load_default_estimator(
    cache_dir: Path | str | None = None, options: EstimatorOptions | None = None
) -> DefaultEstimator:
    """Build the models on first use (fetch/convert/verify/cache), then load them."""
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
    proposer = PersonProposer(detector, opts.proposals, lanes=lanes)
    return DefaultEstimator(proposer, landmarker, opts)
