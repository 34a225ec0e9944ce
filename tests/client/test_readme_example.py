"""The README's Python example, extracted from README.md and run as written against a real
server on a real video (only the file name and the URL are replaced), and what it does when
the camera size is wrong: it says so instead of hanging."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2

REPO = Path(__file__).resolve().parents[2]


def readme_example() -> str:
    text = (REPO / "README.md").read_text()
    start = text.index("**From Python**")
    code = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert code is not None, "no Python example after 'From Python' in README.md"
    return code.group(1)


def run_example(
    code: str, tmp_path: Path, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    script = tmp_path / "example.py"
    script.write_text(code)
    env_path = ":".join(str(REPO / p) for p in ("client", "service", "models"))
    return subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=timeout,
        env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"},
    )  # fmt: skip


def short_clip(src: Path, dst: Path, frames: int, size: tuple[int, int] | None = None) -> Path:
    cap = cv2.VideoCapture(str(src))
    out = None
    for _ in range(frames):
        ok, image = cap.read()
        assert ok
        if size is not None:
            image = cv2.resize(image, size)
        if out is None:
            h, w = image.shape[:2]
            out = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
        out.write(image)
    assert out is not None
    out.release()
    cap.release()
    return dst


def test_the_readme_python_example_runs_as_written(
    server: Any, vtest_avi: Path, tmp_path: Path
) -> None:
    clip = short_clip(vtest_avi, tmp_path / "clip.avi", 8)
    code = readme_example().replace('"clip.mp4"', repr(str(clip)))
    code = code.replace('"http://127.0.0.1:8000"', repr(server.url))
    done = run_example(code, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    frames = {int(line.split()[0]) for line in lines if not line.startswith("skipped")}
    assert frames == set(range(8)), done.stdout  # every frame answered, people printed
    assert all(len(line.split()) >= 3 for line in lines)


def test_a_wrong_camera_size_is_raised_not_a_hang(
    server: Any, vtest_avi: Path, tmp_path: Path
) -> None:
    """The session says 320×240, the video is 768×576: each frame is refused with
    size_mismatch, raised as StreamFrameError, and the example ends."""
    clip = short_clip(vtest_avi, tmp_path / "clip.avi", 3)
    code = readme_example().replace('"clip.mp4"', repr(str(clip)))
    code = code.replace('"http://127.0.0.1:8000"', repr(server.url))
    code = code.replace("camera=(width, height)", "camera=(320, 240)")
    done = run_example(code, tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("skipped: size_mismatch") == 3, done.stdout
