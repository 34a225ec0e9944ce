"""`xnect process` on real video (vtest.avi's first seconds, real models) as an animator uses
it: world coordinates on the floor found over the whole clip from the first frame, feet
planted (contacts on every tracked person), no root jumping, and the animation files read by
the programs users open them with (Khronos glTF-Validator, Blender's glTF importer)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_process import cut_video, run_xnect

JS = Path(__file__).resolve().parents[1] / "js"
BLENDER_GLTF = Path(__file__).resolve().parents[1] / "export" / "blender_gltf.py"
FRAMES = 120
FEET = [22, 23, 26, 27]  # ankles and toes
ANKLES = [22, 26]


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory, vtest_avi: Path) -> Path:
    return cut_video(vtest_avi, tmp_path_factory.mktemp("clip") / "walkers.avi", FRAMES)


@pytest.fixture(scope="module")
def results(clip: Path, model_cache: Path | None, tmp_path_factory: pytest.TempPathFactory) -> list:
    out = tmp_path_factory.mktemp("jsonl") / "motion.jsonl"
    done = run_xnect("process", str(clip), "--out", str(out), model_cache=model_cache)
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in out.read_text().splitlines()]


def test_world_coordinates_stand_on_the_floor_from_the_first_frame(results: list) -> None:
    assert len(results) == FRAMES
    assert all(r["floor"]["source"] == "estimated" for r in results)
    first = results[0]["floor"]
    assert all(r["floor"] == first for r in results)  # one floor over the clip, from frame 0
    tracks: dict[int, list[tuple[int, np.ndarray]]] = {}
    for r in results:
        for p in r["people"]:
            tracks.setdefault(p["id"], []).append((r["frame"], np.array(p["world_joints_3d"])))
            assert [c["foot"] for c in p["contacts"]] == ["left", "right"]
            assert {c["state"] for c in p["contacts"]} <= {"planted", "swing", "free"}
    steps, off = 0, []
    for seq in tracks.values():
        frames = np.array([f for f, _ in seq])
        world = np.stack([w for _, w in seq])
        height = world[:, 0, 1]
        off.append(float(np.abs(height - np.median(height)).max()))
        moved = np.linalg.norm(np.diff(world[:, 0], axis=0), axis=1)[np.diff(frames) == 1]
        steps += int(np.sum(moved > 0.5))
        assert np.all(np.abs(world[:, FEET, 1].min(axis=1)) < 0.3)  # feet at the floor
    print(f"{len(tracks)} ids; root height off its median: max {max(off):.3f} m; "
          f"steps > 0.5 m: {steps}")  # fmt: skip
    assert steps == 0
    assert results[0]["people"], "people in the first frame"
    assert all(0.5 < p["world_root_position"][1] < 1.3 for p in results[0]["people"])


def test_planted_feet_hold_still(results: list) -> None:
    last: dict[tuple[int, int], tuple[int, np.ndarray]] = {}
    moves = []
    for r in results:
        for p in r["people"]:
            world = np.array(p["world_joints_3d"])
            for f, contact in enumerate(p["contacts"]):
                key, ankle = (p["id"], f), world[ANKLES[f]]
                if contact["state"] != "planted":
                    last.pop(key, None)
                    continue
                before = last.get(key)
                if before is not None and before[0] == r["frame"] - 1:
                    moves.append(float(np.linalg.norm(ankle - before[1])))
                last[key] = (r["frame"], ankle)
    print(f"planted ankle frame pairs {len(moves)}, moved median {np.median(moves) * 1000:.2f} "
          f"mm, p90 {np.percentile(moves, 90) * 1000:.2f} mm")  # fmt: skip
    assert len(moves) > 100
    assert np.median(moves) < 0.002


def test_foot_lock_off_leaves_the_feet_as_fitted(
    clip: Path, model_cache: Path | None, tmp_path: Path, results: list
) -> None:
    out = tmp_path / "off.jsonl"
    done = run_xnect("process", str(clip), "--out", str(out), "--foot-lock", "off",
                     model_cache=model_cache)  # fmt: skip
    assert done.returncode == 0, done.stderr
    off = [json.loads(line) for line in out.read_text().splitlines()]
    assert [len(r["people"]) for r in off] == [len(r["people"]) for r in results]
    differ = sum(
        not np.allclose(a["world_joints_3d"], b["world_joints_3d"])
        for ra, rb in zip(off, results, strict=True)
        for a, b in zip(ra["people"], rb["people"], strict=True)
    )
    assert differ > 0.5 * sum(len(r["people"]) for r in off)


@pytest.fixture(scope="module")
def glb(clip: Path, model_cache: Path | None, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("glb") / "motion.glb"
    done = run_xnect("process", str(clip), "--out", str(out), "--min-seconds", "2",
                     model_cache=model_cache)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert out.read_bytes()[:4] == b"glTF"
    assert not list(out.parent.glob("*.partial"))
    return out


@pytest.mark.skipif(
    shutil.which("node") is None or not (JS / "node_modules" / "gltf-validator").is_dir(),
    reason="node or tests/js/node_modules (npm ci --prefix tests/js) missing",
)
def test_the_glb_passes_the_khronos_validator(glb: Path) -> None:
    done = subprocess.run(["node", str(JS / "validate.mjs"), str(glb)], capture_output=True,
                          text=True, timeout=120, check=True)  # fmt: skip
    report = json.loads(done.stdout.splitlines()[0])
    issues = report["issues"]
    print(f"validator: {issues['numErrors']} errors, {issues['numWarnings']} warnings")
    assert issues["numErrors"] == 0, issues["messages"]
    assert report["info"]["animationCount"] == 1 and report["info"]["hasSkins"]


@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender is not installed")
def test_blender_imports_the_clip_as_armatures_on_the_floor(glb: Path, tmp_path: Path) -> None:
    out = tmp_path / "blender.json"
    done = subprocess.run(
        ["blender", "-b", "--factory-startup", "--python", str(BLENDER_GLTF), "--", str(glb),
         str(out), "10"],
        capture_output=True, text=True, timeout=600,
        env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )  # fmt: skip
    assert done.returncode == 0 and out.exists(), done.stdout[-3000:] + done.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["armatures"], "no armature"
    lows, spans = [], []
    for name, arm in res["armatures"].items():
        assert arm["action"] is not None, f"{name}: no action"
        spans.append(arm["range"])
        for heads in arm["frames"].values():
            feet = [h for bone, h in heads.items() if "Foot" in bone or "Toe" in bone]
            lows.append(min(h[2] for h in feet))  # Blender: z up
    print(f"Blender: {len(res['armatures'])} armatures over frames {min(s[0] for s in spans)}–"
          f"{max(s[1] for s in spans)}; lowest foot per frame {min(lows):+.3f} to "
          f"{max(lows):+.3f} m")  # fmt: skip
    assert max(s[1] for s in spans) >= FRAMES - 30  # the armatures cover the clip
    assert all(-0.1 <= low <= 0.1 for low in lows)


def test_a_character_without_a_humanoid_is_refused_at_once(
    clip: Path, model_cache: Path | None, tmp_path: Path
) -> None:
    import pygltflib

    chain = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(name="root", children=[1]), pygltflib.Node(name="tip")],
    )  # fmt: skip
    avatar = tmp_path / "chain.glb"
    avatar.write_bytes(b"".join(chain.save_to_bytes()))
    out = tmp_path / "mine.glb"
    done = run_xnect("process", str(clip), "--out", str(out), "--character", str(avatar),
                     model_cache=model_cache)  # fmt: skip
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip().splitlines()[-1]
    assert "--character" in line and "hips" in line and "Traceback" not in done.stderr
    assert not out.exists() and not list(tmp_path.glob("*.partial"))
