"""The job queue of the :class:`~service.store.Store`: one ``jobs`` row per pending background
job (its description stays in ``sessions.job``), claimed by one replica under a lease.

A replica claims a queued job, or one whose lease expired (its replica died or stalled),
fairly across tenants: of the tenants with the fewest jobs running under a live lease, the one
served least recently (the latest ``heartbeat`` of its jobs: a claim, a renewal, a yield, or
its last job's end), and of its jobs the oldest — so one worker goes round the tenants, a
slice each (a drive log yields after a slice: :meth:`JobRows.yield_job`), and a tenant with
ten drive logs gets the turns a tenant with one gets. The claim is one write transaction: ``SELECT … FOR UPDATE SKIP LOCKED`` on PostgreSQL, so
replicas claiming at once each get a different job and none waits on another's claim; on
SQLite the transaction's ``BEGIN IMMEDIATE`` writer lock orders the claims (``FOR UPDATE`` is
not part of SQLite's SQL and is left out by SQLAlchemy's SQLite dialect). The owner renews its
lease while it works (:meth:`JobRows.renew_jobs`); only the owner may finish the job
(:meth:`JobRows.finish_job`), which removes the row and updates the session in one
transaction. Lease times are the replicas' clocks (keep them in sync; the lease is tens of
seconds).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

from sqlalchemy import Connection, Engine, delete, func, insert, or_, select, update

from . import tables as t
from .records import NotFound

__all__ = ["JobRows", "LeaseLost"]

_j = t.jobs.c


class LeaseLost(RuntimeError):
    """This replica no longer holds the job's lease (another one claimed it)."""


