"""A thread-safe least-recently-used cache, bounded by its number of entries and by bytes.

The package keeps a few heavy in-memory results this way (voxel grids of samples, material
fractions, ground truths, exact holder renderings, per-view projector plans); results never
depend on what is cached, only the time to get them does.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from threading import Lock
from typing import Any

__all__ = ["LRUCache"]


class LRUCache:
    """A mapping that forgets its least recently used entries first.

    Args:
        maxsize: most entries kept (``None``: no bound on the count).
        max_bytes: most bytes kept, as counted by ``sizeof`` (``None``: no bound on bytes).
        sizeof: ``value -> int`` bytes of one value; needed with ``max_bytes``.
    """

    def __init__(
        self,
        maxsize: int | None = None,
        *,
        max_bytes: int | None = None,
        sizeof: Callable[[Any], int] | None = None,
    ):
        if max_bytes is not None and sizeof is None:
            raise ValueError("LRUCache: max_bytes needs a sizeof function")
        self.maxsize = maxsize
        self.max_bytes = max_bytes
        self._sizeof = sizeof
        self._data: OrderedDict = OrderedDict()
        self._sizes: dict = {}
        self.nbytes = 0
        self._lock = Lock()

    def get(self, key: Hashable, default=None):
        """The value of ``key`` (now the most recently used), or ``default``."""
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        return default

    def put(self, key: Hashable, value) -> None:
        """Store ``value`` under ``key`` as the most recently used, then evict down to the bounds."""
        size = self._sizeof(value) if self._sizeof is not None else 0
        with self._lock:
            if key in self._data:
                self.nbytes -= self._sizes.pop(key)
            self._data[key] = value
            self._data.move_to_end(key)
            self._sizes[key] = size
            self.nbytes += size
            while self._data and (
                (self.maxsize is not None and len(self._data) > self.maxsize)
                or (self.max_bytes is not None and self.nbytes > self.max_bytes)
            ):
                old, _ = self._data.popitem(last=False)
                self.nbytes -= self._sizes.pop(old)

    def clear(self) -> None:
        """Forget every entry."""
        with self._lock:
            self._data.clear()
            self._sizes.clear()
            self.nbytes = 0

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data
