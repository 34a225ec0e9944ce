"""`xnect bench`: benchmarks that print JSON figures (never asserted by tests).

- ``pipeline``: the per-frame pipeline per stage on real frames: single-person Human3.6M
  frames (letterboxed to 640×480) and multi-person scenes (mosaics of real images and frames
  of opencv-doc's vtest.avi): p50/p99 per stage, frames per second, people counts, and the
  several-people/one-person cost as a ratio measured in the same run.
- ``people``: end to end as the worker does it (JPEG decode, Stage I, crops, Stage II,
  Stage III identity and fitting, encode + zenoh publish) for 1…10 people in 640×480 mosaics
  of real people (Human3.6M subjects and COCO people cropped by their boxes).
- ``mediapipe``: MediaPipe's own BlazePose-full pipeline (``mediapipe==0.10.14``,
  ``solutions.pose``, model_complexity=1) against ours on the same single-person frames,
  interleaved in one run (see `xnect_bench.mediapipe_runner`: it runs in its own venv).
- ``sessions``: aggregate throughput of 1/2/4/8 concurrent sessions through a real
  ``xnect serve`` (uvicorn on 127.0.0.1, WebSocket clients of the SDK).
- ``stage3``: Stage III alone (`xnect_bench.stage3`).
- ``floor``: the floor and the world frame: synthetic truth and a real video
  (`xnect_bench.floor`).
- ``schedule``: what a tracked stream's proposal schedule misses on a real video against
  every pass on every frame (`xnect_bench.schedule`).
- ``all``: people + mediapipe + sessions, with the key ratios and peak memory.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from xnect.media import read_image
from xnect.pipeline.types import PoseEstimator, StageTimings

OPENCV_SAMPLES = Path("/usr/share/doc/opencv-doc/examples/data")


def shared_data_dir(given: str | None = None) -> Path | None:
    """The shared test data: ``--data``, else ``$XNECT_SHARED_DATA``, else ``../shared/data``
    from the working folder (the repository root, as `make` runs)."""
    env = given or os.environ.get("XNECT_SHARED_DATA")
    candidates = [Path(env)] if env else [Path.cwd().parent / "shared" / "data"]
    return next((c for c in candidates if c.is_dir()), None)


def needed_data(args: argparse.Namespace, bench: str) -> Path:
    """``../shared/data`` (or ``--data``), which benchmark ``bench`` cannot run without."""
    data = shared_data_dir(getattr(args, "data", None))
    if data is None:
        raise SystemExit(f"xnect bench {bench}: ../shared/data not found (set XNECT_SHARED_DATA)")
    return data


def default_estimator(args: argparse.Namespace) -> Any:
    """The default Stage I/II models with the benchmark's options (built on first use)."""
    from xnect.pipeline.loading import load_default_estimator

    return load_default_estimator(_cache(args), estimator_options(args))


def letterbox_to(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize keeping aspect into a (height, width, 3) black canvas, centred."""
    h, w = image.shape[:2]
    s = min(width / w, height / h)
    nw, nh = round(w * s), round(h * s)
    canvas = np.zeros((height, width, 3), np.uint8)
    x0, y0 = (width - nw) // 2, (height - nh) // 2
    canvas[y0 : y0 + nh, x0 : x0 + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return canvas


def mosaic(tiles: list[np.ndarray], cols: int, width: int, height: int) -> np.ndarray:
    """Tile images (each letterboxed) into one (height, width, 3) frame of cols columns."""
    rows = -(-len(tiles) // cols)
    tw, th = width // cols, height // rows
    out = np.zeros((height, width, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        out[r * th : (r + 1) * th, c * tw : (c + 1) * tw] = letterbox_to(tile, tw, th)
    return out


def person_tiles(data: Path) -> list[np.ndarray]:
    """Real people cropped from their annotated boxes (Human3.6M 2D joints, 30% margin)."""
    ann = json.loads((data / "h36m" / "annotations.json").read_text())
    tiles = []
    for f in ann["frames"]:
        image = read_image(data / "h36m" / f["image"])
        xy = np.asarray(f["joints_2d"], float)
        lo, hi = xy.min(0), xy.max(0)
        c, half = (lo + hi) / 2, (hi - lo).max() * 0.65
        x0, y0 = np.maximum(c - half, 0).astype(int)
        x1, y1 = np.minimum(c + half, image.shape[1::-1]).astype(int)
        tiles.append(image[y0:y1, x0:x1])
    return tiles


def single_person_frames(data: Path) -> list[np.ndarray]:
    paths = sorted((data / "h36m").rglob("*.jpg"))
    return [letterbox_to(read_image(p), 640, 480) for p in paths]


def video_frames(path: Path, count: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames: list[np.ndarray] = []
    while len(frames) < count:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def frames_of(args: argparse.Namespace, default: int) -> int:
    """``--frames`` when given, else the benchmark's own default (MediaPipe's comparison
    wants 300 frames: in 30 the first frame's full proposal pass dominates)."""
    frames = getattr(args, "frames", None)
    return int(frames) if frames else default


def percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "mean": round(float(a.mean()), 2),
    }


