"""``tracker.warm_up``: a fresh process loads, before any real stream, every compiled kernel
that a real multi-person stream then calls (numba specialises a kernel per argument types and
layouts; each first use reads it from the cache, which cost the worker's first session ~0.3 s
on its first frame)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numba
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from _synth import frame_poses, observe, person_lengths, render, walking_theta
    from xnect.tracking import kernels
    from xnect.tracking.camera import Camera
    from xnect.tracking.tracker import Tracker, warm_up

    def loaded():
        return {(name, str(sig)) for name, f in vars(kernels).items()
                if isinstance(f, numba.core.registry.CPUDispatcher) for sig in f.signatures}

    warm_up()
    warmed = loaded()
    camera = Camera.from_fov(1280, 720)
    thetas = [walking_theta(40, start=(x, 0.3, 5.0 + k), velocity=(0.3, 0, 0), phase=k)
              for k, x in enumerate((-2.0, -0.7, 0.6, 1.9, 0.0))]
    obs = observe(thetas, [person_lengths(seed=k) for k in range(5)], camera, seed=1)
    tracker = Tracker(camera)
    colours = [(40 * k, 200 - 30 * k, 90) for k in range(5)]
    for t in range(40):
        people = [0, 1, 2, 3] + ([4] if 10 <= t < 30 else [])  # one walks in and out
        image = render(1280, 720, [obs.joints_2d[t, k] for k in people],
                       [colours[k] for k in people], seed=t)
        tracker.update(image, frame_poses(obs, t, people, 1280, 720), 1 + t * 33_333)
    print(json.dumps({"warmed": len(warmed), "new": sorted(map(list, loaded() - warmed))}))
    """
)


def test_warm_up_loads_every_kernel_a_real_stream_uses() -> None:
    here = Path(__file__).resolve().parent
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(here)], capture_output=True,
                         text=True, check=True, timeout=300)  # fmt: skip
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["warmed"] >= 10, got
    assert got["new"] == [], f"kernels first loaded by the real stream: {got['new']}"
