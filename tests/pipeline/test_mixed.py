"""BlazePose in mixed precision (``xnect.pipeline.mixed``: the backbone on OpenVINO in bf16,
the heads in fp32) against the verified fp32 model, on the real people of ``shared/data``
(COCO and crowd photos, cropped where their labelled keypoints say, as the proposals would).

The comparisons need a CPU with bfloat16 instructions; elsewhere they are skipped, and
``precision auto`` keeps fp32 there (the last test says so)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from xnect.pipeline.blazepose import BlazePoseLandmarker, crop_rois, rois_from_keypoints
from xnect.pipeline.loading import ModelsError, load_default_estimator, resolve_precision
from xnect.pipeline.mixed import MixedSession, native_bf16
from xnect.pipeline.perframe import EstimatorOptions
from xnect_models.heads import HEAD_CONVS, ensure_split, split_heads

NAMES = [BlazePoseLandmarker.LD_3D, BlazePoseLandmarker.POSE_FLAG, BlazePoseLandmarker.WORLD_3D]
needs_bf16 = pytest.mark.skipif(
    not native_bf16(), reason="needs a CPU with bfloat16 instructions (AVX512_BF16 or AMX)"
)


@pytest.fixture(scope="module")
def model() -> Path:
    from xnect_models.build import ensure_models

    return ensure_models(None, names=["blazepose_full"])["blazepose_full"]


@pytest.fixture(scope="module")
def crops(shared_data: Path) -> np.ndarray:
    """(P, 256, 256, 3) crops of every labelled person with ≥ 8 keypoints."""
    out = []
    for folder, name in (("coco", "test_coco.json"), ("crowd", "annotations.json")):
        ann = json.loads((shared_data / folder / name).read_text())
        for image in ann["images"]:
            frame = cv2.imread(str(shared_data / folder / image["file_name"]))
            for a in (a for a in ann["annotations"] if a["image_id"] == image["id"]):
                kp = np.asarray(a["keypoints"], float).reshape(17, 3)
                if (kp[:, 2] > 0).sum() >= 8:
                    rois = rois_from_keypoints(
                        kp[None, :, :2], (kp[None, :, 2] > 0) * 1.0, frame.shape[1], frame.shape[0]
                    )
                    out.append(crop_rois(frame, rois)[0])
    return np.concatenate(out)


def _fp32(path: Path, threads: int = 1) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def _outputs(session: object, crops: np.ndarray) -> list[np.ndarray]:
    run = session.run  # type: ignore[attr-defined]
    parts = [run(NAMES, {"input_1": crops[i : i + 2]}) for i in range(0, len(crops), 2)]
    return [np.concatenate([p[k] for p in parts]) for k in range(3)]


def test_the_backbone_then_the_heads_in_fp32_give_the_model_s_outputs(
    model: Path, crops: np.ndarray, tmp_path: Path
) -> None:
    """The cut loses nothing: both parts are the model's own nodes and weights."""
    whole = onnx.load(str(model))
    backbone, heads = split_heads(whole)
    assert len(heads.graph.input) >= 1 and len(backbone.graph.output) == len(heads.graph.input)
    assert sum(n.op_type == "Conv" for n in heads.graph.node) == HEAD_CONVS
    assert [o.name for o in heads.graph.output] == [o.name for o in whole.graph.output]
    local = tmp_path / model.name
    local.write_bytes(model.read_bytes())
    backbone_path, heads_path = ensure_split(local)
    assert ensure_split(local, HEAD_CONVS + 8)[0] != backbone_path  # each cut has its files
    first, second = _fp32(backbone_path), _fp32(heads_path)
    cut = [i.name for i in second.get_inputs()]
    middle = first.run(cut, {"input_1": crops})
    got = second.run(NAMES, dict(zip(cut, middle, strict=True)))
    want = _fp32(model).run(NAMES, {"input_1": crops})
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="convolutions"):
        split_heads(whole, convs=10_000)


