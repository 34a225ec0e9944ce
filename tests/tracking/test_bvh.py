"""BVH export: the file parses back (own reader and two independent PyPI parsers, ``bvh``
and ``bvhio``), channel and frame counts match, and the joint positions it encodes are the
tracker's within 1 mm, in the camera frame and in the world frame on the floor (default)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import bvh
import bvhio
import numpy as np
import pytest
from _synth import frame_poses, observe, person_lengths, render, walking_theta
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS
from xnect.tracking.bvh import read_bvh, to_camera_frame, write_bvh
from xnect.tracking.camera import Camera
from xnect.tracking.tracker import TrackedPerson, Tracker, TrackerOptions

W, H = 1280, 720
FPS = 30.0


@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory) -> tuple[list, dict[int, Path]]:
    cam = Camera.from_fov(W, H)
    frames = 40
    thetas = [
        walking_theta(frames, start=(-1.0, 0.3, 4.0), velocity=(0.3, 0, 0.1), yaw=0.4),
        walking_theta(frames, start=(1.0, 0.3, 5.0), velocity=(-0.2, 0, 0), phase=1.0),
    ]
    obs = observe(thetas, [person_lengths(1.0, 1), person_lengths(1.1, 2)], cam, seed=4)
    tracker = Tracker(cam, TrackerOptions(bone_frames=5))
    seq: list[list[TrackedPerson]] = []
    for t in range(frames):
        people = [0, 1] if not 20 <= t < 25 else [0]  # person 2 missing for 5 frames
        img = render(W, H, [obs.joints_2d[t, k] for k in people],
                     [(0, 0, 200), (200, 0, 0)][: len(people)], seed=t)  # fmt: skip
        seq.append(tracker.update(img, frame_poses(obs, t, people, W, H), 1 + t * 33_333))
    paths = write_bvh(seq, FPS, tmp_path_factory.mktemp("bvh"), frame="camera")
    return seq, paths


@pytest.fixture(scope="module")
def tracked_world(tracked, tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    seq, _ = tracked
    return write_bvh(seq, FPS, tmp_path_factory.mktemp("bvh_world"))


def _reference(seq: list, pid: int, field: str = "joints_3d") -> np.ndarray:
    """(N, J, 3) tracked joints of person pid, holding the last pose where unseen."""
    out, last = [], None
    for frame in seq:
        last = next((p for p in frame if p.id == pid), last)
        if last is not None:
            out.append(getattr(last, field))
    return np.stack(out)


def test_one_file_per_person_with_consistent_channels(tracked) -> None:
    seq, paths = tracked
    assert sorted(paths) == [1, 2]
    assert [p.name for p in paths.values()] == ["person_1.bvh", "person_2.bvh"]
    for path in paths.values():
        data = read_bvh(path.read_text())
        assert data.names == list(JOINT_NAMES)
        assert data.channels[0] == ["Xposition", "Yposition", "Zposition",
                                    "Zrotation", "Xrotation", "Yrotation"]  # fmt: skip
        assert all(c == ["Zrotation", "Xrotation", "Yrotation"] for c in data.channels[1:])
        assert data.motion.shape == (len(seq), 6 + 3 * (NUM_JOINTS - 1))
        assert data.frame_time == pytest.approx(1 / FPS, abs=1e-6)
        # Independent parser 1: the `bvh` package.
        mocap = bvh.Bvh(path.read_text())
        assert mocap.nframes == len(seq)
        assert mocap.frame_time == pytest.approx(1 / FPS, abs=1e-6)
        assert mocap.get_joints_names() == list(JOINT_NAMES)
        assert sum(len(mocap.joint_channels(n)) for n in JOINT_NAMES) == data.motion.shape[1]
        np.testing.assert_allclose(np.array(mocap.frames, float), data.motion, atol=0, rtol=0)
        for name, offset in zip(JOINT_NAMES[1:], data.offsets[1:], strict=True):
            np.testing.assert_allclose(mocap.joint_offset(name), offset)


@pytest.mark.parametrize("pid", [1, 2])
def test_positions_reproduce_the_tracked_joints(tracked, pid: int) -> None:
    seq, paths = tracked
    ref = _reference(seq, pid)
    own = to_camera_frame(read_bvh(paths[pid].read_text()).positions())
    # Frames after the bone-length averaging (5 frames here) carry the final bone lengths.
    err_own = np.linalg.norm(own[5:] - ref[5:], axis=-1).max()
    # Independent parser 2: bvhio computes world positions from the hierarchy itself.
    root = bvhio.readAsHierarchy(str(paths[pid]))
    joints = {j.Name: j for j, _, _ in root.layout()}
    err_io = 0.0
    for f in range(5, ref.shape[0], 3):
        root.loadPose(f)
        pos = np.array([[joints[n].PositionWorld.x, joints[n].PositionWorld.y,
                         joints[n].PositionWorld.z] for n in JOINT_NAMES])  # fmt: skip
        err_io = max(err_io, float(np.linalg.norm(to_camera_frame(pos) - ref[f], axis=-1).max()))
    print(f"person {pid}: BVH positions vs tracked, max {err_own * 1e3:.4f} mm (own reader), "
          f"{err_io * 1e3:.4f} mm (bvhio)")  # fmt: skip
    assert err_own < 1e-3 and err_io < 1e-3


@pytest.mark.parametrize("pid", [1, 2])
def test_world_frame_file_reproduces_the_world_joints(tracked, tracked_world, pid: int) -> None:
    """The default file is in the floor's world frame (Y up): its joints are the tracked
    world joints (own reader and bvhio), the same motion as the camera-frame file."""
    seq, _ = tracked
    ref = _reference(seq, pid, "world_joints")
    own = read_bvh(tracked_world[pid].read_text()).positions() / 100.0
    root = bvhio.readAsHierarchy(str(tracked_world[pid]))
    joints = {j.Name: j for j, _, _ in root.layout()}
    root.loadPose(10)
    pos = np.array([[joints[n].PositionWorld.x, joints[n].PositionWorld.y,
                     joints[n].PositionWorld.z] for n in JOINT_NAMES]) / 100.0  # fmt: skip
    err_own = np.linalg.norm(own[5:] - ref[5:], axis=-1).max()
    err_io = np.linalg.norm(pos - ref[10], axis=-1).max()
    print(f"person {pid}: world BVH vs tracked, max {err_own * 1e3:.4f} mm (own), "
          f"{err_io * 1e3:.4f} mm (bvhio)")  # fmt: skip
    assert err_own < 1e-3 and err_io < 1e-3
    index = json.loads((tracked_world[pid].parent / "index.json").read_text())
    assert index["frame"] == "world"


def test_malformed_bvh_is_rejected() -> None:
    with pytest.raises(ValueError, match="expected 'HIERARCHY'"):
        read_bvh("MOTION\nFrames: 0\n")
    good = "HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 1 Xposition\n}\nMOTION\n"
    with pytest.raises(ValueError, match="expected 2 frames × 1 channels"):
        read_bvh(good + "Frames: 2\nFrame Time: 0.1\n1.0\n")


@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender is not installed")
def test_blender_imports_the_file_and_poses_the_joints(tracked, tmp_path: Path) -> None:
    """Blender's own BVH importer (apt's blender): bones named after the joints, and the
    posed bone heads at the tracked joint positions (Blender axes: X, −Z, Y of the file)."""
    seq, paths = tracked
    out = tmp_path / "blender.json"
    script = Path(__file__).with_name("blender_import.py")
    subprocess.run(
        ["blender", "-b", "--factory-startup", "--python", str(script), "--",
         str(paths[1]), str(out)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    res = json.loads(out.read_text())
    assert res["bones"] == list(JOINT_NAMES)
    ref = _reference(seq, 1)
    assert len(res["frames"]) == ref.shape[0]
    err = 0.0
    for f, heads in res["frames"].items():
        p = np.array([heads[n] for n in JOINT_NAMES])
        file_axes = np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)
        if int(f) >= 5:
            err = max(err, float(np.abs(to_camera_frame(file_axes) - ref[int(f)]).max()))
    print(f"Blender import: {len(res['bones'])} bones, {len(res['frames'])} frames, max joint "
          f"error {err * 1e3:.4f} mm")  # fmt: skip
    assert err < 1e-3