def time_scenes(
    estimator: PoseEstimator, frames: list[np.ndarray], repeats: int, warmup: int = 2
) -> dict[str, Any]:
    """Run each frame `repeats` times (after warm-up); per-stage and end-to-end figures."""
    for f in frames[:warmup]:
        estimator.estimate([f])
    timings = StageTimings()
    total: list[float] = []
    people: list[int] = []
    for _ in range(repeats):
        for f in frames:
            t0 = time.perf_counter()
            (poses,) = estimator.estimate([f], timings)
            total.append((time.perf_counter() - t0) * 1e3)
            people.append(len(poses))
    return {
        "frames": len(total),
        "size": [int(frames[0].shape[1]), int(frames[0].shape[0])],
        "people_mean": round(float(np.mean(people)), 2),
        "people_max": int(np.max(people)),
        "stages_ms": {k: percentiles(v) for k, v in timings.ms.items()},
        "total_ms": percentiles(total),
        "fps": round(1e3 / float(np.mean(total)), 2),
    }


def bench_pipeline(args: argparse.Namespace) -> dict[str, Any]:
    t0 = time.perf_counter()
    estimator = default_estimator(args)
    load_s = time.perf_counter() - t0
    scenes: dict[str, list[np.ndarray]] = {}
    data = shared_data_dir(getattr(args, "data", None))
    if data is not None:
        singles = single_person_frames(data)
        scenes["1_person_640x480"] = singles
        tiles = person_tiles(data)
        scenes["3_people_mosaic_640x480"] = [mosaic(tiles[:3], 3, 640, 480)]
        scenes["6_people_mosaic_640x480"] = [mosaic(tiles + tiles[:2], 3, 640, 480)]
    vtest = OPENCV_SAMPLES / "vtest.avi"
    if vtest.is_file():
        scenes["vtest_768x576"] = video_frames(vtest, max(frames_of(args, 30), 10))
    if not scenes:
        raise SystemExit("xnect bench: no benchmark media found (shared/data or opencv-doc)")
    results = {
        name: time_scenes(estimator, frames, repeats=max(1, frames_of(args, 30) // len(frames)))
        for name, frames in scenes.items()
    }
    out: dict[str, Any] = {
        "benchmark": "pipeline",
        "cpu_count": os.cpu_count(),
        "model_load_s": round(load_s, 2),
        "scenes": results,
    }
    one = results.get("1_person_640x480")
    if one is not None:
        out["ratios"] = {
            f"{name}_vs_1_person_time": round(r["total_ms"]["mean"] / one["total_ms"]["mean"], 2)
            for name, r in results.items()
            if name != "1_person_640x480"
        }
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


# --- options shared by the benchmarks -----------------------------------------------------


def runtime_settings() -> Any:
    """The worker's ``Settings`` from XNECT_* (as `xnect process` reads them; serving
    nothing, so loopback)."""
    from xnect.settings import Settings

    return Settings.model_validate({"host": "127.0.0.1"})


def estimator_options(args: argparse.Namespace) -> Any:
    """EstimatorOptions from --providers / --precision / --threads / --landmarks, else the
    runtime's settings (XNECT_PROVIDERS, XNECT_PRECISION, XNECT_INFERENCE_THREADS)."""
    from xnect.pipeline.accel import parse_providers
    from xnect.pipeline.perframe import EstimatorOptions

    settings = runtime_settings()
    providers = getattr(args, "providers", None) or settings.providers
    precision = getattr(args, "precision", None) or settings.precision
    threads = getattr(args, "threads", None)
    if threads is None:
        threads = settings.inference_threads
    landmarks = getattr(args, "landmarks", None) or "full"
    return EstimatorOptions(
        providers=parse_providers(providers),
        precision=precision,
        threads=threads,
        landmarks=landmarks,
    )


def parse_counts(text: str) -> list[int]:
    """'1-10' → [1, ..., 10]; '1,3,6' → [1, 3, 6]."""
    out: list[int] = []
    for part in str(text).split(","):
        lo, _, hi = part.strip().partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()):
            raise ValueError(f"counts {text!r}: expected e.g. 1-10 or 1,3,6")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def _cache(args: argparse.Namespace) -> Path | None:
    """--cache-dir, else the runtime's (XNECT_CACHE_DIR), else None: the default cache."""
    c = getattr(args, "cache_dir", None) or runtime_settings().cache_dir
    return Path(c) if c else None


def peak_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def _precision(estimator: Any) -> str | None:
    """The precision the estimator resolved to (``load_default_estimator``): fp32, fp16 or
    bf16 (the followed people's landmarks in mixed precision)."""
    options = getattr(estimator, "options", None)
    return getattr(options, "precision", None)


def _providers_in_use(estimator: Any) -> list[str]:
    try:
        return list(estimator.landmarker.session.get_providers())
    except AttributeError:
        return []


# --- scenes of 1…10 real people -------------------------------------------------------------


def coco_person_tiles(data: Path, min_keypoints: int = 10, min_side: int = 120) -> list[np.ndarray]:
    """COCO people cropped by their annotated boxes (10% margin), big and complete enough."""
    ann = json.loads((data / "coco" / "test_coco.json").read_text())
    files = {im["id"]: im["file_name"] for im in ann["images"]}
    images: dict[int, np.ndarray] = {}
    tiles = []
    for a in ann["annotations"]:
        x, y, w, h = a["bbox"]
        if a.get("iscrowd") or a.get("num_keypoints", 0) < min_keypoints or min(w, h) < min_side:
            continue
        img = images.setdefault(a["image_id"], read_image(data / "coco" / files[a["image_id"]]))
        mx, my = 0.1 * w, 0.1 * h
        x0, y0 = int(max(0, x - mx)), int(max(0, y - my))
        x1, y1 = int(min(img.shape[1], x + w + mx)), int(min(img.shape[0], y + h + my))
        tiles.append(img[y0:y1, x0:x1])
    return tiles


def people_scenes(
    data: Path, counts: Sequence[int], width: int = 640, height: int = 480
) -> dict[int, np.ndarray]:
    """{n: (height, width, 3) mosaic of n real people}: Human3.6M subjects and COCO people,
    n ≤ 3 in one row, more in two rows."""
    pool = person_tiles(data) + coco_person_tiles(data)
    if not pool:
        raise SystemExit(f"xnect bench: no people found in {data}")
    scenes = {}
    for n in counts:
        tiles = [pool[i % len(pool)] for i in range(n)]
        if n == 1:
            scenes[n] = letterbox_to(tiles[0], width, height)
        else:
            scenes[n] = mosaic(tiles, n if n <= 3 else -(-n // 2), width, height)
    return scenes


class EndToEnd:
    """One stream as the worker runs it, stage by stage: decode the client's JPEG, Stage I
    (MoveNet), crops, Stage II (BlazePose), Stage III (identity, fitting), FrameResult →
    msgpack → zenoh put. Timings in milliseconds per stage and per frame."""

    def __init__(self, estimator: Any, width: int, height: int, zsession: Any = None) -> None:
        from xnect.settings import DEFAULT_FOV_DEG
        from xnect.wire import CameraIn, SessionOptions
        from xnect.worker.decode import Limits
        from xnect.worker.stage3 import make_tracker, resolve_camera

        self.estimator = estimator
        self.limits = Limits(8 << 20, 3840, 2160)
        self.tracker = make_tracker(
            resolve_camera(CameraIn(width=width, height=height), DEFAULT_FOV_DEG),
            None,
            SessionOptions(),
        )
        self.timings = StageTimings()
        inner = getattr(self.tracker, "_tracker", None)
        if inner is not None:
            inner.timings = self.timings
        self.publisher = (
            None
            if zsession is None
            else zsession.declare_publisher("xnect/v1/sessions/bench/skeletons")
        )
        self.ts = 0
        self.priors: Any = None

    def step(self, jpeg: bytes) -> tuple[float, int]:
        """One frame; returns (total ms, people in the result)."""
        from xnect.wire import FrameResult
        from xnect.worker.decode import decode_image
        from xnect.worker.registry import Outgoing

        t0 = time.perf_counter()
        image = decode_image(jpeg, self.limits)
        t1 = time.perf_counter()
        self.timings.add("decode", (t1 - t0) * 1e3)
        try:
            (poses,) = self.estimator.estimate([image], self.timings, priors=[self.priors])
        except TypeError:  # an estimator without priors
            (poses,) = self.estimator.estimate([image], self.timings)
        self.priors = getattr(poses, "regions", None)
        self.ts += 33_333
        people, _ = self.tracker.update(image, poses, self.ts)
        t2 = time.perf_counter()
        result = FrameResult(
            session_id="bench",
            frame=self.ts // 33_333,
            timestamp_us=self.ts,
            received_us=self.ts,
            processed_us=self.ts,
            width=image.shape[1],
            height=image.shape[0],
            people=people,
            floor=self.tracker.floor(),
            dropped=0,
        )
        payload = Outgoing(result).msgpack
        if self.publisher is not None:
            self.publisher.put(payload)
        t3 = time.perf_counter()
        self.timings.add("encode_publish", (t3 - t2) * 1e3)
        return (t3 - t0) * 1e3, len(people)


def _jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


STAGE_NAMES = {
    "decode": "decode",
    "stage1_detect": "stage1",
    "crops": "crops",
    "stage2_landmarks": "stage2",
    "skeleton": "stage2_skeleton",
    "stage3_identity": "identity",
    "stage3_fit": "fitting",
    "stage3_output": "stage3_output",
    "encode_publish": "encode_publish",
}


def run_people(
    estimator: Any,
    scenes: dict[int, np.ndarray],
    frames: int,
    warmup: int = 3,
    zsession: Any = None,
) -> dict[str, Any]:
    """Per scene: a stream of `frames` copies of the scene (Stage III sees a still person),
    rounds interleaved over the scenes so that load from elsewhere spreads evenly."""
    jpegs = {n: _jpeg(img) for n, img in scenes.items()}
    streams = {
        n: EndToEnd(estimator, img.shape[1], img.shape[0], zsession) for n, img in scenes.items()
    }
    total: dict[int, list[float]] = {n: [] for n in scenes}
    found: dict[int, list[int]] = {n: [] for n in scenes}
    for i in range(warmup + frames):
        for n, stream in streams.items():
            if i == warmup:
                stream.timings.ms.clear()
            ms, people = stream.step(jpegs[n])
            if i >= warmup:
                total[n].append(ms)
                found[n].append(people)
    out = {}
    for n, stream in streams.items():
        out[f"{n}_people"] = {
            "people_in_scene": n,
            "people_tracked_mean": round(float(np.mean(found[n])), 2),
            "frames": len(total[n]),
            "stages_ms": {
                STAGE_NAMES.get(k, k): percentiles(v) for k, v in stream.timings.ms.items()
            },
            "latency_ms": percentiles(total[n]),
            "fps": round(1e3 / float(np.mean(total[n])), 2),
        }
    return out


def bench_people(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    data = needed_data(args, "people")
    estimator = estimator if estimator is not None else default_estimator(args)
    counts = parse_counts(getattr(args, "people", None) or "1-10")
    scenes = people_scenes(data, counts)
    import zenoh
    from xnect.bus.zenoh_bus import make_config

    with zenoh.open(make_config()) as zs:
        results = run_people(estimator, scenes, max(3, frames_of(args, 30)), zsession=zs)
    out: dict[str, Any] = {
        "benchmark": "people",
        "size": [640, 480],
        "providers": _providers_in_use(estimator),
        "scenes": results,
    }
    one, six = results.get("1_people"), results.get("6_people")
    if one and six:
        out["ratio_fps_1_vs_6_people"] = round(one["fps"] / six["fps"], 2)
        out["fps_6_people"] = six["fps"]
    out["peak_rss_mb"] = peak_rss_mb()
    return out


# --- MediaPipe in its own venv -----------------------------------------------------------------

MEDIAPIPE = "mediapipe==0.10.14"


def bench_venv_python(cache: Path | None, create: bool = True) -> Path:
    """The python of ``<cache>/bench-venv`` (created on demand with MediaPipe 0.10.14 from the
    package registry, or from the wheel the model build cached under ``<cache>/packages``).

    MediaPipe cannot live in the main venv: it pulls opencv-contrib-python, which clashes with
    opencv-python-headless."""
    import platformdirs

    root = cache or Path(runtime_settings().cache_dir or platformdirs.user_cache_dir("xnect"))
    venv = root / "bench-venv"
    python = venv / "bin" / "python"
    marker = venv / ".mediapipe-ok"
    if marker.is_file():
        return python
    if not create:
        raise FileNotFoundError(f"{venv}: no MediaPipe bench venv (run xnect bench mediapipe)")
    print(f"xnect bench: creating {venv} with {MEDIAPIPE} (once)", file=sys.stderr)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    cmd = [str(python), "-m", "pip", "install", "-q", MEDIAPIPE]
    if (root / "packages").is_dir():
        cmd += ["--find-links", str(root / "packages")]
    subprocess.run(cmd, check=True, stdout=sys.stderr)
    subprocess.run([str(python), "-c", "import mediapipe.python.solutions.pose"], check=True)
    marker.write_text(MEDIAPIPE + "\n")
    return python


def run_mediapipe(
    python: Path, frames: list[np.ndarray], repeats: int, threads: int = 0
) -> dict[str, Any]:
    """MediaPipe Pose (BlazePose full, video mode) on the frames, in the bench venv."""
    import tempfile

    script = Path(__file__).with_name("mediapipe_runner.py")
    with tempfile.TemporaryDirectory() as tmp:
        npy = Path(tmp) / "frames.npy"
        np.save(npy, np.stack(frames))
        env = dict(os.environ)
        if threads:
            env["OMP_NUM_THREADS"] = str(threads)
        done = subprocess.run(
            [str(python), str(script), str(npy), "--repeats", str(repeats)],
            check=True,
            capture_output=True,
            text=True,
            env=env,
            timeout=900,
        )
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def panned_person_frames(
    data: Path, count: int = 300, size: tuple[int, int] = (640, 480)
) -> list[np.ndarray]:
    """A real person (the first Human3.6M frame) seen by a camera that pans and zooms
    smoothly: ``count`` frames of ``size`` px, the same frames for every system."""
    ann = json.loads((data / "h36m" / "annotations.json").read_text())
    image = read_image(data / "h36m" / ann["frames"][0]["image"])
    h, w = image.shape[:2]
    out_w, out_h = size
    frames = []
    for i in range(count):
        t = i / count
        zoom = 1.0 + 0.3 * np.sin(2 * np.pi * t)
        cw = w / zoom * 0.8
        ch = cw * out_h / out_w
        cx = w / 2 + (w - cw) / 2 * 0.8 * np.sin(3 * np.pi * t)
        cy = h / 2 + (h - ch) / 2 * 0.5 * np.cos(2 * np.pi * t)
        src = np.array([[cx - cw / 2, cy - ch / 2], [cx + cw / 2, cy - ch / 2],
                        [cx - cw / 2, cy + ch / 2]], np.float32)  # fmt: skip
        dst = np.array([[0, 0], [out_w, 0], [0, out_h]], np.float32)
        m = cv2.getAffineTransform(src, dst)
        frames.append(cv2.warpAffine(image, m, size, flags=cv2.INTER_LINEAR))
    return frames


def time_tracked(
    estimator: PoseEstimator,
    frames: list[np.ndarray],
    fps: float = 30.0,
    truth: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Stage I–III over consecutive frames as `xnect process` runs a video (``frame_results``:
    its proposal schedule (XNECT_PROPOSAL_*), the worker's Stage III tracker beside the next
    frame's Stage I/II). Per-frame ms (between consecutive results), frames with a person,
    and with ``truth`` (COCO keypoints (G, 17, 3), areas (G,) of every frame) the frames in
    which every true person is matched at OKS ≥ 0.5. With more than two seconds of frames,
    also the frame rate of the first two seconds (the proposal sweep looks everywhere) and of
    the rest (it has backed off where nobody new appears)."""
    from xnect.evaluation import match_greedy, oks
    from xnect.media import Frame
    from xnect.pipeline.schedule import PersonStream, ScheduleOptions
    from xnect.process import frame_results, stage3_tracker
    from xnect.skeleton import COCO_INDEX

    settings = runtime_settings()
    h, w = frames[0].shape[:2]
    stream = PersonStream(ScheduleOptions.from_settings(settings))
    tracker = stage3_tracker(None, (w, h), settings.default_fov_deg)
    ms, results = [], []
    video = (Frame(i, round(i * 1e6 / fps), f, "bench") for i, f in enumerate(frames))
    t0 = time.perf_counter()
    for result, _ in frame_results(estimator, video, stream, tracker):
        now = time.perf_counter()
        ms.append((now - t0) * 1e3)  # from the previous result to this one
        t0 = now
        results.append(result)
    people = [len(r.people) for r in results]
    found, everyone = sum(n > 0 for n in people), 0
    if truth is not None:
        for r in (r for r in results if r.people):
            kp = np.array([p.joints_2d for p in r.people], float)[:, COCO_INDEX]
            everyone += len(match_greedy(oks(kp, *truth), 0.5).pairs) == len(truth[0])
    out = {
        "frames": len(ms),
        "person_found": found,
        "people_mean": round(float(np.mean(people)), 2),
        "total_ms": percentiles(ms),
        "fps": round(1e3 / float(np.mean(ms)), 2),
    }
    settle = round(2 * fps)
    if len(ms) > settle:
        out["fps_first_2s"] = round(1e3 / float(np.mean(ms[:settle])), 2)
        out["fps_after_2s"] = round(1e3 / float(np.mean(ms[settle:])), 2)
    if truth is not None:
        out["frames_with_everyone"] = round(everyone / len(ms), 3)
    return out


def bench_mediapipe(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    """xnect (Stage I–III, as `xnect process` runs a video) and MediaPipe's own BlazePose-full
    pipeline on the same 640×480 frames of a real person panned and zoomed smoothly: ours,
    MediaPipe, ours again (a change of load hits both). The ratio counts only when MediaPipe
    kept the person in ≥ 95 % of the frames (it must do the same work)."""
    data = needed_data(args, "mediapipe")
    estimator = estimator if estimator is not None else default_estimator(args)
    python = bench_venv_python(_cache(args))
    frames = panned_person_frames(data, max(frames_of(args, 300), 30))
    time_tracked(estimator, frames[:5])  # warm-up
    ours_a = time_tracked(estimator, frames)
    theirs = run_mediapipe(python, frames, 1)
    ours_b = time_tracked(estimator, frames)
    ours_ms = (ours_a["total_ms"]["mean"] + ours_b["total_ms"]["mean"]) / 2
    ours_fps = round(1e3 / ours_ms, 2)
    same_work = theirs["person_found"] >= 0.95 * theirs["frames"]
    return {
        "benchmark": "mediapipe",
        "frames": len(frames),
        "size": [640, 480],
        "work": "Stage I-III per frame (proposal schedule, landmarks, tracking) vs MediaPipe",
        "xnect": {
            "fps": ours_fps,
            "first_pass": ours_a,
            "second_pass": ours_b,
            "providers": _providers_in_use(estimator),
            "precision": _precision(estimator),
        },
        "mediapipe": theirs,
        "mediapipe_kept_the_person": same_work,
        "ratio_fps_xnect_vs_mediapipe": round(ours_fps / theirs["fps"], 3) if same_work else None,
        "peak_rss_mb": peak_rss_mb(),
    }


def bench_crowd(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    """Recall (OKS ≥ 0.5) and ms per photo against person count and height, on 1280×720 and
    640×480 scenes of real people from ``shared/tools/crowd_scene.py`` (every proposal pass),
    and, on the first scene of each level as a still video, tracked frames per second and the
    share of frames in which everyone is found (the proposal schedule, Stage III)."""
    import tempfile

    from xnect.evaluation import match_greedy, oks
    from xnect.skeleton import COCO_INDEX

    data = needed_data(args, "crowd")
    tool = data.parent / "tools" / "crowd_scene.py"
    estimator = estimator if estimator is not None else default_estimator(args)
    levels = [(1280, 720, 12, 90), (1280, 720, 12, 60), (1280, 720, 24, 120),
              (1280, 720, 6, 150), (1280, 720, 12, 250), (640, 480, 6, 100)]  # fmt: skip
    rows = []
    for width, height_px, people, height in levels:
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run(
                [sys.executable, str(tool), tmp, "--people", str(people), "--height",
                 str(height), "--size", f"{width}x{height_px}", "--scenes", "3"],
                check=True, capture_output=True,
            )  # fmt: skip
            ann = json.loads((Path(tmp) / "annotations.json").read_text())
            matched = wanted = false = 0
            ms = []
            stills, truths = [], []
            for image in ann["images"]:
                frame = read_image(Path(tmp) / image["file_name"])
                stills.append(frame)
                t0 = time.perf_counter()
                (poses,) = estimator.estimate([frame])
                ms.append((time.perf_counter() - t0) * 1e3)
                anns = [a for a in ann["annotations"] if a["image_id"] == image["id"]]
                gt = np.array([a["keypoints"] for a in anns], float).reshape(-1, 17, 3)
                areas = np.array([a["area"] for a in anns], float)
                truths.append((gt, areas))
                m = match_greedy(oks(poses.joints_2d[:, COCO_INDEX], gt, areas), 0.5)
                matched += len(m.pairs)
                wanted += len(gt)
                false += len(poses) - len(m.pairs)
            frames = [stills[0]] * max(frames_of(args, 300), 30)  # a still video of the first scene
            time_tracked(estimator, frames[:5])  # warm-up: this size's shapes, Stage III's kernels
            tracked = time_tracked(estimator, frames, truth=truths[0])
        rows.append({
            "size": [width, height_px], "people": people, "height_px": height,
            "scenes": len(ann["images"]),
            "recall_oks50": round(matched / wanted, 3),
            "false_per_scene": round(false / len(ann["images"]), 2),
            "photo_ms": percentiles(ms), "tracked_fps": tracked["fps"],
            "tracked_fps_first_2s": tracked.get("fps_first_2s"),
            "tracked_fps_after_2s": tracked.get("fps_after_2s"),
            "tracked_people_mean": tracked["people_mean"],
            "tracked_frames_with_everyone": tracked["frames_with_everyone"],
        })  # fmt: skip
    return {
        "benchmark": "crowd",
        "precision": _precision(estimator),
        "levels": rows,
        "peak_rss_mb": peak_rss_mb(),
    }


# --- sessions through the real server --------------------------------------------------------


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for a worker this process starts)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _vm_hwm_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def start_server(
    port: int,
    cache: Path | None,
    data_dir: Path,
    extra: Sequence[str] = (),
    env: dict[str, str] | None = None,
) -> subprocess.Popen[bytes]:
    """`xnect serve` on 127.0.0.1:port as a child process (stderr to data_dir/serve.log)."""
    cmd = [
        sys.executable,
        "-m",
        "xnect.cli",
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--data-dir",
        str(data_dir),
        "--log-format",
        "text",
        *extra,
    ]
    if cache is not None:
        cmd += ["--cache-dir", str(cache)]
    data_dir.mkdir(parents=True, exist_ok=True)
    log = (data_dir / "serve.log").open("ab")
    return subprocess.Popen(cmd, stdout=log, stderr=log, env={**os.environ, **(env or {})})


def wait_ready(url: str, proc: subprocess.Popen[bytes], timeout: float = 300.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"xnect serve exited with {proc.returncode} before ready")
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{url} not ready in {timeout} s")


def stream_sessions(
    url: str, jpeg: bytes, sessions: int, seconds: float, size: tuple[int, int]
) -> dict[str, Any]:
    """`sessions` SDK sessions streaming the same JPEG as fast as their results come back
    (2 frames in flight each) for `seconds`; aggregate results per second and latency."""
    import threading

    from xnect_client import Client

    lat: list[list[float]] = [[] for _ in range(sessions)]
    counts = [0] * sessions
    stop = threading.Event()
    with Client(url) as client:
        live = [client.create_session(camera=size, max_in_flight=2) for _ in range(sessions)]
        warm = [s.send(jpeg) for s in live]
        for s in live:
            s.next_result(timeout=120)
        del warm

        def reader(k: int) -> None:
            s = live[k]
            while not stop.is_set():
                try:
                    r = s.next_result(timeout=1.0)
                except TimeoutError:
                    continue
                except Exception:
                    return
                lat[k].append((time.time() * 1e6 - r.timestamp_us) / 1e3)
                counts[k] += 1

        def writer(k: int) -> None:
            s = live[k]
            while not stop.is_set():
                try:
                    s.send(jpeg, wait_s=2.0)
                except Exception:
                    return

        threads = [
            threading.Thread(target=f, args=(k,), daemon=True)
            for k in range(sessions)
            for f in (reader, writer)
        ]
        for t in threads:
            t.start()
        time.sleep(1.0)  # settle
        c0 = sum(counts)
        lat0 = [len(v) for v in lat]
        t0 = time.monotonic()
        time.sleep(seconds)
        done = sum(counts) - c0
        elapsed = time.monotonic() - t0
        stop.set()
        for t in threads:
            t.join(5.0)
        for s in live:
            s.close()
    measured = [x for v, n in zip(lat, lat0, strict=True) for x in v[n:]]
    per = [c for c in counts]
    return {
        "sessions": sessions,
        "results_per_s": round(done / elapsed, 2),
        "per_session_fps": round(done / elapsed / sessions, 2),
        "latency_ms": percentiles(measured) if measured else None,
        "results_per_session": per,
    }


def bench_sessions(args: argparse.Namespace) -> dict[str, Any]:
    import tempfile

    data = needed_data(args, "sessions")
    frame = single_person_frames(data)[0]
    jpeg = _jpeg(frame)
    levels = parse_counts(getattr(args, "sessions", None) or "1,2,4,8")
    seconds = float(getattr(args, "seconds", None) or 5.0)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {}
    opts = estimator_options(args)
    env["XNECT_PROVIDERS"] = ",".join(opts.providers)
    env["XNECT_PRECISION"] = opts.precision
    with tempfile.TemporaryDirectory() as tmp:
        extra = [
            "--no-zenoh",
            "--max-sessions",
            str(max(levels) + 2),
            "--batch-window-ms",
            str(getattr(args, "batch_window_ms", None) or 5),
        ]
        if opts.threads:
            extra += ["--inference-threads", str(opts.threads)]
        proc = start_server(port, _cache(args), Path(tmp), extra, env)
        try:
            wait_ready(url, proc)
            results = [stream_sessions(url, jpeg, n, seconds, (640, 480)) for n in levels]
            server_mb = _vm_hwm_mb(proc.pid)
        finally:
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    one = results[0]["results_per_s"] if results else 0.0
    return {
        "benchmark": "sessions",
        "server": "xnect serve (uvicorn, 127.0.0.1), WebSocket clients of xnect_client",
        "frame": "one Human3.6M person, 640x480 JPEG",
        "seconds_per_level": seconds,
        "levels": results,
        "scaling_vs_1_session": {
            str(r["sessions"]): round(r["results_per_s"] / one, 2) if one else None for r in results
        },
        "server_peak_rss_mb": server_mb,
        "peak_rss_mb": peak_rss_mb(),
    }


# --- all ----------------------------------------------------------------------------------------


def bench_all(args: argparse.Namespace) -> dict[str, Any]:
    t0 = time.perf_counter()
    estimator = default_estimator(args)
    load_s = round(time.perf_counter() - t0, 2)
    out: dict[str, Any] = {
        "benchmark": "all",
        "cpu_count": os.cpu_count(),
        "model_load_s": load_s,
        "providers": _providers_in_use(estimator),
    }
    out["people"] = bench_people(args, estimator)
    skip_mp = getattr(args, "no_mediapipe", False)
    if not skip_mp:
        try:
            out["mediapipe"] = bench_mediapipe(args, estimator)
        except (subprocess.CalledProcessError, OSError) as exc:
            out["mediapipe"] = {"error": f"MediaPipe not run: {exc}"}
    del estimator
    out["sessions"] = bench_sessions(args)
    people = out["people"]
    summary: dict[str, Any] = {
        "fps_1_person": people["scenes"].get("1_people", {}).get("fps"),
        "fps_6_people": people.get("fps_6_people"),
        "ratio_fps_1_vs_6_people": people.get("ratio_fps_1_vs_6_people"),
        "sessions_results_per_s": {
            str(r["sessions"]): r["results_per_s"] for r in out["sessions"]["levels"]
        },
        "peak_rss_mb": peak_rss_mb(),
        "server_peak_rss_mb": out["sessions"].get("server_peak_rss_mb"),
    }
    mp = out.get("mediapipe", {})
    if "ratio_fps_xnect_vs_mediapipe" in mp:
        summary["ratio_fps_xnect_vs_mediapipe_1_person"] = mp["ratio_fps_xnect_vs_mediapipe"]
        summary["mediapipe_fps_1_person"] = mp["mediapipe"]["fps"]
        summary["xnect_fps_1_person_pipeline"] = mp["xnect"]["fps"]
    out["summary"] = summary
    return out


def bench_stage3(args: argparse.Namespace) -> dict[str, Any]:
    """``--people 10`` (default) for one count, ``--people 1-10`` for the curve."""
    from xnect_bench.stage3 import run

    counts = parse_counts(getattr(args, "people", None) or "10")
    frames = max(frames_of(args, 100), 10)
    if len(counts) == 1:
        return run(people=counts[0], frames=frames)
    curve = [run(people=n, frames=frames) for n in counts]
    return {
        "benchmark": "stage3_curve",
        "frames": frames,
        "total_ms_p50": {str(r["people"]): r["total_ms"]["p50"] for r in curve},
        "runs": curve,
    }


def bench_floor(args: argparse.Namespace) -> dict[str, Any]:
    from xnect_bench.floor import main as floor_main

    return floor_main(args)


def bench_motion(args: argparse.Namespace) -> dict[str, Any]:
    """Foot sliding, stance speed, jitter and roots, with and without the foot lock
    (`xnect_bench.motion`)."""
    from xnect_bench.motion import main as motion_main

    return motion_main(args)


def bench_schedule(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    """What the proposal schedule misses on a real video (``--video``, default vtest.avi)
    against every pass on every frame (`xnect_bench.schedule`)."""
    from xnect.pipeline.schedule import ScheduleOptions

    from xnect_bench.schedule import run

    path = Path(getattr(args, "video", None) or OPENCV_SAMPLES / "vtest.avi")
    if not path.is_file():
        raise SystemExit(f"xnect bench schedule: {path} not found (Debian's opencv-doc)")
    estimator = estimator if estimator is not None else default_estimator(args)
    frames = video_frames(path, frames_of(args, 10**6))
    options = ScheduleOptions.from_settings(runtime_settings())
    return {"benchmark": "schedule", "video": path.name, **run(estimator, frames, options)}


def bench_identity(args: argparse.Namespace, estimator: Any = None) -> dict[str, Any]:
    """Identities and partly hidden people against truth: real people walking across a
    1280×720 frame in front of and behind one another (`xnect_bench.identity`)."""
    from xnect_bench.identity import run

    data = needed_data(args, "identity")
    estimator = estimator if estimator is not None else default_estimator(args)
    counts = parse_counts(getattr(args, "people", None) or "16")
    frames = frames_of(args, 300)
    runs = [run(estimator, data, count=n, frames=frames) for n in counts]
    return {"benchmark": "identity", "runs": runs}


def _native(name: str) -> Any:
    def run(args: argparse.Namespace) -> dict[str, Any]:
        from xnect_bench import native

        result: dict[str, Any] = getattr(native, name)(args)
        return result

    return run


BENCHES = {
    "pipeline": bench_pipeline,
    "backbone": _native("bench_backbone"),
    "native_people": _native("bench_people"),
    "people": bench_people,
    "mediapipe": bench_mediapipe,
    "crowd": bench_crowd,
    "sessions": bench_sessions,
    "stage3": bench_stage3,
    "floor": bench_floor,
    "motion": bench_motion,
    "schedule": bench_schedule,
    "identity": bench_identity,
    "all": bench_all,
}


def main(args: argparse.Namespace) -> int:
    if args.what not in BENCHES:
        print(
            f"xnect bench: unknown benchmark {args.what!r}; choose from {sorted(BENCHES)}",
            file=sys.stderr,
        )
        return 2
    result = BENCHES[args.what](args)
    text = json.dumps(result, indent=2)
    out = getattr(args, "out", None)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text + "\n")
    print(text)
    return 0
