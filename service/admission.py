"""Admission control for heavy requests: a bounded number run, a bounded number wait, the rest
are refused at once.

One :class:`Admission` per process (asyncio, on the event loop; no threads, no fastapi). A
request takes a slot with ``async with admission.slot(gone=...)`` before it starts its blocking
work and gives it back when done:

* at most ``max_inflight`` hold a slot; up to ``max_queue`` more wait in arrival order;
* beyond that — or when the wait a newcomer can expect (the waiters ahead × the mean time a
  slot is held / ``max_inflight``) exceeds ``queue_timeout_s``, so it would only time out —
  :class:`Shed` (reason ``queue_full``) is raised at once: the caller answers 503 with
  ``Retry-After`` (:attr:`Shed.retry_after_s`, see :meth:`Admission.retry_after_s`: the
  measured drain time of the queue, 1–30 s);
* a waiter that has not got a slot after ``queue_timeout_s`` gets :class:`Shed`
  (``queue_timeout``) instead of doing stale work;
* ``gone`` (e.g. Starlette's ``request.is_disconnected``) is polled while waiting and checked
  once more when the slot is granted: a request whose client has left raises
  :class:`ClientGone` and its work never starts.

A request carrying several frames (a batch) takes one slot with its ``weight`` (its
frames): the time a slot is held is averaged per frame, and the expected wait counts the
frames queued and running ahead, so a batch of 32 weighs as 32 single frames.

Background jobs take the same slots from their worker threads (:class:`ThreadGate`, from
:meth:`Admission.thread_gate`): a job's frame waits in the same line as the requests, without
a timeout and without being refused, so a drive log's decodes and inference never run beside
the ``max_inflight`` requests already admitted.

Every refusal is counted in ``selfsup3d_requests_dropped_total{reason}``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

from service.metrics import Metrics

__all__ = ["Admission", "ClientGone", "Shed", "ThreadGate"]

_POLL_S = 0.05  # how often a waiter checks whether its client is still there
_MAX_RETRY_AFTER_S = 30
# How long the drain time of the last overload is remembered after it drained, s.
_DRAIN_MEMORY_S = 60.0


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
        clock: monotonic seconds (tests pass their own).
    """

    def __init__(
        self,
        max_inflight: int,
        max_queue: int,
        queue_timeout_s: float,
        metrics: Metrics | None = None,
        clock: Callable[[], float] = time.monotonic,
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
        self._clock = clock
        self._hold_s = 0.05  # moving average of how long a slot is held per frame (Retry-After)
        self._queued_weight = 0  # frames of the requests waiting
        self._inflight_weight = 0  # frames of the requests holding a slot
        self._overloaded_since: float | None = None  # the first refusal since the last drain
        self._drain_s = 0.0  # how long the last overload took to drain (moving average)
        self._drained_at = -math.inf  # when it drained

    @property
    def inflight(self) -> int:
        return self.max_inflight - self._free

    @property
    def queued(self) -> int:
        return len(self._waiters)

    def retry_after_s(self) -> int:
        """Whole seconds until the queue has probably drained (1 … 30): the longest of

        * the wait the queue ahead implies (the frames ahead × the mean time a slot is held
          per frame / ``max_inflight``) — bounded by the queue's limits, under a second or so;
        * how long the gate has been refusing requests without draining (from its first
          refusal, until every waiter is served and a slot is free): an overload that has
          lasted 20 s is not over in 1;
        * how long the last overload took to drain (a moving average of the last ones),
          for a minute after it drained.

        Before, the first alone made every ``Retry-After`` 1 however long the queue stayed
        full, and refused clients came straight back.
        """
        now = self._clock()
        ahead = self._inflight_weight + self._queued_weight + 1  # frames
        estimate = self._hold_s * ahead / self.max_inflight
        if self._overloaded_since is not None:
            estimate = max(estimate, now - self._overloaded_since)
        if now - self._drained_at <= _DRAIN_MEMORY_S:
            estimate = max(estimate, self._drain_s)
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
        start = self._clock()
        try:
            if gone is not None and await gone():
                self._drop("client_gone")
                raise ClientGone
            yield
        finally:
            # one outlier (a large dataset snapshot) moves the estimate by at most queue_timeout_s
            held = min((self._clock() - start) / weight, 10 * self.queue_timeout_s)
            self._hold_s += 0.1 * (held - self._hold_s)
            self._inflight_weight -= weight
            self._release()

    def thread_gate(self) -> ThreadGate:
        """The gate's slots for worker threads; call it on the gate's event loop."""
        return ThreadGate(self, asyncio.get_running_loop())

    async def _acquire_in_line(self) -> None:
        """A slot as soon as those ahead in line have had theirs: no refusal, no timeout (a
        background job's frame; cancelled when the job stops waiting)."""
        if self._free > 0 and not self._waiters:
            self._free -= 1
            self._inflight_weight += 1
            self._gauges()
            return
        granted: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.append(granted)
        self._queued_weight += 1
        self._gauges()
        try:
            await granted
            self._inflight_weight += 1
        except BaseException:
            if granted.done() and not granted.cancelled():
                self._release()  # handed a slot just now: pass it on
            else:
                granted.cancel()
                if granted in self._waiters:
                    self._waiters.remove(granted)
                self._gauges()
            raise
        finally:
            self._queued_weight -= 1

    def _release_held(self, held_s: float) -> None:
        """Gives back a slot held ``held_s`` seconds by a thread (on the event loop)."""
        self._hold_s += 0.1 * (min(held_s, 10 * self.queue_timeout_s) - self._hold_s)
        self._inflight_weight -= 1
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
        deadline = self._clock() + self.queue_timeout_s
        try:
            while not granted.done():
                remaining = deadline - self._clock()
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
        if self._overloaded_since is not None:  # drained: every waiter served, a slot free
            now = self._clock()
            took = now - self._overloaded_since
            recent = now - self._drained_at <= _DRAIN_MEMORY_S
            self._drain_s = self._drain_s + 0.5 * (took - self._drain_s) if recent else took
            self._drained_at, self._overloaded_since = now, None
        self._gauges()

    def _drop(self, reason: str) -> None:
        if reason != "client_gone" and self._overloaded_since is None:
            self._overloaded_since = self._clock()  # an overload starts
        if self.metrics is not None:
            self.metrics.dropped.labels(reason).inc()

    def _gauges(self) -> None:
        if self.metrics is not None:
            self.metrics.admission_inflight.set(self.inflight)
            self.metrics.admission_queued.set(self.queued)


class ThreadGate:
    """An :class:`Admission`'s slots for worker threads (background jobs), which block where
    requests await. One slot per :meth:`acquire`, given back with :meth:`release`.

    Args:
        admission: the gate.
        loop: the event loop it runs on.
    """

    def __init__(self, admission: Admission, loop: asyncio.AbstractEventLoop):
        self.admission = admission
        self.loop = loop

    def acquire(self, stopped: Callable[[], bool], poll_s: float = 0.1) -> float | None:
        """Blocks until a slot is this thread's, in line with the requests; returns when it
        was granted (the gate's clock, for :meth:`release`), or None when ``stopped()``
        turned true first (polled every ``poll_s``; no slot is held then)."""
        try:
            waiting = asyncio.run_coroutine_threadsafe(self.admission._acquire_in_line(), self.loop)
        except RuntimeError:  # the loop is closed: the process is stopping
            return None
        while True:
            try:
                waiting.result(timeout=poll_s)
                return self.admission._clock()
            except concurrent.futures.TimeoutError:
                if not stopped():
                    continue
            waiting.cancel()  # the coroutine passes on a slot it was handed meanwhile
            try:
                waiting.result(timeout=poll_s)  # granted before the cancel took
            except (concurrent.futures.CancelledError, concurrent.futures.TimeoutError):
                return None
            self.release(self.admission._clock())
            return None

    def release(self, since: float) -> None:
        """Gives back a slot granted at ``since``; a no-op once the loop is closed."""
        held_s = self.admission._clock() - since
        try:
            self.loop.call_soon_threadsafe(self.admission._release_held, held_s)
        except RuntimeError:  # the loop is closed: the process is stopping
            pass
