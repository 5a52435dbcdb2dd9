"""The model rows of the :class:`~service.store.Store`: uploaded models, each tenant's active
one, the history of activations and the models that failed at run time."""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

from sqlalchemy import Connection, Engine, delete, insert, select, update

from . import tables as t
from .engine import insert_ignore, upsert
from .records import NotFound

__all__ = ["ModelRows"]

_MODEL_KEYS = ("tenant", "version", "name", "sha256", "size", "created")


class ModelRows:
    """Model queries; mixed into the Store (needs its ``_reader`` and ``_write()``)."""

    # Provided by the Store this is mixed into (declared for the type checker only).
    _reader: Engine
    _write: Callable[[], AbstractContextManager[Connection]]

    def add_model(self, tenant: str, version: str, name: str, sha256: str, size: int) -> None:
        with self._write() as conn:
            insert_ignore(conn, t.models, {"tenant": tenant, "version": version, "name": name,
                                           "sha256": sha256, "size": size,
                                           "created": time.time()})  # fmt: skip

    def list_models(self, tenant: str) -> list[dict[str, Any]]:
        """Models visible to ``tenant`` (its own and the shared ones), oldest first."""
        query = (
            select(*(t.models.c[k] for k in _MODEL_KEYS))
            .where(t.models.c.tenant.in_(["", tenant]))
            .order_by(t.models.c.created)
        )
        with self._reader.connect() as conn:
            return [r._asdict() for r in conn.execute(query)]

    def get_model(self, tenant: str, version: str) -> dict[str, Any]:
        for model in self.list_models(tenant):
            if model["version"] == version:
                return model
        raise NotFound(version)

    def set_active_model(self, tenant: str, version: str) -> None:
        with self._write() as conn:
            upsert(conn, t.active_models, [{"tenant": tenant, "version": version}])
            conn.execute(
                insert(t.model_activations).values(tenant=tenant, version=version, at=time.time())
            )

    def fail_model(self, version: str, error: str) -> None:
        """Records that ``version`` failed at run time; every tenant that had it active goes
        back to its latest earlier activation of a model that has not failed (or, with none,
        to the shared default)."""
        with self._write() as conn:
            insert_ignore(
                conn, t.model_failures, {"version": version, "error": error, "at": time.time()}
            )
            tenants = conn.execute(
                select(t.active_models.c.tenant).where(t.active_models.c.version == version)
            ).scalars().all()  # fmt: skip
            acts = t.model_activations
            for tenant in tenants:
                previous = conn.execute(
                    select(acts.c.version)
                    .where(acts.c.tenant == tenant,
                           acts.c.version.not_in(select(t.model_failures.c.version)))
                    .order_by(acts.c.at.desc())
                    .limit(1)
                ).scalar()  # fmt: skip
                active = t.active_models.c.tenant == tenant
                if previous is None:
                    conn.execute(delete(t.active_models).where(active))
                else:
                    conn.execute(update(t.active_models).where(active).values(version=previous))

    def clear_model_failure(self, version: str) -> None:
        with self._write() as conn:
            conn.execute(delete(t.model_failures).where(t.model_failures.c.version == version))

    def model_failure(self, version: str) -> str | None:
        """Why ``version`` failed at run time, or None if it has not."""
        query = select(t.model_failures.c.error).where(t.model_failures.c.version == version)
        with self._reader.connect() as conn:
            return conn.execute(query).scalar()

    def model_failures(self) -> dict[str, str]:
        """{version: why it failed at run time} of every failed model."""
        query = select(t.model_failures.c.version, t.model_failures.c.error)
        with self._reader.connect() as conn:
            return {version: error for version, error in conn.execute(query)}

    def failed_models(self) -> set[str]:
        return set(self.model_failures())

    def active_model(self, tenant: str) -> str | None:
        query = select(t.active_models.c.version).where(t.active_models.c.tenant == tenant)
        with self._reader.connect() as conn:
            return conn.execute(query).scalar()
