"""Benchmarks of the native networks (print JSON figures; never asserted by tests).

``bench_backbone``: Stage I forward time at 512 × 320 in ONNX Runtime, SelecSLS Net against
ResNet-50 with the same 2D/3D heads, both timed in one run (interleaved), as a ratio (the paper:
1.3–1.4× on GPUs, 1.8–1.9× on a CPU).

``bench_people``: the native pipeline's per-frame time with 1 and with 10 people, as a ratio
(the paper: almost flat). Stage I runs on a real frame; association and Stage II run on Stage I
maps rendered from 1 or 10 known skeletons, so the people count is exact whatever the weights;
with ``--models DIR`` the trained model is also timed end to end on real video frames.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from xnect.pipeline.association import associate, stage2_input
from xnect.training.joints import JointTree

INPUT_HW = (320, 512)
OPENCV_VTEST = Path("/usr/share/doc/opencv-doc/examples/data/vtest.avi")


def _session(path: Path, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"p50": round(float(np.median(a)), 2), "mean": round(float(a.mean()), 2),
            "min": round(float(a.min()), 2), "runs": len(ms)}  # fmt: skip


def _time(fn: Callable[..., object], *args: Any) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return (time.perf_counter() - t0) * 1e3


def export_stage1_models(
    folder: Path, cores: tuple[str, ...] = ("selecsls", "resnet50")
) -> tuple[dict[str, Path], dict[str, int]]:
    """Export Stage I (random weights, fixed seed: the cost does not depend on the values) for
    each core into ``folder``. Returns (paths, parameter counts). Needs torch (``train``)."""
    try:
        import torch
    except ImportError as e:
        raise SystemExit("xnect bench backbone: exporting the networks needs torch "
                         "(pip install 'xnect[train]')") from e  # fmt: skip
    from xnect.training.export import export_stage1
    from xnect.training.nets import Stage1Config, Stage1Net, count_parameters

    paths, params = {}, {}
    for core in cores:
        torch.manual_seed(0)
        net = Stage1Net(Stage1Config(core=core))
        path = folder / f"stage1_{core}.onnx"
        export_stage1(net, path, INPUT_HW)
        paths[core] = path
        params[core] = count_parameters(net)
    return paths, params


def bench_backbone(args: argparse.Namespace) -> dict[str, Any]:
    """SelecSLS vs ResNet-50 Stage I (same heads) at 512 × 320, interleaved runs, one process."""
    repeats = max(3, int(getattr(args, "frames", 30) or 30))
    threads = int(getattr(args, "threads", 0) or 0)
    with tempfile.TemporaryDirectory() as tmp:
        paths, params = export_stage1_models(Path(tmp))
        sess = {c: _session(paths[c], threads) for c in ("selecsls", "resnet50")}
        x = (np.random.default_rng(0).random((1, 3, *INPUT_HW)) * 255).astype(np.float32)
        for s in sess.values():  # warm-up
            for _ in range(2):
                s.run(None, {"image": x})
        ms: dict[str, list[float]] = {c: [] for c in sess}
        for _ in range(repeats):
            for c, s in sess.items():
                ms[c].append(_time(s.run, None, {"image": x}))
    sls, r50 = _stats(ms["selecsls"]), _stats(ms["resnet50"])
    return {
        "benchmark": "backbone",
        "input": f"{INPUT_HW[1]}x{INPUT_HW[0]}",
        "runtime": f"onnxruntime {ort.__version__} CPUExecutionProvider",
        "intra_op_threads": threads or "default",
        "cpu_count": os.cpu_count(),
        "selecsls_ms": sls,
        "resnet50_ms": r50,
        "params_m": {c: round(n / 1e6, 2) for c, n in params.items()},
        "ratio_resnet50_over_selecsls_p50": round(r50["p50"] / sls["p50"], 3),
        "ratio_resnet50_over_selecsls_min": round(r50["min"] / sls["min"], 3),
    }


def grid_of_people(n: int, input_hw: tuple[int, int] = INPUT_HW) -> np.ndarray:
    """n upright skeletons (n, 16, 2) in input pixels, spread over a grid of the input."""
    base = np.array([[0, 60], [0, 0], [0, -20], [0, -15], [-20, 0], [-28, 30], [-30, 55],
                     [20, 0], [28, 30], [30, 55], [-10, 60], [-11, 90], [-12, 120],
                     [10, 60], [11, 90], [12, 120]], np.float32)  # fmt: skip
    h, w = input_hw
    cols = min(n, 5)
    rows = -(-n // cols)
    out = []
    for k in range(n):
        r, c = divmod(k, cols)
        cx = (c + 0.5) * w / cols
        cy = (r + 0.5) * h / rows - 50 * (1 if rows == 1 else 0.5)
        s = 1.0 if rows == 1 else 0.55
        out.append(base * s + np.array([cx, cy], np.float32))
    return np.stack(out)


def bench_people(args: argparse.Namespace) -> dict[str, Any]:
    """Per-frame time of the native pipeline with 1 vs 10 people (see the module docstring)."""
    import cv2
    from xnect.pipeline.native import letterbox_input, load_native_estimator
    from xnect.training.targets import render_targets

    repeats = max(3, int(getattr(args, "frames", 30) or 30))
    threads = int(getattr(args, "threads", 0) or 0)
    tree = JointTree()
    models = getattr(args, "models", None)
    model_dir = Path(models) if models and (Path(models) / "native.json").is_file() else None
    cap = cv2.VideoCapture(str(OPENCV_VTEST))
    frames: list[np.ndarray] = []
    while len(frames) < 10:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    if not frames:
        frames = [np.full((576, 768, 3), 127, np.uint8)]
    with tempfile.TemporaryDirectory() as tmp:
        if model_dir is None:
            import torch
            from xnect.skeleton import JOINT_NAMES
            from xnect.training.export import write_model_dir
            from xnect.training.nets import Stage1Net, Stage2Net

            torch.manual_seed(0)
            folder = write_model_dir(Path(tmp), Stage1Net(), Stage2Net(16, 28), tree,
                                     JOINT_NAMES, INPUT_HW[1])  # fmt: skip
        else:
            folder = model_dir
        from xnect.pipeline.native import NativeOptions

        est = load_native_estimator(folder, NativeOptions(threads=threads, long_side=INPUT_HW[1]))
        x, _ = letterbox_input(frames[0], est.long_side)
        hw = (x.shape[1], x.shape[2])
        scenes: dict[str, dict[str, Any]] = {}
        maps = {}
        for n in (1, 10):
            people_px = grid_of_people(n, hw)
            vis = np.ones(people_px.shape[:2], bool)
            z3 = np.zeros((n, tree.num_joints, 3), np.float32)
            t = render_targets(people_px, vis, z3, np.ones(n, bool), tree, hw, 8)
            loc = np.random.default_rng(0).normal(0, 0.1, t.locmaps.shape).astype(np.float32)
            maps[n] = (t.heatmaps, t.pafs, loc)
        ms: dict[int, dict[str, list[float]]] = {
            n: {"stage1": [], "association": [], "stage2": []} for n in maps
        }
        found = dict.fromkeys(maps, 0)
        for r in range(repeats + 2):  # the two scenes interleaved, the first 2 rounds warm-up
            xi, _ = letterbox_input(frames[r % len(frames)], est.long_side)
            for n, (heat, paf, loc) in maps.items():
                t1 = _time(est.stage1_maps, xi[None])
                t0 = time.perf_counter()
                ppl = associate(heat, paf, loc, tree.bones, tree.neck)
                t2 = (time.perf_counter() - t0) * 1e3
                s = stage2_input(ppl.xy, ppl.confidence, ppl.encodings, ppl.visible, tree.neck)
                t3 = _time(est.stage2.run, None, {"s": s})
                found[n] = len(ppl)
                if r >= 2:
                    ms[n]["stage1"].append(t1)
                    ms[n]["association"].append(t2)
                    ms[n]["stage2"].append(t3)
        for n, m in ms.items():
            total = [a + b + c for a, b, c in zip(*m.values(), strict=True)]
            scenes[f"{n}_people"] = {"people_found": found[n], "total_ms": _stats(total)}
            scenes[f"{n}_people"].update({f"{k}_ms": _stats(v) for k, v in m.items()})
        out: dict[str, Any] = {
            "benchmark": "people",
            "input": f"{hw[1]}x{hw[0]}",
            "model": str(model_dir) if model_dir else "untrained SelecSLS (timing only)",
            "intra_op_threads": threads or "default",
            "scenes": scenes,
            "ratio_10_over_1_people_p50": round(
                scenes["10_people"]["total_ms"]["p50"] / scenes["1_people"]["total_ms"]["p50"], 3
            ),
            "ratio_10_over_1_people_min": round(
                scenes["10_people"]["total_ms"]["min"] / scenes["1_people"]["total_ms"]["min"], 3
            ),
        }
        if model_dir is not None:
            per = [_time(est.estimate, [f]) for f in frames * 2]
            counts = [len(est.estimate([f])[0]) for f in frames]
            out["end_to_end_real_frames"] = {
                "frames": len(per),
                "ms": _stats(per),
                "people_found_per_frame": counts,
            }
    return out
