"""`xnect bench` runs and prints JSON of the documented shape (figures are printed, never
judged: no speed is asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

STAGES = {"decode", "stage1", "crops", "stage2", "identity", "fitting", "encode_publish"}


def bench(*args: str, cache: Path | None, timeout: float = 600) -> dict[str, Any]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if cache is not None:
        env["XNECT_CACHE_DIR"] = str(cache)
    done = subprocess.run(
        [sys.executable, "-m", "xnect.cli", "bench", *args],
        capture_output=True, text=True, env=env, timeout=timeout,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def test_people_bench_per_stage_and_end_to_end(model_cache: Path | None, tmp_path: Path) -> None:
    out = tmp_path / "people.json"
    r = bench("people", "--people", "1,6", "--frames", "3", "--threads", "1", "--out", str(out),
              cache=model_cache)  # fmt: skip
    assert json.loads(out.read_text()) == r
    assert r["benchmark"] == "people" and r["providers"] == ["CPUExecutionProvider"]
    assert set(r["scenes"]) == {"1_people", "6_people"}
    for n, scene in ((1, r["scenes"]["1_people"]), (6, r["scenes"]["6_people"])):
        assert scene["people_in_scene"] == n and scene["frames"] == 3
        assert set(scene["stages_ms"]) >= STAGES, scene["stages_ms"].keys()
        for stats in scene["stages_ms"].values():
            assert 0 <= stats["p50"] <= stats["p99"]
        assert scene["fps"] > 0 and scene["latency_ms"]["p50"] > 0
    assert r["scenes"]["1_people"]["people_tracked_mean"] == 1.0
    assert r["scenes"]["6_people"]["people_tracked_mean"] >= 4
    assert r["ratio_fps_1_vs_6_people"] > 0 and r["peak_rss_mb"] > 0


def test_sessions_bench_through_the_real_server(model_cache: Path | None) -> None:
    r = bench("sessions", "--sessions", "1,2", "--seconds", "1.5", "--threads", "1",
              cache=model_cache)  # fmt: skip
    assert [lv["sessions"] for lv in r["levels"]] == [1, 2]
    for lv in r["levels"]:
        assert lv["results_per_s"] > 0
        assert all(c > 0 for c in lv["results_per_session"]), lv
        assert lv["latency_ms"]["p50"] > 0
    assert r["scaling_vs_1_session"]["1"] == 1.0
    assert r["server_peak_rss_mb"] > 100


def test_pipeline_bench_still_works(model_cache: Path | None) -> None:
    r = bench("pipeline", "--frames", "4", "--threads", "1", cache=model_cache)
    assert r["benchmark"] == "pipeline"
    assert "1_person_640x480" in r["scenes"]
    assert "6_people_mosaic_640x480_vs_1_person_time" in r["ratios"]


def test_mediapipe_bench_runs_mediapipe_in_its_own_venv(model_cache: Path | None) -> None:
    """Creates <cache>/bench-venv with mediapipe==0.10.14 on first use (from the registry)."""
    r = bench("mediapipe", "--frames", "30", "--threads", "1", cache=model_cache, timeout=900)
    assert r["mediapipe"]["version"] == "0.10.14"
    # the same work: both keep the panned and zoomed person in (nearly) every frame
    assert r["mediapipe"]["frames"] == 30 and r["mediapipe_kept_the_person"] is True
    assert r["xnect"]["first_pass"]["person_found"] >= 29
    assert r["xnect"]["fps"] > 0 and r["mediapipe"]["fps"] > 0
    ratio = r["xnect"]["fps"] / r["mediapipe"]["fps"]
    assert r["ratio_fps_xnect_vs_mediapipe"] == pytest.approx(ratio, abs=0.01)


def test_crowd_bench_reports_recall_against_count_and_height(model_cache: Path | None) -> None:
    r = bench("crowd", "--frames", "4", cache=model_cache, timeout=900)
    levels = {(x["people"], x["height_px"]): x for x in r["levels"]}
    assert set(levels) >= {(12, 90), (12, 60), (24, 120)}
    assert all(0.0 <= x["recall_oks50"] <= 1.0 and x["tracked_fps"] > 0 for x in levels.values())
    assert levels[(12, 90)]["recall_oks50"] >= 0.9


def test_identity_bench_reports_ids_and_recall_by_share_in_sight(
    model_cache: Path | None,
) -> None:
    r = bench("identity", "--people", "6", "--frames", "40", cache=model_cache)
    (run,) = r["runs"]
    assert run["walkers"] == 6 and run["frames"] == 40
    ids = run["identity"]
    assert 0.0 < ids["recall"] <= 1.0 and 0.0 < ids["idf1"] <= 1.0
    assert ids["switches"] >= 0 and ids["ids"] >= 1
    for figures in run["recall_by_share_in_sight"].values():
        assert set(figures) == {"under 50 %", "50-80 %", "80-99 %", "all in sight"}
    assert run["recall_by_share_in_sight"]["every_pass"]["all in sight"]["people"] > 0


def test_unknown_benchmark_is_refused() -> None:
    done = subprocess.run([sys.executable, "-m", "xnect.cli", "bench", "nope"],
                          capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 2
    assert "unknown benchmark 'nope'" in done.stderr and "sessions" in done.stderr


def test_interleave_times_two_trees_in_turns(tmp_path: Path) -> None:
    """``bench/interleave.py`` with this tree as both sides: each side's updates counted,
    the figures printed and written (no speed judged)."""
    repo = Path(__file__).resolve().parents[2]
    out = tmp_path / "ab.json"
    done = subprocess.run(
        [sys.executable, str(repo / "bench" / "interleave.py"), str(repo), str(repo),
         "--people", "2", "--turns", "3", "--chunk", "4", "--core", "0", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    printed = json.loads(done.stdout)
    assert printed == json.loads(out.read_text())
    assert printed["people"] == 2
    for side in ("old", "new"):
        assert printed[side]["updates"] == 12 and printed[side]["tree"] == str(repo)
        assert 0 < printed[side]["p50"] <= printed[side]["p99"]
    assert printed["ratio_p50_new_vs_old"] > 0
