"""MediaPipe's own BlazePose-full pipeline on saved frames; prints one JSON line.

Runs in the bench venv (``<cache>/bench-venv``, ``mediapipe==0.10.14``), not in the main
venv, and imports nothing of xnect: ``python mediapipe_runner.py FRAMES.npy --repeats N``.
FRAMES.npy: (T, H, W, 3) uint8 BGR. ``mediapipe.solutions.pose.Pose`` with
model_complexity=1 (BlazePose GHUM full), video mode (its detector runs when tracking is lost,
as in a live stream); each frame is converted BGR → RGB inside the timed part, as any caller
of MediaPipe must.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("frames")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=2)
    args = parser.parse_args()

    import cv2
    import mediapipe as mp

    frames = np.load(args.frames)
    pose = mp.solutions.pose.Pose(
        static_image_mode=False,
        model_complexity=1,
        enable_segmentation=False,
        smooth_landmarks=True,
        min_detection_confidence=0.5,
        min_tracking_confidence=0.5,
    )
    for f in frames[: args.warmup]:
        pose.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    ms, found = [], 0
    for _ in range(args.repeats):
        for f in frames:
            t0 = time.perf_counter()
            result = pose.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
            ms.append((time.perf_counter() - t0) * 1e3)
            found += result.pose_landmarks is not None
    pose.close()
    a = np.asarray(ms)
    print(
        json.dumps(
            {
                "pipeline": "mediapipe.solutions.pose (model_complexity=1, BlazePose full)",
                "version": mp.__version__,
                "frames": len(ms),
                "person_found": found,
                "total_ms": {
                    "p50": round(float(np.percentile(a, 50)), 2),
                    "p99": round(float(np.percentile(a, 99)), 2),
                    "mean": round(float(a.mean()), 2),
                },
                "fps": round(1e3 / float(a.mean()), 2),
            }
        )
    )


if __name__ == "__main__":
    main()
