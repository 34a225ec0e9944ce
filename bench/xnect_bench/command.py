"""``xnect bench``: the benchmarks' command, added to the ``xnect`` CLI as a plugin (the
``xnect.commands`` entry point in ``pyproject.toml``), so the runtime imports nothing of this
package."""

from __future__ import annotations

import argparse
from typing import Any


def _run(args: argparse.Namespace) -> int:
    from xnect_bench.runtime import main

    return main(args)


def add_command(sub: Any) -> None:
    """Add ``bench`` to the ``xnect`` CLI's subparsers."""
    from xnect.pipeline.types import PRECISIONS

    p = sub.add_parser("bench", help="benchmarks; prints JSON figures")
    p.add_argument(
        "what",
        nargs="?",
        default="pipeline",
        help="pipeline, people, mediapipe, crowd, sessions, stage3, floor, motion, schedule, "
        "identity, all, backbone, native_people",
    )
    p.add_argument("--cache-dir", default=None)
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="frames per benchmark (default: its own; mediapipe 300, crowd 300, identity 300, "
        "stage3 100, others 30)",
    )
    p.add_argument(
        "--providers",
        default=None,
        help="execution providers, e.g. trt,cuda,cpu (default: $XNECT_PROVIDERS)",
    )
    p.add_argument("--precision", choices=PRECISIONS, default=None)
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime intra-op threads")
    p.add_argument("--landmarks", choices=["lite", "full", "heavy"], default=None)
    p.add_argument("--models", default=None, help="native model folder (backbone, native_people)")
    p.add_argument("--people", default=None, help="people counts, e.g. 1-10 or 1,3,6")
    p.add_argument("--sessions", default=None, help="concurrent sessions, e.g. 1,2,4,8")
    p.add_argument("--seconds", type=float, default=None, help="seconds per sessions level")
    p.add_argument("--batch-window-ms", type=float, default=None)
    p.add_argument("--no-mediapipe", action="store_true", help="all: leave MediaPipe out")
    p.add_argument(
        "--video", default=None, help="floor, motion, schedule: the real video (default vtest.avi)"
    )
    p.add_argument("--out", default=None, help="also write the JSON to this file")
    p.add_argument(
        "--data",
        default=None,
        help="shared test data folder (default: $XNECT_SHARED_DATA or ../shared/data)",
    )
    p.set_defaults(func=_run)
