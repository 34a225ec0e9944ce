"""Execution-provider selection and session settings (the GPU path, exercised on the CPU)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from xnect.pipeline.accel import (
    CPU,
    CUDA,
    TENSORRT,
    BoundSession,
    parse_providers,
    provider_options,
    select_providers,
    session_options,
)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (None, (CPU,)),
        ("", (CPU,)),
        ("cpu", (CPU,)),
        ("trt,cuda,cpu", (TENSORRT, CUDA, CPU)),
        ("CUDAExecutionProvider, cpu", (CUDA, CPU)),
        (["tensorrt", "gpu", "cuda"], (TENSORRT, CUDA)),
    ],
)
def test_parse_providers(text: str | list[str] | None, expected: tuple[str, ...]) -> None:
    assert parse_providers(text) == expected


def test_parse_providers_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="'rocm-ish' is not an execution provider"):
        parse_providers("cuda,rocm-ish")


def test_missing_gpu_providers_fall_back_to_cpu_with_one_log_line(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.WARNING, logger="xnect.accel"):
        chosen = select_providers((TENSORRT, CUDA), available=[CPU])
    assert chosen == [CPU]
    (record,) = caplog.records
    assert "TensorrtExecutionProvider, CUDAExecutionProvider" in record.getMessage()
    assert "using CPUExecutionProvider" in record.getMessage()


def test_available_providers_keep_their_order_and_cpu_comes_last(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.WARNING, logger="xnect.accel"):
        chosen = select_providers((CUDA, TENSORRT), available=[TENSORRT, CUDA, CPU])
    assert chosen == [CUDA, TENSORRT, CPU]
    assert caplog.records == []


def test_tensorrt_options_cache_engines_and_follow_the_precision(tmp_path: Path) -> None:
    trt, cuda, cpu = provider_options([TENSORRT, CUDA, CPU], tmp_path, fp16=True)
    assert trt["trt_fp16_enable"] is True
    assert trt["trt_engine_cache_enable"] is True
    assert Path(trt["trt_engine_cache_path"]) == tmp_path / "trt"
    assert (tmp_path / "trt").is_dir()
    assert cuda and cpu == {}
    (trt32,) = provider_options([TENSORRT], None, fp16=False)
    assert trt32 == {"trt_fp16_enable": False}


def test_session_options_do_not_spin_and_run_sequentially() -> None:
    import onnxruntime as ort

    so = session_options(threads=2)
    assert so.intra_op_num_threads == 2
    assert so.inter_op_num_threads == 1
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert (
        session_options(spinning=True).get_session_config_entry("session.intra_op.allow_spinning")
        == "1"
    )
    with pytest.raises(ValueError, match="threads: expected 0"):
        session_options(threads=-1)


def test_estimator_asked_for_gpus_runs_on_the_cpu_and_says_so(
    model_cache: Path | None, shared_data: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from xnect.media import read_image
    from xnect.pipeline.loading import load_default_estimator
    from xnect.pipeline.perframe import EstimatorOptions

    opts = EstimatorOptions(providers=parse_providers("trt,cuda"), threads=1)
    with caplog.at_level(logging.WARNING, logger="xnect.accel"):
        est = load_default_estimator(model_cache, opts)
    assert any("not available" in r.getMessage() for r in caplog.records)
    assert est.landmarker.session.get_providers() == [CPU]
    assert not isinstance(est.landmarker.session, BoundSession)
    image = read_image(sorted((shared_data / "h36m").rglob("*.jpg"))[0])
    (poses,) = est.estimate([image])
    assert len(poses.joints_2d) == 1
    assert np.isfinite(poses.joints_3d).all()


def test_bound_session_runs_like_the_session_on_the_cpu(model_cache: Path | None) -> None:
    import onnxruntime as ort
    from xnect_models.build import ensure_models

    path = ensure_models(model_cache, names=["blazepose_lite"])["blazepose_lite"]
    plain = ort.InferenceSession(str(path), providers=[CPU])
    bound = BoundSession(plain)
    x = np.random.default_rng(0).random((2, 256, 256, 3), dtype=np.float32)
    name = plain.get_inputs()[0].name
    outs = [o.name for o in plain.get_outputs()]
    for a, b in zip(plain.run(outs, {name: x}), bound.run(outs, {name: x}), strict=True):
        np.testing.assert_array_equal(a, b)
    assert bound.get_inputs()[0].name == name
