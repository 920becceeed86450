"""The one caching policy of anatomap: small, bounded, thread-safe, least-recently-used.

Every per-process cache (loaded scenarios, sensing worlds, lattice offsets) is a
module-level :class:`BoundedCache` whose size is one of the constants below, so the
memory a long-running worker can hold is bounded and visible in one place:

- a hit moves the entry to the most-recently-used end;
- inserting beyond ``maxsize`` evicts the least-recently-used entries;
- all operations take one lock, so the cache may be shared by threads;
- :meth:`BoundedCache.get_or_create` builds a missing value *outside* the lock (building
  may be slow and may itself use other caches). Two threads that miss the same key at the
  same time may both build it; the first value stored wins and both callers get it, so
  every caller of a key sees one object.

Values are shared, not copied: callers must treat them as read-only.

Only the standard library is used, so any module can import this one cheaply.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

__all__ = [
    "BALL_OFFSETS_CACHE_SIZE",
    "EDGE_POSES_CACHE_SIZE",
    "SCENARIO_CACHE_SIZE",
    "WORLD_CACHE_SIZE",
    "BoundedCache",
]

#: Loaded scenarios kept per process (evaluation workers, service workers).
SCENARIO_CACHE_SIZE = 3
#: Sensing worlds (:class:`anatomap.planner.sensing.world.World`) kept per process.
WORLD_CACHE_SIZE = 3
#: Integer ball offsets per (radius, lattice spacing) in
#: :class:`anatomap.planner.geometry.cone.LatticeIndex` (a few kB to MB each).
BALL_OFFSETS_CACHE_SIZE = 8
#: Workspace edges whose interpolated sensing poses a world keeps (each entry is a few
#: kB: the lattice and tumor ids seen from the poses along one edge).
EDGE_POSES_CACHE_SIZE = 8192

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

_MISSING = object()


class BoundedCache(Generic[K, V]):
    """A thread-safe least-recently-used mapping holding at most ``maxsize`` entries.

    Parameters
    ----------
    maxsize : int
        Maximum number of entries, >= 0 (0 stores nothing: every lookup misses).

    Examples
    --------
    >>> cache: BoundedCache[str, int] = BoundedCache(2)
    >>> cache.get_or_create("a", lambda: 1)
    1
    >>> cache.get_or_create("a", lambda: 2)  # a hit: the factory is not called
    1
    """

    def __init__(self, maxsize: int) -> None:
        if not isinstance(maxsize, int) or maxsize < 0:
            raise ValueError(f"maxsize must be an int >= 0, got {maxsize!r}")
        self._maxsize = maxsize
        self._data: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()

    @property
    def maxsize(self) -> int:
        """Maximum number of entries."""
        return self._maxsize

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)

    def __contains__(self, key: object) -> bool:
        """Whether ``key`` is cached (does not count as a use)."""
        with self._lock:
            return key in self._data

    def keys(self) -> list[K]:
        """The cached keys, least recently used first (a snapshot)."""
        with self._lock:
            return list(self._data)

    def get(self, key: K) -> V | None:
        """The value of ``key`` (marking it most recently used), or None on a miss."""
        with self._lock:
            value = self._data.get(key, _MISSING)
            if value is _MISSING:
                return None
            self._data.move_to_end(key)
            return value  # type: ignore[return-value]

    def put(self, key: K, value: V) -> None:
        """Store ``value`` under ``key`` as most recently used, evicting beyond the bound."""
        with self._lock:
            self._store(key, value)

    def get_or_create(self, key: K, factory: Callable[[], V]) -> V:
        """The cached value of ``key``, else ``factory()`` stored under ``key``.

        ``factory`` runs outside the lock; if another thread stored ``key`` meanwhile, its
        value is kept and returned (the freshly built one is dropped). An exception from
        ``factory`` propagates and nothing is stored.

        Parameters
        ----------
        key : hashable
            Cache key.
        factory : callable
            Builds the value on a miss (no arguments).

        Returns
        -------
        The value cached under ``key``.
        """
        with self._lock:
            value = self._data.get(key, _MISSING)
            if value is not _MISSING:
                self._data.move_to_end(key)
                return value  # type: ignore[return-value]
        built = factory()
        with self._lock:
            value = self._data.get(key, _MISSING)
            if value is not _MISSING:
                self._data.move_to_end(key)
                return value  # type: ignore[return-value]
            self._store(key, built)
        return built

    def pop(self, key: K) -> V | None:
        """Remove ``key`` and return its value (None if it was not cached)."""
        with self._lock:
            return self._data.pop(key, None)

    def clear(self) -> None:
        """Remove every entry."""
        with self._lock:
            self._data.clear()

    def _store(self, key: K, value: V) -> None:
        # Caller holds the lock.
        if self._maxsize == 0:
            return
        self._data[key] = value
        self._data.move_to_end(key)
        while len(self._data) > self._maxsize:
            self._data.popitem(last=False)
