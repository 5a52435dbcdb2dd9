"""A session's review: a person's corrections, committed like frames, and the labels with
them applied (:mod:`mapping.review`).

The review's **revision** is the session's store version: it advances with every committed
frame batch, correction and undo, on whichever replica. A correction is built on the map and
the corrections at one version and committed only if the session is still there
(:meth:`~service.store.Store.add_correction`); otherwise it is built again on fresh state, so
its conflict check and its anchors always see every earlier change. A correction that
changes a car that another one changed after the revision its reviewer saw is refused
(409, naming that correction).

The machine's labels of a map revision are cached per session (a review of 1,000 frames asks
for each of them once per revision); corrections themselves are cheap to apply.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any, TypeVar

from mapping.contracts.detections import Detection
from mapping.landmark_map import LandmarkMap
from mapping.review.corrections import HUMAN_ID_BASE, Correction, CorrectionError, parse_fields
from mapping.review.review import UNATTACHED, Review
from service.errors import Conflict, InvalidInput, ResourceNotFound, ServiceError
from service.session_frames import FrameResult
from service.session_maps import SessionMaps
from service.store import NotFound, Store, VersionConflict

__all__ = ["ConflictingCorrection", "SessionReviews"]

T = TypeVar("T")
_ATTEMPTS = 5  # builds of one correction before giving up on a session that keeps changing


class ConflictingCorrection(Conflict):
    """A correction of a car that a later correction changed (→ 409, ``correction`` named)."""

    def __init__(self, message: str, correction: str):
        super().__init__(message, "revision")
        self.correction = correction


class SessionReviews:
    """Corrections and corrected labels of the sessions (call after the tenant check).

    Args:
        store: the store (corrections are rows of it).
        maps: the sessions' maps and locks (shared with the frames).
        cache_size: sessions whose machine labels are kept.
    """

    def __init__(self, store: Store, maps: SessionMaps, cache_size: int = 8):
        self.store = store
        self._maps = maps
        self._cache_size = cache_size
        self._machine: OrderedDict[str, tuple[int, int, dict[int, list[Detection]]]] = OrderedDict()
        self._guard = threading.Lock()

    # ------------------------------------------------------------------ reading

    def review(self, session_id: str) -> tuple[int, Review]:
        """(revision, the session's review at it). Holds the session's lock while reading."""
        with self._maps.lock(session_id):
            return self._review(session_id)

    def read(self, session_id: str, read: Callable[[int, Review], T]) -> T:
        """``read(revision, review)`` under the session's lock (labels are computed lazily,
        on the map the lock guards)."""
        with self._maps.lock(session_id):
            return read(*self._review(session_id))

    def _review(self, session_id: str) -> tuple[int, Review]:
        version, landmark_map = self._maps.get(session_id)
        try:
            stored_at, rows = self.store.corrections(session_id)
        except NotFound:
            raise ResourceNotFound(f"unknown session {session_id!r}", "session_id") from None
        if stored_at != version:  # another replica committed between the two reads
            version, landmark_map = self._maps.get(session_id)
            stored_at, rows = self.store.corrections(session_id)
        corrections = [Correction.from_dict(r) for r in rows]
        return version, Review(landmark_map, corrections, self._labels_cache(session_id,
                                                                             landmark_map))  # fmt: skip

    def _labels_cache(self, session_id: str, landmark_map: LandmarkMap) -> dict:
        key = (landmark_map.revision, id(landmark_map))
        with self._guard:
            cached = self._machine.get(session_id)
            if cached is None or cached[:2] != key:
                cached = (*key, {})
                self._machine[session_id] = cached
            self._machine.move_to_end(session_id)
            while len(self._machine) > self._cache_size:
                self._machine.popitem(last=False)
            return cached[2]

    def corrected(self, session_id: str, results: list[FrameResult]) -> list[FrameResult]:
        """Frame answers with the session's corrections applied to their labels (one query
        when there are none: the answers as they are)."""
        try:
            _, rows = self.store.corrections(session_id)
        except NotFound:
            return results
        if not rows:
            return results

        def read(_: int, review: Review) -> list[FrameResult]:
            return [
                r if r.labels_deferred or r.index not in review.map.state.frames
                else replace(r, labels=review.labels(r.index))
                for r in results
            ]  # fmt: skip

        return self.read(session_id, read)

    # ------------------------------------------------------------------ writing

    def create(self, session_id: str, body: Mapping[str, Any]) -> dict[str, Any]:
        """Commits one correction (a checked request body: ``op``, ``revision``,
        ``reviewer`` and the op's fields); returns its stored form with ``attached``.

        Raises:
            InvalidInput: a bad field (named); ResourceNotFound: an unknown landmark or
            frame; ConflictingCorrection: a later correction changed the same car.
        """
        op = str(body.get("op"))
        try:
            fields = parse_fields(op, body)
        except CorrectionError as exc:
            raise InvalidInput(exc.message, exc.field) from None
        seen, reviewer = int(body["revision"]), str(body["reviewer"])
        for _ in range(_ATTEMPTS):
            stored = self._create_once(session_id, op, fields, seen, reviewer)
            if stored is not None:
                return stored
        raise ServiceError("the session kept changing while the correction was made", "session_id")

    def _create_once(
        self, session_id: str, op: str, fields: dict[str, Any], seen: int, reviewer: str
    ) -> dict[str, Any] | None:
        """One try of :meth:`create`: None when the session moved on before the commit."""
        with self._maps.lock(session_id):
            version, review = self._review(session_id)
            self._check(review, op, fields, seen, version)
            names = _names(op, fields)
            frame = fields.get("frame")
            anchors = tuple(a for n in names if (a := review.anchor(n, frame)) is not None)
            named = review.resolve(names[0]) if names else None

            def make(seq: int, committed: int) -> dict[str, Any]:
                landmark = HUMAN_ID_BASE + seq if op in ("add", "split") else named
                return Correction(
                    f"c{seq:06d}", seq, op, fields, reviewer, seen, committed,
                    landmark, anchors, time.time(),
                ).as_dict()  # fmt: skip

            try:
                stored = self.store.add_correction(session_id, version, make)
            except VersionConflict:
                self._maps.drop(session_id)
                return None
            except NotFound:
                raise ResourceNotFound(f"unknown session {session_id!r}", "session_id") from None
            self._maps.put(session_id, stored["committed"], review.map)  # the map is unchanged
            after = Review(review.map, [*review.corrections, Correction.from_dict(stored)],
                           self._labels_cache(session_id, review.map))  # fmt: skip
            return with_attachment(stored, after)

    def undo(self, session_id: str, correction_id: str) -> int:
        """Undoes a live correction; returns the revision after it.

        Raises:
            ResourceNotFound: no live correction ``correction_id`` in the session.
        """
        for _ in range(_ATTEMPTS):
            with self._maps.lock(session_id):
                version, landmark_map = self._maps.get(session_id)
                try:
                    after = self.store.undo_correction(session_id, correction_id, version)
                except VersionConflict:
                    self._maps.drop(session_id)
                    continue
                except NotFound:
                    raise ResourceNotFound(
                        f"no correction {correction_id!r} in this session (or it was undone)",
                        "correction_id",
                    ) from None
                self._maps.put(session_id, after, landmark_map)
                return after
        raise ServiceError("the session kept changing while the undo was made", "session_id")

    @staticmethod
    def _check(review: Review, op: str, fields: dict[str, Any], seen: int, version: int) -> None:
        if seen > version:
            raise InvalidInput(f"revision {seen} is newer than the session's ({version})",
                               "revision")  # fmt: skip
        for key in ("frame",):
            if key in fields and fields[key] not in review.map.state.frames:
                raise ResourceNotFound(f"frame {fields[key]} has not been added", key)
        if op == "mark_reviewed":
            return
        names = _names(op, fields)
        for k, name in enumerate(names):
            if not review.knows(name):
                where = "landmark" if op != "merge" else f"landmarks[{k}]"
                raise ResourceNotFound(f"no car {name} in this session's labels", where)
        if op == "merge" and review.resolve(names[0]) == review.resolve(names[1]):
            raise InvalidInput("these landmarks are one car already", "landmarks")
        later = review.conflict(names, seen)
        if later is not None:
            raise ConflictingCorrection(
                f"car {names[0]} was changed by correction {later.id} (by {later.reviewer}, "
                f"at revision {later.committed}) after revision {seen}; reload and retry",
                later.id,
            )


def with_attachment(stored: Mapping[str, Any], review: Review) -> dict[str, Any]:
    """A correction's stored form with where it attaches in ``review`` (``attached``)."""
    car, status = review.attachments.get(str(stored["id"]), (None, UNATTACHED))
    return {**stored, "attached": {"landmark": car, "status": status}}


def _names(op: str, fields: Mapping[str, Any]) -> list[int]:
    if op == "merge":
        return [int(x) for x in fields["landmarks"]]
    return [int(fields["landmark"])] if "landmark" in fields else []
