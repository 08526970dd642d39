"""Hand the C allocator's free memory back to the operating system between episodes.

An episode allocates and frees hundreds of MB of arrays and tensors whose sizes change with
the sample. glibc keeps freed blocks in its arenas, and raises its mmap threshold after large
frees, so later large blocks come from the arenas too: over a long run on varying samples the
process's resident memory creeps up although what is live stays flat. ``malloc_trim(0)``
returns the free pages of every arena (a few ms); elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_free_memory"]


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (musl, macOS, Windows)
        return None


def release_free_memory() -> bool:
    """Return the allocator's free pages to the OS; False where the C library cannot."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
