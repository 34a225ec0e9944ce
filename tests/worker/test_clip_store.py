"""Unit tests of the clip job table (``ClipStore``) on a real SQLite file.

A failure that cannot be written is made real, not mocked: the connection is switched to
``PRAGMA query_only``, so SQLite refuses every write as it does on a full disk."""

from __future__ import annotations

from pathlib import Path

from xnect.wire import CameraIn, SessionOptions
from xnect.worker.clips import ClipStore, VideoInfo


def _running_clip(store: ClipStore) -> str:
    clip_id, _ = store.new_upload()
    info = VideoInfo(width=640, height=480, fps=30.0, frame_count=90)
    store.insert(clip_id, "walk.mp4", 1000, info, CameraIn(width=640, height=480), SessionOptions())
    store.start(clip_id)
    return clip_id


def test_a_failure_that_cannot_be_written_is_failed_everywhere_and_written_later(
    tmp_path: Path,
) -> None:
    store = ClipStore(tmp_path)
    clip_id = _running_clip(store)
    other = _running_clip(store)
    assert store.counts() == {"queued": 0, "running": 2, "done": 0, "failed": 0}

    store._db.execute("PRAGMA query_only=ON")  # every write now fails, as on a full disk
    store.fail(clip_id, "no space left on device")
    row = store.get(clip_id)
    assert row is not None and (row.state, row.reason) == ("failed", "no space left on device")
    assert [r.state for r in store.list()] == ["failed", "running"]
    assert store.counts() == {"queued": 0, "running": 1, "done": 0, "failed": 1}

    store._db.execute("PRAGMA query_only=OFF")  # room again
    store.flush()
    store.close()
    reopened = ClipStore(tmp_path)  # what was written, not what was kept in memory
    row = reopened.get(clip_id)
    assert row is not None and (row.state, row.reason) == ("failed", "no space left on device")
    assert reopened.counts() == {"queued": 0, "running": 1, "done": 0, "failed": 1}
    assert reopened.get(other) is not None and reopened.get(other).state == "running"
    reopened.close()


def test_deleting_a_clip_whose_failure_was_not_written_forgets_it(tmp_path: Path) -> None:
    store = ClipStore(tmp_path)
    clip_id = _running_clip(store)
    store._db.execute("PRAGMA query_only=ON")
    store.fail(clip_id, "no space left on device")
    store._db.execute("PRAGMA query_only=OFF")
    assert store.delete(clip_id)
    assert store.get(clip_id) is None
    assert store.counts() == {"queued": 0, "running": 0, "done": 0, "failed": 0}
    store.close()
