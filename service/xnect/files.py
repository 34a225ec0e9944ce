"""Writing files so that a reader never sees half of one: the runtime's one way.

Every output (JSON lines, BVH, clip zips, training checkpoints) is written to
``<name>.partial`` beside its final path and renamed onto it only when complete; a crash
leaves a ``.partial`` file (the clip store removes those at start-up), never a truncated
result. The model build has its own twin in ``xnect_models.cache`` (the packages do not
import each other that way round).
"""

from __future__ import annotations

import contextlib
import errno
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import IO

PARTIAL = ".partial"


def disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the disk is full: ``ENOSPC`` from a write or a close (buffered
    data are flushed then), or SQLite's ``SQLITE_FULL``."""
    if isinstance(exc, OSError):
        return exc.errno == errno.ENOSPC
    code = getattr(exc, "sqlite_errorcode", None)
    return isinstance(exc, sqlite3.OperationalError) and code == sqlite3.SQLITE_FULL


def partial_path(path: Path) -> Path:
    """``<path>.partial``: where ``path`` is written before it is complete."""
    return path.with_name(path.name + PARTIAL)


def durable_replace(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` onto ``final`` with the file's data and the rename on disk (fsync of
    the file, then of the folder), for results a crash must not lose."""
    with tmp.open("rb") as fh:
        os.fsync(fh.fileno())
    tmp.replace(final)
    dir_fd = os.open(str(final.parent), os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


@contextlib.contextmanager
def atomic_path(path: Path, durable: bool = False) -> Iterator[Path]:
    """``partial_path(path)`` for the block to write; renamed onto ``path`` when the block
    succeeds (``durable``: through ``durable_replace``), removed when it fails."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path)
    try:
        yield tmp
        if durable:
            durable_replace(tmp, path)
        else:
            tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_text(path: Path) -> Iterator[IO[str]]:
    """A UTF-8 text file at ``path``, written through ``atomic_path``."""
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8") as fh:
        yield fh
