"""FBX through Blender's own exporter: our GLB (``gltf.py``, or a retargeted character's),
imported by Blender's glTF add-on and written by its FBX exporter (``blender_fbx.py``: baked
animation, Y up, −Z forward, metres; what Unity and Unreal import as they are).

Blender runs as ``blender -b --factory-startup`` with ``/usr/bin`` first on PATH and no
``PYTHON*`` variables: Debian's Blender 3.4 runs the Python of the first ``python3.11`` on
PATH, and its glTF add-on needs that Python's numpy (Debian's ``python3-numpy``), never our
virtual environment's. Nothing else of ours runs inside Blender.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from xnect.export.formats import ExportError
from xnect.export.motion import PersonMotion
from xnect.export.rigs import DEFAULT_RIG, Rig
from xnect.files import atomic_path

BLENDER_SCRIPT = Path(__file__).with_name("blender_fbx.py")
INSTALL_HINT = "FBX needs Blender: apt-get install blender python3-numpy"
TIMEOUT_S = 300.0
"""Seconds Blender may take for one file (a 45 s clip of 5 people takes about 10 s)."""
STDERR_LINES = 8


class BlenderMissingError(ExportError):
    """Blender (or its glTF add-on's numpy) is not installed here; the message says what to
    install."""


class FbxError(ExportError):
    """Blender ran and failed, or took too long; the message holds its last lines."""


def blender_env() -> dict[str, str]:
    """The environment Blender runs in: ``/usr/bin`` first on PATH, no ``PYTHON*`` variables
    and no virtual environment (module doc)."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("PYTHON") and k != "VIRTUAL_ENV"}  # fmt: skip
    env["PATH"] = os.pathsep.join(["/usr/bin", env.get("PATH", "")])
    return env


def blender_path() -> str | None:
    """The ``blender`` that would run (``/usr/bin`` first), or None."""
    return shutil.which("blender", path=blender_env()["PATH"])


def blender_problem() -> str | None:
    """None when Blender and its glTF add-on's numpy are there, else the one-line reason,
    naming what to install. A positive answer is remembered for this Blender (path and
    modification time); the check runs Blender once (about 1 s)."""
    path = blender_path()
    if path is None:
        return f"{INSTALL_HINT} (no blender on PATH)"
    return _probe(path, os.stat(path).st_mtime_ns)


def _probe(path: str, mtime_ns: int) -> str | None:
    found = _probe_cached(path, mtime_ns)
    if found is not None:  # only a working Blender is remembered: an install may follow
        _probe_cached.cache_clear()
    return found


@functools.lru_cache(maxsize=4)
def _probe_cached(path: str, mtime_ns: int) -> str | None:
    try:
        done = subprocess.run(
            [path, "-b", "--factory-startup", "--python-exit-code", "3", "--python-expr",
             "import numpy"],
            env=blender_env(), capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{INSTALL_HINT} ({path} does not run: {exc})"
    if done.returncode != 0:
        if "numpy" in done.stderr + done.stdout:
            return f"{INSTALL_HINT} (Blender's Python has no numpy for its glTF add-on)"
        return f"{INSTALL_HINT} ({path} exits {done.returncode}: {_tail(done.stderr)})"
    return None


def _tail(text: str, n: int = STDERR_LINES) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    return " | ".join(lines[-n:]) or "no output"


def glb_to_fbx(glb: bytes, out: Path, fps: float, timeout_s: float = TIMEOUT_S) -> Path:
    """A GLB's armatures, meshes and animation (sampled at ``fps``) → FBX at ``out``, through
    Blender (module doc), written to ``out.partial`` and renamed at the end. Raises
    BlenderMissingError (what to install) or FbxError (Blender's last lines, or the time limit)."""
    problem = blender_problem()
    if problem is not None:
        raise BlenderMissingError(problem)
    blender = blender_path()
    assert blender is not None
    with tempfile.TemporaryDirectory(prefix="xnect-fbx-") as tmp:
        src, dst = Path(tmp) / "in.glb", Path(tmp) / "out.fbx"
        src.write_bytes(glb)
        cmd = [blender, "-b", "--factory-startup", "--python-exit-code", "3", "--python",
               str(BLENDER_SCRIPT), "--", str(src), str(dst), repr(float(fps))]  # fmt: skip
        try:
            done = subprocess.run(
                cmd, env=blender_env(), capture_output=True, text=True, timeout=timeout_s
            )
        except subprocess.TimeoutExpired as exc:
            raise FbxError(f"FBX: Blender did not finish in {timeout_s:g} s") from exc
        if done.returncode != 0 or not dst.is_file():
            raise FbxError(
                f"FBX: Blender exited {done.returncode}: {_tail(done.stderr + done.stdout)}"
            )
        with atomic_path(out) as part:
            shutil.copyfile(dst, part)
    return out


def write_fbx(
    people: Sequence[PersonMotion], out: Path, rig: Rig = DEFAULT_RIG,
    timeout_s: float = TIMEOUT_S,
) -> Path:  # fmt: skip
    """The people's GLB (``gltf.glb_bytes`` on ``rig``) as FBX at ``out`` (``glb_to_fbx``)."""
    from xnect.export.gltf import glb_bytes

    if not people:
        raise ExportError("FBX: no person to write")
    return glb_to_fbx(glb_bytes(people, rig), out, people[0].fps, timeout_s)
