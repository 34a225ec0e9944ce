"""`xnect process` as a user runs it: a subprocess on real images, folders and videos."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from xnect.evaluation import match_greedy, mpjpe_mm, oks
from xnect.skeleton import COCO_INDEX, JOINT_NAMES, LIMB_NAMES, NUM_JOINTS

XNECT = [sys.executable, "-m", "xnect.cli"]


def run_xnect(*args: str, model_cache: Path | None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    if model_cache is not None:
        env["XNECT_CACHE_DIR"] = str(model_cache)
    return subprocess.run(
        [*XNECT, *args], capture_output=True, text=True, env=env, timeout=600, check=False
    )


def cut_video(src: Path, dst: Path, frames: int) -> Path:
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS)
    writer = None
    for _ in range(frames):
        ok, image = cap.read()
        assert ok
        if writer is None:
            h, w = image.shape[:2]
            writer = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
        writer.write(image)
    assert writer is not None
    writer.release()
    cap.release()
    return dst


def check_frame(obj: dict, width: int, height: int) -> None:  # type: ignore[type-arg]
    assert obj["width"] == width and obj["height"] == height
    for person in obj["people"]:
        assert len(person["joints_2d"]) == NUM_JOINTS
        assert len(person["joints_3d"]) == NUM_JOINTS
        assert len(person["confidence"]) == NUM_JOINTS
        assert all(0.0 <= c <= 1.0 for c in person["confidence"])


def test_image_to_stdout(model_cache: Path | None, shared_data: Path) -> None:
    image = shared_data / "coco" / "000000197388.jpg"
    proc = run_xnect("process", str(image), model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1
    obj = json.loads(lines[0])
    h, w = cv2.imread(str(image)).shape[:2]
    check_frame(obj, w, h)
    assert obj["frame"] == 0 and obj["timestamp_us"] == 0
    assert len(obj["people"]) >= 4  # five annotated people, one heavily occluded


def test_folder_to_file(model_cache: Path | None, shared_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.jsonl"
    proc = run_xnect(
        "process",
        str(shared_data / "coco"),
        "--out",
        str(out),
        "--no-track",
        model_cache=model_cache,
    )
    assert proc.returncode == 0, proc.stderr
    lines = out.read_text().splitlines()
    assert [json.loads(x)["frame"] for x in lines] == [0, 1, 2, 3]


def test_folder_of_photos_keeps_each_photo_its_size_name_and_people(
    model_cache: Path | None, shared_data: Path, tmp_path: Path
) -> None:
    """The four coco photos (different sizes) as a folder: four results, each at its own size
    with its file name and the people the photo gives alone (not tracked as one video)."""
    photos = sorted((shared_data / "coco").glob("*.jpg"))
    proc = run_xnect("process", str(shared_data / "coco"), model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    results = [json.loads(x) for x in proc.stdout.splitlines()]
    assert [r["source"] for r in results] == [p.name for p in photos]
    for r, photo in zip(results, photos, strict=True):
        h, w = cv2.imread(str(photo)).shape[:2]
        assert (r["width"], r["height"]) == (w, h)
        alone = run_xnect("process", str(photo), model_cache=model_cache)
        assert alone.returncode == 0, alone.stderr
        assert len(r["people"]) == len(json.loads(alone.stdout)["people"]), photo.name
    assert sum(len(r["people"]) for r in results) >= 11


def test_photos_as_the_cli_gives_them_find_people_and_their_3d_pose(
    model_cache: Path | None, shared_data: Path, coco: dict[str, Any], h36m: dict[str, Any],
    tmp_path: Path,
) -> None:  # fmt: skip
    """`xnect process` on photos (BlazePose heavy by default): ≥ 11 of the 12 coco people with
    ≥ 10 labelled keypoints matched at OKS ≥ 0.5, and the Human3.6M frames' root-relative
    MPJPE (12 limb joints, mid-hips, no alignment) ≤ 138 mm (full: 10 of 12 and 146.8 mm)."""
    proc = run_xnect("process", str(shared_data / "coco"), model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    matched = wanted = 0
    for r in (json.loads(x) for x in proc.stdout.splitlines()):
        image = next(i for i in coco["images"] if i["file_name"] == r["source"])
        anns = [a for a in coco["annotations"] if a["image_id"] == image["id"]]
        gt = np.array([a["keypoints"] for a in anns], float).reshape(-1, 17, 3)
        pred = np.array([p["joints_2d"] for p in r["people"]], float).reshape(-1, NUM_JOINTS, 2)
        m = match_greedy(oks(pred[:, COCO_INDEX], gt, np.array([a["area"] for a in anns])), 0.5)
        big = np.array([a["num_keypoints"] >= 10 for a in anns])
        wanted += int(big.sum())
        matched += int(big[m.pairs[:, 1]].sum())
    names = h36m["joint_names"]
    for i, f in enumerate(h36m["frames"]):  # same-size frames of four subjects: --photos
        (tmp_path / f"{i}.jpg").write_bytes((shared_data / "h36m" / f["image"]).read_bytes())
    proc = run_xnect("process", str(tmp_path), "--photos", model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    errors = []
    limbs = [JOINT_NAMES.index(n) for n in LIMB_NAMES]
    hips = [JOINT_NAMES.index("left_hip"), JOINT_NAMES.index("right_hip")]
    for r, f in zip((json.loads(x) for x in proc.stdout.splitlines()), h36m["frames"],
                    strict=True):  # fmt: skip
        gt2d, gt3d = np.asarray(f["joints_2d"], float), np.asarray(f["joints_3d"], float)
        people = [np.asarray(p["joints_2d"], float) for p in r["people"]]
        best = int(np.argmin([np.linalg.norm(j.mean(0) - gt2d.mean(0)) for j in people]))
        pred = np.asarray(r["people"][best]["joints_3d"], float)
        gt = gt3d[[names.index(n) for n in LIMB_NAMES]]
        gt = gt - gt3d[[names.index("left_hip"), names.index("right_hip")]].mean(0)
        errors.append(float(mpjpe_mm(pred[limbs] - pred[hips].mean(0), gt)))
    print(f"CLI photos: coco {matched}/{wanted} at OKS >= 0.5; Human3.6M MPJPE "
          f"{', '.join(f'{e:.0f}' for e in errors)} mm, mean {np.mean(errors):.1f} mm")  # fmt: skip
    assert wanted == 12 and matched >= 11
    assert np.mean(errors) <= 138.0


def test_folder_of_same_size_frames_stays_a_video(
    model_cache: Path | None, vtest_avi: Path, tmp_path: Path
) -> None:
    cap = cv2.VideoCapture(str(vtest_avi))
    for i in range(3):
        ok, image = cap.read()
        assert ok
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), image)
    cap.release()
    proc = run_xnect("process", str(tmp_path), model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    results = [json.loads(x) for x in proc.stdout.splitlines()]
    assert len(results) == 3 and all("source" not in r for r in results)
    assert all(isinstance(p["id"], int) for r in results for p in r["people"])  # tracked
    photos = run_xnect("process", str(tmp_path), "--photos", model_cache=model_cache)
    assert [json.loads(x)["source"] for x in photos.stdout.splitlines()] == [
        f"frame_{i:03d}.png" for i in range(3)
    ]


def test_video_with_several_people(
    model_cache: Path | None, vtest_avi: Path, tmp_path: Path
) -> None:
    clip = cut_video(vtest_avi, tmp_path / "vtest60.avi", 60)
    out = tmp_path / "motion.jsonl"
    proc = run_xnect("process", str(clip), "--out", str(out), model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    frames = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(frames) == 60
    assert [f["frame"] for f in frames] == list(range(60))
    for f in frames:
        check_frame(f, 768, 576)
    counts = [len(f["people"]) for f in frames]
    assert max(counts) >= 3, counts
    # Every frame carries the floor (found from the walkers' feet within the clip) and every
    # person the world frame on it.
    assert all(f["floor"]["source"] in ("default", "estimated") for f in frames)
    assert frames[-1]["floor"]["source"] == "estimated", frames[-1]["floor"]
    assert frames[-1]["floor"]["confidence"] >= 0.5
    people = [p for f in frames for p in f["people"]]
    assert all(len(p["world_joints_3d"]) == len(p["joints_3d"]) for p in people)
    assert all(p["root_state"] in (1, 2) for p in people)


def test_a_given_ground_plane_wins_and_a_bad_one_is_refused(
    model_cache: Path | None, vtest_avi: Path, tmp_path: Path
) -> None:
    clip = cut_video(vtest_avi, tmp_path / "vtest5.avi", 5)
    proc = run_xnect("process", str(clip), "--ground-plane", "6,25,1", model_cache=model_cache)
    assert proc.returncode == 0, proc.stderr
    floors = [json.loads(x)["floor"] for x in proc.stdout.splitlines()]
    assert all(f["source"] == "given" and f["height_m"] == 6.0 for f in floors)
    assert floors[0]["pitch_deg"] == 25.0 and floors[0]["roll_deg"] == pytest.approx(1.0)
    for bad in ("6", "6,25,1,0", "-1,10", "2,95", "x,y"):
        proc = run_xnect("process", str(clip), f"--ground-plane={bad}", model_cache=model_cache)
        assert proc.returncode == 2, bad
        assert "--ground-plane: expected HEIGHT,PITCH[,ROLL]" in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("broken.jpg", b"\xff\xd8\xff garbage", "not a valid JPEG/PNG"),
        ("notes.mp4", b"this is a text file, not a video\n" * 50, "not an image or a video"),
    ],
)
def test_corrupt_input_is_a_clear_error(
    model_cache: Path | None, tmp_path: Path, name: str, content: bytes, message: str
) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    out = tmp_path / "out.jsonl"
    proc = run_xnect("process", str(path), "--out", str(out), model_cache=model_cache)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()  # nothing half-written


@pytest.mark.parametrize("text", ["1,2,3", "nan,1000,320,240", "inf,inf,1,1", "0,1,2,3"])
def test_bad_intrinsics(model_cache: Path | None, shared_data: Path, text: str) -> None:
    proc = run_xnect(
        "process",
        str(shared_data / "coco" / "000000000785.jpg"),
        "--intrinsics",
        text,
        model_cache=model_cache,
    )
    assert proc.returncode == 2
    assert "fx,fy,cx,cy" in proc.stderr and "Traceback" not in proc.stderr


def test_skeleton_command() -> None:
    proc = subprocess.run([*XNECT, "skeleton"], capture_output=True, text=True, check=True)
    data = json.loads(proc.stdout)
    names = [j["name"] for j in data["joints"]]
    for coco_name in ("nose", "left_eye", "right_ear", "left_wrist", "right_ankle"):
        assert coco_name in names
    assert data["joints"][0]["name"] == "pelvis" and data["joints"][0]["parent"] is None
    parents = {j["name"]: j["parent"] for j in data["joints"]}
    assert parents["left_elbow"] == "left_shoulder"
    assert all(n == n.lower() and " " not in n for n in names)


def test_video_to_bvh_per_person(model_cache: Path | None, vtest_avi: Path, tmp_path: Path) -> None:
    from xnect.tracking.bvh import read_bvh

    clip = cut_video(vtest_avi, tmp_path / "vtest30.avi", 30)
    out = tmp_path / "bvh"
    proc = run_xnect(
        "process", str(clip), "--format", "bvh", "--out", str(out), model_cache=model_cache
    )
    assert proc.returncode == 0, proc.stderr
    files = sorted(out.glob("person_*.bvh"))
    assert files, proc.stderr
    for f in files:
        data = read_bvh(f.read_text())
        assert 1 <= data.motion.shape[0] <= 30
        assert data.motion.shape[1] == sum(len(c) for c in data.channels)
        assert data.frame_time == pytest.approx(0.1, rel=1e-3)  # vtest.avi is 10 fps


def test_bvh_index_lines_people_up_and_min_seconds_filters(
    model_cache: Path | None, vtest_avi: Path, tmp_path: Path
) -> None:
    from xnect.tracking.bvh import read_bvh

    clip = cut_video(vtest_avi, tmp_path / "vtest40.avi", 40)
    out = tmp_path / "bvh"
    proc = run_xnect("process", str(clip), "--format", "bvh", "--out", str(out),
                     model_cache=model_cache)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    index = json.loads((out / "index.json").read_text())
    assert index["fps"] == pytest.approx(10.0) and index["frames"] == 40
    files = {p.name for p in out.glob("person_*.bvh")}
    assert {p["file"] for p in index["people"]} == files
    for p in index["people"]:
        frames = read_bvh((out / p["file"]).read_text()).motion.shape[0]
        assert frames == p["last_frame"] - p["first_frame"] + 1  # one BVH frame per input frame
        assert p["start_s"] == pytest.approx(p["first_frame"] / 10.0)
    late = [p for p in index["people"] if p["first_frame"] > 0]
    long = [p for p in index["people"] if p["last_frame"] - p["first_frame"] + 1 >= 30]
    out2 = tmp_path / "bvh3s"
    proc = run_xnect("process", str(clip), "--format", "bvh", "--out", str(out2),
                     "--min-seconds", "3", model_cache=model_cache)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    kept = json.loads((out2 / "index.json").read_text())["people"]
    assert {p["id"] for p in kept} == {p["id"] for p in long}
    print(f"{len(index['people'])} people, {len(late)} start after frame 0, {len(kept)} ≥ 3 s")


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--out", "motion.fbz"), "unknown suffix '.fbz'"),
        (("--out", "motion.txt"), "unknown suffix '.txt'"),
        (("--format", "glb", "--out", "motion.fbx"), "--format glb --out"),
        (("--format", "vrma"), "--format vrma writes a file: give --out"),
    ],
)
def test_unknown_output_formats_are_refused(
    model_cache: Path | None, shared_data: Path, tmp_path: Path, args: tuple[str, ...], words: str
) -> None:
    image = shared_data / "h36m"
    proc = subprocess.run(
        [*XNECT, "process", str(image), *(a if not a.startswith("motion") else str(tmp_path / a)
                                          for a in args)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_bad_xnect_setting_is_one_line_and_the_host_does_not_matter(
    model_cache: Path | None, shared_data: Path
) -> None:
    image = next(iter(sorted((shared_data / "coco").glob("*.jpg"))))
    env = dict(os.environ, XNECT_PROPOSAL_WHOLE_EVERY="0")
    if model_cache is not None:
        env["XNECT_CACHE_DIR"] = str(model_cache)
    done = subprocess.run([*XNECT, "process", str(image)], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "XNECT_PROPOSAL_WHOLE_EVERY: Input should be greater than or equal to 1" in done.stderr
    env = dict(env, XNECT_HOST="0.0.0.0")  # a worker setting: process serves nothing
    env.pop("XNECT_PROPOSAL_WHOLE_EVERY")
    done = subprocess.run([*XNECT, "process", str(image)], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr


def test_frame_results_deliver_every_good_frame_before_a_bad_one() -> None:
    """Stage III runs a frame behind Stage I/II: when the next frame cannot be read, the
    result of the last good one still comes out first, then the error."""
    from xnect.media import Frame, InputError
    from xnect.pipeline.schedule import PersonStream
    from xnect.pipeline.types import FramePoses
    from xnect.process import frame_results
    from xnect.worker.stage3 import PerFrameTracker

    class Nobody:  # Stage I/II stand-in: nobody in any frame
        def estimate(self, frames: Any, timings: Any = None, priors: Any = None,
                     plans: Any = None) -> list[FramePoses]:  # fmt: skip
            return [FramePoses.empty(f.shape[1], f.shape[0]) for f in frames]

    def frames() -> Any:
        for i in range(2):
            yield Frame(i, i * 33_000, np.zeros((24, 32, 3), np.uint8), "clip")
        raise InputError("clip: frame 2 cannot be decoded")

    got = []
    with pytest.raises(InputError, match="frame 2"):
        for result, _ in frame_results(Nobody(), frames(), PersonStream(), PerFrameTracker()):
            got.append(result.frame)
    assert got == [0, 1]