@needs_bf16
def test_mixed_precision_stays_near_fp32_on_real_people(model: Path, crops: np.ndarray) -> None:
    """2D landmarks within a median 1.5 px of the 256 px crop, world joints within 20 mm,
    the person flag within 0.25; the two-lane session gives what the one-call one does."""
    assert len(crops) >= 20
    backbone, heads = ensure_split(model)
    mixed = _outputs(MixedSession(backbone, heads, threads=2), crops)
    want = _outputs(_fp32(model), crops)
    px = np.linalg.norm(
        mixed[0].reshape(-1, 39, 5)[:, :33, :2] - want[0].reshape(-1, 39, 5)[:, :33, :2], axis=-1
    )
    mm = 1e3 * np.linalg.norm(
        mixed[2].reshape(-1, 39, 3)[:, :33] - want[2].reshape(-1, 39, 3)[:, :33], axis=-1
    )
    assert np.median(px) <= 1.5 and np.percentile(px, 90) <= 6.0, (np.median(px), px.max())
    assert np.median(mm) <= 20.0 and np.percentile(mm, 90) <= 60.0, np.median(mm)
    assert np.abs(mixed[1] - want[1]).max() <= 0.25
    assert np.median(px) > 0.0  # it did run in bf16: fp32 would agree to the bit
    # two lanes at once (one stream each) on the batch, against the one-call session
    lanes = MixedSession(backbone, heads, threads=2, streams=2)
    one = BlazePoseLandmarker(
        MixedSession(backbone, heads, threads=2),  # type: ignore[arg-type]
        lane_session=lanes,  # type: ignore[arg-type]
        lanes=2,
    )
    affines = np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (len(crops), 1, 1))
    laned = one.run(crops, affines)
    alone = BlazePoseLandmarker(MixedSession(backbone, heads, threads=2)).run(  # type: ignore[arg-type]
        crops, affines
    )
    np.testing.assert_allclose(laned.landmarks_2d, alone.landmarks_2d, atol=1e-3)
    np.testing.assert_allclose(laned.world, alone.world, atol=1e-5)


@needs_bf16
def test_the_backbone_compiled_for_fixed_batch_sizes_gives_the_dynamic_one_s_outputs(
    model: Path, crops: np.ndarray
) -> None:
    """Calls of 1 and 2 crops run on the fixed-shape models, bit for bit what the dynamic one
    gives; a call of another size compiles the dynamic one then, and is right too."""
    backbone, heads = ensure_split(model)
    fixed = MixedSession(backbone, heads, threads=1, batches=(1, 2))
    dynamic = MixedSession(backbone, heads, threads=1)
    for n in (1, 2):
        got = fixed.run(NAMES, {"input_1": crops[:n]})
        for g, w in zip(got, dynamic.run(NAMES, {"input_1": crops[:n]}), strict=True):
            np.testing.assert_array_equal(g, w)
    assert fixed._dynamic is None  # never needed so far
    got = fixed.run(NAMES, {"input_1": crops[:3]})
    for g, w in zip(got, dynamic.run(NAMES, {"input_1": crops[:3]}), strict=True):
        np.testing.assert_array_equal(g, w)
    assert got[0].shape[0] == 3 and fixed._dynamic is not None
    with pytest.raises(ValueError, match="batches"):
        MixedSession(backbone, heads, threads=1, batches=(0,))


# A fresh process: MixedSession built on the main thread, then 16 threads, each with its own
# request made beforehand, make their first call at the same moment.
FIRST_CALLS = """
import sys, threading
import numpy as np
from xnect.pipeline.mixed import MixedSession
session = MixedSession(sys.argv[1], sys.argv[2], threads=1, streams=2)
names = [o.name for o in session.get_outputs()]
feeds = {session.get_inputs()[0].name: np.zeros((1, 256, 256, 3), np.float32)}
start = threading.Barrier(16)
def first_call():
    session._requests.request = session._backbone.create_infer_request()
    start.wait()
    session.run(names, feeds)
threads = [threading.Thread(target=first_call) for _ in range(16)]
for t in threads:
    t.start()
for t in threads:
    t.join()
"""


