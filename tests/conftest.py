"""Shared fixtures: real data, the real model cache, the real default estimator."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
OPENCV_SAMPLES = Path("/usr/share/doc/opencv-doc/examples/data")


def _shared_data() -> Path:
    env = os.environ.get("XNECT_SHARED_DATA")
    return Path(env) if env else (REPO / ".." / "shared" / "data").resolve()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = _shared_data()
    assert path.is_dir(), f"test data not found at {path} (set XNECT_SHARED_DATA)"
    return path


@pytest.fixture(scope="session")
def coco(shared_data: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((shared_data / "coco" / "test_coco.json").read_text())
    return data


@pytest.fixture(scope="session")
def h36m(shared_data: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((shared_data / "h36m" / "annotations.json").read_text())
    return data


@pytest.fixture(scope="session")
def vtest_avi() -> Path:
    path = OPENCV_SAMPLES / "vtest.avi"
    assert path.is_file(), f"{path} missing: install Debian's opencv-doc (make test does)"
    return path


@pytest.fixture(scope="session")
def model_cache() -> Path | None:
    """The real model cache (XNECT_CACHE_DIR or the XDG default), built once per run."""
    from xnect_models.build import ensure_models

    env = os.environ.get("XNECT_CACHE_DIR")
    cache = Path(env) if env else None
    ensure_models(cache)
    return cache


@pytest.fixture(scope="session")
def estimator(model_cache: Path | None) -> Any:
    from xnect.pipeline.loading import load_default_estimator

    return load_default_estimator(cache_dir=model_cache)