class JobRows:
    """Job-queue queries; mixed into the Store (needs its ``_reader`` and ``_write()``)."""

    # Provided by the Store this is mixed into (declared for the type checker only).
    _reader: Engine
    _write: Callable[[], AbstractContextManager[Connection]]

    def queue_job(self, session_id: str, job: dict[str, Any]) -> bool:
        """Sets the session ``processing`` with ``job`` and queues it, unless the session is
        already ``processing`` (checked under the write lock / row lock): returns False then.

        Raises:
            NotFound: no such session.
        """
        now = time.time()
        with self._write() as conn:
            status = conn.execute(
                select(t.sessions.c.status).where(t.sessions.c.id == session_id).with_for_update()
            ).scalar()
            if status is None:
                raise NotFound(session_id)
            if status == "processing":
                return False
            conn.execute(
                update(t.sessions)
                .where(t.sessions.c.id == session_id)
                .values(status="processing", job=json.dumps(job), error=None, updated=now)
            )
            conn.execute(delete(t.jobs).where(_j.session_id == session_id))
            conn.execute(insert(t.jobs).values(session_id=session_id, state="queued", created=now))
        return True

    def claim_job(self, owner: str, lease_s: float) -> tuple[str, int] | None:
        """Leases the next claimable job to ``owner`` (see the module docstring for the
        order): (session id, attempts including this one), or None when no job is queued or
        expired (found by a plain read first, so an idle poll takes no write lock)."""
        now = time.time()
        claimable = or_(_j.state == "queued", _j.lease_until < now)
        with self._reader.connect() as conn:  # polled: no write lock while nothing is due
            if conn.execute(select(_j.session_id).where(claimable).limit(1)).first() is None:
                return None
        with self._write() as conn:
            row = conn.execute(
                select(_j.session_id, _j.attempts)
                .select_from(t.jobs.join(t.sessions, t.sessions.c.id == _j.session_id))
                .where(claimable)
                .order_by(*_fair_order(now))
                .limit(1)
                .with_for_update(skip_locked=True, of=t.jobs)
            ).first()
            if row is None:
                return None
            conn.execute(
                update(t.jobs)
                .where(_j.session_id == row.session_id)
                .values(
                    state="running",
                    owner=owner,
                    lease_until=now + lease_s,
                    heartbeat=now,
                    attempts=row.attempts + 1,
                )
            )
        return row.session_id, row.attempts + 1

    def renew_jobs(self, owner: str, session_ids: list[str], lease_s: float) -> set[str]:
        """Extends ``owner``'s leases of ``session_ids``; returns the ids it no longer holds."""
        if not session_ids:
            return set()
        now = time.time()
        with self._write() as conn:
            held = set(
                conn.execute(
                    update(t.jobs)
                    .where(_j.session_id.in_(session_ids), _j.owner == owner)
                    .values(lease_until=now + lease_s, heartbeat=now)
                    .returning(_j.session_id)
                ).scalars()
            )
        return set(session_ids) - held

    def yield_job(self, session_id: str, owner: str) -> bool:
        """Puts ``owner``'s job back in the queue after a slice of its work, so that another
        tenant's job may run: its tenant's turn ends now (``heartbeat``), and the claim it
        had does not count as an attempt. Returns False when ``owner`` no longer holds it."""
        now = time.time()
        with self._write() as conn:
            done = conn.execute(
                update(t.jobs)
                .where(_j.session_id == session_id, _j.owner == owner)
                .values(
                    state="queued",
                    owner=None,
                    lease_until=None,
                    heartbeat=now,
                    attempts=_j.attempts - 1,
                )
            )
        return done.rowcount == 1

    def other_tenant_waiting(self, session_id: str) -> bool:
        """Whether a job of another tenant than ``session_id``'s is claimable now."""
        now = time.time()
        tenant = select(t.sessions.c.tenant).where(t.sessions.c.id == session_id)
        query = (
            select(_j.session_id)
            .select_from(t.jobs.join(t.sessions, t.sessions.c.id == _j.session_id))
            .where(
                or_(_j.state == "queued", _j.lease_until < now),
                t.sessions.c.tenant != tenant.scalar_subquery(),
            )
            .limit(1)
        )
        with self._reader.connect() as conn:
            return conn.execute(query).first() is not None

    def release_job(self, session_id: str, owner: str) -> None:
        """Puts ``owner``'s job back in the queue (this replica stops; another may resume it)."""
        with self._write() as conn:
            conn.execute(
                update(t.jobs)
                .where(_j.session_id == session_id, _j.owner == owner)
                .values(state="queued", owner=None, lease_until=None)
            )

    def finish_job(self, session_id: str, owner: str, **fields: Any) -> None:
        """Removes ``owner``'s job from the queue and sets the session's ``fields`` (``job``
        becomes NULL), in one transaction.

        Raises:
            LeaseLost: another replica holds the job now (nothing is changed).
            NotFound: the session was deleted.
        """
        now = time.time()
        values = {"job": None, **fields, "updated": now}
        with self._write() as conn:
            gone = conn.execute(
                delete(t.jobs).where(_j.session_id == session_id, _j.owner == owner)
            )
            if gone.rowcount == 0:
                exists = conn.execute(
                    select(t.sessions.c.id).where(t.sessions.c.id == session_id)
                ).first()
                if exists is None:
                    raise NotFound(session_id)
                raise LeaseLost(session_id)
            conn.execute(update(t.sessions).where(t.sessions.c.id == session_id).values(**values))
            # The tenant's turn ends with its job: its queued jobs carry the time (the row
            # that did is gone), so the next claim serves another tenant first.
            tenant = select(t.sessions.c.tenant).where(t.sessions.c.id == session_id)
            of_tenant = select(t.sessions.c.id).where(
                t.sessions.c.tenant == tenant.scalar_subquery()
            )
            conn.execute(
                update(t.jobs)
                .where(_j.session_id.in_(of_tenant), _j.state == "queued")
                .values(heartbeat=now)
            )

    def leased_jobs(self) -> list[tuple[str, str]]:
        """(session id, owner) of every job under a lease now."""
        query = select(_j.session_id, _j.owner).where(_j.owner.is_not(None))
        with self._reader.connect() as conn:
            return [(r.session_id, r.owner) for r in conn.execute(query)]

    def pending_jobs(self) -> int:
        """Jobs in the queue (queued or running, on any replica)."""
        with self._reader.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(t.jobs)).scalar_one())


def _fair_order(now: float) -> tuple[Any, ...]:
    """The ORDER BY of a claim (jobs joined with their sessions): the tenant with the fewest
    jobs under a live lease first, then the tenant served least recently (never: first),
    then its oldest job."""
    s2, j2 = t.sessions.alias("s2"), t.jobs.alias("j2")
    of_tenant = j2.join(s2, s2.c.id == j2.c.session_id)
    same_tenant = s2.c.tenant == t.sessions.c.tenant
    running = (
        select(func.count())
        .select_from(of_tenant)
        .where(same_tenant, j2.c.state == "running", j2.c.lease_until >= now)
        .scalar_subquery()
    )
    served = (
        select(func.coalesce(func.max(j2.c.heartbeat), 0.0))
        .select_from(of_tenant)
        .where(same_tenant)
        .scalar_subquery()
    )
    return running, served, _j.created
