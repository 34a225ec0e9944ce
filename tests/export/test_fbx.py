"""FBX through Blender: the file written by Blender's own exporter and read back by Blender's
own FBX importer has an animated armature per person named as the rig says, whose posed joints
are the motion's world joints (Blender's Z-up axes), on every frame of each person's span
(someone who enters later included), at the right size (metres, no object scale). Without
Blender, or when Blender fails or hangs, one line says why and no file is left."""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _support.motions import FPS, walker_motions
from xnect.export import fbx
from xnect.export.formats import ExportError, fbx_available, write_motion
from xnect.export.motion import PersonMotion, rest_world_positions
from xnect.export.rigs import bone_names

READ_BACK = Path(__file__).with_name("blender_fbx_import.py")
needs_blender = pytest.mark.skipif(
    shutil.which("blender", path="/usr/bin") is None and shutil.which("blender") is None,
    reason="Blender is not installed (apt-get install blender python3-numpy)",
)


@pytest.fixture(scope="module")
def motions() -> list[PersonMotion]:
    """The two walkers (ids 1, 2; 45 frames) and a third, id 3, entering at frame 10."""
    people = walker_motions()
    return [*people, replace(people[0], id=3, first_frame=10)]


def read_back(path: Path, tmp: Path) -> dict:
    out = tmp / "fbx.json"
    subprocess.run(
        ["blender", "-b", "--factory-startup", "--python-exit-code", "3", "--python",
         str(READ_BACK), "--", str(path), str(out), str(FPS)],
        check=True, capture_output=True, timeout=300, env=fbx.blender_env(),
    )  # fmt: skip
    result: dict = json.loads(out.read_text())
    return result


def blender_axes(p: np.ndarray) -> np.ndarray:
    """Blender's Z-up (x, y, z) → our Y-up axes (x, z, −y)."""
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


@needs_blender
@pytest.mark.parametrize("rig", ["mixamo", "ue5"])
def test_blender_reads_back_each_person_animated_on_the_rig(
    motions: list[PersonMotion], tmp_path: Path, rig: str
) -> None:
    assert fbx_available() is None
    out = tmp_path / "motion.fbx"
    assert write_motion("fbx", motions, out, rig=rig) == [out]  # type: ignore[arg-type]
    assert out.read_bytes()[:18] == b"Kaydara FBX Binary"
    assert not list(tmp_path.glob("*.partial"))
    res = read_back(out, tmp_path)
    names = list(bone_names(rig))  # type: ignore[arg-type]
    assert sorted(res["armatures"]) == ["person_1", "person_2", "person_3"]
    for m in motions:
        arm = res["armatures"][f"person_{m.id}"]
        assert sorted(arm["bones"]) == sorted(names)
        assert arm["scale"] == pytest.approx([1.0, 1.0, 1.0], abs=1e-6)
        assert arm["fcurves"] > 0
        frames = {int(f): blender_axes(np.array([h[n] for n in names]))
                  for f, h in arm["frames"].items()}  # fmt: skip
        span = range(m.first_frame, m.first_frame + m.frames)
        assert set(span) <= set(frames), f"person {m.id}: frames {sorted(frames)[:3]}…"
        err = max(float(np.linalg.norm(frames[f] - m.world_joints[f - m.first_frame],
                                       axis=-1).max()) for f in span)  # fmt: skip
        moved = np.abs(frames[span[-1]] - frames[span[0]]).max()
        rest = blender_axes(np.array([arm["rest"][n] for n in names]))
        ours = rest_world_positions(m.rest_offsets)
        rest_height, our_height = np.ptp(rest[:, 1]), np.ptp(ours[:, 1])
        body = res["mesh_heights"][f"person_{m.id}_body"]
        print(f"{rig} person {m.id}: {len(span)} frames from {m.first_frame}, max joint error "
              f"{err * 1e3:.4f} mm, moved {moved:.2f} m, rest joints {rest_height:.3f} m tall "
              f"(ours {our_height:.3f}), body {body:.3f} m")  # fmt: skip
        assert err < 1e-3
        assert moved > 0.3  # animated: the walker crosses the floor
        assert abs(rest_height - our_height) < 1e-3
        assert 1.6 < body < 1.9  # metres: not centimetres, not a hundredth


def fake_blender(tmp_path: Path, body: str) -> Path:
    """An executable standing in for Blender: it answers the numpy probe, then runs body."""
    path = tmp_path / "blender"
    path.write_text(f'#!/bin/sh\ncase "$*" in *"import numpy"*) exit 0;; esac\n{body}\n')
    path.chmod(0o755)
    return path


@pytest.mark.parametrize(
    ("body", "kind", "words"),
    [
        (None, fbx.BlenderMissingError, "apt-get install blender python3-numpy"),
        ('echo "Traceback: add-on broke" >&2; echo "Error: no numpy here" >&2; exit 3',
         fbx.FbxError, "Blender exited 3: Traceback: add-on broke | Error: no numpy here"),
        ("sleep 30", fbx.FbxError, "did not finish in 1 s"),
    ],
)  # fmt: skip
def test_without_a_working_blender_one_line_and_no_file(
    motions: list[PersonMotion], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    body: str | None, kind: type, words: str,
) -> None:  # fmt: skip
    exe = None if body is None else str(fake_blender(tmp_path, body))
    monkeypatch.setattr(fbx, "blender_path", lambda: exe)
    monkeypatch.setattr(fbx, "TIMEOUT_S", 1.0)
    if body is None:
        assert fbx_available() == f"{fbx.INSTALL_HINT} (no blender on PATH)"
    out = tmp_path / "out" / "motion.fbx"
    with pytest.raises(kind, match=words.replace("|", r"\|")) as err:
        fbx.glb_to_fbx(b"glTF", out, FPS, timeout_s=1.0)
    assert isinstance(err.value, ExportError) and "\n" not in str(err.value)
    assert not out.exists() and not list(tmp_path.rglob("*.partial"))


def test_the_numpy_probe_names_the_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exe = tmp_path / "blender"
    exe.write_text("#!/bin/sh\necho \"ModuleNotFoundError: No module named 'numpy'\" >&2\nexit 3\n")
    exe.chmod(0o755)
    monkeypatch.setattr(fbx, "blender_path", lambda: str(exe))
    problem = fbx_available()
    assert problem is not None and "python3-numpy" in problem and "no numpy" in problem
