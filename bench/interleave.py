"""Stage III of two source trees, timed in turns: ``python bench/interleave.py OLD NEW``.

This 2-core host's speed comes in states about 1.8× apart that change within seconds, so two
benchmark runs one after the other compare states, not code. Here each tree (a checkout,
e.g. ``git worktree add /tmp/old REV``) runs in a process of its own, both pinned to one
core, and they take turns of ``--chunk`` tracker updates over the ``xnect bench stage3``
walkers (``--turns`` each, the order swapped every turn), so both see the same states.
Prints each tree's p50 / p99 of ``Tracker.update`` (ms) and the ratio of the p50s; ``--out``
writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FRAMES, SETTLE = 300, 30  # the walk, looped as new streams; updates before the timing


def serve(people: int, chunk: int) -> None:
    """The child: answer each line of stdin with the ms of the next ``chunk`` updates."""
    from xnect.tracking.camera import Camera
    from xnect.tracking.tracker import Tracker, TrackerOptions
    from xnect_bench.stage3 import H, W, _inputs

    images, poses = _inputs(people, FRAMES, 30.0)
    clock = 0

    def fresh() -> Tracker:
        nonlocal clock
        tracker = Tracker(Camera.from_fov(W, H), TrackerOptions())
        for i in range(SETTLE):
            tracker.update(images[i], poses[i], 1 + round(clock * 1e6 / 30))
            clock += 1
        return tracker

    tracker, i = fresh(), SETTLE
    print("ready", flush=True)
    for _ in sys.stdin:
        ms = []
        for _ in range(chunk):
            if i == FRAMES:
                tracker, i = fresh(), SETTLE
            t0 = time.perf_counter()
            tracker.update(images[i], poses[i], 1 + round(clock * 1e6 / 30))
            ms.append((time.perf_counter() - t0) * 1e3)
            i, clock = i + 1, clock + 1
        print(json.dumps(ms), flush=True)


def start(root: Path, people: int, chunk: int, core: int) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(root / p) for p in
                                                      ("service", "bench", "models")))  # fmt: skip
    cmd = ["taskset", "-c", str(core), sys.executable, __file__, "--serve", "--people",
           str(people), "--chunk", str(chunk)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env)  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready", root
    return proc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path, nargs="?")
    ap.add_argument("new", type=Path, nargs="?")
    ap.add_argument("--people", type=int, default=1)
    ap.add_argument("--turns", type=int, default=40)
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--core", type=int, default=1)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.people, args.chunk)
        return 0
    if args.old is None or args.new is None:
        ap.error("give the two source trees, OLD and NEW")
    trees = {"old": args.old.resolve(), "new": args.new.resolve()}
    procs = {k: start(root, args.people, args.chunk, args.core) for k, root in trees.items()}
    ms: dict[str, list[float]] = {k: [] for k in procs}
    for turn in range(args.turns):
        for k in list(procs)[:: 1 if turn % 2 == 0 else -1]:
            p = procs[k]
            assert p.stdin is not None and p.stdout is not None
            p.stdin.write("go\n")
            p.stdin.flush()
            ms[k] += json.loads(p.stdout.readline())
    for p in procs.values():
        assert p.stdin is not None
        p.stdin.close()
        p.wait()
    stats = {k: {"tree": str(trees[k]), "p50": round(float(np.median(v)), 3),
                 "p99": round(float(np.percentile(v, 99)), 3), "updates": len(v)}
             for k, v in ms.items()}  # fmt: skip
    ratio = round(stats["new"]["p50"] / stats["old"]["p50"], 3)
    result = {"people": args.people, **stats, "ratio_p50_new_vs_old": ratio}
    print(json.dumps(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
