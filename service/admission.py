"""Admission control for heavy requests: a bounded number run, a bounded number wait, the rest
are refused at once.

One :class:`Admission` per process (asyncio, on the event loop; no threads, no fastapi). A
request takes a slot with ``async with admission.slot(gone=...)`` before it starts its blocking
work and gives it back when done:

* at most ``max_inflight`` hold a slot; up to ``max_queue`` more wait in arrival order;
* beyond that — or when the wait a newcomer can expect (the waiters ahead × the mean time a
  slot is held / ``max_inflight``) exceeds ``queue_timeout_s``, so it would only time out —
  :class:`Shed` (reason ``queue_full``) is raised at once: the caller answers 503 with
  ``Retry-After`` (:attr:`Shed.retry_after_s`, an estimate of when a slot frees up);
* a waiter that has not got a slot after ``queue_timeout_s`` gets :class:`Shed`
  (``queue_timeout``) instead of doing stale work;
* ``gone`` (e.g. Starlette's ``request.is_disconnected``) is polled while waiting and checked
  once more when the slot is granted: a request whose client has left raises
  :class:`ClientGone` and its work never starts.

A request carrying several frames (a batch) takes one slot with its ``weight`` (its
frames): the time a slot is held is averaged per frame, and the expected wait counts the
frames queued and running ahead, so a batch of 32 weighs as 32 single frames.

Every refusal is counted in ``selfsup3d_requests_dropped_total{reason}``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

from service.metrics import Metrics

__all__ = ["Admission", "ClientGone", "Shed"]

_POLL_S = 0.05  # how often a waiter checks whether its client is still there
_MAX_RETRY_AFTER_S = 60


class Shed(Exception):
    """Refused for overload (→ 503 with ``Retry-After``)."""

    def __init__(self, reason: str, message: str, retry_after_s: int):
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.retry_after_s = retry_after_s


class ClientGone(Exception):
    """The client disconnected before the work started; nothing was done."""


class Admission:
    """A FIFO gate of ``max_inflight`` slots with a waiting room of ``max_queue``.

    Args:
        max_inflight: slots (requests running their blocking work at once), ≥ 1.
        max_queue: requests that may wait for a slot, ≥ 0.
        queue_timeout_s: longest wait for a slot, seconds (> 0).
        metrics: where the counters and gauges go (optional).
    """

    def __init__(
        self,
        max_inflight: int,
        max_queue: int,
        queue_timeout_s: float,
        metrics: Metrics | None = None,
    ):
        if max_inflight < 1 or max_queue < 0 or not queue_timeout_s > 0:
            raise ValueError(
                f"expected max_inflight >= 1, max_queue >= 0, queue_timeout_s > 0; got "
                f"{max_inflight}, {max_queue}, {queue_timeout_s}"
            )
        self.max_inflight = max_inflight
        self.max_queue = max_queue
        self.queue_timeout_s = queue_timeout_s
        self.metrics = metrics
        self._free = max_inflight
        self._waiters: deque[asyncio.Future[None]] = deque()
        self._hold_s = 0.05  # moving average of how long a slot is held per frame (Retry-After)
        self._queued_weight = 0  # frames of the requests waiting
        self._inflight_weight = 0  # frames of the requests holding a slot

    @property
    def inflight(self) -> int:
        return self.max_inflight - self._free

    @property
    def queued(self) -> int:
        return len(self._waiters)

    def retry_after_s(self) -> int:
        """Whole seconds until the queue ahead has probably drained (1 … 60)."""
        ahead = self._inflight_weight + self._queued_weight + 1  # frames
        estimate = self._hold_s * ahead / self.max_inflight
        return int(min(_MAX_RETRY_AFTER_S, max(1, math.ceil(estimate))))

    @asynccontextmanager
    async def slot(
        self, gone: Callable[[], Awaitable[bool]] | None = None, weight: int = 1
    ) -> AsyncIterator[None]:
        """Holds a slot for the body of the ``async with``.

        Args:
            gone: whether the client has left (polled while waiting).
            weight: the frames the request carries (≥ 1; a batch counts by its frames).

        Raises:
            Shed: the queue is full, or no slot came within ``queue_timeout_s``.
            ClientGone: ``gone()`` said the client left before the slot was used.
        """
        weight = max(1, int(weight))
        await self._acquire(gone, weight)
        self._inflight_weight += weight
        start = time.monotonic()
        try:
            if gone is not None and await gone():
                self._drop("client_gone")
                raise ClientGone
            yield
        finally:
            # one outlier (a large dataset snapshot) moves the estimate by at most queue_timeout_s
            held = min((time.monotonic() - start) / weight, 10 * self.queue_timeout_s)
            self._hold_s += 0.1 * (held - self._hold_s)
            self._inflight_weight -= weight
            self._release()

    def saturated(self) -> bool:
        """Whether a request arriving now would be shed (no free slot, and the queue is full
        or its expected wait exceeds ``queue_timeout_s``)."""
        if self._free > 0 and not self._waiters:
            return False
        # the frames ahead: those queued, and a running request's worth of the running ones
        running = self._inflight_weight / max(1, self.inflight)
        expected_wait_s = self._hold_s * (self._queued_weight + running) / self.max_inflight
        return len(self._waiters) >= self.max_queue or expected_wait_s > self.queue_timeout_s

    def shed_now(self) -> Shed:
        """Counts a refusal and returns the :class:`Shed` to raise or answer."""
        self._drop("queue_full")
        return Shed(
            "queue_full",
            f"overloaded: {self.inflight} requests running and {self.queued} waiting; retry later",
            self.retry_after_s(),
        )

    async def _acquire(self, gone: Callable[[], Awaitable[bool]] | None, weight: int) -> None:
        if self._free > 0 and not self._waiters:
            self._free -= 1
            self._gauges()
            return
        if self.saturated():
            raise self.shed_now()
        granted: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.append(granted)
        self._queued_weight += weight
        self._gauges()
        deadline = time.monotonic() + self.queue_timeout_s
        try:
            while not granted.done():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._drop("queue_timeout")
                    raise Shed(
                        "queue_timeout",
                        f"overloaded: no slot within {self.queue_timeout_s:g} s; retry later",
                        self.retry_after_s(),
                    )
                await asyncio.wait({granted}, timeout=min(_POLL_S, remaining))
                if not granted.done() and gone is not None and await gone():
                    self._drop("client_gone")
                    raise ClientGone
        except BaseException:
            if granted.done() and not granted.cancelled():
                self._release()  # handed a slot just now: pass it on
            else:
                granted.cancel()
                self._waiters.remove(granted)
                self._gauges()
            raise
        finally:
            self._queued_weight -= weight

    def _release(self) -> None:
        while self._waiters:
            waiter = self._waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)  # the slot goes straight to the next waiter
                self._gauges()
                return
        self._free += 1
        self._gauges()

    def _drop(self, reason: str) -> None:
        if self.metrics is not None:
            self.metrics.dropped.labels(reason).inc()

    def _gauges(self) -> None:
        if self.metrics is not None:
            self.metrics.admission_inflight.set(self.inflight)
            self.metrics.admission_queued.set(self.queued)