@needs_bf16
def test_lanes_making_their_first_calls_at_once_do_not_deadlock(model: Path) -> None:
    """OpenVINO's binding sets up its numpy conversions on first use, and two threads that
    first reach them together deadlock (``mixed._FIRST_USE``). Without the session's own
    first call, 9 of 20 such processes hung here; with it, none of 20."""
    backbone, heads = ensure_split(model)
    for _ in range(4):
        done = subprocess.run(
            [sys.executable, "-c", FIRST_CALLS, str(backbone), str(heads)],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert done.returncode == 0, done.stderr


@needs_bf16
def test_auto_follows_people_in_mixed_precision_here_and_fp32_keeps_onnx_runtime() -> None:
    """auto: the followed people in mixed precision, the new ones (whose flag decides whether
    they are people) in fp32; fp32: everyone in fp32."""
    auto = load_default_estimator(None, EstimatorOptions(precision="auto"))
    assert auto.options.precision == "bf16"
    assert isinstance(auto.follower.session, MixedSession)
    assert isinstance(auto.follower.lane_session, MixedSession)
    assert isinstance(auto.landmarker.session, ort.InferenceSession)
    fp32 = load_default_estimator(None, EstimatorOptions(precision="fp32"))
    assert fp32.options.precision == "fp32"
    assert fp32.follower is fp32.landmarker
    assert isinstance(fp32.landmarker.session, ort.InferenceSession)


def test_bf16_where_it_cannot_run_is_a_clear_error_and_auto_keeps_fp32(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    gpu = EstimatorOptions(precision="auto", providers=("CUDAExecutionProvider",))
    assert resolve_precision(gpu) == "fp32"
    with pytest.raises(ModelsError, match="bfloat16"):
        resolve_precision(EstimatorOptions(precision="bf16", providers=gpu.providers))
    monkeypatch.setattr("xnect.pipeline.mixed.native_bf16", lambda: False)  # a CPU without
    assert resolve_precision(EstimatorOptions(precision="auto")) == "fp32"
    with pytest.raises(ModelsError, match="AVX512_BF16"):
        resolve_precision(EstimatorOptions(precision="bf16"))
    assert resolve_precision(EstimatorOptions(precision="fp16")) == "fp16"


def test_auto_is_bf16_only_for_the_measured_variant(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a CPU with bf16, auto takes mixed precision for BlazePose full only (lite and heavy
    were measured 1.1 and 0.7 px, 19 and 21 mm off fp32); bf16 asked for takes it for any."""
    monkeypatch.setattr("xnect.pipeline.mixed.native_bf16", lambda: True)
    assert resolve_precision(EstimatorOptions(precision="auto", landmarks="full")) == "bf16"
    for variant in ("lite", "heavy"):
        assert resolve_precision(EstimatorOptions(precision="auto", landmarks=variant)) == "fp32"
        assert resolve_precision(EstimatorOptions(precision="bf16", landmarks=variant)) == "bf16"


def test_openvino_failing_to_load_leaves_auto_on_fp32_and_fails_bf16_clearly(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr("xnect.pipeline.mixed.native_bf16", lambda: True)

    def broken(*args: object) -> None:
        raise RuntimeError("Exception from src/inference/src/cpp/core.cpp: no CPU plugin")

    monkeypatch.setattr("xnect.pipeline.loading._mixed_landmarker", broken)
    with caplog.at_level("WARNING", logger="xnect.loading"):
        auto = load_default_estimator(None, EstimatorOptions(precision="auto"))
    assert auto.options.precision == "fp32" and auto.follower is auto.landmarker
    assert "OpenVINO could not load BlazePose" in caplog.text
    with pytest.raises(ModelsError, match="precision bf16: OpenVINO could not load"):
        load_default_estimator(None, EstimatorOptions(precision="bf16"))
