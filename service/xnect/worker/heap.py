"""Giving freed memory back to the system when the worker goes idle.

ONNX Runtime's arenas hand their unused chunks back when asked (``accel.shrink_arena``),
numpy and OpenCV free their buffers after each frame, but glibc's allocator keeps freed heap
pages mapped; ``malloc_trim(0)`` returns them. Elsewhere (musl, macOS) there is nothing to
call and ``trim`` does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable


def _malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        fn: Callable[[int], int] = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    return fn


class HeapTrimmer:
    """``trim()`` returns freed heap memory to the system (glibc), at most once per quiet
    spell: ``busy()`` marks that work was done since the last trim."""

    def __init__(self) -> None:
        self._trim = _malloc_trim()
        self._dirty = False
        self.trims = 0  # times memory was handed back

    @property
    def available(self) -> bool:
        return self._trim is not None

    def busy(self) -> None:
        self._dirty = True

    @property
    def due(self) -> bool:
        """Work was done since the last trim."""
        return self._dirty

    def trim(self) -> bool:
        """True when memory was handed back (there was work since the last trim)."""
        if not self._dirty or self._trim is None:
            return False
        self._dirty = False
        self._trim(0)
        self.trims += 1
        return True
