"""A tiny distillation run: real frames, the real default pipeline as teacher, a few steps,
the exported model folder loaded by the runtime."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from xnect.skeleton import NUM_JOINTS

torch = pytest.importorskip("torch", reason="distillation needs the 'train' extra")

from xnect.pipeline.native import load_native_estimator  # noqa: E402
from xnect.training.data import Augment  # noqa: E402
from xnect.training.distill import (  # noqa: E402
    DistillOptions,
    collect_frames,
    distill,
    split_holdout,
)
from xnect.training.train import TrainConfig  # noqa: E402


def test_collect_and_hold_out_the_end_of_each_video(vtest_avi: Path, tmp_path: Path) -> None:
    (tmp_path / "a.avi").symlink_to(vtest_avi)
    cv2.imwrite(str(tmp_path / "b.jpg"), np.zeros((50, 60, 3), np.uint8))
    frames = collect_frames(tmp_path, per_video=10, max_side=384)
    assert [f.source for f in frames].count("a.avi") == 10
    assert max(frames[0].image.shape[:2]) == 384
    train, held = split_holdout(frames, 0.2)
    video = [i for i, f in enumerate(frames) if f.source == "a.avi"]
    assert [frames[i].index for i in held if i in video] == [frames[i].index for i in video[-2:]]
    assert sorted(train + held) == list(range(len(frames)))
    with pytest.raises(ValueError, match="holdout"):
        split_holdout(frames, 1.0)


def test_tiny_distillation_run_lowers_the_loss_and_exports(
    vtest_avi: Path, estimator: Any, tmp_path: Path
) -> None:
    torch.set_num_threads(1)
    videos = tmp_path / "videos"
    videos.mkdir()
    (videos / "vtest.avi").symlink_to(vtest_avi)
    out = tmp_path / "model"
    config = TrainConfig(
        steps=10,
        batch_size=2,
        input_size=(192, 128),
        long_side=384,
        augment=Augment(size=(192, 128), long_side=384),
        checkpoint_every=5,
        norm="group",
        lr=3e-3,
        fg_weight=20.0,
    )
    options = DistillOptions(per_video=6, holdout=0.34, progress=False)
    report = distill(videos, out, config, options, teacher_factory=lambda: estimator)
    loss = report["loss"]["total"]
    assert loss["last"] < loss["first"], report["loss_curve"]
    assert report["steps"] == 10 and not report["resumed"]
    assert report["frames"]["held_out"] == 2
    for name in ("stage1.onnx", "stage2.onnx", "native.json", "checkpoint.pt", "report.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "report.json").read_text())["steps"] == 10
    held = report["held_out_vs_teacher"]
    assert held["teacher_people"] >= 1
    assert 0.0 <= held["recall"] <= 1.0 and 0.0 <= held["pck2d@0.2"] <= 1.0
    est = load_native_estimator(out)
    cap = cv2.VideoCapture(str(vtest_avi))
    ok, frame = cap.read()
    cap.release()
    assert ok
    (poses,) = est.estimate([frame])
    assert (poses.width, poses.height) == (768, 576)
    assert np.isfinite(poses.joints_3d).all()
    # the exported folder is what `xnect process --models DIR` runs
    still = tmp_path / "frame.png"
    cv2.imwrite(str(still), frame)
    proc = subprocess.run(
        [sys.executable, "-m", "xnect.cli", "process", str(still), "--models", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert (result["width"], result["height"]) == (768, 576)
    assert all(len(p["joints_3d"]) == NUM_JOINTS for p in result["people"])
    # ... and it is what `xnect serve --models DIR` serves
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, XNECT_DATA_DIR=str(tmp_path / "data"), XNECT_LOG_FORMAT="text")
    server = subprocess.Popen(
        [sys.executable, "-m", "xnect.cli", "serve", "--port", str(port), "--no-zenoh",
         "--models", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        ready: dict[str, Any] = {}
        while time.monotonic() < deadline and not ready.get("ready"):
            assert server.poll() is None, "xnect serve --models DIR exited"
            with contextlib.suppress(httpx.HTTPError):
                ready = httpx.get(f"{base}/readyz", timeout=2).json()
            time.sleep(0.3)
        assert ready.get("ready") and ready["models"] == str(out), ready
        created = httpx.post(f"{base}/v1/sessions",
                             json={"camera": {"width": 768, "height": 576}}).json()  # fmt: skip
        ok, jpeg = cv2.imencode(".jpg", frame)
        assert ok
        answer = httpx.post(
            f"{base}/v1/sessions/{created['id']}/frames", content=jpeg.tobytes(),
            headers={"Content-Type": "image/jpeg", "X-Session-Token": created["token"]},
            timeout=60,
        )  # fmt: skip
        assert answer.status_code == 200, answer.text
        served = answer.json()
        assert (served["width"], served["height"]) == (768, 576)
        assert all(len(p["joints_3d"]) == NUM_JOINTS for p in served["people"])
    finally:
        server.terminate()
        server.wait(30)
