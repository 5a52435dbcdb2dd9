"""The corrections of the :class:`~service.store.Store`: a person's corrections of a
session's labels, one row each, in the order they were made.

A correction is committed like a frame: one transaction that locks the session row, checks
its ``version`` against the one the caller built the correction at (another replica's frame
or correction in between → :class:`VersionConflict`, and the caller redoes it on fresh
state), writes the row and advances the version. So a 2xx answer means it is durable, and
the session's version — the review's revision — orders frames and corrections alike. An
undo is a commit too: the row is kept, marked with the version that undid it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

from sqlalchemy import Connection, func, insert, select, update

from . import tables as t
from .records import NotFound, VersionConflict

__all__ = ["CorrectionRows"]

_c = t.corrections.c


class CorrectionRows:
    """Correction queries; mixed into the Store (needs its ``_read()`` and ``_write()``)."""

    # Provided by the Store this is mixed into (declared for the type checker only).
    _read: Callable[[], AbstractContextManager[Connection]]
    _write: Callable[[], AbstractContextManager[Connection]]

    def _lock_version(self, conn: Connection, session_id: str, expected: int) -> int:
        version = conn.execute(
            select(t.sessions.c.version).where(t.sessions.c.id == session_id).with_for_update()
        ).scalar()
        if version is None:
            raise NotFound(session_id)
        if version != expected:
            raise VersionConflict(f"{session_id}: version {version} != {expected}")
        conn.execute(
            update(t.sessions)
            .where(t.sessions.c.id == session_id)
            .values(version=version + 1, updated=time.time())
        )
        return int(version) + 1

    def add_correction(
        self,
        session_id: str,
        expected_version: int,
        make: Callable[[int, int], dict[str, Any]],
    ) -> dict[str, Any]:
        """Commits one correction and returns its stored form.

        Args:
            session_id: the session.
            expected_version: the session version the correction was built at.
            make: (seq, version it commits) → the correction's stored form (a dict with
                ``id``, ``op``, ``reviewer``; see :class:`mapping.review.Correction`).

        Raises:
            NotFound: no such session.
            VersionConflict: the session's version is no longer ``expected_version``.
        """
        with self._write() as conn:
            version = self._lock_version(conn, session_id, expected_version)
            seq = conn.execute(
                select(func.coalesce(func.max(_c.seq), 0)).where(_c.session_id == session_id)
            ).scalar_one()
            body = make(int(seq) + 1, version)
            conn.execute(
                insert(t.corrections).values(
                    session_id=session_id, seq=int(seq) + 1, id=body["id"], op=body["op"],
                    reviewer=body["reviewer"], body=json.dumps(body), version=version,
                    created=body.get("created", time.time()),
                )
            )  # fmt: skip
        return body

    def undo_correction(self, session_id: str, correction_id: str, expected_version: int) -> int:
        """Undoes a live correction; returns the session version the undo committed.

        Raises:
            NotFound: no such session, or no live correction ``correction_id`` in it.
            VersionConflict: the session's version is no longer ``expected_version``.
        """
        with self._write() as conn:
            version = self._lock_version(conn, session_id, expected_version)
            done = conn.execute(
                update(t.corrections)
                .where(_c.session_id == session_id, _c.id == correction_id, _c.undone.is_(None))
                .values(undone=version)
            )
            if done.rowcount == 0:
                raise NotFound(correction_id)  # rolls the version back with the transaction
        return version

    def corrections(self, session_id: str) -> tuple[int, list[dict[str, Any]]]:
        """(session version, the live corrections' stored forms in order), one snapshot.

        Raises:
            NotFound: no such session.
        """
        with self._read() as conn:
            version = conn.execute(
                select(t.sessions.c.version).where(t.sessions.c.id == session_id)
            ).scalar()
            if version is None:
                raise NotFound(session_id)
            rows = conn.execute(
                select(_c.body)
                .where(_c.session_id == session_id, _c.undone.is_(None))
                .order_by(_c.seq)
            ).scalars()
            return int(version), [json.loads(body) for body in rows]
