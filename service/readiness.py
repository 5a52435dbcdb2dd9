"""Readiness as a cached state, refreshed by one daemon thread of its own.

``/readyz`` must answer under any load, so it never runs the check itself (which reads the
store and may wait on a model load): it reads the latest result. A check that has not finished
for ``stale_after_s`` makes the state "not ready" (the store or the model is stuck).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from service.errors import ServiceError
from service.models import SHARED_TENANT, ModelRegistry

__all__ = ["ReadinessState", "ReadinessWatch", "check_ready"]


def check_ready(registry: ModelRegistry) -> str:
    """The service's readiness check: the default model's version once the store answers and
    the model is loaded.

    Raises:
        ServiceError: not ready; its message says why.
    """
    version = registry.active_version(SHARED_TENANT)
    if version is None:
        raise ServiceError("no model registered")
    registry.get(SHARED_TENANT, version)
    return version


@dataclass(frozen=True)
class ReadinessState:
    ready: bool
    model_version: str | None
    reason: str | None


class ReadinessWatch:
    """Runs ``check`` every ``interval_s`` in its own thread; :meth:`state` is the latest.

    Args:
        check: returns the default model's version, or raises with a reason (its ``message``
            attribute or ``str(exc)``) when the service is not ready.
        interval_s: seconds between checks.
        stale_after_s: a check running longer than this makes the state "not ready".
    """

    def __init__(
        self, check: Callable[[], str], interval_s: float = 1.0, stale_after_s: float = 10.0
    ):
        self._check = check
        self._interval_s = interval_s
        self._stale_after_s = stale_after_s
        self._state = ReadinessState(False, None, "starting")
        self._started_at = time.monotonic()  # of the check in progress, if any
        self._running = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> ReadinessWatch:
        self.refresh()  # the first state is known before the app serves requests
        self._thread = threading.Thread(target=self._loop, name="readiness", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def refresh(self) -> None:
        """Runs the check once (in the calling thread) and stores its result."""
        self._started_at, self._running = time.monotonic(), True
        try:
            version = self._check()
            state = ReadinessState(True, version, None)
        except Exception as exc:
            state = ReadinessState(False, None, getattr(exc, "message", None) or str(exc))
        self._state, self._running = state, False

    def state(self) -> ReadinessState:
        if self._running and time.monotonic() - self._started_at > self._stale_after_s:
            return ReadinessState(False, None, "readiness check stalled (store or model busy)")
        return self._state

    def _loop(self) -> None:
        while not self._stop.wait(self._interval_s):
            self.refresh()
