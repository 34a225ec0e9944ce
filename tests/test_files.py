"""The runtime's atomic writes: a reader sees the old file or the whole new one, never half."""

from __future__ import annotations

from pathlib import Path

import pytest
from xnect.files import atomic_path, atomic_text, partial_path


def test_a_finished_block_replaces_the_file(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "result.jsonl"
    with atomic_text(out) as fh:
        fh.write('{"frame": 0}\n')
        assert not out.exists() and partial_path(out).exists()  # not there until complete
    assert out.read_text() == '{"frame": 0}\n' and not partial_path(out).exists()
    with atomic_path(out, durable=True) as tmp:
        tmp.write_bytes(b"second")
    assert out.read_bytes() == b"second"


def test_a_failed_block_leaves_the_old_file_and_no_partial(tmp_path: Path) -> None:
    out = tmp_path / "motion.bvh"
    out.write_text("old")
    with pytest.raises(RuntimeError), atomic_text(out) as fh:
        fh.write("half of a new")
        raise RuntimeError("disk gone")
    assert out.read_text() == "old" and not partial_path(out).exists()
