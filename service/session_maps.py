"""The sessions' landmark maps in memory: a cache the store validates, and each session's lock.

The store is the truth; a cached map is used only at the store's current version of its
session. A map another worker (or replica) moved on is brought up to date with the changes
committed since the cached copy (``load_map_changes``), or reloaded from the stored parts when
those cannot be applied. Each session has one lock: a request holds it for its map update and
commit, and a request that cannot get it within ``lock_timeout_s`` gives up (``Busy``: a 503
with Retry-After) instead of tying up a worker.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager

from mapping.landmark_map import LandmarkMap
from service.errors import Busy
from service.metrics import Metrics
from service.store import Store

__all__ = ["SessionMaps"]


class SessionMaps:
    """The maps of the most recently used sessions, and every session's lock.

    Args:
        store: the store the maps are read from.
        metrics: where lock timeouts are counted.
        cache_size: session maps kept in memory.
        lock_timeout_s: longest wait for a session's lock before a request gives up (Busy).
    """

    def __init__(
        self, store: Store, metrics: Metrics, cache_size: int = 64, lock_timeout_s: float = 30.0
    ):
        self.store = store
        self.metrics = metrics
        self.cache_size = cache_size
        self.lock_timeout_s = lock_timeout_s
        self._locks: dict[str, threading.Lock] = {}
        self._locks_guard = threading.Lock()
        self._maps: OrderedDict[str, tuple[int, LandmarkMap]] = OrderedDict()

    @contextmanager
    def lock(self, session_id: str) -> Iterator[None]:
        """Holds the session's lock; waits at most ``lock_timeout_s``, then raises Busy.

        No request waits without limit behind another one of the same session: the holder's
        own work is bounded (bounded map settings, detections and image size), and a waiter
        gives up after the timeout with a 503 and Retry-After instead of tying up a worker.
        """
        with self._locks_guard:
            lock = self._locks.setdefault(session_id, threading.Lock())
        if not lock.acquire(timeout=self.lock_timeout_s):
            self.metrics.lock_timeouts.inc()
            raise Busy(
                f"session is busy with another request for over {self.lock_timeout_s:g} s; "
                "retry later",
                "session_id",
                retry_after_s=max(1, round(self.lock_timeout_s)),
            )
        try:
            yield
        finally:
            lock.release()

    def get(self, session_id: str) -> tuple[int, LandmarkMap]:
        """(version, map) at the store's current version. Call with the session lock held."""
        version = self.store.session_version(session_id)
        cached = self._maps.get(session_id)
        if cached is not None and cached[0] == version:
            self._maps.move_to_end(session_id)
            return cached
        if cached is not None and cached[0] < version:
            # Another worker committed: apply only what changed since our copy.
            changes = self.store.load_map_changes(session_id, cached[0])
            self._maps.pop(session_id, None)
            if changes is not None:
                new_version, delta, poses = changes
                try:
                    cached[1].apply_delta(delta, poses)
                except ValueError:  # the copy cannot take it (rows it lacks): reload below
                    pass
                else:
                    self.put(session_id, new_version, cached[1])
                    return new_version, cached[1]
        version, parts, poses = self.store.load_map_parts(session_id)
        landmark_map = LandmarkMap.from_parts(parts, poses)
        self.put(session_id, version, landmark_map)
        return version, landmark_map

    def put(self, session_id: str, version: int, landmark_map: LandmarkMap) -> None:
        """Caches ``landmark_map`` as the session's map at ``version``."""
        self._maps[session_id] = (version, landmark_map)
        self._maps.move_to_end(session_id)
        while len(self._maps) > self.cache_size:
            self._maps.popitem(last=False)

    def drop(self, session_id: str) -> None:
        """Forgets the session's cached map (it is being changed, or it is gone)."""
        self._maps.pop(session_id, None)

    def clear(self) -> None:
        """Forgets every cached map (the next request of each session reads the store)."""
        self._maps.clear()
